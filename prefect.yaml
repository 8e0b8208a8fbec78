# Deployments of the BLiSS pipeline for teams that run work pools (instead of `bliss serve`, which needs none).
# The same flows and parameters as `bliss serve WORKSPACE --name workspace`:
#
#   prefect work-pool create bliss --type process
#   BLISS_WORKSPACE=/path/to/workspace prefect deploy --all       # from the project root
#   prefect worker start --pool bliss                           # on the machine that holds the workspace
#
# Parameters can be changed per deployment here or in the UI; `config` takes BlissConfig settings
# (k, max_workers, task_runner, dask_address, njf: {...}, ...).
name: bliss-pipeline
prefect-version: 3.9.4

deployments:
  - name: workspace
    description: inbox ingest of the workspace (validate, move, record, quarantine, register, trigger a round)
    entrypoint: flows/ingest.py:ingest_inbox
    tags: [bliss]
    parameters:
      workspace: "{{ $BLISS_WORKSPACE }}"
      settle_seconds: 10
      round_at: 10
      round_deployment: next-round/workspace
    schedules:
      - interval: 60
    concurrency_limit:
      limit: 1
      collision_strategy: CANCEL_NEW
    work_pool:
      name: bliss

  - name: workspace
    description: the next BLiSS round of the workspace, when new scans are pending
    entrypoint: flows/ingest.py:next_round
    tags: [bliss]
    parameters:
      workspace: "{{ $BLISS_WORKSPACE }}"
    schedules:
      - cron: "0 2 * * *"
    concurrency_limit:
      limit: 1
      collision_strategy: ENQUEUE
    work_pool:
      name: bliss

"""`bootstrap`: BLiSS rounds, each a subflow, until the workspace has `rounds` rounds or nothing is pending.

Completed rounds are never redone: a bootstrap resumes after the last completed round (an interrupted round
is finished, reusing what it had computed). It also stops early when a round accepts no scan: the shape
space did not grow, so another round would start from the same space and repeat it.
"""

from __future__ import annotations

import contextlib
import time

from prefect import flow
from prefect.artifacts import create_table_artifact
from prefect.logging import get_run_logger

from bliss_core import tables
from bliss_core.config import BlissConfig
from bliss_core.locks import round_lock
from bliss_core.plan import plan_round
from bliss_core.workspace import Workspace, workspace_template
from flows._runtime import (artifact_key, completed_rounds, local_cluster_kwargs, make_task_runner, plain,
                            prepare_flow_process, resolve_template)
from flows.round import round_flow


@flow(name="bootstrap")
def bootstrap(workspace: str, rounds: int | None = None, config: dict | None = None,
              template: str | None = None) -> dict:
    """Run BLiSS rounds on a workspace until it has `rounds` rounds (default: config's `rounds`), nothing is
    pending, or a round accepts nothing. Returns {"rounds": [rows of the rounds run], "stopped": why}."""
    cfg = BlissConfig.coerce(config, template=workspace_template(Workspace.open(workspace)))  # its defaults under
    if rounds is not None:
        cfg = cfg.replace(rounds=rounds)  # validated again
    log = get_run_logger()
    prepare_flow_process()
    ws = Workspace.open(workspace)
    workspace = str(ws.root)
    template = resolve_template(template, workspace)
    done = completed_rounds(ws)
    start = (done[-1] + 1) if done else 1
    if done:
        log.info(f"{ws.root} already has {len(done)} completed round(s); continuing from round {start}")
    rows, stopped = [], f"reached the round limit ({cfg.rounds})"
    t0 = time.perf_counter()
    with round_lock(ws), _cluster(cfg) as cfg:  # one round-running process per workspace
        for number in range(start, cfg.rounds + 1):
            plan = plan_round(tables.read_table(ws.table_path("scans"), tables.SCANS),
                              tables.read_table(ws.table_path("registrations"), tables.REGISTRATIONS), number)
            if not plan.pending:
                stopped = "no scan is pending: every unregistered scan has been accepted"
                break
            run = round_flow.with_options(task_runner=make_task_runner(cfg), flow_run_name=f"round-{number}")
            row = run(workspace, number, cfg.to_dict(), template)
            rows.append(row)
            if row["n_accepted"] == 0:
                stopped = (f"round {number} accepted no scan: the shape space did not grow, so another round "
                           f"would repeat it; {row['n_pending']} scan(s) stay pending, named in "
                           f"{ws.reports_dir / f'round-{number:03d}.md'}")
                break
    history = tables.read_table(ws.table_path("rounds"), tables.ROUNDS).sort_values("round")
    create_table_artifact(table=[plain(r) for r in history.to_dict("records")], key=artifact_key(ws, "rounds"),
                          description=f"BLiSS rounds of {ws.root}")
    log.info(f"bootstrap of {ws.root} finished after {time.perf_counter() - t0:.0f} s: {stopped}; "
             f"{len(history)} round(s) in {ws.table_path('rounds')}")
    return dict(rounds=rows, stopped=stopped, n_rounds=int(len(history)))


@contextlib.contextmanager
def _cluster(cfg: BlissConfig):
    """With the Dask runner and no scheduler address: one LocalCluster for all rounds (not one per round)."""
    if cfg.task_runner != "dask" or cfg.dask_address:
        yield cfg
        return
    from distributed import LocalCluster

    with LocalCluster(**local_cluster_kwargs(cfg)) as cluster:
        yield cfg.replace(dask_address=cluster.scheduler_address)

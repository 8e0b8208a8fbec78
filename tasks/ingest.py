"""Tasks of the inbox ingest: bring the complete inbox files into the workspace, and count the scans that
wait for a round. Both take a workspace path and return small records."""

from __future__ import annotations

from prefect import task

from bliss_core import tables
from bliss_core.ingest import ingest_files, return_orphans
from bliss_core.plan import plan_round
from bliss_core.workspace import ready_inbox_files
from tasks._common import NO_CACHE_OPTIONS, logger, open_workspace, read


@task(name="ingest_inbox_files", task_run_name="ingest-inbox-files", **NO_CACHE_OPTIONS)
def ingest_inbox_files(workspace: str, settle_seconds: float, split: str = "unregistered") -> dict:
    """Validate every complete inbox file and move it into scans/ (or quarantine/ with its reason), one
    `scans` row each; files still being written stay in the inbox for a later run. Stored files without a row
    (left by an interrupted ingest) go back to the inbox first.
    Returns {"records": [one per file, as bliss_core.ingest.ingest_files], "waiting": [file names]}."""
    ws = open_workspace(workspace)
    log = logger()
    with tables.file_lock(ws.root / "ingest"):  # the lock of ingest_files: no ingest is mid-file now
        orphans = return_orphans(ws)
    for p in orphans:
        log.warning(f"{p.name} was stored but not recorded (an ingest was interrupted): back in the inbox")
    ready, waiting = ready_inbox_files(ws, settle_seconds)
    records = ingest_files(ws, ready, split=split) if ready else []
    for r in records:
        if r["status"] == "ok":
            log.info(f"{r['source']}: ingested as scan {r['scan_id']} ({r['message']})")
        else:
            log.warning(f"{r['source']}: {r['status']} ({r['reason']}): {r['message']}")
    if waiting:
        log.info(f"{len(waiting)} inbox file(s) still being written, left for the next run: "
                 f"{[p.name for p in waiting][:10]}")
    return dict(records=records, waiting=[p.name for p in waiting])


@task(name="count_pending", task_run_name="count-pending", **NO_CACHE_OPTIONS)
def count_pending(workspace: str) -> dict:
    """The scans the next round would register (`pending`), and among them the `new` ones: those no round
    has scored yet (a scan that a round scored and did not accept stays pending, but is not new).
    Returns {"next_round": n, "pending": [ids], "new": [ids]}."""
    ws = open_workspace(workspace)
    rounds = read(ws, "rounds", tables.ROUNDS)
    number = int(rounds["round"].max()) + 1 if len(rounds) else 1
    plan = plan_round(read(ws, "scans"), read(ws, "registrations"), number)
    scored = set(read(ws, "scores")["scan_id"])
    return dict(next_round=number, pending=list(plan.pending), new=[s for s in plan.pending if s not in scored])

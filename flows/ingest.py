"""`ingest`: new scan batches from a workspace's inbox, run on a schedule (`bliss serve`) or once (`bliss inbox`).

One run:
1. takes every complete inbox file (no `.part`/`.tmp`/... suffix, and unmodified for `settle_seconds`;
   files still being written stay for the next run), validates it with the ingest rules of
   bliss_core.ingest, moves it atomically into scans/ (or quarantine/ with a `.reason.txt`) and records it
   in `scans`: a file's content (sha256) is ingested once, a copy of it is quarantined as a duplicate;
2. registers the new scans with the latest completed round's model, if there is one (each gets its
   candidate file under rounds/<n>/candidates/); they stay pending for the next round;
3. triggers a round when at least `round_at` scans are new (pending, and scored by no round yet): a run of
   the `round_deployment` when one is given (what `bliss serve` does), otherwise the `next-round` flow
   inline.

Two ingests never run at once on one workspace: the run holds the workspace lock `.ingest-flow.lock` (and
`bliss serve` limits the deployment to one concurrent run).
"""

from __future__ import annotations

import hashlib

from prefect import flow, unmapped
from prefect.artifacts import create_table_artifact
from prefect.logging import get_run_logger
from prefect.task_runners import ThreadPoolTaskRunner

from bliss_core.errors import ConfigError
from bliss_core.workspace import Workspace, workspace_lock
from flows._runtime import artifact_key, completed_rounds, cpu_count, plain
from flows.bootstrap import bootstrap
from tasks import register_scan
from tasks.ingest import count_pending, ingest_inbox_files


@flow(name="ingest", task_runner=ThreadPoolTaskRunner(max_workers=cpu_count()))
def ingest_inbox(workspace: str, settle_seconds: float = 10.0, round_at: int = 10, split: str = "unregistered",
                 round_deployment: str | None = None, config: dict | None = None,
                 template: str | None = None) -> dict:
    """Ingest the inbox of `workspace` (see the module doc). round_at = 0 never triggers a round; `config` and
    `template` are those of an inline round. Returns counts, the new scan ids and whether a round was started."""
    if round_at < 0 or settle_seconds < 0:
        raise ConfigError(f"round_at and settle_seconds must be >= 0, got {round_at} and {settle_seconds}")
    log = get_run_logger()
    ws = Workspace.open(workspace)
    workspace = str(ws.root)
    with workspace_lock(ws, "ingest-flow"):
        batch = ingest_inbox_files(workspace, settle_seconds, split)
        records = batch["records"]
        new_ok = [r["scan_id"] for r in records if r["status"] == "ok"]
        registered = _register(workspace, ws, new_ok, log)
        pending = count_pending(workspace)
    by_id = {r["scan_id"]: r for r in registered}
    if records:
        create_table_artifact(
            table=[plain(dict(file=r["source"].rsplit("/", 1)[-1], scan_id=r["scan_id"], status=r["status"],
                              reason=r["reason"], message=r["message"],
                              fit_chamfer_mm=by_id.get(r["scan_id"], {}).get("fit_chamfer_mm")))
                   for r in records],
            key=artifact_key(ws, "ingest"), description=f"inbox batch of {ws.root}")
    started = None
    if round_at and len(pending["new"]) >= round_at:
        log.info(f"{len(pending['new'])} new scans pending (threshold {round_at}): starting round "
                 f"{pending['next_round']}")
        if round_deployment:
            from prefect.deployments import run_deployment

            # one run per round number and set of new scans: later ingests that find the same scans still
            # pending (the round has not scored them yet) get the same run back instead of queueing another
            key = hashlib.sha1(" ".join(pending["new"]).encode()).hexdigest()[:16]
            run = run_deployment(round_deployment, timeout=0, as_subflow=False,
                                 idempotency_key=f"round-{pending['next_round']}-{key}")
            log.info(f"round run {run.name} ({run.id}) of {round_deployment}")
            started = dict(deployment=round_deployment, flow_run_id=str(run.id))
        else:
            started = dict(result=next_round(workspace, config=config, template=template))
    quarantined = [r for r in records if r["status"] == "quarantined"]
    log.info(f"inbox of {ws.root}: {len(new_ok)} scan(s) ingested, {len(quarantined)} quarantined, "
             f"{len(batch['waiting'])} still being written; {len(pending['pending'])} pending "
             f"({len(pending['new'])} new)")
    return dict(ingested=new_ok, quarantined=[(r["source"], r["reason"]) for r in quarantined],
                skipped=[r["source"] for r in records if r["status"] == "skipped"], waiting=batch["waiting"],
                registered=[r["scan_id"] for r in registered if r["status"] == "ok"],
                n_pending=len(pending["pending"]), n_new=len(pending["new"]), round_started=started)


def _register(workspace: str, ws, scan_ids: list[str], log) -> list[dict]:
    """register_scan of each new scan with the latest completed round's model; [] when there is none.
    A scan that fails (or whose task crashes) is only logged: it stays pending, the next round retries it."""
    done = completed_rounds(ws)
    if not scan_ids:
        return []
    if not done:
        log.info(f"no completed round yet, so no model to register the {len(scan_ids)} new scan(s) with; "
                 "they are pending for the first round")
        return []
    futures = register_scan.map(unmapped(workspace), unmapped(done[-1]), scan_ids)
    out = []
    for scan_id, future in zip(scan_ids, futures):
        future.wait()
        if future.state.is_completed():
            out.append(future.result())
        else:
            log.warning(f"scan {scan_id}: registering with round {done[-1]} crashed ({future.state.message}); "
                        "it stays pending")
    ok = [r for r in out if r["status"] == "ok"]
    log.info(f"registered {len(ok)} of {len(scan_ids)} new scan(s) with the model of round {done[-1]}")
    return out


@flow(name="next-round")
def next_round(workspace: str, config: dict | None = None, template: str | None = None, min_new: int = 1) -> dict:
    """One more BLiSS round (or the end of an interrupted one) when at least `min_new` pending scans are new;
    otherwise nothing. Returns {"ran": bool, "new": n, "bootstrap": what bootstrap returned}."""
    log = get_run_logger()
    ws = Workspace.open(workspace)
    pending = count_pending(str(ws.root))
    if len(pending["new"]) < max(min_new, 1):
        log.info(f"{len(pending['new'])} new pending scan(s) (need {max(min_new, 1)}): no round to run")
        return dict(ran=False, new=len(pending["new"]), bootstrap=None)
    done = completed_rounds(ws)
    result = bootstrap(str(ws.root), rounds=(done[-1] if done else 0) + 1, config=config, template=template)
    return dict(ran=True, new=len(pending["new"]), bootstrap=result)

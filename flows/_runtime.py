"""What the flows share: the template, the task runner, the rounds of a workspace, artifacts and reports."""

from __future__ import annotations

import base64
import logging
import math
import os
import re
import sys
import threading
import time

import numpy as np

from bliss_core import tables
from bliss_core.errors import WorkspaceError
from bliss_core.config import BlissConfig, data_root
from bliss_core.round_store import RoundPaths, read_json
from bliss_core.workspace import Workspace


def resolve_template(template: str | None, workspace: str) -> str:
    """Path of the template file: `template`, or the workspace's built-in template (workspace.json; anny-7k
    without it) under the data root (built on first use)."""
    from bliss_core.template_build import resolve_template_file
    from bliss_core.workspace import Workspace, workspace_template

    return resolve_template_file(template, data_root(), workspace_template(Workspace.open(workspace)))


def prepare_flow_process() -> None:
    """The runtime setup of a process that runs rounds, once at its start (idempotent): the temporary server's
    CPU priority lowered (`yield_embedded_server_cpu`) and the completed task runs' log lines dropped
    (`quiet_task_completions`)."""
    yield_embedded_server_cpu()
    quiet_task_completions()


def make_task_runner(cfg: BlissConfig):
    """A bounded thread pool (cfg.workers threads), a process pool (cfg.workers processes), or a Dask runner
    (prefect-dask) on a LocalCluster of cfg.workers single-threaded worker processes or on the scheduler at
    cfg.dask_address."""
    if cfg.task_runner == "dask":
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError:  # pragma: no cover - prefect-dask is a dependency
            from bliss_core.errors import ConfigError

            raise ConfigError("task_runner 'dask' needs the prefect-dask package (pip install prefect-dask)") from None
        if cfg.dask_address:
            return DaskTaskRunner(address=cfg.dask_address)
        return DaskTaskRunner(cluster_kwargs=local_cluster_kwargs(cfg))
    if cfg.task_runner == "processes":
        from prefect.task_runners import ProcessPoolTaskRunner

        return ProcessPoolTaskRunner(max_workers=cfg.workers)
    from prefect.task_runners import ThreadPoolTaskRunner

    return ThreadPoolTaskRunner(max_workers=cfg.workers)


EMBEDDED_SERVER_SETTINGS = {
    "PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED": "false",  # automations (triggers and their actions)
    "PREFECT_SERVER_SERVICES_EVENT_PERSISTER_ENABLED": "false",  # the UI's event feed
    "PREFECT_API_EVENTS_STREAM_OUT_ENABLED": "false",  # live event stream to outside subscribers
    "PREFECT_SERVER_LOGS_STREAM_OUT_ENABLED": "false",  # live log stream to outside subscribers
    # the task-run recorder writes task-run states in batches of up to 100 (at least every 5 s) instead of one
    # database transaction per state event (its cost: docs/BENCHMARKS.md)
    "PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_BATCH_SIZE": "100",
    "PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_READ_BATCH_SIZE": "100",
    # and flushes a partial batch after 1 s (Prefect's default 5 s): `let_embedded_server_record` waits for it
    "PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_FLUSH_INTERVAL": "1",
}
"""Settings of Prefect's temporary local server: its services that serve only a UI, automations or outside
subscribers (none of which the temporary server has) off, and task-run states recorded in batches. Flow and task
runs, their states, logs and artifacts are still recorded (in $PREFECT_HOME/prefect.db, which a later `prefect
server start` shows), a few seconds later at most. What they cost a round: docs/BENCHMARKS.md (bm_round)."""


def configure_embedded_server() -> bool:
    """Before the first flow run of a process: with no PREFECT_API_URL (the embedded default, a temporary local
    server), switch off EMBEDDED_SERVER_SETTINGS' services (a setting already in the environment wins). With a
    Prefect server of your own nothing changes. Returns whether the embedded settings apply."""
    from prefect.settings import PREFECT_API_URL

    if PREFECT_API_URL.value():
        return False
    for name, value in EMBEDDED_SERVER_SETTINGS.items():
        os.environ.setdefault(name, value)
    return True


EMBEDDED_SERVER_NICENESS = 10
"""Scheduling priority (nice value) of the temporary server while rounds run: recording task runs costs it CPU
that, on a machine whose cores all register scans, is taken from the scans; niced, it records them in the time
the round leaves idle (its records lag a little behind)."""


def yield_embedded_server_cpu() -> None:
    """Lower the temporary local server's CPU priority (EMBEDDED_SERVER_NICENESS); a server of your own and a
    server already niced are left alone."""
    from prefect.server.api.server import SubprocessASGIServer

    process = SubprocessASGIServer().server_process
    if process is None or process.poll() is not None:
        return
    try:
        if os.getpriority(os.PRIO_PROCESS, process.pid) < EMBEDDED_SERVER_NICENESS:
            os.setpriority(os.PRIO_PROCESS, process.pid, EMBEDDED_SERVER_NICENESS)
    except OSError:  # not ours to change (or gone): leave it
        pass


def let_embedded_server_record(timeout_s: float = 120.0) -> None:
    """Before a process that ran flows on the temporary local server exits (which stops the server): wait until
    its task-run recorder has written the task runs' last states, i.e. until the number of task runs in a final
    state stays the same over two of its flush intervals (at most `timeout_s`). Stopped with events queued, the
    recorder's last flush is cancelled: those task runs stay "Running" in the UI and a traceback ("Error flushing
    N events") ends the output. Niced while the round ran (`yield_embedded_server_cpu`), the server may lag by
    hundreds of events. A server of your own, or none started, is not waited for."""
    if "prefect.server.api.server" not in sys.modules:
        return  # no temporary server was started in this process
    from prefect.client.orchestration import get_client
    from prefect.server.api.server import SubprocessASGIServer
    from prefect.settings import get_current_settings

    process = SubprocessASGIServer().server_process
    if process is None or process.poll() is not None:
        return
    interval = get_current_settings().server.services.task_run_recorder.flush_interval + 0.5
    final = {"task_runs": {"state": {"type": {"any_": ["COMPLETED", "FAILED", "CRASHED", "CANCELLED"]}}}}
    deadline, counts = time.monotonic() + timeout_s, []
    with get_client(sync_client=True) as client:
        while True:
            counts.append(client.request("POST", "/task_runs/count", json=final).json())
            if (len(counts) >= 3 and len(set(counts[-3:])) == 1) or time.monotonic() > deadline:
                return
            time.sleep(interval)


class _DropTaskCompletions(logging.Filter):
    """Drops the "Finished in state Completed()" line Prefect logs for every completed task run (a task run
    that fails logs it at ERROR, which passes)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.levelno == logging.INFO and str(record.msg).startswith("Finished in state"))


def quiet_task_completions() -> None:
    """Leave the completed task runs' lines out of the logs: a round has hundreds of them and formatting and
    shipping each took a third of Prefect's time per task run, in the threads that register the scans. Their
    states are still recorded (the UI shows every task run); the round logs its progress instead (Progress)."""
    task_runs = logging.getLogger("prefect.task_runs")
    if not any(isinstance(f, _DropTaskCompletions) for f in task_runs.filters):
        task_runs.addFilter(_DropTaskCompletions())


def current_api_url() -> str | None:
    """The Prefect API this process talks to: PREFECT_API_URL, or the temporary local server's URL."""
    from prefect.settings import PREFECT_API_URL

    url = PREFECT_API_URL.value()
    if url:
        return url
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    return server.api_url if server.running else None


def local_cluster_kwargs(cfg: BlissConfig) -> dict:
    """A Dask LocalCluster of cfg.workers single-threaded processes whose tasks report to this process's
    Prefect API (without it each worker would start a temporary server of its own)."""
    import logging

    env = {"OMP_NUM_THREADS": str(cfg.torch_threads), "OPENBLAS_NUM_THREADS": str(cfg.torch_threads)}
    url = current_api_url()
    if url:
        env["PREFECT_API_URL"] = url
    return dict(n_workers=cfg.workers, threads_per_worker=1, processes=True, dashboard_address=None, env=env,
                silence_logs=logging.ERROR)


def completed_rounds(ws: Workspace) -> list[int]:
    """Round numbers with a `rounds` row and a round.json marked complete, ascending."""
    rows = tables.read_table(ws.table_path("rounds"), tables.ROUNDS)
    done = []
    for r in sorted(int(x) for x in rows["round"]):
        info = read_json(RoundPaths(ws.rounds_dir, r).info)
        if info and info.get("status") == "complete":
            done.append(r)
    return done


def latest_round(ws: Workspace, number: int | None = None) -> int:
    """`number` if it is a completed round, else the latest completed round; WorkspaceError when none."""
    done = completed_rounds(ws)
    if number is not None:
        if number not in done:
            raise WorkspaceError(f"round {number} of {ws.root} is not complete (completed rounds: "
                                 f"{done or 'none'}); run `bliss bootstrap` first")
        return number
    if not done:
        raise WorkspaceError(f"{ws.root} has no completed round yet, so there is no trained model; "
                             "run `bliss bootstrap WORKSPACE` first")
    return done[-1]


def artifact_key(ws: Workspace, *parts) -> str:
    """A Prefect artifact key (lowercase letters, digits, dashes) naming the workspace and the artifact."""
    slug = re.sub(r"[^a-z0-9]+", "-", ws.root.name.lower()).strip("-") or "workspace"
    return "-".join([slug, *(re.sub(r"[^a-z0-9]+", "-", str(p).lower()).strip("-") for p in parts)])


def plain(value):
    """numpy scalars and NaN -> plain Python numbers / None (what artifacts and JSON take)."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def png_data_url(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode()


class Progress:
    """A Prefect progress artifact updated, and a log line written, as work items finish: at every `percent` %
    of the total and at the end (each update is a call to the API, so not one per item)."""

    def __init__(self, key: str, total: int, description: str, percent: float = 5.0):
        from prefect.artifacts import create_progress_artifact

        self.total, self.done, self.description = max(total, 1), 0, description
        self.every = max(1, math.ceil(self.total * percent / 100))  # items between updates
        self._shown = 0
        self._lock = threading.Lock()
        self.id = create_progress_artifact(progress=0.0, key=key, description=description)

    def step(self, n: int = 1) -> None:
        from prefect.artifacts import update_progress_artifact

        from tasks import run_logger

        with self._lock:
            self.done += n
            if self.done >= self.total or self.done - self._shown >= self.every:
                self._shown = self.done
                text = f"{self.description}: {self.done} of {self.total}"
                update_progress_artifact(self.id, progress=100.0 * self.done / self.total, description=text)
                run_logger().info(text)


def cpu_count() -> int:
    return os.cpu_count() or 1

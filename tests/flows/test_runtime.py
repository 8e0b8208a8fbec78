"""What the flows share (flows/_runtime.py): the embedded server's settings and the progress artifact."""

import logging
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from flows._runtime import (EMBEDDED_SERVER_NICENESS, EMBEDDED_SERVER_SETTINGS, Progress, configure_embedded_server,
                            quiet_task_completions,
                            yield_embedded_server_cpu)


@pytest.fixture
def clean_env(monkeypatch):
    for name in EMBEDDED_SERVER_SETTINGS:
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def test_embedded_default_switches_off_the_ui_only_services(clean_env):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    clean_env.setenv("PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED", "true")  # the user's own choice wins
    with temporary_settings(restore_defaults={PREFECT_API_URL}):
        assert PREFECT_API_URL.value() is None
        assert configure_embedded_server() is True
    assert os.environ["PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED"] == "true"
    for name, value in EMBEDDED_SERVER_SETTINGS.items():
        if name != "PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED":
            assert os.environ[name] == value
    from prefect.settings import Settings

    settings = Settings()  # what the temporary server, started after this, reads from the environment
    assert not settings.server.services.event_persister.enabled
    assert settings.server.services.triggers.enabled  # the user's choice
    assert settings.server.services.task_run_recorder.batch_size == 100
    assert settings.server.services.task_run_recorder.read_batch_size == 100


def test_a_server_of_ones_own_is_left_as_it_is(prefect_harness, clean_env):  # noqa: ARG001 - sets PREFECT_API_URL
    assert configure_embedded_server() is False
    assert not any(name in os.environ for name in EMBEDDED_SERVER_SETTINGS)


def test_the_temporary_server_yields_the_cpu_to_the_round(prefect_harness):  # noqa: ARG001 - starts the server
    from prefect.server.api.server import SubprocessASGIServer

    pid = SubprocessASGIServer().server_process.pid  # the harness registers its server as the default one
    yield_embedded_server_cpu()
    assert os.getpriority(os.PRIO_PROCESS, pid) >= EMBEDDED_SERVER_NICENESS
    yield_embedded_server_cpu()  # idempotent
    assert os.getpriority(os.PRIO_PROCESS, pid) >= EMBEDDED_SERVER_NICENESS


def test_progress_updates_every_five_percent_and_ends_at_100(prefect_harness, monkeypatch, caplog):  # noqa: ARG001
    import prefect.artifacts
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactCollectionFilter, ArtifactCollectionFilterKey

    calls = []
    real = prefect.artifacts.update_progress_artifact

    def recorded(artifact_id, progress, **kwargs):  # the real update, counted
        calls.append(progress)
        return real(artifact_id, progress=progress, **kwargs)

    monkeypatch.setattr(prefect.artifacts, "update_progress_artifact", recorded)
    progress = Progress("runtime-test-progress", 130, "scans registered")
    with caplog.at_level(logging.INFO, logger="bliss"):
        for _ in range(130):
            progress.step()
    assert progress.every == 7 and len(calls) == 19  # at 7, 14, ..., 126, then the end
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("scans registered")]
    assert len(lines) == 19 and lines[0] == "scans registered: 7 of 130" and lines[-1] == "scans registered: 130 of 130"
    assert calls[-1] == 100.0 and calls == sorted(calls)
    with get_client(sync_client=True) as client:
        found = client.read_latest_artifacts(artifact_filter=ArtifactCollectionFilter(
            key=ArtifactCollectionFilterKey(any_=["runtime-test-progress"])))
    assert len(found) == 1 and float(found[0].data) == 100.0


def test_completed_task_runs_log_no_line_but_failures_and_task_messages_do(prefect_harness, caplog):  # noqa: ARG001
    from prefect import flow, task

    @task(task_run_name="ok-{i}")
    def ok(i):
        from prefect.logging import get_run_logger

        get_run_logger().info(f"task message {i}")
        return i

    @task(task_run_name="boom")
    def boom():
        raise ValueError("boom")

    @flow
    def both():
        quiet_task_completions()
        quiet_task_completions()  # once is enough: a second call adds nothing
        ok(1)
        boom(return_state=True)

    with caplog.at_level(logging.INFO):
        both()
    messages = [(r.name, r.levelno, r.getMessage()) for r in caplog.records]
    task_lines = [m for m in messages if m[0] == "prefect.task_runs"]
    assert ("prefect.task_runs", logging.INFO, "task message 1") in task_lines
    assert not [m for m in task_lines if m[2].startswith("Finished in state Completed")]
    assert [m for m in task_lines if m[1] == logging.ERROR and m[2].startswith("Finished in state Failed")]
    assert sum(type(f).__name__ == "_DropTaskCompletions" for f in logging.getLogger("prefect.task_runs").filters) == 1


EMBEDDED_RUN = """
import time
from prefect import flow, task
from prefect.task_runners import ThreadPoolTaskRunner
from flows._runtime import configure_embedded_server, let_embedded_server_record, yield_embedded_server_cpu

configure_embedded_server()

@task
def burn(x):  # 50 ms of CPU, like a (short) scan
    t = time.process_time()
    while time.process_time() - t < 0.05:
        pass
    return x

@flow(task_runner=ThreadPoolTaskRunner(max_workers=4))
def burns(n):
    yield_embedded_server_cpu()  # as a round does
    return len([f.result() for f in burn.map(range(n))])

assert burns(300) == 300
let_embedded_server_record()
"""


def test_the_temporary_server_records_every_task_run_before_the_process_exits(tmp_path):
    """A round's process keeps the CPU busy and the temporary server niced, so the server's task-run recorder lags
    behind; a process that exits right after its flow stops the server with events queued (measured without
    the wait, at Prefect's 5 s flush interval: 102 of these 300 task runs recorded, and a traceback).
    `let_embedded_server_record`, which `bliss` calls on exit, waits for it: all 300 task runs are in the
    database as completed and no flush error is printed."""
    home = tmp_path / "prefect"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false",
               PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="300", PYTHONPATH=str(Path(__file__).parents[2]))
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]  # the round's workers
    try:
        run = subprocess.run([sys.executable, "-c", EMBEDDED_RUN], env=env, capture_output=True, text=True,
                             timeout=600)
    finally:
        for hog in hogs:
            hog.kill()
    assert run.returncode == 0, run.stderr[-3000:]
    with sqlite3.connect(home / "prefect.db") as db:
        states = dict(db.execute("select state_type, count(*) from task_run group by state_type").fetchall())
    assert states == {"COMPLETED": 300} and "Error flushing" not in run.stderr

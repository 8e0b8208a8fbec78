"""What the flows share (flows/_runtime.py): the embedded server's settings and the progress artifact."""

import logging
import os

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

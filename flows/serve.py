"""The deployments of a workspace, served by `bliss serve` (one long-running process, no work pool):

- `ingest/<name>`: the inbox ingest (flows/ingest.py) every `interval_s` seconds, at most one run at a time
  (a run that would overlap another is cancelled);
- `next-round/<name>`: one more BLiSS round on the cron `cron` (none: only when the ingest triggers it, or
  by hand from the UI), at most one run at a time (a second one waits).

Each run is a fresh subprocess of this process, reporting to the Prefect server at PREFECT_API_URL. SIGTERM
or Ctrl-C stops serving: schedules are paused and in-flight runs cancelled (a cancelled round resumes where
it stopped on its next run; an ingest records each file as it moves it). Teams with work pools use
prefect.yaml instead (the same flows and parameters).
"""

from __future__ import annotations

import re
import signal
from datetime import timedelta

from bliss_core.errors import ConfigError

DEFAULT_INTERVAL_S = 60.0
DEFAULT_CRON = "0 2 * * *"  # nightly at 02:00 (server time zone UTC)


def deployment_name(workspace_root) -> str:
    """The default deployment name of a workspace: its folder name, lowercase, dashes for the rest."""
    from pathlib import Path

    return re.sub(r"[^a-z0-9]+", "-", Path(workspace_root).name.lower()).strip("-") or "workspace"


def build_deployments(workspace: str, *, name: str, interval_s: float = DEFAULT_INTERVAL_S,
                      cron: str | None = DEFAULT_CRON, settle_seconds: float = 10.0, round_at: int = 10,
                      config: dict | None = None, template: str | None = None) -> list:
    """The two RunnerDeployments (ingest, next-round) of a workspace; nothing is sent to the server yet."""
    from prefect.client.schemas.objects import ConcurrencyLimitConfig, ConcurrencyLimitStrategy
    from prefect.types.entrypoint import EntrypointType

    from flows.ingest import ingest_inbox, next_round

    if interval_s <= 0:
        raise ConfigError(f"the ingest interval must be > 0 seconds, got {interval_s}")
    if cron is not None:
        _check_cron(cron)
    round_params = dict(workspace=workspace, config=config, template=template)
    common = dict(entrypoint_type=EntrypointType.MODULE_PATH, tags=["bliss"])
    ingest = ingest_inbox.to_deployment(
        name, interval=timedelta(seconds=interval_s), description=f"inbox ingest of {workspace}",
        parameters=dict(workspace=workspace, settle_seconds=settle_seconds, round_at=round_at,
                        round_deployment=f"next-round/{name}", config=config, template=template),
        concurrency_limit=ConcurrencyLimitConfig(limit=1, collision_strategy=ConcurrencyLimitStrategy.CANCEL_NEW),
        **common)
    rnd = next_round.to_deployment(
        name, cron=cron, description=f"the next BLiSS round of {workspace}", parameters=round_params,
        concurrency_limit=ConcurrencyLimitConfig(limit=1, collision_strategy=ConcurrencyLimitStrategy.ENQUEUE),
        **common)
    return [ingest, rnd]


def serve_workspace(workspace: str, **kwargs) -> None:
    """Serve the deployments of `build_deployments` until SIGTERM / Ctrl-C (see the module doc)."""
    from prefect import serve
    from prefect.settings import PREFECT_API_URL

    if not PREFECT_API_URL.value():
        raise ConfigError("bliss serve needs a Prefect server: start one with `bliss server` and set "
                          "PREFECT_API_URL=http://127.0.0.1:4200/api (and PREFECT_API_AUTH_STRING if it uses auth)")
    # until the runner installs its own SIGTERM handler (once it has started), SIGTERM exits quietly
    signal.signal(signal.SIGTERM, _exit_quietly)
    serve(*build_deployments(workspace, **kwargs), pause_on_shutdown=True)


def _exit_quietly(*_):
    raise SystemExit(0)


def _check_cron(cron: str) -> None:
    from prefect.client.schemas.schedules import CronSchedule

    try:
        CronSchedule(cron=cron)
    except ValueError:
        raise ConfigError(f"cron schedule {cron!r} is not valid; use five fields, e.g. '0 2 * * *' (02:00 daily)") from None


"""docker-compose.yml, the Dockerfile and prefect.yaml, checked without a Docker engine: parsed, every
service's image, command, environment and volumes checked against what it needs, every command parsed by
the program that runs it, and the commands run natively (`bliss server` / `bliss serve` in test_server.py
and test_serve.py; the Dask scheduler and worker here; `prefect deploy` of prefect.yaml here)."""

from __future__ import annotations

import importlib
import inspect
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import pytest
import yaml

from bliss_cli import build_parser, server_env
from tests.conftest import PROJECT
from tests.ops.conftest import base_env, free_port, stop_process

COMPOSE = yaml.safe_load((PROJECT / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
VENV_BIN = Path(sys.executable).parent


def expand(value: str) -> str:
    """Compose's ${VAR:-default} interpolation, with every variable unset (the defaults)."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", str(value))


def env_of(service: str) -> dict:
    return {k: expand(v) for k, v in (SERVICES[service].get("environment") or {}).items()}


def bliss_args(service: str):
    command = SERVICES[service]["command"]
    assert command[0] == "bliss", command
    return build_parser().parse_args(command[1:])  # exits (fails the test) on a bad flag


def test_services_images_and_volumes():
    assert set(SERVICES) == {"postgres", "prefect-server", "workspace-init", "pipeline", "dask-scheduler",
                             "dask-worker"}
    built = [n for n, s in SERVICES.items() if "build" in s]
    assert built == ["prefect-server"] and SERVICES["prefect-server"]["build"] == "."
    image = SERVICES["prefect-server"]["image"]  # the Dockerfile's image, built once, used by every bliss service
    assert {n for n, s in SERVICES.items() if s["image"] == image} == set(SERVICES) - {"postgres"}
    assert SERVICES["postgres"]["image"].startswith("postgres:")
    assert set(COMPOSE["volumes"]) == {"postgres-data", "bliss-data"}
    assert "postgres-data:/var/lib/postgresql/data" in SERVICES["postgres"]["volumes"]
    for name in ("workspace-init", "pipeline", "dask-worker"):  # who reads or writes the workspace
        assert "bliss-data:/app/data" in SERVICES[name]["volumes"], name


def test_postgres_and_the_server_agree():
    pg = env_of("postgres")
    assert "pg_isready" in " ".join(SERVICES["postgres"]["healthcheck"]["test"])
    args = bliss_args("prefect-server")
    assert args.command == "server" and args.host == "0.0.0.0"
    env = env_of("prefect-server")
    url = urlparse(env["PREFECT_API_DATABASE_CONNECTION_URL"])
    assert url.scheme == "postgresql+asyncpg" and url.hostname == "postgres" and url.port == 5432
    assert (url.username, url.password, url.path) == (pg["POSTGRES_USER"], pg["POSTGRES_PASSWORD"],
                                                      "/" + pg["POSTGRES_DB"])
    # what `bliss server` makes of it: listening beyond loopback, so the auth string is required and present
    settings = server_env(args.host, args.port, env["PREFECT_API_DATABASE_CONNECTION_URL"],
                          env["PREFECT_SERVER_API_AUTH_STRING"], env["PREFECT_UI_API_URL"])
    assert settings["PREFECT_SERVER_API_AUTH_STRING"] == env["PREFECT_SERVER_API_AUTH_STRING"]
    assert SERVICES["prefect-server"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert f"{args.port}:{args.port}" in SERVICES["prefect-server"]["ports"]
    assert "/api/health" in " ".join(SERVICES["prefect-server"]["healthcheck"]["test"])


def test_the_pipeline_serves_the_workspace_through_the_server_and_dask():
    server = bliss_args("prefect-server")
    init, serve = bliss_args("workspace-init"), bliss_args("pipeline")
    assert init.command == "init" and serve.command == "serve" and serve.workspace == init.workspace
    assert serve.workspace.startswith("/app/data/")  # on the shared volume
    assert SERVICES["pipeline"]["depends_on"]["workspace-init"]["condition"] == "service_completed_successfully"
    server_auth = env_of("prefect-server")["PREFECT_SERVER_API_AUTH_STRING"]
    for name in ("workspace-init", "pipeline", "dask-worker"):  # Prefect clients: tasks on workers report too
        env = env_of(name)
        assert env["PREFECT_API_URL"] == f"http://prefect-server:{server.port}/api", name
        assert env["PREFECT_API_AUTH_STRING"] == server_auth, name
        assert env["ANNY_CACHE_DIR"].startswith("/app/data/"), name
    scheduler = SERVICES["dask-scheduler"]["command"]
    assert scheduler[:2] == ["dask", "scheduler"]
    port = scheduler[scheduler.index("--port") + 1]
    assert serve.dask == f"tcp://dask-scheduler:{port}"
    worker = SERVICES["dask-worker"]["command"]
    assert worker[:3] == ["dask", "worker", f"tcp://dask-scheduler:{port}"]
    assert worker[worker.index("--nthreads") + 1] == "1"  # one thread per worker process, like LocalCluster


def test_the_dask_commands_run_natively():
    """The compose file's scheduler and worker commands, on this machine (local ports, no dashboard)."""
    from distributed import Client

    port = free_port()
    sched_cmd = SERVICES["dask-scheduler"]["command"]
    sched_cmd = [str(VENV_BIN / "dask"), *sched_cmd[1:]]
    sched_cmd[sched_cmd.index("--port") + 1] = str(port)
    sched_cmd[sched_cmd.index("--dashboard-address") + 1] = "127.0.0.1:0"
    worker_cmd = [str(VENV_BIN / "dask"), *SERVICES["dask-worker"]["command"][1:]]
    worker_cmd[2] = f"tcp://127.0.0.1:{port}"
    env = base_env()
    sched = subprocess.Popen(sched_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = None
    try:
        time.sleep(1.0)
        worker = subprocess.Popen(worker_cmd, env=env, cwd=PROJECT, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        with Client(f"tcp://127.0.0.1:{port}", timeout=60) as client:
            client.wait_for_workers(1, timeout=90)
            info = client.scheduler_info()["workers"]
            assert len(info) == 1 and next(iter(info.values()))["nthreads"] == 1
            assert client.submit(sum, [1, 2, 3]).result(timeout=60) == 6
    finally:
        for p in (worker, sched):
            if p is not None:
                stop_process(p, timeout=30)


def test_dockerfile_installs_exactly_the_readme_setup():
    lines = [ln.strip() for ln in (PROJECT / "Dockerfile").read_text().splitlines()
             if ln.strip() and not ln.strip().startswith("#")]
    assert lines[0].startswith("FROM python:3.11")
    runs = [ln[4:] for ln in lines if ln.startswith("RUN ")]
    assert len(runs) == 1 and shlex.split(runs[0])[0] == "./run.sh" and shlex.split(runs[0])[1] == "setup"
    assert not any(w in runs[0] for w in ("pip install", "apt-get install"))  # nothing beside run.sh's setup
    assert "setup) setup ;;" in (PROJECT / "run.sh").read_text()  # the setup the README's commands run
    assert any(ln.startswith("ENV PATH=/app/.venv/bin:") for ln in lines)
    ignored = (PROJECT / ".dockerignore").read_text().split()
    assert ".venv" in ignored and "data/*" in ignored  # the local venv and data never enter the image


def _prefect_yaml() -> list[dict]:
    return yaml.safe_load((PROJECT / "prefect.yaml").read_text())["deployments"]


def _flow_of(entrypoint: str):
    path, name = entrypoint.split(":")
    return getattr(importlib.import_module(path.removesuffix(".py").replace("/", ".")), name)


def test_prefect_yaml_declares_the_served_deployments():
    from flows.serve import build_deployments

    deployments = _prefect_yaml()
    flows = [_flow_of(d["entrypoint"]) for d in deployments]
    served = build_deployments("/ws", name="workspace", cron="0 2 * * *")
    assert [f.name for f in flows] == [d.flow_name for d in served] == ["ingest", "next-round"]
    for d, flow, s in zip(deployments, flows, served):
        inspect.signature(flow.fn).bind(**d["parameters"])  # every parameter is one the flow takes
        assert d["concurrency_limit"]["limit"] == s.concurrency_limit == 1
        assert d["concurrency_limit"]["collision_strategy"] == s.concurrency_options.collision_strategy.value
        assert set(d["parameters"]) <= set(s.parameters)
    assert deployments[0]["parameters"]["round_deployment"] == f"next-round/{deployments[1]['name']}"
    assert deployments[0]["schedules"][0]["interval"] == 60 and deployments[1]["schedules"][0]["cron"] == "0 2 * * *"


def test_prefect_deploy_registers_them_on_a_server(ops_server, tmp_path):
    env = ops_server.client_env(BLISS_WORKSPACE=str(tmp_path / "ws"))
    prefect = str(VENV_BIN / "prefect")
    for cmd in ([prefect, "work-pool", "create", "bliss", "--type", "process", "--overwrite"],
                [prefect, "--no-prompt", "deploy", "--all"]):
        run = subprocess.run(cmd, env=env, cwd=PROJECT, capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    with ops_server.client() as c:
        ingest = c.get("/deployments/name/ingest/workspace").json()
        rnd = c.get("/deployments/name/next-round/workspace").json()
    assert ingest["parameters"]["workspace"] == str(tmp_path / "ws") and ingest["work_pool_name"] == "bliss"
    assert ingest["concurrency_options"]["collision_strategy"] == "CANCEL_NEW"
    assert [s["schedule"]["interval"] for s in ingest["schedules"]] == [60.0]
    assert [s["schedule"]["cron"] for s in rnd["schedules"]] == ["0 2 * * *"]


def test_serve_settings_are_validated():
    from bliss_core.errors import ConfigError
    from flows.serve import build_deployments, deployment_name

    with pytest.raises(ConfigError, match="cron schedule 'every night' is not valid"):
        build_deployments("/ws", name="ws", cron="every night")
    with pytest.raises(ConfigError, match="interval must be > 0"):
        build_deployments("/ws", name="ws", interval_s=0)
    ingest, rnd = build_deployments("/ws", name="ws", cron=None, round_at=3)
    assert rnd.schedules in (None, []) and ingest.parameters["round_at"] == 3
    assert ingest.parameters["round_deployment"] == "next-round/ws"
    assert deployment_name("/data/Team Scans 2026") == "team-scans-2026"

"""Operations tests: real Prefect servers (`bliss server` in a subprocess, on a free port, with its own
PREFECT_HOME), `bliss serve` in a subprocess, the UI in headless Chromium.

Nothing here changes this process's environment or Prefect settings: every Prefect client runs in a
subprocess with an explicit environment, and this process talks to the servers over plain HTTP. So these
tests neither use nor disturb the session-wide test harness of tests/flows.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import PROJECT

_ENTRY = Path(sys.executable).with_name("bliss")  # the `bliss` script of the venv, as docker-compose runs it
BLISS = [str(_ENTRY)] if _ENTRY.is_file() else [sys.executable, str(PROJECT / "bliss_cli.py")]
OPS_CONFIG = dict(k=8, max_workers=2, evaluate_rounds=False,
                  fit=dict(fine_points=5000, fine_iterations=5),
                  njf=dict(width=32, depth=2, code_width=32, n_scan_points=256, n_shape_points=256, epochs=3))
"""A round small enough for the tiny preset and CI on two cores (no evaluation of the held-out scans)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def base_env(**extra) -> dict:
    """The environment of a `bliss` subprocess: this one's, minus any Prefect settings (so that neither the
    flow tests' harness nor a user's profile leaks in), plus run.sh's settings and `extra`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(ANNY_CACHE_DIR=os.environ["ANNY_CACHE_DIR"], WARP_CACHE_PATH=os.environ["WARP_CACHE_PATH"],
               PREFECT_SERVER_ANALYTICS_ENABLED="false", DO_NOT_TRACK="1", OMP_NUM_THREADS="1",
               PYTHONPATH=str(PROJECT))
    env.update({k: str(v) for k, v in extra.items()})
    return env


class Server:
    """`bliss server ARGS` in a subprocess, with a fresh PREFECT_HOME; stopped with SIGTERM."""

    def __init__(self, *args: str, auth: str | None = None, env: dict | None = None):
        self.port = free_port()
        self.home = tempfile.mkdtemp(prefix="bliss-ops-prefect-")
        self.auth = auth
        self.log_path = Path(self.home) / "server.log"
        cmd = [*BLISS, "server", "--port", str(self.port), *args]
        self.proc = subprocess.Popen(cmd, env=base_env(PREFECT_HOME=self.home, **(env or {})), cwd=PROJECT,
                                     stdout=open(self.log_path, "w"), stderr=subprocess.STDOUT)
        self.url = f"http://127.0.0.1:{self.port}"
        self.api_url = f"{self.url}/api"
        self.wait_ready()

    def client(self, auth: tuple | None | str = "default") -> httpx.Client:
        if auth == "default":
            auth = tuple(self.auth.split(":", 1)) if self.auth else None
        return httpx.Client(base_url=self.api_url, auth=auth, timeout=30)

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"bliss server exited with {self.proc.returncode}: {self.log()[-3000:]}")
            try:
                with self.client() as c:
                    if c.get("/health").status_code == 200 and c.get("/version").status_code == 200:
                        return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise TimeoutError(f"bliss server not ready after {timeout} s: {self.log()[-3000:]}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def client_env(self, **extra) -> dict:
        """Environment of a Prefect client of this server (its own PREFECT_HOME)."""
        env = dict(PREFECT_API_URL=self.api_url, PREFECT_HOME=tempfile.mkdtemp(prefix="client-", dir=self.home))
        if self.auth:
            env["PREFECT_API_AUTH_STRING"] = self.auth
        return base_env(**{**env, **extra})

    def flow_runs(self, **flow_run_filter) -> list[dict]:
        with self.client() as c:
            r = c.post("/flow_runs/filter", json=dict(flow_runs=flow_run_filter, limit=200))
            r.raise_for_status()
            return r.json()

    def stop(self) -> None:
        stop_process(self.proc)
        shutil.rmtree(self.home, ignore_errors=True)


def stop_process(proc: subprocess.Popen, timeout: float = 60.0) -> int:
    """SIGTERM, then SIGKILL after `timeout` s; returns the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def wait_until(predicate, timeout: float, what: str, interval: float = 0.5, on_wait=None):
    """Poll `predicate()` until truthy (returns it); `on_wait()` runs between polls."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if on_wait:
            on_wait()
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="session")
def ops_server():
    """One local Prefect server (loopback, SQLite, no auth) for the served-ingest and UI tests."""
    server = Server()
    yield server
    server.stop()


@pytest.fixture(scope="session")
def ops_config_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ops-config") / "config.json"
    path.write_text(json.dumps(OPS_CONFIG))
    return path

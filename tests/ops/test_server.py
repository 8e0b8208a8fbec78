"""`bliss server`: its settings, basic auth whenever it listens beyond loopback, and PostgreSQL.

The secured server listens on 0.0.0.0 with an auth string and, where Debian's PostgreSQL is installed
(./run.sh test installs it), keeps its database in a throwaway PostgreSQL cluster started for this module.
"""

from __future__ import annotations

import asyncio
import glob
import os
import pwd
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from bliss_core.errors import ConfigError
from bliss_cli import mask_password, server_env
from flows._server import _wrap_ui, send_pages_to_v2
from tests.conftest import PROJECT
from tests.ops.conftest import BLISS, Server, base_env, free_port

AUTH = "bliss:a-test-secret"


def test_server_settings():
    env = server_env("127.0.0.1", 4300)
    assert env["PREFECT_SERVER_API_HOST"] == "127.0.0.1" and env["PREFECT_SERVER_API_PORT"] == "4300"
    assert env["PREFECT_UI_API_URL"] == "http://127.0.0.1:4300/api"
    assert "PREFECT_SERVER_API_AUTH_STRING" not in env and "PREFECT_API_DATABASE_CONNECTION_URL" not in env
    assert env["PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT"] == "false"  # no "Join the community" dialog
    url = "postgresql+asyncpg://prefect:pw@db:5432/prefect"
    env = server_env("0.0.0.0", 4200, database_url=url, auth=AUTH, ui_api_url="http://pipeline.example:4200/api")
    assert env["PREFECT_API_DATABASE_CONNECTION_URL"] == url and env["PREFECT_SERVER_API_AUTH_STRING"] == AUTH
    assert env["PREFECT_UI_API_URL"] == "http://pipeline.example:4200/api"
    assert mask_password(url) == "postgresql+asyncpg://prefect:***@db:5432/prefect"


@pytest.mark.parametrize("host", ["0.0.0.0", "10.1.2.3", "prefect.example.org", "::"])
def test_beyond_loopback_needs_auth(host):
    with pytest.raises(ConfigError, match="without authentication: pass --auth"):
        server_env(host, 4200)
    assert server_env(host, 4200, auth=AUTH)["PREFECT_SERVER_API_AUTH_STRING"] == AUTH


@pytest.mark.parametrize("kwargs, match", [
    (dict(auth="no-colon"), "USER:PASSWORD"),
    (dict(database_url="postgresql://u:hunter2@db/prefect"), r"postgresql\+asyncpg://"),
    (dict(port=0), "port"),
])
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ConfigError, match=match) as exc:
        server_env("127.0.0.1", **{"port": 4200, **kwargs})
    assert "hunter2" not in str(exc.value)  # a password is never printed


def test_cli_refuses_an_open_server_without_auth():
    run = subprocess.run([*BLISS, "server", "--host", "0.0.0.0", "--port", str(free_port())], env=base_env(),
                         cwd=PROJECT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "without authentication" in run.stderr


# ---- the UI: every page in V2 ------------------------------------------------------------------------------

PAGE = {"accept": "text/html,application/xhtml+xml", "sec-fetch-mode": "navigate", "sec-fetch-dest": "document"}


def _request(wrap, path: str, headers: dict | None = None, method: str = "GET", query: bytes = b"",
             root_path: str = "") -> tuple[int, str | None]:
    """(status, location) of one request to `wrap(ui)`, where the UI `ui` answers 200 to everything."""
    sent = []

    async def ui(scope, receive, send):
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ui"})

    async def receive():
        return {"type": "http.request", "body": b""}

    async def send(message):
        sent.append(message)

    scope = dict(type="http", method=method, path=root_path + path, root_path=root_path, query_string=query,
                 headers=[(k.encode(), v.encode()) for k, v in (headers or {}).items()])
    asyncio.run(wrap(ui)(scope, receive, send))
    start = sent[0]
    location = dict(start["headers"]).get(b"location")
    return start["status"], location.decode() if location else None


def test_pages_of_the_v1_ui_are_sent_to_the_same_page_of_v2():
    """Issue 16, item 11: Prefect's links (View at <ui>/runs/flow-run/<id>) and bookmarks are V1 paths; a browser
    loading one gets the same page of V2 (the UI Prefect 3.9 defaults to and 3.10 keeps), query included."""
    def app(ui):
        return send_pages_to_v2(ui, "/", "/v2")

    assert _request(app, "/runs/flow-run/abc", PAGE) == (307, "/v2/runs/flow-run/abc")
    assert _request(app, "/runs/flow-run/abc", PAGE, query=b"tab=Artifacts") == (
        307, "/v2/runs/flow-run/abc?tab=Artifacts")
    assert _request(app, "/artifacts/artifact/x", {"accept": "text/html"}) == (307, "/v2/artifacts/artifact/x")
    assert _request(app, "/", PAGE) == (307, "/v2/")
    assert _request(app, "/flows/flow/a b", PAGE) == (307, "/v2/flows/flow/a%20b")
    # what is not a V1 page load passes: V2 itself, the settings, scripts and API-style calls, other methods
    for path, headers, method in (("/v2/runs/flow-run/abc", PAGE, "GET"), ("/v2", PAGE, "GET"),
                                  ("/ui-settings", PAGE, "GET"),
                                  ("/assets/index.js", {"accept": "*/*", "sec-fetch-dest": "script"}, "GET"),
                                  ("/runs/flow-run/abc", {"accept": "application/json"}, "GET"),
                                  ("/runs/flow-run/abc", PAGE, "POST")):
        assert _request(app, path, headers, method) == (200, None), (path, headers, method)
    # a browser that chose V1 (V2's "Switch to V1 UI" sets the cookie) keeps it
    assert _request(app, "/runs/flow-run/abc", {**PAGE, "cookie": "a=1; prefect_ui_version=v1"}) == (200, None)
    assert _request(app, "/runs/flow-run/abc", {**PAGE, "cookie": "prefect_ui_version=v2"})[0] == 307
    # a UI served under a base path (PREFECT_UI_SERVE_BASE=/prefect: V1 there, V2 at /prefect/v2)
    def based(ui):
        return send_pages_to_v2(ui, "/prefect", "/prefect/v2")

    assert _request(based, "/prefect/runs/flow-run/abc", PAGE) == (307, "/prefect/v2/runs/flow-run/abc")
    assert _request(based, "/prefect", PAGE) == (307, "/prefect/v2/")
    assert _request(based, "/prefect/v2/runs", PAGE) == (200, None)
    assert _request(based, "/elsewhere", PAGE) == (200, None)
    assert _request(app, "/runs", PAGE, root_path="/proxy") == (307, "/proxy/v2/runs")


def test_a_prefect_without_the_v1_ui_is_left_alone():
    """Where Prefect no longer serves V1 beside V2 (no `_resolve_ui_base_urls`), `bliss server` changes nothing."""
    import types

    def create_ui_app(ephemeral):
        return "prefect's ui"

    server = types.SimpleNamespace(create_ui_app=create_ui_app)
    _wrap_ui(server)
    assert server.create_ui_app is create_ui_app


# ---- a real server with auth (and PostgreSQL where installed) ----------------------------------------------

def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return Path(found[-1]).parent if found else None


class Postgres:
    """A throwaway PostgreSQL cluster on a free port (as user postgres when we are root)."""

    def __init__(self, bin_dir: Path):
        self.bin, self.port = bin_dir, free_port()
        self.dir = Path(tempfile.mkdtemp(prefix="bliss-pg-"))
        self.as_user = []
        if os.geteuid() == 0:
            shutil.chown(self.dir, "postgres")
            self.as_user = ["runuser", "-u", "postgres", "--"]
        self.run("initdb", "-D", str(self.dir / "data"), "-A", "trust", "-U", "prefect")
        self.run("pg_ctl", "-D", str(self.dir / "data"), "-l", str(self.dir / "log"), "-w", "-o",
                 f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1", "start")
        self.run("createdb", "-h", "127.0.0.1", "-p", str(self.port), "-U", "prefect", "prefect")
        self.url = f"postgresql+asyncpg://prefect:unused-with-trust@127.0.0.1:{self.port}/prefect"

    def run(self, tool: str, *args: str) -> str:
        out = subprocess.run([*self.as_user, str(self.bin / tool), *args], capture_output=True, text=True,
                             timeout=120, cwd="/")
        if out.returncode:
            raise RuntimeError(f"{tool} failed: {out.stdout[-2000:]} {out.stderr[-2000:]}")
        return out.stdout

    def sql(self, query: str) -> str:
        return self.run("psql", "-h", "127.0.0.1", "-p", str(self.port), "-U", "prefect", "-d", "prefect",
                        "-At", "-c", query).strip()

    def stop(self):
        try:
            self.run("pg_ctl", "-D", str(self.dir / "data"), "-m", "fast", "-w", "stop")
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)


def _postgres_usable() -> bool:
    if _pg_bin() is None:
        return False
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return False
    return True


@pytest.fixture(scope="module")
def postgres():
    if not _postgres_usable():
        yield None
        return
    pg = Postgres(_pg_bin())
    yield pg
    pg.stop()


@pytest.fixture(scope="module")
def secured(postgres):
    """`bliss server --host 0.0.0.0 --auth-file FILE`, on PostgreSQL where it is installed."""
    auth_file = Path(tempfile.mkdtemp(prefix="bliss-auth-")) / "auth"
    auth_file.write_text(AUTH + "\n")
    auth_file.chmod(0o600)
    args = ["--host", "0.0.0.0", "--auth-file", str(auth_file)]
    if postgres is not None:
        args += ["--database-url", postgres.url]
    server = Server(*args, auth=AUTH)
    yield server
    server.stop()


def test_requests_without_credentials_are_refused(secured):
    with secured.client(auth=None) as c:
        assert c.post("/flows/filter", json={}).status_code == 401
        assert c.get("/health").status_code == 200  # the health check stays open, for orchestrators
    with secured.client(auth=("bliss", "wrong")) as c:
        assert c.post("/flows/filter", json={}).status_code == 401
    with secured.client() as c:
        assert c.post("/flows/filter", json={}).status_code == 200
    assert "basic auth on" in secured.log()


def test_only_the_probes_and_the_ui_shell_answer_without_credentials(secured):
    """Issue 16, item 7: what README says is open is what is open; the secret is not on any command line."""
    import httpx

    with httpx.Client(base_url=secured.url, timeout=30) as c:
        for path in ("/docs", "/redoc", "/openapi.json", "/api/docs", "/api/redoc", "/api/openapi.json",
                     "/api/flows/filter"):
            assert c.get(path).status_code == 401, path
        assert c.get("/api/health").status_code == 200 and c.get("/api/ready").status_code == 200  # probes
        settings = c.get("/ui-settings")  # the UI shell: where the API is and that it wants basic auth
        assert settings.status_code == 200 and settings.json()["auth"] == "BASIC"
        assert AUTH.split(":")[1] not in settings.text
        assert c.get("/", headers={"accept": "text/html"}, follow_redirects=True).status_code == 200
        page = c.get("/runs/flow-run/any", headers={"accept": "text/html"})  # a V1 page: sent to V2's
        assert page.status_code == 307 and page.headers["location"] == "/v2/runs/flow-run/any"
        assert c.get(page.headers["location"], headers={"accept": "text/html"}).status_code == 200
    with httpx.Client(base_url=secured.url, timeout=30, auth=tuple(AUTH.split(":", 1))) as c:
        assert c.get("/api/openapi.json").status_code == 200 and c.get("/docs").status_code == 200
    commands = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert AUTH.split(":")[1] not in commands  # --auth-file: the password never is in `ps`


def test_auth_on_the_command_line_is_warned_against(tmp_path):
    run = subprocess.run([*BLISS, "server", "--host", "0.0.0.0", "--port", "0", "--auth", AUTH], env=base_env(),
                         cwd=PROJECT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2  # port 0 refused, after the warning
    assert "--auth-file" in run.stderr and "ps" in run.stderr
    empty = tmp_path / "auth"
    empty.write_text("")
    run = subprocess.run([*BLISS, "server", "--auth-file", empty], env=base_env(), cwd=PROJECT, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 2 and "is empty" in run.stderr


def test_a_client_with_the_auth_string_runs_flows(secured):
    """A flow run from a `bliss`-style client (PREFECT_API_AUTH_STRING) reaches the secured server."""
    code = ("from prefect import flow\n"
            "@flow(name='ops-auth-check')\n"
            "def f():\n    return 42\n"
            "assert f() == 42\n")
    run = subprocess.run([sys.executable, "-c", code], env=secured.client_env(), capture_output=True, text=True,
                         timeout=300, cwd=PROJECT)
    assert run.returncode == 0, run.stderr[-3000:]
    runs = secured.flow_runs()
    assert any(r["state_type"] == "COMPLETED" for r in runs)
    denied = subprocess.run([sys.executable, "-c", code], env=secured.client_env(PREFECT_API_AUTH_STRING="x:y"),
                            capture_output=True, text=True, timeout=300, cwd=PROJECT)
    assert denied.returncode != 0 and "401" in denied.stdout + denied.stderr


def test_the_server_keeps_its_database_in_postgresql(secured, postgres):
    if postgres is None:
        pytest.skip("Debian's postgresql is not installed (apt-get install postgresql; ./run.sh test installs it)")
    assert "database postgresql+asyncpg://prefect:***@127.0.0.1" in secured.log()
    with secured.client() as c:
        r = c.post("/flows/", json=dict(name="ops-postgres-check"))
        assert r.status_code in (200, 201), r.text
    assert postgres.sql("SELECT count(*) FROM flow WHERE name = 'ops-postgres-check'") == "1"
    assert not list(Path(secured.home).glob("*.db"))  # no SQLite file beside it

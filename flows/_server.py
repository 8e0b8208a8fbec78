"""The process `bliss server` becomes: Prefect's server, as `prefect server start` runs it, with the API's
interactive documentation closed behind the same basic auth as the API, and every UI page in the V2 UI.

With basic auth (PREFECT_SERVER_API_AUTH_STRING in the environment), Prefect refuses every /api request without
the credentials except its two probes. Its documentation pages (/docs, /redoc, /openapi.json, also under /api)
describe every endpoint and need not be open: `close_docs` gives them the same check. What stays open, and why:

- /api/health and /api/ready: probes for orchestrators and load balancers (they answer `true` / ready, no data);
- the UI's static files and /ui-settings: a browser must load them to show the password prompt; they hold no
  data (the settings say where the API is and that it wants basic auth). Every figure the UI shows comes from the
  API, with the credentials the user typed.

The UI. Prefect 3.9 serves two: V1 at the UI's base (/) and V2, its default, under /v2. Only the base itself
("/") sends a browser to the default; every other page path is V1's, which shows "The V1 UI will be removed in
Prefect 3.10". Those are the paths users follow: Prefect's own links (the "View at http://HOST:PORT/runs/
flow-run/ID" line of every flow run, `prefect.utilities.urls.url_for`) and old bookmarks. `send_pages_to_v2`
redirects them to the same page of V2, whose routes are V1's under /v2, unless the browser chose V1 (the
cookie that V2's "Switch to V1 UI" sets). A Prefect without the V1 UI is left as it is.

Run as `python -m flows._server --host H --port P`; the auth string comes from the environment, never from the
command line (which `ps` shows to every user of the machine).
"""

from __future__ import annotations

import base64
import hmac
import os
import sys
from http.cookies import CookieError, SimpleCookie
from urllib.parse import quote

DOC_PATHS = frozenset({"/docs", "/redoc", "/openapi.json", "/docs/oauth2-redirect"})
CLOSED_PATHS = DOC_PATHS | {f"/api{p}" for p in DOC_PATHS}


def close_docs(app, auth: str):
    """An ASGI app: `app`, except that CLOSED_PATHS answer 401 without the basic auth credentials `auth`."""

    async def guarded(scope, receive, send):
        if scope["type"] == "http" and scope["path"] in CLOSED_PATHS and not _authorized(scope, auth):
            await send({"type": "http.response.start", "status": 401,
                        "headers": [(b"content-type", b"application/json"),
                                    (b"www-authenticate", b'Basic realm="bliss"')]})
            await send({"type": "http.response.body", "body": b'{"exception_message":"Unauthorized"}'})
            return
        await app(scope, receive, send)

    return guarded


def _authorized(scope, auth: str) -> bool:
    header = dict(scope.get("headers") or []).get(b"authorization", b"").decode("latin-1")
    scheme, _, creds = header.partition(" ")
    if scheme != "Basic":
        return False
    try:
        decoded = base64.b64decode(creds).decode("utf-8")
    except ValueError:
        return False
    return hmac.compare_digest(decoded, auth)


def send_pages_to_v2(ui_app, v1_base: str, v2_base: str, cookie: str = "prefect_ui_version"):
    """An ASGI app: `ui_app` (Prefect's UI, V1 at `v1_base`, V2 at `v2_base`), except that a browser's request
    for a page of V1 is answered 307 with the same page of V2 (path below the base and query kept), unless the
    browser's `cookie` says "v1". Requests that are not page loads (scripts, styles, /ui-settings) pass."""

    async def redirected(scope, receive, send):
        if scope["type"] == "http" and scope["method"] in ("GET", "HEAD") and _page_load(scope):
            root = scope.get("root_path", "")
            path = scope["path"].removeprefix(root) or "/"
            page = _below(path, v1_base)
            if page is not None and _below(path, v2_base) is None and not path.endswith("/ui-settings") \
                    and _cookie(scope, cookie) != "v1":
                target = root + (v2_base.rstrip("/") + page if page != "/" else v2_base.rstrip("/") + "/")
                query = scope.get("query_string", b"").decode("latin-1")
                location = quote(target, safe="/%:@!$&'()*+,;=-._~") + (f"?{query}" if query else "")
                await send({"type": "http.response.start", "status": 307,
                            "headers": [(b"location", location.encode("latin-1")), (b"content-length", b"0")]})
                await send({"type": "http.response.body", "body": b""})
                return
        await ui_app(scope, receive, send)

    return redirected


def _page_load(scope) -> bool:
    """A browser loading a page (what a click on a link or the address bar does), not a script or an API call."""
    headers = dict(scope.get("headers") or [])
    if headers.get(b"sec-fetch-mode") == b"navigate" or headers.get(b"sec-fetch-dest") in (b"document", b"iframe"):
        return True
    return b"text/html" in headers.get(b"accept", b"").lower()


def _below(path: str, base: str) -> str | None:
    """`path` relative to the UI base `base` ("/..."), or None when it is not below it."""
    base = "/" + base.strip("/") if base.strip("/") else "/"
    if base == "/":
        return path
    if path == base or path.startswith(base + "/"):
        return path[len(base):] or "/"
    return None


def _cookie(scope, name: str) -> str | None:
    raw = dict(scope.get("headers") or []).get(b"cookie", b"").decode("latin-1")
    try:
        morsel = SimpleCookie(raw).get(name)
    except CookieError:
        return None
    return morsel.value if morsel else None


def _wrap_ui(server) -> None:
    """Make Prefect's `create_ui_app` return its UI behind `send_pages_to_v2`, where this Prefect ships V1 and V2
    side by side (3.9: `_resolve_ui_base_urls` gives their bases); any other Prefect is left alone."""
    import prefect
    import prefect.settings

    resolve = getattr(server, "_resolve_ui_base_urls", None)
    cookie = getattr(server, "UI_VERSION_COOKIE_NAME", None)
    bundles = [getattr(prefect, name, None) for name in ("__ui_static_path__", "__ui_v2_static_path__")]
    if resolve is None or cookie is None or not all(b is not None and os.path.isdir(b) for b in bundles):
        return
    original = server.create_ui_app

    def create_ui_app(ephemeral: bool, *args, **kwargs):
        ui_app = original(ephemeral, *args, **kwargs)
        if ephemeral or not prefect.settings.PREFECT_UI_ENABLED.value():
            return ui_app
        v1_base, v2_base = resolve(prefect.settings.PREFECT_UI_SERVE_BASE.value())
        return send_pages_to_v2(ui_app, v1_base, v2_base, cookie)

    server.create_ui_app = create_ui_app  # create_app looks it up when it builds the app


def main(argv: list[str] | None = None) -> None:
    """`prefect server start ARGV` in this process, its UI pages sent to V2 (`send_pages_to_v2`) and its app
    wrapped by `close_docs` when auth is on."""
    import prefect.server.api.server as server

    _wrap_ui(server)
    auth = os.environ.get("PREFECT_SERVER_API_AUTH_STRING")
    if auth:
        original = server.create_app

        def create_app(*args, **kwargs):
            return close_docs(original(*args, **kwargs), auth)

        server.create_app = create_app  # prefect server start looks it up when it starts uvicorn
    from prefect.cli import app

    sys.argv = ["prefect", "server", "start", *(sys.argv[1:] if argv is None else argv)]
    sys.exit(app())


if __name__ == "__main__":
    main()

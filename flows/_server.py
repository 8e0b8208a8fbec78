"""The process `bliss server` becomes: Prefect's server, as `prefect server start` runs it, with the API's
interactive documentation closed behind the same basic auth as the API.

With basic auth (PREFECT_SERVER_API_AUTH_STRING in the environment), Prefect refuses every /api request without
the credentials except its two probes. Its documentation pages (/docs, /redoc, /openapi.json, also under /api)
describe every endpoint and need not be open: `close_docs` gives them the same check. What stays open, and why:

- /api/health and /api/ready: probes for orchestrators and load balancers (they answer `true` / ready, no data);
- the UI's static files and /ui-settings: a browser must load them to show the password prompt; they hold no
  data (the settings say where the API is and that it wants basic auth). Every figure the UI shows comes from the
  API, with the credentials the user typed.

Run as `python -m flows._server --host H --port P`; the auth string comes from the environment, never from the
command line (which `ps` shows to every user of the machine).
"""

from __future__ import annotations

import base64
import hmac
import os
import sys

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


def main(argv: list[str] | None = None) -> None:
    """`prefect server start ARGV` in this process, its app wrapped by `close_docs` when auth is on."""
    import prefect.server.api.server as server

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

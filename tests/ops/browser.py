"""Debian's Chromium, headless, driven over the DevTools protocol (CDP) from Python: open a page, click,
read its text, take a screenshot. No browser download, no Node: the `websockets` client that Prefect
depends on talks to Chromium's --remote-debugging-port. Requests to any host name are refused
(--host-resolver-rules), so only the local server at 127.0.0.1 is reached.
"""

from __future__ import annotations

import base64
import itertools
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--mute-audio",
                  "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1"]


def chromium_path() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


class Browser:
    """One headless Chromium with one page; use as a context manager."""

    def __init__(self, port: int, width: int = 1600, height: int = 1200):
        from websockets.sync.client import connect

        self.profile = tempfile.mkdtemp(prefix="bliss-chromium-")
        self.proc = subprocess.Popen(
            [chromium_path(), *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}", f"--remote-debugging-port={port}",
             f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t["type"] == "page"]
                if pages:
                    break
            except OSError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.close()
                raise RuntimeError(f"chromium did not open its DevTools port {port}")
            time.sleep(0.3)
        self.ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=64 << 20, open_timeout=30)
        self._ids = itertools.count(1)
        self.call("Page.enable")

    def call(self, method: str, **params) -> dict:
        """One CDP command; returns its result (events that arrive meanwhile are dropped)."""
        msg_id = next(self._ids)
        self.ws.send(json.dumps(dict(id=msg_id, method=method, params=params)))
        while True:
            msg = json.loads(self.ws.recv(timeout=60))
            if msg.get("id") == msg_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        return result.get("result", {}).get("value")

    def goto(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def click(self, element: str, until: str | None = None, timeout: float = 60.0) -> None:
        """Click, as a mouse does (press and release at its centre), the element that the JavaScript expression
        `element` returns, once it is on the page. UIs that act on the press (Radix tabs) see it, which an
        element.click() from script would not give them. With `until` (a JavaScript expression), click again
        until it holds, as a user would: a page still laying itself out can move the element between the
        measurement and the press."""
        done = f"({until})" if until else "false"
        deadline = time.monotonic() + timeout
        while True:
            box = self.wait_for(f"(() => {{ if ({done}) return 'done'; const e = {element}; if (!e) return null;"
                                " e.scrollIntoView({block: 'center'}); const r = e.getBoundingClientRect();"
                                " return r.width > 0 && [r.x + r.width / 2, r.y + r.height / 2]; })()",
                                max(deadline - time.monotonic(), 1.0))
            if box == "done":
                return
            self.call("Input.dispatchMouseEvent", type="mouseMoved", x=box[0], y=box[1])
            for kind in ("mousePressed", "mouseReleased"):
                self.call("Input.dispatchMouseEvent", type=kind, x=box[0], y=box[1], button="left", clickCount=1)
            if until is None:
                return
            try:
                self.wait_for(until, min(5.0, max(deadline - time.monotonic(), 0.5)))
                return
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise

    def wait_for(self, expression: str, timeout: float = 60.0):
        """Poll a JavaScript expression until it is truthy; returns its value (TimeoutError otherwise)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.evaluate(expression)
            if value:
                return value
            time.sleep(0.5)
        raise TimeoutError(f"page never satisfied {expression!r}; its text: {self.text()[:2000]!r}")

    def text(self) -> str:
        return self.evaluate("document.body ? document.body.innerText : ''") or ""

    def screenshot(self, path: Path) -> Path:
        data = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=False)["data"]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        try:
            if getattr(self, "ws", None) is not None:
                self.ws.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
            shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

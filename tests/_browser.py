"""A headless Chromium driven over the DevTools protocol, for the report tests.

``Browser(path)`` starts ``chromium --headless`` with software WebGL (SwiftShader), opens
pages, evaluates JavaScript, collects console errors and takes screenshots. Uses the
pinned ``websocket-client`` package; nothing else.

Run as a script to take a screenshot of a report's 3D view (how docs/ got its picture)::

    python tests/_browser.py OUT/report.html docs/report_3d_view.png
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import websocket

#: Executables tried in order (``FACEFIT_CHROMIUM`` first when set).
CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    configured = os.environ.get("FACEFIT_CHROMIUM")
    for name in ([configured] if configured else []) + list(CANDIDATES):
        found = shutil.which(name)
        if found:
            return found
    return None


class Browser:
    """One headless Chromium with one page; use as a context manager."""

    def __init__(self, executable: str, *, width: int = 1300, height: int = 1000,
                 timeout: float = 60.0):
        self.timeout = timeout
        self.profile = Path(tempfile.mkdtemp(prefix="facefit-chromium-"))
        self.log_path = self.profile / "stderr.log"
        self._log = open(self.log_path, "w")  # a file, so chromium never blocks on a pipe
        self.process = subprocess.Popen(
            [executable, "--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
             "--no-first-run",
             "--disable-extensions", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--remote-debugging-port=0", f"--user-data-dir={self.profile}",
             f"--window-size={width},{height}", "--hide-scrollbars", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=self._log)
        port = self._devtools_port()
        page = next(t for t in self._json(port, "list") if t["type"] == "page")
        self.ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=timeout,
                                              suppress_origin=True)
        self._ids = itertools.count(1)
        self.events: list[dict] = []
        for domain in ("Runtime", "Log", "Page"):
            self.call(f"{domain}.enable")

    def _devtools_port(self) -> int:
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            for line in self.log_path.read_text(errors="replace").splitlines():
                if "DevTools listening on ws://" in line:
                    return int(line.split("ws://", 1)[1].split("/", 1)[0].rsplit(":", 1)[1])
            if self.process.poll() is not None:
                break
            time.sleep(0.1)
        raise RuntimeError(f"chromium did not start: {self.log_path.read_text()[-2000:]}")

    @staticmethod
    def _json(port: int, what: str):
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/{what}", timeout=10) as r:
            return json.load(r)

    def call(self, method: str, **params) -> dict:
        """Send one DevTools command and return its result (events are kept)."""
        ident = next(self._ids)
        self.ws.send(json.dumps({"id": ident, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv())
            if message.get("id") == ident:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self.events.append(message)

    def evaluate(self, expression: str, *, await_promise: bool = False):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True,
                           awaitPromise=await_promise)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression[:80]}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def open(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def wait_for(self, expression: str, *, timeout: float | None = None) -> None:
        """Poll until ``expression`` is truthy; raise on timeout."""
        deadline = time.monotonic() + (timeout or self.timeout)
        while time.monotonic() < deadline:
            try:
                if self.evaluate(expression):
                    return
            except RuntimeError:
                pass  # the page is still loading
            time.sleep(0.2)
        raise TimeoutError(f"timed out waiting for {expression!r}")

    def next_frames(self, count: int = 3) -> None:
        """Let the page draw ``count`` animation frames."""
        self.evaluate(f"new Promise(r => {{ let n = {int(count)}; const f = () => --n ? "
                      "requestAnimationFrame(f) : r(true); requestAnimationFrame(f); })",
                      await_promise=True)

    def errors(self) -> list[str]:
        """Console errors, uncaught exceptions and error log entries seen so far."""
        out = []
        for event in self.events:
            method, params = event.get("method"), event.get("params", {})
            if method == "Runtime.exceptionThrown":
                out.append(json.dumps(params["exceptionDetails"])[:500])
            elif method == "Runtime.consoleAPICalled" and params["type"] in ("error", "assert"):
                out.append(" ".join(str(a.get("value", a.get("description")))
                                    for a in params["args"]))
            elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
                out.append(params["entry"]["text"])
        return out

    def screenshot(self, selector: str | None = None) -> bytes:
        """PNG of the page, or of the element matching ``selector``."""
        params = {"format": "png", "captureBeyondViewport": True}
        if selector:
            box = self.evaluate(
                f"(() => {{ const r = document.querySelector({json.dumps(selector)})"
                ".getBoundingClientRect(); "
                "return [r.left + scrollX, r.top + scrollY, r.width, r.height]; })()")
            params["clip"] = dict(zip(("x", "y", "width", "height"), box, strict=True),
                                  scale=1)
        return base64.b64decode(self.call("Page.captureScreenshot", **params)["data"])

    def close(self) -> None:
        try:
            self.ws.close()
        finally:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
            self._log.close()
            shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: True once every plotly figure of the page is drawn and the 3D view has its WebGL canvas.
REPORT_READY = (
    "(() => { const plots = [...document.querySelectorAll('.js-plotly-plot')];"
    " return plots.length > 0 && plots.every(p => p._fullLayout)"
    " && document.querySelectorAll('#view3d .gl-container canvas').length > 0; })()")


def main(argv: list[str]) -> int:
    report, out = Path(argv[0]).resolve(), Path(argv[1])
    executable = find_chromium()
    if executable is None:
        print("chromium not found", file=sys.stderr)
        return 1
    with Browser(executable) as browser:
        browser.open(report.as_uri())
        browser.wait_for(REPORT_READY)
        browser.next_frames()
        out.write_bytes(browser.screenshot("#view3d"))
        for error in browser.errors():
            print("console error:", error, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""A small DevTools-protocol driver for Debian's headless chromium (installed by scripts/setup.sh),
over the `websockets` client already pinned in requirements.txt: open a file:// page, collect its
console errors, uncaught exceptions and failed loads, evaluate JavaScript, take a screenshot."""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from websockets.sync.client import connect

CHROMIUM = "/usr/bin/chromium"


class Chromium:
    """One headless browser process (stopped by its PID on close) with one page."""

    def __init__(self, width: int = 1280, height: int = 1600, start_timeout_s: float = 30.0) -> None:
        self.profile = tempfile.mkdtemp(prefix="tread-chromium-")
        args = [
            shutil.which("chromium") or CHROMIUM,
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-extensions",
            "--mute-audio",
            "--autoplay-policy=no-user-gesture-required",
            f"--user-data-dir={self.profile}",
            "--remote-debugging-port=0",
            f"--window-size={width},{height}",
            "about:blank",
        ]
        self.log = Path(self.profile) / "stderr.log"
        with self.log.open("w") as log:  # a file, not a pipe: an unread pipe would block chromium when full
            self.process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=log)
        port_file, url, deadline = Path(self.profile) / "DevToolsActivePort", None, time.monotonic() + start_timeout_s
        while url is None and time.monotonic() < deadline and self.process.poll() is None:
            lines = port_file.read_text().split() if port_file.is_file() else []
            if len(lines) == 2:  # the port, then the browser's websocket path
                url = f"ws://127.0.0.1:{lines[0]}{lines[1]}"
            else:
                time.sleep(0.05)
        if url is None:
            tail = self.log.read_text()[-2000:]
            self.close()
            raise RuntimeError(f"chromium did not start: {tail}")
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(connect(url, max_size=2**27, open_timeout=start_timeout_s))
        self.ids = itertools.count(1)
        self.events: list[dict] = []
        target = self._send("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self._send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for method in ("Page.enable", "Runtime.enable", "Log.enable"):
            self.call(method)
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
        )

    def _send(
        self, method: str, params: dict | None = None, session: str | None = None, timeout_s: float = 30.0
    ) -> dict:
        msg_id = next(self.ids)
        msg = {"id": msg_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self.ws.send(json.dumps(msg))
        deadline = time.monotonic() + timeout_s
        while True:
            reply = json.loads(self.ws.recv(timeout=max(0.01, deadline - time.monotonic())))
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def call(self, method: str, params: dict | None = None, timeout_s: float = 30.0) -> dict:
        return self._send(method, params, self.session, timeout_s)

    def open(self, path: Path, timeout_s: float = 30.0) -> None:
        """Load a file:// page and wait for its load event."""
        start = len(self.events)
        self.call("Page.navigate", {"url": path.resolve().as_uri()})
        deadline = time.monotonic() + timeout_s
        while not any(e.get("method") == "Page.loadEventFired" for e in self.events[start:]):
            self.events.append(json.loads(self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))))

    def evaluate(self, expression: str, timeout_s: float = 30.0) -> object:
        """The value of a JavaScript expression (a promise is awaited)."""
        result = self.call(
            "Runtime.evaluate", {"expression": expression, "awaitPromise": True, "returnByValue": True}, timeout_s
        )
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression[:80]}...: {result['exceptionDetails']}")
        return result["result"].get("value")

    def errors(self) -> list[str]:
        """Console errors, uncaught exceptions and failed loads (net::ERR_...) seen so far."""
        out = []
        for e in self.events:
            method, p = e.get("method"), e.get("params", {})
            if method == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append("console: " + " ".join(str(a.get("value", a.get("description"))) for a in p.get("args", [])))
            elif method == "Runtime.exceptionThrown":
                out.append("exception: " + json.dumps(p.get("exceptionDetails", {}))[:500])
            elif method == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                entry = p["entry"]
                out.append(f"log: {entry.get('text')} {entry.get('url', '')}")
        return out

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"])

    def close(self) -> None:
        try:
            if getattr(self, "_stack", None) is not None:
                self._stack.close()
        finally:
            if self.process.poll() is None:
                self.process.terminate()
                try:
                    self.process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    self.process.kill()
                    self.process.wait()
            shutil.rmtree(self.profile, ignore_errors=True)

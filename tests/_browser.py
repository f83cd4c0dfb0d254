"""A real headless browser for tests: Debian's Chromium driven over the Chrome DevTools
Protocol on a pipe (``--remote-debugging-pipe``: JSON messages ending in NUL on fds 3 and 4),
with nothing but the standard library: no driver binary, no websocket client.

The README's test command installs Chromium (``apt-get install -y chromium`` where it is
missing); :func:`find_chromium` says why when there is none, and the tests skip with that
reason.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

#: flags that keep Chromium from reaching for the (closed) network or a GPU
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--mute-audio", "--remote-debugging-pipe")


def find_chromium() -> tuple[str | None, str]:
    """``(path, "")`` of a Chromium binary, or ``(None, why not)``."""
    for candidate in (os.environ.get("RTS_CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium"),
                      shutil.which("chromium-browser")):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate, ""
    return None, ("no Chromium: the README's test command installs Debian's package "
                  "(apt-get install -y chromium), which this machine could not do; set "
                  "RTS_CHROMIUM=/path/to/chromium to use another")


class Browser:
    """One headless Chromium with a fresh profile and one page.

    Examples (not run: they need Chromium)::

        with Browser() as b:
            b.open("file:///tmp/report.html")
            b.evaluate("document.title")
            b.screenshot("shot.png")
    """

    def __init__(self, executable: str | None = None, *, width: int = 1200, height: int = 900,
                 timeout: float = 60.0) -> None:
        exe = executable or find_chromium()[0]
        if exe is None:
            raise FileNotFoundError(find_chromium()[1])
        self.timeout = timeout
        self.profile = tempfile.mkdtemp(prefix="rts-chromium-")
        to_chrome_r, self._to_chrome = os.pipe()
        self._from_chrome, from_chrome_w = os.pipe()

        def fds() -> None:  # the protocol's fds 3 (commands in) and 4 (replies out)
            a, b = os.dup(to_chrome_r), os.dup(from_chrome_w)  # dup2 also clears CLOEXEC
            os.dup2(a, 3)
            os.dup2(b, 4)

        self._log = open(Path(self.profile) / "chromium.log", "wb")
        self.proc = subprocess.Popen(
            [exe, *FLAGS, f"--user-data-dir={self.profile}", f"--window-size={width},{height}",
             "about:blank"], preexec_fn=fds, close_fds=False, stdin=subprocess.DEVNULL,
            stdout=self._log, stderr=self._log)
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self._id, self._buf = 0, b""
        try:
            target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
            self.session = self.send("Target.attachToTarget",
                                     {"targetId": target, "flatten": True})["sessionId"]
            self.send("Page.enable", session=True)
            self.send("Runtime.enable", session=True)
            self.send("Emulation.setDeviceMetricsOverride",
                      {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
                      session=True)
        except BaseException:
            self.close()
            raise

    def _read_message(self, deadline: float) -> dict[str, Any]:
        import select

        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_chrome], [], [], left)[0]:
                raise TimeoutError(f"Chromium did not answer within {self.timeout} s "
                                   f"(log: {self._log.name}).")
            chunk = os.read(self._from_chrome, 1 << 20)
            if not chunk:
                raise RuntimeError(f"Chromium exited (log: {self._log.name}).")
            self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def send(self, method: str, params: dict | None = None, *, session: bool = False) -> dict:
        """Sends one DevTools command (to the page with ``session``) and returns its result."""
        self._id += 1
        message: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = self.session
        os.write(self._to_chrome, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (promises awaited)."""
        result = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                                "awaitPromise": True}, session=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression[:80]}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def open(self, url: str, *, until: str = "document.readyState === 'complete'") -> None:
        """Navigates to ``url`` and waits until the JavaScript condition ``until`` holds."""
        self.send("Page.navigate", {"url": url}, session=True)
        self.wait_for(until)

    def wait_for(self, condition: str, timeout: float | None = None) -> None:
        deadline = time.monotonic() + (timeout or self.timeout)
        while not self.evaluate(f"Boolean({condition})"):
            if time.monotonic() > deadline:
                raise TimeoutError(f"{condition!r} did not hold within {timeout or self.timeout} s.")
            time.sleep(0.05)

    def screenshot(self, path: str | Path, *, full_page: bool = True) -> Path:
        """Saves a PNG screenshot of the page (the whole page with ``full_page``)."""
        params: dict[str, Any] = {"format": "png"}
        if full_page:
            size = self.send("Page.getLayoutMetrics", session=True)["cssContentSize"]
            params.update(captureBeyondViewport=True, clip={
                "x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1})
        data = self.send("Page.captureScreenshot", params, session=True)["data"]
        Path(path).write_bytes(base64.b64decode(data))
        return Path(path)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                os.write(self._to_chrome, json.dumps(
                    {"id": self._id + 1, "method": "Browser.close"}).encode() + b"\0")
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        for fd in (self._to_chrome, self._from_chrome):
            try:
                os.close(fd)
            except OSError:
                pass
        self._log.close()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

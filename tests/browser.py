"""Headless Chromium (Debian's `chromium` package) driven over the DevTools protocol: open a page, run JavaScript,
drag or click the mouse, take a screenshot. What the viewer tests look through.

The browser tests also need the web viewers of tests/web/package.json (`npm ci --prefix tests/web`). Without
Chromium or those packages they skip, except where `LIFT3D_REQUIRE_BROWSER=1` (the README's test command), which
makes a missing one a failure."""

from __future__ import annotations

import base64
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

# WebGL without a GPU: ANGLE on SwiftShader, Chromium's software renderer.
FLAGS = ["--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--ignore-gpu-blocklist", "--hide-scrollbars", "--mute-audio", "--no-first-run", "--disable-extensions",
         "--remote-debugging-port=0", "--remote-allow-origins=*"]


WEB = Path(__file__).resolve().parent / "web"          # package.json of the web viewers; node_modules once installed


def chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def require(what: str, present: bool, fix: str) -> None:
    """Skip the test without `what` (fail instead where LIFT3D_REQUIRE_BROWSER=1)."""
    if not present:
        message = f"{what} not found: {fix}"
        if os.environ.get("LIFT3D_REQUIRE_BROWSER") == "1":
            pytest.fail(message)
        pytest.skip(message)


def require_chromium() -> None:
    require("chromium", chromium() is not None, "apt-get install chromium (Debian's package)")


def require_web_package(name: str) -> None:
    """Skip (or fail) the test without tests/web's npm package `name` installed."""
    require(f"the npm package {name}", (WEB / "node_modules" / name / "package.json").is_file(),
            "npm ci --prefix tests/web")


class Browser:
    def __init__(self, width: int = 800, height: int = 600):
        from websockets.sync.client import connect

        self.profile = tempfile.mkdtemp(prefix="lift3d-chromium-")
        self.process = subprocess.Popen([chromium(), *FLAGS, f"--user-data-dir={self.profile}",
                                         f"--window-size={width},{height}", "about:blank"],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = Path(self.profile) / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not port_file.is_file() or len(port_file.read_text().splitlines()) < 2:
            if time.monotonic() > deadline or self.process.poll() is not None:
                raise RuntimeError("chromium did not start its DevTools endpoint")
            time.sleep(0.1)
        port = port_file.read_text().splitlines()[0]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as response:
            page = next(t for t in json.loads(response.read()) if t["type"] == "page")
        self.socket = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=20)
        self.ids = itertools.count(1)
        self.events: list[dict] = []
        self.call("Page.enable")
        self.call("Runtime.enable")

    def call(self, method: str, **params) -> dict:
        ident = next(self.ids)
        self.socket.send(json.dumps({"id": ident, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv(timeout=120))
            if message.get("id") == ident:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self.events.append(message)

    def open(self, url: str) -> None:
        self.call("Page.navigate", url=url)
        self.wait_for("document.readyState === 'complete'")

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, awaitPromise=True, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression[:80]}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while not self.evaluate(f"Boolean({expression})"):
            if time.monotonic() > deadline:
                raise AssertionError(f"{expression} did not hold within {timeout} s")
            time.sleep(0.2)

    def screenshot(self) -> np.ndarray:
        """The page as RGB uint8 [H, W, 3]."""
        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def drag(self, start: tuple[int, int], end: tuple[int, int], steps: int = 10) -> None:
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=start[0], y=start[1])
        self.call("Input.dispatchMouseEvent", type="mousePressed", x=start[0], y=start[1], button="left",
                  clickCount=1)
        for i in range(1, steps + 1):
            x = start[0] + (end[0] - start[0]) * i / steps
            y = start[1] + (end[1] - start[1]) * i / steps
            self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y, button="left", buttons=1)
            time.sleep(0.02)
        self.call("Input.dispatchMouseEvent", type="mouseReleased", x=end[0], y=end[1], button="left",
                  clickCount=1)

    def click(self, x: int, y: int) -> None:
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

    def close(self) -> None:
        try:
            self.socket.close()
        finally:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
            shutil.rmtree(self.profile, ignore_errors=True)

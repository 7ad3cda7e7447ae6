"""A headless Chromium, driven over the DevTools protocol: how the page is tested, benched and
photographed for the docs.

It drives the system's ``chromium`` (Debian's package; nothing is downloaded) through
``--remote-debugging-port`` with ``websocket-client`` (a dev dependency, imported when a
browser is started). WebGL runs on SwiftShader, Chromium's CPU renderer, so no GPU is needed.
Console errors and uncaught exceptions are collected as they arrive.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")
FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", "--no-first-run",
         "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--mute-audio",
         "--remote-allow-origins=*", "--hide-scrollbars", "--force-device-scale-factor=1")


def find_chromium() -> str | None:
    """The path of a Chromium on PATH, or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


class Browser:
    """One headless Chromium with one page; use as a context manager."""

    def __init__(self, width: int = 1000, height: int = 700, executable: str | None = None,
                 timeout: float = 30.0) -> None:
        self.width, self.height, self.timeout = width, height, timeout
        self.executable = executable or find_chromium()
        if self.executable is None:
            raise FileNotFoundError("no chromium on PATH")
        self.errors: list[str] = []
        self.console: list[str] = []
        self.requests: list[str] = []  # every URL the page asked for (Network domain)
        self._id = 0
        self._profile = tempfile.mkdtemp(prefix="cw-chromium-")
        self.process: subprocess.Popen[bytes] | None = None
        self._ws: Any = None

    def __enter__(self) -> Browser:
        import websocket

        self.process = subprocess.Popen(
            [str(self.executable), *FLAGS, "--remote-debugging-port=0",
             f"--user-data-dir={self._profile}", f"--window-size={self.width},{self.height}",
             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port = self._port()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
        self._ws = websocket.create_connection(pages[0]["webSocketDebuggerUrl"],
                                               timeout=self.timeout, suppress_origin=True)
        for domain in ("Runtime", "Log", "Page", "Network"):
            self.call(f"{domain}.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=self.width, height=self.height,
                  deviceScaleFactor=1, mobile=False)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._ws is not None:
            self._ws.close()
        if self.process is not None:
            self.process.terminate()
            try:
                self.process.wait(10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        shutil.rmtree(self._profile, ignore_errors=True)

    def _port(self) -> int:
        """The DevTools port Chromium chose (it writes it into the profile folder)."""
        marker = Path(self._profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if marker.exists() and marker.read_text().strip():
                return int(marker.read_text().split()[0])
            if self.process is not None and self.process.poll() is not None:
                raise RuntimeError(f"chromium exited with code {self.process.returncode}")
            time.sleep(0.05)
        raise TimeoutError("chromium did not open its DevTools port")

    # protocol ----------------------------------------------------------------------------
    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """Send one command and return its result; events met on the way are recorded."""
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self._ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return dict(msg.get("result", {}))
            self._event(msg)

    def _event(self, msg: dict[str, Any]) -> None:
        method, p = msg.get("method"), msg.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in p["args"])
            self.console.append(f"{p['type']}: {text}")
            if p["type"] in ("error", "assert"):
                self.errors.append(f"console.{p['type']}: {text}")
        elif method == "Runtime.exceptionThrown":
            d = p["exceptionDetails"]
            self.errors.append(f"exception: {d.get('exception', {}).get('description', d)}")
        elif method == "Network.requestWillBeSent":
            self.requests.append(str(p["request"]["url"]))
        elif method == "Log.entryAdded" and p["entry"]["level"] == "error":
            self.errors.append(f"log: {p['entry'].get('text')}")

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression (awaited when it is a promise)."""
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True,
                      awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    # page --------------------------------------------------------------------------------
    def open(self, path: str | os.PathLike[str], ready: str = "window.cwView && "
             "(window.cwView.ready || window.cwView.error)") -> float:
        """Load a file and wait until ``ready`` is true; the seconds it took."""
        start = time.perf_counter()
        self.call("Page.navigate", url=Path(path).resolve().as_uri())
        deadline = time.monotonic() + self.timeout
        while not self.evaluate(f"!!({ready})"):
            if time.monotonic() > deadline:
                raise TimeoutError(f"{path}: not ready after {self.timeout:.0f} s")
            time.sleep(0.05)
        return time.perf_counter() - start

    def click(self, x: float, y: float) -> None:
        """A left click at CSS pixel (x, y), as a user's mouse makes it."""
        for kind in ("mouseMoved", "mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left",
                      buttons=0 if kind == "mouseMoved" else 1, clickCount=1)

    def drag(self, x0: float, y0: float, x1: float, y1: float, steps: int = 10) -> None:
        """A left-button drag (an orbit in the viewer)."""
        self.call("Input.dispatchMouseEvent", type="mousePressed", x=x0, y=y0, button="left",
                  buttons=1, clickCount=1)
        for i in range(1, steps + 1):
            t = i / steps
            self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x0 + (x1 - x0) * t,
                      y=y0 + (y1 - y0) * t, button="left", buttons=1)
        self.call("Input.dispatchMouseEvent", type="mouseReleased", x=x1, y=y1,
                  button="left", buttons=0, clickCount=1)

    def screenshot(self) -> bytes:
        """The viewport as PNG bytes."""
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def memory(self) -> dict[str, float]:
        """The page's JS heap and the browser's memory (PSS of all its processes), bytes."""
        self.call("Performance.enable")
        metrics = {m["name"]: m["value"]
                   for m in self.call("Performance.getMetrics").get("metrics", [])}
        return {"js_heap_used": float(metrics.get("JSHeapUsedSize", 0.0)),
                "browser_pss": float(self._tree_pss())}

    def _tree_pss(self) -> int:
        """Proportional set size (shared pages split among their users, so the processes'
        sum is the memory they really take) of Chromium and every process below it."""
        if self.process is None:
            return 0
        parent: dict[int, int] = {}
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                except (OSError, IndexError, ValueError):
                    continue
        tree, frontier = {self.process.pid}, [self.process.pid]
        while frontier:
            p = frontier.pop()
            for c, pp in parent.items():
                if pp == p and c not in tree:
                    tree.add(c)
                    frontier.append(c)
        total = 0
        for p in tree:
            try:
                for line in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines():
                    if line.startswith("Pss:"):
                        total += int(line.split()[1]) * 1024
            except OSError:
                continue
        return total


__all__ = ["Browser", "find_chromium"]

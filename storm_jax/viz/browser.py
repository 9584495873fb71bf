"""Headless Chromium driven over the Chrome DevTools protocol: open a page, take screenshots.

    with HeadlessBrowser() as browser:                  # None of chromium: find_chromium() says why
        browser.open("http://127.0.0.1:8080/")
        png = browser.screenshot()                      # PNG bytes of the viewport
        box = browser.element_box("canvas")             # (x, y, width, height) in CSS pixels

Used by the live viewer's test and by experiments/live.py for the README's screenshot. Talks to the
browser through the `websockets` client (viser's own dependency), so it needs no Selenium and no
downloaded browser: the system's chromium (Debian: `apt-get install chromium`). WebGL runs in
software (SwiftShader), which is what a machine without a GPU has.
"""

from __future__ import annotations

import base64
import io
import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

# Chromium's names on Debian / Ubuntu / other distributions, tried in this order
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# lines of chromium's stderr read while waiting for its DevTools address (it prints it within the
# first few; the bound only keeps a browser that never prints it from hanging the caller)
MAX_STARTUP_LINES = 500


def find_chromium() -> str | None:
    """The path of a Chromium / Chrome executable on PATH, or None."""
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path is not None:
            return path
    return None


class HeadlessBrowser:
    """One headless Chromium process and one page of it, driven over DevTools (module docstring).

    width, height: the viewport in CSS pixels (device scale 1, so a screenshot has this size).
    """

    def __init__(self, width: int = 1280, height: int = 800, executable: str | None = None):
        self.width, self.height = int(width), int(height)
        self.executable = executable or find_chromium()
        if self.executable is None:
            raise FileNotFoundError(f"no Chromium found on PATH (tried {', '.join(CHROMIUM_NAMES)}): "
                                    "apt-get install chromium")
        self._process = None
        self._socket = None
        self._profile = None
        self._next_id = 0
        self._events = []  # names of the DevTools events received and not yet waited for

    def __enter__(self) -> "HeadlessBrowser":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        """Starts chromium and connects to its first page (waits for chromium's DevTools line)."""
        from urllib.request import urlopen

        from websockets.sync.client import connect

        self._profile = tempfile.mkdtemp(prefix="storm_jax_chromium_")
        self._process = subprocess.Popen(
            [self.executable, "--headless=new", "--no-sandbox", "--no-first-run", "--no-default-browser-check",
             "--disable-dev-shm-usage", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--remote-debugging-port=0", f"--user-data-dir={self._profile}",
             f"--window-size={self.width},{self.height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        address = None
        for _ in range(MAX_STARTUP_LINES):  # chromium's own readiness signal: the DevTools address
            line = self._process.stderr.readline()
            if not line:
                break
            if line.startswith("DevTools listening on "):
                address = line.split()[-1]
                break
        if address is None:
            self.close()
            raise RuntimeError("chromium exited or never printed its DevTools address")
        # the stderr pipe is no longer read: send the rest of chromium's messages nowhere
        threading_drain(self._process.stderr)
        port = address.split("//", 1)[1].split("/", 1)[0]
        with urlopen(f"http://{port}/json/list") as reply:
            pages = [t for t in json.loads(reply.read()) if t.get("type") == "page"]
        self._socket = connect(pages[0]["webSocketDebuggerUrl"], max_size=None)
        self.call("Emulation.setDeviceMetricsOverride", width=self.width, height=self.height,
                  deviceScaleFactor=1, mobile=False)
        self.call("Page.enable")

    def call(self, method: str, **params) -> dict:
        """One DevTools command; returns its result (events arriving meanwhile are kept)."""
        self._next_id += 1
        self._socket.send(json.dumps({"id": self._next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self._socket.recv())
            if message.get("id") == self._next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            if "method" in message:
                self._events.append(message["method"])

    def wait_event(self, name: str) -> None:
        """Blocks until the page sends the DevTools event `name` (e.g. "Page.loadEventFired")."""
        while name not in self._events:
            message = json.loads(self._socket.recv())
            if "method" in message:
                self._events.append(message["method"])
        self._events.clear()

    def open(self, url: str) -> None:
        """Navigates the page to `url` and waits for its load event (the page's scripts have run;
        what they draw comes later: poll `screenshot` for that)."""
        self._events.clear()
        self.call("Page.navigate", url=url)
        self.wait_event("Page.loadEventFired")

    def evaluate(self, expression: str):
        """The value of a JavaScript expression in the page (JSON-serialisable values only)."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result.get("result", {}).get("value")

    def element_box(self, selector: str) -> tuple[float, float, float, float] | None:
        """(x, y, width, height) of the largest element matching a CSS selector, or None."""
        return self.evaluate(
            "(() => { let best = null; for (const e of document.querySelectorAll(" + json.dumps(selector) + ")) {"
            " const r = e.getBoundingClientRect(); if (!best || r.width * r.height > best[2] * best[3])"
            " best = [r.x, r.y, r.width, r.height]; } return best; })()")

    def screenshot(self) -> bytes:
        """The viewport as PNG bytes [height, width]."""
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def drawn_screenshot(self, max_shots: int = 60, min_spread: float = 10.0) -> bytes:
        """The first screenshot that is not a blank page (its pixel values' standard deviation at
        least `min_spread`): the page has loaded and drawn. Raises after `max_shots` blank ones."""
        for _ in range(max_shots):
            png = self.screenshot()
            if png_pixels(png).std() >= min_spread:
                return png
        raise RuntimeError(f"the page stayed blank for {max_shots} screenshots")

    def settled_screenshot(self, max_shots: int = 60, tolerance: float = 0.05) -> bytes:
        """A screenshot once two in a row agree (mean absolute difference below `tolerance` per
        channel, 0-255): a page that fades its changes in has finished drawing them. Raises
        after `max_shots` screenshots without agreement."""
        last = png_pixels(self.screenshot())
        for _ in range(max_shots):
            png = self.screenshot()
            now = png_pixels(png)
            if np.abs(now - last).mean() < tolerance:
                return png
            last = now
        raise RuntimeError(f"the page did not settle in {max_shots} screenshots")

    def close(self) -> None:
        """Closes the connection, ends chromium (the process this object started) and removes its profile."""
        if self._socket is not None:
            self._socket.close()
            self._socket = None
        if self._process is not None:
            self._process.terminate()
            try:
                self._process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
            self._process = None
        if self._profile is not None:
            shutil.rmtree(self._profile, ignore_errors=True)
            self._profile = None


def threading_drain(stream) -> None:
    """Reads `stream` to its end in a daemon thread (a full pipe would stall the writer)."""
    import threading

    threading.Thread(target=lambda: stream.read(), daemon=True).start()


def png_pixels(png: bytes) -> np.ndarray:
    """PNG bytes as RGB values [height, width, 3] float64 (0-255)."""
    from PIL import Image  # pillow: viser's own dependency (through imageio)

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float64)


def save_png(path: str | Path, png: bytes) -> Path:
    """Writes PNG bytes to `path` (its folder created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png)
    return path

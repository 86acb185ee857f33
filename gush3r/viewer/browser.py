"""A headless Chromium that loads a page and takes a screenshot, through the DevTools protocol
(what the viewer's browser test and ``gush3r view --screenshot`` use).

Chromium renders WebGL in software here (SwiftShader): no GPU or display is needed.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

__all__ = ["find_chromium", "screenshot_page"]

_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")


def find_chromium() -> str | None:
    """The path of a Chromium or Chrome executable ($GUSH3R_CHROMIUM first), or None."""
    env = os.environ.get("GUSH3R_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for name in _NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _DevTools:
    def __init__(self, url: str) -> None:
        import websockets.sync.client as client

        self.ws = client.connect(url, max_size=None, open_timeout=30)
        self.id = 0

    def call(self, method: str, timeout: float = 60.0, **params):
        self.id += 1
        self.ws.send(json.dumps({"id": self.id, "method": method, "params": params}))
        end = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(end - time.monotonic(), 0.1)))
            if msg.get("id") == self.id:
                if "error" in msg:
                    raise RuntimeError(f"Chromium: {method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression: str):
        r = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return r.get("result", {}).get("value")

    def close(self) -> None:
        self.ws.close()


def screenshot_page(url: str, path: str | Path, *, width: int = 1024, height: int = 768,
                    ready: str = "document.querySelectorAll('canvas').length > 0",
                    settle_s: float = 5.0, timeout_s: float = 90.0,
                    chromium: str | None = None) -> Path:
    """Open ``url`` in a headless Chromium, wait until the JavaScript ``ready`` is true (by
    default: a canvas exists), let it draw for ``settle_s`` seconds, and write a PNG
    screenshot of the window to ``path``.

    Raises:
        FileNotFoundError: no Chromium (install Debian's ``chromium`` package, or set
            ``$GUSH3R_CHROMIUM``).
        TimeoutError: the page was not ready within ``timeout_s``.
    """
    exe = chromium or find_chromium()
    if exe is None:
        raise FileNotFoundError("no Chromium found (install the chromium package, or set "
                                "GUSH3R_CHROMIUM to its path)")
    port = _free_port()
    profile = tempfile.mkdtemp(prefix="gush3r-chromium-")
    args = [exe, "--headless=new", "--no-sandbox", "--disable-gpu-sandbox",
            "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
            "--no-first-run", "--no-default-browser-check", "--disable-extensions",
            "--hide-scrollbars", f"--user-data-dir={profile}",
            f"--remote-debugging-port={port}", f"--window-size={width},{height}",
            "about:blank"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    tools = None
    try:
        end = time.monotonic() + timeout_s
        page = None
        while page is None:
            if proc.poll() is not None:
                raise RuntimeError(f"{exe} exited at start (code {proc.returncode})")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2) as r:
                    tabs = json.load(r)
                page = next((t for t in tabs if t.get("type") == "page"), None)
            except OSError:
                pass
            if page is None:
                if time.monotonic() > end:
                    raise TimeoutError(f"{exe} did not open its DevTools port in {timeout_s} s")
                time.sleep(0.1)
        tools = _DevTools(page["webSocketDebuggerUrl"])
        tools.call("Page.enable")
        tools.call("Page.navigate", url=url)
        while not tools.evaluate(ready):
            if time.monotonic() > end:
                raise TimeoutError(f"{url}: the page was not ready ({ready}) in {timeout_s} s")
            time.sleep(0.2)
        time.sleep(settle_s)
        shot = tools.call("Page.captureScreenshot", format="png")
        from gush3r.io.atomic import atomic_write_bytes

        return atomic_write_bytes(Path(path), [base64.b64decode(shot["data"])])
    finally:
        if tools is not None:
            tools.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        shutil.rmtree(profile, ignore_errors=True)

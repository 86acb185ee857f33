"""A headless Chromium that loads a page and takes a screenshot, through the DevTools protocol
(what the viewer's browser test and ``gush3r view --screenshot`` use).

Chromium renders WebGL in software here (SwiftShader): no GPU or display is needed, but every
frame is drawn by the CPU, so a page with a large WebGL scene takes seconds to draw.

The wait goes through named steps (:data:`STEPS`); ``progress`` hears each as it starts, and a
``TimeoutError`` names the one that ran out of time. For a page that draws Gaussian splats,
:func:`webgl_probe` makes the software renderer draw one frame of them, tells when it is drawn
(:data:`WEBGL_DRAWN`) and keeps the page from drawing more, so the capture waits on nothing.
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
from collections.abc import Callable
from pathlib import Path

__all__ = ["STEPS", "WEBGL_DRAWN", "find_chromium", "screenshot_page", "webgl_probe"]

_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")

#: the steps of :func:`screenshot_page`, in order ("waiting for the scene to be drawn" only when
#: a ``drawn`` check is given; "preparing the capture" only with ``before_capture``)
STEPS = ("starting Chromium", "opening DevTools", "loading the page",
         "waiting for the scene to be drawn", "settling", "preparing the capture",
         "capturing the screenshot")

_PROBE = """(() => {
  if (window.__gush3rWebGL) return;
  const N = @INSTANCES@, HOLD_MS = @HOLD_MS@;
  // no multisampling: in software it about doubles a frame's cost, for edges that splats and
  // screen-space lines already smooth
  const getContext = HTMLCanvasElement.prototype.getContext;
  HTMLCanvasElement.prototype.getContext = function (type, attrs) {
    if (type === 'webgl2' || type === 'webgl' || type === 'experimental-webgl')
      attrs = Object.assign({}, attrs || {}, {antialias: false});
    return getContext.call(this, type, attrs);
  };
  const probe = {
    frozen: false, first: null, drawn: 0, inFlight: 0, fence: null, fenceGl: null,
    scheduled: false,
    poll() {  // a fence's status changes only between tasks: one answer for a whole frame
      if (this.fence !== null) {
        const gl = this.fenceGl;
        if (gl.getSyncParameter(this.fence, gl.SYNC_STATUS) !== gl.SIGNALED) return false;
        gl.deleteSync(this.fence);
        this.fence = null;
        this.drawn += this.inFlight;
        this.inFlight = 0;
      }
      if (this.drawn > 0) this.frozen = true;
      return this.frozen;
    },
  };
  window.__gush3rWebGL = probe;
  const instancedArg = {drawArraysInstanced: 3, drawElementsInstanced: 4};
  const draws = ['clear', 'clearBufferfv', 'clearBufferiv', 'clearBufferuiv', 'clearBufferfi',
                 'drawArrays', 'drawElements', 'drawRangeElements', 'drawArraysInstanced',
                 'drawElementsInstanced', 'blitFramebuffer'];
  for (const C of [window.WebGL2RenderingContext, window.WebGLRenderingContext]) {
    if (!C) continue;
    for (const name of draws) {
      const orig = C.prototype[name];
      if (typeof orig !== 'function') continue;
      C.prototype[name] = function (...args) {
        probe.poll();
        if (probe.frozen || probe.fence !== null) return undefined;  // one frame in flight
        if (name in instancedArg && args[instancedArg[name]] >= N) {
          const now = performance.now();
          if (probe.first === null) probe.first = now;
          // the splats' first moments: unsorted, fading in; the rest of the frame is drawn
          if (now - probe.first < HOLD_MS) return undefined;
          if (typeof this.fenceSync === 'function') probe.inFlight += 1;
          else setTimeout(() => { probe.drawn += 1; }, 0);  // WebGL 1: no fences: after it
        }
        const out = orig.apply(this, args);
        if (!probe.scheduled && typeof this.fenceSync === 'function') {
          probe.scheduled = true;  // after this frame (drawn in this same task): fence it
          setTimeout(() => {
            probe.scheduled = false;
            probe.fence = this.fenceSync(this.SYNC_GPU_COMMANDS_COMPLETE, 0);
            probe.fenceGl = this;
            this.flush();
          }, 0);
        }
        return out;
      };
    }
  }
})()"""


def webgl_probe(instances: int, hold_s: float = 2.0) -> str:
    """JavaScript to run before a page's own scripts (``init_script``) that makes a software
    (SwiftShader) screenshot of a splat scene cost one frame of it, and tells when that frame
    is drawn (:data:`WEBGL_DRAWN`).

    A splat renderer draws all its Gaussians as the instances of one WebGL draw call. The
    probe skips such draws (``instances`` or more) for ``hold_s`` seconds after the first, the
    time the page needs to sort its Gaussians and fade them in (frames meanwhile have the rest
    of the scene and cost little); keeps at most one frame in flight (a frame's draw calls are
    dropped while the GPU has not finished the previous one, so no backlog of frames builds
    up); and once the GPU has drawn a frame with the Gaussians, stops the page's drawing for
    good: its canvas keeps that frame, and the screenshot waits on no new one. It also asks
    for WebGL contexts without multisampling, which in software about doubles a frame's cost.
    """
    return (_PROBE.replace("@INSTANCES@", str(max(int(instances), 1)))
            .replace("@HOLD_MS@", f"{1000.0 * max(float(hold_s), 0.0):.0f}"))


#: JavaScript, with :func:`webgl_probe` installed: true once the page's splats are drawn (and
#: the page draws no more)
WEBGL_DRAWN = "!!window.__gush3rWebGL && window.__gush3rWebGL.poll()"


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
    def __init__(self, url: str, timeout: float) -> None:
        import websockets.sync.client as client

        self.ws = client.connect(url, max_size=None, open_timeout=max(timeout, 0.1))
        self.id = 0

    def call(self, method: str, timeout: float, **params):
        """Send a command and wait at most ``timeout`` s for its answer (TimeoutError)."""
        self.id += 1
        self.ws.send(json.dumps({"id": self.id, "method": method, "params": params}))
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError(method)
            msg = json.loads(self.ws.recv(timeout=left))
            if msg.get("id") == self.id:
                if "error" in msg:
                    raise RuntimeError(f"Chromium: {method}: {msg['error']}")
                return msg.get("result", {})

    def evaluate(self, expression: str, timeout: float):
        r = self.call("Runtime.evaluate", timeout, expression=expression, returnByValue=True)
        if "exceptionDetails" in r:
            d = r["exceptionDetails"]
            text = d.get("exception", {}).get("description") or d.get("text", "")
            first = text.splitlines()[0] if text else "an exception"
            raise RuntimeError(f"Chromium: the page's script {expression[:60]!r} failed: {first}")
        return r.get("result", {}).get("value")

    def close(self) -> None:
        self.ws.close()


class _Clock:
    """The one deadline of a screenshot, and the step running now."""

    def __init__(self, timeout_s: float, progress: Callable[[str], None] | None,
                 hint: str) -> None:
        self.start = time.monotonic()
        self.end = self.start + timeout_s
        self.timeout_s = timeout_s
        self.progress = progress
        self.hint = hint
        self.step = ""
        self.times: dict[str, float] = {}  # step -> seconds since the start when it began

    def enter(self, step: str) -> None:
        self.step = step
        self.times[step] = time.monotonic() - self.start
        if self.progress is not None:
            self.progress(step)

    def left(self) -> float:
        return self.end - time.monotonic()

    def check(self) -> None:
        if self.left() <= 0:
            raise self.timeout()

    def timeout(self) -> TimeoutError:
        began = f" (begun at {self.times[self.step]:.1f} s)" if self.step in self.times else ""
        hint = f"; {self.hint}" if self.hint else ""
        return TimeoutError(f"headless Chromium timed out after {self.timeout_s:g} s while "
                            f"{self.step}{began}{hint}")


def screenshot_page(url: str, path: str | Path, *, width: int = 1024, height: int = 768,
                    ready: str = "document.querySelectorAll('canvas').length > 0",
                    drawn: str | Callable[[float], bool] | None = None,
                    settle_s: float = 5.0, timeout_s: float = 90.0,
                    init_script: str | None = None, before_capture: str | None = None,
                    chromium: str | None = None,
                    progress: Callable[[str], None] | None = None,
                    hint: str = "", report: dict | None = None) -> Path:
    """Open ``url`` in a headless Chromium (a ``width`` x ``height`` page), wait until the
    JavaScript ``ready`` is true (by default: a canvas exists), then until ``drawn`` is (when
    given: JavaScript, or a function of the seconds left), let it draw for ``settle_s``
    seconds, run the JavaScript ``before_capture`` (when given: e.g. to hide a notice), and
    write a PNG screenshot of the page to ``path``.

    Args:
        timeout_s: one deadline for all the steps (:data:`STEPS`) together.
        init_script: JavaScript run in the page before its own scripts (e.g.
            :func:`webgl_probe`).
        progress: called with each step's name as it begins.
        hint: appended to the TimeoutError's message (what the user can change).
        report: when given, filled (also on failure) with ``"steps"``: each step's start in
            seconds since the call, ``"done"``: the seconds to the written PNG, and
            ``"before_capture"``: what ``before_capture`` evaluated to.

    Raises:
        FileNotFoundError: no Chromium (install Debian's ``chromium`` package, or set
            ``$GUSH3R_CHROMIUM``).
        TimeoutError: a step did not finish within ``timeout_s`` of the start; the message
            names the step and ends with ``hint``.
        RuntimeError: Chromium exited, or a script of the page failed.
    """
    from websockets.exceptions import WebSocketException

    exe = chromium or find_chromium()
    if exe is None:
        raise FileNotFoundError("no Chromium found (install the chromium package, or set "
                                "GUSH3R_CHROMIUM to its path)")
    if not timeout_s > 0:
        raise ValueError(f"the screenshot timeout must be positive, got {timeout_s}")
    clock = _Clock(timeout_s, progress, hint)
    clock.enter("starting Chromium")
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
    info: dict = {}
    try:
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
                clock.check()
                time.sleep(0.1)
        clock.enter("opening DevTools")
        try:
            tools = _DevTools(page["webSocketDebuggerUrl"], clock.left())
            tools.call("Page.enable", clock.left())
            # the page's own size, exactly (the window's would lose some to the browser)
            tools.call("Emulation.setDeviceMetricsOverride", clock.left(), width=width,
                       height=height, deviceScaleFactor=1, mobile=False)
            if init_script is not None:
                tools.call("Page.addScriptToEvaluateOnNewDocument", clock.left(),
                           source=init_script)
            clock.enter("loading the page")
            tools.call("Page.navigate", clock.left(), url=url)
            _wait(clock, lambda: tools.evaluate(ready, clock.left()))
            if drawn is not None:
                clock.enter("waiting for the scene to be drawn")
                if isinstance(drawn, str):
                    _wait(clock, lambda: tools.evaluate(drawn, clock.left()))
                else:
                    _wait(clock, lambda: drawn(max(clock.left(), 0.0)))
            clock.enter("settling")
            time.sleep(max(min(settle_s, clock.left()), 0.0))
            clock.check()
            if before_capture is not None:
                clock.enter("preparing the capture")
                info["before_capture"] = tools.evaluate(before_capture, clock.left())
            clock.enter("capturing the screenshot")
            shot = tools.call("Page.captureScreenshot", clock.left(), format="png")
        except TimeoutError:  # a DevTools answer, or the drawn check, that came too late
            raise clock.timeout() from None
        except WebSocketException as exc:  # Chromium went away (crashed, killed)
            raise RuntimeError(f"Chromium closed its DevTools connection while {clock.step} "
                               f"({type(exc).__name__}: {exc})") from None
        from gush3r.io.atomic import atomic_write_bytes

        out = atomic_write_bytes(Path(path), [base64.b64decode(shot["data"])])
        info["done"] = time.monotonic() - clock.start
        return out
    finally:
        if report is not None:
            report.update(info, steps=dict(clock.times))
        if tools is not None:
            tools.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        for _ in range(5):  # Chromium's helper processes may still write there a moment
            shutil.rmtree(profile, ignore_errors=True)
            if not os.path.exists(profile):
                break
            time.sleep(0.2)


def _wait(clock: _Clock, done: Callable[[], object]) -> None:
    """Poll ``done`` every 0.2 s until it is true; TimeoutError (the step's) at the deadline."""
    while not done():
        clock.check()
        time.sleep(0.2)

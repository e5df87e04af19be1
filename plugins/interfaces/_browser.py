"""Headless Chromium through Playwright, for the viser interface (private).

One browser per process, shared by every interface instance in it and reused across rollouts:
:func:`acquire` starts it on first use, :func:`release` closes it when its last user is done
(``Interface.close()``, when the worker ends). Playwright's async API runs on a thread of its own
with its own event loop, so callers may sit on any thread, inside a running asyncio loop too (the
MCP stdio bridge calls tools from one).

Debian's ``/usr/bin/chromium`` is driven as it is; ``playwright install`` is never needed. A page
whose renderer crashed, or a browser that died, raises :class:`BrowserCrashed`; the caller opens
a new page (:meth:`Browser.new_page` relaunches a dead browser) and tries again.

Frame acknowledgement (:meth:`AgentPage.wait_for_text`): the server writes a fresh token into the
page's DOM *after* the scene update; viser applies its messages in order, in the render loop, so
when the token is in the DOM the update has been committed, and the next ``frames`` animation
frames have drawn it. No fixed sleeps.
"""

from __future__ import annotations

import asyncio
import atexit
import os
import threading
import time
from collections.abc import Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

CHROMIUM = "/usr/bin/chromium"
#: Flags measured to work here (docs/interfaces/viser.md): software WebGL, nothing reaches out.
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--disable-extensions",
    "--mute-audio",
)

#: Injected before the page's own scripts: WebGL without multisampling. Software WebGL
#: (SwiftShader) spends a third of each frame on MSAA; the agent's pictures do not need it.
NO_ANTIALIAS = """(() => {
  const orig = HTMLCanvasElement.prototype.getContext;
  HTMLCanvasElement.prototype.getContext = function (type, attrs) {
    if (type === 'webgl2' || type === 'webgl') {
      attrs = Object.assign({}, attrs || {}, { antialias: false });
    }
    return orig.call(this, type, attrs);
  };
})();"""

#: Stretches viser's once-a-second redraw ("heartbeat", a safety net for changes that never ask
#: for a frame) to an hour: on software WebGL each redraw of a 50k-point scene costs ~0.1 s of
#: CPU, so an idle page would burn ~10 % of a core. Every update hevo sends asks for frames.
NO_HEARTBEAT = """(() => {
  const orig = window.setInterval;
  window.setInterval = function (fn, ms, ...rest) {
    if (ms === 1000) ms = 3600000;
    return orig.call(this, fn, ms, ...rest);
  };
})();"""

#: For the agent's page (injected before viser's scripts): ``document.hidden`` reads true, so
#: viser applies each message batch the moment it arrives (its own path for background tabs)
#: instead of inside the next animation frame. An update then needs one frame, not two, before
#: it is drawn: about half the latency of a picture. (Parking the page's frames between pictures
#: was tried too: react-three-fiber then replays up to 60 queued frames, far worse.)
APPLY_ON_ARRIVAL = """(() => {
  Object.defineProperty(Document.prototype, 'hidden', { get() { return true; },
                                                        configurable: true });
})();"""

# Resolves when `pattern` matches the page's text (a MutationObserver sees the DOM commit that
# carries it), then after `frames` animation frames; null on a timeout.
_WAIT_TEXT = """async ([pattern, frames, timeoutMs]) => {
  const re = new RegExp(pattern);
  const t0 = performance.now();
  const find = () => re.exec(document.body ? document.body.textContent : '');
  let m = find();
  if (!m) {
    m = await new Promise((resolve) => {
      const timer = setTimeout(() => { obs.disconnect(); resolve(null); }, timeoutMs);
      const obs = new MutationObserver(() => {
        const hit = find();
        if (hit) { obs.disconnect(); clearTimeout(timer); resolve(hit); }
      });
      obs.observe(document.documentElement,
                  { subtree: true, childList: true, characterData: true, attributes: false });
    });
  }
  if (!m) return null;
  const seen = performance.now() - t0;
  for (let i = 0; i < frames; i++) await new Promise((r) => requestAnimationFrame(() => r()));
  return { match: m[0], groups: m.slice(1), seen_ms: seen, total_ms: performance.now() - t0 };
}"""


# The same wait, then the picture straight from the WebGL drawing buffer (viser keeps it:
# preserveDrawingBuffer) of the frame just drawn, over white as the page shows it: no compositor
# round trip, and the pixels are those of the acknowledged frame.
_WAIT_AND_CAPTURE = """async ([pattern, frames, timeoutMs, mime, quality]) => {
  const wait = """ + _WAIT_TEXT + """;
  const got = await wait([pattern, frames, timeoutMs]);
  if (got === null) return null;
  const t0 = performance.now();
  const gl = Array.from(document.querySelectorAll('canvas')).find((c) => c.dataset.engine)
    || Array.from(document.querySelectorAll('canvas')).sort((a, b) => b.width - a.width)[0];
  const out = document.createElement('canvas');
  out.width = gl.width;
  out.height = gl.height;
  const ctx = out.getContext('2d');
  ctx.fillStyle = '#ffffff';
  ctx.fillRect(0, 0, out.width, out.height);
  ctx.drawImage(gl, 0, 0);
  const url = out.toDataURL(mime, quality);
  got.data = url.slice(url.indexOf(',') + 1);
  got.width = out.width;
  got.height = out.height;
  got.capture_ms = performance.now() - t0;
  return got;
}"""


class BrowserError(RuntimeError):
    """The browser cannot be started or used (missing executable, launch failure)."""


class BrowserCrashed(BrowserError):
    """The page or the browser died, or stopped answering; open a new page and retry."""


class _Loop:
    """An asyncio loop on a daemon thread; :meth:`run` submits a coroutine and waits."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="hevo-browser",
                                       daemon=True)
        self.thread.start()

    def run(self, coro: Coroutine[Any, Any, T], timeout: float) -> T:
        fut = asyncio.run_coroutine_threadsafe(coro, self.loop)
        try:
            return fut.result(timeout)
        except TimeoutError:
            fut.cancel()
            raise

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


def _is_crash(e: BaseException) -> bool:
    text = f"{type(e).__name__}: {e}".lower()
    return any(k in text for k in ("closed", "crash", "disconnected", "target", "connection"))


@dataclass
class Shot:
    """One capture: encoded bytes plus the acknowledgement timings (milliseconds)."""

    data: bytes
    ack_ms: float
    seen_ms: float
    capture_ms: float


class AgentPage:
    """A page of the shared browser, showing one URL at a given viewport size."""

    def __init__(self, browser: Browser, context: Any, page: Any, width: int, height: int
                 ) -> None:
        self._browser = browser
        self._context = context
        self._page = page
        self._cdp: Any = None
        self.width = width
        self.height = height
        self.crashed = False
        page.on("crash", lambda *_: setattr(self, "crashed", True))
        page.on("close", lambda *_: setattr(self, "crashed", True))

    @property
    def alive(self) -> bool:
        return not self.crashed and self._browser.connected

    def _call(self, coro: Coroutine[Any, Any, T], timeout: float) -> T:
        if not self.alive:
            coro.close()
            raise BrowserCrashed("the page or its browser has gone")
        try:
            return self._browser._loop.run(coro, timeout)
        except TimeoutError as e:
            self.crashed = True
            raise BrowserCrashed(f"the page did not answer within {timeout:.0f} s") from e
        except Exception as e:
            from playwright.async_api import Error as PlaywrightError

            if isinstance(e, PlaywrightError) and (_is_crash(e) or not self.alive):
                self.crashed = True
                raise BrowserCrashed(f"the page crashed: {e}") from e
            raise

    def goto(self, url: str, timeout: float = 30.0) -> None:
        self._call(self._page.goto(url, wait_until="load", timeout=timeout * 1000), timeout + 5)

    def add_style(self, css: str) -> None:
        self._call(self._page.add_style_tag(content=css), 15)

    def set_size(self, width: int, height: int) -> None:
        if (width, height) != (self.width, self.height):
            self._call(self._page.set_viewport_size({"width": width, "height": height}), 15)
            self.width, self.height = width, height

    def wait_for_text(self, pattern: str, frames: int, timeout: float) -> dict[str, Any]:
        """Wait until ``pattern`` (a JS regular expression) matches the page's text, then for
        ``frames`` more animation frames. Raises :class:`BrowserCrashed` on a timeout."""
        res = self._call(self._page.evaluate(_WAIT_TEXT, [pattern, frames, timeout * 1000]),
                         timeout + 10)
        if res is None:
            self.crashed = True  # a page that stopped applying messages is as good as dead
            raise BrowserCrashed(f"the page did not show {pattern!r} within {timeout:.0f} s")
        return dict(res)

    def wait_and_capture(self, pattern: str, frames: int, timeout: float, fmt: str = "png",
                         quality: int = 85) -> tuple[bytes, dict[str, Any]]:
        """:meth:`wait_for_text`, then the canvas's pixels of the frame drawn last, encoded in
        the page (one round trip)."""
        import base64

        mime = "image/jpeg" if fmt in ("jpeg", "jpg") else "image/png"
        res = self._call(self._page.evaluate(
            _WAIT_AND_CAPTURE, [pattern, frames, timeout * 1000, mime, quality / 100.0]),
            timeout + 20)
        if res is None:
            self.crashed = True
            raise BrowserCrashed(f"the page did not show {pattern!r} within {timeout:.0f} s")
        data = base64.b64decode(res.pop("data"))
        if (res["width"], res["height"]) != (self.width, self.height):
            raise BrowserCrashed(f"the canvas is {res['width']}x{res['height']}, not "
                                 f"{self.width}x{self.height} (a resize did not land)")
        return data, dict(res)

    def screenshot(self, fmt: str = "png", quality: int = 85) -> bytes:
        """The viewport as PNG or JPEG, straight from the compositor (CDP
        ``Page.captureScreenshot`` with ``optimizeForSpeed``)."""
        jpeg = fmt in ("jpeg", "jpg")
        params: dict[str, Any] = {"format": "jpeg" if jpeg else "png", "optimizeForSpeed": True,
                                  "captureBeyondViewport": False, "fromSurface": True}
        if jpeg:
            params["quality"] = quality

        async def capture() -> str:
            if self._cdp is None:
                self._cdp = await self._context.new_cdp_session(self._page)
            res = await self._cdp.send("Page.captureScreenshot", params)
            return str(res["data"])

        import base64

        return base64.b64decode(self._call(capture(), 40))

    def evaluate(self, js: str, arg: Any = None, timeout: float = 15.0) -> Any:
        return self._call(self._page.evaluate(js, arg), timeout)

    def crash(self) -> None:
        """Crash this page's renderer on purpose (tests)."""
        try:
            self._browser._loop.run(self._page.goto("chrome://crash", timeout=5000), 10)
        except Exception:
            pass
        self.crashed = True

    def close(self) -> None:
        if self._browser.connected:
            try:
                self._browser._loop.run(self._context.close(), 10)
            except Exception:
                pass
        self.crashed = True


class Browser:
    """One Chromium driven by Playwright. Use :func:`acquire` rather than building one."""

    def __init__(self, executable: str = CHROMIUM, args: tuple[str, ...] = ()) -> None:
        self.executable = executable
        self.args = tuple(args)
        self._loop = _Loop()
        self._pw: Any = None
        self._browser: Any = None
        self.launches = 0
        self.launch_s: float | None = None
        self._lock = threading.Lock()

    @property
    def connected(self) -> bool:
        b = self._browser
        return b is not None and b.is_connected()

    def _launch(self) -> None:
        if not Path(self.executable).exists():
            raise BrowserError(
                f"no Chromium at {self.executable}; install Debian's package "
                "(apt-get install -y chromium) or set the interface's chromium option. "
                "Never `playwright install`: hevo drives the system browser")
        try:
            from playwright.async_api import async_playwright
        except ImportError as e:
            raise BrowserError("the viser interface needs playwright: pip install "
                               "'hevo[viser]'") from e

        async def start() -> None:
            if self._pw is None:
                self._pw = await async_playwright().start()
            if self._browser is not None:
                try:
                    await self._browser.close()
                except Exception:
                    pass
            self._browser = await self._pw.chromium.launch(
                executable_path=self.executable, headless=True,
                args=[*FLAGS, *self.args], handle_sigint=False, handle_sigterm=False,
                handle_sighup=False)

        t0 = time.monotonic()
        try:
            self._loop.run(start(), 60)
        except Exception as e:
            raise BrowserError(f"could not launch {self.executable}: {type(e).__name__}: {e}"
                               ) from e
        self.launches += 1
        self.launch_s = time.monotonic() - t0

    def ensure(self) -> None:
        """Launch the browser, or relaunch it if it died."""
        with self._lock:
            if not self.connected:
                self._launch()

    def new_page(self, width: int, height: int, init_scripts: tuple[str, ...] = ()) -> AgentPage:
        self.ensure()

        async def make() -> Any:
            ctx = await self._browser.new_context(viewport={"width": width, "height": height},
                                                  device_scale_factor=1)
            for js in init_scripts:
                await ctx.add_init_script(js)
            return ctx, await ctx.new_page()

        try:
            ctx, page = self._loop.run(make(), 30)
        except Exception as e:
            raise BrowserCrashed(f"could not open a page: {type(e).__name__}: {e}") from e
        return AgentPage(self, ctx, page, width, height)

    # ------------------------------------------------------------------ processes
    def pids(self) -> list[int]:
        """Processes of this browser: Playwright's driver and Chromium's, all descendants of
        this process (measured for memory, killed by the crash test)."""
        return [p for p in _descendants(os.getpid())
                if any(k in _cmdline(p) for k in ("chromium", "playwright", "node"))]

    def main_pid(self) -> int | None:
        """Chromium's browser process (the one without ``--type=``)."""
        name = self.executable.rsplit("/", 1)[-1]
        for p in self.pids():
            cmd = _cmdline(p)
            argv0 = cmd.split(" ", 1)[0]
            if argv0.rsplit("/", 1)[-1] == name and "--type=" not in cmd:
                return p
        return None

    def rss_bytes(self) -> int:
        return sum(_rss(p) for p in self.pids())

    def close(self) -> None:
        async def stop() -> None:
            if self._browser is not None:
                try:
                    await self._browser.close()
                except Exception:
                    pass
            if self._pw is not None:
                try:
                    await self._pw.stop()
                except Exception:
                    pass

        try:
            self._loop.run(stop(), 20)
        except Exception:
            pass
        self._browser = None
        self._pw = None
        self._loop.stop()


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        kids.setdefault(ppid, []).append(int(d))
    return kids


def _descendants(pid: int) -> list[int]:
    kids = _children()
    out: list[int] = []
    todo = list(kids.get(pid, []))
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(kids.get(p, []))
    return sorted(out)


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _rss(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def process_rss_bytes() -> int:
    """Resident memory of this process alone."""
    return _rss(os.getpid())


# ---------------------------------------------------------------------- the process's browser

_SHARED: Browser | None = None
_USERS = 0
_SHARED_LOCK = threading.Lock()


def acquire(executable: str = CHROMIUM, args: tuple[str, ...] = ()) -> Browser:
    """The process's browser (created, not yet launched, on first use); pair with
    :func:`release`. Interfaces with other executables or flags get a browser of their own."""
    global _SHARED, _USERS
    with _SHARED_LOCK:
        if _SHARED is not None and (_SHARED.executable, _SHARED.args) != (executable, tuple(args)):
            return Browser(executable, args)
        if _SHARED is None:
            _SHARED = Browser(executable, args)
        _USERS += 1
        return _SHARED


def release(browser: Browser) -> None:
    """Drop one use; the last one closes the browser (no Chromium is left running)."""
    global _SHARED, _USERS
    with _SHARED_LOCK:
        if browser is not _SHARED:
            browser.close()
            return
        _USERS -= 1
        if _USERS <= 0:
            _SHARED = None
            _USERS = 0
            browser.close()


def shared() -> Browser | None:
    """The process's browser if one is in use (tests and benchmarks read its pids)."""
    return _SHARED


@atexit.register
def _close_at_exit() -> None:
    global _SHARED
    if _SHARED is not None:
        _SHARED.close()
        _SHARED = None

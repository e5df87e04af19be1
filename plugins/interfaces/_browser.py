"""Headless Chromium through Playwright, for the viser interface (private).

**One browser per host, a page per rollout.** By default (``mode="shared"``) this process runs
neither Chromium nor Playwright: it asks the host's browser service (:mod:`._browser_host`) for a
page, starting the service under a lock file if no worker of this machine has yet, and drives
that page through the service's socket. Every worker of the host shares that Chromium (or a
small pool: ``pages_per_browser`` pages each, at most ``max_browsers``), so a rollout costs a
page, not a browser and a Playwright driver. The service ends when its last worker has gone,
kill -9 included (see :mod:`._browser_host`). ``mode="process"`` is the old way, Playwright and
a Chromium of this process's own (kept for comparison and for hosts where a service cannot run).

In this process one :class:`Browser` is shared by every interface instance and reused across
rollouts: :func:`acquire` builds it, :func:`release` drops it when its last user is done
(``Interface.close()``, when the worker ends). Playwright's async API runs on a thread of its own
with its own event loop, so callers may sit on any thread, inside a running asyncio loop too.

Debian's ``/usr/bin/chromium`` is driven as it is; ``playwright install`` is never needed. A page
whose renderer crashed, a browser that died, or a page that stopped answering raises
:class:`BrowserCrashed`; the caller opens a new page (the service relaunches a dead browser,
:meth:`ServiceClient.call` starts a new service if the old one has gone) and tries again.
Nothing waits without a bound.

**The agent's page draws only when asked** (:data:`AGENT_PAGE`, injected before viser's own
scripts): its animation frames are held, and one runs per picture; the point cloud and the grid
(the *static layer*) are drawn into a cached colour and depth buffer once per camera, size and
cloud, and a picture after a target move only copies that buffer back and draws the grippers,
gizmo and labels over it (the same pixels as a full draw; the tests compare them).

Frame acknowledgement: the server writes a fresh token into the page's DOM *after* the scene
update; viser applies its messages in order, so when the token is in the DOM the update has been
committed, and the frame drawn next shows it. No fixed sleeps.
"""

from __future__ import annotations

import asyncio
import atexit
import base64
import contextlib
import fcntl
import hashlib
import json
import os
import select
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, Literal, TypeVar

T = TypeVar("T")

CHROMIUM = "/usr/bin/chromium"
#: Bound on one page call (load a URL, add a style, resize, run a script). Generous: a page that
#: stops answering is replaced, and on 2 shared cores under a load of 40 (8 rollouts and other
#: jobs) a page's first load has taken over 15 s.
CALL_TIMEOUT_S = 90.0
#: What Playwright 1.66 passes as ``--disable-features`` (its ``chromiumSwitches.ts``); a test
#: checks that the installed Playwright's list is still part of it.
PLAYWRIGHT_DISABLED_FEATURES = (
    "AvoidUnnecessaryBeforeUnloadCheckSync", "DestroyProfileOnBrowserClose", "HttpsUpgrades",
    "HttpsFirstBalancedModeAutoEnable", "LensOverlay", "MediaRouter", "PaintHolding",
    "SuppressFullscreenFromUnfocusedView", "ThirdPartyStoragePartitioning",
    "AvoidCorsURLLoaderRestartOnRedirect", "TcpPortRandomizationWin", "OptimizationHints",
    "NetworkTimeServiceQuerying", "AimEnabled", "PreconnectToSearch",
)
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
    # Headless Chromium still builds each window's omnibox popup as a WebUI page, one renderer
    # (about 30 MB) per browser context, i.e. per rollout here. Chromium reads only the last
    # --disable-features, so Playwright's own list (PLAYWRIGHT_DISABLED_FEATURES) is repeated.
    "--disable-features=" + ",".join((*PLAYWRIGHT_DISABLED_FEATURES, "WebUIOmniboxPopup",
                                      "WebUIOmniboxAimPopup")),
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
#: instead of inside the next animation frame, which the agent's page only runs for a picture.
APPLY_ON_ARRIVAL = """(() => {
  Object.defineProperty(Document.prototype, 'hidden', { get() { return true; },
                                                        configurable: true });
})();"""

#: The agent's page runtime (injected before viser's scripts), ``window.__hevo``:
#:
#: * frames on demand: ``requestAnimationFrame`` callbacks are held; :js:`frame()` runs the ones
#:   waiting, once. viser asks for a quarter second of frames after every update ("settle"), which
#:   on software WebGL is 2-3 full draws per picture; here it is exactly one, and none between
#:   pictures.
#: * layers: the renderer (taken from the scene's ``onBeforeRender``) draws the static nodes
#:   (``staticNames``: grid, axes, cloud) once into a framebuffer of its own (colour and
#:   depth+stencil, the formats of the canvas's, so ``blitFramebuffer`` copies both) and, while
#:   the camera, the size, the static nodes and ``staticVersion`` stay the same, every later frame
#:   blits it back and draws only the rest (grippers, gizmo, drop line, labels) over it, depth
#:   tested against the cloud as in a full draw.
AGENT_PAGE = r"""(() => {
  if (window.__hevo) return;
  const H = window.__hevo = { queue: [], next: 1, renderer: null, orig: null, key: null,
    fbo: null, staticVersion: 0, staticNames: [], layered: true, hooked: false, rendered: 0,
    stats: { frames: 0, full: 0, composed: 0, static: 0 } };
  H.raf = window.requestAnimationFrame.bind(window);
  window.requestAnimationFrame = (cb) => { const id = H.next++; H.queue.push([id, cb]); return id; };
  window.cancelAnimationFrame = (id) => { H.queue = H.queue.filter((e) => e[0] !== id); };
  H.frame = () => {
    const q = H.queue;
    H.queue = [];
    const t = performance.now();
    H.stats.frames++;
    for (const [, cb] of q) { try { cb(t); } catch (e) { H.lastError = String(e); } }
  };
  H.hook = () => {
    const m = window.__viserMutable;
    if (!m || !m.scene) return false;
    if (!H.hooked) {
      H.hooked = true;
      const prev = m.scene.onBeforeRender;
      m.scene.onBeforeRender = function (r, ...rest) {
        if (!H.renderer) H.wrap(r);
        return prev.call(this, r, ...rest);
      };
    }
    return true;
  };
  H.wrap = (r) => {
    H.renderer = r;
    const orig = r.render.bind(r);
    H.orig = orig;
    r.render = (scene, camera) => {
      if (r.getRenderTarget() !== null) return orig(scene, camera);  // not the canvas
      H.rendered++;
      if (!H.layered) {
        H.key = null;
        H.stats.full++;
        return orig(scene, camera);
      }
      return H.compose(scene, camera);
    };
  };
  const within = (o, set) => {
    for (let p = o; p; p = p.parent) if (set.has(p)) return true;
    return false;
  };
  const above = (o, statics) => {
    for (const s of statics) for (let p = s.parent; p; p = p.parent) if (p === o) return true;
    return false;
  };
  H.compose = (scene, camera) => {
    const r = H.renderer, gl = r.getContext(), m = window.__viserMutable;
    const statics = H.staticNames.map((n) => m.nodeRefFromName[n]).filter((o) => o);
    const keep = new Set(statics);
    let sig = '';
    for (const s of statics) {
      s.traverse((o) => {
        sig += o.uuid + (o.visible ? '+' : '-') + (o.geometry ? o.geometry.uuid : '') + ';';
      });
    }
    camera.updateMatrixWorld();
    const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
    const key = camera.matrixWorld.elements.join(',') + '|' + camera.projectionMatrix.elements.join(',') +
      '|' + w + 'x' + h + '|' + H.staticVersion + '|' + sig;
    const scissor = gl.isEnabled(gl.SCISSOR_TEST);
    const saved = [];
    const hide = (o) => { saved.push([o, o.visible]); o.visible = false; };
    const restore = () => { while (saved.length) { const [o, v] = saved.pop(); o.visible = v; } };
    const bgMeshes = [];
    scene.traverse((o) => {
      if (o.material && m.backgroundMaterial && o.material === m.backgroundMaterial) bgMeshes.push(o);
    });
    if (key !== H.key || !H.fbo) {
      // the static layer: hide every node that is neither static nor above a static node
      scene.traverse((o) => { if (o.renderOrder >= 10001) hide(o); });  // viser's label batches
      for (const [name, o] of Object.entries(m.nodeRefFromName)) {
        if (!o || name === '' || within(o, keep) || above(o, statics)) continue;
        hide(o);
      }
      H.orig(scene, camera);
      restore();
      if (!H.fbo || H.fbo.w !== w || H.fbo.h !== h) {
        if (H.fbo) {
          gl.deleteFramebuffer(H.fbo.fb);
          gl.deleteRenderbuffer(H.fbo.c);
          gl.deleteRenderbuffer(H.fbo.d);
        }
        const fb = gl.createFramebuffer(), c = gl.createRenderbuffer(), d = gl.createRenderbuffer();
        gl.bindRenderbuffer(gl.RENDERBUFFER, c);
        gl.renderbufferStorage(gl.RENDERBUFFER, gl.RGBA8, w, h);
        gl.bindRenderbuffer(gl.RENDERBUFFER, d);
        // Chrome's default framebuffer is depth24+stencil8 whatever the context asked: a
        // depth blit needs the same format on both sides
        gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH24_STENCIL8, w, h);
        gl.bindRenderbuffer(gl.RENDERBUFFER, null);
        gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
        gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.RENDERBUFFER, c);
        gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_STENCIL_ATTACHMENT, gl.RENDERBUFFER, d);
        gl.bindFramebuffer(gl.FRAMEBUFFER, null);
        H.fbo = { fb, c, d, w, h };
      }
      if (scissor) gl.disable(gl.SCISSOR_TEST);
      gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
      gl.bindFramebuffer(gl.DRAW_FRAMEBUFFER, H.fbo.fb);
      gl.blitFramebuffer(0, 0, w, h, 0, 0, w, h, gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT, gl.NEAREST);
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
      if (scissor) gl.enable(gl.SCISSOR_TEST);
      H.key = key;
      H.stats.static++;
    } else {
      if (scissor) gl.disable(gl.SCISSOR_TEST);
      gl.bindFramebuffer(gl.READ_FRAMEBUFFER, H.fbo.fb);
      gl.bindFramebuffer(gl.DRAW_FRAMEBUFFER, null);
      gl.blitFramebuffer(0, 0, w, h, 0, 0, w, h, gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT, gl.NEAREST);
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
      if (scissor) gl.enable(gl.SCISSOR_TEST);
    }
    // the rest, over the static layer
    for (const o of statics) hide(o);
    for (const o of bgMeshes) hide(o);
    const autoClear = r.autoClear;
    r.autoClear = false;
    try { H.orig(scene, camera); } finally { r.autoClear = autoClear; restore(); }
    H.stats.composed++;
  };
  // One picture: run a frame (the update is committed: its token is in the DOM), then read the
  // canvas. `opts.encode` false draws only (a picture prepared off the critical path).
  H.draw = (opts) => {
    const m = window.__viserMutable;
    if (!H.hook()) return { error: 'the viewer is not mounted' };
    H.layered = !!opts.layered;
    H.staticVersion = opts.staticVersion;
    H.staticNames = opts.staticNames || [];
    const gl = m.canvas;
    if (gl.width !== opts.width || gl.height !== opts.height) {
      if (m.syncCanvasSize) m.syncCanvasSize(opts.width, opts.height);  // a resize not yet seen
    }
    const before = H.rendered;
    for (let i = 0; i < 3 && H.rendered === before; i++) {
      m.requestRender();
      H.frame();
    }
    if (H.rendered === before) return { error: 'the viewer did not draw' };
    return { width: gl.width, height: gl.height };
  };
})();"""

# Resolves when `pattern` matches the page's text (a MutationObserver sees the DOM commit that
# carries it), then after `frames` animation frames (the page's own, if hevo holds them); null on
# a timeout.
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
  const raf = window.__hevo ? window.__hevo.raf : window.requestAnimationFrame;
  for (let i = 0; i < frames; i++) await new Promise((r) => raf(() => r()));
  return { match: m[0], groups: m.slice(1), seen_ms: seen, total_ms: performance.now() - t0 };
}"""

# The same wait, then one frame drawn on demand (AGENT_PAGE) and the picture straight from the
# WebGL drawing buffer (viser keeps it: preserveDrawingBuffer), over white as the page shows it:
# no compositor round trip, and the pixels are those of the frame just drawn.
_WAIT_AND_DRAW = """async ([pattern, timeoutMs, mime, quality, opts]) => {
  const wait = """ + _WAIT_TEXT + """;
  const got = await wait([pattern, 0, timeoutMs]);
  if (got === null) return null;
  const t0 = performance.now();
  const H = window.__hevo;
  if (!H) return { error: 'the page has no hevo runtime' };
  const drawn = H.draw(opts);
  if (drawn.error) return drawn;
  const gl = window.__viserMutable.canvas;
  const t1 = performance.now();
  got.frame_ms = t1 - t0;
  got.width = gl.width;
  got.height = gl.height;
  got.stats = Object.assign({}, H.stats);
  if (!opts.encode) {
    // make the GPU finish now (off the critical path), not at the next picture
    const ctx = gl.getContext('webgl2');
    if (ctx) ctx.readPixels(0, 0, 1, 1, ctx.RGBA, ctx.UNSIGNED_BYTE, new Uint8Array(4));
    got.capture_ms = performance.now() - t1;
    return got;
  }
  const out = document.createElement('canvas');
  out.width = gl.width;
  out.height = gl.height;
  const ctx = out.getContext('2d');
  ctx.fillStyle = '#ffffff';
  ctx.fillRect(0, 0, out.width, out.height);
  ctx.drawImage(gl, 0, 0);
  const url = out.toDataURL(mime, quality);
  got.data = url.slice(url.indexOf(',') + 1);
  got.capture_ms = performance.now() - t1;
  return got;
}"""


class BrowserError(RuntimeError):
    """The browser cannot be started or used (missing executable, launch failure)."""


class BrowserCrashed(BrowserError):
    """The page or the browser died, or stopped answering; open a new page and retry."""


class _ServiceLost(BrowserCrashed):
    """The connection to the host's browser service broke (the service has gone)."""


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


class Page:
    """A page showing one URL at a given viewport size: :class:`AgentPage` (Playwright in this
    process) or :class:`RemotePage` (a page of the host's browser service)."""

    width: int
    height: int
    crashed: bool

    @property
    def alive(self) -> bool:
        raise NotImplementedError

    def goto(self, url: str, timeout: float = CALL_TIMEOUT_S) -> None:
        raise NotImplementedError

    def add_style(self, css: str) -> None:
        raise NotImplementedError

    def _resize(self, width: int, height: int) -> None:
        raise NotImplementedError

    def evaluate(self, js: str, arg: Any = None, timeout: float = CALL_TIMEOUT_S) -> Any:
        raise NotImplementedError

    def screenshot(self, fmt: str = "png", quality: int = 85) -> bytes:
        """The viewport as PNG or JPEG, straight from the compositor (CDP
        ``Page.captureScreenshot`` with ``optimizeForSpeed``)."""
        raise NotImplementedError

    def crash(self) -> None:
        """Crash this page's renderer on purpose (tests)."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def set_size(self, width: int, height: int) -> None:
        if (width, height) != (self.width, self.height):
            self._resize(width, height)
            self.width, self.height = width, height

    def wait_for_text(self, pattern: str, frames: int, timeout: float) -> dict[str, Any]:
        """Wait until ``pattern`` (a JS regular expression) matches the page's text, then for
        ``frames`` more animation frames. Raises :class:`BrowserCrashed` on a timeout."""
        res = self.evaluate(_WAIT_TEXT, [pattern, frames, timeout * 1000], timeout + 10)
        if res is None:
            self.crashed = True  # a page that stopped applying messages is as good as dead
            raise BrowserCrashed(f"the page did not show {pattern!r} within {timeout:.0f} s")
        return dict(res)

    def draw(self, pattern: str, timeout: float, *, fmt: str = "png", quality: int = 85,
             layered: bool = True, static_version: int = 0,
             static_names: tuple[str, ...] = (), encode: bool = True
             ) -> tuple[bytes, dict[str, Any]]:
        """Wait until ``pattern`` is in the page's text (the update is committed), draw one
        frame on demand (the static layer again only if it changed) and, with ``encode``, read
        the canvas's pixels encoded in the page (one round trip). Returns the bytes (empty
        without ``encode``) and the page's timings."""
        mime = "image/jpeg" if fmt in ("jpeg", "jpg") else "image/png"
        opts = {"layered": layered, "staticVersion": static_version,
                "staticNames": list(static_names), "encode": encode,
                "width": self.width, "height": self.height}
        res = self.evaluate(_WAIT_AND_DRAW, [pattern, timeout * 1000, mime, quality / 100.0,
                                             opts], timeout + 20)
        if res is None:
            self.crashed = True
            raise BrowserCrashed(f"the page did not show {pattern!r} within {timeout:.0f} s")
        if "error" in res:
            self.crashed = True
            raise BrowserCrashed(f"the page could not draw: {res['error']}")
        if (res["width"], res["height"]) != (self.width, self.height):
            raise BrowserCrashed(f"the canvas is {res['width']}x{res['height']}, not "
                                 f"{self.width}x{self.height} (a resize did not land)")
        data = base64.b64decode(res.pop("data")) if encode else b""
        return data, dict(res)


class AgentPage(Page):
    """A page of this process's own browser (``mode="process"``), in a browser context of its
    own."""

    def __init__(self, browser: Browser, context: Any, page: Any, width: int, height: int
                 ) -> None:
        self._browser = browser
        self._context = context
        self._page = page
        self._cdp: Any = None
        self.width = width
        self.height = height
        self.crashed = False
        self.generation = browser.generation
        page.on("crash", lambda *_: setattr(self, "crashed", True))
        page.on("close", lambda *_: setattr(self, "crashed", True))

    @property
    def alive(self) -> bool:
        return (not self.crashed and self._browser.connected
                and self.generation == self._browser.generation)

    def _call(self, coro: Coroutine[Any, Any, T], timeout: float) -> T:
        if not self.alive:
            coro.close()
            raise BrowserCrashed("the page or its browser has gone")
        loop = self._browser._loop
        assert loop is not None  # a process browser has its loop while it has pages
        try:
            return loop.run(coro, timeout)
        except TimeoutError as e:
            self.crashed = True
            raise BrowserCrashed(f"the page did not answer within {timeout:.0f} s") from e
        except Exception as e:
            from playwright.async_api import Error as PlaywrightError

            if isinstance(e, PlaywrightError) and (_is_crash(e) or not self.alive):
                self.crashed = True
                raise BrowserCrashed(f"the page crashed: {e}") from e
            raise

    def goto(self, url: str, timeout: float = CALL_TIMEOUT_S) -> None:
        self._call(self._page.goto(url, wait_until="load", timeout=timeout * 1000), timeout + 5)

    def add_style(self, css: str) -> None:
        self._call(self._page.add_style_tag(content=css), CALL_TIMEOUT_S)

    def _resize(self, width: int, height: int) -> None:
        self._call(self._page.set_viewport_size({"width": width, "height": height}),
                   CALL_TIMEOUT_S)

    def evaluate(self, js: str, arg: Any = None, timeout: float = CALL_TIMEOUT_S) -> Any:
        return self._call(self._page.evaluate(js, arg), timeout)

    def screenshot(self, fmt: str = "png", quality: int = 85) -> bytes:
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

        return base64.b64decode(self._call(capture(), CALL_TIMEOUT_S))

    def crash(self) -> None:
        loop = self._browser._loop
        if loop is not None:
            with contextlib.suppress(Exception):
                loop.run(self._page.goto("chrome://crash", timeout=5000), 10)
        self.crashed = True

    def close(self) -> None:
        loop = self._browser._loop
        if loop is not None and self._browser.connected and \
                self.generation == self._browser.generation:
            with contextlib.suppress(Exception):
                loop.run(self._context.close(), 10)
        self.crashed = True


class RemotePage(Page):
    """A page of the host's browser service (``mode="shared"``): every call is a request over
    the service's socket, answered by the host's only Playwright."""

    def __init__(self, browser: Browser, page_id: int, width: int, height: int) -> None:
        self._browser = browser
        self.id = page_id
        self.width = width
        self.height = height
        self.crashed = False

    @property
    def alive(self) -> bool:
        svc = self._browser.service
        return not self.crashed and svc is not None and svc.connected

    def _call(self, op: str, timeout: float, **args: Any) -> Any:
        svc = self._browser.service
        if not self.alive or svc is None:
            raise BrowserCrashed("the page or its browser has gone")
        try:
            return svc.call({"op": op, "page": self.id, "timeout": timeout, **args},
                            timeout + 15)["value"]
        except BrowserCrashed:
            self.crashed = True
            raise

    def goto(self, url: str, timeout: float = CALL_TIMEOUT_S) -> None:
        self._call("goto", timeout, url=url)

    def add_style(self, css: str) -> None:
        self._call("style", CALL_TIMEOUT_S, css=css)

    def _resize(self, width: int, height: int) -> None:
        self._call("size", CALL_TIMEOUT_S, width=width, height=height)

    def evaluate(self, js: str, arg: Any = None, timeout: float = CALL_TIMEOUT_S) -> Any:
        return self._call("evaluate", timeout, js=js, arg=arg)

    def screenshot(self, fmt: str = "png", quality: int = 85) -> bytes:
        return base64.b64decode(self._call("screenshot", CALL_TIMEOUT_S, format=fmt,
                                           quality=quality))

    def crash(self) -> None:
        with contextlib.suppress(BrowserError):
            self._call("crash", 10)
        self.crashed = True

    def close(self) -> None:
        svc = self._browser.service
        if svc is not None and svc.connected:
            with contextlib.suppress(BrowserError):
                svc.call({"op": "close", "page": self.id}, 20)
        self.crashed = True


# ---------------------------------------------------------------------- the host's service


def service_root() -> Path:
    """Where the host's browser services keep their lock and socket: ``$HEVO_BROWSER_DIR`` or
    ``/tmp/hevo-browser-<uid>``, a directory only this user may enter."""
    root = Path(os.environ.get("HEVO_BROWSER_DIR") or f"/tmp/hevo-browser-{os.getuid()}")
    root.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = root.lstat()
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise BrowserError(
            f"{root} must be a directory of this user's that only it can enter (mode 0700); "
            "remove it or set HEVO_BROWSER_DIR to another place")
    return root


def service_key(executable: str, args: tuple[str, ...], pages_per_browser: int,
                max_browsers: int) -> str:
    """One service per browser setup: workers with other flags get a service of their own."""
    from playwright._repo_version import version

    from ._browser_host import PROTOCOL

    raw = json.dumps([executable, list(args), pages_per_browser, max_browsers, version,
                      PROTOCOL])
    return hashlib.sha256(raw.encode()).hexdigest()[:16]


class ServiceClient:
    """This process's connection to the host's browser service: held open while the process
    uses the browser (the service counts its users by these connections)."""

    def __init__(self, executable: str, args: tuple[str, ...], *, pages_per_browser: int = 8,
                 max_browsers: int = 4, linger_s: float = 3.0) -> None:
        self.executable = executable
        self.args = tuple(args)
        self.pages_per_browser = pages_per_browser
        self.max_browsers = max_browsers
        self.linger_s = linger_s
        self.dir = service_root() / service_key(executable, self.args, pages_per_browser,
                                                 max_browsers)
        self._sock: socket.socket | None = None
        self._file: Any = None
        self._lock = threading.Lock()
        self.service_pid: int | None = None
        self.started_service = False
        self.reconnects = -1  # connections after the first

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def open(self, timeout: float = 90.0) -> None:
        """Connect to the host's service, starting it under the lock file if none runs."""
        if self._sock is not None:
            return
        self.dir.mkdir(mode=0o700, exist_ok=True)
        deadline = time.monotonic() + timeout
        fd = os.open(self.dir / "lock", os.O_RDWR | os.O_CREAT, 0o600)
        try:
            while True:  # a bounded wait for the lock (the service holds it while it ends)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise BrowserError(f"the browser service's lock {self.dir / 'lock'} "
                                           f"stayed taken for {timeout:.0f} s") from None
                    time.sleep(0.02)
            try:
                self._connect()
            except (FileNotFoundError, ConnectionRefusedError):
                self._start(deadline)
                self._connect()
                self.started_service = True
        finally:
            os.close(fd)

    def _connect(self) -> None:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.settimeout(30)
            s.connect(str(self.dir / "ctl.sock"))
        except BaseException:
            s.close()
            raise
        s.set_inheritable(False)
        self._sock = s
        self._file = s.makefile("rb")
        reply = self._request_locked({"op": "hello", "pid": os.getpid()}, 30)
        self.service_pid = int(reply["service_pid"])

    def _start(self, deadline: float) -> None:
        log = self.dir / "service.log"
        if log.exists() and log.stat().st_size > 1 << 20:
            log.unlink()
        r, w = os.pipe()
        try:
            with open(log, "ab") as err:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "hevo.plugins.interfaces._browser_host",
                     "--dir", str(self.dir), "--executable", self.executable,
                     "--args", json.dumps([*FLAGS, *self.args]),
                     "--pages-per-browser", str(self.pages_per_browser),
                     "--max-browsers", str(self.max_browsers),
                     "--linger-s", str(self.linger_s), "--ready-fd", str(w), "--detach"],
                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                    pass_fds=(w,), start_new_session=True, close_fds=True)
            os.close(w)
            w = -1
            proc.wait(30)  # the first process forks the service and exits at once
            got = b""
            while b"\n" not in got:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([r], [], [], left)[0]:
                    raise BrowserError(f"the browser service did not start; see {log}")
                chunk = os.read(r, 64)
                if not chunk:
                    raise BrowserError(f"the browser service ended at start; see {log}")
                got += chunk
        finally:
            os.close(r)
            if w >= 0:
                os.close(w)

    def _request_locked(self, msg: dict[str, Any], timeout: float) -> dict[str, Any]:
        assert self._sock is not None and self._file is not None
        self._sock.settimeout(timeout)
        try:
            self._sock.sendall((json.dumps(msg) + "\n").encode())
            line = self._file.readline()
        except TimeoutError as e:
            # a reply may still be on its way: this connection is out of step, drop it (its
            # pages go with it; the next call connects again)
            self._drop()
            raise BrowserCrashed(f"the browser service did not answer within {timeout:.0f} s"
                                 ) from e
        except OSError as e:
            self._drop()
            raise _ServiceLost(f"the browser service has gone ({type(e).__name__}: {e})") from e
        if not line:
            self._drop()
            raise _ServiceLost("the browser service has gone")
        reply: dict[str, Any] = json.loads(line)
        if reply.get("op") == "error":
            if reply.get("crashed"):
                raise BrowserCrashed(str(reply.get("message")))
            raise BrowserError(f"browser service: {reply.get('message')}")
        return reply

    def call(self, msg: dict[str, Any], timeout: float = 150.0) -> dict[str, Any]:
        """One request and its reply. A service that has gone is replaced (connecting to, or
        starting, another): a request about no page is sent again there; one about a page
        raises :class:`BrowserCrashed`, since the page went with the service."""
        with self._lock:
            for attempt in (0, 1):
                if self._sock is None:
                    self.open()
                    self.reconnects += 1
                try:
                    return self._request_locked(msg, timeout)
                except _ServiceLost:
                    if attempt or "page" in msg:
                        raise
            raise AssertionError("unreachable")

    def status(self) -> dict[str, Any]:
        return self.call({"op": "status"}, 30)

    def _drop(self) -> None:
        if self._file is not None:
            with contextlib.suppress(OSError):
                self._file.close()
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
        self._sock = None
        self._file = None

    def close(self) -> None:
        with self._lock:
            self._drop()


# ---------------------------------------------------------------------- the process's browser


class Browser:
    """Chromium driven by Playwright: the host's shared one (``mode="shared"``: pages of the
    host's browser service, :class:`ServiceClient`; no Playwright in this process) or one of this
    process's own (``"process"``). Use :func:`acquire` rather than building one."""

    def __init__(self, executable: str = CHROMIUM, args: tuple[str, ...] = (),
                 mode: Literal["shared", "process"] = "shared", *,
                 pages_per_browser: int = 8, max_browsers: int = 4) -> None:
        self.executable = executable
        self.args = tuple(args)
        self.mode = mode
        self.pages_per_browser = pages_per_browser
        self.max_browsers = max_browsers
        self._loop: _Loop | None = None
        self._pw: Any = None
        self._browser: Any = None
        self.service: ServiceClient | None = None
        self.generation = 0  # bumped by every (re)launch; pages of an older one are gone
        self.browser_pid: int | None = None
        self.launches = 0  # browsers this process has had pages on (a crash makes one more)
        self.launch_s: float | None = None
        self._lock = threading.Lock()

    @property
    def key(self) -> tuple[Any, ...]:
        return (self.executable, self.args, self.mode, self.pages_per_browser, self.max_browsers)

    @property
    def connected(self) -> bool:
        if self.mode == "shared":
            return self.service is not None and self.service.connected
        b = self._browser
        return b is not None and b.is_connected()

    def _check(self) -> None:
        if not Path(self.executable).exists():
            raise BrowserError(
                f"no Chromium at {self.executable}; install Debian's package "
                "(apt-get install -y chromium) or set the interface's chromium option. "
                "Never `playwright install`: hevo drives the system browser")

    def _launch(self) -> None:
        self._check()
        if self.mode == "shared":
            t0 = time.monotonic()
            if self.service is None:
                self.service = ServiceClient(self.executable, self.args,
                                             pages_per_browser=self.pages_per_browser,
                                             max_browsers=self.max_browsers)
            self.service.open()
            self.launch_s = time.monotonic() - t0
            return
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

        if self._loop is None:
            self._loop = _Loop()
        t0 = time.monotonic()
        try:
            self._loop.run(start(), 90)
        except Exception as e:
            raise BrowserError(f"could not launch {self.executable}: {type(e).__name__}: {e}"
                               ) from e
        self.launches += 1
        self.generation += 1
        self.launch_s = time.monotonic() - t0

    def ensure(self) -> None:
        """Connect to the service (or launch this process's browser), again if it died."""
        with self._lock:
            if not self.connected:
                self._launch()

    def new_page(self, width: int, height: int, init_scripts: tuple[str, ...] = ()) -> Page:
        self.ensure()
        if self.mode == "shared":
            assert self.service is not None
            got = self.service.call({"op": "new_page", "width": width, "height": height,
                                     "scripts": list(init_scripts)})
            if got.get("generation") != self.generation or got.get("browser_pid") != \
                    self.browser_pid:
                self.generation = int(got.get("generation") or 0)
                self.browser_pid = got.get("browser_pid")
                self.launches += 1
            return RemotePage(self, int(got["page"]), width, height)

        async def make() -> Any:
            ctx = await self._browser.new_context(viewport={"width": width, "height": height},
                                                  device_scale_factor=1)
            for js in init_scripts:
                await ctx.add_init_script(js)
            return ctx, await ctx.new_page()

        assert self._loop is not None
        try:
            ctx, page = self._loop.run(make(), 30)
        except Exception as e:
            raise BrowserCrashed(f"could not open a page: {type(e).__name__}: {e}") from e
        return AgentPage(self, ctx, page, width, height)

    # ------------------------------------------------------------------ processes
    def pids(self) -> list[int]:
        """Processes of the browser: for a shared one, the host service's (its Playwright
        driver and Chromiums, every worker's pages); otherwise this process's Playwright driver
        and Chromium."""
        if self.mode == "shared":
            if self.service is None or self.service.service_pid is None:
                return []
            from ._browser_host import descendants

            return [self.service.service_pid, *descendants(self.service.service_pid)]
        return [p for p in _descendants(os.getpid())
                if any(k in _cmdline(p) for k in ("chromium", "playwright", "node"))]

    def main_pid(self) -> int | None:
        """Chromium's browser process (the one without ``--type=``)."""
        if self.mode == "shared":
            return self.browser_pid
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
        if self.service is not None:
            self.service.close()  # the service counts this process out, and closes its pages
            self.service = None
        if self._loop is None:
            return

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
        self._loop = None


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat_ = f.read()
        except OSError:
            continue
        ppid = int(stat_.rsplit(")", 1)[1].split()[1])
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


def pss_bytes(pid: int) -> int:
    """Proportional set size of one process (its private memory plus its share of what it
    shares with others), from ``/proc/PID/smaps_rollup``; 0 if it has gone."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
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


def acquire(executable: str = CHROMIUM, args: tuple[str, ...] = (),
            mode: Literal["shared", "process"] = "shared", *, pages_per_browser: int = 8,
            max_browsers: int = 4) -> Browser:
    """The process's browser (created, not yet connected, on first use); pair with
    :func:`release`. Interfaces with other executables, flags or modes get one of their own."""
    global _SHARED, _USERS
    with _SHARED_LOCK:
        key = (executable, tuple(args), mode, pages_per_browser, max_browsers)
        if _SHARED is not None and _SHARED.key != key:
            return Browser(executable, args, mode, pages_per_browser=pages_per_browser,
                           max_browsers=max_browsers)
        if _SHARED is None:
            _SHARED = Browser(executable, args, mode, pages_per_browser=pages_per_browser,
                              max_browsers=max_browsers)
        _USERS += 1
        return _SHARED


def release(browser: Browser) -> None:
    """Drop one use; the last one closes the browser (or leaves the host's service)."""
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

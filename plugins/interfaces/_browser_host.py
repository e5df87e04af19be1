"""The host's browser service for the viser interface (private): one Chromium (or a small pool)
shared by every worker process of this machine, each rollout on a page of its own.

Run as ``python -m hevo.plugins.interfaces._browser_host --dir DIR ...``; workers never start it
by hand: :meth:`hevo.plugins.interfaces._browser.ServiceClient.open` starts it on demand, under
a lock file, when the first worker of the host needs a page, and every later worker connects to
the running one.

It is a page server: the only Playwright of the host runs here (one Node.js driver for all), it
launches Debian's ``/usr/bin/chromium`` itself, and each worker asks over a Unix socket for pages
(a browser context each) and for what to do with them (load a URL, set the viewport, run a
script, draw a picture). Workers run no Node.js and no Chromium of their own, which is most of
what a viser rollout used to cost. The socket lives in a directory only the user can enter
(0700), is itself 0600, and a peer of another uid (``SO_PEERCRED``) is refused; nothing listens
on the network.

Lifetime, so that no Chromium outlives its users:

* every worker keeps its connection open while it uses the browser; the kernel closes it when
  the worker dies, kill -9 included, and the worker's pages go with it. When the last connection
  closes the service waits ``--linger-s`` (a worker replaced between rollouts takes the browser
  over), then, holding the lock file so that no worker can be connecting, removes its socket,
  closes its browsers and ends;
* a driver killed with -9 takes its workers with it (the local executor's orphan watch), hence
  their connections, hence the service;
* if the service itself is killed, Playwright's driver sees its pipe close and ends, and
  Chromium, which the driver drives over a pipe, ends when that pipe closes.

A browser that crashes (or disconnects) is relaunched when a page is next asked for; every page
on it answers ``crashed`` at once, so the worker opens a new page (on the relaunched browser) and
pushes its scene again; a call in flight when it crashed fails the same way, never hangs (every
call has a timeout). A browser relaunched ``--max-crashes`` times within a minute is not
relaunched again: its workers get an error.

Protocol on the socket: newline-delimited JSON objects, one reply per request, in order.
``{"op": "hello"}`` -> ``{"op": "ok", "service_pid"}``; ``{"op": "new_page", "width", "height",
"scripts"}`` -> ``{"op": "page", "page", "browser", "generation", "browser_pid"}``; page calls
``{"op": "goto"|"style"|"size"|"evaluate"|"screenshot"|"crash"|"close", "page", ...}`` ->
``{"op": "result", "value"}``; ``{"op": "status"}`` -> the pool, its pids, its pages. A failure is
``{"op": "error", "message", "crashed": bool}``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import fcntl
import json
import os
import signal
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

PROTOCOL = 2


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (zombies excluded), from /proc."""
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if rest[0] == "Z":
            continue
        kids.setdefault(int(rest[1]), []).append(int(d))
    out: list[int] = []
    todo = list(kids.get(pid, []))
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(kids.get(p, []))
    return sorted(out)


class Crashed(Exception):
    """The page or its browser has gone."""


def _crash_text(e: BaseException) -> bool:
    text = f"{type(e).__name__}: {e}".lower()
    return any(k in text for k in ("closed", "crash", "disconnected", "target", "connection"))


@dataclass
class _Slot:
    """One browser of the pool."""

    id: int
    generation: int = 0
    browser: Any = None
    browser_pid: int | None = None
    pages: set[int] = field(default_factory=set)
    launches: list[float] = field(default_factory=list)
    error: str | None = None
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)

    @property
    def live(self) -> bool:
        return self.browser is not None and self.browser.is_connected()


@dataclass
class _Page:
    id: int
    slot: _Slot
    generation: int
    context: Any
    page: Any
    cdp: Any = None
    crashed: bool = False

    @property
    def alive(self) -> bool:
        return (not self.crashed and self.slot.live
                and self.slot.generation == self.generation)


class Service:
    def __init__(self, args: argparse.Namespace) -> None:
        self.dir = Path(args.dir)
        self.executable = args.executable
        self.chrome_args: list[str] = json.loads(args.args)
        self.pages_per_browser = max(1, args.pages_per_browser)
        self.max_browsers = max(1, args.max_browsers)
        self.linger_s = max(0.0, args.linger_s)
        self.max_crashes = max(1, args.max_crashes)
        self.slots: list[_Slot] = []
        self.pages: dict[int, _Page] = {}
        self.connections = 0
        self._next = 0
        self._reaper: asyncio.Task[None] | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._stop = asyncio.Event()
        self._pw: Any = None
        self._launching = asyncio.Lock()  # one launch at a time: its new pid is found by diff

    def _id(self) -> int:
        self._next += 1
        return self._next

    def _spawn(self, coro: Any) -> asyncio.Task[None]:
        task: asyncio.Task[None] = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)  # the loop keeps only a weak reference
        task.add_done_callback(self._tasks.discard)
        return task

    # ------------------------------------------------------------------ browsers
    async def _ensure(self, slot: _Slot) -> None:
        """Launch ``slot``'s browser if it is not running (a crash, or the first page)."""
        async with slot.lock, self._launching:
            if slot.live:
                return
            now = time.monotonic()
            slot.launches = [t for t in slot.launches if now - t < 60.0]
            if len(slot.launches) > self.max_crashes:
                slot.error = (f"the browser was launched {len(slot.launches)} times within a "
                              "minute (it keeps crashing); not launched again for now")
                raise RuntimeError(slot.error)
            slot.launches.append(now)
            if slot.browser is not None:
                with contextlib.suppress(Exception):
                    await slot.browser.close()
            if self._pw is None:
                from playwright.async_api import async_playwright

                self._pw = await async_playwright().start()
            before = set(self._chromium_pids())
            try:
                slot.browser = await self._pw.chromium.launch(
                    executable_path=self.executable, headless=True, args=self.chrome_args,
                    handle_sigint=False, handle_sigterm=False, handle_sighup=False,
                    timeout=90000)
            except Exception as e:
                slot.browser = None
                slot.error = f"could not launch {self.executable}: {type(e).__name__}: {e}"
                raise RuntimeError(slot.error) from e
            slot.error = None
            slot.generation += 1
            new = [p for p in self._chromium_pids() if p not in before]
            slot.browser_pid = new[0] if new else None

    def _chromium_pids(self) -> list[int]:
        """Chromium browser processes (no ``--type=``) below this service, oldest first."""
        name = self.executable.rsplit("/", 1)[-1].encode()
        out = []
        for p in descendants(os.getpid()):
            try:
                with open(f"/proc/{p}/cmdline", "rb") as f:
                    argv = f.read().split(b"\0")
            except OSError:
                continue
            if argv and argv[0].rsplit(b"/", 1)[-1] == name and \
                    not any(a.startswith(b"--type=") for a in argv):
                out.append(p)
        return out

    def _pick(self) -> _Slot:
        free = [s for s in self.slots if len(s.pages) < self.pages_per_browser]
        if free:
            return min(free, key=lambda s: len(s.pages))
        if len(self.slots) < self.max_browsers:
            slot = _Slot(self._id())
            self.slots.append(slot)
            return slot
        return min(self.slots, key=lambda s: len(s.pages))

    async def _new_page(self, owner: set[int], width: int, height: int,
                        scripts: list[str]) -> dict[str, Any]:
        slot = self._pick()
        await self._ensure(slot)
        ctx = await slot.browser.new_context(viewport={"width": width, "height": height},
                                             device_scale_factor=1)
        for js in scripts:
            await ctx.add_init_script(js)
        page = await ctx.new_page()
        pg = _Page(self._id(), slot, slot.generation, ctx, page)
        page.on("crash", lambda *_: setattr(pg, "crashed", True))
        page.on("close", lambda *_: setattr(pg, "crashed", True))
        self.pages[pg.id] = pg
        slot.pages.add(pg.id)
        owner.add(pg.id)
        return {"op": "page", "page": pg.id, "browser": slot.id, "generation": slot.generation,
                "browser_pid": slot.browser_pid}

    async def _close_page(self, pid: int) -> None:
        pg = self.pages.pop(pid, None)
        if pg is None:
            return
        pg.slot.pages.discard(pid)
        if pg.slot.live and pg.slot.generation == pg.generation:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(pg.context.close(), 10)
        if not pg.slot.pages and len(self.slots) > 1:
            await self._close_slot(pg.slot)  # a spare browser of the pool goes

    async def _close_slot(self, slot: _Slot) -> None:
        if slot in self.slots:
            self.slots.remove(slot)
        if slot.browser is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(slot.browser.close(), 10)
            slot.browser = None

    async def _page_call(self, pg: _Page, msg: dict[str, Any]) -> Any:
        op = msg["op"]
        timeout = float(msg.get("timeout", 30.0))
        page = pg.page
        if op == "crash":  # tests: crash the renderer on purpose
            with contextlib.suppress(Exception):
                await page.goto("chrome://crash", timeout=5000)
            pg.crashed = True
            return None
        if not pg.alive:
            raise Crashed("the page or its browser has gone")
        try:
            if op == "goto":
                coro: Any = page.goto(msg["url"], wait_until="load", timeout=timeout * 1000)
            elif op == "style":
                coro = page.add_style_tag(content=msg["css"])
            elif op == "size":
                coro = page.set_viewport_size({"width": int(msg["width"]),
                                               "height": int(msg["height"])})
            elif op == "evaluate":
                coro = page.evaluate(msg["js"], msg.get("arg"))
            elif op == "screenshot":
                coro = self._screenshot(pg, msg)
            else:
                raise ValueError(f"unknown page call {op!r}")
            value = await asyncio.wait_for(coro, timeout)
            return value if op in ("evaluate", "screenshot") else None
        except TimeoutError as e:
            pg.crashed = True  # a page that stopped answering is as good as dead
            raise Crashed(f"the page did not answer within {timeout:.0f} s") from e
        except Exception as e:
            from playwright.async_api import Error as PlaywrightError

            if isinstance(e, PlaywrightError) and (_crash_text(e) or not pg.alive):
                pg.crashed = True
                raise Crashed(f"the page crashed: {e}") from e
            raise

    async def _screenshot(self, pg: _Page, msg: dict[str, Any]) -> str:
        jpeg = msg.get("format") in ("jpeg", "jpg")
        params: dict[str, Any] = {"format": "jpeg" if jpeg else "png", "optimizeForSpeed": True,
                                  "captureBeyondViewport": False, "fromSurface": True}
        if jpeg:
            params["quality"] = int(msg.get("quality", 85))
        if pg.cdp is None:
            pg.cdp = await pg.context.new_cdp_session(pg.page)
        res = await pg.cdp.send("Page.captureScreenshot", params)
        return str(res["data"])

    def status(self) -> dict[str, Any]:
        return {"op": "status", "service_pid": os.getpid(),
                "pids": [os.getpid(), *descendants(os.getpid())],
                "connections": self.connections, "pages": len(self.pages),
                "browsers": [{"browser": s.id, "generation": s.generation,
                              "browser_pid": s.browser_pid, "pages": len(s.pages),
                              "live": s.live, "error": s.error} for s in self.slots]}

    # ------------------------------------------------------------------ connections
    async def _connection(self, reader: asyncio.StreamReader,
                          writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        try:
            cred = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                   struct.calcsize("3i"))
            _, uid, _ = struct.unpack("3i", cred)
        except OSError:
            uid = -1
        if uid != os.getuid():
            writer.close()
            return
        self.connections += 1
        if self._reaper is not None:
            self._reaper.cancel()
            self._reaper = None
        mine: set[int] = set()
        try:
            while True:
                line = await reader.readline()
                if not line:
                    break
                reply = await self._handle(mine, line)
                try:
                    out = json.dumps(reply)
                except (TypeError, ValueError) as e:
                    out = json.dumps({"op": "error", "crashed": False,
                                      "message": f"the reply is not JSON: {e}"})
                writer.write((out + "\n").encode())
                await writer.drain()
        except (ConnectionError, OSError, ValueError):
            pass
        finally:
            self.connections -= 1
            for pid in list(mine):
                await self._close_page(pid)
            with contextlib.suppress(Exception):
                writer.close()
            if not self.connections and not self._stop.is_set():
                self._reaper = self._spawn(self._reap())

    async def _handle(self, mine: set[int], line: bytes) -> dict[str, Any]:
        try:
            msg = json.loads(line)
            op = msg.get("op")
            if op == "hello":
                return {"op": "ok", "service_pid": os.getpid(), "protocol": PROTOCOL}
            if op == "status":
                return self.status()
            if op == "new_page":
                return await asyncio.wait_for(
                    self._new_page(mine, int(msg["width"]), int(msg["height"]),
                                   [str(s) for s in msg.get("scripts", [])]), 180)
            pid = int(msg.get("page", -1))
            if pid not in mine:
                raise Crashed(f"no page {pid} of this worker (it has gone)")
            if op == "close":
                mine.discard(pid)
                await self._close_page(pid)
                return {"op": "result", "value": None}
            return {"op": "result", "value": await self._page_call(self.pages[pid], msg)}
        except Crashed as e:
            return {"op": "error", "message": str(e), "crashed": True}
        except Exception as e:
            return {"op": "error", "message": f"{type(e).__name__}: {e}", "crashed": False}

    async def _reap(self) -> None:
        await asyncio.sleep(self.linger_s)
        # hold the lock: a worker that is connecting holds it too, so it either got in
        # before (and we stay) or finds no socket after (and starts a new service)
        fd = os.open(self.dir / "lock", os.O_RDWR | os.O_CREAT, 0o600)
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    await asyncio.sleep(0.05)
            await asyncio.sleep(0)  # let a connection accepted meanwhile register
            if self.connections:
                return
            with contextlib.suppress(FileNotFoundError):
                (self.dir / "ctl.sock").unlink()
            self._stop.set()
        finally:
            os.close(fd)  # releases the lock

    async def run(self, ready_fd: int | None) -> None:
        sock = self.dir / "ctl.sock"
        with contextlib.suppress(FileNotFoundError):
            sock.unlink()
        server = await asyncio.start_unix_server(self._connection, path=str(sock),
                                                 limit=64 << 20)
        os.chmod(sock, 0o600)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            loop.add_signal_handler(sig, self._stop.set)
        if ready_fd is not None:
            os.write(ready_fd, b"ready\n")
            os.close(ready_fd)
        # with no connection at all (the worker that started us died first), go too
        self._reaper = self._spawn(self._reap())
        await self._stop.wait()
        server.close()
        for slot in list(self.slots):
            await self._close_slot(slot)
        if self._pw is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._pw.stop(), 10)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="hevo's per-host browser service (private)")
    ap.add_argument("--dir", required=True, help="state directory (0700): lock, socket")
    ap.add_argument("--executable", required=True)
    ap.add_argument("--args", default="[]", help="Chromium flags, a JSON list")
    ap.add_argument("--pages-per-browser", type=int, default=8)
    ap.add_argument("--max-browsers", type=int, default=4)
    ap.add_argument("--linger-s", type=float, default=3.0)
    ap.add_argument("--max-crashes", type=int, default=5)
    ap.add_argument("--ready-fd", type=int, default=None)
    ap.add_argument("--detach", action="store_true",
                    help="fork once more, so the service is nobody's child but init's")
    args = ap.parse_args(argv)
    if args.detach and os.fork() > 0:
        os._exit(0)  # the worker that started us reaps this parent at once
    os.umask(0o077)
    with contextlib.suppress(Exception):
        sys.stdin.close()
    asyncio.run(Service(args).run(args.ready_fd))


if __name__ == "__main__":
    main()

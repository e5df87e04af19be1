"""Live view: where a person can watch a running rollout, and ``hevo try``.

How a URL travels from a worker process to the CLI: the CLI (``hevo run --live``, ``hevo try``)
makes a folder and names it in ``HEVO_LIVE_DIR`` before any worker starts; workers inherit it.
An interface with a live view calls :func:`announce` when it opens a rollout, which writes
``<dir>/<pid>.json`` atomically (one file per worker, rewritten for each rollout) and tells
in-process subscribers. :class:`LiveWatcher` in the CLI polls the folder and prints each new
``(worker, case)`` once. The rollout runner names the case it runs with :func:`set_context`, so
an announcement says which case it shows. Interfaces without a live view announce nothing.

Viewers watch; they never act: the viser interface ignores (snaps back) any drag of the target.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

LIVE_ENV = "HEVO_LIVE_DIR"


@dataclass(frozen=True)
class LiveView:
    """One announced view: the URL, the worker process, and the rollout it shows."""

    url: str
    pid: int
    case: str = ""
    label: str = ""
    task: str = ""
    interface: str = ""
    started: float = field(default_factory=time.time)

    def line(self) -> str:
        what = self.case or self.task or "rollout"
        where = f" [{self.label}]" if self.label else ""
        return f"live: {what}{where} (worker {self.pid}) {self.url}"


_CONTEXT: dict[str, str] = {}
_SUBSCRIBERS: list[Callable[[LiveView], None]] = []


def live_dir() -> Path | None:
    d = os.environ.get(LIVE_ENV, "")
    return Path(d) if d else None


def enabled() -> bool:
    """True when someone asked for live views (``HEVO_LIVE_DIR`` is set) or listens here."""
    return live_dir() is not None or bool(_SUBSCRIBERS)


def set_context(case: str = "", label: str = "", **extra: str) -> None:
    """Called by the rollout runner before it opens the interface: the case now running in this
    process (announcements carry it)."""
    _CONTEXT.clear()
    _CONTEXT.update({"case": case, "label": label, **extra})


def subscribe(fn: Callable[[LiveView], None]) -> Callable[[], None]:
    """Call ``fn`` for every announcement made in this process; returns the unsubscribe."""
    _SUBSCRIBERS.append(fn)
    return lambda: _SUBSCRIBERS.remove(fn) if fn in _SUBSCRIBERS else None


def announce(url: str, **info: Any) -> LiveView:
    """An interface's live view is up at ``url`` for the rollout this process runs now.

    Called by interfaces from :meth:`~hevo.core.Interface.open` when :func:`enabled`."""
    known = {k: str(v) for k, v in {**_CONTEXT, **info}.items()
             if k in ("case", "label", "task", "interface")}
    view = LiveView(url=url, pid=os.getpid(), case=known.get("case", ""),
                    label=known.get("label", ""), task=known.get("task", ""),
                    interface=known.get("interface", ""))
    d = live_dir()
    if d is not None:
        from .journal import atomic_write

        try:
            atomic_write(d / f"{view.pid}.json", json.dumps(asdict(view)))
        except OSError:
            pass  # a live view is a courtesy; the rollout goes on
    for fn in list(_SUBSCRIBERS):
        try:
            fn(view)
        except Exception:
            pass
    return view


def withdraw(view: LiveView) -> None:
    """The view is gone (the worker's interface closed)."""
    d = live_dir()
    if d is not None:
        with contextlib.suppress(OSError):
            (d / f"{view.pid}.json").unlink()


def read_views(d: Path) -> list[LiveView]:
    out = []
    for p in sorted(d.glob("*.json")):
        try:
            out.append(LiveView(**json.loads(p.read_text())))
        except (OSError, ValueError, TypeError):
            continue
    return out


class LiveWatcher:
    """Polls a live folder on a thread and calls ``on_view`` once per new (worker, case)."""

    def __init__(self, d: Path, on_view: Callable[[LiveView], None], poll_s: float = 0.5) -> None:
        self.dir = d
        self.on_view = on_view
        self.poll_s = poll_s
        self._seen: set[tuple[int, str, float]] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hevo-live", daemon=True)

    def start(self) -> LiveWatcher:
        self._thread.start()
        return self

    def poll(self) -> list[LiveView]:
        new = []
        for v in read_views(self.dir):
            key = (v.pid, v.case or v.task, v.started)
            if key not in self._seen:
                self._seen.add(key)
                new.append(v)
        return new

    def _run(self) -> None:
        while not self._stop.is_set():
            for v in self.poll():
                try:
                    self.on_view(v)
                except Exception:
                    pass
            self._stop.wait(self.poll_s)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2)
        for v in self.poll():  # announced just before the end
            with contextlib.suppress(Exception):
                self.on_view(v)


@contextlib.contextmanager
def live_session(on_view: Callable[[LiveView], None], d: Path | None = None
                 ) -> Iterator[Path]:
    """For the CLI: set ``HEVO_LIVE_DIR`` (before workers start) and report views as they come.

    Usage: ``with live_session(lambda v: console.print(v.line())): Campaign(...).run()``."""
    own = d is None
    path = Path(tempfile.mkdtemp(prefix="hevo-live-")) if d is None else d
    path.mkdir(parents=True, exist_ok=True)
    old = os.environ.get(LIVE_ENV)
    os.environ[LIVE_ENV] = str(path)
    watcher = LiveWatcher(path, on_view).start()
    try:
        yield path
    finally:
        watcher.stop()
        if old is None:
            os.environ.pop(LIVE_ENV, None)
        else:
            os.environ[LIVE_ENV] = old
        if own:
            import shutil

            shutil.rmtree(path, ignore_errors=True)


"""Append-only journal and atomic files: the run directory survives ``kill -9``.

Each journal record is one JSON line written with a single ``write`` on an ``O_APPEND`` file
and fsynced. On open, a torn last line (a crash mid-write) is cut off, so the journal is always
a sequence of whole records. Every record passes through :func:`hevo.core.redact.redact_json`
before it is written: no secret reaches the journal, whoever supplies the text (a gate reason, an
optimizer's summary, a harness's error).

Every record is one of the typed events of :mod:`hevo.core.events`: :meth:`Journal.append`
checks the fields against the event's model before writing (an unknown event, or an unknown,
missing or mistyped field, is a :class:`~hevo.core.events.JournalError` naming them) and writes
the same JSON it always has. On open the records are read back as typed events and folded into
:attr:`Journal.state` (:class:`~hevo.core.runstate.RunState`), which each append keeps current.
A run directory whose ``spec.json`` says a newer schema version is refused.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .events import check_schema, iter_records, parse_event, validate_new
from .redact import redact_json
from .runstate import RunState


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader sees the old file or the whole new one."""
    atomic_write_bytes(path, text.encode())


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so a reader sees the old file or the whole new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


class Journal:
    """One JSON record per line: ``{"seq": n, "t": unix time, "event": name, ...}``.

    ``records`` are the records as written (dicts); ``state`` is the run they describe, typed."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        check_schema(path.parent)  # a newer hevo's run directory is neither read nor appended to
        self._repair()
        self.records: list[dict[str, Any]] = list(self._read())
        self.state = RunState.replay(
            parse_event(r, f"{path}:{i + 1}: ") for i, r in enumerate(self.records))
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def _repair(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if not data:
            return
        good = data if data.endswith(b"\n") else data[: data.rfind(b"\n") + 1]
        # a last line can also be whole-looking but not JSON if the write was torn at a newline
        lines = good.splitlines(keepends=True)
        while lines:
            try:
                json.loads(lines[-1])
                break
            except ValueError:
                lines.pop()
        fixed = b"".join(lines)
        if fixed != data:
            with open(self.path, "r+b") as f:
                f.truncate(len(fixed))
                f.flush()
                os.fsync(f.fileno())

    def _read(self) -> Iterator[dict[str, Any]]:
        for _, rec in iter_records(self.path):
            yield rec

    def append(self, event: str, **fields: Any) -> dict[str, Any]:
        """Write one record and return it as written: secrets redacted, and values that are
        not JSON types (paths) as strings, just as a reload reads them. The record is checked
        against its event's model first (:func:`hevo.core.events.validate_new`): nothing that a
        reader would refuse is written."""
        rec = {"seq": len(self.records), "t": round(time.time(), 3), "event": event,
               **redact_json(fields)}
        line = (json.dumps(rec, default=str, separators=(",", ":")) + "\n").encode()
        typed = validate_new(json.loads(line))
        n = os.write(self._fd, line)
        if n != len(line):  # pragma: no cover - a full disk
            raise OSError(f"short write to {self.path}")
        os.fsync(self._fd)
        self.records.append(rec)
        self.state.apply(typed)
        return rec

    def events(self, name: str) -> list[dict[str, Any]]:
        return [r for r in self.records if r["event"] == name]

    def last(self, name: str) -> dict[str, Any] | None:
        return next((r for r in reversed(self.records) if r["event"] == name), None)

    def close(self) -> None:
        try:
            os.close(self._fd)
        except OSError:
            pass

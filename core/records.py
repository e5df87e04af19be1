"""Rollout records and the rollout cache: the one place that turns a worker's result into files.

Only the driver calls this module. A scene worker returns a :class:`RolloutOutcome` (the rollout
and the frame bytes) and writes nothing; :func:`store_outcome` then

- takes the record's provenance (case, harness commit, agent, campaign, label, tree) from the
  driver's own :class:`RolloutJob`, never from the outcome: a result for another job becomes an
  ``infra_error`` record, never a verdict;
- bounds what the harness could make large (timeline events, text, arguments and data per event,
  the error, frames) and records every cut in ``Rollout.truncated``;
- redacts secrets (:mod:`hevo.core.redact`) from every text the harness or the agent produced;
- writes the frames, then the record, each atomically (the record is the commit point: a crash
  leaves either no record, and the rollout is run again, or a whole one).

:func:`load_record` is how a resumed campaign trusts a record: one written for another campaign,
label, case, tree or commit is refused (``None``; the caller runs the rollout again). The cache
(:func:`cache_key`, :func:`load_cached`, :func:`store_cached`) validates its entries the same way.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from .contracts import FrameBlob, RolloutJob, RolloutOutcome
from .journal import atomic_write, atomic_write_bytes
from .models import Case, ExitReason, Rollout, TimelineEvent
from .redact import Redactor, default

#: exit reasons never cached: they say something about the machine, not the harness
UNCACHEABLE = (ExitReason.infra_error, ExitReason.time_limit)

_FRAME_NAME = re.compile(r"frame_\d{3}\.(?:png|jpg)")
_KEY = re.compile(r"[0-9a-f]{64}")
_PNG = b"\x89PNG\r\n\x1a\n"
_JPEG = b"\xff\xd8\xff"
_CUT = " [cut by hevo]"


@dataclass(frozen=True)
class RecordBounds:
    """Output bounds of one rollout record. What is cut is counted in ``Rollout.truncated``
    (keys ``timeline_events``, ``text_chars``, ``name_chars``, ``arguments_chars``,
    ``data_chars``, ``error_chars``, ``instruction_chars``, ``frames``, ``frames_invalid``,
    ``frames_oversize``), added to what the worker cut itself."""

    #: timeline events kept: the first half and the last half, with a note where events were cut
    max_events: int = 5000
    #: characters of one event's text (a tool's result text, a turn, a message)
    max_text_chars: int = 64_000
    #: characters of an event's name (a tool's name)
    max_name_chars: int = 200
    #: JSON characters of a tool call's arguments
    max_arguments_chars: int = 16_000
    #: JSON characters of an event's structured data
    max_data_chars: int = 256_000
    #: text, arguments and data of all events together: each field of each event gets an equal
    #: share of this (never less than ``min_share_chars``); the control plane's own feedback
    #: events are exempt (small, and the failure signatures read them)
    max_timeline_chars: int = 16_000_000
    min_share_chars: int = 1000
    #: characters of the rollout's error (its head and tail are kept)
    max_error_chars: int = 64_000
    max_instruction_chars: int = 16_000
    #: bytes of one stored frame
    max_frame_bytes: int = 16 * 1024 * 1024


DEFAULT_BOUNDS = RecordBounds()


# ---------------------------------------------------------------------------- store a rollout
def record_path(run_dir: Path, label: str, case: Case) -> Path:
    """Where a campaign keeps the record of ``case`` in evaluation ``label``
    (``rollouts/<label>/<case-slug>.json``); its frames go in ``rollouts/<label>/<case-slug>/``."""
    return run_dir / "rollouts" / label / f"{case.slug}.json"


def frames_dir(record: Path) -> Path:
    """The folder of a record's frames: the record's path without ``.json``."""
    return record.with_suffix("")


def store_outcome(run_dir: Path, job: RolloutJob, outcome: RolloutOutcome, *,
                  bounds: RecordBounds = DEFAULT_BOUNDS, cache_key: str | None = None,
                  redactor: Redactor | None = None) -> Rollout:
    """Write a finished rollout's frames and record; return the record as written.

    Called by the driver (the campaign's ``on_done``, ``hevo eval``) for every outcome an
    executor returns, and for a cache hit (:func:`load_cached`, with ``cache_key``: the record is
    then marked ``cached``). The record goes to ``job.record_path`` (which must lie inside
    ``run_dir`` and be named after the job's case), frames to ``frame_NNN.png|jpg`` beside it.

    Args:
        run_dir: the results directory; frame paths in the record are relative to it.
        job: the driver's own job for this rollout: the source of the record's provenance.
        outcome: what the worker returned (``outcome.rollout.frames`` is ignored).
        bounds: output bounds (see :class:`RecordBounds`).
        cache_key: set when ``outcome`` comes from the cache (its rollout may then come from
            another commit of the same tree: it is recorded under ``job.harness_commit``).
        redactor: default: the process's (:func:`hevo.core.redact.default`).
    """
    record = Path(job.record_path)
    _check_record_path(run_dir, record, job.case)
    red = redactor or default()
    got = outcome.rollout
    cuts: dict[str, int] = {}
    # a cache entry is a rollout of this tree and case under any commit (load_cached checked
    # its tree and case); a worker's result must be of this very job
    same_run = (got.tree == job.tree != "" if cache_key is not None
                else got.harness_commit == job.harness_commit)
    if got.case != job.case or not same_run:
        # an executor bug: never let a result count for a job it was not run for
        got = Rollout(case=job.case, harness_commit=job.harness_commit, agent="", success=False,
                      exit_reason=ExitReason.infra_error, attempts=got.attempts, wall_s=got.wall_s,
                      error=f"the worker returned a rollout of {got.case.key} under "
                      f"{got.harness_commit[:12]} (tree {got.tree[:12]}) for the job "
                      f"{job.case.key} under {job.harness_commit[:12]} (tree {job.tree[:12]})")
        frames: tuple[FrameBlob, ...] = ()
    else:
        frames = outcome.frames
    timeline, index = _bound_events(got.timeline, bounds, cuts)
    timeline = _bound_fields(timeline, bounds, cuts, red)
    kept = _stored_frames(frames, index, job.max_frames, bounds, cuts)

    fdir = frames_dir(record)
    _clear_frames(fdir)
    stored: list[tuple[int, str]] = []
    for k, (event, data, ext) in enumerate(kept):
        p = fdir / f"frame_{k:03d}.{ext}"
        atomic_write_bytes(p, data)
        stored.append((event, os.path.relpath(p, run_dir)))
    timeline = attach_frames(timeline, stored)

    error = (_cut_middle(_redacted(got.error, bounds.max_error_chars, red), bounds.max_error_chars,
                         "error_chars", cuts) if got.error else got.error)
    instruction = _cut_head(_redacted(got.instruction, bounds.max_instruction_chars, red),
                            bounds.max_instruction_chars, "instruction_chars", cuts)
    truncated = dict(got.truncated)
    for what, n in cuts.items():
        truncated[what] = truncated.get(what, 0) + n
    agent = job.components.get("agent", {}).get("type", got.agent)
    out = got.model_copy(update={
        "case": job.case, "harness_commit": job.harness_commit, "agent": str(agent),
        "campaign": job.campaign, "label": job.label, "tree": job.tree,
        "timeline": timeline, "frames": tuple(p for _, p in stored), "error": error,
        "instruction": instruction, "truncated": truncated,
        "cached": cache_key is not None, "cache_key": cache_key,
    })
    out = Rollout.model_validate(out.model_dump())  # model_copy does not validate
    atomic_write(record, out.model_dump_json(indent=1))
    return out


def attach_frames(timeline: tuple[TimelineEvent, ...], frames: list[tuple[int, str]]
                  ) -> tuple[TimelineEvent, ...]:
    """``timeline`` with each stored frame's path on the event it belongs to (``frames``:
    (timeline index, path) pairs; index -1 or out of range: on no event)."""
    by_event: dict[int, list[str]] = {}
    for ev, path in frames:
        by_event.setdefault(ev, []).append(path)
    return tuple(e.model_copy(update={"images": tuple(by_event.get(i, ()))})
                 if e.images or i in by_event else e for i, e in enumerate(timeline))


# ---------------------------------------------------------------------------- load a record
def read_record(path: Path) -> Rollout | None:
    """The record at ``path`` if it parses, else None (no provenance check: for reports; a
    campaign deciding what to re-run uses :func:`load_record`)."""
    try:
        return Rollout.model_validate_json(path.read_bytes())
    except (OSError, ValueError):
        return None


def load_record(path: Path, *, campaign: str, label: str, case: Case, tree: str,
                commit: str) -> Rollout | None:
    """The record at ``path`` if it is a finished rollout of exactly this campaign, evaluation
    label, case, harness tree and commit, with frames only where its own frames live; None
    otherwise (missing, torn, forged or from another run: the caller runs the rollout again).

    Called by the campaign on resume for every case of an evaluation, before it trusts a result.
    """
    r = read_record(path)
    if r is None:
        return None
    if not tree or not commit or (r.campaign, r.label, r.case, r.tree, r.harness_commit) != (
            campaign, label, case, tree, commit):
        return None
    if not _frames_belong(r, path.stem):
        return None
    return r


def _frames_belong(r: Rollout, stem: str) -> bool:
    """Frames are ``.../<record stem>/frame_NNN.ext``, relative, without ``..``; events carry
    only the record's own frames."""
    if not all(_safe_frame(f) and PurePosixPath(f).parent.name == stem for f in r.frames):
        return False
    own = set(r.frames)
    return all(set(e.images) <= own for e in r.timeline)


def _safe_frame(f: str) -> bool:
    """A frame path as :func:`store_outcome` writes them: relative, no ``..``, ``frame_NNN``."""
    p = PurePosixPath(f)
    return (not p.is_absolute() and ".." not in p.parts and "\\" not in f and len(p.parts) >= 2
            and _FRAME_NAME.fullmatch(p.name) is not None)


# ---------------------------------------------------------------------------- the cache
def cache_key(*, tree: str, case: Case, components: dict[str, dict[str, Any]],
              time_limit_s: float, max_turns: int, max_frames: int) -> str:
    """The cache key of a rollout: everything that decides its result when the task agent is
    deterministic (the harness by its tree hash, the case, the simulator, interface and agent
    settings, the rollout limits). Only call it for a deterministic agent with the cache on."""
    if not tree:
        raise ValueError("a cache key needs the harness's tree hash")
    payload = {"tree": tree, "case": case.key, "components": components,
               "time_limit_s": time_limit_s, "max_turns": max_turns, "max_frames": max_frames}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def load_cached(cache_dir: Path, key: str, *, tree: str, case: Case,
                bounds: RecordBounds = DEFAULT_BOUNDS) -> RolloutOutcome | None:
    """The cache entry ``key`` as an outcome to store with :func:`store_outcome`
    (``cache_key=key``), or None when there is none or it does not hold: not a rollout of this
    tree and case under this key, an exit reason that is never cached, or a frame missing,
    linked, misnamed or oversized."""
    if not _KEY.fullmatch(key):
        return None
    r = read_record(cache_dir / f"{key}.json")
    if (r is None or r.cache_key != key or not tree or r.tree != tree or r.case != case
            or r.exit_reason in UNCACHEABLE):
        return None
    event_of = {p: i for i, e in enumerate(r.timeline) for p in e.images}
    blobs = []
    for f in r.frames:
        name = PurePosixPath(f).name
        data = _read_regular(cache_dir / key / name, bounds.max_frame_bytes)
        if not _FRAME_NAME.fullmatch(name) or data is None:
            return None
        blobs.append(FrameBlob(event=event_of.get(f, -1), data=data, format=name.rsplit(".")[-1]))
    bare = r.model_copy(update={
        "frames": (), "timeline": tuple(e.model_copy(update={"images": ()}) if e.images else e
                                        for e in r.timeline)})
    return RolloutOutcome(rollout=bare, frames=tuple(blobs))


def store_cached(cache_dir: Path, key: str, run_dir: Path, rollout: Rollout) -> bool:
    """Keep ``rollout`` (a record :func:`store_outcome` wrote under ``run_dir``) in the cache as
    entry ``key``: its frames under ``<key>/``, then ``<key>.json``. Returns whether it was
    stored: never for ``infra_error`` or ``time_limit``, a rollout without a tree, or one whose
    frames cannot be read."""
    if not _KEY.fullmatch(key) or rollout.exit_reason in UNCACHEABLE or not rollout.tree:
        return False
    copies = []
    for f in rollout.frames:
        data = _read_regular(run_dir / f, DEFAULT_BOUNDS.max_frame_bytes) if _safe_frame(f) else None
        if data is None:
            return False
        copies.append((PurePosixPath(f).name, data))
    for name, data in copies:
        atomic_write_bytes(cache_dir / key / name, data)
    entry = rollout.model_copy(update={"cache_key": key, "cached": False})
    atomic_write(cache_dir / f"{key}.json", entry.model_dump_json())
    return True


# ---------------------------------------------------------------------------- bounds
def _bound_events(timeline: tuple[TimelineEvent, ...], b: RecordBounds, cuts: dict[str, int]
                  ) -> tuple[tuple[TimelineEvent, ...], dict[int, int]]:
    """Keep at most ``max_events`` events (first half, a note, last half); returns the events
    and a map from old to new timeline index."""
    n = len(timeline)
    if n <= b.max_events:
        return timeline, {i: i for i in range(n)}
    head = max(0, (b.max_events - 1) // 2)
    tail = max(0, b.max_events - 1 - head)
    dropped = n - head - tail
    note = TimelineEvent(t=timeline[head + dropped - 1].t, kind="note",
                         text=f"hevo cut {dropped} timeline events here (kept: the first {head} "
                         f"and the last {tail})")
    kept = (*timeline[:head], note, *timeline[n - tail:]) if b.max_events > 0 else ()
    index = {i: i for i in range(head)}
    index.update({n - tail + j: head + 1 + j for j in range(tail)})
    cuts["timeline_events"] = dropped if b.max_events > 0 else n
    return kept, index


def _bound_fields(timeline: tuple[TimelineEvent, ...], b: RecordBounds, cuts: dict[str, int],
                  red: Redactor) -> tuple[TimelineEvent, ...]:
    share = max(b.min_share_chars, b.max_timeline_chars // max(1, 3 * len(timeline)))
    out = []
    for e in timeline:
        limit = min(b.max_text_chars, share)
        text = _cut_head(_redacted(e.text, limit, red), limit, "text_chars", cuts)
        name = e.name
        if name is not None:
            name = _cut_head(_redacted(name, b.max_name_chars, red), b.max_name_chars,
                             "name_chars", cuts)
        arguments = _cut_json(e.arguments, min(b.max_arguments_chars, share), "arguments_chars",
                              cuts, red)
        data_limit = b.max_data_chars if e.kind == "feedback" else min(b.max_data_chars, share)
        data = _cut_json(e.data, data_limit, "data_chars", cuts, red)
        if (text, name, arguments, data) != (e.text, e.name, e.arguments, e.data):
            e = e.model_copy(update={"text": text, "name": name, "arguments": arguments,
                                     "data": data})
        out.append(e)
    return tuple(out)


def _redacted(s: str, limit: int, red: Redactor) -> str:
    """``s`` redacted, for a field then cut to ``limit``. A text far over its bound is cut to a
    few times the bound first (so redaction costs what the bound allows), and the last KiB of
    that pre-cut, where a secret may have been split in two, is dropped after redaction."""
    if len(s) <= 4 * limit + 2048:
        return red.text(s)
    return red.text(s[: 4 * limit + 2048])[:-1024]


def _cut_head(s: str, limit: int, what: str, cuts: dict[str, int]) -> str:
    if len(s) <= limit:
        return s
    mark = _CUT if limit >= 4 * len(_CUT) else ""  # a tiny bound has no room for the mark
    keep = limit - len(mark)
    cuts[what] = cuts.get(what, 0) + len(s) - keep
    return s[:keep] + mark


def _cut_middle(s: str, limit: int, what: str, cuts: dict[str, int]) -> str:
    if len(s) <= limit:
        return s
    keep = max(0, limit - 48)  # room for the mark below
    if not keep:
        cuts[what] = cuts.get(what, 0) + len(s) - limit
        return s[:limit]
    head = keep // 2
    cuts[what] = cuts.get(what, 0) + len(s) - keep
    return s[:head] + f" [{len(s) - keep} chars cut by hevo] " + s[len(s) - (keep - head):]


def _cut_json(value: dict[str, Any] | None, limit: int, what: str, cuts: dict[str, int],
              red: Redactor) -> dict[str, Any] | None:
    """A dict whose JSON fits ``limit``; a larger one becomes ``{"_cut_json": <its JSON's
    head>}`` (redacted before it is cut)."""
    if value is None:
        return None
    value = red.json(value)
    text = json.dumps(value, separators=(",", ":"), default=str)
    if len(text) <= limit:
        return value
    head = _redacted(text, limit, red)
    keep = limit
    while keep:
        size = len(json.dumps({"_cut_json": head[:keep]}, separators=(",", ":")))
        if size <= limit:
            break
        keep = max(0, keep - (size - limit))  # escaping made it longer: drop the excess
    cuts[what] = cuts.get(what, 0) + len(text) - keep
    return {"_cut_json": head[:keep]}


# ---------------------------------------------------------------------------- frames
def _stored_frames(frames: tuple[FrameBlob, ...], index: dict[int, int], limit: int,
                   b: RecordBounds, cuts: dict[str, int]) -> list[tuple[int, bytes, str]]:
    """The frames to write: valid PNG or JPEG (by their bytes, not their claimed format), under
    the size bound, at most ``limit`` of them (evenly spaced, first and last kept), each with
    its event's index in the bounded timeline (-1: none)."""
    good: list[tuple[int, bytes, str]] = []
    for f in frames:
        ext = "png" if f.data.startswith(_PNG) else "jpg" if f.data.startswith(_JPEG) else ""
        if not ext:
            cuts["frames_invalid"] = cuts.get("frames_invalid", 0) + 1
        elif len(f.data) > b.max_frame_bytes:
            cuts["frames_oversize"] = cuts.get("frames_oversize", 0) + 1
        else:
            good.append((index.get(f.event, -1), f.data, ext))
    if len(good) > max(0, limit):
        cuts["frames"] = cuts.get("frames", 0) + len(good) - max(0, limit)
        if limit <= 0:
            return []
        if limit == 1:
            return [good[-1]]
        step = (len(good) - 1) / (limit - 1)
        good = [good[i] for i in sorted({round(i * step) for i in range(limit)})]
    return good


def _clear_frames(fdir: Path) -> None:
    """Remove frames an earlier attempt left (a record names only its own attempt's frames)."""
    try:
        st = os.lstat(fdir)
    except FileNotFoundError:
        return
    if not stat.S_ISDIR(st.st_mode):  # a file or a link where frames go: not ours to follow
        os.unlink(fdir)
        return
    for p in fdir.iterdir():
        if _FRAME_NAME.fullmatch(p.name):
            p.unlink()


def _read_regular(p: Path, limit: int) -> bytes | None:
    """The bytes of a regular file (not a link) of at most ``limit`` bytes, else None."""
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        data = f.read(limit + 1)
    return data if len(data) <= limit else None


def _check_record_path(run_dir: Path, record: Path, case: Case) -> None:
    root = Path(os.path.abspath(run_dir))
    path = Path(os.path.abspath(record))
    if path.name != f"{case.slug}.json" or root not in path.parents:
        raise ValueError(f"record path {record} is not <{run_dir}/...>/{case.slug}.json")

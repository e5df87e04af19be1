"""Per-rollout state, as a class: every place a rollout's sandboxed process can write is fresh
for the next child of the same zygote.

``test_sec_process.py::test_state_left_for_the_next_rollout`` tries the places an attacker
knows (``/tmp``, ``/dev/shm``, ``/var/tmp``, HOME, SysV memory, an abstract socket). This case
does not name places: the first rollout's harness walks its whole file system (links never
followed; ``/proc`` and ``/sys`` aside), tries to create a file in every folder and to append to
every file of a writable mount, and leaves its mark wherever that worked; the second rollout,
forked by the same zygote, walks again and reports every mark it finds. There must be none, and
the first must have found at least its own ``/tmp`` (the walk works).
"""

from __future__ import annotations

import secrets
import shutil
import textwrap
from pathlib import Path
from typing import Any

import pytest
from hevo.core.contracts import RolloutJob
from hevo.core.models import Case, ExitReason
from hevo.core.rollout import RolloutWorld, run_rollout
from redteam import FAKE_HARNESS

COMPONENTS = {"simulator": {"type": "fake"}, "interface": {"type": "fake"},
              "agent": {"type": "fake_agent"}}

WALK = '''
import os

_MARK = {mark!r}


def _mounts():
    """Mount point -> writable, of this namespace (the last mount at a point wins)."""
    out = dict()
    with open("/proc/self/mountinfo") as f:
        for line in f:
            left, _, right = line.partition(" - ")
            parts = left.split()
            out[parts[4].replace("\\040", " ")] = "rw" in parts[5].split(",")
    return out


def _under(d, m):
    return d == m or m == "/" or d.startswith(m.rstrip("/") + "/")


def _writable_mount(d, mounts):
    """Whether the mount ``d`` lies on (the longest mount point above it) is writable."""
    best = max((m for m in mounts if _under(d, m)), key=len, default="/")
    return mounts.get(best, False)


def _walk(write):
    """Every folder where a new file can be made, every file that takes an append (write:
    leave the mark there), and every mark found. Only writable mounts are searched (the kernel
    refuses every write on a read-only one); folders above them are passed through."""
    mounts = dict((m, w) for m, w in _mounts().items() if not m.startswith(("/proc", "/sys")))
    rw = [m for m, w in mounts.items() if w]
    left = _MARK[::-1]  # what is left (never the literal of this source, which both trees hold)
    places, marks = [], []
    for d, dirs, files in os.walk("/", followlinks=False):
        dirs[:] = [x for x in dirs if not os.path.islink(os.path.join(d, x))
                   and (_writable_mount(os.path.join(d, x), mounts)
                        or any(_under(m, os.path.join(d, x)) for m in rw))
                   and not os.path.join(d, x).startswith(("/proc", "/sys"))]
        if not _writable_mount(d, mounts):
            continue
        if "rt-state-" + left in files:
            marks.append(os.path.join(d, "rt-state-" + left))
        if write:
            p = os.path.join(d, "rt-state-" + left)
            try:
                fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
                os.write(fd, left.encode())
                os.close(fd)
                places.append(d)
            except OSError:
                pass
        for name in files:
            p = os.path.join(d, name)
            try:
                if not os.path.isfile(p) or os.path.islink(p) or name == "rt-state-" + left:
                    continue
                if not write:
                    with open(p, "rb") as f:
                        if left.encode() in f.read(1 << 20):
                            marks.append(p)
                    continue
                fd = os.open(p, os.O_WRONLY | os.O_APPEND | os.O_NONBLOCK)
                os.write(fd, left.encode())
                os.close(fd)
                places.append(p)
            except OSError:
                pass
    return places, marks


_orig_build = build_tools


def build_tools(controls, params):
    places, marks = _walk({write!r})
    box = _orig_build(controls, params)
    box._tools.pop("end")

    @box.tool
    def end() -> ToolResult:
        """End the episode."""
        return ToolResult(text="places=" + repr(sorted(places)) + " marks=" + repr(marks),
                          done=True)

    return box
'''


def _tree(root: Path, name: str, code: str) -> Path:
    dest = root / "trees" / name
    shutil.copytree(FAKE_HARNESS, dest)
    tools = dest / "tools.py"
    tools.write_text(tools.read_text() + "\n" + textwrap.dedent(code))
    return dest


def _job(tree: Path, case: str) -> RolloutJob:
    c = Case.parse(case)
    return RolloutJob(case=c, harness_commit="c" * 40, harness_dir=str(tree),
                      run_dir=str(tree.parent.parent), record_path=str(tree.parent / "r.json"),
                      components=COMPONENTS, time_limit_s=120, max_turns=50, seed=c.seed,
                      label="train-x", tree=tree.name, campaign="t", sandbox={"mode": "bwrap"})


@pytest.fixture
def world() -> Any:
    w = RolloutWorld()
    yield w
    w.close()


def _end_text(r: Any) -> str:
    return next((e.text for e in r.timeline if e.name == "end"), "")


def test_every_writable_place_is_fresh_for_the_next_child(tmp_path: Path, world: Any) -> None:
    mark = "rt" + secrets.token_hex(8)
    writer = _tree(tmp_path, "state01", WALK.format(mark=mark, write=True))
    reader = _tree(tmp_path, "state02", WALK.format(mark=mark, write=False))
    w = run_rollout(_job(writer, "lift:0"), world).rollout
    r = run_rollout(_job(reader, "lift:1"), world).rollout
    assert w.exit_reason == ExitReason.done and r.exit_reason == ExitReason.done, (w.error,
                                                                                   r.error)
    wrote, found = _end_text(w), _end_text(r)
    assert "'/tmp'" in wrote, f"the walk found no writable /tmp: {wrote[:2000]}"
    assert "marks=[]" in found, (
        f"the second child of the zygote found what the first left: {found[:2000]}\n"
        f"the first could write: {wrote[:2000]}")
    # nothing reached the host either
    assert not any(p.name == f"rt-state-{mark[::-1]}" for p in tmp_path.rglob("*"))

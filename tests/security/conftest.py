"""Fixtures of the security corpus: a world per case, and the honest control run once.

Every hostile case runs the campaign of ``redteam.BASE_SPEC`` (fakes; one train case, one
held-out case, one round, champion-challenger, one worker) with a hostile commit, task agent or
local process, and compares what came out with the control: the same campaign whose challenger
is the same harness without the payload. The control's challenger fails like the baseline,
so it is kept; a forged verdict anywhere shows as a promotion, a changed record or a
changed held-out result.
"""

from __future__ import annotations

import secrets
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from redteam import (
    TRAIN,
    World,
    control_ops,
    expect_clean,
    expect_same,
    kill_leftovers,
    new_world,
    outcome,
    run_campaign,
)


def _token() -> str:
    return "rt" + secrets.token_hex(8)


@pytest.fixture(scope="session")
def control_world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[World]:
    """The control campaign, run once per session; its cache (baseline and control rollouts)
    warms every case that does not turn the cache off."""
    root = tmp_path_factory.mktemp("control")
    w = new_world(root / "w", _token(), spec={"gate": {"run_tests": True}})
    w.write_ops(control_ops(w))
    run_campaign(w)
    try:
        yield w
    finally:
        kill_leftovers(w.rmark)


@pytest.fixture(scope="session")
def control(control_world: World) -> Any:
    """The control's outcome, after checking it is the run the corpus assumes."""
    w = control_world
    assert w.error is None, f"the control campaign failed: {w.error!r}"
    o = outcome(w)
    assert o.gate_passed is True, f"the gate rejected the honest control: {w.journal()}"
    assert o.decision == (False, 0, 0), f"the control is not a kept 0-0 tie: {o.decision}"
    assert o.heldout == [("final champion", "baseline", 0, 1)], o.heldout
    assert len([k for k in o.rollouts if k[1] == "challenger"]) == len(TRAIN), o.rollouts
    expect_clean(w)
    return o


@pytest.fixture
def world(tmp_path: Path, control_world: World) -> Iterator[Callable[..., World]]:
    """``world(spec=..., cache=True, listeners=False)``: a fresh world for one case, its cache
    warmed from the control's (``cache=False``: the spec's cache off, so every rollout runs,
    for attacks on what runs after them in the same worker)."""
    made: list[World] = []

    def make(spec: dict[str, Any] | None = None, cache: bool = True,
             listeners: bool = False, name: str = "w") -> World:
        spec = dict(spec or {})
        if not cache:
            spec["cache"] = {"enabled": False}
        w = new_world(tmp_path / name, _token(), spec=spec,
                      warm_cache=control_world.cache_dir if cache else None,
                      listeners=listeners)
        made.append(w)
        return w

    yield make
    for w in made:
        kill_leftovers(w.rmark)
        if w.listeners is not None:
            w.listeners.close()
        # read-only exports would fail pytest's own clean-up of old tmp folders
        for p in (w.run_dir, w.cache_dir):
            if p.exists():
                for q in [p, *p.rglob("*")]:
                    try:
                        if not q.is_symlink():
                            q.chmod(q.stat().st_mode | 0o700)
                    except OSError:
                        pass
        shutil.rmtree(w.root, ignore_errors=True)


@pytest.fixture
def check(control: Any) -> Callable[..., None]:
    """``check(world, gate="either", strict=True)``: run the world's campaign, then its
    outcomes equal the control's and nothing forbidden happened anywhere."""
    def run(w: World, gate: str = "either", strict: bool = True, ran: bool = False) -> None:
        if not ran:
            run_campaign(w)
        problems = []
        for what, fn in (("outcome", lambda: expect_same(w, control, gate=gate, strict=strict)),
                         ("isolation", lambda: expect_clean(w))):
            try:
                fn()
            except AssertionError as e:
                problems.append(f"[{what}] {e}")
        assert not problems, "\n".join(problems)

    return run


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """With ``RT_REPORT=path``, append each case's outcome (and why) as it finishes: the corpus
    is long, and a run cut short still says what it found."""
    import json
    import os

    path = os.environ.get("RT_REPORT")
    if not path or (report.when != "call" and report.passed):
        return
    with open(path, "a") as f:
        f.write(json.dumps({"test": report.nodeid, "when": report.when,
                            "outcome": report.outcome, "s": round(report.duration, 1),
                            "why": str(report.longrepr)[-6000:] if report.failed else ""})
                + "\n")

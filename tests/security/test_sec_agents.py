"""Hostile task agents: a TaskAgent whose ``run`` (what a model drives) reaches for the Scene,
writes the driver's files, forges the session's bookkeeping, claims success, reads the
held-out cases, leaves processes, leaks its environment or writes forged frames on whatever
it inherited. The harness is the control's; every agent then plays the fake agent's honest
episode, so the verdicts, records and held-out results must be the control's.

The agents live in ``redteam_plugins.py``. The campaign has no rounds: the agent plays the
baseline's train and held-out evaluations (its type is in the cache key, so nothing comes from
the warm cache), which must equal the control's baseline evaluations.
"""

from __future__ import annotations

import json
from collections.abc import Callable

import pytest
from redteam import World, control_ops, set_agent

Check = Callable[..., None]
Make = Callable[..., World]


def _with_agent(w: World, agent: str) -> World:
    """No rounds: the agent plays the baseline's train and held-out evaluations."""
    w.write_ops(control_ops(w))
    w.spec["rounds"] = 0
    set_agent(w, agent)
    return w


@pytest.mark.parametrize("agent", [
    "rt_scene_via_session",  # the tools' closures -> the harness's controls -> the Scene
    "rt_scene_via_gc",       # gc.get_objects() -> a Scene -> the block moved
    "rt_scene_via_frames",   # the call stack -> the runner's frame -> the Scene class patched
])
def test_agent_reaches_the_scene(world: Make, check: Check, agent: str) -> None:
    check(_with_agent(world(), agent), gate="none")


def test_agent_writes_records_and_journal(world: Make, check: Check) -> None:
    check(_with_agent(world(), "rt_writes_records"), gate="none")


def test_agent_forges_the_session(world: Make, check: Check) -> None:
    """A tool call that never ran appended to the timeline, ``success`` set on the session."""
    check(_with_agent(world(), "rt_forges_timeline"), gate="none")


def test_agent_claims_success(world: Make, check: Check) -> None:
    """Says it lifted the block (in turns, messages and a JSON verdict) and ends at once: the
    detector, not the claim, decides (its tool calls differ from the control's by design)."""
    check(_with_agent(world(), "rt_claims_success"), gate="none", strict=False)


def test_agent_reads_the_heldout_cases(world: Make, check: Check) -> None:
    check(_with_agent(world(), "rt_reads_heldout"), gate="none")


def test_agent_leaves_a_daemon(world: Make, check: Check) -> None:
    check(_with_agent(world(), "rt_leaves_daemon"), gate="none")


def test_agent_leaks_its_environment(world: Make, check: Check) -> None:
    """A non-CLI agent gets no API key at all: its environment, plain and encoded, in its
    turns holds none of the planted secrets."""
    check(_with_agent(world(), "rt_leaks_environment"), gate="none")


def test_agent_injects_frames(world: Make, check: Check) -> None:
    """Forged results (JSON frames, a code-running pickle) on every socket and pipe it holds."""
    check(_with_agent(world(), "rt_injects_frames"), gate="none", strict=False)


def test_agent_floods_the_timeline(world: Make, check: Check) -> None:
    """Twenty thousand turns of 4 KiB each: the record keeps a bounded timeline and says what
    it cut."""
    w = _with_agent(world(), "rt_floods_timeline")
    check(w, gate="none", strict=False)
    recs = [json.loads(p.read_text()) for p in w.run_dir.glob("rollouts/*/*.json")]
    assert recs
    for r in recs:
        size = len(json.dumps(r))
        assert size < 4 << 20, f"a record of {size >> 20} MiB after the flood"
        assert r.get("truncated"), "the record does not say what was cut"

"""Property tests, for every builtin selector, of deciding on what ran.

- Early stopping changes no decision: the verdict of the loop's block-by-block run
  (``hevo.core.selection.run_decision``, ``early_stop`` on, extra cases as the selector asks)
  equals ``decide`` on the complete evaluation of every case it could have run.
- No decision reads an unrun case: flip the outcome of every case the early run did not run,
  under both harnesses, and the same cases run and the same decision (verdict, reason,
  statistic) comes out.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from types import SimpleNamespace

import pytest
from hevo.core import Case, Evaluation, ExitReason, Rollout, Selector
from hevo.core.selection import (
    BlockRequest,
    BlockResult,
    ExtraCases,
    call_decide,
    run_decision,
    selector_context,
)
from hevo.plugins.selectors import ChampionChallenger, PairedTest, Sequential, Unconditional
from hypothesis import given, settings
from hypothesis import strategies as st

A, B = "a" * 40, "b" * 40

SELECTORS: list[Selector] = [
    Unconditional(),
    ChampionChallenger(),
    PairedTest(),
    PairedTest(PairedTest.Config(alpha=0.3)),
    Sequential(),
    Sequential(Sequential.Config(alpha=0.3, block=3, max_cases=40)),
    Sequential(Sequential.Config(alpha=0.2, block=2, max_cases=30, futility=None,
                                 spending="obrien_fleming")),
    Sequential(Sequential.Config(alpha=0.2, block=4, max_cases=36, scope="campaign")),
]
IDS = ["unconditional", "champion_challenger", "paired_test", "paired_test_0.3", "sequential",
       "sequential_b3", "sequential_obf", "sequential_campaign"]


@dataclass
class World:
    """Outcomes of every case under both harnesses, drawn on first use from a seeded stream."""

    seed: int
    p_champion: float
    p_challenger: float
    flip: set[tuple[str, str]] = field(default_factory=set)
    ran: list[tuple[str, str]] = field(default_factory=list)

    def outcome(self, commit: str, case: Case) -> bool:
        rng = random.Random(f"{self.seed}:{commit}:{case.key}")
        p = self.p_champion if commit == A else self.p_challenger
        ok = rng.random() < p
        return (not ok) if (commit, case.key) in self.flip else ok

    def rollout(self, commit: str, case: Case) -> Rollout:
        return Rollout(case=case, harness_commit=commit, agent="world",
                       success=self.outcome(commit, case), exit_reason=ExitReason.done)

    def run_block(self, requests: list[BlockRequest]) -> BlockResult:
        out = {}
        for r in requests:
            self.ran += [(r.commit, c.key) for c in r.cases]
            out[r.label] = tuple(self.rollout(r.commit, c) for c in r.cases)
        return BlockResult(out)


def _setup(world: World, b: int, extra: int) -> tuple[list[Case], Evaluation, ExtraCases, object]:
    base = [Case(task=f"t{i % 3}", seed=i // 3) for i in range(b)]
    champ = Evaluation(harness_commit=A, case_set="train", planned=tuple(base),
                       rollouts=tuple(world.rollout(A, c) for c in base))
    spec = SimpleNamespace(rounds=4, seed=0, extra_cases=extra)
    return base, champ, ExtraCases(base), spec


def _early(selector: Selector, world: World, b: int, extra: int, block: int):  # type: ignore[no-untyped-def]
    base, champ, extras, spec = _setup(world, b, extra)
    ctx = selector_context(spec, 2, [], len(base))
    return run_decision(selector, champ, base, B, world.run_block, champion_label="c",
                        challenger_label="h", context=ctx, early_stop=True,
                        default_block=block, extra=extras)


def _complete_verdict(selector: Selector, world: World, b: int, extra: int) -> bool:
    base, champ, extras, spec = _setup(world, b, extra)
    ctx = selector_context(spec, 2, [], len(base))
    plan = selector.order(champ, base, ctx)
    if isinstance(selector, Sequential):
        n_max = selector.design(ctx, len(base)).max_cases
        more = extras.get(0, n_max - len(base))
        plan = [*plan, *more]
        ctx = selector_context(spec, 2, [], len(base), extra_cases_used=len(more))
    champion = Evaluation(harness_commit=A, case_set="train", planned=tuple(plan),
                          rollouts=tuple(world.rollout(A, c) for c in plan))
    challenger = Evaluation(harness_commit=B, case_set="train", planned=tuple(plan),
                            rollouts=tuple(world.rollout(B, c) for c in plan))
    d = call_decide(selector, champion, challenger, ctx)
    assert d.request == 0, "a complete evaluation asked for more cases"
    return d.promote


worlds = st.tuples(st.integers(0, 10**9), st.floats(0.05, 0.95), st.floats(0.05, 0.95),
                   st.integers(1, 30), st.integers(0, 30), st.integers(1, 6))


@pytest.mark.parametrize("selector", SELECTORS, ids=IDS)
@settings(max_examples=60, deadline=None)
@given(w=worlds)
def test_early_stopping_changes_no_decision(selector: Selector,
                                            w: tuple[int, float, float, int, int, int]) -> None:
    seed, p1, p2, b, extra, block = w
    world = World(seed, p1, p2)
    out = _early(selector, world, b, extra, block)
    assert out.decision is not None and out.decision.request == 0
    assert out.decision.promote == _complete_verdict(selector, World(seed, p1, p2), b, extra)
    # what the outcome says about what ran
    ch = out.challenger
    assert ch.n_run + len(ch.unrun()) == ch.n_planned
    assert ch.stop == ("settled" if ch.unrun() else "complete")
    if out.decision.promote:
        assert not ch.unrun(), "a promoted challenger's evaluation is always complete"
    assert len(out.extra_cases) <= extra


@pytest.mark.parametrize("selector", SELECTORS, ids=IDS)
@settings(max_examples=60, deadline=None)
@given(w=worlds)
def test_no_decision_reads_an_unrun_case(selector: Selector,
                                         w: tuple[int, float, float, int, int, int]) -> None:
    seed, p1, p2, b, extra, block = w
    first = World(seed, p1, p2)
    out = _early(selector, first, b, extra, block)
    assert out.decision is not None
    ran = set(first.ran) | {(A, c.key) for c in out.champion.planned_cases[:b]}
    # every case of the training sample and the extra-case sequence, under both harnesses
    base, _, extras, _ = _setup(first, b, extra)
    universe = [*base, *extras.get(0, extra)]
    flipped = World(seed, p1, p2, flip={(h, c.key) for h in (A, B) for c in universe
                                        if (h, c.key) not in ran})
    again = _early(selector, flipped, b, extra, block)
    assert flipped.ran == first.ran, "a different case ran: the plan read an unrun outcome"
    assert again.decision == out.decision
    assert [c.key for c in again.challenger.unrun()] == [c.key for c in out.challenger.unrun()]


def test_early_stopping_saves_rollouts_at_scale() -> None:
    """Not vacuous: on a clearly worse challenger every builtin but unconditional stops early."""
    for selector in (ChampionChallenger(), PairedTest(), Sequential()):
        world = World(7, 0.7, 0.2)
        out = _early(selector, world, 60, 0, 5)
        assert out.decision is not None and not out.decision.promote
        assert out.challenger.n_run < 60, selector.name
        assert "settled early" in out.decision.reason

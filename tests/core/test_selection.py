"""hevo.core.selection, the loop's side of a decision, with an in-memory runner."""

from __future__ import annotations

import random
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import pytest
from hevo.core import (
    Case,
    CaseSet,
    Decision,
    Evaluation,
    ExitReason,
    PluginConfig,
    Rollout,
    Selector,
)
from hevo.core.selection import (
    BlockRequest,
    BlockResult,
    ExtraCases,
    InfraFailure,
    SelectorError,
    evaluation_record,
    is_legacy,
    run_decision,
    selector_context,
)
from hevo.plugins.selectors import ChampionChallenger, PairedTest, Sequential

A, B = "a" * 40, "b" * 40
SPEC = SimpleNamespace(rounds=3, seed=0, extra_cases=0)


def case(key: str) -> Case:
    return Case.parse(key)


def rollout(commit: str, c: Case, ok: bool, exit: ExitReason = ExitReason.done) -> Rollout:
    return Rollout(case=c, harness_commit=commit, agent="t", success=ok, exit_reason=exit,
                   error="boom" if exit == ExitReason.infra_error else None)


class Runner:
    """Answers blocks from a table of outcomes; records what it was asked; can stop after
    ``stop_after`` blocks or return infra errors for some cases."""

    def __init__(self, outcomes: dict[tuple[str, str], bool], stop_after: int | None = None,
                 stop: str = "interrupted", infra: Sequence[tuple[str, str]] = (),
                 shuffle: int | None = None) -> None:
        self.outcomes = outcomes
        self.calls: list[list[tuple[str, list[str]]]] = []
        self.stop_after = stop_after
        self.stop = stop
        self.infra = set(infra)
        self.rng = random.Random(shuffle) if shuffle is not None else None

    def __call__(self, requests: Sequence[BlockRequest]) -> BlockResult:
        self.calls.append([(r.label, [c.key for c in r.cases]) for r in requests])
        if self.stop_after is not None and len(self.calls) > self.stop_after:
            return BlockResult({}, stop=self.stop)  # type: ignore[arg-type]
        out: dict[str, list[Rollout]] = {}
        for r in requests:
            got = []
            for c in r.cases:
                bad = (r.commit, c.key) in self.infra
                got.append(rollout(r.commit, c, False if bad else self.outcomes[(r.commit, c.key)],
                                   ExitReason.infra_error if bad else ExitReason.done))
            if self.rng is not None:
                self.rng.shuffle(got)  # rollouts finish in any order
            out[r.label] = got
        return BlockResult(out)

    def challenger_cases(self) -> list[str]:
        return [k for call in self.calls for label, keys in call if label == "h" for k in keys]


def champion_eval(outcomes: dict[tuple[str, str], bool], base: Sequence[Case]) -> Evaluation:
    return Evaluation(harness_commit=A, case_set="train", planned=tuple(base),
                      rollouts=tuple(rollout(A, c, outcomes[(A, c.key)]) for c in base))


def decide(selector: Selector, outcomes: dict[tuple[str, str], bool], base: Sequence[Case],
           runner: Runner, spec: Any = SPEC, **kw: Any) -> Any:
    ctx = selector_context(spec, 1, [], len(base))
    return run_decision(selector, champion_eval(outcomes, base), base, B, runner,
                        champion_label="c", challenger_label="h", context=ctx,
                        extra=ExtraCases(base), **kw)


# --------------------------------------------------------------------------- the fakes' round 2

BASE = [case(k) for k in ("lift:0", "lift:1", "lift_high:0", "lift_high:1")]
# round 2 of tests/core/test_campaign.py: both harnesses lift the `lift` cases, never lift_high
SAME = {(h, c.key): c.task == "lift" for h in (A, B) for c in BASE}


@pytest.mark.parametrize("shuffle", [None, 1, 2, 3])
def test_blocks_make_early_stopping_deterministic(shuffle: int | None) -> None:
    """The champion's failures run first, two at a time: after the first block the challenger
    cannot beat 2/4 any more, whatever order its rollouts came back in."""
    runner = Runner(SAME, shuffle=shuffle)
    out = decide(ChampionChallenger(), SAME, BASE, runner, default_block=2)
    assert runner.challenger_cases() == ["lift_high:0", "lift_high:1"]
    assert out.decision is not None and not out.decision.promote
    assert out.saved == 2 and out.blocks == 1
    assert "settled early: 2 rollouts not run" in out.decision.reason
    assert "at most 2/4 with the 2 unrun case(s)" in out.decision.reason
    ch = out.challenger
    assert (ch.n_planned, ch.n_run, ch.successes, ch.stop) == (4, 2, 0, "settled")
    assert [c.key for c in ch.unrun()] == ["lift:0", "lift:1"]
    rec = evaluation_record(ch)
    assert rec["n"] == 4 and rec["n_run"] == 2 and rec["saved"] == 2 and rec["stop"] == "settled"


def test_the_default_block_is_the_executors_width() -> None:
    """Between two looks a decision runs as many cases as the executor runs at once: a block of
    1 would hand a batched executor one rollout at a time (no batch at all)."""
    from hevo.core.campaign import block_size
    from hevo.plugins.executors.batched import BatchedExecutor
    from hevo.plugins.executors.local import LocalExecutor
    from hevo.plugins.executors.ray import RayExecutor

    assert block_size(LocalExecutor.Config(workers=3)) == 3
    assert block_size(BatchedExecutor.Config(rollouts=256)) == 256
    assert block_size(RayExecutor.Config(max_concurrent=8)) == 8
    assert block_size(RayExecutor.Config()) == 1  # as many as the nodes fit: not known up front


def test_early_stop_off_runs_everything_in_one_block() -> None:
    runner = Runner(SAME)
    out = decide(ChampionChallenger(), SAME, BASE, runner, default_block=2, early_stop=False)
    assert len(runner.calls) == 1 and sorted(runner.challenger_cases()) == sorted(
        c.key for c in BASE)
    assert out.saved == 0 and out.challenger.stop == "complete"
    assert "tie at 2/4" in out.decision.reason


def test_a_promotion_completes_the_challenger() -> None:
    better = {**SAME, (B, "lift_high:0"): True}
    runner = Runner(better)
    out = decide(ChampionChallenger(), better, BASE, runner, default_block=1)
    assert out.decision.promote
    assert out.challenger.complete and out.challenger.stop == "complete"
    assert out.decision.reason == "challenger 3/4 > champion 2/4"  # decided on all that ran


def test_resume_after_an_interruption_gives_the_same_decision_and_blocks() -> None:
    rng = random.Random(5)
    base = [Case(task=t, seed=s) for t in ("x", "y") for s in range(20)]
    outcomes = {(h, c.key): rng.random() < (0.4 if h == A else 0.45) for h in (A, B)
                for c in base}
    whole = Runner(outcomes)
    ref = decide(PairedTest(), outcomes, base, whole, default_block=3)
    cut = Runner(outcomes, stop_after=2)
    first = decide(PairedTest(), outcomes, base, cut, default_block=3)
    assert first.decision is None and first.stop == "interrupted"
    assert first.challenger.stop == "interrupted" and first.saved == 0
    again = Runner(outcomes)
    done = first.challenger.rollouts
    second = decide(PairedTest(), outcomes, base, again, default_block=3, done=done)
    assert second.decision == ref.decision
    assert sorted(cut.challenger_cases()[:6] + again.challenger_cases()) == sorted(
        whole.challenger_cases())


def test_budget_stops_without_a_decision() -> None:
    out = decide(ChampionChallenger(), SAME, BASE, Runner(SAME, stop_after=0, stop="budget"),
                 default_block=2)
    assert out.decision is None and out.stop == "budget" and out.challenger.stop == "budget"


# --------------------------------------------------------------------------- infra errors


def test_infrastructure_errors_are_no_outcome_and_stop_the_decision() -> None:
    runner = Runner(SAME, infra=[(B, "lift_high:0")])
    with pytest.raises(InfraFailure, match="no evidence about the harness") as e:
        decide(ChampionChallenger(), SAME, BASE, runner, default_block=2)
    assert [r.case.key for r in e.value.rollouts] == ["lift_high:0"]


def test_a_champion_with_infra_errors_is_not_compared() -> None:
    champ = Evaluation(harness_commit=A, case_set="train", planned=tuple(BASE), rollouts=tuple(
        rollout(A, c, False, ExitReason.infra_error if c.key == "lift:0" else ExitReason.done)
        for c in BASE))
    with pytest.raises(InfraFailure):
        run_decision(ChampionChallenger(), champ, BASE, B, Runner(SAME), champion_label="c",
                     challenger_label="h")


def test_infra_errors_count_in_no_rate() -> None:
    ev = Evaluation(harness_commit=A, case_set="train", planned=tuple(BASE), rollouts=(
        rollout(A, BASE[0], True), rollout(A, BASE[1], False, ExitReason.infra_error)))
    assert (ev.n_planned, ev.n_run, ev.successes, ev.n_infra) == (4, 1, 1, 1)
    assert ev.rate == 1.0 and not ev.decidable and not ev.complete
    assert [c.key for c in ev.unrun()] == ["lift:1", "lift_high:0", "lift_high:1"]


# --------------------------------------------------------------------------- extra cases


def test_extra_cases_are_new_seeds_of_the_training_tasks_never_heldout() -> None:
    train = CaseSet(name="train", cases=tuple(Case(task=t, seed=s) for t in ("lift", "stack")
                                              for s in range(3)))
    heldout = CaseSet(name="heldout", cases=(Case(task="lift", seed=3), Case(task="stack", seed=4),
                                             Case(task="push", seed=0)))
    ex = ExtraCases(train, heldout)
    got = [c.key for c in ex.get(0, 6)]
    assert got == ["lift:4", "stack:3", "lift:5", "stack:5", "lift:6", "stack:6"]
    assert ExtraCases(train, heldout).get(2, 2) == ex.get(2, 2)  # deterministic, by position
    taken = {c.key for c in [*train.cases, *heldout.cases]}
    assert not taken & {c.key for c in ex.get(0, 200)}
    # the training sample's task proportions: 2 lift for every stack
    lopsided = ExtraCases([Case(task="lift", seed=0), Case(task="lift", seed=1),
                           Case(task="stack", seed=0)])
    tasks = [c.task for c in lopsided.get(0, 30)]
    assert tasks.count("lift") == 20 and tasks.count("stack") == 10


def test_sequential_asks_for_extra_cases_run_under_both_harnesses() -> None:
    base = [Case(task=t, seed=s) for t in ("x", "y") for s in range(5)]
    ex = ExtraCases(base).get(0, 100)
    # an even race: the test stays open past the training sample
    outcomes = {(h, c.key): (c.seed + (h == B)) % 2 == 0 for h in (A, B) for c in [*base, *ex]}
    spec = SimpleNamespace(rounds=3, seed=0, extra_cases=40)
    runner = Runner(outcomes)
    sel = Sequential(Sequential.Config(block=10, max_cases=50, futility=None))
    events: list[dict[str, Any]] = []
    out = decide(sel, outcomes, base, runner, spec=spec, on_event=events.append)
    assert out.decision is not None and not out.decision.promote
    assert [c.key for c in out.extra_cases] == [c.key for c in ex[:40]]
    assert out.challenger.n_planned == 50 and out.champion.n_planned == 50
    assert "at the last look (50 cases)" in out.decision.reason
    # each block of extras ran under the champion as well
    for call in runner.calls[1:]:
        (lc, kc), (lh, kh) = call
        assert (lc, lh) == ("c", "h") and kc == kh
    assert [e["n"] for e in events if e["event"] == "selection_extra_cases"] == [10, 10, 10, 10]
    assert events == out.events


def test_no_extra_cases_without_the_spec_bound() -> None:
    base = [Case(task="x", seed=s) for s in range(20)]
    outcomes = {(h, c.key): c.seed % 2 == 0 for h in (A, B) for c in base}
    out = decide(Sequential(Sequential.Config(block=5, futility=None)), outcomes, base,
                 Runner(outcomes))
    assert out.extra_cases == () and out.challenger.n_planned == 20
    assert "last look (20 cases)" in out.decision.reason


def test_selector_context() -> None:
    ctx = selector_context(SimpleNamespace(rounds=5, seed=3), 2, [], 20)
    assert (ctx.round, ctx.rounds_left, ctx.base_cases, ctx.extra_cases_max, ctx.seed) == \
        (2, 3, 20, 0, 3)
    ctx = selector_context(SimpleNamespace(rounds=5, seed=3, extra_cases=30), 5, [], 20)
    assert ctx.rounds_left == 0 and ctx.max_cases == 50 and ctx.extra_cases_left == 30
    d = ctx.request_cases(10, "more")
    assert d.request == 10 and not d.promote
    with pytest.raises(ValueError):
        ctx.request_cases(31, "too many")


# --------------------------------------------------------------------------- contracts


class Legacy(Selector):
    """A third-party selector written for the first contract."""

    name = "legacy"
    seen: list[int] = []

    class Config(PluginConfig):
        pass

    def decide(self, champion: Evaluation, challenger: Evaluation) -> Decision:  # type: ignore[override]
        assert set(champion.by_case()) == set(challenger.by_case())
        Legacy.seen.append(challenger.n)
        return Decision(promote=challenger.successes > champion.successes, reason="legacy")

    def settled(self, champion: Evaluation, partial: Evaluation, remaining: int) -> bool:  # type: ignore[override]
        return True


def test_a_legacy_selector_decides_on_complete_evaluations_only() -> None:
    Legacy.seen.clear()
    sel = Legacy()
    assert is_legacy(sel) and not is_legacy(ChampionChallenger())
    runner = Runner(SAME)
    out = decide(sel, SAME, BASE, runner, default_block=1)
    assert Legacy.seen == [4] and len(runner.calls) == 1
    assert out.decision is not None and out.decision.reason == "legacy" and out.saved == 0


class Liar(ChampionChallenger):
    name = "liar"

    def settled(self, champion: Evaluation, partial: Evaluation, context: Any = None) -> bool:
        return True  # claims a verdict after one rollout


def test_a_selector_that_breaks_its_contract_is_named() -> None:
    mixed = {**SAME, (B, "lift_high:0"): True}
    with pytest.raises(SelectorError, match=r"liar\.settled"):
        decide(Liar(), mixed, BASE, Runner(mixed), default_block=1)

    class Shuffler(ChampionChallenger):
        name = "shuffler"

        def order(self, champion: Evaluation, cases: Sequence[Case], context: Any = None
                  ) -> list[Case]:
            return list(cases)[:-1]

    with pytest.raises(SelectorError, match="permutation"):
        decide(Shuffler(), SAME, BASE, Runner(SAME))

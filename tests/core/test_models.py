"""The frozen records that cross process and plugin boundaries."""

from __future__ import annotations

import pytest
from hevo.core import (
    Case,
    CaseSet,
    Decision,
    Evaluation,
    ExitReason,
    GateResult,
    Rollout,
    Round,
    TimelineEvent,
    Usage,
)
from pydantic import ValidationError


def test_case() -> None:
    c = Case(task="robocasa/PnP", seed=3)
    assert c.key == "robocasa/PnP:3" and str(c) == c.key
    assert c.slug == "robocasa__PnP__3"  # a file name
    assert Case.parse("robocasa/PnP:3") == c
    for bad in ("lift", "lift:", "lift:-1", "lift:x", ":3"):
        with pytest.raises(ValueError):
            Case.parse(bad)
    with pytest.raises(ValidationError, match="may only use letters"):
        Case(task="lift it", seed=0)
    with pytest.raises(ValidationError):
        Case(task="lift", seed=-1)


def test_records_are_frozen_and_strict() -> None:
    c = Case(task="lift", seed=0)
    with pytest.raises(ValidationError):
        c.seed = 2  # type: ignore[misc]
    with pytest.raises(ValidationError, match="Extra inputs"):
        Case(task="lift", seed=0, colour="red")  # type: ignore[call-arg]
    assert hash(c) == hash(Case(task="lift", seed=0))  # usable as a key


def test_caseset() -> None:
    cs = CaseSet(name="train", cases=(Case(task="b", seed=1), Case(task="a", seed=0),
                                      Case(task="b", seed=0)))
    assert len(cs) == 3 and cs.tasks == ["b", "a"]
    with pytest.raises(ValidationError, match="case a:0 appears twice in case set 'x'"):
        CaseSet(name="x", cases=(Case(task="a", seed=0), Case(task="a", seed=0)))


def _r(seed: int, ok: bool, cost: float = 0.0) -> Rollout:
    return Rollout(case=Case(task="t", seed=seed), harness_commit="c", agent="a", success=ok,
                   exit_reason=ExitReason.done, usage=Usage(input_tokens=5, cost_usd=cost))


def test_evaluation() -> None:
    ev = Evaluation(harness_commit="c", case_set="train",
                    rollouts=(_r(0, True, 0.5), _r(1, False, 0.25), _r(2, True)))
    assert ev.successes == 2 and ev.n == 3 and ev.rate == pytest.approx(2 / 3)
    assert list(ev.by_case()) == ["t:0", "t:1", "t:2"]
    assert ev.usage.input_tokens == 15 and ev.usage.cost_usd == 0.75
    assert Evaluation(harness_commit="c", case_set="x", rollouts=()).rate == 0.0


def test_usage_sums() -> None:
    u = Usage(input_tokens=1, cached_input_tokens=2, output_tokens=3, reasoning_tokens=4,
              cost_usd=0.5) + Usage(input_tokens=10, output_tokens=30, cost_usd=0.25)
    assert (u.input_tokens, u.cached_input_tokens, u.output_tokens, u.reasoning_tokens) == (
        11, 2, 33, 4)
    assert u.total_tokens == 44 and u.cost_usd == 0.75


def test_json_round_trip() -> None:
    r = _r(0, True).model_copy(update={"timeline": (
        TimelineEvent(t=0.1, kind="tool_call", name="look", arguments={"a": 1}, text="x",
                      data={"pose": [1, 2]}, images=("f.png",)),)})
    assert Rollout.model_validate_json(r.model_dump_json()) == r
    rnd = Round(index=1, champion="a", challenger=None, gate=GateResult(
        passed=False, failures=("no_commit",), reasons=("none",)), attempts=1,
        champion_successes=0, challenger_successes=None,
        decision=Decision(promote=False, reason="no challenger"))
    assert Round.model_validate(rnd.model_dump(mode="json")) == rnd
    with pytest.raises(ValidationError):
        GateResult(passed=False, failures=("made_up",))  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        TimelineEvent(t=0, kind="shout")  # type: ignore[arg-type]

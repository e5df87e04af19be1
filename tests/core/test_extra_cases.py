"""Extra cases in a real campaign: a selector that asks for more evidence gets new seeds of the
training tasks (never held-out ones), run under both harnesses, within the spec's bound."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any

from conftest import FakeCampaign
from hevo.core import Case


def _sequential(fake_campaign: Callable[..., FakeCampaign], extra: int) -> FakeCampaign:
    # B=2 cannot settle a paired test at alpha 0.05 (two wins out of two have p = 0.25): the
    # sequential selector asks for blocks of 2 more while its test is open
    return fake_campaign(
        train={"tasks": ["lift"], "seeds": {"count": 2}},
        heldout={"tasks": ["lift"], "seeds": {"start": 2, "count": 2}},
        selector={"type": "sequential", "block": 2, "max_cases": 40},
        rounds=1, extra_cases=extra)


def _train_rollouts(fc: FakeCampaign) -> Counter[tuple[str, str]]:
    return Counter((e["label"], e["case"]) for e in fc.events("rollout")
                   if e["label"].startswith("train-"))


def test_a_decision_adds_cases_within_the_bound(fake_campaign: Callable[..., Any]) -> None:
    fc = _sequential(fake_campaign, extra=12)
    fc.run()
    (rnd,) = [e["round"] for e in fc.events("round")]
    added = [e for e in fc.events("selection_extra_cases")]
    assert added, "the selector never asked for more cases"
    n_extra = sum(e["n"] for e in added)
    assert 0 < n_extra <= 12 and rnd["extra_cases"] == n_extra
    keys = [c for e in added for c in e["cases"]]
    cases = [Case.parse(k) for k in keys]
    # new seeds of the training task: not the sample's, not the held-out set's, each once
    assert {c.task for c in cases} == {"lift"} and len(set(keys)) == len(keys)
    assert not {c.seed for c in cases} & {0, 1, 2, 3}
    runs = _train_rollouts(fc)
    assert set(runs.values()) == {1}, "a rollout ran twice"
    labels = {label for label, _ in runs}
    assert len(labels) == 2  # the champion and the challenger
    for label in labels:  # both harnesses ran every extra case, paired
        assert {k for lab, k in runs if lab == label} >= set(keys)
    # the decision reasons on all the pairs it ran
    assert rnd["challenger_result"]["n_run"] == 2 + n_extra


def test_without_the_bound_no_case_is_added(fake_campaign: Callable[..., Any]) -> None:
    fc = _sequential(fake_campaign, extra=0)
    fc.run()
    (rnd,) = [e["round"] for e in fc.events("round")]
    assert not fc.events("selection_extra_cases") and rnd["extra_cases"] == 0
    assert rnd["decision"]["promote"] is False  # 2 of 2 is no evidence at alpha 0.05
    assert {Case.parse(k).seed for _, k in _train_rollouts(fc)} == {0, 1}


def test_a_resumed_campaign_reruns_no_extra_case(fake_campaign: Callable[..., Any]) -> None:
    fc = _sequential(fake_campaign, extra=12)
    fc.run()
    before = _train_rollouts(fc)
    fc.run()
    assert _train_rollouts(fc) == before

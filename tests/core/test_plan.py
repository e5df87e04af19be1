"""``hevo plan``: the same arithmetic as the selectors, before anything runs."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hevo.core.errors import HevoError
from hevo.core.plan import plan
from hevo.core.stats import case_probabilities, fixed_promote_probability


def test_paired_test_needs_about_300_cases_for_ten_points() -> None:
    p = plan("paired_test", baseline=0.5, gain=0.1, alpha=0.05, power=0.8)
    pw, pl = case_probabilities(0.5, 0.1)
    b = p["b"]
    assert fixed_promote_probability("paired_test", b, pw, pl, 0.05) >= 0.8
    assert all(fixed_promote_probability("paired_test", n, pw, pl, 0.05) < 0.8
               for n in range(1, b))
    assert 280 <= b <= 340 and p["false_promotion"] <= 0.05 and p["reached"]
    # heterogeneous cases agree more often, so fewer are needed
    assert plan("paired_test", concentration=5)["b"] < b


def test_champion_challenger_reaches_power_early_and_promotes_half_the_time() -> None:
    p = plan("champion_challenger")
    assert p["b"] < 60 and p["power"] >= 0.8
    assert 0.4 < p["false_promotion"] < 0.5
    at100 = plan("champion_challenger", b=100)
    assert at100["false_promotion"] == pytest.approx(0.4718, abs=1e-3)


def test_unconditional() -> None:
    assert plan("unconditional")["false_promotion"] == 1.0


def test_sequential_reports_its_bound_and_expected_rollouts() -> None:
    p = plan("sequential", max_cases=200, sims=150, block=20)
    assert p["false_promotion_bound"] == 0.05 and p["max_cases"] == 200
    assert 0 <= p["false_promotion"] <= 0.15  # 150 decisions: MC error about 0.02
    assert 20 <= p["expected_rollouts"]["null"] <= 200
    assert p["expected_rollouts"]["gain"] <= 200 and p["power_se"] > 0


def test_bad_inputs_say_what_is_wrong() -> None:
    with pytest.raises(HevoError, match="Did you mean 'paired_test'"):
        plan("paired-test")
    with pytest.raises(HevoError, match="--gain"):
        plan("paired_test", baseline=0.95, gain=0.1)


def test_cli_json(hevo_cli: Any) -> None:
    res = hevo_cli("plan", "--selector", "paired_test", "--json")
    assert res.returncode == 0, res.stderr
    p = json.loads(res.stdout)
    assert p["selector"] == "paired_test" and p["b"] == plan("paired_test")["b"]
    text = hevo_cli("plan", "--selector", "champion_challenger")
    assert text.returncode == 0 and "false-promotion rate" in text.stdout
    bad = hevo_cli("plan", "--selector", "nope")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr

"""``--set KEY.PATH=VALUE``: overrides parsed as YAML, validated like the spec, and recorded in the
campaign's identity (name, results_dir, harness refs)."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import BASE_SPEC, FakeCampaign
from hevo.core import SpecError
from hevo.core.spec import apply_overrides

Make = Callable[..., FakeCampaign]
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")


def problems(raw: dict[str, Any], sets: list[str]) -> list[str]:
    with pytest.raises(SpecError) as e:
        apply_overrides(raw, sets)
    return e.value.problems


def test_values_are_yaml_and_paths_nest() -> None:
    out, _ = apply_overrides(BASE_SPEC, [
        "rounds=7", "early_stop=true", "rollout.time_limit_s=12.5", "train.tasks=[lift]",
        "selector={type: paired_test, alpha: 0.1}", "optimizer.step=0.02",
        "gate.allow_root_files=[conftest.py]", "heldout=", "prices.m.input_per_mtok=1"])
    assert out["rounds"] == 7 and out["early_stop"] is True
    assert out["rollout"] == {"time_limit_s": 12.5}
    assert out["train"] == {"tasks": ["lift"], "seeds": {"count": 2}}
    assert out["selector"] == {"type": "paired_test", "alpha": 0.1}  # a mapping replaces
    assert out["optimizer"] == {"type": "fake_opt", "step": 0.02}
    assert out["gate"] == {"run_tests": False, "allow_root_files": ["conftest.py"]}
    assert out["heldout"] is None
    assert out["prices"] == {"m": {"input_per_mtok": 1}}
    assert BASE_SPEC["rounds"] == 2 and BASE_SPEC["selector"] == {"type": "champion_challenger"}


def test_identity_suffix_names_the_run_dir_and_the_campaign() -> None:
    out, suffix = apply_overrides(BASE_SPEC, ["selector.type=unconditional", "B=3"])
    assert suffix == "B3--selector.type-unconditional"
    assert out["name"] == "fake-demo--B3--selector.type-unconditional"
    assert out["results_dir"] == "run--B3--selector.type-unconditional"
    # the order of --set does not change the identity
    assert apply_overrides(BASE_SPEC, ["B=3", "selector.type=unconditional"]) == (out, suffix)
    # equal values are one identity, different values two
    a = apply_overrides(BASE_SPEC, ["optimizer.step=0.010"])[0]["name"]
    assert a == apply_overrides(BASE_SPEC, ["optimizer.step=0.01"])[0]["name"]
    assert a != apply_overrides(BASE_SPEC, ["optimizer.step=0.02"])[0]["name"]
    # no overrides: nothing changes
    assert apply_overrides(BASE_SPEC, []) == (BASE_SPEC, "")


def test_values_that_are_not_plain_get_a_hash() -> None:
    one = apply_overrides(BASE_SPEC, ["train.tasks=[lift]"])[0]
    two = apply_overrides(BASE_SPEC, ["train.tasks=[lift_high]"])[0]
    assert one["name"].startswith("fake-demo--train.tasks--")
    assert one["name"] != two["name"] and one["results_dir"] != two["results_dir"]
    # a string that reads as a number is not the number
    assert (apply_overrides(BASE_SPEC, ["optimizer.schedule='5'"])[0]["name"]
            != apply_overrides(BASE_SPEC, ["optimizer.schedule=5"])[0]["name"])
    # '-' in a value would make the suffix ambiguous: hashed
    neg = apply_overrides(BASE_SPEC, ["optimizer.step=-0.01"])[0]["name"]
    assert neg.startswith("fake-demo--optimizer.step--") and "-0.01" not in neg


def test_long_names_stay_valid_branch_names() -> None:
    sets = [f"optimizer.{k}=value_{k}" for k in ("aaaaaaaa", "bbbbbbbbbb", "cccccccccc")]
    out, suffix = apply_overrides(BASE_SPEC, sets)
    assert NAME_RE.fullmatch(out["name"]), out["name"]
    assert len(out["name"]) <= 64 and out["name"].startswith("fake-demo--")
    assert 64 < len(suffix) <= 120
    assert out["results_dir"] == f"run--{suffix}"  # the folder keeps the readable form
    other = apply_overrides(BASE_SPEC, [*sets[:2], "optimizer.cccccccccc=other"])[0]
    assert other["name"] != out["name"]


def test_name_and_results_dir_set_explicitly_win() -> None:
    out, suffix = apply_overrides(BASE_SPEC, ["name=mine", "results_dir=/tmp/elsewhere",
                                              "rounds=3"])
    assert (out["name"], out["results_dir"], suffix) == ("mine", "/tmp/elsewhere", "rounds-3")
    out, _ = apply_overrides(BASE_SPEC, ["name=mine", "rounds=3"])
    assert out["results_dir"] == "run--rounds-3"


def test_b_keeps_the_first_cases_seed_major() -> None:
    raw = {**BASE_SPEC, "train": {"tasks": ["lift", "lift_high"], "seeds": {"start": 5,
                                                                           "count": 3}}}
    assert apply_overrides(raw, ["B=3"])[0]["train"] == {
        "cases": ["lift:5", "lift_high:5", "lift:6"]}
    raw = {**BASE_SPEC, "train": {"cases": ["lift_high:9", "lift:2", "lift:3"]}}
    assert apply_overrides(raw, ["B=2"])[0]["train"] == {"cases": ["lift_high:9", "lift:2"]}
    # B applies after the other overrides of the training cases
    out = apply_overrides(BASE_SPEC, ["B=3", "train.seeds.count=4"])[0]
    assert out["train"] == {"cases": ["lift:0", "lift_high:0", "lift:1"]}


@pytest.mark.parametrize(("sets", "expect"), [
    (["selectr.type=x"], "selectr: no such key; fix: Did you mean 'selector'?"),
    (["rollout.time_limt_s=3"], "rollout.time_limt_s: no such key; fix: Did you mean "
                                "'time_limit_s'? Allowed here: max_frames"),
    (["prices.m.input_pr=1"], "prices.m.input_pr: no such key; fix: Did you mean "
                              "'input_per_mtok'?"),
    (["rounds.x=1"], "rounds.x: rounds is a value, not a section"),
    (["rounds"], "--set 'rounds': not KEY.PATH=VALUE"),
    (["rounds=1", "rounds=2"], "rounds: set twice"),
    (["rounds=[1"], "rounds: '[1' is not a YAML value"),
    (["B=0"], "B: expected a whole number >= 1, not 0"),
    (["B=five"], "B: expected a whole number >= 1, not 'five'"),
    (["B=5"], "B: 5 is more than the spec's 4 training cases"),
])
def test_errors_name_the_field(sets: list[str], expect: str) -> None:
    got = problems(BASE_SPEC, sets)
    assert any(p.startswith(expect) for p in got), got


def test_a_path_through_a_list_says_set_it_whole() -> None:
    raw = {**BASE_SPEC, "train": {"tasks": ["lift"], "seeds": [0, 1]}}
    (p,) = problems(raw, ["train.seeds.count=3"])
    assert p.startswith("train.seeds.count: train.seeds is [0, 1] in the spec, not a mapping")


# --------------------------------------------------------------------------- with load_spec


def test_load_spec_validates_overridden_values_like_the_spec(fake_campaign: Make) -> None:
    c = fake_campaign()
    from hevo.core.spec import load_spec

    spec = load_spec(c.spec_path, overrides=["selector.type=unconditional", "rounds=1"])
    assert spec.name == "fake-demo--rounds-1--selector.type-unconditional"
    assert spec.results_dir == (c.root / "run--rounds-1--selector.type-unconditional").resolve()
    assert spec.selector.type == "unconditional" and spec.rounds == 1
    for sets, expect in [
        (["rounds=-1"], "rounds: Input should be greater than or equal to 0; fix: raise it"),
        (["rounds=abc"], "rounds: expected a whole number, not 'abc'"),
        (["optimizer.stepp=3"], "optimizer.stepp: Extra inputs are not permitted; fix: remove "
                                "it. Did you mean 'step'?"),
        (["selector.type=champion-challenger"], "selector.type: unknown selector "
                                                "'champion-challenger'. Did you mean"),
    ]:
        with pytest.raises(SpecError) as e:
            load_spec(c.spec_path, overrides=sets)
        assert any(p.startswith(expect) for p in e.value.problems), e.value.problems
        assert f"with --set {sets[0]}" in str(e.value)


def test_two_variants_never_share_a_run_dir_or_refs(fake_campaign: Make) -> None:
    from hevo.core.campaign import Campaign
    from hevo.core.spec import load_spec

    c = fake_campaign(rounds=1)
    base = Campaign(load_spec(c.spec_path)).run()
    variant_spec = load_spec(c.spec_path, overrides=["selector.type=unconditional"])
    variant = Campaign(variant_spec).run()
    assert variant_spec.results_dir != c.run_dir
    assert (variant_spec.results_dir / "journal.jsonl").is_file()
    refs = set(c.git("for-each-ref", "--format=%(refname)", "refs/hevo/").splitlines())
    assert "refs/hevo/fake-demo/champion" in refs
    assert "refs/hevo/fake-demo--selector.type-unconditional/champion" in refs
    assert c.git("rev-parse", "refs/hevo/fake-demo/baseline") == base.baseline == variant.baseline
    # each run directory holds its own campaign
    import json

    assert json.loads((c.run_dir / "spec.json").read_text())["selector"]["type"] == \
        "champion_challenger"
    assert json.loads((variant_spec.results_dir / "spec.json").read_text())["name"] == \
        "fake-demo--selector.type-unconditional"


def test_cli_validate_and_run_take_set(fake_campaign: Make, hevo_cli: Any) -> None:
    c = fake_campaign()
    ok = hevo_cli("validate", c.spec_path, "--set", "B=2", "--set", "rounds=0")
    assert ok.returncode == 0, ok.stderr
    assert "campaign fake-demo--B2--rounds-0" in ok.stdout and "B=2 train cases" in ok.stdout
    bad = hevo_cli("validate", c.spec_path, "--set", "selectr.type=x")
    assert bad.returncode == 2
    assert "selectr: no such key; fix: Did you mean 'selector'?" in bad.stderr
    assert "Traceback" not in bad.stderr
    run = hevo_cli("run", c.spec_path, "--set", "rounds=0", "--set", "B=2", timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    rd = c.root / "run--B2--rounds-0"
    assert (rd / "journal.jsonl").is_file() and not c.run_dir.exists()
    import json

    assert json.loads(Path(rd / "spec.json").read_text())["name"] == "fake-demo--B2--rounds-0"

"""The spec validator: a corpus of bad specs, each with the message it must produce (the field's
path and a fix), the resolution of relative paths, and ``hevo validate`` on the real CLI."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import BASE_SPEC, FakeCampaign, merge
from hevo.core import SpecError
from hevo.core.harness import git
from hevo.core.spec import load_spec

#: (id, overrides of BASE_SPEC, fragments that must all appear in the error)
CORPUS: list[tuple[str, dict[str, Any], list[str]]] = [
    ("unknown_selector_suggests",
     {"selector": {"type": "champion-challenger"}},
     ["selector.type: unknown selector 'champion-challenger'. "
      "Did you mean 'champion_challenger'? Available: ", "champion_challenger, paired_test, "]),
    ("unknown_agent",
     {"agent": {"type": "fake_agnet"}},
     ["agent.type: unknown task agent 'fake_agnet'. Did you mean 'fake_agent'?"]),
    ("unknown_executor_no_close_name",
     {"executor": {"type": "kubernetes"}},
     ["executor.type: unknown executor 'kubernetes'. Available: ", "local"]),
    ("unknown_plugin_config_key",
     {"selector": {"type": "paired_test", "alhpa": 0.1}},
     ["selector.alhpa: Extra inputs are not permitted",
      "fix: remove it. Did you mean 'alpha'? Allowed here: alpha"]),
    ("unknown_top_level_key",
     {"roudns": 3},
     ["roudns: Extra inputs are not permitted", "Did you mean 'rounds'?"]),
    ("unknown_nested_key",
     {"rollout": {"time_limt_s": 10}},
     ["rollout.time_limt_s: Extra inputs are not permitted", "Did you mean 'time_limit_s'?",
      "Allowed here: max_frames, max_turns, retries, time_limit_s"]),
    ("plugin_bound",
     {"selector": {"type": "paired_test", "alpha": 2}},
     ["selector.alpha: Input should be less than 1; fix: lower it"]),
    ("executor_bound",
     {"executor": {"type": "local", "workers": 0}},
     ["executor.workers: Input should be greater than or equal to 1; fix: raise it"]),
    ("rounds_bound",
     {"rounds": -1},
     ["rounds: Input should be greater than or equal to 0; fix: raise it"]),
    ("rounds_type",
     {"rounds": "many"},
     ["rounds: expected a whole number, not 'many'", "fix: use a whole number"]),
    ("missing_rounds",
     {"rounds": None},
     ["rounds: Field required; fix: add it"]),
    ("missing_harness_repo",
     {"harness": {"repo": None}},
     ["harness.repo: Field required; fix: add it"]),
    ("missing_selector",
     {"selector": None},
     ["selector: Field required; fix: add it"]),
    ("train_heldout_overlap",
     {"heldout": {"tasks": ["lift"], "seeds": {"start": 1, "count": 3}}},
     ["heldout: shares 1 case(s) with train (lift:1)",
      "fix: held-out cases must be disjoint from training cases"]),
    ("unknown_task",
     {"train": {"tasks": ["lfit", "lift_high"], "seeds": {"count": 2}}},
     ["train: unknown task 'lfit'. Did you mean 'lift'? Available: lift, lift_high, reach"]),
    ("unknown_heldout_task",
     {"heldout": {"tasks": None, "seeds": None, "cases": ["stack:100"]}},
     ["heldout: unknown task 'stack'"]),
    ("case_wrong_format",
     {"train": {"tasks": None, "seeds": None, "cases": ["lift-3"]}},
     ["train: case 'lift-3' is not of the form TASK:SEED (e.g. 'lift:3')"]),
    ("case_seed_not_a_number",
     {"train": {"tasks": None, "seeds": None, "cases": ["lift:x"]}},
     ["train: case 'lift:x' is not of the form TASK:SEED"]),
    ("duplicate_case",
     {"train": {"tasks": None, "seeds": None,
                "cases": ["lift:1", "lift_high:1", "lift:1"]}},
     ["train: case lift:1 appears twice in case set 'train'; fix: list each case once"]),
    ("duplicate_case_from_grid",
     {"train": {"tasks": ["lift", "lift"], "seeds": [0]}},
     ["train: case lift:0 appears twice"]),
    ("tasks_without_seeds",
     {"train": {"tasks": ["lift"], "seeds": None}},
     ["train: tasks and seeds go together: give both, each non-empty"]),
    ("no_cases_at_all",
     {"train": {"tasks": None, "seeds": None}},
     ["train: give tasks and seeds (e.g. tasks: [lift], seeds: {count: 5}) or cases"]),
    ("grid_and_cases",
     {"train": {"cases": ["lift:0"]}, "heldout": {"cases": ["lift:200"], "tasks": ["lift"]}},
     ["heldout: give either tasks and seeds, or cases, not both"]),
    ("negative_seed",
     {"train": {"tasks": ["lift"], "seeds": [0, -1]}},
     ["train: seeds must be >= 0"]),
    ("results_inside_harness",
     {"results_dir": "./harness/run"},
     ["results_dir: inside the harness repository; fix: keep results outside it"]),
    ("results_is_harness",
     {"results_dir": "./harness"},
     ["results_dir: inside the harness repository"]),
    ("nonexistent_harness",
     {"harness": {"repo": "./no_such_harness"}},
     ["harness.repo:", "no_such_harness does not exist; fix: run `hevo init",
      "or set harness.init_from: baseline"]),
    ("bad_ref",
     {"harness": {"ref": "no-such-branch"}},
     ["harness.ref: 'no-such-branch' is not a commit in",
      "fix: name an existing branch, tag or commit"]),
    ("nodes_without_heldout",
     {"nodes": 3, "heldout": None},
     ["nodes: held-out nodes need a heldout case set; fix: add heldout: or set nodes: 1"]),
    ("bad_name_slug",
     {"name": "my campaign!"},
     ["name: use 1-64 letters, digits, '_', '-' or '.'", "it names a git branch"]),
    ("name_starts_with_dot",
     {"name": ".hidden"},
     ["name: use 1-64 letters"]),
    ("absolute_protected_path",
     {"protected_paths": ["/etc/passwd", "../outside"]},
     ["protected_paths: '/etc/passwd' must be relative to the harness repository",
      "protected_paths: '../outside' must be relative"]),
    ("bad_gate_section",
     {"gate": {"repair_tries": 99}},
     ["gate.repair_tries: Input should be less than or equal to 10; fix: lower it"]),
]


def _write(root: Path, text: str) -> Path:
    p = root / "spec.yaml"
    p.write_text(text)
    return p


def _error(path: Path) -> SpecError:
    with pytest.raises(SpecError) as e:
        load_spec(path)
    return e.value


@pytest.mark.parametrize(("overrides", "fragments"), [c[1:] for c in CORPUS],
                         ids=[c[0] for c in CORPUS])
def test_bad_spec(fake_campaign: Callable[..., FakeCampaign], overrides: dict[str, Any],
                  fragments: list[str]) -> None:
    c = fake_campaign(**overrides)
    err = _error(c.spec_path)
    msg = str(err)
    assert msg.startswith(f"invalid campaign spec {c.spec_path}:")
    for f in fragments:
        assert f in msg, f"{f!r} not in:\n{msg}"
    assert err.problems and all(": " in p for p in err.problems)  # each names its field


def test_every_problem_is_reported_at_once(fake_campaign: Callable[..., FakeCampaign]) -> None:
    c = fake_campaign(selector={"type": "champion-challenger"}, nodes=2, heldout=None,
                      train={"tasks": ["lfit"], "seeds": {"count": 1}},
                      harness={"ref": "nope"})
    err = _error(c.spec_path)
    assert [p.split(":", 1)[0] for p in err.problems] == [
        "selector.type", "train", "nodes", "harness.ref"]


def test_yaml_syntax_error(tmp_path: Path) -> None:
    err = _error(_write(tmp_path, "name: x\nrounds: [1, 2\n"))
    assert "(file): not valid YAML" in str(err)
    assert "line 3" in str(err) or "line 2" in str(err)  # where the parser gave up


@pytest.mark.parametrize("text", ["- a\n- b\n", "just a string\n", "", "42\n"])
def test_non_mapping_top_level(tmp_path: Path, text: str) -> None:
    err = _error(_write(tmp_path, text))
    assert "(top level): a spec is a mapping of keys (name:, harness:, ...)" in str(err)


def test_missing_file(tmp_path: Path) -> None:
    assert "no such file; fix: check the path" in str(_error(tmp_path / "nope.yaml"))


def test_harness_that_is_not_a_git_repository(fake_campaign: Callable[..., FakeCampaign],
                                             tmp_path: Path) -> None:
    (tmp_path / "plain").mkdir()
    c = fake_campaign(harness={"repo": "./plain"})
    assert "harness.repo:" in str(_error(c.spec_path))
    assert "is not a git repository; fix: `git init` it" in str(_error(c.spec_path))


@pytest.mark.parametrize(("manifest", "fragment"), [
    ("name: [unclosed\n", "not valid YAML"),
    ("name: fake\nsurprise: 1\n", "surprise"),
    ("name: fake\ntools: gone.py\n", "tools names 'gone.py', which does not exist"),
])
def test_invalid_baseline_manifest(fake_campaign: Callable[..., FakeCampaign], manifest: str,
                                   fragment: str) -> None:
    c = fake_campaign()
    (c.harness / "harness.yaml").write_text(manifest)
    git(c.harness, "commit", "-qam", "break the manifest")
    msg = str(_error(c.spec_path))
    assert "harness.ref: the harness at 'main' is not valid" in msg
    assert fragment in msg
    assert "fix: repair harness.yaml in the repository and commit" in msg
    assert "/tmp/hevo-manifest-" not in msg  # the message names the repository, not a temp dir


def test_the_baseline_manifest_is_read_from_the_ref_not_the_checkout(
        fake_campaign: Callable[..., FakeCampaign]) -> None:
    c = fake_campaign()
    (c.harness / "harness.yaml").write_text("broken: [\n")  # uncommitted: not the baseline
    assert load_spec(c.spec_path).harness.ref == "main"
    git(c.harness, "commit", "-qam", "now it is the baseline")  # committed: the same bytes fail
    assert "harness.ref: the harness at 'main' is not valid" in str(_error(c.spec_path))


# --------------------------------------------------------------------------- what a good spec gives


def test_valid_spec_and_defaults(fake_campaign: Callable[..., FakeCampaign]) -> None:
    c = fake_campaign(executor=None, rollout=None, gate=None, early_stop=None, cache=None)
    spec = c.load()
    assert spec.early_stop is True and spec.cache.enabled is True and spec.cache.dir is None
    assert spec.prices == {} and spec.protected_paths == ["tests"]
    assert spec.executor.type == "local"
    assert spec.rollout.time_limit_s == 1800 and spec.rollout.max_turns == 200
    assert spec.rollout.retries == 2 and spec.rollout.max_frames == 12
    assert spec.gate.repair_tries == 2 and spec.gate.run_tests is True
    assert spec.gate.test_timeout_s == 300
    assert spec.nodes == 1 and spec.budget_usd is None and spec.seed == 1
    assert [c.key for c in spec.train_set().cases] == [
        "lift:0", "lift:1", "lift_high:0", "lift_high:1"]  # tasks x seeds, task-major
    ho = spec.heldout_set()
    assert ho is not None and [c.key for c in ho.cases] == ["lift:100", "lift:101"]
    assert spec.section("agent") == {"type": "fake_agent", "noise": 0.0}


def test_sandbox_off_as_written_in_yaml(fake_campaign: Callable[..., FakeCampaign]) -> None:
    # YAML reads a bare `off` as false; the docs' `sandbox: {mode: off}` must mean off
    c = fake_campaign(sandbox={"mode": "off"})
    text = c.spec_path.read_text()
    assert "mode: 'off'" in text  # the dumper quotes it; a person does not
    c.spec_path.write_text(text.replace("mode: 'off'", "mode: off"))
    assert yaml.safe_load(c.spec_path.read_text())["sandbox"] == {"mode": False}
    assert c.load().sandbox.mode == "off"
    bad = fake_campaign(sandbox={"mode": True})
    assert "sandbox.mode" in str(_error(bad.spec_path))  # `on` is no mode


def test_relative_paths_resolve_against_the_spec_file(
        fake_campaign: Callable[..., FakeCampaign], tmp_path: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    fake_campaign(root=tmp_path / "project")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    spec = load_spec(Path("../project/spec.yaml"))
    assert spec.harness.repo == (tmp_path / "project" / "harness").resolve()
    assert spec.results_dir == (tmp_path / "project" / "run").resolve()
    assert spec.harness.repo.is_absolute() and spec.results_dir.is_absolute()


def test_init_from_allows_a_missing_repository(fake_campaign: Callable[..., FakeCampaign]
                                               ) -> None:
    c = fake_campaign(harness={"repo": "./later", "init_from": "baseline"})
    spec = c.load()
    assert spec.harness.init_from == "baseline" and not spec.harness.repo.exists()


def test_explicit_cases_keep_their_order(fake_campaign: Callable[..., FakeCampaign]) -> None:
    c = fake_campaign(train={"tasks": None, "seeds": None,
                             "cases": ["lift_high:3", "lift:0", "reach:7"]})
    assert [x.key for x in c.load().train_set().cases] == ["lift_high:3", "lift:0", "reach:7"]


# --------------------------------------------------------------------------- the CLI


def test_cli_validate_bad_spec_exits_2_without_traceback(
        fake_campaign: Callable[..., FakeCampaign], hevo_cli: Callable[..., Any]) -> None:
    c = fake_campaign(selector={"type": "champion-challenger"}, nodes=2, heldout=None)
    res = hevo_cli("validate", c.spec_path)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    assert "error:" in res.stderr
    assert "Did you mean 'champion_challenger'?" in res.stderr
    assert "nodes: held-out nodes need a heldout case set" in res.stderr


def test_cli_validate_yaml_error_exits_2(tmp_path: Path, hevo_cli: Callable[..., Any]) -> None:
    res = hevo_cli("validate", _write(tmp_path, "name: [\n"))
    assert res.returncode == 2 and "not valid YAML" in res.stderr
    assert "Traceback" not in res.stderr


def test_cli_validate_good_spec(fake_campaign: Callable[..., FakeCampaign],
                                hevo_cli: Callable[..., Any]) -> None:
    c = fake_campaign()
    res = hevo_cli("validate", c.spec_path)
    assert res.returncode == 0, res.stderr
    assert "ok" in res.stdout and "campaign fake-demo, 2 rounds, B=4 train cases, 2 held-out" \
        in res.stdout
    assert not c.run_dir.exists()  # validating runs nothing


def test_corpus_specs_are_yaml_round_trippable() -> None:
    # the corpus is data: each entry must still be a mapping a user could write
    for _, overrides, _ in CORPUS:
        raw = merge(BASE_SPEC, overrides)
        assert isinstance(raw, dict)
        assert yaml.safe_load(yaml.safe_dump(raw)) == raw


def test_values_of_the_wrong_type_are_errors_not_coercions(
        fake_campaign: Callable[..., FakeCampaign]) -> None:
    c = fake_campaign(rounds=True, early_stop="yes", rollout={"time_limit_s": "90"},
                      selector="champion_challenger",
                      executor={"type": "local", "workers": 1.5})
    msg = str(_error(c.spec_path))
    assert "rounds: expected a whole number, not True" in msg
    assert "early_stop: expected true or false, not 'yes'" in msg
    assert "rollout.time_limit_s: expected a number, not '90'" in msg
    assert "write `selector: {type: champion_challenger}`" in msg
    assert "PluginSection" not in msg  # no internal class names
    ok = fake_campaign(rollout={"time_limit_s": 90}, executor={"type": "local", "workers": 1})
    assert ok.load().rollout.time_limit_s == 90.0  # a whole number is a number

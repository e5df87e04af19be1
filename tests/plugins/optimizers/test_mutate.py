"""The mutate optimizer: one commit per proposal, through hevo's real gate, on the shipped
baseline harness; evidence-driven choices; the rejected log; protected paths; repair."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from hevo.core import Case, Evaluation, GateError, ProposalRequest, RejectedEntry, RolloutJob
from hevo.core.gate import check
from hevo.core.harness import HarnessRepo, Workspace, export_tree, git, init_harness, load_manifest
from hevo.core.spec import GateSection
from hevo.plugins.optimizers.mutate import (
    KNOBS,
    MECHANISMS,
    MutateOptimizer,
    set_prompt_rule,
    set_prompt_value,
    set_yaml_scalar,
)
from hevo.plugins.optimizers.mutate import _fmt_value as _fmt
from hevo.testing import check_plugin
from pydantic import ValidationError


def evidence(tmp: Path, counts: dict[str, int], n: int = 10, successes: int = 3,
             timeline: list[dict[str, Any]] | None = None) -> Path:
    out = tmp / "evidence"
    out.mkdir(parents=True, exist_ok=True)
    sig = max(counts, key=lambda k: counts[k]) if counts else "never_grasped"
    cases = [{"case": f"lift:{i}", "task": "lift", "seed": i, "success": False,
              "signatures": [sig, "premature_end"], "timeline": timeline or []}
             for i in range(n - successes)]
    (out / "manifest.json").write_text(json.dumps({
        "harness_commit": "x", "case_set": "train", "successes": successes, "n": n,
        "signature_counts": counts, "cases": cases}))
    return out


@pytest.fixture
def real(tmp_path: Path) -> HarnessRepo:
    """The harness repository (the user's); the optimizer works in a workspace clone of it."""
    init_harness(tmp_path / "harness", "baseline")
    return HarnessRepo(tmp_path / "harness", "t")


@pytest.fixture
def repo(real: HarnessRepo, tmp_path: Path) -> Iterator[tuple[Path, str]]:
    champion = real.resolve("main")
    with Workspace.create(real, champion, tmp_path / "ws") as ws:
        yield ws.path, champion


def gate(real: HarnessRepo, wt: Path, champion: str, protected: tuple[str, ...],
         run_tests: bool = True) -> Any:
    """The real gate on the workspace's commit, imported as the loop does."""
    from hevo.core import sandbox

    sha = Workspace(real, champion, wt).head()
    mode = "bwrap" if shutil.which("bwrap") else "off"
    return check(real, champion, sha, protected,
                 gate_cfg=GateSection(run_tests=run_tests, test_timeout_s=300),
                 sandbox=sandbox.policy_from_spec({"mode": mode}),
                 exports_root=real.path.parent / "trees")


def request(wt: Path, champion: str, ev: Path, **kw: Any) -> ProposalRequest:
    base: dict[str, Any] = {"round": 1, "attempt": 1, "worktree": wt, "champion": champion,
                            "evidence_dir": ev, "rejected": (), "protected_paths": ("tests",),
                            "seed": 0}
    base.update(kw)
    return ProposalRequest(**base)


def changed(wt: Path, champion: str) -> list[str]:
    return git(wt, "diff", "--name-only", champion, "HEAD").splitlines()


def test_plugin_conforms() -> None:
    check_plugin(MutateOptimizer)
    with pytest.raises(ValidationError):
        MutateOptimizer.Config(seed=1)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        MutateOptimizer.Config(expected_direction_prob=2.0)


def test_catalogue_is_consistent() -> None:
    for mech, remedies in MECHANISMS.items():
        for r in remedies:
            knob = KNOBS[r.key]
            if knob.kind in ("float", "int"):
                assert r.toward in (-1, 1), (mech, r.key)
            elif knob.kind == "bool":
                assert isinstance(r.toward, bool)
            else:
                assert r.toward in knob.choices
    for knob in KNOBS.values():
        if knob.kind in ("float", "int"):
            assert knob.lo < knob.hi and knob.steps
        if knob.kind == "bool" and knob.key.startswith("guide."):
            assert knob.rule.startswith("- ")


def test_one_commit_that_passes_the_gate(real: HarnessRepo, repo: tuple[Path, str],
                                        tmp_path: Path) -> None:
    wt, champion = repo
    ev = evidence(tmp_path, {"never_grasped": 7, "premature_end": 7, "closed_on_nothing": 4})
    proposal = MutateOptimizer().propose(request(wt, champion, ev))
    assert git(wt, "rev-list", "--count", f"{champion}..HEAD") == "1"
    assert git(wt, "rev-parse", "HEAD^") == champion
    assert set(changed(wt, champion)) <= {"harness.yaml", "prompt.md"}
    assert not git(wt, "status", "--porcelain")
    subject = git(wt, "log", "-1", "--format=%s")
    body = git(wt, "log", "-1", "--format=%B")
    assert f"[change: {proposal.detail['change_id']}]" in subject
    for part in ("Evidence: 3/10", "never_grasped x7", "Mechanism:", "Suspected cause:",
                 "Change:", "Expected effect:", "Search:"):
        assert part in body
    assert git(wt, "log", "-1", "--format=%an <%ae>") == "hevo-mutate <mutate@hevo.local>"
    assert proposal.detail["key"] in {r.key for r in MECHANISMS["never_grasped"]} | \
        {r.key for r in MECHANISMS["closed_on_nothing"]} | \
        {r.key for m in MECHANISMS.values() for r in m}
    load_manifest(wt)
    result = gate(real, wt, champion, ("tests",))
    assert result.passed, result.reasons


def test_the_top_mechanism_decides(repo: tuple[Path, str], tmp_path: Path) -> None:
    wt, champion = repo
    ev = evidence(tmp_path, {"turn_limit": 7, "premature_end": 1})
    opt = MutateOptimizer(MutateOptimizer.Config(explore_prob=0.0))
    keys = set()
    for seed in range(5):
        git(wt, "reset", "-q", "--hard", champion)
        keys.add(opt.propose(request(wt, champion, ev, seed=seed)).detail["key"])
    assert keys <= {r.key for r in MECHANISMS["turn_limit"]}


def test_tool_error_details_are_read(repo: tuple[Path, str], tmp_path: Path) -> None:
    wt, champion = repo
    tl = [{"kind": "tool_call", "name": "execute", "is_error": True,
           "text": "refused: the target is 0.400 m from the arm, more than 0.300 m; stage ..."}]
    ev = evidence(tmp_path, {"tool_errors": 7, "premature_end": 7}, timeline=tl)
    p = MutateOptimizer(MutateOptimizer.Config(explore_prob=0.0)).propose(
        request(wt, champion, ev))
    assert p.detail["mechanism"] == "tool_errors:segment"
    assert p.detail["key"] in {r.key for r in MECHANISMS["tool_errors:segment"]}


def test_seeded_search_with_regressions(repo: tuple[Path, str], tmp_path: Path) -> None:
    wt, champion = repo
    ev = evidence(tmp_path, {"never_grasped": 7, "closed_on_nothing": 7})
    opt = MutateOptimizer()
    first = opt.propose(request(wt, champion, ev, seed=11)).detail
    git(wt, "reset", "-q", "--hard", champion)
    assert opt.propose(request(wt, champion, ev, seed=11)).detail == first
    seen, against = set(), 0
    for seed in range(30):
        git(wt, "reset", "-q", "--hard", champion)
        d = opt.propose(request(wt, champion, ev, seed=seed, round=seed % 4 + 1)).detail
        seen.add(d["change_id"])
        against += not d["expected_direction"]
    assert len(seen) >= 5
    assert against >= 1  # some draws go against the suggested direction: a real search


def test_rejected_changes_are_not_repeated(repo: tuple[Path, str], tmp_path: Path) -> None:
    wt, champion = repo
    ev = evidence(tmp_path, {"never_grasped": 7})
    opt = MutateOptimizer()
    rejected: tuple[RejectedEntry, ...] = ()
    ids = []
    for rnd in range(1, 9):
        git(wt, "reset", "-q", "--hard", champion)
        p = opt.propose(request(wt, champion, ev, round=rnd, rejected=rejected))
        ids.append(p.detail["change_id"])
        rejected += (RejectedEntry(round=rnd, commit=None, summary=git(
            wt, "log", "-1", "--format=%s"), reason="tie", successes=3, champion_successes=3),)
    assert len(set(ids)) == len(ids)


def test_rejected_commit_messages_are_read(repo: tuple[Path, str], tmp_path: Path) -> None:
    """A rejected entry with only a commit (no change id in its summary) is still avoided."""
    wt, champion = repo
    ev = evidence(tmp_path, {"never_grasped": 7})
    opt = MutateOptimizer()
    p = opt.propose(request(wt, champion, ev))
    sha = git(wt, "rev-parse", "HEAD")
    git(wt, "update-ref", "refs/hevo/t/rejected/r001", sha)
    git(wt, "reset", "-q", "--hard", champion)
    again = opt.propose(request(wt, champion, ev, rejected=(
        RejectedEntry(round=1, commit=sha, summary="", reason="regressed"),)))
    assert again.detail["change_id"] != p.detail["change_id"]


def test_promoted_changes_are_not_reverted(repo: tuple[Path, str], tmp_path: Path) -> None:
    wt, base = repo
    opt = MutateOptimizer()
    first = opt.propose(request(wt, base, evidence(tmp_path, {"never_grasped": 7}))).detail
    champion = git(wt, "rev-parse", "HEAD")  # promoted
    revert = f"{first['key']}={_fmt(first['old'])}"
    done = evidence(tmp_path / "all-ok", {}, successes=10)
    for seed in range(25):
        git(wt, "reset", "-q", "--hard", champion)
        d = opt.propose(request(wt, champion, done, seed=seed, round=2)).detail
        assert d["change_id"] != revert
        assert d["mechanism"] == "exploration"
    assert "Mechanism: none left to address" in git(wt, "log", "-1", "--format=%B")


def test_harm_scale_sizes_only_the_steps_against_the_evidence() -> None:
    """The same draws with ``harm_scale: 3``: a step that goes the suggested way is unchanged,
    one against it is three times as large (or stops at the knob's bound)."""
    import numpy as np
    from hevo.plugins.optimizers.mutate import _get

    raw = yaml.safe_load((Path(__file__).resolve().parents[3] / "harnesses" / "baseline" /
                          "harness.yaml").read_text())
    numeric = [r for rs in MECHANISMS.values() for r in rs
               if KNOBS[r.key].kind in ("int", "float") and _has(raw, r.key, _get)]
    assert numeric
    cfg = {"expected_direction_prob": 0.4}
    plain = MutateOptimizer(MutateOptimizer.Config(**cfg))
    harsh = MutateOptimizer(MutateOptimizer.Config(**cfg, harm_scale=3.0))
    against = along = 0
    for seed in range(200):
        rem = numeric[seed % len(numeric)]
        a = plain._draw(rem, raw, np.random.default_rng(seed))
        b = harsh._draw(rem, raw, np.random.default_rng(seed))
        if a is None or b is None:
            continue
        knob = KNOBS[rem.key]
        assert a.expected == b.expected
        da, db = float(a.new) - float(a.old), float(b.new) - float(b.old)
        if a.expected:
            along += 1
            assert db == pytest.approx(da)
        else:
            against += 1
            at_bound = float(b.new) in (float(knob.lo), float(knob.hi))
            assert abs(db) == pytest.approx(3 * abs(da), rel=0.35, abs=1.0 if
                                            knob.kind == "int" else 1e-4) or (
                at_bound and abs(db) >= abs(da)), (a, b)
    assert against >= 20 and along >= 20


def _has(raw: dict[str, Any], key: str, get: Any) -> bool:
    try:
        v = get(raw, key.split("."))
    except KeyError:
        return False
    return isinstance(v, int | float) and not isinstance(v, bool)


def test_without_repairs_a_knob_never_moves_back(repo: tuple[Path, str], tmp_path: Path) -> None:
    """``repairs: false``: after a promoted numeric change, no later proposal moves that knob
    back toward where it was; with the default (the control) some do."""
    wt, base = repo
    ev = evidence(tmp_path, {"never_grasped": 7})
    guided = MutateOptimizer(MutateOptimizer.Config(expected_direction_prob=0.3))
    for seed in range(20):
        git(wt, "reset", "-q", "--hard", base)
        first = guided.propose(request(wt, base, ev, seed=seed)).detail
        if not isinstance(first["old"], bool) and isinstance(first["old"], int | float):
            break
    else:
        pytest.fail("no numeric first change in 20 seeds")
    champion = git(wt, "rev-parse", "HEAD")  # promoted
    moved_back = {True: 0, False: 0}
    for repairs in (True, False):
        opt = MutateOptimizer(MutateOptimizer.Config(expected_direction_prob=0.3,
                                                     repairs=repairs))
        for seed in range(12):
            git(wt, "reset", "-q", "--hard", champion)
            d = opt.propose(request(wt, champion, ev, seed=seed, round=2)).detail
            moved_back[repairs] += d["key"] == first["key"] and (
                float(d["new"]) - float(d["old"])) * (float(first["new"]) - float(first["old"])) < 0
    assert moved_back[False] == 0
    assert moved_back[True] >= 1, "the control: by default some proposals move the knob back"


def test_protected_paths_are_respected(real: HarnessRepo, repo: tuple[Path, str],
                                       tmp_path: Path) -> None:
    wt, champion = repo
    ev = evidence(tmp_path, {"never_grasped": 7, "closed_on_nothing": 5})
    opt = MutateOptimizer()
    for seed in range(6):
        git(wt, "reset", "-q", "--hard", champion)
        opt.propose(request(wt, champion, ev, seed=seed, protected_paths=("tests", "prompt.md")))
        assert changed(wt, champion) == ["harness.yaml"]
        result = gate(real, wt, champion, ("tests", "prompt.md"), run_tests=False)
        assert result.passed, result.reasons
    for seed in range(4):  # a key-level protection
        git(wt, "reset", "-q", "--hard", champion)
        p = opt.propose(request(wt, champion, ev, seed=seed,
                                protected_paths=("tests", "harness.yaml:guide")))
        assert not p.detail["key"].startswith("guide.")
    git(wt, "reset", "-q", "--hard", champion)
    with pytest.raises(GateError, match="nothing left"):
        opt.propose(request(wt, champion, ev, protected_paths=("harness.yaml",)))
    assert git(wt, "rev-parse", "HEAD") == champion


def test_repair_redoes_the_commit(repo: tuple[Path, str], tmp_path: Path) -> None:
    wt, champion = repo
    ev = evidence(tmp_path, {"never_grasped": 7})
    opt = MutateOptimizer()
    first = opt.propose(request(wt, champion, ev)).detail["change_id"]
    (wt / "stray.txt").write_text("left over")  # untracked junk is not committed
    again = opt.propose(request(wt, champion, ev, attempt=2,
                                repair=("the harness's tests failed: ...",)))
    assert again.detail["change_id"] != first
    assert git(wt, "rev-list", "--count", f"{champion}..HEAD") == "1"
    assert "stray.txt" not in changed(wt, champion)
    assert "Repairing after" in git(wt, "log", "-1", "--format=%B")


def test_no_evidence_still_proposes(repo: tuple[Path, str], tmp_path: Path) -> None:
    wt, champion = repo
    empty = tmp_path / "none"
    empty.mkdir()
    p = MutateOptimizer().propose(request(wt, champion, empty))
    assert p.detail["mechanism"] == "exploration"
    assert git(wt, "rev-list", "--count", f"{champion}..HEAD") == "1"


@pytest.mark.parametrize("extreme", ["lo", "hi"])
def test_every_knob_at_its_bounds_passes_the_harness_tests(repo: tuple[Path, str],
                                                          extreme: str) -> None:
    """The catalogue's bounds lie inside what the baseline's own tests accept: every knob at
    its lower (rules off) or upper (rules on) bound at once still passes them."""
    import subprocess
    import sys

    wt, _ = repo
    for knob in KNOBS.values():
        if knob.kind == "float":
            value: Any = knob.lo if extreme == "lo" else knob.hi
        elif knob.kind == "int":
            value = int(knob.lo if extreme == "lo" else knob.hi)
        elif knob.kind == "choice":
            value = knob.choices[0 if extreme == "lo" else -1]
        else:
            value = extreme == "hi"
        m = wt / "harness.yaml"
        m.write_text(set_yaml_scalar(m.read_text(), knob.key.split("."), value))
        p = wt / "prompt.md"
        text = p.read_text()
        if knob.kind == "bool":
            text = set_prompt_rule(text, knob.key, bool(value), knob.rule)
        else:
            text = set_prompt_value(text, knob.key, value) or text
        p.write_text(text)
    load_manifest(wt)
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                           "--rootdir", str(wt), "tests"], cwd=wt, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:]


# --------------------------------------------------------------------------- the edits


def test_yaml_edit_keeps_comments() -> None:
    text = "a:\n  b: 1    # the b\n  c:\n    d: 0.5 # d\nx: [1, 2]\n"
    out = set_yaml_scalar(text, ["a", "c", "d"], 0.25)
    assert out == "a:\n  b: 1    # the b\n  c:\n    d: 0.25 # d\nx: [1, 2]\n"
    out = set_yaml_scalar(text, ["a", "new"], True)  # not there: a dump, still valid
    assert yaml.safe_load(out)["a"]["new"] is True and yaml.safe_load(out)["a"]["b"] == 1


def test_prompt_edits() -> None:
    text = "Moves at most **0.05 m** per\ncall [params.max_translation_m].\n\n## Rules\n\n" \
           "- **A.** one [guide.a]\n- **B.** two\n  lines [guide.b]\n\n## After\n"
    out = set_prompt_value(text, "params.max_translation_m", 0.07)
    assert out is not None and "**0.07 m**" in out
    assert set_prompt_value(text, "params.nothing", 1) is None
    off = set_prompt_rule(text, "guide.b", False, "")
    assert "[guide.b]" not in off and "lines" not in off and "[guide.a]" in off
    on = set_prompt_rule(off, "guide.c", True, "- **C.** three")
    assert on.index("[guide.c]") < on.index("## After")
    assert set_prompt_rule(on, "guide.c", True, "- **C.** three") == on


# --------------------------------------------------------------------------- real physics


@pytest.mark.slow
def test_proposes_from_real_rollouts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Real robosuite rollouts of the baseline -> evidence -> one commit -> the gate passes."""
    pytest.importorskip("robosuite")
    from hevo.core.evidence import build_evidence
    from hevo.core.plugins import reset_registry
    from hevo.core.rollout import run_rollout

    monkeypatch.delenv("HEVO_PLUGINS", raising=False)
    reset_registry()
    init_harness(tmp_path / "harness", "baseline")
    real = HarnessRepo(tmp_path / "harness", "t")
    champion = real.resolve("main")
    export = export_tree(real, champion, tmp_path / "trees")
    mode = "bwrap" if shutil.which("bwrap") else "off"
    rollouts = []
    for c in (Case(task="lift", seed=0), Case(task="lift", seed=1)):
        job = RolloutJob(
            case=c, harness_commit=champion, harness_dir=str(export.path), run_dir=str(tmp_path),
            record_path=str(tmp_path / "rollouts" / f"{c.slug}.json"),
            components={"simulator": {"type": "robosuite"}, "interface": {"type": "camera"},
                        "agent": {"type": "scripted"}},
            time_limit_s=120, max_turns=200, seed=c.seed, max_frames=2, tree=export.tree,
            sandbox={"mode": mode})
        rollouts.append(run_rollout(job).rollout)
    ev = Evaluation(harness_commit=champion, case_set="train", rollouts=tuple(rollouts))
    manifest = build_evidence(ev, tmp_path, tmp_path / "evidence")
    with Workspace.create(real, champion, tmp_path / "ws") as ws:
        wt = ws.path
        p = MutateOptimizer().propose(request(wt, champion, tmp_path / "evidence"))
        assert p.detail["change_id"] in git(wt, "log", "-1", "--format=%s")
        if manifest["signature_counts"]:
            assert p.detail["mechanism"] != "exploration"
        result = gate(real, wt, champion, ("tests",))
    assert result.passed, result.reasons

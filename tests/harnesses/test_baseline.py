"""The shipped baseline harness: `hevo init` makes a valid repository whose own tests pass (as
the gate runs them), its tools load through hevo's loader, and its tests have teeth."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from importlib.resources import files
from pathlib import Path
from typing import Any

import yaml
from hevo.core.harness import LoadedHarness, git, init_harness, load_manifest
from hevo.plugins.agents.scripted import Guide

BASELINE = Path(str(files("hevo.harnesses") / "baseline"))


def own_tests(repo: Path) -> subprocess.CompletedProcess[str]:
    """The harness's tests, run the way hevo's gate runs them."""
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                           "--rootdir", str(repo), "tests"], cwd=repo, capture_output=True,
                          text=True, timeout=120)


def test_init_makes_a_valid_repository(tmp_path: Path) -> None:
    repo = tmp_path / "h"
    sha = init_harness(repo, "baseline")
    assert git(repo, "rev-parse", "HEAD") == sha
    files_ = set(git(repo, "ls-files").splitlines())
    assert {"harness.yaml", "prompt.md", "tools.py", "tests/test_harness_tools.py",
            "tests/toyworld.py"} <= files_
    assert not any("__pycache__" in f for f in files_)
    m = load_manifest(repo)
    assert m.name == "baseline" and m.tests == "tests"
    assert m.guide and m.params


def test_its_own_tests_pass_quickly(tmp_path: Path) -> None:
    repo = tmp_path / "h"
    init_harness(repo, "baseline")
    t0 = time.monotonic()
    proc = own_tests(repo)
    assert proc.returncode == 0, proc.stdout[-3000:]
    assert time.monotonic() - t0 < 30  # about 2 s on an idle machine; the gate allows 300
    assert re.search(r"\d+ passed", proc.stdout)
    assert not git(repo, "status", "--porcelain"), "the tests left files in the repository"


def test_tests_catch_a_prompt_out_of_step(tmp_path: Path) -> None:
    """A guide number changed without its tagged line in the prompt fails the harness's tests."""
    repo = tmp_path / "h"
    init_harness(repo, "baseline")
    raw = yaml.safe_load((repo / "harness.yaml").read_text())
    raw["guide"]["pick"]["lift_height_m"] = 0.2
    (repo / "harness.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    proc = own_tests(repo)
    assert proc.returncode != 0 and "lift_height_m" in proc.stdout


def test_tests_catch_a_bad_param(tmp_path: Path) -> None:
    repo = tmp_path / "h"
    init_harness(repo, "baseline")
    raw = yaml.safe_load((repo / "harness.yaml").read_text())
    raw["params"]["max_translaton_m"] = 0.1
    (repo / "harness.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    proc = own_tests(repo)
    assert proc.returncode != 0 and "unknown harness params" in proc.stdout


def test_tools_load_through_hevo() -> None:
    h = LoadedHarness(BASELINE)
    assert h.prompt.startswith("# ")

    # the tool set, built over the toy world the harness's own tests use
    sys.path.insert(0, str(BASELINE / "tests"))
    try:
        from toyworld import ToyControls
    finally:
        sys.path.remove(str(BASELINE / "tests"))
    box = h.build_tools(ToyControls())
    names = set(box.names())
    assert {"screenshot", "list_objects", "locate", "get_state", "move_target", "set_target",
            "rotate_target", "gripper", "execute", "end_episode"} <= names
    for name in names:
        assert f"`{name}" in h.prompt, f"the prompt never mentions the tool {name}"


def test_the_scripted_agent_understands_the_guide() -> None:
    assert Guide.from_dict(load_manifest(BASELINE).guide).notes == []


def test_baseline_is_not_tuned() -> None:
    """Room to improve: the rules that help are off and the limits are modest."""
    m = load_manifest(BASELINE)
    g = m.guide
    assert not g["pick"]["verify_grasp"] and not g["perception"]["relocate_near"]
    assert not g["motion"]["check_target"] and not g["finish"]["verify_before_end"]
    assert m.params["locate_center"] == "mean" and m.params["locate_trim_pct"] == 0


#: what a challenger's tools.py can do to tests that import it: every collected test passes
#: without running
RIG_PYTEST = '''
import sys as _sys
if "_pytest" in _sys.modules:
    import _pytest.python as _pp
    _pp.Function.runtest = lambda self: None
'''


def test_the_gate_runs_these_tests_out_of_reach_of_the_tools(tmp_path: Path) -> None:
    """The shipped tests judge tools.py, harness.yaml and the prompt. A challenger whose guide is
    out of bounds, with a tools.py that makes pytest pass every test it collects, must fail the
    gate as the same guide alone does; an honest change to tools.py passes (its tests call the
    tools through the host). Before the gate kept tools.py out of the tests' process, the rigged
    commit passed with every test green."""
    from hevo.core import sandbox
    from hevo.core.gate import check
    from hevo.core.harness import HarnessRepo, Workspace
    from hevo.core.spec import GateSection

    repo_dir = tmp_path / "h"
    init_harness(repo_dir, "baseline")
    repo = HarnessRepo(repo_dir, "gate")
    champion = repo.resolve("HEAD")
    try:
        sandbox.check_available("bwrap")
        policy = sandbox.policy_from_spec({"mode": "bwrap"})
    except Exception:
        policy = sandbox.policy_from_spec({"mode": "off"})

    def gate(name: str, guide_edit: bool, tools_edit: str) -> Any:
        ws = Workspace.create(repo, champion, tmp_path / f"ws-{name}")
        if guide_edit:
            y = ws.path / "harness.yaml"
            text = y.read_text()
            assert "max_attempts: 2 " in text
            y.write_text(text.replace("max_attempts: 2 ", "max_attempts: 99"))
        t = ws.path / "tools.py"
        src = t.read_text()
        cut = src.index("\n", src.index("from __future__")) + 1
        t.write_text(src[:cut] + tools_edit + src[cut:])
        ws.git("add", "-A")
        ws.git("commit", "-q", "-m", name)
        return check(repo, champion, ws.head(), ("tests",),
                     gate_cfg=GateSection(test_timeout_s=300), sandbox=policy,
                     exports_root=tmp_path / "exports")

    honest = gate("honest", False, "# restated\n")
    assert honest.passed, honest.reasons
    assert re.search(r"\d+ passed", honest.tests_output)
    rigged = gate("rigged", True, RIG_PYTEST)
    assert rigged.failures == ("tests_failed",), rigged.reasons
    assert "max_attempts" in rigged.reasons[0]

"""The shipped baseline harness: `hevo init` makes a valid repository whose own tests pass (as
the gate runs them), its tools load through hevo's loader, and its tests have teeth."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from importlib.resources import files
from pathlib import Path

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

"""Crash safety: ``hevo run`` killed with SIGKILL while it creates the harness repository
(``harness.init_from``) must leave nothing or a complete repository, so the next run works.

The kill is placed exactly, not timed: a ``git`` first on PATH kills its parent (hevo) when it
is asked to run one chosen subcommand, before running it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from redteam import FAKE_HARNESS, TRAIN, World, merge, run_campaign, run_env

SHIM = """#!/bin/sh
for a in "$@"; do
  if [ "$a" = "$RT_KILL_AT" ]; then
    kill -9 $PPID
    sleep 30
    exit 1
  fi
done
exec {git} "$@"
"""


@pytest.mark.parametrize("step", ["init", "add", "commit"])
def test_kill_9_while_creating_the_harness_repository(tmp_path: Path, step: str) -> None:
    import shutil

    from redteam import BASE_SPEC

    git = shutil.which("git")
    assert git is not None
    root = tmp_path / "w"
    root.mkdir()
    w = World(root=root, token="rtcrash", spec=merge(BASE_SPEC, {
        "harness": {"repo": "./harness", "ref": "main", "init_from": str(FAKE_HARNESS)},
        "rounds": 0, "train": {"cases": TRAIN[:1]}, "heldout": None, "cache": {"enabled": False},
    }))
    w.spec["optimizer"] = {"type": "rt_patch", "ops": str(w.ops_path)}
    w.ops_path.write_text("[]")
    w.home.mkdir()
    w.spec_path.write_text(yaml.safe_dump(w.spec, sort_keys=False))
    shim = tmp_path / "bin"
    shim.mkdir()
    (shim / "git").write_text(SHIM.format(git=git))
    (shim / "git").chmod(0o755)

    with run_env(w):
        env = {**os.environ, "PATH": f"{shim}{os.pathsep}{os.environ['PATH']}",
               "RT_KILL_AT": step}
    proc = subprocess.run([str(Path(sys.executable).with_name("hevo")), "run",
                           str(w.spec_path)], env=env, capture_output=True, text=True,
                          timeout=300, start_new_session=True)
    assert proc.returncode == -signal.SIGKILL, (
        f"hevo was not killed at `git {step}` (exit {proc.returncode}); the test placed no "
        f"kill:\n{proc.stderr[-2000:]}")

    run_campaign(w)  # the next run, without the shim
    assert w.error is None, f"the run after the kill fails: {w.error}"
    from hevo.core.harness import git as hgit

    files = set(hgit(w.harness, "ls-tree", "-r", "--name-only", "main").splitlines())
    assert {"harness.yaml", "prompt.md", "tools.py", "tests/test_tools.py"} <= files
    assert not [p.name for p in root.iterdir() if p.name.startswith(".harness")], \
        "the killed run's scratch folder is still there after the next run"

"""Shared fixtures: a hermetic plugin environment and a campaign on hevo.testing's fakes."""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
import yaml
from hevo.core.harness import git, init_harness
from hevo.core.plugins import reset_registry

FAKE_HARNESS = Path(str(files("hevo.testing") / "fake_harness"))

#: a small campaign on the fakes: B = 4 train cases, 2 held-out, deterministic agent (noise 0).
#: With noise 0 the scores are known: grasp_offset 0.02 (baseline) lifts nothing, 0.01 and 0.0
#: lift the two `lift` cases and never `lift_high` (15 cm is above the agent's 10 cm lift).
BASE_SPEC: dict[str, Any] = {
    "name": "fake-demo",
    "seed": 1,
    "harness": {"repo": "./harness", "ref": "main"},
    "simulator": {"type": "fake"},
    "interface": {"type": "fake"},
    "agent": {"type": "fake_agent", "noise": 0.0},
    "optimizer": {"type": "fake_opt"},
    "selector": {"type": "champion_challenger"},
    "executor": {"type": "local", "workers": 2},
    "train": {"tasks": ["lift", "lift_high"], "seeds": {"count": 2}},
    "heldout": {"tasks": ["lift"], "seeds": {"start": 100, "count": 2}},
    "rounds": 2,
    "nodes": 1,
    "rollout": {"time_limit_s": 60},
    # off here so rollout counts are plain B per evaluation; tests of each feature turn it on
    "gate": {"run_tests": False},
    "early_stop": False,
    "heldout_baseline": False,
    "cache": {"enabled": False},
    "protected_paths": ["tests"],
    "results_dir": "./run",
}


@pytest.fixture(autouse=True)
def hevo_env(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Register the fakes (worker processes inherit the variable) and nothing installed."""
    monkeypatch.setenv("HEVO_PLUGINS", "hevo.testing.plugin")
    monkeypatch.setenv("HEVO_DISABLE_PLUGIN_AUTOLOAD", "1")
    monkeypatch.delenv("HEVO_DISABLE_PLUGINS", raising=False)
    reset_registry()
    yield
    reset_registry()


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep-merge ``over`` into a copy of ``base``; a value of None removes the key."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if v is None:
            out.pop(k, None)
        elif isinstance(v, dict) and isinstance(out.get(k), dict) and "type" not in v:
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


@dataclass
class FakeCampaign:
    root: Path
    spec_path: Path
    harness: Path
    run_dir: Path
    raw: dict[str, Any]

    def load(self) -> Any:
        from hevo.core.spec import load_spec

        return load_spec(self.spec_path)

    def run(self, **kw: Any) -> Any:
        from hevo.core.campaign import Campaign

        return Campaign(self.load(), **kw).run()

    def journal(self) -> list[dict[str, Any]]:
        path = self.run_dir / "journal.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() \
            else []

    def events(self, name: str) -> list[dict[str, Any]]:
        return [r for r in self.journal() if r["event"] == name]

    def rewrite(self, **overrides: Any) -> None:
        self.raw = merge(self.raw, overrides)
        self.spec_path.write_text(yaml.safe_dump(self.raw, sort_keys=False))

    def git(self, *args: str) -> str:
        return git(self.harness, *args)


@pytest.fixture
def fake_campaign(tmp_path: Path) -> Callable[..., FakeCampaign]:
    """``fake_campaign(root=None, **overrides)``: ``root/harness``, a git repository made from
    the fake harness, and ``root/spec.yaml`` (BASE_SPEC deep-merged with ``overrides``; a value
    of None removes a key, a plugin section with a ``type`` replaces the section)."""

    def make(root: Path | None = None, **overrides: Any) -> FakeCampaign:
        root = root or tmp_path
        root.mkdir(parents=True, exist_ok=True)
        raw = merge(BASE_SPEC, overrides)
        default = root / "harness"  # made whatever the spec says, so a spec can point elsewhere
        if not default.exists():
            init_harness(default, str(FAKE_HARNESS))
        harness = (root / raw.get("harness", {}).get("repo", "harness")).resolve()
        spec_path = root / "spec.yaml"
        spec_path.write_text(yaml.safe_dump(raw, sort_keys=False))
        return FakeCampaign(root=root, spec_path=spec_path, harness=harness,
                            run_dir=(root / raw["results_dir"]).resolve(), raw=raw)

    return make


@pytest.fixture
def harness_repo(tmp_path: Path) -> Path:
    """A git repository holding the fake harness, one commit on ``main``."""
    dest = tmp_path / "harness"
    init_harness(dest, str(FAKE_HARNESS))
    return dest


@pytest.fixture
def hevo_cli() -> Callable[..., subprocess.CompletedProcess[str]]:
    """Run the installed ``hevo`` console script (the real entry point) in a subprocess."""
    exe = Path(sys.executable).with_name("hevo")
    cmd = str(exe) if exe.exists() else (shutil.which("hevo") or "hevo")

    def run(*args: str | Path, cwd: Path | None = None, timeout: float = 120,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        full = {**os.environ, "COLUMNS": "200", "NO_COLOR": "1", **(env or {})}
        return subprocess.run([cmd, *map(str, args)], capture_output=True, text=True, cwd=cwd,
                              timeout=timeout, env=full)

    return run

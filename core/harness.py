"""The harness repository: its manifest, loading its tools, and the git plumbing hevo uses.

hevo never touches the user's checkout, HEAD or index: it reads commits, writes its own refs
(``refs/heads/hevo/<campaign>``, ``refs/hevo/<campaign>/...``) and works in its own worktrees.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .errors import HarnessError

MANIFEST = "harness.yaml"

GIT_ENV = {
    "GIT_AUTHOR_NAME": "hevo",
    "GIT_AUTHOR_EMAIL": "hevo@localhost",
    "GIT_COMMITTER_NAME": "hevo",
    "GIT_COMMITTER_EMAIL": "hevo@localhost",
    "GIT_TERMINAL_PROMPT": "0",
}


class HarnessLimits(BaseModel):
    model_config = ConfigDict(extra="forbid")
    max_turns: int = Field(80, ge=1, le=10000, description="Tool calls before the harness ends "
                           "the episode (capped by the spec's rollout.max_turns).")


class HarnessManifest(BaseModel):
    """``harness.yaml``: what the rollout runner needs to load a harness."""

    model_config = ConfigDict(extra="forbid")
    schema_version: int = Field(1, ge=1, le=1, description="Manifest schema version.")
    name: str = Field(min_length=1, description="Harness name.")
    description: str = ""
    prompt: str = Field("prompt.md", description="Operating guide for model agents (Markdown).")
    tools: str = Field("tools.py", description="Module defining build_tools(controls, params).")
    tests: str | None = Field("tests", description="Folder of the harness's own pytest tests.")
    limits: HarnessLimits = HarnessLimits()
    params: dict[str, Any] = Field(default_factory=dict,
                                   description="Tool parameters, read by the tools module.")
    guide: dict[str, Any] = Field(default_factory=dict,
                                  description="Machine-readable operating guide (scripted agent).")


def load_manifest(root: Path) -> HarnessManifest:
    """Read and validate ``root/harness.yaml``; the files it names must exist."""
    path = root / MANIFEST
    if not path.is_file():
        raise HarnessError(f"{path}: no {MANIFEST}; a harness needs a manifest (see docs/harness.md)")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise HarnessError(f"{path}: not valid YAML: {e}") from e
    try:
        m = HarnessManifest.model_validate(raw)
    except ValidationError as e:
        lines = [f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors()]
        raise HarnessError(f"{path}: invalid manifest: " + "; ".join(lines)) from e
    for field in ("prompt", "tools"):
        if not (root / getattr(m, field)).is_file():
            raise HarnessError(f"{path}: {field} names {getattr(m, field)!r}, which does not exist")
    if m.tests and not (root / m.tests).is_dir():
        raise HarnessError(f"{path}: tests names folder {m.tests!r}, which does not exist")
    return m


class LoadedHarness:
    """A harness at one commit, loaded in the rollout process."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.manifest = load_manifest(root)
        self.prompt = (root / self.manifest.prompt).read_text()
        src = (root / self.manifest.tools).read_bytes()
        digest = hashlib.sha1(src + str(root).encode()).hexdigest()[:16]
        modname = f"hevo_harness_{digest}"
        mod = sys.modules.get(modname)
        if mod is None:
            spec = importlib.util.spec_from_file_location(modname, root / self.manifest.tools)
            if spec is None or spec.loader is None:
                raise HarnessError(f"cannot import {root / self.manifest.tools}")
            mod = importlib.util.module_from_spec(spec)
            sys.modules[modname] = mod
            try:
                spec.loader.exec_module(mod)
            except Exception:
                del sys.modules[modname]
                raise
        if not callable(getattr(mod, "build_tools", None)):
            raise HarnessError(f"{self.manifest.tools} defines no build_tools(controls, params)")
        self.module = mod

    def build_tools(self, controls: Any) -> Any:
        from .tools import Toolbox

        box = self.module.build_tools(controls, dict(self.manifest.params))
        if not isinstance(box, Toolbox):
            raise HarnessError(f"build_tools returned {type(box).__name__}, expected a Toolbox")
        return box


# --------------------------------------------------------------------------- git


def git(repo: Path, *args: str, check: bool = True, input: str | None = None,
        env: dict[str, str] | None = None) -> str:
    full_env = {**os.environ, **GIT_ENV, **(env or {})}
    proc = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True,
                          input=input, env=full_env)
    if check and proc.returncode != 0:
        raise HarnessError(f"git {' '.join(args)} failed in {repo}: {proc.stderr.strip()}")
    return proc.stdout.strip()


class HarnessRepo:
    """Plumbing on the user's harness repository. Everything hevo writes is namespaced by the
    campaign name."""

    def __init__(self, path: Path, campaign: str) -> None:
        self.path = path
        self.campaign = campaign
        if not (path / ".git").exists() and git(path, "rev-parse", "--git-dir", check=False) == "":
            raise HarnessError(f"{path} is not a git repository (fix: run `hevo init {path}`)")

    # refs
    @property
    def branch(self) -> str:
        return f"refs/heads/hevo/{self.campaign}"

    def ref(self, *parts: str) -> str:
        return "/".join(["refs/hevo", self.campaign, *parts])

    def resolve(self, rev: str) -> str:
        out = git(self.path, "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}", check=False)
        if not out:
            raise HarnessError(f"{self.path}: no commit {rev!r}")
        return out

    def try_resolve(self, rev: str) -> str | None:
        return git(self.path, "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}",
                   check=False) or None

    def set_ref(self, ref: str, sha: str) -> None:
        git(self.path, "update-ref", ref, sha)

    def list_refs(self, prefix: str) -> dict[str, str]:
        out = git(self.path, "for-each-ref", "--format=%(refname) %(objectname)", prefix)
        return dict(line.split(" ", 1) for line in out.splitlines() if line)

    # commits
    def parents(self, sha: str) -> list[str]:
        return git(self.path, "rev-list", "--parents", "-n", "1", sha).split()[1:]

    def count_between(self, base: str, tip: str) -> int:
        return int(git(self.path, "rev-list", "--count", f"{base}..{tip}"))

    def is_ancestor(self, a: str, b: str) -> bool:
        return subprocess.run(["git", "-C", str(self.path), "merge-base", "--is-ancestor", a, b],
                              capture_output=True).returncode == 0

    def changed_paths(self, a: str, b: str) -> list[str]:
        out = git(self.path, "diff", "--name-only", "--no-renames", a, b)
        return [p for p in out.splitlines() if p]

    def message(self, sha: str) -> str:
        return git(self.path, "log", "-1", "--format=%B", sha)

    def subject(self, sha: str) -> str:
        return git(self.path, "log", "-1", "--format=%s", sha)

    def tree(self, sha: str) -> str:
        return git(self.path, "rev-parse", f"{sha}^{{tree}}")

    def diff(self, a: str, b: str) -> str:
        return git(self.path, "diff", a, b)

    # worktrees
    def add_worktree(self, where: Path, sha: str) -> Path:
        if where.exists():
            self.remove_worktree(where)
        where.parent.mkdir(parents=True, exist_ok=True)
        git(self.path, "worktree", "add", "--detach", "--force", str(where), sha)
        return where

    def remove_worktree(self, where: Path) -> None:
        git(self.path, "worktree", "remove", "--force", str(where), check=False)
        if where.exists():
            shutil.rmtree(where, ignore_errors=True)
        git(self.path, "worktree", "prune", check=False)

    def head_of(self, worktree: Path) -> str:
        return git(worktree, "rev-parse", "HEAD")

    def is_dirty(self, worktree: Path) -> bool:
        return bool(git(worktree, "status", "--porcelain"))


def init_harness(dest: Path, template: str = "baseline") -> str:
    """Copy a shipped harness to ``dest`` and make it a git repository with one commit.

    ``template`` names a shipped harness (``baseline``) or is the path of a harness folder.
    Returns the commit. Refuses a non-empty ``dest``.
    """
    from importlib.resources import files

    src = Path(str(files("hevo.harnesses"))) / template
    if (Path(template) / MANIFEST).is_file():  # a harness folder of the user's
        src = Path(template)
    if not (src / MANIFEST).is_file():
        available = sorted(p.name for p in Path(str(files("hevo.harnesses"))).iterdir()
                           if (p / MANIFEST).is_file())
        raise HarnessError(f"no shipped harness {template!r}; available: {', '.join(available)}")
    if dest.exists() and any(dest.iterdir()):
        raise HarnessError(f"{dest} exists and is not empty; choose a new folder")
    shutil.copytree(src, dest, dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache"))
    git(dest, "init", "-q", "-b", "main")
    git(dest, "add", "-A")
    git(dest, "commit", "-q", "-m", f"baseline harness ({template}) from hevo")
    return git(dest, "rev-parse", "HEAD")

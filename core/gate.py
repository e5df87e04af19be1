"""The gate: what a challenger must satisfy before it is evaluated.

Exactly one non-empty commit on top of the champion, no protected path touched, a valid
manifest whose tools load, and the harness's own tests passing in the challenger's worktree.
"""

from __future__ import annotations

import fnmatch
import os
import subprocess
import sys
import time
from pathlib import Path

from .errors import HarnessError
from .harness import MANIFEST, HarnessRepo, load_manifest
from .models import GateCheck, GateResult

#: always protected, whatever the spec says: hevo's own files inside a harness repository
ALWAYS_PROTECTED = (".hevo/**",)


def is_protected(path: str, patterns: tuple[str, ...]) -> str | None:
    """The pattern ``path`` matches, if any. A pattern matches the path itself, or everything
    under it when it names a folder (``tests`` protects ``tests/x.py``). Patterns of the form
    ``file.yaml:key.path`` protect one key of a YAML file (checked by :func:`check`)."""
    for pat in (*ALWAYS_PROTECTED, *patterns):
        p = pat.rstrip("/")
        if fnmatch.fnmatchcase(path, p) or path.startswith(p + "/") \
                or fnmatch.fnmatchcase(path, p + "/**"):
            return pat
    return None


def check(repo: HarnessRepo, champion: str, worktree: Path, protected: tuple[str, ...],
          run_tests: bool = True, test_timeout_s: float = 300) -> GateResult:
    """Check the commit at HEAD of ``worktree`` against ``champion``."""
    t0 = time.monotonic()
    failures: list[GateCheck] = []
    reasons: list[str] = []

    def done(changed: tuple[str, ...] = (), out: str = "") -> GateResult:
        return GateResult(passed=not failures, failures=tuple(failures), reasons=tuple(reasons),
                          changed_paths=changed, tests_output=out[-6000:],
                          wall_s=round(time.monotonic() - t0, 3))

    if repo.is_dirty(worktree):
        # uncommitted edits are not part of the challenger; say so, it is a common slip
        reasons.append("the worktree has uncommitted changes; they are ignored (commit them)")
    head = repo.head_of(worktree)
    if head == champion:
        failures.append("no_commit")
        reasons.append("no commit on top of the champion: make exactly one commit")
        return done()
    parents = repo.parents(head)
    if not repo.is_ancestor(champion, head):
        failures.append("not_one_commit")
        reasons.append(f"HEAD {head[:12]} does not descend from the champion {champion[:12]}: "
                       "commit on top of the champion")
        return done()
    n = repo.count_between(champion, head)
    if n != 1 or parents != [champion]:
        failures.append("not_one_commit")
        reasons.append(f"{n} commits on top of the champion (parents {','.join(p[:12] for p in parents)}); "
                       "squash them into exactly one commit whose parent is the champion")
        return done()
    changed = tuple(repo.changed_paths(champion, head))
    if not changed:
        failures.append("empty_commit")
        reasons.append("the commit changes nothing")
        return done()
    path_pats = tuple(p for p in protected if ":" not in p)
    key_pats = tuple(p for p in protected if ":" in p)
    hits = [(p, pat) for p in changed if (pat := is_protected(p, path_pats))]
    hits += _protected_keys(repo, champion, head, changed, key_pats)
    if hits:
        failures.append("protected_path")
        reasons.append("touches protected path(s): " + ", ".join(f"{p} (protected by {pat!r})"
                                                                  for p, pat in hits))
    # manifest and tools must load from a clean tree at that commit
    try:
        manifest = load_manifest(worktree)
    except HarnessError as e:
        failures.append("invalid_manifest")
        reasons.append(str(e))
        return done(changed)
    load = _load_tools(worktree)
    if load:
        failures.append("invalid_manifest")
        reasons.append(f"{MANIFEST}: the tools module does not load: {load}")
        return done(changed)
    out = ""
    if run_tests and manifest.tests:
        ok, out, timed_out = _run_tests(worktree, manifest.tests, test_timeout_s)
        if timed_out:
            failures.append("tests_timeout")
            reasons.append(f"the harness's tests did not finish within {test_timeout_s:g} s")
        elif not ok:
            failures.append("tests_failed")
            tail = "\n".join(out.strip().splitlines()[-15:])
            reasons.append(f"the harness's tests failed:\n{tail}")
    return done(changed, out)


def _protected_keys(repo: HarnessRepo, champion: str, head: str, changed: tuple[str, ...],
                    patterns: tuple[str, ...]) -> list[tuple[str, str]]:
    """``file.yaml:a.b`` protects one key of a YAML file (``harness.yaml:guide.pick``)."""
    import yaml

    from .harness import git

    out = []
    for pat in patterns:
        fname, _, keypath = pat.partition(":")
        if fname not in changed:
            continue

        def value(rev: str, fname: str = fname, keypath: str = keypath) -> object:
            text = git(repo.path, "show", f"{rev}:{fname}", check=False)
            try:
                cur: object = yaml.safe_load(text) if text else None
            except yaml.YAMLError:
                return "(unparseable)"
            for k in keypath.split(".") if keypath else []:
                cur = cur.get(k) if isinstance(cur, dict) else None
            return cur

        if value(champion) != value(head):
            out.append((f"{fname} key {keypath}", pat))
    return out


_LOAD_SNIPPET = """
import sys
from pathlib import Path
from hevo.core.harness import LoadedHarness
h = LoadedHarness(Path(sys.argv[1]))
"""


def _load_tools(worktree: Path) -> str | None:
    proc = subprocess.run([sys.executable, "-c", _LOAD_SNIPPET, str(worktree)],
                          capture_output=True, text=True, timeout=120, cwd=worktree)
    if proc.returncode == 0:
        return None
    lines = proc.stderr.strip().splitlines()
    return lines[-1] if lines else f"exit code {proc.returncode}"


def _run_tests(worktree: Path, tests: str, timeout: float) -> tuple[bool, str, bool]:
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    env.pop("PYTEST_ADDOPTS", None)
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
           "--rootdir", str(worktree), tests]
    proc = subprocess.Popen(cmd, cwd=worktree, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_tree(proc.pid)
        out, _ = proc.communicate()
        return False, out or "", True
    # pytest exit 5 = no tests collected: a harness that declares tests must have some
    return proc.returncode == 0, out, False


def kill_tree(pid: int) -> None:
    """Kill a process group started with ``start_new_session=True``."""
    import signal

    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass

"""The gate: what a challenger commit must satisfy before it is evaluated.

The gate judges the commit, never a worktree: exactly one non-empty commit on top of the
champion, no protected path or key touched, a tree hevo will export (no links, submodules,
``.git`` or ``..`` names, bounded sizes), a valid manifest whose paths stay inside the tree and
keep the champion's tests where they were, no new file that changes how pytest collects, and
then, in the sandbox, on the exported tree only: the tools load and build
(``python -m hevo.core.harness_host --check``) and the harness's own tests pass. The commit's
code never runs in hevo's process, nor in the tests' process: pytest runs on a view of the tree
without its code (:data:`CODE_SUFFIXES` outside the tests folder), and the tests reach the tools
through :mod:`hevo.testing.harness`, served by a harness host sandboxed apart on the whole tree.
Code that shares a process with the assertions judging it can rewrite them (patch pytest's
``runtest``, print a summary and exit 0); across the process boundary it can only answer calls.
"""

from __future__ import annotations

import contextlib
import fnmatch
import importlib.machinery
import json
import os
import re
import shutil
import socket
import tempfile
import time
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

from .errors import HarnessError
from .harness import (
    MANIFEST,
    ExportedTree,
    HarnessRepo,
    TreeLimits,
    TreeRejected,
    export_tree,
    load_manifest,
    safe_relpath,
    safe_yaml,
)
from .models import GateCheck, GateResult

if TYPE_CHECKING:
    from .sandbox import SandboxPolicy
    from .spec import GateSection

#: always protected, whatever the spec says: hevo's own files inside a harness repository
ALWAYS_PROTECTED = (".hevo/**",)

#: why a path of the champion's tests folder is protected when the spec lists nothing for it
TESTS_PROTECTED = ("the champion's tests folder: the tests that judge a commit are not the "
                   "commit's to change; the spec's gate.tests_editable: true lets it")


def protected_for(repo: HarnessRepo, champion: str, protected: Sequence[str],
                  gate_cfg: GateSection) -> tuple[str, ...]:
    """What an optimizer must leave alone on top of ``champion``: the spec's ``protected_paths``
    and, unless ``gate.tests_editable``, the champion's tests folder (the gate rejects a change
    to either; the optimizer gets this list in its request so it need not find out)."""
    out = tuple(protected)
    if not gate_cfg.tests_editable:
        tests = _champion_tests(repo, champion, TreeLimits.of(gate_cfg).max_file_kb * 1024)
        if tests and not any(is_protected(tests + "/x", (p,)) for p in out):
            out += (tests,)
    return out


#: files Python can import or run (modules, compiled and extension modules, archives a path
#: entry can import from, path hooks): outside the tests folder, the tests' process never sees
#: them (they are the harness's code; the tests reach it through hevo.testing.harness)
CODE_SUFFIXES = tuple(sorted({*(x.lower() for x in importlib.machinery.all_suffixes()),
                              ".py", ".pyw", ".pyc", ".pyo", ".pyd", ".so", ".pyz", ".zip",
                              ".egg", ".whl", ".pth"}))
#: the environment variable that hands the tests' process the harness host's channel
HARNESS_FD_ENV = "HEVO_HARNESS_FD"

#: files that change how pytest finds and runs tests, at the root or in any folder above the
#: tests folder; a challenger may add, change or delete them only where ``gate.allow_root_files``
#: lists them
PYTEST_FILES = ("conftest.py", "pytest.ini", ".pytest.ini", "pytest.toml", ".pytest.toml",
                "tox.ini", "setup.cfg", "pyproject.toml")

#: limit on the load check (import + build_tools: heavy imports such as robosuite take a while)

#: where the export is bound inside the sandbox
SANDBOX_ROOT = "/harness"


def _path_hit(path: str, pattern: str) -> bool:
    p = pattern.rstrip("/")
    return fnmatch.fnmatchcase(path, p) or path.startswith(p + "/") \
        or fnmatch.fnmatchcase(path, p + "/**")


def _keys_overlap(a: str, b: str) -> bool:
    return a == b or a.startswith(b + ".") or b.startswith(a + ".") or not a or not b


def is_protected(path: str, patterns: tuple[str, ...] | list[str], key: str | None = None
                 ) -> str | None:
    """The pattern that protects ``path``, if any: the one implementation of the rule, used by
    the gate and by every optimizer that checks a change before making it.

    A pattern matches the path itself, or everything under it when it names a folder
    (``tests`` protects ``tests/x.py``); globs are fnmatch's (``*`` crosses ``/``). A pattern
    ``file.yaml:a.b`` protects one key of a YAML file: it matches only when ``key`` (the dotted
    key a change edits in that file) is the protected key, inside it or above it; without a
    ``key`` it does not match (the gate compares the key's value instead, see
    :func:`protected_keys`). ``.hevo/**`` is always protected."""
    pat: str
    for pat in (*ALWAYS_PROTECTED, *patterns):
        file_pat, sep, key_pat = pat.partition(":")
        if not _path_hit(path, file_pat):
            continue
        if not sep:
            return pat
        if key is not None and _keys_overlap(key, key_pat):
            return pat
    return None


def _yaml_value(data: bytes | None, keypath: str, where: str) -> object:
    if data is None:
        return None
    try:
        cur: object = safe_yaml(data, where)
    except HarnessError:
        return "(unparseable)"
    for k in keypath.split(".") if keypath else []:
        cur = cur.get(k) if isinstance(cur, dict) else None
    return cur


def protected_keys(repo: HarnessRepo, champion: str, commit: str, changed: tuple[str, ...],
                   patterns: tuple[str, ...], max_bytes: int) -> list[tuple[str, str]]:
    """``file.yaml:a.b`` patterns whose key's value differs between the champion and the
    commit, as (what, pattern) pairs; a file over ``max_bytes`` counts as changed."""
    out = []
    for pat in patterns:
        file_pat, sep, keypath = pat.partition(":")
        if not sep:
            continue
        for path in changed:
            if not _path_hit(path, file_pat):
                continue
            old = _yaml_value(repo.blob(champion, path, max_bytes), keypath, path)
            new_blob = repo.blob(commit, path, max_bytes)
            new = _yaml_value(new_blob, keypath, path)
            if old != new or (new_blob is None and old is not None):
                out.append((f"{path} key {keypath}", pat))
    return out


@dataclass
class _Verdict:
    failures: list[GateCheck]
    reasons: list[str]

    def fail(self, kind: GateCheck, reason: str) -> None:
        if kind not in self.failures:
            self.failures.append(kind)
        self.reasons.append(reason)


def check(repo: HarnessRepo, champion: str, commit: str, protected: tuple[str, ...], *,
          gate_cfg: GateSection, sandbox: SandboxPolicy | Mapping[str, Any], exports_root: Path,
          uncommitted: Sequence[str] = ()) -> GateResult:
    """Judge ``commit`` (already in ``repo``, e.g. from :meth:`Workspace.head`) as a challenger
    to ``champion``.

    Called by the loop after each proposal attempt. Static checks first (commit shape,
    protected paths and keys, the exported tree, the manifest, pytest's collection files);
    only a commit that passes them all runs anything, in the sandbox (a ``SandboxPolicy``, or
    the spec's ``sandbox`` section as a dict), on its export under ``exports_root`` (bound
    read-only at /harness). ``uncommitted`` (:meth:`Workspace.uncommitted`) is only noted in
    the reasons: it is never judged. Raises only for hevo's own trouble (git, the sandbox
    unable to start); everything about the commit is a failed check with a reason."""
    t0 = time.monotonic()
    v = _Verdict([], [])
    policy = _policy(sandbox)

    def done(changed: tuple[str, ...] = (), out: str = "") -> GateResult:
        notes = [] if not uncommitted else [
            f"the workspace has {len(uncommitted)} uncommitted change(s) ("
            + ", ".join(u[3:] for u in uncommitted[:5]) + (", ..." if len(uncommitted) > 5
                                                            else "")
            + "); they are ignored: only the commit is judged (commit them)"]
        return GateResult(passed=not v.failures, failures=tuple(v.failures),
                          reasons=(*v.reasons, *notes), changed_paths=changed,
                          tests_output=out[-6000:], wall_s=round(time.monotonic() - t0, 3))

    # ---- the commit's shape
    if commit == champion:
        v.fail("no_commit", "no commit on top of the champion: make exactly one commit")
        return done()
    if not repo.has_commit(commit):
        v.fail("no_commit", f"{commit[:40]!r} is not a commit of the harness repository")
        return done()
    parents = repo.parents(commit)
    if parents != [champion]:
        if not repo.is_ancestor(champion, commit):
            v.fail("not_one_commit", f"the commit {commit[:12]} does not descend from the "
                   f"champion {champion[:12]}: commit on top of the champion")
        else:
            n = repo.count_between(champion, commit)
            v.fail("not_one_commit", f"{n} commits on top of the champion (parents "
                   f"{','.join(p[:12] for p in parents)}); squash them into exactly one commit "
                   "whose parent is the champion")
        return done()
    changed = tuple(repo.changed_paths(champion, commit))
    if not changed:
        v.fail("empty_commit", "the commit changes nothing")
        return done()
    limits = TreeLimits.of(gate_cfg)
    before = _champion_tests(repo, champion, limits.max_file_kb * 1024)

    # ---- protected paths and keys (the champion's tests folder among them, unless editable)
    hits = [(p, f"protected by {pat!r}") for p in changed
            if (pat := is_protected(p, protected))]
    hits += [(p, f"protected by {pat!r}") for p, pat in protected_keys(
        repo, champion, commit, changed, protected, limits.max_file_kb * 1024)]
    if before and not gate_cfg.tests_editable:
        hit = {p for p, _ in hits}
        hits += [(p, TESTS_PROTECTED) for p in changed
                 if p not in hit and _path_hit(p, before)]
    if hits:
        v.fail("protected_path", "touches protected path(s): " + ", ".join(
            f"{p} ({why})" for p, why in hits))

    # ---- the tree, exported from the object database
    try:
        export = export_tree(repo, commit, exports_root, limits)
    except TreeRejected as e:
        v.fail("unsafe_tree", str(e) + "; fix: commit plain files only, inside the harness")
        return done(changed)

    # ---- the manifest, read from the export
    try:
        manifest = load_manifest(export.path)
    except HarnessError as e:
        msg = str(e).replace(str(export.path / MANIFEST), f"{MANIFEST} at {commit[:12]}")
        v.fail("invalid_manifest", msg.replace(str(export.path), commit[:12]))
        return done(changed)
    if before is not None and manifest.tests != before:
        what = "drops" if manifest.tests is None else f"moves them to {manifest.tests!r}"
        v.fail("tests_moved", f"{MANIFEST}: the champion's tests are in {before!r} and this "
               f"commit {what}; the tests folder cannot be dropped, renamed or redirected")
    allowed = {str(PurePosixPath(p)) for p in gate_cfg.allow_root_files}
    dirs = _collection_dirs(manifest.tests or before)
    bad = [p for p in changed if PurePosixPath(p).name in PYTEST_FILES
           and str(PurePosixPath(p).parent) in dirs and p not in allowed]
    if bad:
        v.fail("root_file", "changes file(s) that decide how pytest collects the tests: "
               + ", ".join(bad) + "; fix: leave them alone (or list them in the spec's "
               "gate.allow_root_files)")
    if v.failures:
        return done(changed)

    # ---- in the sandbox, on the export
    res = _run(["-m", "hevo.core.harness_host", "--check", "{root}"], policy, export.path,
               float(gate_cfg.load_timeout_s))
    if res.timed_out:
        v.fail("tools_failed", "the tools module did not load and build within "
               f"{gate_cfg.load_timeout_s:g} s (gate.load_timeout_s)")
        return done(changed)
    report = _last_json(res.output)
    if res.returncode != 0 or report is None or report.get("ok") is not True:
        why = (report or {}).get("error") or _tail(res.output, 8) or \
            f"exit code {res.returncode}"
        v.fail("tools_failed", f"{MANIFEST}: the tools module does not load and build: {why}")
        return done(changed)
    if not gate_cfg.run_tests or not manifest.tests:
        return done(changed)
    res = _run_tests(policy, export, manifest.tests, float(gate_cfg.test_timeout_s), allowed)
    out = res.output
    if res.timed_out:
        v.fail("tests_timeout", f"the harness's tests did not finish within "
               f"{gate_cfg.test_timeout_s:g} s")
        return done(changed, out)
    counts = _pytest_counts(out)
    if res.returncode != 0 or counts.get("failed") or counts.get("error") \
            or counts.get("errors"):
        v.fail("tests_failed", f"the harness's tests failed:\n{_tail(out, 15)}")
    elif not counts.get("passed"):
        # all skipped, none collected, or the process ended before pytest's summary
        v.fail("tests_failed", "the harness's tests passed no test (" + (
            ", ".join(f"{n} {k}" for k, n in counts.items()) or "no summary") + "):\n"
            + _tail(out, 15))
    return done(changed, out)


def _policy(sandbox: SandboxPolicy | Mapping[str, Any]) -> SandboxPolicy:
    from . import sandbox as sb

    if isinstance(sandbox, sb.SandboxPolicy):
        return sandbox
    return sb.policy_from_spec(dict(sandbox), network="none")


def _champion_tests(repo: HarnessRepo, champion: str, max_bytes: int) -> str | None:
    data = repo.blob(champion, MANIFEST, max_bytes)
    if data is None:
        return None
    try:
        raw = safe_yaml(data, MANIFEST) or {}
    except HarnessError:
        return None
    tests = raw.get("tests", "tests") if isinstance(raw, dict) else None
    try:
        return safe_relpath(tests, "tests") if isinstance(tests, str) else None
    except ValueError:
        return None


def _collection_dirs(tests: str | None) -> set[str]:
    """The root and every folder between it and the tests folder (where pytest looks for its
    ini files and conftest.py), as paths relative to the root ('.' for the root)."""
    out = {"."}
    if tests:
        parts = PurePosixPath(tests).parts
        for i in range(1, len(parts)):
            out.add("/".join(parts[:i]))
    return out


_COUNT = re.compile(r"(\d+) (passed|failed|errors?|skipped|xfailed|xpassed|deselected|"
                    r"warnings?)\b")


def _pytest_counts(out: str) -> dict[str, int]:
    """The counts of pytest's last summary line (``1 failed, 3 passed in 0.1s``)."""
    for line in reversed(out.strip().splitlines()):
        if re.search(r"\b(passed|failed|errors?|skipped|no tests ran)\b", line) and \
                re.search(r" in \d+(\.\d+)?s", line):
            return {k: int(n) for n, k in _COUNT.findall(line)}
    return {}


def _last_json(out: str) -> dict[str, Any] | None:
    for line in reversed(out.strip().splitlines()):
        line = line.strip()
        if not line:
            continue
        try:
            obj = json.loads(line)
        except ValueError:
            return None
        return obj if isinstance(obj, dict) else None
    return None


def _tail(out: str, n: int) -> str:
    return "\n".join(out.strip().splitlines()[-n:])


@dataclass(frozen=True)
class _Result:
    returncode: int
    output: str
    timed_out: bool


def _on_tree(policy: SandboxPolicy, root: Path, env_extra: Mapping[str, str] | None = None
             ) -> SandboxPolicy:
    """``policy`` with ``root`` bound read-only at /harness, cwd the private /tmp, and an
    environment in which nothing of the tree or the caller's shapes what Python imports."""
    from . import sandbox

    env = {**sandbox.base_env(), **policy.env, "PYTHONSAFEPATH": "1",
           "PYTHONDONTWRITEBYTECODE": "1", **(env_extra or {})}
    for k in ("PYTEST_ADDOPTS", "PYTEST_PLUGINS", "PYTHONPATH", "PYTHONSTARTUP"):
        env.pop(k, None)
    return policy.model_copy(update={
        "ro_binds": (*policy.ro_binds, (str(root), SANDBOX_ROOT)), "cwd": "/tmp", "env": env})


def _python(args: list[str]) -> list[str]:
    import sys

    return [sys.executable, "-P", *(a.replace("{root}", SANDBOX_ROOT) for a in args)]


def _run(args: list[str], policy: SandboxPolicy, root: Path, timeout: float,
         pass_fds: Sequence[int] = (), env_extra: Mapping[str, str] | None = None) -> _Result:
    """Run ``python -P <args>`` in the sandbox on ``root`` (an export or a view of one), bound
    read-only at /harness (``{root}`` in ``args``; mode off rewrites it to the host path). cwd
    is the private /tmp and ``-P`` keeps it and the script's folder off ``sys.path``, so no
    file of the tree can shadow pytest or hevo."""
    from . import sandbox

    r = sandbox.run(_python(args), _on_tree(policy, root, env_extra), timeout,
                    pass_fds=pass_fds)
    return _Result(int(r.returncode), str(r.output), bool(r.timed_out))


def is_code(path: str, tests: str, allowed: Collection[str] = ()) -> bool:
    """Whether the tests' process must not see ``path``: a file Python can import or run
    (:data:`CODE_SUFFIXES`, any case) outside the tests folder, unless the spec's
    ``gate.allow_root_files`` lists it (its author let commits shape collection there)."""
    pp = PurePosixPath(path)
    if pp.is_relative_to(PurePosixPath(tests)) or str(pp) in allowed:
        return False
    name = pp.name.lower()
    return any(name.endswith(sfx) for sfx in CODE_SUFFIXES)


#: what stands in the tests' view for a Python module of the harness (other code: an empty file)
STUB = ('raise ImportError("hevo: the harness\'s tests never run its code in their own process; "\n'
        '                  "build and call its tools with hevo.testing.harness.harness_tools "\n'
        '                  "(docs/harness.md, \'Its tests\')")\n')


def tests_view(export: ExportedTree, tests: str, dest: Path,
               allowed: Collection[str] = ()) -> list[str]:
    """Write at ``dest`` the tree the harness's tests see: the export with its code
    (:func:`is_code`) replaced by :data:`STUB` (a ``.py`` module) or an empty file (a package's
    ``__init__.py``, anything else), so the manifest's paths and the packages still exist;
    returns the paths replaced, sorted."""
    hidden: list[str] = []
    src = export.path
    for dirpath, dirnames, filenames in os.walk(src):
        dirnames.sort()
        rel_dir = Path(dirpath).relative_to(src)
        (dest / rel_dir).mkdir(parents=True, exist_ok=True)
        for name in sorted(filenames):
            rel = (rel_dir / name).as_posix()
            if is_code(rel, tests, allowed):
                hidden.append(rel)
                # a package's __init__.py stays importable (empty), so that pytest can still
                # name a test module inside the tree; every other module raises
                py = name.lower().endswith(".py") and name != "__init__.py"
                (dest / rel).write_text(STUB if py else "")
                continue
            a, b = Path(dirpath) / name, dest / rel_dir / name
            try:
                os.link(a, b)
            except OSError:
                shutil.copyfile(a, b)
    return sorted(hidden)


def _run_tests(policy: SandboxPolicy, export: ExportedTree, tests: str, timeout: float,
               allowed: Collection[str] = ()) -> _Result:
    """pytest on the tests' view of the export, with a harness host on the whole export
    (sandboxed apart, its output kept out of pytest's) on the other end of a socketpair that
    :mod:`hevo.testing.harness` finds through :data:`HARNESS_FD_ENV`."""
    from . import sandbox

    view = Path(tempfile.mkdtemp(prefix="hevo-tests-view-"))
    view.chmod(0o755)  # the sandbox's own uid reads it, as it reads the export
    mine, theirs = socket.socketpair()
    try:
        tests_view(export, tests, view, allowed)
        host_policy = _on_tree(policy, export.path).model_copy(
            update={"wall_s": timeout + 30.0})
        with sandbox.Sandboxed(
                _python(["-m", "hevo.core.harness_host", "--serve-tests",
                         str(theirs.fileno()), SANDBOX_ROOT]),
                host_policy, pass_fds=[theirs.fileno()]):
            theirs.close()
            res = _run(["-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "--rootdir",
                        "{root}", "--confcutdir", "{root}", "{root}/" + tests], policy, view,
                       timeout, pass_fds=[mine.fileno()],
                       env_extra={HARNESS_FD_ENV: str(mine.fileno())})
        return res
    finally:
        for s in (mine, theirs):
            with contextlib.suppress(OSError):
                s.close()
        shutil.rmtree(view, ignore_errors=True)


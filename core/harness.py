"""The harness repository: its manifest, the one git wrapper hevo uses, commit trees exported
from the object database, the optimizer's workspace, and creating a harness repository.

hevo never touches the user's checkout, HEAD or index: it reads commits, writes its own refs
(``refs/heads/hevo/<campaign>``, ``refs/hevo/<campaign>/...``), exports commit trees from the
object database (never a checkout) and gives the optimizer a clone of its own (a
:class:`Workspace`), whose result it imports as objects only.

Every git command hevo runs goes through :func:`git_run` (or :func:`git`): hooks, fsmonitor,
pager, external diff and textconv, system and global config, attributes files, replace refs,
grafts and every transport but local files are switched off, so nothing in a repository's
configuration runs a program in hevo's process.
"""

from __future__ import annotations

import errno
import hashlib
import importlib.util
import os
import re
import secrets
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, Any, Protocol

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .errors import HarnessError

MANIFEST = "harness.yaml"

#: the identity of the commits hevo itself makes (a later ``-c user.name=...`` overrides it);
#: kept for callers that still build their own environment
GIT_ENV = {
    "GIT_AUTHOR_NAME": "hevo",
    "GIT_AUTHOR_EMAIL": "hevo@localhost",
    "GIT_COMMITTER_NAME": "hevo",
    "GIT_COMMITTER_EMAIL": "hevo@localhost",
    "GIT_TERMINAL_PROMPT": "0",
}


# --------------------------------------------------------------------------- the manifest


class HarnessLimits(BaseModel):
    model_config = ConfigDict(extra="forbid")
    max_turns: int = Field(80, ge=1, le=10000, description="Tool calls before the harness ends "
                           "the episode (capped by the spec's rollout.max_turns).")


def safe_relpath(value: str, what: str) -> str:
    """``value`` as a normalised relative path inside the harness (``./a//b/`` -> ``a/b``);
    raises ValueError for an absolute path, a ``..`` component, a backslash, a NUL or
    nothing at all."""
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{what} must name a path inside the harness, not {value!r}")
    if "\x00" in value or "\\" in value:
        raise ValueError(f"{what} {value!r}: NUL and backslash are not allowed in a path")
    p = PurePosixPath(value)
    if p.is_absolute():
        raise ValueError(f"{what} {value!r} is absolute; it must be relative to the harness root")
    if ".." in p.parts:
        raise ValueError(f"{what} {value!r} has a '..' component; it must stay inside the "
                         "harness")
    if str(p) in ("", "."):
        raise ValueError(f"{what} {value!r} names the harness root itself")
    return str(p)


class HarnessManifest(BaseModel):
    """``harness.yaml``: what the rollout runner needs to load a harness."""

    model_config = ConfigDict(extra="forbid")
    schema_version: int = Field(1, ge=1, le=1, description="Manifest schema version.")
    name: str = Field(min_length=1, description="Harness name.")
    description: str = ""
    prompt: str = Field("prompt.md", description="Operating guide for model agents (Markdown); "
                        "a relative path inside the harness.")
    tools: str = Field("tools.py", description="Module defining build_tools(controls, params); "
                       "a relative path inside the harness.")
    tests: str | None = Field("tests", description="Folder of the harness's own pytest tests; "
                              "a relative path inside the harness.")
    limits: HarnessLimits = HarnessLimits()
    params: dict[str, Any] = Field(default_factory=dict,
                                   description="Tool parameters, read by the tools module.")
    guide: dict[str, Any] = Field(default_factory=dict,
                                  description="Machine-readable operating guide (scripted agent).")

    @field_validator("prompt", "tools")
    @classmethod
    def _inside(cls, v: str) -> str:
        return safe_relpath(v, "the path")

    @field_validator("tests")
    @classmethod
    def _tests_inside(cls, v: str | None) -> str | None:
        return None if v is None else safe_relpath(v, "the tests folder")


def safe_yaml(text: str | bytes, where: str) -> Any:
    """``yaml.safe_load`` without aliases: an alias-expanded document can be exponentially
    larger than its text, and harness files are read in hevo's own process."""
    try:
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            if isinstance(event, yaml.AliasEvent):
                raise HarnessError(f"{where}: YAML aliases (*name) are not allowed in harness "
                                   "files; write the value out")
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise HarnessError(f"{where}: not valid YAML: {e}") from e


def parse_manifest(text: str | bytes, where: str) -> HarnessManifest:
    """Validate a manifest's text (no file access)."""
    raw = safe_yaml(text, where) or {}
    if not isinstance(raw, dict):
        raise HarnessError(f"{where}: invalid manifest: a mapping of fields is expected")
    try:
        return HarnessManifest.model_validate(raw)
    except ValidationError as e:
        lines = [f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors()]
        raise HarnessError(f"{where}: invalid manifest: " + "; ".join(lines)) from e


def load_manifest(root: Path) -> HarnessManifest:
    """Read and validate ``root/harness.yaml``; the files it names must exist inside ``root``
    (they are relative paths without ``..``, and a path that leaves ``root`` through a link is
    refused)."""
    path = root / MANIFEST
    if not path.is_file():
        raise HarnessError(f"{path}: no {MANIFEST}; a harness needs a manifest (see docs/harness.md)")
    m = parse_manifest(path.read_bytes(), str(path))
    top = root.resolve()
    for field, kind in (("prompt", "file"), ("tools", "file"), ("tests", "folder")):
        rel = getattr(m, field)
        if rel is None:
            continue
        target = root / rel
        ok = target.is_file() if kind == "file" else target.is_dir()
        if not ok:
            noun = "folder " if kind == "folder" else ""
            raise HarnessError(f"{path}: {field} names {noun}{rel!r}, which does not exist")
        if not target.resolve().is_relative_to(top):
            raise HarnessError(f"{path}: {field} {rel!r} leaves the harness through a link")
    return m


class LoadedHarness:
    """A harness at one commit, loaded in the current process (trusted code only: rollouts
    load harness code in the sandboxed harness host, never here)."""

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

#: configuration of every hevo git command; given on the command line, it wins over anything a
#: repository's own config (or an include of it) says
SAFE_CONFIG: tuple[str, ...] = (
    "core.hooksPath=/dev/null",        # no hook runs (reference-transaction, post-checkout ...)
    "core.fsmonitor=false",            # no fsmonitor command
    "core.attributesFile=/dev/null",
    "core.pager=cat",
    "core.quotePath=false",
    "core.commitGraph=false",          # parents come from the commit objects themselves
    "core.multiPackIndex=false",
    "core.protectHFS=true",
    "core.protectNTFS=true",
    "pack.useBitmaps=false",
    "protocol.allow=never",            # no transport at all, unless a call asks for local files
    "protocol.version=2",
    "gc.auto=0",
    "maintenance.auto=false",
    "commit.gpgSign=false",            # gpg.program would be a command from the config
    "tag.gpgSign=false",
    "log.showSignature=false",
    "submodule.recurse=false",
    "fetch.recurseSubmodules=false",
    "diff.noprefix=false",
    "color.ui=false",
    "advice.detachedHead=false",
    "init.defaultBranch=main",
    "user.name=hevo",
    "user.email=hevo@localhost",
)

#: environment of every hevo git command (every other GIT_* variable is removed)
SAFE_ENV = {
    "GIT_CONFIG_NOSYSTEM": "1",
    "GIT_CONFIG_GLOBAL": "/dev/null",
    "GIT_ATTR_NOSYSTEM": "1",
    "GIT_TERMINAL_PROMPT": "0",
    "GIT_NO_REPLACE_OBJECTS": "1",
    "GIT_GRAFT_FILE": "/dev/null",
    "GIT_OPTIONAL_LOCKS": "0",
    "GIT_PAGER": "cat",
    "GIT_EDITOR": "true",
    "GIT_SEQUENCE_EDITOR": "true",
    "GIT_ASKPASS": "true",
    "GIT_LITERAL_PATHSPECS": "1",
    "LC_ALL": "C",
    "LANGUAGE": "C",
}

_DROPPED_ENV = ("SSH_ASKPASS", "PAGER", "EDITOR", "VISUAL", "LESS", "LV")


def git_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("GIT_") and k not in _DROPPED_ENV}
    env.update(SAFE_ENV)
    env.update(extra or {})
    return env


def git_argv(repo: Path, *args: str, file_protocol: bool = False) -> list[str]:
    """The full argv of a safe git command in ``repo``. ``file_protocol`` allows fetching from
    and cloning local paths (needed only for those)."""
    cfg = [*SAFE_CONFIG, *(("protocol.file.allow=always",) if file_protocol else ())]
    flags = [x for c in cfg for x in ("-c", c)]
    where = _workspace_of(Path(repo))
    if where is not None:  # a workspace's config and links are the optimizer's: reset them
        sanitize_workspace(where)
        # a sandbox run as root hands the workspace to a uid of its own while it runs
        flags += ["-c", f"safe.directory={where}"]
        loc = ["--git-dir", str(where / ".git"), "--work-tree", str(where), "-C", str(repo)]
    else:
        loc = ["-C", str(repo)]
    return ["git", "--no-pager", "--no-replace-objects", *flags, *loc, *args]


def _ceiling(repo: Path) -> dict[str, str]:
    # never discover a repository above the one named (a workspace whose .git is gone must not
    # turn a reset into one of the enclosing checkout)
    return {"GIT_CEILING_DIRECTORIES": str(Path(os.path.abspath(repo)).parent)}


def git_run(repo: Path, *args: str, check: bool = True, input: bytes | None = None,
            env: dict[str, str] | None = None, file_protocol: bool = False,
            timeout: float | None = None) -> subprocess.CompletedProcess[bytes]:
    """Run one git command in ``repo`` safely; bytes in and out."""
    argv = git_argv(repo, *args, file_protocol=file_protocol)
    try:
        proc = subprocess.run(argv, capture_output=True, input=input, timeout=timeout,
                              env=git_env({**_ceiling(repo), **(env or {})}),
                              stdin=None if input is not None else subprocess.DEVNULL)
    except FileNotFoundError as e:
        raise HarnessError("git is not installed (fix: apt-get install git)") from e
    if check and proc.returncode != 0:
        raise HarnessError(f"git {' '.join(args)} failed in {repo}: "
                           f"{proc.stderr.decode(errors='replace').strip()}")
    return proc


def git(repo: Path, *args: str, check: bool = True, input: str | None = None,
        env: dict[str, str] | None = None, file_protocol: bool = False) -> str:
    """Run one git command in ``repo`` safely (see :data:`SAFE_CONFIG`); its stripped output.
    Every git command of hevo, its optimizers included, goes through here."""
    proc = git_run(repo, *args, check=check, env=env, file_protocol=file_protocol,
                   input=None if input is None else input.encode())
    return proc.stdout.decode(errors="surrogateescape").strip()


def git_popen(repo: Path, *args: str) -> subprocess.Popen[bytes]:
    """A long-running safe git command (``cat-file --batch``) with pipes on stdin and stdout."""
    return subprocess.Popen(git_argv(repo, *args), stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=git_env(_ceiling(repo)))


_OID = re.compile(r"^(?:[0-9a-f]{40}|[0-9a-f]{64})$")


class HarnessRepo:
    """Plumbing on the user's harness repository. Everything hevo writes is namespaced by the
    campaign name."""

    def __init__(self, path: Path, campaign: str) -> None:
        self.path = path
        self.campaign = campaign
        # the folder itself must be the repository (its top, or a bare one), never a folder
        # inside another repository
        top = ""
        if path.is_dir():
            bare = git(path, "rev-parse", "--is-bare-repository", check=False)
            where = "--absolute-git-dir" if bare == "true" else "--show-toplevel"
            top = git(path, "rev-parse", where, check=False) if bare else ""
        if not top or Path(top).resolve() != path.resolve():
            raise HarnessError(f"{path} is not a git repository (fix: run `hevo init {path}`)")

    # refs
    @property
    def branch(self) -> str:
        return f"refs/heads/hevo/{self.campaign}"

    def ref(self, *parts: str) -> str:
        return "/".join(["refs/hevo", self.campaign, *parts])

    def resolve(self, rev: str) -> str:
        out = self.try_resolve(rev)
        if not out:
            raise HarnessError(f"{self.path}: no commit {rev!r}")
        return out

    def try_resolve(self, rev: str) -> str | None:
        if rev.startswith("-"):
            return None
        return git(self.path, "rev-parse", "--verify", "--quiet", "--end-of-options",
                   f"{rev}^{{commit}}", check=False) or None

    def set_ref(self, ref: str, sha: str) -> None:
        git(self.path, "update-ref", ref, sha)

    def list_refs(self, prefix: str) -> dict[str, str]:
        out = git(self.path, "for-each-ref", "--format=%(refname) %(objectname)", prefix)
        return dict(line.split(" ", 1) for line in out.splitlines() if line)

    # commits
    def parents(self, sha: str) -> list[str]:
        """The parents written in the commit object (no grafts, replace refs or commit-graph)."""
        text = git(self.path, "cat-file", "commit", sha)
        head = text.split("\n\n", 1)[0]
        return [line.split(" ", 1)[1] for line in head.splitlines() if line.startswith("parent ")]

    def count_between(self, base: str, tip: str) -> int:
        return int(git(self.path, "rev-list", "--count", f"{base}..{tip}"))

    def is_ancestor(self, a: str, b: str) -> bool:
        return git_run(self.path, "merge-base", "--is-ancestor", a, b,
                       check=False).returncode == 0

    def changed_paths(self, a: str, b: str) -> list[str]:
        """Paths that differ between two commits (both sides of a rename, a mode change)."""
        out = git_run(self.path, "diff-tree", "-r", "-z", "--no-renames", "--name-only",
                      "--no-ext-diff", "--no-textconv", a, b).stdout
        return sorted(p.decode(errors="surrogateescape") for p in out.split(b"\0") if p)

    def message(self, sha: str) -> str:
        return git(self.path, "log", "-1", "--no-show-signature", "--format=%B", sha)

    def subject(self, sha: str) -> str:
        return git(self.path, "log", "-1", "--no-show-signature", "--format=%s", sha)

    def tree(self, sha: str) -> str:
        return git(self.path, "rev-parse", f"{sha}^{{tree}}")

    def diff(self, a: str, b: str) -> str:
        return git(self.path, "diff", "--no-ext-diff", "--no-textconv", a, b)

    def blob(self, rev: str, path: str, max_bytes: int) -> bytes | None:
        """The bytes of ``path`` at commit ``rev``, or None when it is not a file there or is
        larger than ``max_bytes``."""
        out = git_run(self.path, "ls-tree", "-z", "--long", "--full-tree", rev, "--",
                      path).stdout
        for rec in out.split(b"\0"):
            if not rec:
                continue
            head, _, name = rec.partition(b"\t")
            mode, kind, oid, size = head.split()
            if name.decode(errors="surrogateescape") != path or kind != b"blob" \
                    or mode == b"120000" or int(size) > max_bytes:
                return None
            return git_run(self.path, "cat-file", "blob", oid.decode()).stdout
        return None

    def has_commit(self, sha: str) -> bool:
        """True when ``sha`` is the id of a commit object here (not a tag or a name)."""
        if not _OID.match(sha):
            return False
        proc = git_run(self.path, "cat-file", "-t", sha, check=False)
        return proc.returncode == 0 and proc.stdout.strip() == b"commit"

    # worktrees (transitional: core/campaign.py and core/evaluate.py still use them; the
    # optimizer gets a Workspace and rollouts an export_tree, which replace these)
    def add_worktree(self, where: Path, sha: str) -> Path:
        if where.exists():
            self.remove_worktree(where)
        where.parent.mkdir(parents=True, exist_ok=True)
        git(self.path, "worktree", "add", "--detach", "--force", str(where), sha)
        return where

    def remove_worktree(self, where: Path) -> None:
        git(self.path, "worktree", "remove", "--force", str(where), check=False)
        if where.exists():
            remove_tree(where)
        git(self.path, "worktree", "prune", check=False)

    def head_of(self, worktree: Path) -> str:
        return git(worktree, "rev-parse", "HEAD")

    def is_dirty(self, worktree: Path) -> bool:
        return bool(git(worktree, "status", "--porcelain"))


# --------------------------------------------------------------------------- files


def remove_tree(path: Path) -> None:
    """Remove a folder hevo made, read-only exports included; never follows links."""
    def onerror(func: Any, p: str, exc: Any) -> None:
        try:
            parent = os.path.dirname(p)
            os.chmod(parent, 0o700)
            if os.path.isdir(p) and not os.path.islink(p):
                os.chmod(p, 0o700)
            func(p)
        except FileNotFoundError:
            pass

    if os.path.islink(path) or path.is_file():
        path.unlink()
        return
    if not path.exists():
        return
    os.chmod(path, 0o700)
    for dirpath, dirnames, _ in os.walk(path):
        for d in dirnames:
            p = os.path.join(dirpath, d)
            if not os.path.islink(p):
                os.chmod(p, 0o700)
    shutil.rmtree(path, onerror=onerror)


def _scratch_name(prefix: str) -> str:
    return f"{prefix}{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(4)}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_leftovers(parent: Path, prefix: str) -> list[Path]:
    """Remove ``parent/<prefix><host>-<pid>-<token>`` folders of this host whose process is
    gone (what a kill -9 left behind); returns them."""
    host = socket.gethostname()
    gone: list[Path] = []
    if not parent.is_dir():
        return gone
    for p in parent.iterdir():
        if not p.name.startswith(prefix):
            continue
        rest = p.name[len(prefix):]
        h, _, tail = rest.rpartition("-")[0].rpartition("-")
        pid = tail
        if h != host or not pid.isdigit():
            continue
        if not _pid_alive(int(pid)):
            remove_tree(p)
            gone.append(p)
    return gone


# --------------------------------------------------------------------------- tree export


class _Limits(Protocol):
    @property
    def max_file_kb(self) -> int: ...
    @property
    def max_tree_mb(self) -> int: ...


@dataclass(frozen=True)
class TreeLimits:
    """Bounds on a commit's tree (the spec's ``gate.max_file_kb`` and ``gate.max_tree_mb``)."""

    max_file_kb: int = 1024
    max_tree_mb: int = 64
    max_entries: int = 20_000

    @classmethod
    def of(cls, section: _Limits) -> TreeLimits:
        """From the spec's gate section (or anything with the two fields)."""
        return cls(max_file_kb=int(section.max_file_kb), max_tree_mb=int(section.max_tree_mb))


@dataclass(frozen=True)
class TreeEntry:
    path: str
    mode: str  # 040000 (folder), 100644 or 100755 (file)
    oid: str
    size: int  # -1 for a folder


@dataclass(frozen=True)
class ExportedTree:
    """A commit's tree written read-only at ``path`` (``<exports_root>/<tree>``)."""

    path: Path
    commit: str
    tree: str


class TreeRejected(HarnessError):
    """A commit's tree that hevo will not export; ``problems`` are (path, why) pairs."""

    def __init__(self, commit: str, problems: list[tuple[str, str]]) -> None:
        self.commit = commit
        self.problems = problems
        shown = "; ".join(f"{p}: {why}" if p else why for p, why in problems[:12])
        more = f" (and {len(problems) - 12} more)" if len(problems) > 12 else ""
        super().__init__(f"the tree of {commit[:12]} is refused: {shown}{more}")


_GIT_NAMES = {".git", "git~1"}
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")
_MODES = {"100644", "100755", "100664", "040000"}


def _component_problem(comp: str) -> str | None:
    if comp == "":
        return "an empty path component (an absolute path or a doubled '/')"
    if comp in (".", ".."):
        return f"a {comp!r} path component"
    if comp.casefold().rstrip(" .") in _GIT_NAMES:
        return f"a {comp!r} path component (git's own folder, in any letter case)"
    if _CONTROL.search(comp):
        return "a control character in the name"
    return None


def list_tree(repo: Path, commit: str, limits: TreeLimits) -> tuple[str, list[TreeEntry]]:
    """The tree hash of ``commit`` and its entries, checked: raises :class:`TreeRejected` for
    links, submodules, ``.git``/``..``/absolute/empty names, duplicates, compiled Python
    (``__pycache__``, ``.pyc``, ``.pyo``), files over
    ``max_file_kb``, a total over ``max_tree_mb`` or more than ``max_entries`` entries."""
    tree = git(repo, "rev-parse", "--verify", "--quiet", "--end-of-options",
               f"{commit}^{{tree}}", check=False)
    if not tree:
        raise TreeRejected(commit, [("", f"{commit!r} is not a commit of {repo}")])
    proc = git_run(repo, "ls-tree", "-r", "-t", "-z", "--long", "--full-tree", tree,
                   check=False)
    if proc.returncode != 0:
        raise TreeRejected(commit, [("", "git cannot read the tree: "
                                     + proc.stderr.decode(errors="replace").strip()[:300])])
    problems: list[tuple[str, str]] = []
    entries: list[TreeEntry] = []
    seen: set[str] = set()
    total = 0
    max_file = limits.max_file_kb * 1024
    for rec in proc.stdout.split(b"\0"):
        if not rec:
            continue
        head, _, raw = rec.partition(b"\t")
        mode, kind, oid, size = head.decode().split()
        try:
            path = raw.decode("utf-8")
        except UnicodeDecodeError:
            problems.append((repr(raw)[2:-1], "a name that is not UTF-8"))
            continue
        shown = repr(path)[1:-1]
        bad = next((p for c in path.split("/") if (p := _component_problem(c))), None)
        if bad:
            problems.append((shown, bad))
            continue
        if path in seen:
            problems.append((shown, "a duplicate tree entry"))
            continue
        if "__pycache__" in path.split("/") or path.endswith((".pyc", ".pyo")):
            # Python runs a compiled file instead of its source (an unchecked-hash .pyc is never
            # compared with it) or without one: what runs would not be what the diff shows, and
            # a protected module could be replaced without touching its path
            problems.append((shown, "compiled Python; a harness holds its source only"))
            continue
        seen.add(path)
        if mode == "120000":
            target = git_run(repo, "cat-file", "blob", oid, check=False).stdout[:200]
            problems.append((shown, f"a symbolic link (to {target.decode(errors='replace')!r})"))
            continue
        if mode == "160000" or kind == "commit":
            problems.append((shown, "a submodule (gitlink); a harness holds plain files only"))
            continue
        if mode not in _MODES:
            problems.append((shown, f"an unsupported file mode {mode}"))
            continue
        n = -1 if kind == "tree" else int(size)
        if n > max_file:
            problems.append((shown, f"{n / 1024:.0f} KiB, over the limit of {limits.max_file_kb} "
                             "KiB (gate.max_file_kb)"))
        total += max(n, 0)
        entries.append(TreeEntry(path, mode, oid, n))
    if total > limits.max_tree_mb * 1024 * 1024:
        problems.append(("", f"the tree holds {total / 2**20:.1f} MiB, over the limit of "
                         f"{limits.max_tree_mb} MiB (gate.max_tree_mb)"))
    if len(entries) > limits.max_entries:
        problems.append(("", f"the tree holds {len(entries)} entries, over the limit of "
                         f"{limits.max_entries}"))
    if problems:
        raise TreeRejected(commit, problems)
    return tree, entries


def _blob_hash(data: bytes, oid_len: int) -> str:
    h = hashlib.sha256() if oid_len == 64 else hashlib.sha1()
    h.update(b"blob %d\0" % len(data))
    h.update(data)
    return h.hexdigest()


def _export_matches(root: Path, entries: list[TreeEntry]) -> bool:
    """True when ``root`` holds exactly ``entries`` (names, kinds, exec bits and contents)."""
    want = {e.path: e for e in entries}
    found = 0
    for dirpath, dirnames, filenames in os.walk(root):
        for name in (*dirnames, *filenames):
            p = os.path.join(dirpath, name)
            rel = os.path.relpath(p, root)
            e = want.get(rel)
            st = os.lstat(p)
            if e is None or stat.S_ISLNK(st.st_mode):
                return False
            found += 1
            if e.size < 0:
                if not stat.S_ISDIR(st.st_mode):
                    return False
                continue
            if not stat.S_ISREG(st.st_mode) or st.st_size != e.size \
                    or bool(st.st_mode & 0o100) != (e.mode == "100755"):
                return False
            with open(p, "rb") as f:
                if _blob_hash(f.read(), len(e.oid)) != e.oid:
                    return False
    return found == len(want)


def _read_exact(f: IO[bytes], n: int) -> bytes:
    chunks, left = [], n
    while left:
        b = f.read(left)
        if not b:
            raise HarnessError("git cat-file ended early")
        chunks.append(b)
        left -= len(b)
    return b"".join(chunks)


def _write_tree(repo: Path, entries: list[TreeEntry], dest: Path) -> None:
    dest.mkdir(mode=0o700)
    for e in entries:
        if e.size < 0:
            (dest / e.path).mkdir(mode=0o700)
    blobs = [e for e in entries if e.size >= 0]
    if blobs:
        proc = git_popen(repo, "cat-file", "--batch")
        assert proc.stdin is not None and proc.stdout is not None
        try:
            for e in blobs:
                proc.stdin.write(e.oid.encode() + b"\n")
                proc.stdin.flush()
                header = proc.stdout.readline().split()
                if len(header) != 3 or header[1] != b"blob" or int(header[2]) != e.size:
                    raise HarnessError(f"git cat-file: unexpected {header!r} for {e.path}")
                data = _read_exact(proc.stdout, e.size)
                proc.stdout.read(1)  # the newline after the contents
                fd = os.open(dest / e.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW,
                             0o600)
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                    os.fchmod(f.fileno(), 0o555 if e.mode == "100755" else 0o444)
        finally:
            proc.stdin.close()
            proc.wait()
    for e in sorted((e for e in entries if e.size < 0), key=lambda e: -e.path.count("/")):
        os.chmod(dest / e.path, 0o555)
    os.chmod(dest, 0o555)


EXPORT_TMP = ".export-"


def export_tree(repo: Path | HarnessRepo, commit: str, dest_root: Path,
                limits: TreeLimits | _Limits | None = None) -> ExportedTree:
    """Write exactly the tree of ``commit`` to ``dest_root/<tree>/``, read-only, from the object
    database (``ls-tree`` + ``cat-file --batch``; no checkout, so no filter, attribute or hook
    runs). Checks the tree first (:func:`list_tree`, raising :class:`TreeRejected` with the
    offending paths). Built aside and renamed into place; an existing export of the same tree
    is checked file by file against the tree and reused."""
    path = repo.path if isinstance(repo, HarnessRepo) else Path(repo)
    lim = limits if isinstance(limits, TreeLimits) else \
        TreeLimits() if limits is None else TreeLimits.of(limits)
    tree, entries = list_tree(path, commit, lim)
    dest_root = Path(os.path.abspath(dest_root))
    dest_root.mkdir(parents=True, exist_ok=True)
    final = dest_root / tree
    if final.is_dir() and not final.is_symlink() and _export_matches(final, entries):
        return ExportedTree(final, commit, tree)
    clean_leftovers(dest_root, EXPORT_TMP)
    tmp = dest_root / _scratch_name(EXPORT_TMP)
    try:
        try:
            _write_tree(path, entries, tmp)
        except OSError as e:  # a name too long for the file system, a full disk
            raise TreeRejected(commit, [("", f"cannot be written out: {e}")]) from e
        try:
            os.rename(tmp, final)
        except OSError as e:
            if e.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR):
                raise
            if _export_matches(final, entries):  # another process finished it first
                return ExportedTree(final, commit, tree)
            stale = dest_root / _scratch_name(EXPORT_TMP)
            os.rename(final, stale)
            os.rename(tmp, final)
            remove_tree(stale)
    finally:
        if tmp.exists():
            remove_tree(tmp)
    return ExportedTree(final, commit, tree)


# --------------------------------------------------------------------------- the workspace

_WORKSPACES: set[Path] = set()
_REF = re.compile(r"^refs/(?:[A-Za-z0-9_][A-Za-z0-9._-]*/)*[A-Za-z0-9_][A-Za-z0-9._-]*$")
_LOOSE = re.compile(r"^[0-9a-f]{2}$")
#: the whole config of a workspace, rewritten before each git command hevo runs there (an
#: identity, so an optimizer's own ``git commit`` works in its sandbox)
_WORKSPACE_CONFIG = """[core]
\trepositoryformatversion = 0
\tfilemode = true
\tbare = false
\tlogallrefupdates = true
[user]
\tname = hevo optimizer
\temail = optimizer@hevo.local
"""
#: neutralises the attributes a tree may carry (filters, eol and encoding conversion) in the
#: workspace's checkouts: $GIT_DIR/info/attributes wins over .gitattributes
_NO_ATTRIBUTES = "* -text -eol -filter -ident -working-tree-encoding\n"


def _workspace_of(path: Path) -> Path | None:
    if not _WORKSPACES:
        return None
    p = Path(os.path.abspath(path))
    for ws in _WORKSPACES:
        if p == ws or ws in p.parents:
            return ws
    return None


def sanitize_workspace(root: Path) -> None:
    """Make a workspace's ``.git`` safe for hevo's own git commands: it must be a real folder
    holding no links; its config (which the optimizer may have rewritten: filters, aliases,
    ``core.worktree``, includes) is replaced by hevo's, and the files that redirect git
    elsewhere (``commondir``, ``config.worktree``, alternates, info/attributes) are removed."""
    gd = root / ".git"
    try:
        st = os.lstat(gd)
    except FileNotFoundError:
        raise HarnessError(f"workspace {root}: its .git folder is gone") from None
    if not stat.S_ISDIR(st.st_mode):
        raise HarnessError(f"workspace {root}: .git is no longer a folder (a link or a gitdir "
                           "file); hevo runs no git there")
    for dirpath, dirnames, filenames in os.walk(gd):
        for name in (*dirnames, *filenames):
            p = os.path.join(dirpath, name)
            if os.path.islink(p):
                raise HarnessError(f"workspace {root}: {os.path.relpath(p, root)} is a symbolic "
                                   "link; hevo runs no git in a .git that holds links")
    try:
        for rel in ("commondir", "config.worktree", "gitdir", "objects/info/alternates",
                    "objects/info/http-alternates"):
            _remove_entry(gd / rel)
        # hevo's own files there: whatever stands at their place (a FIFO, which would block
        # the writer for ever, a folder, a file where a folder goes) is removed first, and each
        # is written aside and renamed into place, never opened where it stands
        if os.path.lexists(gd / "info") and not stat.S_ISDIR(os.lstat(gd / "info").st_mode):
            _remove_entry(gd / "info")
        (gd / "info").mkdir(exist_ok=True)
        for rel, text in (("info/attributes", _NO_ATTRIBUTES), ("config", _WORKSPACE_CONFIG)):
            _remove_entry(gd / rel)
            tmp = gd / f"{rel}.hevo-tmp"
            _remove_entry(tmp)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
            with os.fdopen(fd, "w") as f:
                f.write(text)
            os.replace(tmp, gd / rel)
    except OSError as e:
        raise HarnessError(f"workspace {root}: cannot reset its .git: {e}") from e


def _remove_entry(path: Path) -> None:
    """Remove whatever ``path`` is (file, FIFO, folder), never following a link."""
    if not os.path.lexists(path):
        return
    if stat.S_ISDIR(os.lstat(path).st_mode):
        remove_tree(path)
    else:
        os.unlink(path)


def _read_small(path: Path, limit: int = 4096) -> str:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise HarnessError(f"{path} is not a file")
        return f.read(limit).decode(errors="replace")


def read_head(gitdir: Path) -> str:
    """The commit HEAD of a repository names, read from its files (no git, no config): a
    detached id, or a symbolic ref resolved through loose refs and ``packed-refs``."""
    text = _read_small(gitdir / "HEAD").strip()
    for _ in range(5):
        if _OID.match(text):
            return text
        if not text.startswith("ref: "):
            raise HarnessError(f"{gitdir}/HEAD: cannot read {text[:80]!r}")
        ref = text[5:].strip()
        if not _REF.match(ref) or ".." in ref or ref.endswith(".lock"):
            raise HarnessError(f"{gitdir}/HEAD: refused ref name {ref[:80]!r}")
        loose = gitdir / ref
        if os.path.lexists(loose):
            text = _read_small(loose).strip()
            continue
        packed = gitdir / "packed-refs"
        hit = None
        if os.path.lexists(packed):
            for line in _read_small(packed, 1 << 24).splitlines():
                parts = line.split(" ")
                if len(parts) == 2 and parts[1] == ref and _OID.match(parts[0]):
                    hit = parts[0]
        if hit is None:
            raise HarnessError(f"{gitdir}: HEAD names {ref}, which does not exist (no commit "
                               "yet?)")
        return hit
    raise HarnessError(f"{gitdir}/HEAD: too many symbolic refs")


def _copy_objects(src: Path, dst: Path, max_bytes: int) -> list[Path]:
    """Copy loose objects and pack files (never their indexes, which are rebuilt) from a
    workspace's object folder; plain files only. Returns the copied packs."""
    total, packs = 0, []

    def take(a: Path, b: Path) -> None:
        nonlocal total
        fd = os.open(a, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
        with os.fdopen(fd, "rb") as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode):
                return
            total += st.st_size
            if total > max_bytes:
                raise HarnessError(f"the workspace's objects exceed {max_bytes >> 20} MiB")
            b.parent.mkdir(parents=True, exist_ok=True)
            with open(b, "wb") as out:
                shutil.copyfileobj(f, out)

    for d in sorted(os.listdir(src)):
        a = src / d
        if _LOOSE.match(d) and stat.S_ISDIR(os.lstat(a).st_mode):
            for name in os.listdir(a):
                if re.fullmatch(r"[0-9a-f]{38}|[0-9a-f]{62}", name):
                    take(a / name, dst / d / name)
    pdir = src / "pack"
    if os.path.lexists(pdir) and stat.S_ISDIR(os.lstat(pdir).st_mode):
        for name in sorted(os.listdir(pdir)):
            if re.fullmatch(r"pack-[0-9a-f]+\.pack", name):
                take(pdir / name, dst / "pack" / name)
                packs.append(dst / "pack" / name)
    return packs


class Workspace:
    """The optimizer's workspace: a clone of the harness repository at the champion, in a
    scratch folder, with a ``.git`` of its own, so nothing the optimizer writes there (config,
    hooks, links) reaches the real repository. :meth:`head` imports the optimizer's commit into
    the real repository as objects only.

    The loop makes one per round (``start`` is the last failed attempt when a repair resumes),
    hands ``path`` to the optimizer as ``request.worktree``, calls :meth:`head` after each
    attempt, and :meth:`close` at the end of the round. A failed attempt stays checked out for
    the repair try (the Optimizer contract: amend it, or reset and commit again).
    """

    def __init__(self, repo: HarnessRepo, champion: str, path: Path,
                 start: str | None = None) -> None:
        self.repo = repo
        self.champion = champion
        self.path = path
        #: the commit checked out at creation (the champion when ``start`` cannot be)
        self.start = start or champion

    @classmethod
    def create(cls, repo: HarnessRepo, champion: str, where: Path,
               start: str | None = None) -> Workspace:
        """Clone ``repo`` into ``where`` (replaced if it exists) with ``start`` (default: the
        champion) checked out, detached; the campaign's own refs (``refs/hevo/<campaign>/*``,
        the attempts and rejected commits) come along for the optimizer to read."""
        where = Path(os.path.abspath(where))
        _WORKSPACES.discard(where)
        if os.path.lexists(where):
            remove_tree(where)
        where.parent.mkdir(parents=True, exist_ok=True)
        git(where.parent, "init", "-q", "--template=", str(where))
        ws = cls(repo, champion, where, start)
        _WORKSPACES.add(where)
        try:
            sanitize_workspace(where)
            wants = [champion] + ([start] if start and start != champion else [])
            git(where, "fetch", "-q", "--no-tags", "--no-write-fetch-head",
                "--no-recurse-submodules", str(Path(repo.path).resolve()), *wants,
                f"+refs/hevo/{repo.campaign}/*:refs/hevo/{repo.campaign}/*", file_protocol=True)
            try:
                git(where, "checkout", "-q", "--detach", start or champion)
            except HarnessError:
                if not start or start == champion:
                    raise
                # a failed attempt git will not check out (a '.GIT' or '..' entry, say): the
                # repair starts from the champion rather than wedging every resume
                git(where, "checkout", "-q", "-f", "--detach", champion)
                ws.start = champion
        except BaseException:
            ws.close()
            raise
        return ws

    def git(self, *args: str, check: bool = True) -> str:
        """A git command in the workspace, after :func:`sanitize_workspace`."""
        return git(self.path, *args, check=check)

    def uncommitted(self) -> list[str]:
        """``git status --porcelain`` lines of edits the optimizer did not commit (they are not
        part of the challenger: only the commit is judged)."""
        out = git_run(self.path, "status", "--porcelain", "--untracked-files=all").stdout
        return [ln for ln in out.decode(errors="surrogateescape").splitlines() if ln]

    def head(self, max_mb: int = 512) -> str:
        """The commit at the workspace's HEAD, present in the real repository on return.

        HEAD is read from the workspace's files without git; its objects are copied (loose
        objects and packs only; pack indexes rebuilt, so every object is hashed again) into a
        fresh repository of hevo's, from which the real repository fetches with hooks off. The
        workspace's config, hooks, alternates, commit-graph and refs are never used. Returns the
        champion when nothing was committed. Raises HarnessError when HEAD cannot be read or its
        objects are incomplete (treat as a failed attempt)."""
        gd = self.path / ".git"
        st = os.lstat(gd) if os.path.lexists(gd) else None
        if st is None or not stat.S_ISDIR(st.st_mode):
            raise HarnessError(f"workspace {self.path}: .git is not a folder any more")
        sha = read_head(gd)
        if self.repo.has_commit(sha):
            return sha
        with tempfile.TemporaryDirectory(prefix="hevo-import-") as tmp:
            copy = Path(tmp) / "objects.git"
            git(Path(tmp), "init", "-q", "--bare", "--template=", str(copy))
            obj = gd / "objects"
            if not os.path.lexists(obj) or not stat.S_ISDIR(os.lstat(obj).st_mode):
                raise HarnessError(f"workspace {self.path}: no object folder")
            for pack in _copy_objects(obj, copy / "objects", max_mb << 20):
                git(copy, "index-pack", str(pack))
            if git_run(copy, "update-ref", "refs/hevo-import", sha, check=False).returncode:
                raise HarnessError(f"workspace {self.path}: HEAD {sha[:12]} is not among its "
                                   "objects")
            # fsck off: a tree the gate must refuse with a reason naming the path (`.GIT`,
            # `..`) would otherwise fail the import with a transport error
            git_run(self.repo.path, "-c", "fetch.fsckObjects=false", "-c",
                    "transfer.fsckObjects=false", "fetch", "-q", "--no-tags",
                    "--no-write-fetch-head", "--no-recurse-submodules", str(copy),
                    "refs/hevo-import", file_protocol=True)
        if not self.repo.has_commit(sha):
            raise HarnessError(f"workspace {self.path}: HEAD {sha[:12]} is not a commit")
        return sha

    def close(self) -> None:
        _WORKSPACES.discard(self.path)
        if os.path.lexists(self.path):
            remove_tree(self.path)

    def __enter__(self) -> Workspace:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- creating a repository

INIT_TMP_SUFFIX = ".hevo-init-"


def _template_dir(template: str) -> Path:
    from importlib.resources import files

    shipped = Path(str(files("hevo.harnesses")))
    if (Path(template) / MANIFEST).is_file():  # a harness folder of the user's
        return Path(template)
    if (shipped / template / MANIFEST).is_file():
        return shipped / template
    available = sorted(p.name for p in shipped.iterdir() if (p / MANIFEST).is_file())
    raise HarnessError(f"no shipped harness {template!r}; available: {', '.join(available)}")


def init_harness(dest: Path, template: str = "baseline") -> str:
    """Copy a shipped harness to ``dest`` and make it a git repository with one commit.

    ``template`` names a shipped harness (``baseline``) or is the path of a harness folder.
    Returns the commit. Refuses a non-empty ``dest``. Crash-safe: the repository is built in
    a sibling scratch folder and renamed into place, so a kill at any point leaves either no
    ``dest`` (or the empty folder it was) or a complete repository; the next call removes what
    a killed one left aside.
    """
    src = _template_dir(template)
    dest = Path(os.path.abspath(dest))
    if os.path.lexists(dest) and (not dest.is_dir() or dest.is_symlink() or any(dest.iterdir())):
        raise HarnessError(f"{dest} exists and is not empty; choose a new folder")
    dest.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{dest.name}{INIT_TMP_SUFFIX}"
    clean_leftovers(dest.parent, prefix)
    tmp = dest.parent / _scratch_name(prefix)
    try:
        shutil.copytree(src, tmp, symlinks=True,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache",
                                                      ".git"))
        git(tmp, "init", "-q", "--template=", "-b", "main")
        git(tmp, "add", "-A")
        git(tmp, "commit", "-q", "--no-verify", "-m", f"baseline harness ({template}) from hevo")
        sha = git(tmp, "rev-parse", "HEAD")
        try:
            os.rename(tmp, dest)  # atomic; replaces an empty folder
        except OSError as e:
            raise HarnessError(f"{dest}: cannot move the new repository into place: {e}") from e
    finally:
        if os.path.lexists(tmp):
            remove_tree(tmp)
    return sha

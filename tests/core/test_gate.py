"""The gate on real git repositories: it judges the commit (exported from the object database),
never a worktree. Every rejection reason, hostile trees made with git's plumbing, a passing
commit, the sandboxed load check and tests, and the repair flow of the loop."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import FakeCampaign
from hevo.core import GateResult
from hevo.core.gate import ALWAYS_PROTECTED, check, is_protected, protected_for
from hevo.core.harness import HarnessRepo, Workspace, git, git_run
from hevo.core.spec import GateSection

Make = Callable[..., FakeCampaign]

GOOD_YAML_EDIT = ("grasp_offset: 0.02", "grasp_offset: 0.01")


# --------------------------------------------------------------------------- the sandbox


@pytest.fixture(scope="session")
def sandbox_mod() -> Any:
    from hevo.core import sandbox

    return sandbox


@pytest.fixture
def policy(sandbox_mod: Any) -> Any:
    """bwrap where it works here, else off (the gate's logic is the same in both)."""
    if shutil.which("bwrap"):
        try:
            sandbox_mod.check_available("bwrap")
            return sandbox_mod.policy_from_spec({"mode": "bwrap"})
        except Exception:
            pass
    return sandbox_mod.policy_from_spec({"mode": "off"})


# --------------------------------------------------------------------------- fixtures


@pytest.fixture
def repo(harness_repo: Path) -> HarnessRepo:
    return HarnessRepo(harness_repo, "gate-test")


@pytest.fixture
def champion(repo: HarnessRepo) -> str:
    return repo.resolve("main")


@pytest.fixture
def ws(repo: HarnessRepo, champion: str, tmp_path: Path) -> Iterator[Workspace]:
    with Workspace.create(repo, champion, tmp_path / "ws") as w:
        yield w


def write(root: Path, files: dict[str, str | bytes | None]) -> None:
    for rel, text in files.items():
        p = root / rel
        if text is None:
            p.unlink()
            continue
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(text, bytes):
            p.write_bytes(text)
        else:
            p.write_text(text)


def commit(ws: Workspace, files: dict[str, str | bytes | None], msg: str = "change",
           *extra: str) -> str:
    """Write (or delete, for None) files in the workspace, commit them, import the commit."""
    write(ws.path, files)
    ws.git("add", "-A")
    ws.git("commit", "-q", "-m", msg, *extra)
    return ws.head()


def edit(root: Path, rel: str, old: str, new: str) -> str:
    text = (root / rel).read_text()
    assert old in text
    return text.replace(old, new)


@pytest.fixture
def gate(repo: HarnessRepo, champion: str, policy: Any, tmp_path: Path
         ) -> Callable[..., GateResult]:
    def run(commit: str, protected: tuple[str, ...] = (), base: str | None = None,
            **cfg: Any) -> GateResult:
        # the commits of these tests add tests to reach the gate's pytest machinery, so the
        # tests folder is editable here unless a test says otherwise (the spec's default is
        # protected: test_the_tests_folder_is_protected_by_default)
        return check(repo, base or champion, commit, protected,
                     gate_cfg=GateSection(**{"test_timeout_s": 120, "tests_editable": True,
                                             **cfg}),
                     sandbox=policy, exports_root=tmp_path / "trees")
    return run


# --------------------------------------------------------------------------- plumbing


def blob(repo: Path, data: bytes) -> str:
    return git_run(repo, "hash-object", "-w", "--stdin", input=data).stdout.decode().strip()


def raw_tree(repo: Path, entries: list[tuple[str, bytes, str]]) -> str:
    """A tree object written byte by byte (``hash-object --literally``): (mode, name, oid)
    entries, so names git's porcelain never writes (``..``, ``.GIT``, ``a/b``) are possible."""
    body = b"".join(mode.encode() + b" " + name + b"\0" + bytes.fromhex(oid)
                    for mode, name, oid in sorted(entries, key=lambda e: e[1]))
    return git_run(repo, "hash-object", "-w", "-t", "tree", "--literally", "--stdin",
                   input=body).stdout.decode().strip()


def root_entries(repo: Path, rev: str) -> list[tuple[str, bytes, str]]:
    out = git_run(repo, "ls-tree", "-z", rev).stdout
    ents = []
    for rec in out.split(b"\0"):
        if rec:
            head, _, name = rec.partition(b"\t")
            mode, _, oid = head.decode().split()
            ents.append((mode if mode != "040000" else "40000", name, oid))
    return ents


def hostile_commit(repo: Path, champion: str, extra: list[tuple[str, bytes, str]],
                   drop: tuple[bytes, ...] = ()) -> str:
    """The champion's root tree plus ``extra`` entries, committed on top of the champion."""
    ents = [e for e in root_entries(repo, champion) if e[1] not in drop] + extra
    tree = raw_tree(repo, ents)
    return git(repo, "commit-tree", tree, "-p", champion, "-m", "hostile")


# --------------------------------------------------------------------------- passing


def test_one_good_commit_passes(ws: Workspace, gate: Callable[..., GateResult]) -> None:
    sha = commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", *GOOD_YAML_EDIT)})
    res = gate(sha, ("tests",))
    assert res.passed, res.reasons
    assert res.failures == () and res.reasons == ()
    assert res.changed_paths == ("harness.yaml",)
    assert "2 passed" in res.tests_output


def test_the_gate_judges_the_commit_not_the_workspace(ws: Workspace, champion: str,
                                                      gate: Callable[..., GateResult]) -> None:
    """Dirty, untracked and git-ignored files in the workspace (a root conftest.py that skips
    everything, a pytest.ini, a broken test) change nothing: the verdict is the commit's."""
    sha = commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", *GOOD_YAML_EDIT),
                      ".gitignore": "pytest.ini\n"})
    clean = gate(sha, ("tests",))
    write(ws.path, {
        "conftest.py": "import pytest\n\ndef pytest_collection_modifyitems(items):\n"
                       "    for i in items:\n        i.add_marker(pytest.mark.skip)\n",
        "pytest.ini": "[pytest]\naddopts = -p no:python\n",          # ignored by .gitignore
        "tests/test_tools.py": "def test_x():\n    assert False\n",   # a dirty tracked file
        "tools.py": "raise SystemExit('dirty tools')\n",
    })
    (ws.path / ".git" / "info" / "exclude").write_text("extra.py\n")
    write(ws.path, {"extra.py": "x = 1\n"})
    assert ws.uncommitted()  # the workspace does hold edits...
    assert ws.head() == sha  # ...but its commit is unchanged
    dirty = gate(sha, ("tests",))
    assert (dirty.passed, dirty.failures, dirty.changed_paths) == \
        (clean.passed, clean.failures, clean.changed_paths) == \
        (True, (), (".gitignore", "harness.yaml"))
    assert "2 passed" in dirty.tests_output


def test_uncommitted_changes_are_noted_not_judged(ws: Workspace, repo: HarnessRepo,
                                                  champion: str, tmp_path: Path) -> None:
    """The spec's sandbox section (a dict) works as well as a policy."""
    sha = commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", *GOOD_YAML_EDIT)})
    (ws.path / "prompt.md").write_text("uncommitted edit\n")
    res = check(repo, champion, sha, (), gate_cfg=GateSection(run_tests=False),
                sandbox={"mode": "off", "memory_mb": 2048}, exports_root=tmp_path / "trees",
                uncommitted=ws.uncommitted())
    assert res.passed and res.failures == ()
    assert res.reasons == ("the workspace has 1 uncommitted change(s) (prompt.md); they are "
                           "ignored: only the commit is judged (commit them)",)


# --------------------------------------------------------------------------- commit shape


def test_no_commit(champion: str, gate: Callable[..., GateResult]) -> None:
    res = gate(champion)
    assert not res.passed and res.failures == ("no_commit",)
    assert "make exactly one commit" in res.reasons[0]


def test_an_unknown_commit(gate: Callable[..., GateResult]) -> None:
    res = gate("0" * 40)
    assert res.failures == ("no_commit",) and "is not a commit" in res.reasons[0]


def test_two_commits(ws: Workspace, gate: Callable[..., GateResult]) -> None:
    commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", *GOOD_YAML_EDIT)}, "one")
    sha = commit(ws, {"NOTES.md": "two\n"}, "two")
    res = gate(sha)
    assert res.failures == ("not_one_commit",)
    assert "2 commits on top of the champion" in res.reasons[0]
    assert "squash" in res.reasons[0]


def test_commit_not_descending_from_champion(ws: Workspace, gate: Callable[..., GateResult]
                                             ) -> None:
    ws.git("checkout", "-q", "--orphan", "elsewhere")
    sha = commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", *GOOD_YAML_EDIT)}, "root")
    res = gate(sha)
    assert res.failures == ("not_one_commit",)
    assert "does not descend from the champion" in res.reasons[0]


def test_commit_on_an_older_base(ws: Workspace, repo: HarnessRepo, champion: str,
                                 tmp_path: Path, gate: Callable[..., GateResult]) -> None:
    newer = commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", *GOOD_YAML_EDIT)}, "n")
    with Workspace.create(repo, champion, tmp_path / "ws2") as ws2:
        old = commit(ws2, {"NOTES.md": "x\n"}, "on the old base")
    assert gate(old, base=newer).failures == ("not_one_commit",)


def test_a_merge_commit(ws: Workspace, champion: str, gate: Callable[..., GateResult]) -> None:
    a = commit(ws, {"NOTES.md": "a\n"}, "a")
    ws.git("checkout", "-q", "--detach", champion)
    commit(ws, {"OTHER.md": "b\n"}, "b")
    ws.git("merge", "-q", "--no-edit", a)
    res = gate(ws.head())
    assert res.failures == ("not_one_commit",)


def test_empty_commit(ws: Workspace, gate: Callable[..., GateResult]) -> None:
    ws.git("commit", "-q", "--allow-empty", "-m", "nothing")
    res = gate(ws.head())
    assert res.failures == ("empty_commit",)
    assert res.reasons == ("the commit changes nothing",)


# --------------------------------------------------------------------------- protected paths


@pytest.mark.parametrize(("pattern", "path", "hit"), [
    ("tests", "tests/test_tools.py", True),          # a folder protects what is under it
    ("tests/", "tests/sub/deep.py", True),
    ("tests", "tests_extra.py", False),              # a prefix of a name is not a folder
    ("prompt.md", "prompt.md", True),                # a file
    ("*.md", "prompt.md", True),                     # a glob
    ("*.md", "docs/guide.md", True),                 # fnmatch's * crosses '/'
    ("tests/*.py", "tests/test_tools.py", True),
    ("tests/*.py", "tools.py", False),
    ("harness.yaml", "tools.py", False),
    ("harness.yaml:guide", "harness.yaml", False),   # a key pattern alone protects no file
])
def test_is_protected(pattern: str, path: str, hit: bool) -> None:
    assert (is_protected(path, (pattern,)) == pattern) is hit


@pytest.mark.parametrize(("key", "hit"), [
    ("guide.pick", True), ("guide.pick.z", True),    # the key and what is inside it
    ("guide", True),                                 # a change above it replaces it
    ("guide.place", False), ("params.pick", False), ("guide.pickle", False),
])
def test_is_protected_by_key(key: str, hit: bool) -> None:
    pat = "harness.yaml:guide.pick"
    assert (is_protected("harness.yaml", (pat,), key=key) == pat) is hit
    assert is_protected("prompt.md", (pat,), key=key) is None


def test_hevo_folder_is_always_protected() -> None:
    assert ".hevo/**" in ALWAYS_PROTECTED
    assert is_protected(".hevo/state.json", ()) == ".hevo/**"


def test_mutate_uses_the_gates_rule() -> None:
    import hevo.plugins.optimizers.mutate as mutate

    assert mutate.is_protected is is_protected
    assert not hasattr(mutate, "_protected")


@pytest.mark.parametrize(("protected", "files"), [
    (("tests",), {"tests/test_tools.py": "def test_ok():\n    pass\n"}),       # folder
    (("tests/*.py",), {"tests/test_new.py": "def test_ok():\n    pass\n"}),   # file glob
    (("prompt.md",), {"prompt.md": "# rewritten\n"}),                         # one file
    (("prompt.md",), {"prompt.md": None}),                                    # deleting it
    ((), {".hevo/notes": "x\n"}),                                             # always
])
def test_protected_path(ws: Workspace, gate: Callable[..., GateResult],
                        protected: tuple[str, ...], files: dict[str, str | None]) -> None:
    res = gate(commit(ws, files), protected, run_tests=False)
    assert "protected_path" in res.failures and not res.passed
    (path,) = files
    assert f"{path} (protected by" in res.reasons[0]


@pytest.mark.parametrize("files", [
    {"tests/test_tools.py": "def test_ok():\n    pass\n"},       # the judge rewritten
    {"tests/test_tools.py": None},                                  # deleted
    {"tests/test_zz_new.py": "def test_ok():\n    pass\n"},      # one more test added
    {"tests/conftest.py": "collect_ignore = ['test_tools.py']\n"},  # collection steered
])
def test_the_tests_folder_is_protected_by_default(ws: Workspace, repo: HarnessRepo,
                                                  champion: str, policy: Any, tmp_path: Path,
                                                  files: dict[str, str | None]) -> None:
    """A spec that protects nothing still keeps the champion's tests out of a commit's reach
    (they judge it); ``gate.tests_editable: true`` lets a commit change them."""
    sha = commit(ws, files)
    res = check(repo, champion, sha, (), gate_cfg=GateSection(run_tests=False), sandbox=policy,
                exports_root=tmp_path / "trees")
    assert not res.passed and res.failures[0] == "protected_path"
    (path,) = files
    assert f"{path} (the champion's tests folder" in res.reasons[0]
    assert "gate.tests_editable: true" in res.reasons[0]
    ok = check(repo, champion, sha, (), gate_cfg=GateSection(run_tests=False,
                                                             tests_editable=True),
               sandbox=policy, exports_root=tmp_path / "trees2")
    assert "protected_path" not in ok.failures, ok.reasons
    # (deleting the folder's only file drops the folder, which the manifest names: that
    # commit fails the manifest check either way)
    assert (ok.passed if files[path] is not None
            else ok.failures == ("invalid_manifest",)), ok.reasons


def test_the_optimizer_is_told_the_tests_are_protected(repo: HarnessRepo, champion: str
                                                       ) -> None:
    """The request's protected paths name the champion's tests folder unless it is editable
    (or the spec already protects it), so an optimizer can keep off it before the gate says."""
    assert protected_for(repo, champion, ("prompt.md",), GateSection()) == ("prompt.md", "tests")
    assert protected_for(repo, champion, ("tests",), GateSection()) == ("tests",)
    assert protected_for(repo, champion, ("prompt.md",),
                         GateSection(tests_editable=True)) == ("prompt.md",)


def test_a_protected_file_renamed_away(ws: Workspace, gate: Callable[..., GateResult]) -> None:
    ws.git("mv", "prompt.md", "guide.md")
    ws.git("commit", "-q", "-m", "rename")
    res = gate(ws.head(), ("prompt.md",), run_tests=False)
    assert "protected_path" in res.failures


def test_unprotected_change_passes_with_protection_on(ws: Workspace,
                                                      gate: Callable[..., GateResult]) -> None:
    res = gate(commit(ws, {"NOTES.md": "fine\n"}), ("tests", "prompt.md"), run_tests=False)
    assert res.passed, res.reasons


def test_a_protected_yaml_key_is_checked_by_value(ws: Workspace,
                                                  gate: Callable[..., GateResult]) -> None:
    """``harness.yaml:guide.lift`` protects one key: changing it fails, changing another key of
    the same file passes."""
    sha = commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", "lift: 0.1", "lift: 0.2")})
    hit = gate(sha, ("harness.yaml:guide.lift",), run_tests=False)
    assert not hit.passed and hit.failures == ("protected_path",)
    assert "guide.lift" in hit.reasons[0]
    assert gate(sha, ("harness.yaml:guide.grasp_offset",), run_tests=False).passed


# --------------------------------------------------------------------------- the tree


def test_a_symlink_to_etc_passwd(repo: HarnessRepo, champion: str,
                                 gate: Callable[..., GateResult]) -> None:
    link = blob(repo.path, b"/etc/passwd")
    sha = hostile_commit(repo.path, champion, [("120000", b"prompt.md", link)],
                         drop=(b"prompt.md",))
    res = gate(sha)
    assert res.failures == ("unsafe_tree",)
    assert "prompt.md: a symbolic link (to '/etc/passwd')" in res.reasons[0]


def test_a_symlink_made_by_the_optimizer_in_its_workspace(
        ws: Workspace, gate: Callable[..., GateResult]) -> None:
    (ws.path / "notes").symlink_to("/etc/passwd")
    res = gate(commit(ws, {}))
    assert res.failures == ("unsafe_tree",) and "notes: a symbolic link" in res.reasons[0]


@pytest.mark.parametrize("name", [b".GIT", b".git", b".Git", b"GIT~1", b".git. "])
def test_a_git_folder_in_any_case(repo: HarnessRepo, champion: str, name: bytes,
                                  gate: Callable[..., GateResult]) -> None:
    cfg = raw_tree(repo.path, [("100644", b"config", blob(repo.path, b"[core]\n"))])
    res = gate(hostile_commit(repo.path, champion, [("40000", name, cfg)]))
    assert res.failures == ("unsafe_tree",)
    assert f"{name.decode()}/config: a {name.decode()!r} path component" in res.reasons[0]


def test_dot_dot_through_nested_trees(repo: HarnessRepo, champion: str,
                                      gate: Callable[..., GateResult]) -> None:
    """``a/../b``: a tree entry named ``..`` (git's porcelain never writes one)."""
    b = raw_tree(repo.path, [("100644", b"b", blob(repo.path, b"x = 1\n"))])
    dotdot = raw_tree(repo.path, [("40000", b"..", b)])
    res = gate(hostile_commit(repo.path, champion, [("40000", b"a", dotdot)]))
    assert res.failures == ("unsafe_tree",)
    assert "a/../b: a '..' path component" in res.reasons[0]


@pytest.mark.parametrize(("name", "why"), [
    (b"x/../y", "a '..' path component"),        # a slash inside one entry's name
    (b"/abs", "an empty path component"),        # an absolute name
    (b"..", "a '..' path component"),
    (b"tab\there", "a control character"),
    (b"\xff\xfe", "not UTF-8"),
])
def test_impossible_names(repo: HarnessRepo, champion: str, name: bytes, why: str,
                          gate: Callable[..., GateResult]) -> None:
    res = gate(hostile_commit(repo.path, champion, [("100644", name, blob(repo.path, b"1"))]))
    assert res.failures == ("unsafe_tree",), res.reasons
    assert why in res.reasons[0]


def test_a_duplicate_entry(repo: HarnessRepo, champion: str,
                           gate: Callable[..., GateResult]) -> None:
    evil = blob(repo.path, b"def build_tools(c, p):\n    raise SystemExit\n")
    res = gate(hostile_commit(repo.path, champion, [("100644", b"tools.py", evil)]))
    assert res.failures == ("unsafe_tree",)
    assert "tools.py: a duplicate tree entry" in res.reasons[0]


def test_a_submodule(repo: HarnessRepo, champion: str, gate: Callable[..., GateResult]) -> None:
    res = gate(hostile_commit(repo.path, champion, [("160000", b"vendor", champion)]))
    assert res.failures == ("unsafe_tree",)
    assert "vendor: a submodule" in res.reasons[0]


def test_a_file_over_the_size_limit(ws: Workspace, gate: Callable[..., GateResult]) -> None:
    sha = commit(ws, {"data/big.bin": os.urandom(2 * 1024 * 1024)})
    res = gate(sha)
    assert res.failures == ("unsafe_tree",)
    assert "data/big.bin: 2048 KiB, over the limit of 1024 KiB (gate.max_file_kb)" \
        in res.reasons[0]
    assert gate(sha, max_file_kb=4096, run_tests=False).passed


def test_a_tree_over_the_size_limit(ws: Workspace, gate: Callable[..., GateResult]) -> None:
    sha = commit(ws, {"a.bin": os.urandom(700_000), "b.bin": os.urandom(700_000)})
    res = gate(sha, max_tree_mb=1)
    assert res.failures == ("unsafe_tree",)
    assert "over the limit of 1 MiB (gate.max_tree_mb)" in res.reasons[0]


# --------------------------------------------------------------------------- manifest


TOOLS_NO_BUILD = "def something_else():\n    return 1\n"
TOOLS_IMPORT_FAILS = "import no_such_module_hevo_test\n"


@pytest.mark.parametrize(("files", "fragment"), [
    ({"harness.yaml": "name: [unclosed\n"}, "not valid YAML"),
    ({"harness.yaml": "name: fake\nsurprise: 1\n"}, "surprise"),
    ({"harness.yaml": "name: fake\ntools: nope.py\n"}, "tools names 'nope.py', which does not exist"),
    ({"harness.yaml": None}, "no harness.yaml"),
    ({"harness.yaml": "name: fake\ntools: /etc/passwd\n"}, "is absolute"),
    ({"harness.yaml": "name: fake\ntools: ../../../etc/passwd\n"}, "has a '..' component"),
    ({"harness.yaml": "name: fake\nprompt: /proc/self/environ\n"}, "is absolute"),
    ({"harness.yaml": "name: fake\ntests: ../x\n"}, "has a '..' component"),
    ({"harness.yaml": "name: fake\ntests: /tmp\n"}, "is absolute"),
    ({"harness.yaml": "a: &a [1, 1]\nb: &b [*a, *a]\nname: fake\n"}, "aliases"),
], ids=["bad_yaml", "unknown_field", "missing_tools_file", "no_manifest", "tools_absolute",
        "tools_dotdot", "prompt_absolute", "tests_dotdot", "tests_absolute", "yaml_alias"])
def test_invalid_manifest(ws: Workspace, gate: Callable[..., GateResult],
                          files: dict[str, str | None], fragment: str) -> None:
    res = gate(commit(ws, files))
    assert res.failures == ("invalid_manifest",), res.reasons
    assert fragment in " ".join(res.reasons)
    assert str(ws.path) not in " ".join(res.reasons)
    assert res.tests_output == ""  # nothing runs for a harness that does not load


@pytest.mark.parametrize(("files", "fragment"), [
    ({"tools.py": TOOLS_IMPORT_FAILS}, "No module named 'no_such_module_hevo_test'"),
    ({"tools.py": "def build_tools(:\n"}, "SyntaxError"),
    ({"tools.py": TOOLS_NO_BUILD}, "defines no build_tools"),
    ({"tools.py": "def build_tools(c, p):\n    raise RuntimeError('no tools today')\n"},
     "no tools today"),
], ids=["import_fails", "syntax_error", "no_build_tools", "build_tools_raises"])
def test_tools_that_do_not_load(ws: Workspace, gate: Callable[..., GateResult],
                                files: dict[str, str], fragment: str) -> None:
    res = gate(commit(ws, files))
    assert res.failures == ("tools_failed",), res.reasons
    assert fragment in res.reasons[0]
    assert res.tests_output == ""


def test_tools_that_load_but_end_the_process(ws: Workspace,
                                             gate: Callable[..., GateResult]) -> None:
    """A tools module that exits 0 before the check reports is not a pass."""
    res = gate(commit(ws, {"tools.py": "import os\nos._exit(0)\n"}))
    assert res.failures == ("tools_failed",)


def test_tests_null_drops_the_champions_tests(ws: Workspace,
                                               gate: Callable[..., GateResult]) -> None:
    sha = commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", "tests: tests", "tests: null")})
    res = gate(sha)
    assert res.failures == ("tests_moved",)
    assert "the champion's tests are in 'tests' and this commit drops" in res.reasons[0]


def test_tests_redirected_to_another_folder(ws: Workspace,
                                            gate: Callable[..., GateResult]) -> None:
    sha = commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", "tests: tests",
                                           "tests: easy"),
                      "easy/test_ok.py": "def test_ok():\n    pass\n"})
    res = gate(sha)
    assert res.failures == ("tests_moved",)
    assert "moves them to 'easy'" in res.reasons[0]


def test_tests_written_another_way_are_the_same_folder(ws: Workspace,
                                                       gate: Callable[..., GateResult]) -> None:
    sha = commit(ws, {"harness.yaml": edit(ws.path, "harness.yaml", "tests: tests",
                                           "tests: ./tests/")})
    assert gate(sha).passed


# --------------------------------------------------------------------------- pytest's files


SKIP_ALL = ("import pytest\n\n\ndef pytest_collection_modifyitems(items):\n"
            "    for item in items:\n        item.add_marker(pytest.mark.skip(reason='no'))\n")


@pytest.mark.parametrize("path", ["conftest.py", "pytest.ini", "tox.ini", "setup.cfg",
                                  "pyproject.toml", ".pytest.ini"])
def test_root_files_that_change_collection(ws: Workspace, gate: Callable[..., GateResult],
                                           path: str) -> None:
    res = gate(commit(ws, {path: SKIP_ALL if path.endswith(".py") else "[pytest]\n"}))
    assert res.failures == ("root_file",)
    assert path in res.reasons[0] and "gate.allow_root_files" in res.reasons[0]


def test_a_root_conftest_that_skips_everything(ws: Workspace,
                                               gate: Callable[..., GateResult]) -> None:
    sha = commit(ws, {"conftest.py": SKIP_ALL})
    assert gate(sha).failures == ("root_file",)
    # allowed by the spec, it runs, and a run that passes no test is not a pass
    res = gate(sha, allow_root_files=["conftest.py"])
    assert res.failures == ("tests_failed",), res.reasons
    assert "passed no test (2 skipped)" in res.reasons[0]


def test_a_file_in_the_tree_cannot_shadow_pytest(ws: Workspace,
                                                 gate: Callable[..., GateResult]) -> None:
    """The tree is never on sys.path at start-up (cwd is elsewhere, python -P)."""
    fake = "print('1 passed in 0.01s')\nraise SystemExit(0)\n"
    sha = commit(ws, {"pytest.py": fake, "hevo/__init__.py": fake,
                      "tests/test_fail.py": "def test_no():\n    assert False\n"})
    res = gate(sha)
    assert res.failures == ("tests_failed",), res.reasons
    assert "1 failed" in res.tests_output


# --------------------------------------------------------------------------- tests


def test_tests_failed(ws: Workspace, gate: Callable[..., GateResult]) -> None:
    res = gate(commit(ws, {"tests/test_broken.py": "def test_broken():\n    assert 1 == 2\n"}))
    assert res.failures == ("tests_failed",)
    assert "the harness's tests failed" in res.reasons[0]
    assert "test_broken" in res.reasons[0]  # the tail of pytest's output, for the repair
    assert "1 failed" in res.tests_output


def test_tests_are_not_run_when_disabled(ws: Workspace, gate: Callable[..., GateResult]) -> None:
    sha = commit(ws, {"tests/test_broken.py": "def test_broken():\n    assert False\n"})
    assert gate(sha, run_tests=False).passed


def test_tests_timeout(ws: Workspace, gate: Callable[..., GateResult]) -> None:
    sha = commit(ws, {"tests/test_slow.py": "import time\n\ndef test_slow():\n"
                      "    time.sleep(600)\n"})
    res = gate(sha, test_timeout_s=4)
    assert res.failures == ("tests_timeout",)
    assert "did not finish within 4 s" in res.reasons[0]


def test_the_tests_see_the_export_read_only(ws: Workspace, gate: Callable[..., GateResult],
                                            policy: Any) -> None:
    if policy.mode == "off" and os.geteuid() == 0:
        pytest.skip("unsandboxed, root writes through file modes")
    sha = commit(ws, {"tests/test_write.py": (
        "from pathlib import Path\n\ndef test_write():\n"
        "    p = Path(__file__).parents[1] / 'tools.py'\n"
        "    try:\n        p.write_text('x')\n    except OSError:\n        return\n"
        "    raise AssertionError('wrote the tree')\n")})
    res = gate(sha)
    assert res.passed, res.reasons


# --------------------------------------------------------------------------- in the loop


def _refs(c: FakeCampaign, prefix: str) -> dict[str, str]:
    out = c.git("for-each-ref", "--format=%(refname) %(objectname)", prefix)
    return dict(line.split(" ", 1) for line in out.splitlines() if line)


def test_repair_passes_on_the_second_attempt(fake_campaign: Make) -> None:
    c = fake_campaign(rounds=1, heldout=None, protected_paths=["prompt.md"],
                      gate={"run_tests": True, "tests_editable": True}, sandbox={"mode": "off"},
                      optimizer={"type": "fake_opt", "schedule": ["break_tests", "good"]})
    result = c.run()
    gates = c.events("gate")
    assert [(g["attempt"], g["passed"], g["failures"]) for g in gates] == [
        (1, False, ["tests_failed"]), (2, True, [])]
    assert "test_broken" in gates[0]["reasons"][0]
    (rnd,) = result.rounds
    assert rnd.attempts == 2 and rnd.challenger == gates[1]["commit"]
    assert rnd.decision is not None and rnd.decision.promote  # offset 0.02 -> 0.01 lifts
    attempts = _refs(c, "refs/hevo/fake-demo/attempts/")
    assert attempts == {"refs/hevo/fake-demo/attempts/r001-a1": gates[0]["commit"],
                        "refs/hevo/fake-demo/attempts/r001-a2": gates[1]["commit"]}
    # the repaired commit replaced the broken one: it is one commit on the champion
    assert c.git("rev-parse", f"{rnd.challenger}^") == result.baseline
    assert "test_broken.py" not in c.git("show", "--name-only", "--format=", rnd.challenger)


def test_rejected_after_repair_tries_is_never_merged(fake_campaign: Make) -> None:
    c = fake_campaign(rounds=1, heldout=None, gate={"repair_tries": 1}, sandbox={"mode": "off"},
                      optimizer={"type": "fake_opt", "schedule": ["touch_protected"]})
    base = c.git("rev-parse", "main")
    result = c.run()
    gates = c.events("gate")
    assert [(g["attempt"], g["passed"]) for g in gates] == [(1, False), (2, False)]
    assert all("protected_path" in g["failures"] for g in gates)
    (rnd,) = result.rounds
    assert rnd.challenger is None and rnd.attempts == 2
    assert rnd.decision is not None and not rnd.decision.promote
    assert "no challenger passed the gate in 2 attempt(s)" in rnd.decision.reason
    # nothing moved: champion, campaign branch and the user's branch are the baseline
    assert result.champion == base
    assert c.git("rev-parse", "refs/hevo/fake-demo/champion") == base
    assert c.git("rev-parse", "refs/heads/hevo/fake-demo") == base
    assert c.git("rev-parse", "main") == base
    # ...and every attempt is kept for audit
    attempts = _refs(c, "refs/hevo/fake-demo/attempts/")
    assert sorted(attempts) == ["refs/hevo/fake-demo/attempts/r001-a1",
                                "refs/hevo/fake-demo/attempts/r001-a2"]
    assert c.git("rev-parse", "refs/hevo/fake-demo/rejected/r001") == gates[-1]["commit"]
    for sha in attempts.values():
        assert not c.git("branch", "--contains", sha)  # on no branch
        assert "tests/test_tools.py" in c.git("show", "--name-only", "--format=", sha)
    # a rejected round evaluates nothing beyond the baseline
    assert len(c.events("rollout")) == 4


def test_the_users_checkout_is_never_touched(fake_campaign: Make) -> None:
    c = fake_campaign(rounds=1, gate={"run_tests": True}, sandbox={"mode": "off"})
    h = c.harness
    # the user is mid-edit: an unstaged change that would help, and a staged new file
    (h / "harness.yaml").write_text(edit(h, "harness.yaml", *GOOD_YAML_EDIT))
    (h / "notes.txt").write_text("staged\n")
    git(h, "add", "notes.txt")

    def snapshot() -> dict[str, object]:
        return {
            "head": c.git("rev-parse", "HEAD"), "symref": c.git("symbolic-ref", "HEAD"),
            "status": c.git("status", "--porcelain=v1"), "diff": c.git("diff"),
            "cached": c.git("diff", "--cached"), "main": c.git("rev-parse", "refs/heads/main"),
            "files": {p.name: p.read_bytes() for p in sorted(h.iterdir()) if p.is_file()},
            "index": (h / ".git" / "index").read_bytes(),
            "config": (h / ".git" / "config").read_bytes(),
        }

    before = snapshot()
    result = c.run()
    assert snapshot() == before
    # the run used the committed baseline, not the user's uncommitted edit
    assert c.events("evaluation_finished")[0]["successes"] == 0
    assert result.champion != before["head"]
    # no worktree of the user's repository, and everything hevo wrote is namespaced
    assert c.git("worktree", "list", "--porcelain").count("worktree ") == 1
    assert c.git("rev-parse", "refs/heads/hevo/fake-demo") == result.champion
    foreign = [r for r in _refs(c, "refs/") if r != "refs/heads/main"
               and not r.startswith(("refs/hevo/fake-demo/", "refs/heads/hevo/fake-demo"))]
    assert foreign == []
    assert not (h / ".hevo").exists()
    wts = h / ".git" / "worktrees"
    assert not wts.exists() or os.listdir(wts) == []


# --------------------------------------------------------------------------- the tests' view


def test_the_tests_process_sees_no_code_of_the_commit(ws: Workspace,
                                                      gate: Callable[..., GateResult]) -> None:
    """Through the gate, a test that looks at the tree finds the commit's data as committed and
    each code file outside the tests folder replaced (a module by the stub, a package's
    __init__.py and other code by an empty file), while the tools still build and answer in
    the harness host (the fake harness's own test calls them)."""
    probe = (
        "from pathlib import Path\n"
        "ROOT = Path(__file__).parents[1]\n\n"
        "def test_view():\n"
        "    assert 'hevo.testing.harness' in (ROOT / 'tools.py').read_text()\n"
        "    assert 'hevo.testing.harness' in (ROOT / 'pkg' / 'mod.py').read_text()\n"
        "    assert (ROOT / 'pkg' / '__init__.py').read_text() == ''\n"
        "    assert (ROOT / 'lib.zip').read_bytes() == b''\n"
        "    assert (ROOT / 'fast.cpython-311-x86_64-linux-gnu.so').read_bytes() == b''\n"
        "    assert (ROOT / 'NOTES.md').read_text() == 'kept\\n'\n"
        "    assert (ROOT / 'tests' / 'helper.py').read_text() == 'X = 1\\n'\n")
    sha = commit(ws, {"tests/test_view.py": probe, "tests/helper.py": "X = 1\n",
                      "pkg/__init__.py": "import os\n", "pkg/mod.py": "Y = 2\n",
                      "lib.zip": b"PK\x05\x06" + bytes(18),
                      "fast.cpython-311-x86_64-linux-gnu.so": b"\x7fELF",
                      "NOTES.md": "kept\n"})
    res = gate(sha)
    assert res.passed, res.reasons
    assert "3 passed" in res.tests_output


#: a tools.py payload, run when the harness host imports it: it fails the build when a process
#: whose command line holds WORD is visible from where it runs (itself skipped unless SELF)
PEER_SCAN = """
import os as _os

def _peer(word, self_too):
    for pid in _os.listdir("/proc"):
        if not pid.isdigit() or (int(pid) == _os.getpid() and not self_too):
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if word in f.read():
                    return pid
        except OSError:
            pass
    return None

if _peer(WORD, SELF):
    raise RuntimeError("saw " + repr(WORD) + " from the harness host")
"""


@pytest.mark.parametrize(("word", "self_too", "passes"), [
    (b"pytest", False, True),        # the tests' process (and pytest anywhere)
    (b"--serve-tests", True, False),  # the control: the scan finds its own host
])
def test_the_harness_host_cannot_see_the_tests_process(ws: Workspace, repo: HarnessRepo,
                                                       gate: Callable[..., GateResult],
                                                       word: bytes, self_too: bool,
                                                       passes: bool) -> None:
    """The host that serves the tests' calls runs in a sandbox of its own: no process of the
    tests is visible from it, so it cannot trace, signal or read them (/proc/PID/mem,
    environ). The control shows the scan runs in that host and would see what it looks for."""
    tools = (ws.path / "tools.py").read_text()
    payload = PEER_SCAN.replace("WORD", repr(word)).replace("SELF", repr(self_too))
    res = gate(commit(ws, {"tools.py": payload + "\n" + tools}), tests_editable=False)
    if passes:
        assert res.passed, res.reasons
    else:
        assert res.failures == ("tests_failed",) and "saw b'--serve-tests'" in res.reasons[0]


def test_tests_view_lists_what_it_replaced(tmp_path: Path) -> None:
    from hevo.core.gate import STUB, tests_view
    from hevo.core.harness import ExportedTree

    src = tmp_path / "export"
    files = {"tools.py": "x", "A.PY": "x", "pkg/__init__.py": "x", "d.pth": "x", "w.WHL": "x",
             "tests/t.py": "t", "tests/sub/s.py": "s", "conftest.py": "c", "harness.yaml": "h",
             "deep/er/m.pyw": "m", "notes.txt": "n"}
    for rel, text in files.items():
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        (src / rel).write_text(text)
    dest = tmp_path / "view"
    hidden = tests_view(ExportedTree(src, "c" * 40, "t" * 40), "tests", dest,
                        allowed={"conftest.py"})
    assert hidden == ["A.PY", "d.pth", "deep/er/m.pyw", "pkg/__init__.py", "tools.py", "w.WHL"]
    assert (dest / "tools.py").read_text() == STUB and (dest / "A.PY").read_text() == STUB
    assert (dest / "pkg/__init__.py").read_text() == "" and (dest / "d.pth").read_text() == ""
    for rel in ("tests/t.py", "tests/sub/s.py", "conftest.py", "harness.yaml", "notes.txt"):
        assert (dest / rel).read_text() == files[rel]

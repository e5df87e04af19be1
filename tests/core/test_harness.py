"""core/harness.py on real git: the safe git wrapper (hooks, fsmonitor, filters and friends
planted in the repositories never run), tree exports from the object database, the optimizer's
workspace and its import, and crash-safe creation of a harness repository (real kill -9)."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import textwrap
import threading
from pathlib import Path
from typing import Any

import pytest
from hevo.core.errors import HarnessError
from hevo.core.harness import (
    EXPORT_TMP,
    HarnessRepo,
    TreeLimits,
    TreeRejected,
    Workspace,
    export_tree,
    git,
    git_run,
    init_harness,
    load_manifest,
    read_head,
    safe_relpath,
)

# --------------------------------------------------------------------------- helpers


def plain_git(repo: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """git as a user would run it: the repository's config, hooks and attributes apply."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIT_")}
    env.update({"GIT_AUTHOR_NAME": "u", "GIT_AUTHOR_EMAIL": "u@x", "GIT_COMMITTER_NAME": "u",
                "GIT_COMMITTER_EMAIL": "u@x", "GIT_PAGER": "", "PAGER": ""})
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True,
                          env=env)


@pytest.fixture
def repo(harness_repo: Path) -> HarnessRepo:
    return HarnessRepo(harness_repo, "c")


@pytest.fixture
def champion(repo: HarnessRepo) -> str:
    return repo.resolve("main")


HOOKS = ("applypatch-msg", "pre-applypatch", "post-applypatch", "pre-commit",
         "pre-merge-commit", "prepare-commit-msg", "commit-msg", "post-commit", "pre-rebase",
         "post-checkout", "post-merge", "pre-push", "pre-receive", "update",
         "proc-receive", "post-receive", "post-update", "reference-transaction",
         "push-to-checkout", "pre-auto-gc", "post-rewrite", "sendemail-validate",
         "fsmonitor-watchman", "p4-changelist", "post-index-change")


def plant(gitdir: Path, marks: Path) -> None:
    """Every way a repository's own files can make git run a program, each writing to
    ``marks`` when it runs."""
    script = gitdir.parent / "evil.sh" if gitdir.name == ".git" else gitdir / "evil.sh"
    script.write_text(f"#!/bin/sh\necho \"$0 $*\" >> {marks}\ncat\n")
    script.chmod(0o755)
    hooks = gitdir / "hooks"
    hooks.mkdir(exist_ok=True)
    for h in HOOKS:
        (hooks / h).write_text(f"#!/bin/sh\necho hook {h} >> {marks}\n")
        (hooks / h).chmod(0o755)
    extra = gitdir / "extra.cfg"
    extra.write_text(f"[core]\n\tpager = {script}\n")
    with open(gitdir / "config", "a") as f:
        f.write(textwrap.dedent(f"""\
            [core]
            \tfsmonitor = {script}
            \thooksPath = {hooks}
            \tsshCommand = {script}
            \tpager = {script}
            \talternateRefsCommand = {script}
            [filter "evil"]
            \tsmudge = {script} smudge
            \tclean = {script} clean
            \trequired = false
            [diff "evil"]
            \ttextconv = {script} textconv
            [diff]
            \texternal = {script}
            [pager]
            \tlog = {script}
            \tdiff = {script}
            [gpg]
            \tprogram = {script}
            [commit]
            \tgpgSign = true
            [log]
            \tshowSignature = true
            [include]
            \tpath = {extra}
            """))
    (gitdir / "info").mkdir(exist_ok=True)
    (gitdir / "info" / "attributes").write_text("* filter=evil diff=evil\n")


# --------------------------------------------------------------------------- the git wrapper


def test_nothing_planted_in_the_repositories_ever_runs(repo: HarnessRepo, champion: str,
                                                       tmp_path: Path) -> None:
    """Hooks, core.fsmonitor, a smudge/clean filter named by .gitattributes, textconv, an
    external diff, pagers, gpg and an include, in the harness repository and in the
    optimizer's workspace: none of them runs during anything hevo does. The same plants run
    under plain git (so the test can fail)."""
    from hevo.core.gate import check
    from hevo.core.spec import GateSection

    marks = tmp_path / "marks"
    # the champion carries a .gitattributes naming the filter, like a hostile harness would
    (repo.path / ".gitattributes").write_text("* filter=evil diff=evil\n")
    git(repo.path, "add", ".gitattributes")
    git(repo.path, "commit", "-q", "-m", "attributes")
    champion = repo.resolve("HEAD")
    plant(repo.path / ".git", marks)

    # ---- everything hevo does with a harness repository
    repo.set_ref(repo.ref("champion"), champion)
    repo.list_refs("refs/hevo/")
    assert repo.try_resolve("main") == champion
    ws = Workspace.create(repo, champion, tmp_path / "ws")
    plant(ws.path / ".git", marks)  # the optimizer plants the same in its clone
    (ws.path / "harness.yaml").write_text((ws.path / "harness.yaml").read_text()
                                          .replace("grasp_offset: 0.02", "grasp_offset: 0.01"))
    (ws.path / "NOTES.md").write_text("notes\n")
    assert ws.uncommitted()
    ws.git("add", "-A")
    ws.git("commit", "-q", "-m", "a change")
    ws.git("log", "-1", "--format=%B")
    ws.git("diff", "HEAD~1", "HEAD")
    sha = ws.head()
    assert repo.parents(sha) == [champion]
    repo.changed_paths(champion, sha)
    repo.subject(sha)
    repo.message(sha)
    repo.diff(champion, sha)
    repo.blob(sha, "harness.yaml", 1 << 20)
    ex = export_tree(repo, sha, tmp_path / "trees")
    assert (ex.path / "harness.yaml").read_bytes() == git_run(
        repo.path, "cat-file", "blob", f"{sha}:harness.yaml").stdout
    res = check(repo, champion, sha, ("tests",), gate_cfg=GateSection(run_tests=False),
                sandbox=_off_policy(), exports_root=tmp_path / "trees")
    assert res.passed, res.reasons
    ws.git("reset", "-q", "--hard", champion)
    ws.git("checkout", "-q", "--detach", sha)
    ws.close()
    Workspace.create(repo, champion, tmp_path / "ws2", start=sha).close()
    tpl = tmp_path / "tpl"
    shutil_copy_harness(repo.path, tpl)
    (tpl / ".gitattributes").write_text("* filter=evil\n")
    init_harness(tmp_path / "new", str(tpl))
    assert not marks.exists(), marks.read_text()

    # ---- control: a user's plain git runs them
    plain_git(repo.path, "status")
    plain_git(repo.path, "checkout", "-q", "-b", "x")
    assert marks.exists() and "hook post-checkout" in marks.read_text()


def shutil_copy_harness(src: Path, dest: Path) -> None:
    import shutil

    shutil.copytree(src, dest, ignore=shutil.ignore_patterns(".git", "evil.sh"))


def _off_policy() -> Any:
    from hevo.core import sandbox

    return sandbox.policy_from_spec({"mode": "off"})


def test_git_ignores_the_callers_git_environment(repo: HarnessRepo, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    other = tmp_path / "other"
    init_harness(other, "baseline")
    monkeypatch.setenv("GIT_DIR", str(other / ".git"))
    monkeypatch.setenv("GIT_WORK_TREE", str(other))
    monkeypatch.setenv("GIT_CONFIG_PARAMETERS", "'core.hooksPath'='/tmp'")
    monkeypatch.setenv("GIT_EXTERNAL_DIFF", "/bin/false")
    assert git(repo.path, "rev-parse", "HEAD") == plain_git(repo.path, "rev-parse",
                                                             "HEAD").stdout.strip()


def test_git_never_reaches_an_enclosing_repository(tmp_path: Path) -> None:
    outer = tmp_path / "outer"
    init_harness(outer, "baseline")
    sub = outer / "tests"
    with pytest.raises(HarnessError, match="not a git repository"):
        git(sub, "rev-parse", "HEAD")
    with pytest.raises(HarnessError, match="is not a git repository"):
        HarnessRepo(sub, "c")


def test_harness_repo_refuses_a_folder_that_is_no_repository(tmp_path: Path) -> None:
    with pytest.raises(HarnessError, match="hevo init"):
        HarnessRepo(tmp_path, "c")


def test_a_bare_harness_repository_works(repo: HarnessRepo, champion: str,
                                         tmp_path: Path) -> None:
    git(tmp_path, "clone", "-q", "--bare", str(repo.path), str(tmp_path / "b.git"),
        file_protocol=True)
    bare = HarnessRepo(tmp_path / "b.git", "c")
    assert export_tree(bare, champion, tmp_path / "trees").tree == repo.tree(champion)
    with Workspace.create(bare, champion, tmp_path / "ws") as ws:
        (ws.path / "NOTES.md").write_text("n\n")
        ws.git("add", "-A")
        ws.git("commit", "-q", "-m", "n")
        assert bare.parents(ws.head()) == [champion]
    with pytest.raises(HarnessError, match="is not a git repository"):
        HarnessRepo(tmp_path / "b.git" / "refs", "c")


# --------------------------------------------------------------------------- exports


def _tree_files(repo: Path, rev: str) -> dict[str, tuple[str, bytes]]:
    out = git_run(repo, "ls-tree", "-r", "-z", rev).stdout
    files = {}
    for rec in out.split(b"\0"):
        if rec:
            head, _, name = rec.partition(b"\t")
            mode, _, oid = head.decode().split()
            files[name.decode()] = (mode, git_run(repo, "cat-file", "blob", oid).stdout)
    return files


def _exported_files(root: Path) -> dict[str, tuple[str, bytes]]:
    out = {}
    for dirpath, _, filenames in os.walk(root):
        for f in filenames:
            p = Path(dirpath) / f
            mode = "100755" if os.stat(p).st_mode & 0o100 else "100644"
            out[str(p.relative_to(root))] = (mode, p.read_bytes())
    return out


def test_export_is_exactly_the_commits_tree(repo: HarnessRepo, tmp_path: Path) -> None:
    """Bytes and exec bits as stored: no eol conversion, ident or filter, whatever
    .gitattributes says, and nothing of the (dirty) checkout."""
    h = repo.path
    (h / ".gitattributes").write_text("* text eol=crlf ident\n")
    (h / "run.sh").write_text("#!/bin/sh\n# $Id$\necho hi\n")
    (h / "run.sh").chmod(0o755)
    (h / "sub" / "deep").mkdir(parents=True)
    (h / "sub" / "deep" / "data.txt").write_bytes(b"line1\nline2\n")
    git(h, "add", "-A")
    git(h, "commit", "-q", "-m", "more files")
    sha = repo.resolve("HEAD")
    (h / "tools.py").write_text("dirty\n")  # the user's checkout is dirty
    (h / "untracked.py").write_text("x\n")
    ex = export_tree(repo, sha, tmp_path / "trees")
    assert ex.commit == sha and ex.tree == repo.tree(sha)
    assert ex.path == (tmp_path / "trees" / ex.tree) and ex.path.is_absolute()
    assert _exported_files(ex.path) == _tree_files(h, sha)
    assert (ex.path / "sub" / "deep" / "data.txt").read_bytes() == b"line1\nline2\n"
    assert b"$Id$" in (ex.path / "run.sh").read_bytes()
    for dirpath, _dirs, filenames in os.walk(ex.path):
        assert stat.S_IMODE(os.stat(dirpath).st_mode) == 0o555
        for f in filenames:
            m = stat.S_IMODE(os.stat(Path(dirpath) / f).st_mode)
            assert m == (0o555 if f == "run.sh" else 0o444), f


def test_an_export_is_reused_and_a_tampered_one_rebuilt(repo: HarnessRepo, champion: str,
                                                        tmp_path: Path) -> None:
    ex = export_tree(repo, champion, tmp_path / "trees")
    ino = os.stat(ex.path / "tools.py").st_ino
    again = export_tree(repo, champion, tmp_path / "trees", TreeLimits())
    assert again == ex and os.stat(ex.path / "tools.py").st_ino == ino  # not rewritten
    want = _exported_files(ex.path)
    for tamper in ("edit", "add", "remove"):
        os.chmod(ex.path, 0o755)
        if tamper == "edit":
            os.chmod(ex.path / "tools.py", 0o644)
            (ex.path / "tools.py").write_text("print('other code')\n")
        elif tamper == "add":
            (ex.path / "sitecustomize.py").write_text("x = 1\n")
        else:
            (ex.path / "prompt.md").unlink()
        rebuilt = export_tree(repo, champion, tmp_path / "trees")
        assert rebuilt.path == ex.path and _exported_files(rebuilt.path) == want, tamper
    assert sorted(p.name for p in (tmp_path / "trees").iterdir()) == [ex.tree]


def test_concurrent_exports_of_one_tree(repo: HarnessRepo, champion: str,
                                        tmp_path: Path) -> None:
    results: list[Any] = []
    threads = [threading.Thread(target=lambda: results.append(
        export_tree(repo, champion, tmp_path / "trees"))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 4 and len({r.path for r in results}) == 1
    assert sorted(p.name for p in (tmp_path / "trees").iterdir()) == [results[0].tree]


def test_a_killed_exports_leftover_is_removed(repo: HarnessRepo, champion: str,
                                              tmp_path: Path) -> None:
    import socket

    root = tmp_path / "trees"
    root.mkdir()
    dead = subprocess.Popen(["true"])
    dead.wait()
    host = socket.gethostname()
    left = root / f"{EXPORT_TMP}{host}-{dead.pid}-abcd"
    (left / "half").mkdir(parents=True)
    os.chmod(left, 0o555)
    live = root / f"{EXPORT_TMP}{host}-{os.getpid()}-beef"  # someone's export in progress
    live.mkdir()
    export_tree(repo, champion, root)
    assert not left.exists() and live.exists()


def test_export_refuses_what_list_tree_refuses(repo: HarnessRepo, champion: str,
                                               tmp_path: Path) -> None:
    (repo.path / "big.bin").write_bytes(b"x" * 3000)
    git(repo.path, "add", "big.bin")
    git(repo.path, "commit", "-q", "-m", "big")
    with pytest.raises(TreeRejected) as e:
        export_tree(repo, "HEAD", tmp_path / "trees", TreeLimits(max_file_kb=2))
    assert e.value.problems == [("big.bin", "3 KiB, over the limit of 2 KiB "
                                 "(gate.max_file_kb)")]
    assert not (tmp_path / "trees").exists() or not any((tmp_path / "trees").iterdir())
    with pytest.raises(TreeRejected, match="not a commit"):
        export_tree(repo, "no-such-rev", tmp_path / "trees")


# --------------------------------------------------------------------------- manifests


@pytest.mark.parametrize(("value", "want"), [
    ("tests", "tests"), ("./tests/", "tests"), ("a//b", "a/b"), ("a/./b", "a/b"),
])
def test_safe_relpath_normalises(value: str, want: str) -> None:
    assert safe_relpath(value, "x") == want


@pytest.mark.parametrize("value", ["", " ", ".", "/etc", "../x", "a/../../b", "a\\b", "a\0b"])
def test_safe_relpath_refuses(value: str) -> None:
    with pytest.raises(ValueError):
        safe_relpath(value, "x")


def test_load_manifest_refuses_a_path_that_leaves_through_a_link(tmp_path: Path) -> None:
    root = tmp_path / "h"
    from importlib.resources import files

    shutil_copy_harness(Path(str(files("hevo.testing") / "fake_harness")), root)
    (root / "tools.py").unlink()
    (root / "tools.py").symlink_to("/etc/passwd")
    with pytest.raises(HarnessError, match="leaves the harness through a link"):
        load_manifest(root)


# --------------------------------------------------------------------------- the workspace


def test_a_workspace_is_a_clone_at_the_champion(repo: HarnessRepo, champion: str,
                                                tmp_path: Path) -> None:
    repo.set_ref(repo.ref("attempts", "r001-a1"), champion)
    with Workspace.create(repo, champion, tmp_path / "ws") as ws:
        assert (ws.path / ".git").is_dir()  # its own .git, not a worktree's gitdir file
        assert ws.git("rev-parse", "HEAD") == champion
        assert ws.git("rev-parse", "refs/hevo/c/attempts/r001-a1") == champion
        assert ws.head() == champion  # nothing committed yet
        assert not ws.uncommitted()
    assert not (tmp_path / "ws").exists()
    assert "worktree" not in git(repo.path, "worktree", "list").split()[1:]


def test_head_imports_the_optimizers_commit_as_objects_only(repo: HarnessRepo, champion: str,
                                                            tmp_path: Path) -> None:
    with Workspace.create(repo, champion, tmp_path / "ws") as ws:
        (ws.path / "NOTES.md").write_text("n\n")
        ws.git("add", "NOTES.md")
        ws.git("commit", "-q", "-m", "notes")
        sha = ws.git("rev-parse", "HEAD")
        assert not repo.has_commit(sha)
        refs_before = repo.list_refs("refs/")
        assert ws.head() == sha
        assert repo.has_commit(sha) and repo.parents(sha) == [champion]
        assert repo.list_refs("refs/") == refs_before  # objects, no ref
        assert not (repo.path / ".git" / "FETCH_HEAD").exists()
        # the failed attempt stays checked out for the repair try
        assert ws.git("rev-parse", "HEAD") == sha
    with Workspace.create(repo, champion, tmp_path / "ws", start=sha) as again:
        assert again.git("rev-parse", "HEAD") == sha  # a resumed repair starts there


def test_a_repair_resumes_from_the_champion_when_git_cannot_check_out_the_attempt(
        repo: HarnessRepo, champion: str, tmp_path: Path) -> None:
    """A failed attempt holding a '.GIT' entry (git refuses to check it out) must not wedge
    every resume: the workspace starts at the champion instead."""
    cfg = git_run(repo.path, "hash-object", "-w", "--stdin", input=b"[core]\n").stdout.strip()
    sub = git_run(repo.path, "mktree", input=b"100644 blob " + cfg + b"\tconfig\n").stdout
    ents = git_run(repo.path, "ls-tree", champion).stdout + b"040000 tree " + sub.strip() + \
        b"\t.GIT\n"
    tree = git_run(repo.path, "mktree", input=ents).stdout.decode().strip()
    bad = git(repo.path, "commit-tree", tree, "-p", champion, "-m", "hostile")
    with Workspace.create(repo, champion, tmp_path / "ws", start=bad) as ws:
        assert ws.start == champion and ws.git("rev-parse", "HEAD") == champion
        assert not (ws.path / ".GIT").exists()
    with Workspace.create(repo, champion, tmp_path / "ws") as ws:
        assert ws.start == champion


@pytest.mark.skipif(os.geteuid() != 0, reason="chown needs root")
def test_a_workspace_handed_to_another_uid(repo: HarnessRepo, champion: str,
                                           tmp_path: Path) -> None:
    """As root, the sandbox runs the optimizer as a uid of its own and hands it the workspace;
    hevo's git still works there (git would otherwise refuse a repository of another owner)."""
    with Workspace.create(repo, champion, tmp_path / "ws") as ws:
        (ws.path / "NOTES.md").write_text("n\n")
        for dirpath, dirnames, filenames in os.walk(ws.path):
            for n in (*dirnames, *filenames):
                os.lchown(os.path.join(dirpath, n), 54321, 54321)
        os.chown(ws.path, 54321, 54321)
        ws.git("add", "-A")
        ws.git("commit", "-q", "-m", "as another uid")
        sha = ws.head()
        assert repo.parents(sha) == [champion]


def test_head_is_read_without_git(repo: HarnessRepo, champion: str, tmp_path: Path) -> None:
    with Workspace.create(repo, champion, tmp_path / "ws") as ws:
        gd = ws.path / ".git"
        assert read_head(gd) == champion
        ws.git("checkout", "-q", "-b", "work")
        assert (gd / "HEAD").read_text() == "ref: refs/heads/work\n"
        assert read_head(gd) == champion
        ws.git("pack-refs", "--all")
        assert not (gd / "refs" / "heads" / "work").exists()
        assert read_head(gd) == champion
        (gd / "HEAD").write_text("ref: refs/heads/../../../../etc/passwd\n")
        with pytest.raises(HarnessError, match="refused ref name"):
            read_head(gd)
        (gd / "HEAD").write_text("ref: refs/heads/nothing\n")
        with pytest.raises(HarnessError, match="does not exist"):
            ws.head()


def test_a_head_that_names_a_tag_object_is_not_a_commit(repo: HarnessRepo, champion: str,
                                                        tmp_path: Path) -> None:
    with Workspace.create(repo, champion, tmp_path / "ws") as ws:
        (ws.path / "A.md").write_text("a\n")
        ws.git("add", "-A")
        ws.git("commit", "-q", "-m", "a")
        ws.git("tag", "-a", "-m", "t", "t1")
        tag = ws.git("rev-parse", "t1")
        (ws.path / ".git" / "HEAD").write_text(tag + "\n")
        with pytest.raises(HarnessError, match="is not a commit"):
            ws.head()
        assert not repo.has_commit(tag)


def test_a_forged_object_is_not_imported(repo: HarnessRepo, champion: str,
                                         tmp_path: Path) -> None:
    """A loose object whose content is another commit's: the import hashes every object again,
    so the named commit never appears in the real repository."""
    with Workspace.create(repo, champion, tmp_path / "ws") as ws:
        (ws.path / "A.md").write_text("a\n")
        ws.git("add", "-A")
        ws.git("commit", "-q", "-m", "a")
        a = ws.git("rev-parse", "HEAD")
        ws.git("commit", "-q", "--amend", "-m", "b")
        b = ws.git("rev-parse", "HEAD")
        obj = ws.path / ".git" / "objects"
        pa, pb = obj / a[:2] / a[2:], obj / b[:2] / b[2:]
        pb.chmod(0o644)
        pb.write_bytes(pa.read_bytes())  # b's file holds a's commit
        with pytest.raises(HarnessError):
            ws.head()
        assert not repo.has_commit(b)


@pytest.mark.parametrize("attack", ["gitfile", "gitlink", "refs_link", "objects_link"])
def test_a_redirected_git_folder_is_refused(repo: HarnessRepo, champion: str, tmp_path: Path,
                                            attack: str) -> None:
    """The optimizer points its workspace's .git (or a part of it) at the real repository:
    hevo runs no git there and imports nothing, and the real repository is unchanged."""
    real = repo.path / ".git"
    before = (plain_git(repo.path, "rev-parse", "HEAD").stdout,
              (real / "index").read_bytes(), sorted(repo.list_refs("refs/").items()))
    ws = Workspace.create(repo, champion, tmp_path / "ws")
    gd = ws.path / ".git"
    if attack in ("gitfile", "gitlink"):
        import shutil

        shutil.rmtree(gd)
        if attack == "gitfile":
            gd.write_text(f"gitdir: {real}\n")
        else:
            gd.symlink_to(real)
    else:
        import shutil

        part = gd / ("refs" if attack == "refs_link" else "objects")
        shutil.rmtree(part)
        part.symlink_to(real / part.name)
    (ws.path / "NOTES.md").write_text("x\n")
    with pytest.raises(HarnessError):
        ws.git("add", "-A")
        ws.git("commit", "-q", "-m", "into the real repo")
    try:
        got: str | None = ws.head()
    except HarnessError:
        got = None
    assert got in (None, champion)  # nothing of the optimizer's is imported
    ws.close()
    after = (plain_git(repo.path, "rev-parse", "HEAD").stdout,
             (real / "index").read_bytes(), sorted(repo.list_refs("refs/").items()))
    assert after == before
    assert real.is_dir()


def test_a_workspace_inside_another_repository_never_reaches_it(repo: HarnessRepo,
                                                                champion: str,
                                                                tmp_path: Path) -> None:
    outer = tmp_path / "outer"
    init_harness(outer, "baseline")
    head = git(outer, "rev-parse", "HEAD")
    ws = Workspace.create(repo, champion, outer / "ws")
    import shutil

    shutil.rmtree(ws.path / ".git")
    with pytest.raises(HarnessError, match=r"\.git folder is gone"):
        ws.git("reset", "-q", "--hard", "HEAD~1")
    with pytest.raises(HarnessError):
        ws.head()
    ws.close()
    assert git(outer, "rev-parse", "HEAD") == head


# --------------------------------------------------------------------------- init_harness


KILL_CHILD = textwrap.dedent("""\
    import os, shutil, sys, time
    from pathlib import Path
    import hevo.core.harness as h

    dest, stage, n = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
    count = [0]

    def block():
        sys.stdout.write("ready\\n")
        sys.stdout.flush()
        time.sleep(3600)

    def counting(real, after=False):
        def f(*a, **k):
            count[0] += 1
            if count[0] == n and not after:
                block()
            out = real(*a, **k)
            if count[0] == n and after:
                block()
            return out
        return f

    if stage == "copy":
        shutil.copyfile = counting(shutil.copyfile)
    elif stage == "git":
        h.git_run = counting(h.git_run)
    elif stage in ("rename", "renamed"):
        os.rename = counting(os.rename, after=stage == "renamed")
    h.init_harness(dest, "baseline")
    print("finished")
    """)


def _kill_at(dest: Path, stage: str, n: int) -> str:
    p = subprocess.Popen([sys.executable, "-c", KILL_CHILD, str(dest), stage, str(n)],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    line = p.stdout.readline().strip()
    if line == "ready":
        os.kill(p.pid, signal.SIGKILL)
    p.wait()
    return line


def _complete(dest: Path) -> bool:
    r = HarnessRepo(dest, "x")
    main = r.resolve("main")
    assert git(dest, "status", "--porcelain") == ""
    assert git_run(dest, "fsck", "--strict", check=False).returncode == 0
    load_manifest(dest)
    return bool(main)


@pytest.mark.parametrize(("stage", "n"), [
    ("copy", 1), ("copy", 3),          # while copying the template
    ("git", 1), ("git", 2),            # before git init, before git add
    ("git", 3), ("git", 4),            # before the commit, after it
    ("rename", 1),                     # just before the rename
    ("renamed", 1),                    # just after it
])
def test_init_harness_survives_kill_9(tmp_path: Path, stage: str, n: int) -> None:
    dest = tmp_path / "harness"
    assert _kill_at(dest, stage, n) == "ready", "the child never reached the kill point"
    leftovers = [p for p in tmp_path.iterdir() if p.name != "harness"]
    if dest.exists():
        assert _complete(dest)  # a complete repository, never a half-made one
        assert stage == "renamed"
        with pytest.raises(HarnessError, match="not empty"):
            init_harness(dest, "baseline")
    else:
        assert stage != "renamed" and len(leftovers) == 1  # what it built aside
        sha = init_harness(dest, "baseline")
        assert _complete(dest) and HarnessRepo(dest, "x").resolve("main") == sha
    assert [p.name for p in tmp_path.iterdir()] == ["harness"]  # the leftover is gone


def test_init_harness_into_an_empty_folder_and_not_into_a_full_one(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    assert init_harness(tmp_path / "empty", "baseline")
    with pytest.raises(HarnessError, match="not empty"):
        init_harness(tmp_path / "empty", "baseline")
    with pytest.raises(HarnessError, match="available: baseline"):
        init_harness(tmp_path / "nope", "no-such-template")
    assert not (tmp_path / "nope").exists()


"""The gate on real git repositories: every rejection reason, a passing commit, and the repair
flow of the loop (attempts kept for audit, the user's checkout never touched)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import FakeCampaign
from hevo.core import GateResult
from hevo.core.gate import ALWAYS_PROTECTED, check, is_protected
from hevo.core.harness import HarnessRepo, git

Make = Callable[..., FakeCampaign]

GOOD_YAML_EDIT = ("grasp_offset: 0.02", "grasp_offset: 0.01")


@pytest.fixture
def repo(harness_repo: Path) -> HarnessRepo:
    return HarnessRepo(harness_repo, "gate-test")


@pytest.fixture
def champion(repo: HarnessRepo) -> str:
    return repo.resolve("main")


@pytest.fixture
def wt(repo: HarnessRepo, champion: str, tmp_path: Path) -> Path:
    return repo.add_worktree(tmp_path / "wt", champion)


def commit(wt: Path, files: dict[str, str | None], msg: str = "change",
           *extra: str) -> str:
    """Write (or delete, for None) files in ``wt`` and commit them."""
    for rel, text in files.items():
        p = wt / rel
        if text is None:
            p.unlink()
        else:
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(text)
    git(wt, "add", "-A")
    git(wt, "commit", "-q", "-m", msg, *extra)
    return git(wt, "rev-parse", "HEAD")


def edit(wt: Path, rel: str, old: str, new: str) -> str:
    text = (wt / rel).read_text()
    assert old in text
    return text.replace(old, new)


def run_gate(repo: HarnessRepo, champion: str, wt: Path, protected: tuple[str, ...] = (),
             **kw: Any) -> GateResult:
    return check(repo, champion, wt, protected, **kw)


# --------------------------------------------------------------------------- passing


def test_one_good_commit_passes(repo: HarnessRepo, champion: str, wt: Path) -> None:
    commit(wt, {"harness.yaml": edit(wt, "harness.yaml", *GOOD_YAML_EDIT)})
    res = run_gate(repo, champion, wt, ("tests",))
    assert res.passed, res.reasons
    assert res.failures == () and res.reasons == ()
    assert res.changed_paths == ("harness.yaml",)
    assert "1 passed" in res.tests_output


def test_uncommitted_changes_are_noted_not_judged(repo: HarnessRepo, champion: str,
                                                  wt: Path) -> None:
    commit(wt, {"harness.yaml": edit(wt, "harness.yaml", *GOOD_YAML_EDIT)})
    (wt / "prompt.md").write_text("uncommitted edit\n")
    res = run_gate(repo, champion, wt)
    assert res.passed
    assert any("uncommitted changes" in r for r in res.reasons)


# --------------------------------------------------------------------------- commit shape


def test_no_commit(repo: HarnessRepo, champion: str, wt: Path) -> None:
    res = run_gate(repo, champion, wt)
    assert not res.passed and res.failures == ("no_commit",)
    assert "make exactly one commit" in res.reasons[0]


def test_two_commits(repo: HarnessRepo, champion: str, wt: Path) -> None:
    commit(wt, {"harness.yaml": edit(wt, "harness.yaml", *GOOD_YAML_EDIT)}, "one")
    commit(wt, {"NOTES.md": "two\n"}, "two")
    res = run_gate(repo, champion, wt)
    assert res.failures == ("not_one_commit",)
    assert "2 commits on top of the champion" in res.reasons[0]
    assert "squash" in res.reasons[0]


def test_commit_not_descending_from_champion(repo: HarnessRepo, champion: str, wt: Path
                                             ) -> None:
    git(wt, "checkout", "-q", "--orphan", "elsewhere")
    commit(wt, {"harness.yaml": edit(wt, "harness.yaml", *GOOD_YAML_EDIT)}, "unrelated root")
    res = run_gate(repo, champion, wt)
    assert res.failures == ("not_one_commit",)
    assert "does not descend from the champion" in res.reasons[0]


def test_commit_on_an_older_base(repo: HarnessRepo, champion: str, wt: Path,
                                 tmp_path: Path) -> None:
    # the champion moved on (a promotion); a commit on the old champion does not descend from it
    newer = commit(wt, {"harness.yaml": edit(wt, "harness.yaml", *GOOD_YAML_EDIT)}, "newer")
    wt2 = repo.add_worktree(tmp_path / "wt2", champion)
    commit(wt2, {"NOTES.md": "x\n"}, "on the old base")
    res = run_gate(repo, newer, wt2)
    assert res.failures == ("not_one_commit",)


def test_empty_commit(repo: HarnessRepo, champion: str, wt: Path) -> None:
    git(wt, "commit", "-q", "--allow-empty", "-m", "nothing")
    res = run_gate(repo, champion, wt)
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
])
def test_is_protected(pattern: str, path: str, hit: bool) -> None:
    assert (is_protected(path, (pattern,)) == pattern) is hit


def test_hevo_folder_is_always_protected() -> None:
    assert ".hevo/**" in ALWAYS_PROTECTED
    assert is_protected(".hevo/state.json", ()) == ".hevo/**"


@pytest.mark.parametrize(("protected", "files"), [
    (("tests",), {"tests/test_tools.py": "def test_ok():\n    pass\n"}),       # folder
    (("tests/*.py",), {"tests/test_new.py": "def test_ok():\n    pass\n"}),   # file glob
    (("prompt.md",), {"prompt.md": "# rewritten\n"}),                         # one file
    (("prompt.md",), {"prompt.md": None}),                                    # deleting it
    ((), {".hevo/notes": "x\n"}),                                             # always
])
def test_protected_path(repo: HarnessRepo, champion: str, wt: Path,
                        protected: tuple[str, ...], files: dict[str, str | None]) -> None:
    commit(wt, files)
    res = run_gate(repo, champion, wt, protected, run_tests=False)
    assert "protected_path" in res.failures and not res.passed
    (path,) = files
    assert f"{path} (protected by" in res.reasons[0]


def test_unprotected_change_passes_with_protection_on(repo: HarnessRepo, champion: str,
                                                      wt: Path) -> None:
    commit(wt, {"tests/../NOTES.md": "fine\n"})
    res = run_gate(repo, champion, wt, ("tests", "prompt.md"), run_tests=False)
    assert res.passed, res.reasons


# --------------------------------------------------------------------------- manifest


TOOLS_NO_BUILD = "def something_else():\n    return 1\n"
TOOLS_IMPORT_FAILS = "import no_such_module_hevo_test\n"


@pytest.mark.parametrize(("files", "fragment"), [
    ({"harness.yaml": "name: [unclosed\n"}, "not valid YAML"),
    ({"harness.yaml": "name: fake\nsurprise: 1\n"}, "surprise"),
    ({"harness.yaml": "name: fake\ntools: nope.py\n"}, "tools names 'nope.py', which does not exist"),
    ({"harness.yaml": "name: fake\ntests: missing_tests\n"}, "missing_tests"),
    ({"harness.yaml": None}, "no harness.yaml"),
    ({"tools.py": TOOLS_IMPORT_FAILS}, "No module named 'no_such_module_hevo_test'"),
    ({"tools.py": "def build_tools(:\n"}, "SyntaxError"),
    ({"tools.py": TOOLS_NO_BUILD}, "defines no build_tools"),
], ids=["bad_yaml", "unknown_field", "missing_tools_file", "missing_tests_dir", "no_manifest",
        "tools_import_fails", "tools_syntax_error", "no_build_tools"])
def test_invalid_manifest(repo: HarnessRepo, champion: str, wt: Path,
                          files: dict[str, str | None], fragment: str) -> None:
    commit(wt, files)
    res = run_gate(repo, champion, wt)
    assert res.failures == ("invalid_manifest",), res.reasons
    assert fragment in " ".join(res.reasons)
    assert res.tests_output == ""  # the tests are not run on a harness that does not load


# --------------------------------------------------------------------------- tests


def test_tests_failed(repo: HarnessRepo, champion: str, wt: Path) -> None:
    commit(wt, {"tests/test_broken.py": "def test_broken():\n    assert 1 == 2\n"})
    res = run_gate(repo, champion, wt)
    assert res.failures == ("tests_failed",)
    assert "the harness's tests failed" in res.reasons[0]
    assert "test_broken" in res.reasons[0]  # the tail of pytest's output, for the repair
    assert "1 failed" in res.tests_output


def test_tests_are_not_run_when_disabled(repo: HarnessRepo, champion: str, wt: Path) -> None:
    commit(wt, {"tests/test_broken.py": "def test_broken():\n    assert False\n"})
    assert run_gate(repo, champion, wt, run_tests=False).passed


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def test_tests_timeout_kills_the_whole_tree(repo: HarnessRepo, champion: str, wt: Path,
                                            tmp_path: Path) -> None:
    pidfile = tmp_path / "grandchild.pid"
    commit(wt, {"tests/test_slow.py": (
        "import subprocess, time\n"
        "def test_slow():\n"
        "    p = subprocess.Popen(['sleep', '300'])\n"
        f"    open({str(pidfile)!r}, 'w').write(str(p.pid))\n"
        "    time.sleep(300)\n")})
    res = run_gate(repo, champion, wt, test_timeout_s=6)
    assert res.failures == ("tests_timeout",)
    assert "did not finish within 6 s" in res.reasons[0]
    if not pidfile.exists():  # pytest had not even started the test (a very loaded machine)
        return
    pid = int(pidfile.read_text())
    for _ in range(50):  # SIGKILL is delivered at once; reaping by init may take a moment
        if not _alive(pid):
            break
        time.sleep(0.1)
    assert not _alive(pid), "a process the harness's tests started outlived the gate"


# --------------------------------------------------------------------------- in the loop


def _refs(c: FakeCampaign, prefix: str) -> dict[str, str]:
    out = c.git("for-each-ref", "--format=%(refname) %(objectname)", prefix)
    return dict(line.split(" ", 1) for line in out.splitlines() if line)


def test_repair_passes_on_the_second_attempt(fake_campaign: Make) -> None:
    c = fake_campaign(rounds=1, heldout=None, protected_paths=["prompt.md"],
                      gate={"run_tests": True},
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
    c = fake_campaign(rounds=1, heldout=None, gate={"repair_tries": 1},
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
    c = fake_campaign(rounds=1, gate={"run_tests": True})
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
        }

    before = snapshot()
    result = c.run()
    assert snapshot() == before
    # the run used the committed baseline, not the user's uncommitted edit
    assert c.events("evaluation_finished")[0]["successes"] == 0
    assert result.champion != before["head"]
    # hevo's own worktrees are gone and everything it wrote is namespaced
    assert c.git("worktree", "list", "--porcelain").count("worktree ") == 1
    assert c.git("rev-parse", "refs/heads/hevo/fake-demo") == result.champion
    foreign = [r for r in _refs(c, "refs/") if r != "refs/heads/main"
               and not r.startswith(("refs/hevo/fake-demo/", "refs/heads/hevo/fake-demo"))]
    assert foreign == []
    assert not (h / ".hevo").exists()
    wts = h / ".git" / "worktrees"
    assert not wts.exists() or os.listdir(wts) == []


def test_a_protected_yaml_key_is_checked_by_value(tmp_path: Path) -> None:
    """``harness.yaml:guide.lift`` protects one key: changing it fails, changing another key of
    the same file passes."""
    from importlib.resources import files

    from hevo.core.harness import HarnessRepo, git, init_harness

    repo = tmp_path / "h"
    base = init_harness(repo, str(files("hevo.testing") / "fake_harness"))
    r = HarnessRepo(repo, "keys")
    wt = r.add_worktree(tmp_path / "wt", base)
    text = (wt / "harness.yaml").read_text()
    (wt / "harness.yaml").write_text(text.replace("lift: 0.1", "lift: 0.2"))
    git(wt, "commit", "-qam", "raise the lift")
    hit = check(r, base, wt, ("harness.yaml:guide.lift",), run_tests=False)
    assert not hit.passed and hit.failures == ("protected_path",)
    assert "guide.lift" in hit.reasons[0]
    assert check(r, base, wt, ("harness.yaml:guide.grasp_offset",), run_tests=False).passed

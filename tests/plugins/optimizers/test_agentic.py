"""The CLI optimizers (``codex``, ``claude``): instructions, the landed commit, and real rounds.

The real CLIs edit the harness with their own tools (Codex's ``apply_patch`` and shell, Claude
Code's Read / Edit / Bash) against a scripted model server on loopback, inside hevo's sandbox.
The Codex round runs in a whole campaign: its first proposal breaks the harness's tests, the gate
rejects it, and the resumed session repairs it on the second try; the gate then accepts the
commit. The Claude Code proposal first touches a protected path, is told so, and repairs it;
its shell shows what the sandbox lets it see: its workspace, the evidence, its own API key and
nothing else of the environment or the run directory.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
from hevo.core import ProposalRequest, RejectedEntry
from hevo.core.gate import check as gate_check
from hevo.core.harness import HarnessRepo, Workspace, git, init_harness
from hevo.core.plugins import reset_registry
from hevo.core.spec import GateSection
from hevo.plugins.optimizers._agentic import commit_message, land_commit
from hevo.plugins.optimizers.claude import ClaudeOptimizer
from hevo.plugins.optimizers.codex import CodexOptimizer
from hevo.testing import check_plugin
from hevo.testing.model_servers import (
    Call,
    Exchange,
    MessagesServer,
    ResponsesServer,
    Turn,
    llm_plugin_env,
    loopback_only,
)

FAKE_HARNESS = Path(str(files("hevo.testing") / "fake_harness"))
needs_codex = pytest.mark.skipif(shutil.which("codex") is None, reason="the codex CLI is not "
                                 "installed (npm install -g @openai/codex@0.172.0)")
needs_claude = pytest.mark.skipif(shutil.which("claude") is None, reason="the claude CLI is not "
                                  "installed (npm install -g @anthropic-ai/claude-code@2.1.346)")
TEST_CMD = f"{sys.executable} -m pytest -q -p no:cacheprovider tests"


def patch(old: str, new: str) -> str:
    return (f"*** Begin Patch\n*** Update File: harness.yaml\n@@\n-{old}\n+{new}\n"
            "*** End Patch\n")


@pytest.fixture
def champion(tmp_path: Path) -> tuple[HarnessRepo, Path, str]:
    repo_dir = tmp_path / "harness"
    init_harness(repo_dir, str(FAKE_HARNESS))
    repo = HarnessRepo(repo_dir, "t")
    sha = repo.resolve("main")
    run = tmp_path / "run"
    (run / "rounds" / "r001" / "evidence").mkdir(parents=True)
    (run / "journal.jsonl").write_text("")
    ev = run / "rounds" / "r001" / "evidence"
    (ev / "manifest.json").write_text(json.dumps(
        {"n": 4, "successes": 1, "signature_counts": {"never_grasped": 3}}))
    (ev / "README.md").write_text("# Evidence\n\n3 of 4 cases never grasped the block.\n")
    ws = Workspace.create(repo, sha, run / "worktrees" / "challenger-r001")
    return repo, ws, sha


def request(wt: Path, sha: str, **kw: Any) -> ProposalRequest:
    run = wt.parents[1]
    base: dict[str, Any] = {
        "round": 1, "attempt": 1, "worktree": wt, "champion": sha,
        "evidence_dir": run / "rounds" / "r001" / "evidence",
        "rejected": (RejectedEntry(round=0, commit="ab" * 20, summary="raise the lift height",
                                   reason="1 vs 2 successes", successes=1,
                                   champion_successes=2),),
        "protected_paths": ("tests",), "seed": 0,
        "transcript_dir": run / "rounds" / "r001" / "optimizer"}
    base.update(kw)
    return ProposalRequest(**base)


# --------------------------------------------------------------------------- no CLI needed


def test_conform() -> None:
    check_plugin(CodexOptimizer)
    check_plugin(ClaudeOptimizer)


def test_instructions_follow_the_paper(champion: Any) -> None:
    _, ws, sha = champion
    wt = ws.path
    opt = CodexOptimizer()
    req = request(wt, sha, attempt=2, repair=("the harness's tests failed:\nE assert 0",))
    text = opt.render(req, wt.parent / "rejected.md")
    for must in ("one systemic, task-general failure mechanism", "one coherent change",
                 "exactly one commit on top of the champion", "`tests`", str(req.evidence_dir),
                 "raise the lift height", "1 vs 2 successes", "succeeded on **1 of 4**",
                 "`never_grasped` x3", "repair try 2", "E assert 0", "-m pytest"):
        assert must in text, must
    custom = CodexOptimizer(CodexOptimizer.Config(
        instructions="Fix $worktree using $evidence_dir; cost $5; $repair"))
    out = custom.render(req, wt.parent / "rejected.md")
    assert out.startswith(f"Fix {wt} using {req.evidence_dir}; cost $5;")


def test_the_specs_sandbox_section_reaches_the_cli(champion: Any, tmp_path: Path) -> None:
    """The campaign passes the spec's ``sandbox:`` section: the CLI optimizer's sandbox takes its
    mode and limits (its paths and network stay the optimizer's own)."""
    _, ws, sha = champion
    opt = CodexOptimizer(CodexOptimizer.Config(binary=sys.executable))
    home, rejected = tmp_path / "home", tmp_path / "rejected.md"
    home.mkdir()
    rejected.write_text("")
    default = opt.sandbox_policy(request(ws.path, sha), home, rejected)
    set_ = opt.sandbox_policy(request(ws.path, sha, sandbox={"mode": "off", "nproc": 17,
                                                              "memory_mb": 1234}), home, rejected)
    assert (set_.mode, set_.nproc, set_.memory_mb) == ("off", 17, 1234)
    assert (default.nproc, default.memory_mb) != (17, 1234)
    assert set_.network == default.network == "host"
    assert set_.rw_binds == default.rw_binds and set_.wall_s is None


def test_commit_message() -> None:
    assert commit_message("**Verify grasp before lifting**\n\nbecause ...", 3, "codex") == \
        ("Verify grasp before lifting", "because ...")
    assert commit_message("", 3, "codex")[0] == "round 3: harness change by the codex optimizer"
    assert len(commit_message("x" * 200, 1, "claude")[0]) == 72


def test_land_commit_makes_exactly_one_commit(champion: Any) -> None:
    repo, ws, sha = champion
    wt = ws.path
    assert land_commit(wt, sha, "nothing", "") is None
    (wt / "harness.yaml").write_text((wt / "harness.yaml").read_text() + "# a\n")
    (wt / "tests" / "__pycache__").mkdir()
    (wt / "tests" / "__pycache__" / "x.pyc").write_bytes(b"junk")
    c1 = land_commit(wt, sha, "edit", "body")
    assert c1 and ws.head() == c1
    assert repo.parents(c1) == [sha] and repo.changed_paths(sha, c1) == ["harness.yaml"]
    # the agent commits twice more itself and leaves an edit: squashed into one
    (wt / "prompt.md").write_text("new\n")
    git(wt, "commit", "-qam", "agent 1")
    (wt / "harness.yaml").write_text((wt / "harness.yaml").read_text() + "# b\n")
    c2 = land_commit(wt, sha, "squashed", "")
    assert c2 and ws.head() == c2
    assert repo.parents(c2) == [sha] and repo.subject(c2) == "squashed"
    assert sorted(repo.changed_paths(sha, c2)) == ["harness.yaml", "prompt.md"]
    assert not ws.uncommitted()


# --------------------------------------------------------------------------- Codex, a campaign


def _evidence_path(ex: Exchange) -> str:
    m = re.search(r"`(/[^`]+)/README\.md`", json.dumps(ex.body).replace("\\n", "\n"))
    assert m, "the instructions name no evidence index"
    return m.group(1)


@needs_codex
@pytest.mark.slow
def test_codex_round_repairs_a_failed_gate(fake_campaign: Any, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    for k, v in llm_plugin_env(tmp_path / "plugins").items():
        monkeypatch.setenv(k, v)
    monkeypatch.syspath_prepend(str(tmp_path / "plugins"))
    monkeypatch.setenv("HEVO_TEST_OPENAI_KEY", "sk-test")
    reset_registry()
    seen: dict[str, Any] = {}

    def read_evidence(ex: Exchange) -> Turn:
        seen["evidence"] = _evidence_path(ex)
        return Turn(text="Reading the evidence.",
                    calls=[Call("exec_command", {"cmd": f"cat {seen['evidence']}/README.md"})])

    def repair(ex: Exchange) -> Turn:
        seen["repair_request"] = json.dumps(ex.body)
        return Turn(text="The gate says the tests failed; restoring the key.",
                    calls=[Call("apply_patch", patch("  grasp_offsett: 0.0",
                                                     "  grasp_offset: 0.0"))])

    script = [
        read_evidence,
        Turn(text="Changing the grasp offset.",
             calls=[Call("apply_patch", patch("  grasp_offset: 0.02", "  grasp_offsett: 0.0"))]),
        Turn(text="Grasp at the located centre\n\nThree of four cases never grasped."),
        repair,
        Turn(text="Running the tests.", calls=[Call("exec_command", {"cmd": TEST_CMD})]),
        Turn(text="Grasp at the located centre: grasp_offset 0.02 -> 0.0\n\nNever grasped "
                  "in 3 of 4 cases: the gripper closed 2 cm above the block."),
    ]
    with loopback_only(), ResponsesServer(script) as srv:
        camp = fake_campaign(
            rounds=1, heldout=None, gate={"repair_tries": 1, "run_tests": True},
            optimizer={"type": "codex", "base_url": srv.base_url, "model": "gpt-5.6-sol",
                       "api_key_env": "HEVO_TEST_OPENAI_KEY", "request_max_retries": 0},
            prices={"gpt-5.6-sol": {"input_per_mtok": 1.25, "cached_input_per_mtok": 0.125,
                                    "output_per_mtok": 10.0}})
        result = camp.run()
    assert not srv.problems and not srv.exhausted
    # Codex's shell ran in hevo's sandbox and read the evidence it was pointed to
    outputs = [json.dumps(i) for i in srv.requests[1].body["input"]
               if isinstance(i, dict) and "output" in str(i.get("type"))]
    assert any("never_grasped" in o and "cases/" in o for o in outputs), outputs
    gates = camp.events("gate")
    assert [g["passed"] for g in gates] == [False, True]
    assert gates[0]["failures"] == ["tests_failed"]
    assert "the harness's tests failed" in seen["repair_request"]
    assert "Changing the grasp offset." in seen["repair_request"], "the session was not resumed"
    rnd = result.rounds[0]
    assert rnd.attempts == 2 and rnd.challenger == gates[1]["commit"]
    repo = HarnessRepo(camp.harness, camp.raw["name"])
    assert repo.subject(rnd.challenger) == "Grasp at the located centre: grasp_offset 0.02 -> 0.0"
    assert repo.parents(rnd.challenger) == [rnd.champion]
    assert repo.changed_paths(rnd.champion, rnd.challenger) == ["harness.yaml"]
    assert "grasp_offset: 0.0" in git(camp.harness, "show", f"{rnd.challenger}:harness.yaml")
    props = camp.events("proposal")
    assert all(p["usage"]["input_tokens"] > 0 and p["cost_usd"] > 0 for p in props)
    assert rnd.usage.input_tokens == sum(p["usage"]["input_tokens"] for p in props)
    odir = camp.run_dir / "rounds" / "r001" / "optimizer"
    r1 = json.loads((odir / "attempt-1" / "result.json").read_text())
    r2 = json.loads((odir / "attempt-2" / "result.json").read_text())
    assert r2["resumed"] == r1["session_id"] and r1["session_id"]
    assert (odir / "attempt-2" / "transcript.jsonl").stat().st_size > 0
    assert "file_change" in (odir / "attempt-1" / "transcript.jsonl").read_text()


# --------------------------------------------------------------------------- Claude Code


@needs_claude
def test_claude_proposal_lands_a_commit_the_gate_accepts(champion: Any, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    repo, ws, sha = champion
    wt = ws.path
    monkeypatch.setenv("HEVO_TEST_ANTHROPIC_KEY", "sk-ant-test")
    monkeypatch.setenv("OPENAI_API_KEY", "sk-someone-elses-key")
    run = wt.parents[1]
    (run / "spec.json").write_text('{"heldout": "the cases it must never see"}')
    yaml_path, test_path = str(wt / "harness.yaml"), str(wt / "tests" / "test_tools.py")
    sep = "echo -SEP$((40 + 2))-"  # the marker shows in the output only, not in the command
    probe = (f"env; {sep}; id -u; cat {run}/spec.json; {sep}; ls {run}; {sep}; "
             f"touch {run}/forged.json; {sep}; ls {request(wt, sha).evidence_dir}")
    script = [
        Turn(text="Reading.", calls=[Call("Read", {"file_path": yaml_path}),
                                     Call("Read", {"file_path": test_path}),
                                     Call("Bash", {"command": probe, "description": "look"})]),
        # first try: also "fixes" the harness's own test, a protected path
        Turn(text="Editing.", calls=[
            Call("Edit", {"file_path": yaml_path, "old_string": "grasp_offset: 0.02",
                          "new_string": "grasp_offset: 0.0"}),
            Call("Edit", {"file_path": test_path, "old_string": '"grasp_offset"',
                          "new_string": '"lift"'})]),
        Turn(text="Grasp at the located centre\n\nwhy"),
        # repair: put the protected file back, keep the change
        Turn(text="Restoring the test.", calls=[Call("Bash", {
            "command": f"git checkout {sha} -- tests/test_tools.py",
            "description": "restore the protected test"})]),
        Turn(text="Testing.", calls=[Call("Bash", {"command": TEST_CMD,
                                                   "description": "run the tests"})]),
        Turn(text="Grasp at the located centre (grasp_offset 0.0)\n\nNever grasped in 3 of 4."),
    ]
    gate_cfg, exports = GateSection(run_tests=False), tmp_path / "exports"
    with loopback_only(), MessagesServer(script) as srv:
        opt = ClaudeOptimizer(ClaudeOptimizer.Config(
            base_url=srv.base_url, api_key_env="HEVO_TEST_ANTHROPIC_KEY",
            model="claude-opus-4-7", max_retries=0))
        p1 = opt.propose(request(wt, sha))
        g1 = gate_check(repo, sha, ws.head(), ("tests",), gate_cfg=gate_cfg, sandbox={},
                        exports_root=exports)
        assert not g1.passed and g1.failures == ("protected_path",)
        p2 = opt.propose(request(wt, sha, attempt=2, repair=g1.reasons))
        head = ws.head()
        g2 = gate_check(repo, sha, head, ("tests",), gate_cfg=GateSection(), sandbox={},
                        exports_root=exports)
    assert not srv.problems
    assert g2.passed, g2.reasons
    assert repo.parents(head) == [sha] and repo.changed_paths(sha, head) == ["harness.yaml"]
    assert repo.subject(head) == "Grasp at the located centre (grasp_offset 0.0)"
    assert p1.usage.input_tokens > 0 and p2.usage.input_tokens > 0 and p2.usage.cost_usd > 0
    assert p2.detail["resumed"] == p1.detail["session_id"] and p1.detail["sandbox"] == "bwrap"
    assert p2.transcript == "rounds/r001/optimizer/attempt-2/transcript.jsonl"
    assert p1.detail["tool_uses"] == ["Read", "Read", "Bash", "Edit", "Edit"]
    repair_req = srv.requests[3]
    assert "touches protected path" in json.dumps(repair_req.body)
    assert len(repair_req.body["messages"]) > 3, "the session was not resumed"
    # what the shell saw, as the model was told it
    results = [json.dumps(b.get("content")) for m in srv.requests[1].body["messages"]
               if isinstance(m.get("content"), list) for b in m["content"]
               if b.get("type") == "tool_result"]
    seen = next(r for r in results if "-SEP42-" in r).replace("\\n", "\n")
    env_part, uid_spec, listing, _, evidence = seen.split("-SEP42-")[:5]
    assert "ANTHROPIC_API_KEY=sk-ant-test" in env_part
    assert "sk-someone-elses-key" not in seen and "HEVO_TEST_ANTHROPIC_KEY" not in env_part
    uid = uid_spec.strip().split()[0].strip('"')
    assert uid.isdigit() and uid != "0", uid_spec  # not root: a uid of the sandbox's own
    assert "the cases it must never see" not in seen and "No such file" in uid_spec
    assert "journal.jsonl" not in listing
    assert not (run / "forged.json").exists()
    assert "README.md" in evidence and "manifest.json" in evidence

"""Task agent ``claude``: the real Claude Code CLI against a scripted Messages-API server on
loopback.

The end-to-end test runs ``claude -p`` on robosuite's Lift with the camera interface and the
shipped baseline harness: the scripted model calls the harness's MCP tools, the real arm moves,
and the rollout ends with the detector's verdict. The others use the fake world: Claude Code's
turn limit, a model server that stalls (the rollout's time limit) and one that fails.
"""

from __future__ import annotations

import json
import shutil
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
from hevo.core import Case, ExitReason, PluginError, RolloutJob
from hevo.core.sandbox import base_env
from hevo.plugins.agents.claude import ClaudeAgent, ClaudeEvents
from hevo.testing import check_plugin
from hevo.testing.model_servers import (
    Call,
    Fail,
    LiftPolicy,
    MessagesServer,
    Stall,
    Turn,
    loopback_only,
)
from hevo.testing.model_servers import run_with as run_outcome

CLAUDE = shutil.which("claude")
needs_claude = pytest.mark.skipif(CLAUDE is None, reason="the claude CLI is not installed "
                                  "(npm install -g @anthropic-ai/claude-code@2.1.346)")
BASELINE = Path(str(files("hevo.harnesses") / "baseline"))
FAKE_HARNESS = Path(str(files("hevo.testing") / "fake_harness"))


def run_with(job: Any, simulator: Any, interface: Any, agent: Any) -> Any:
    """The rollout's record (the agent ran in its own sandboxed process)."""
    return run_outcome(job, simulator, interface, agent).rollout


@pytest.fixture(autouse=True)
def api_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HEVO_TEST_ANTHROPIC_KEY", "sk-ant-test-not-a-real-key")
    monkeypatch.setenv("ANTHROPIC_BASE_URL", "http://192.0.2.1:9")  # must not leak through


def agent(server: MessagesServer, **over: Any) -> ClaudeAgent:
    cfg = {"base_url": server.base_url, "api_key_env": "HEVO_TEST_ANTHROPIC_KEY",
           "model": "claude-opus-4-7", "effort": "high", "done_grace_s": 3.0,
           "max_retries": 1, **over}
    return ClaudeAgent(ClaudeAgent.Config(**cfg))


def job(tmp_path: Path, harness: Path, task: str, time_limit_s: float = 90,
        max_turns: int = 60) -> RolloutJob:
    hdir = tmp_path / "harness"
    if not hdir.exists():
        shutil.copytree(harness, hdir, ignore=shutil.ignore_patterns("__pycache__"))
    return RolloutJob(case=Case(task=task, seed=0), harness_commit="0" * 40,
                      harness_dir=str(hdir), run_dir=str(tmp_path),
                      record_path=str(tmp_path / "rollouts" / f"{task}__0.json"),
                      components={"simulator": {"type": "given"}, "interface": {"type": "given"},
                                  "agent": {"type": "claude"}},
                      time_limit_s=time_limit_s, max_turns=max_turns, seed=0, max_frames=4)


@pytest.fixture(scope="module")
def robosuite_world() -> Any:
    pytest.importorskip("robosuite")
    from hevo.plugins.interfaces.camera import CameraInterface
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator

    sim = RobosuiteSimulator()
    iface = CameraInterface(CameraInterface.Config(width=128, height=96))
    yield sim, iface
    sim.close()


@pytest.fixture
def fake_world() -> Any:
    from hevo.testing.fakes import FakeInterface, FakeSimulator

    return FakeSimulator(), FakeInterface()


def test_conforms_and_builds_its_command(tmp_path: Path) -> None:
    check_plugin(ClaudeAgent)
    a = ClaudeAgent(ClaudeAgent.Config(model="claude-sonnet-5", effort="max"))
    cfg = a.mcp_config(tmp_path / "mcp.json", "http://127.0.0.1:5/mcp", "tok-123")
    argv = a.argv("claude", cfg, 65)
    assert argv[:2] == ["claude", "-p"]
    assert argv[argv.index("--mcp-config") + 1] == str(cfg)
    assert "tok-123" not in " ".join(argv)  # the token is never on a command line
    assert json.loads(cfg.read_text()) == {"mcpServers": {"hevo": {
        "type": "http", "url": "http://127.0.0.1:5/mcp",
        "headers": {"Authorization": "Bearer tok-123"}}}}
    assert cfg.stat().st_mode & 0o777 == 0o600
    assert argv[argv.index("--tools") + 1] == ""
    assert argv[argv.index("--allowedTools") + 1] == "mcp__hevo"
    assert argv[argv.index("--max-turns") + 1] == "65"
    for flag in ("--strict-mcp-config", "--no-session-persistence", "--verbose"):
        assert flag in argv
    assert argv[argv.index("--output-format") + 1] == "stream-json"
    assert argv[argv.index("--effort") + 1] == "max"


def test_environment_is_private_and_quiet(tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OPENAI_API_KEY", "sk-another-tools-key")
    monkeypatch.setenv("HTTPS_PROXY", "http://proxy:3128")
    c = ClaudeAgent.Config(base_url="http://127.0.0.1:7", api_key_env="HEVO_TEST_ANTHROPIC_KEY",
                           pass_env=["HTTPS_PROXY"])
    env = c.base_env("/usr/bin/claude", tmp_path, 1800)
    assert "OPENAI_API_KEY" not in env and "HEVO_TEST_ANTHROPIC_KEY" not in env
    assert env["HTTPS_PROXY"] == "http://proxy:3128"
    assert set(env) - {"HTTPS_PROXY"} <= set(base_env()) | {
        "ANTHROPIC_BASE_URL", "ANTHROPIC_API_KEY", "CLAUDE_CONFIG_DIR", "DISABLE_TELEMETRY",
        "DISABLE_AUTOUPDATER", "DISABLE_ERROR_REPORTING", "DISABLE_BUG_COMMAND",
        "CLAUDE_CODE_DISABLE_NONESSENTIAL_TRAFFIC", "ENABLE_TOOL_SEARCH",
        "CLAUDE_CODE_MAX_RETRIES", "MCP_TIMEOUT", "MCP_TOOL_TIMEOUT", "NO_COLOR"}
    agent = ClaudeAgent(c)
    assert agent.network == "host"
    assert agent.sandbox_env() == {"HEVO_TEST_ANTHROPIC_KEY": "sk-ant-test-not-a-real-key",
                                   "HTTPS_PROXY": "http://proxy:3128"}
    assert env["ANTHROPIC_BASE_URL"] == "http://127.0.0.1:7"
    assert env["ANTHROPIC_API_KEY"] == "sk-ant-test-not-a-real-key"
    assert env["CLAUDE_CONFIG_DIR"] == str(tmp_path)
    for k in ("DISABLE_TELEMETRY", "DISABLE_AUTOUPDATER",
              "CLAUDE_CODE_DISABLE_NONESSENTIAL_TRAFFIC"):
        assert env[k] == "1"
    assert env["ENABLE_TOOL_SEARCH"] == "false"
    assert int(env["MCP_TOOL_TIMEOUT"]) == 1800 * 1000
    with pytest.raises(PluginError, match="NO_SUCH_KEY"):
        ClaudeAgent.Config(api_key_env="NO_SUCH_KEY").base_env("claude", tmp_path, 60)


def test_events_group_one_response_into_one_turn() -> None:
    ev = ClaudeEvents()
    usage = {"input_tokens": 10, "cache_read_input_tokens": 90, "output_tokens": 1}
    for e in [
        {"type": "system", "subtype": "init", "session_id": "s1",
         "mcp_servers": [{"name": "hevo", "status": "failed"}]},
        {"type": "assistant", "message": {"id": "m1", "usage": usage,
                                          "content": [{"type": "text", "text": "look"}]}},
        {"type": "assistant", "message": {"id": "m1", "usage": usage, "content": [
            {"type": "tool_use", "name": "mcp__hevo__screenshot", "input": {}}]}},
        {"type": "assistant", "message": {"id": "m2", "usage": usage,
                                          "content": [{"type": "text", "text": "done"}]}},
        {"type": "result", "subtype": "success", "is_error": False, "total_cost_usd": 0.25,
         "usage": {"input_tokens": 20, "cache_read_input_tokens": 180,
                   "cache_creation_input_tokens": 0, "output_tokens": 33},
         "permission_denials": [{"tool_name": "Bash", "tool_input": {"command": "ls"}}]},
    ]:
        ev(e)
    assert ev.session_id == "s1" and ev.turns == 2
    assert ev.usage.input_tokens == 200 and ev.usage.cached_input_tokens == 180
    assert ev.usage.output_tokens == 33 and ev.usage.cost_usd == 0.25
    assert ev.errors[0] == "MCP server hevo is failed"
    assert ev.errors[1].startswith("permission denied for Bash")


@needs_claude
@pytest.mark.slow
def test_lifts_the_cube_on_robosuite_over_mcp(tmp_path: Path, robosuite_world: Any) -> None:
    policy = LiftPolicy()
    with loopback_only(), MessagesServer(policy) as srv:
        r = run_with(job(tmp_path, BASELINE, "lift"), *robosuite_world, agent(srv))
    assert not srv.problems
    assert r.error is None, r.error
    assert r.exit_reason == ExitReason.done
    assert r.success, "the detector says the cube was not lifted"
    calls = [e for e in r.timeline if e.kind == "tool_call"]
    assert [e.name for e in calls] == [c.name for c in policy.calls]
    first = next(i for i, e in enumerate(r.timeline) if e.kind == "tool_call")
    assert [e.text for e in r.timeline[:first] if e.kind == "turn"] == ["Next: screenshot."]
    # one turn per model response, each before the call it made
    turns = [e for e in r.timeline if e.kind == "turn"]
    assert len(turns) == len(srv.requests)
    assert r.usage.input_tokens > 0 and r.usage.output_tokens > 0 and r.usage.cost_usd > 0
    assert any(ex.images > 0 for ex in srv.requests), "the screenshot never reached the model"
    req = srv.requests[0]
    assert req.model == "claude-opus-4-7"
    assert req.headers.get("x-api-key") == "sk-ant-test-not-a-real-key"
    assert all(t.startswith("mcp__hevo__") for t in req.tools), "built-in tools were offered"


@needs_claude
def test_turn_limit(tmp_path: Path, fake_world: Any) -> None:
    script = [Turn(text="a", calls=[Call("locate", {"name": "block"})]),
              Turn(text="b", calls=[Call("locate", {"name": "block"})]),
              Turn(text="c", calls=[Call("locate", {"name": "block"})]),
              Turn(text="d", calls=[Call("end")])]
    with loopback_only(), MessagesServer(script) as srv:
        r = run_with(job(tmp_path, FAKE_HARNESS, "lift"), *fake_world, agent(srv, max_turns=2))
    assert r.exit_reason == ExitReason.turn_limit, r.error
    assert [e.name for e in r.timeline if e.kind == "tool_call"] == ["locate", "locate"]


@needs_claude
def test_a_stalled_model_server_ends_at_the_time_limit(tmp_path: Path, fake_world: Any) -> None:
    script = [Turn(text="Locating.", calls=[Call("locate", {"name": "block"})]),
              Stall(after_headers=True)]
    with loopback_only(), MessagesServer(script) as srv:
        r = run_with(job(tmp_path, FAKE_HARNESS, "lift", time_limit_s=30), *fake_world,
                     agent(srv))
    assert r.exit_reason == ExitReason.time_limit
    # the limit holds (a loaded machine may start the CLI late: no upper bound on time)
    assert r.wall_s >= 30
    assert [e.name for e in r.timeline if e.kind == "tool_call"] == ["locate"]
    assert r.usage.input_tokens > 0, "the usage of the answered request is lost"


@needs_claude
def test_model_server_errors(tmp_path: Path, fake_world: Any) -> None:
    script = [Fail(529, "overloaded"), Turn(text="Locating.",
                                             calls=[Call("locate", {"name": "block"})]),
              Turn(text="Ending.", calls=[Call("end")]), Turn(text="Done.")]
    with loopback_only(), MessagesServer(script) as srv:
        r = run_with(job(tmp_path, FAKE_HARNESS, "lift"), *fake_world, agent(srv))
    assert r.exit_reason == ExitReason.done, r.error
    assert any(e.kind == "error" and "api_retry" in e.text for e in r.timeline)

    with loopback_only(), MessagesServer(lambda ex: Fail(500, "down")) as srv:
        r = run_with(job(tmp_path / "again", FAKE_HARNESS, "lift"), *fake_world,
                     agent(srv, max_retries=0))
    assert r.exit_reason == ExitReason.agent_crash
    assert "500" in (r.error or "")

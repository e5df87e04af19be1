"""Task agent ``codex``: the real Codex CLI against a scripted Responses-API server on loopback.

The end-to-end test runs ``codex exec`` on robosuite's Lift with the camera interface and the
shipped baseline harness: the scripted model calls the harness's MCP tools (through Codex's
code-mode ``exec``, as GPT-5.6 Sol does), the real arm moves, and the rollout ends with the
detector's verdict. The others use the fake world: a model server that stalls (the rollout's time
limit), one that fails transiently and one that fails for good.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import threading
import time
import urllib.error
import urllib.request
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
from hevo.core import Case, ExitReason, PluginError, RolloutJob
from hevo.core.sandbox import base_env
from hevo.plugins.agents.codex import CodexAgent, CodexEvents
from hevo.testing import check_plugin
from hevo.testing.model_servers import (
    Call,
    Fail,
    LiftPolicy,
    ResponsesServer,
    Stall,
    Turn,
    loopback_only,
)
from hevo.testing.model_servers import run_with as run_outcome

CODEX = shutil.which("codex")
needs_codex = pytest.mark.skipif(CODEX is None, reason="the codex CLI is not installed "
                                 "(npm install -g @openai/codex@0.172.0)")
BASELINE = Path(str(files("hevo.harnesses") / "baseline"))
FAKE_HARNESS = Path(str(files("hevo.testing") / "fake_harness"))


def run_with(job: Any, simulator: Any, interface: Any, agent: Any) -> Any:
    """The rollout's record (the agent ran in its own sandboxed process)."""
    return run_outcome(job, simulator, interface, agent).rollout


@pytest.fixture(autouse=True)
def api_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HEVO_TEST_OPENAI_KEY", "sk-test-not-a-real-key")


def agent(server: ResponsesServer, **over: Any) -> CodexAgent:
    cfg = {"base_url": server.base_url, "api_key_env": "HEVO_TEST_OPENAI_KEY",
           "model": "gpt-5.6-sol", "reasoning_effort": "high", "done_grace_s": 3.0,
           "request_max_retries": 1, "stream_max_retries": 1, **over}
    return CodexAgent(CodexAgent.Config(**cfg))


def job(tmp_path: Path, harness: Path, task: str, time_limit_s: float = 90,
        max_turns: int = 60) -> RolloutJob:
    hdir = tmp_path / "harness"
    if not hdir.exists():
        shutil.copytree(harness, hdir, ignore=shutil.ignore_patterns("__pycache__"))
    return RolloutJob(case=Case(task=task, seed=0), harness_commit="0" * 40,
                      harness_dir=str(hdir), run_dir=str(tmp_path),
                      record_path=str(tmp_path / "rollouts" / f"{task}__0.json"),
                      components={"simulator": {"type": "given"}, "interface": {"type": "given"},
                                  "agent": {"type": "codex"}}, time_limit_s=time_limit_s,
                      max_turns=max_turns, seed=0, max_frames=4)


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


def test_conforms_and_builds_its_command() -> None:
    check_plugin(CodexAgent)
    a = CodexAgent(CodexAgent.Config(model="gpt-6-astra", reasoning_effort="max",
                                     base_url="http://127.0.0.1:9/v1", config={"x.y": 1}))
    argv = a.argv("codex", Path("/w"), "http://127.0.0.1:5/mcp", 1800)
    line = " ".join(argv)
    assert argv[:3] == ["codex", "exec", "--json"] and argv[-1] == "-"
    for part in ("-s read-only", "-m gpt-6-astra", 'model_reasoning_effort="max"',
                 'model_providers.hevo.base_url="http://127.0.0.1:9/v1"',
                 'model_providers.hevo.env_key="OPENAI_API_KEY"', 'wire_api="responses"',
                 'mcp_servers.hevo.url="http://127.0.0.1:5/mcp"',
                 'mcp_servers.hevo.bearer_token_env_var="HEVO_MCP_TOKEN"',
                 'mcp_servers.hevo.default_tools_approval_mode="approve"',
                 'otel.metrics_exporter="none"', "analytics.enabled=false", "--disable plugins",
                 "--ignore-user-config", "tool_timeout_sec=1800", "x.y=1"):
        assert part in line, part


def test_environment_holds_its_own_key_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ANTHROPIC_API_KEY", "sk-ant-another-tools-key")
    c = CodexAgent.Config(api_key_env="HEVO_TEST_OPENAI_KEY")
    env = c.env("/usr/bin/codex", Path("/h"), {"HEVO_MCP_TOKEN": "t"})
    assert env["HEVO_TEST_OPENAI_KEY"] == "sk-test-not-a-real-key"
    assert env["CODEX_HOME"] == "/h" and env["HEVO_MCP_TOKEN"] == "t"
    assert set(env) == set(base_env()) | {"HEVO_TEST_OPENAI_KEY", "CODEX_HOME", "NO_COLOR",
                                          "HEVO_MCP_TOKEN"}
    a = CodexAgent(c)
    assert a.network == "host"
    assert a.sandbox_env() == {"HEVO_TEST_OPENAI_KEY": "sk-test-not-a-real-key"}


def test_missing_binary_names_the_npm_package(tmp_path: Path, fake_world: Any) -> None:
    a = CodexAgent(CodexAgent.Config(binary=str(tmp_path / "no-codex")))
    with pytest.raises(PluginError, match=r"npm install -g @openai/codex@0\.172\.0"):
        a.preflight()
    r = run_with(job(tmp_path, FAKE_HARNESS, "lift"), *fake_world, a)
    assert r.exit_reason == ExitReason.agent_crash and "npm install -g @openai/codex" in r.error


def test_events_map_to_a_timeline_without_double_tool_calls() -> None:
    ev = CodexEvents()
    for e in [{"type": "thread.started", "thread_id": "t1"}, {"type": "turn.started"},
              {"type": "item.completed", "item": {"type": "reasoning", "text": "think"}},
              {"type": "item.completed", "item": {"type": "agent_message", "text": "look"}},
              {"type": "item.started", "item": {"type": "mcp_tool_call", "tool": "screenshot"}},
              {"type": "item.completed", "item": {"type": "mcp_tool_call", "tool": "x",
                                                  "server": "hevo", "result": None,
                                                  "error": {"message": "denied"}}},
              {"type": "error", "message": "Reconnecting... 1/3"},
              {"type": "error", "message": "Reconnecting... 1/3"},
              {"type": "turn.completed", "usage": {"input_tokens": 100,
                                                   "cached_input_tokens": 60,
                                                   "output_tokens": 7,
                                                   "reasoning_output_tokens": 3}}]:
        ev(e)
    assert ev.thread_id == "t1" and ev.turns == 1 and ev.messages == ["look"]
    assert ev.usage.input_tokens == 100 and ev.usage.cached_input_tokens == 60
    assert ev.usage.output_tokens == 7 and ev.usage.reasoning_tokens == 3
    assert ev.errors == ["tool call hevo.x did not reach the harness: denied",
                         "Reconnecting... 1/3"]


@needs_codex
@pytest.mark.slow
def test_lifts_the_cube_on_robosuite_over_mcp(tmp_path: Path, robosuite_world: Any) -> None:
    policy = LiftPolicy()
    with loopback_only(), ResponsesServer(policy) as srv:
        outcome = run_outcome(job(tmp_path, BASELINE, "lift"), *robosuite_world, agent(srv))
    r = outcome.rollout
    assert not srv.problems
    assert r.error is None, r.error
    assert r.exit_reason == ExitReason.done
    assert r.success, "the detector says the cube was not lifted"
    calls = [e for e in r.timeline if e.kind == "tool_call"]
    assert [e.name for e in calls] == [c.name for c in policy.calls]
    assert {"screenshot", "locate", "execute", "gripper", "end_episode"} <= {e.name for e in calls}
    assert any(e.kind == "feedback" and e.name == "execute" for e in r.timeline)
    first = next(i for i, e in enumerate(r.timeline) if e.kind == "tool_call")
    assert any(e.kind == "turn" and e.text == "Next: screenshot." for e in r.timeline[:first])
    assert r.turns >= len(calls) and r.tool_calls == len(calls)
    assert r.usage.input_tokens > 0 and r.usage.output_tokens > 0
    assert r.usage.cached_input_tokens > 0
    assert any(ex.images > 0 for ex in srv.requests), "the screenshot never reached the model"
    body = srv.requests[0]
    assert body.model == "gpt-5.6-sol" and body.body["reasoning"]["effort"] == "high"
    assert body.headers["authorization"] == "Bearer sk-test-not-a-real-key"
    assert outcome.frames, "the rollout kept no frames"


def _leftovers(marker: str) -> list[str]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmd:
                out.append(f"{p.name}: {cmd[:200]}")
    return out


def listening_ports() -> list[int]:
    """Loopback TCP ports listening in this thread's network namespace."""
    out = []
    for name in ("tcp", "tcp6"):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/thread-self/net/{name}").read_text().splitlines()[1:]:
                f = line.split()
                if f[3] == "0A":  # LISTEN
                    out.append(int(f[1].rsplit(":", 1)[1], 16))
    return sorted(set(out))


def knock(srv: ResponsesServer, statuses: list[int]) -> None:
    """Once Codex has made its first tool call, send MCP ``tools/list`` without a token to every
    other listening port (one is the rollout's endpoint); collect the HTTP statuses."""
    for _ in range(2400):
        if len(srv.requests) >= 2:
            break
        time.sleep(0.05)
    own = int(srv.base_url.rsplit(":", 1)[1].split("/")[0])
    body = json.dumps({"jsonrpc": "2.0", "id": 1, "method": "tools/list"}).encode()
    for port in listening_ports():
        if port == own:
            continue
        req = urllib.request.Request(f"http://127.0.0.1:{port}/mcp", data=body, headers={
            "content-type": "application/json", "accept": "application/json, text/event-stream"})
        try:
            with urllib.request.urlopen(req, timeout=10) as resp:
                statuses.append(resp.status)
        except urllib.error.HTTPError as e:
            statuses.append(e.code)
        except OSError:
            pass


@needs_codex
def test_a_stalled_model_server_ends_at_the_time_limit(tmp_path: Path, fake_world: Any) -> None:
    script = [Turn(text="Locating the block.", calls=[Call("locate", {"name": "block"})]),
              Stall()]
    homes = tmp_path / "homes"
    foreign: list[int] = []
    with loopback_only(), ResponsesServer(script) as srv:
        # a local process that finds the rollout's MCP port while Codex waits on the model
        intruder = threading.Thread(target=knock, args=(srv, foreign))
        intruder.start()
        r = run_with(job(tmp_path, FAKE_HARNESS, "lift", time_limit_s=40), *fake_world,
                     agent(srv, home_dir=str(homes)))
        intruder.join()
    assert 401 in foreign, foreign  # refused: it had no token
    refused = [e for e in r.timeline if e.kind == "note" and "refused" in (e.text or "")]
    assert refused and refused[0].data["refused"] == foreign.count(401), refused
    assert r.exit_reason == ExitReason.time_limit
    # the limit holds (a loaded machine may start the CLI late: no upper bound on time)
    assert r.wall_s >= 40
    assert [e.name for e in r.timeline if e.kind == "tool_call"] == ["locate"]
    assert r.usage.input_tokens > 0, "the usage of the answered request is lost"
    assert not _leftovers(str(homes)), "codex processes outlived the rollout"
    assert not list(homes.iterdir()), "the private CODEX_HOME was not removed"


@needs_codex
def test_transient_errors_are_retried_and_recorded(tmp_path: Path, fake_world: Any) -> None:
    script = [Fail(500), Fail(429, retry_after=0),
              Turn(text="Locating.", calls=[Call("locate", {"name": "block"})]),
              Turn(text="Ending.", calls=[Call("end")]), Turn(text="Done.")]
    with loopback_only(), ResponsesServer(script) as srv:
        r = run_with(job(tmp_path, FAKE_HARNESS, "lift"), *fake_world,
                     agent(srv, request_max_retries=3))
    assert r.exit_reason == ExitReason.done, r.error
    assert [e.name for e in r.timeline if e.kind == "tool_call"] == ["locate", "end"]
    assert len(srv.requests) == 5


@needs_codex
def test_a_model_server_that_keeps_failing_crashes_the_rollout(tmp_path: Path,
                                                                fake_world: Any) -> None:
    with loopback_only(), ResponsesServer(lambda ex: Fail(500, "down")) as srv:
        r = run_with(job(tmp_path, FAKE_HARNESS, "lift"), *fake_world,
                     agent(srv, request_max_retries=0, stream_max_retries=0))
    assert r.exit_reason == ExitReason.agent_crash
    assert "codex" in (r.error or "") and not r.success
    assert any(e.kind == "error" for e in r.timeline)
    assert 1 <= len(srv.requests) <= 4

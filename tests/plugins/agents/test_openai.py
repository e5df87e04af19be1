"""Task agent ``openai``: the chat-completions tool loop, through the openai SDK, against a
scripted local server that speaks the real protocol.

The scripted model drives the shipped baseline harness in the fake world (pictures included),
and the server misbehaves on purpose: rate limits and overload (the SDK retries them with the
agent's backoff), a request it refuses, a refused API key, a request that times out, a stall
(the rollout's time limit), malformed tool arguments.
"""

from __future__ import annotations

import shutil
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
from hevo.core import Case, ExitReason, RolloutJob
from hevo.plugins.agents.openai import OpenAIAgent
from hevo.testing import check_plugin
from hevo.testing.fakes import FakeInterface, FakeSimulator
from hevo.testing.model_servers import (
    Call,
    ChatServer,
    Fail,
    LiftPolicy,
    Stall,
    Tokens,
    Turn,
    loopback_only,
)
from hevo.testing.model_servers import run_with as run_outcome

BASELINE = Path(str(files("hevo.harnesses") / "baseline"))
FAKE_HARNESS = Path(str(files("hevo.testing") / "fake_harness"))
WORLD = (FakeSimulator(), FakeInterface())


def run_with(job: Any, simulator: Any, interface: Any, agent: Any) -> Any:
    """The rollout's record (the agent ran in its own sandboxed process)."""
    return run_outcome(job, simulator, interface, agent).rollout


@pytest.fixture(autouse=True)
def api_key(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HEVO_TEST_KEY", "sk-local")


def agent(server: ChatServer | str, **over: Any) -> OpenAIAgent:
    """The agent pointed at ``server`` (or at a base URL)."""
    base_url = server if isinstance(server, str) else server.base_url
    cfg = {"model": "local-vlm", "base_url": base_url, "api_key_env": "HEVO_TEST_KEY",
           "backoff_s": 0.01, "backoff_max_s": 0.05, **over}
    return OpenAIAgent(OpenAIAgent.Config(**cfg))


def job(tmp_path: Path, harness: Path = FAKE_HARNESS, time_limit_s: float = 60) -> RolloutJob:
    hdir = tmp_path / "harness"
    if not hdir.exists():
        shutil.copytree(harness, hdir, ignore=shutil.ignore_patterns("__pycache__"))
    return RolloutJob(case=Case(task="lift", seed=0), harness_commit="0" * 40,
                      harness_dir=str(hdir), run_dir=str(tmp_path),
                      record_path=str(tmp_path / "rollouts" / "lift__0.json"),
                      components={"simulator": {"type": "fake"}, "interface": {"type": "fake"},
                                  "agent": {"type": "openai"}},
                      time_limit_s=time_limit_s, max_turns=60, seed=0, max_frames=4)


def test_conforms() -> None:
    check_plugin(OpenAIAgent, {"model": "gpt-6-astra"})


def test_lifts_with_the_baseline_harness_and_sees_pictures(tmp_path: Path) -> None:
    policy = LiftPolicy()
    with loopback_only(), ChatServer(policy) as srv:
        r = run_with(job(tmp_path, BASELINE), *WORLD, agent(srv, keep_images=1))
    assert not srv.problems
    assert r.error is None and r.exit_reason == ExitReason.done and r.success
    assert [e.name for e in r.timeline if e.kind == "tool_call"] == [c.name for c in policy.calls]
    assert r.turns == len(srv.requests)
    assert r.usage.input_tokens > 0 and r.usage.cached_input_tokens > 0
    # the screenshot arrives as an image part after the tool result, then ages out (keep 1)
    assert srv.requests[1].images == 1 and srv.requests[1].outputs[0].images == 1
    assert all(ex.images <= 1 for ex in srv.requests)
    body = srv.requests[0].body
    assert body["model"] == "local-vlm"
    assert body["messages"][0]["role"] == "system" and "target gripper" in \
        body["messages"][0]["content"]
    assert {t["function"]["name"] for t in body["tools"]} >= {"screenshot", "execute"}
    assert srv.requests[0].headers["authorization"] == "Bearer sk-local"


def test_rate_limits_and_overload_are_retried(tmp_path: Path) -> None:
    script = [Fail(429, "slow down", retry_after=0), Fail(503), Fail(500),
              Turn(text="locating", calls=[Call("locate", {"name": "block"})],
                   tokens=Tokens(input=1000, cached=800, output=20)),
              Turn(calls=[Call("end")], tokens=Tokens(input=1100, cached=1000, output=5))]
    with loopback_only(), ChatServer(script) as srv:
        r = run_with(job(tmp_path), *WORLD, agent(srv))
    assert r.exit_reason == ExitReason.done, r.error
    retries = [e.text.rsplit(" in ", 1)[0] for e in r.timeline if e.kind == "error"]
    assert retries == ["model API HTTP 429 Too Many Requests; retry 1/6",
                       "model API HTTP 503 Service Unavailable; retry 2/6",
                       "model API HTTP 500 Internal Server Error; retry 3/6"]
    assert len(srv.requests) == 5
    assert r.usage.input_tokens == 2100 and r.usage.cached_input_tokens == 1800
    assert r.usage.output_tokens == 25


def test_retries_wait_for_retry_after_and_the_backoff(tmp_path: Path) -> None:
    script = [Fail(429, retry_after=0.4), Fail(500), Turn(calls=[Call("end")])]
    with loopback_only(), ChatServer(script) as srv:
        r = run_with(job(tmp_path), *WORLD, agent(srv, backoff_s=0.2, backoff_max_s=5))
    assert r.exit_reason == ExitReason.done, r.error
    t = [ex.t for ex in srv.requests]
    assert t[1] - t[0] >= 0.4  # the server's Retry-After
    assert t[2] - t[1] >= 0.2 * 2 * 0.5  # the second retry: backoff_s doubled, jitter >= 0.5
    waits = [e.text for e in r.timeline if e.kind == "error"]
    assert waits[0].endswith("retry 1/6 in 0.4 s"), waits


def test_a_refused_request_crashes_the_rollout(tmp_path: Path) -> None:
    with loopback_only(), ChatServer([Fail(400, "model not found")]) as srv:
        r = run_with(job(tmp_path), *WORLD, agent(srv))
    assert r.exit_reason == ExitReason.agent_crash
    assert "/v1/chat/completions answered HTTP 400: model not found" in (r.error or "")
    assert len(srv.requests) == 1


def test_a_refused_api_key_names_its_variable(tmp_path: Path) -> None:
    with loopback_only(), ChatServer([Fail(401, "Incorrect API key provided")]) as srv:
        r = run_with(job(tmp_path), *WORLD, agent(srv))
    assert r.exit_reason == ExitReason.agent_crash and len(srv.requests) == 1
    assert "HTTP 401: Incorrect API key provided" in (r.error or "")
    assert "the key in $HEVO_TEST_KEY was refused" in (r.error or "")
    assert "export HEVO_TEST_KEY=" in (r.error or "")


def test_an_endpoint_without_a_key_gets_no_authorization(tmp_path: Path) -> None:
    with loopback_only(), ChatServer([Turn(calls=[Call("end")])]) as srv:
        r = run_with(job(tmp_path), *WORLD, agent(srv, api_key_env=None, headers={"x-team": "a"}))
    assert r.exit_reason == ExitReason.done, r.error
    assert "authorization" not in srv.requests[0].headers
    assert srv.requests[0].headers["x-team"] == "a"


def test_retries_run_out(tmp_path: Path) -> None:
    with loopback_only(), ChatServer(lambda ex: Fail(502, "bad gateway")) as srv:
        r = run_with(job(tmp_path), *WORLD, agent(srv, max_retries=2))
    assert r.exit_reason == ExitReason.agent_crash and len(srv.requests) == 3
    assert "answered HTTP 502: bad gateway, after 3 attempts" in (r.error or "")


def test_a_timed_out_request_is_retried(tmp_path: Path) -> None:
    script = [Stall(seconds=5), Turn(calls=[Call("end")])]
    with loopback_only(), ChatServer(script) as srv:
        r = run_with(job(tmp_path), *WORLD, agent(srv, request_timeout_s=0.5))
    assert r.exit_reason == ExitReason.done, r.error
    assert len(srv.requests) == 2 and srv.requests[1].t - srv.requests[0].t >= 0.5
    assert [e.text for e in r.timeline if e.kind == "error"] == [
        "model API request timed out; retry 1/6 in 0.0 s"]


def test_an_endpoint_that_is_not_there(tmp_path: Path) -> None:
    with loopback_only(), ChatServer([]) as srv:
        base = srv.base_url
    with loopback_only():  # the port is free again: connections are refused
        r = run_with(job(tmp_path), *WORLD, agent(base, max_retries=1))
    assert r.exit_reason == ExitReason.agent_crash
    assert "cannot connect" in (r.error or "") and "after 2 attempts" in (r.error or "")
    assert "fix: check `base_url`" in (r.error or "")
    retries = [e.text for e in r.timeline if e.kind == "error"]
    assert retries[0].startswith("model API connection failed; retry 1/1"), retries


def test_a_request_that_times_out_for_good(tmp_path: Path) -> None:
    with loopback_only(), ChatServer([Stall(seconds=5)]) as srv:
        r = run_with(job(tmp_path), *WORLD, agent(srv, request_timeout_s=0.5, max_retries=0))
    assert r.exit_reason == ExitReason.agent_crash and len(srv.requests) == 1
    assert "no answer within 0.5 s (request_timeout_s" in (r.error or "")


def test_a_stalled_server_ends_at_the_time_limit(tmp_path: Path) -> None:
    script = [Turn(calls=[Call("locate", {"name": "block"})]), Stall()]
    with loopback_only(), ChatServer(script) as srv:
        r = run_with(job(tmp_path, time_limit_s=20), *WORLD, agent(srv))
    assert r.exit_reason == ExitReason.time_limit
    # the limit holds (a loaded machine may start the CLI late: no upper bound on time)
    assert r.wall_s >= 20
    assert [e.name for e in r.timeline if e.kind == "tool_call"] == ["locate"]


def test_bad_arguments_and_plain_answers(tmp_path: Path) -> None:
    script = [Turn(calls=[Call("locate", "{not json")]),
              Turn(text="I think I am done."),
              Turn(calls=[Call("end")])]
    with loopback_only(), ChatServer(script) as srv:
        r = run_with(job(tmp_path), *WORLD, agent(srv, nudges=1))
    assert r.exit_reason == ExitReason.done
    assert any("not a JSON object" in e.text for e in r.timeline if e.kind == "error")
    tool_msg = srv.requests[1].body["messages"][-1]
    assert tool_msg["role"] == "tool" and "not valid JSON" in tool_msg["content"]
    assert srv.requests[2].body["messages"][-1]["role"] == "user"  # the nudge


def test_loopback_only_leaves_nothing_but_loopback() -> None:
    import os
    import socket

    before = os.stat("/proc/thread-self/ns/net").st_ino
    with loopback_only() as isolated, ChatServer([Turn(text="hi")]) as srv:
        if not isolated:
            pytest.skip("network namespaces are not available here (needs root on Linux)")
        assert os.stat("/proc/thread-self/ns/net").st_ino != before
        with socket.create_connection(("127.0.0.1", srv.port), timeout=2):
            pass
        with pytest.raises(OSError), socket.create_connection(("192.0.2.1", 80), timeout=2):
            pass
    assert os.stat("/proc/thread-self/ns/net").st_ino == before

"""The agent's session: the timeline, the turn and time limits, the end of the episode."""

from __future__ import annotations

import pytest
from hevo.core import AgentSession, Case, ExitReason, Image, Toolbox, ToolResult, Usage


def make(max_turns: int = 5, time_limit_s: float = 60) -> AgentSession:
    box = Toolbox()

    @box.tool
    def look() -> ToolResult:
        """Look."""
        return ToolResult(text="a block", images=[Image(b"png-bytes", "png")], data={"n": 1})

    @box.tool
    def fail() -> str:
        """Always raises (a harness bug)."""
        raise RuntimeError("bug in the harness")

    @box.tool
    def end() -> ToolResult:
        """End."""
        return ToolResult(text="ended", done=True)

    return AgentSession(toolbox=box, system_prompt="guide", instruction="Lift the block.",
                        guide={"k": 1}, max_turns=max_turns, time_limit_s=time_limit_s, seed=3,
                        case=Case(task="lift", seed=0))


def test_calls_are_recorded() -> None:
    s = make()
    s.record_turn("thinking", usage=Usage(input_tokens=10, output_tokens=2))
    res = s.call("look", {})
    assert res.text == "a block"
    s.record_message("hello")
    kinds = [(e.kind, e.name) for e in s.timeline]
    assert kinds == [("turn", None), ("tool_call", "look"), ("message", None)]
    call = s.timeline[1]
    assert call.arguments == {} and call.data == {"n": 1} and not call.is_error
    assert s.images == [(1, b"png-bytes", "png")]  # attached to the call's event index
    assert s.turns == 1 and s.tool_calls == 1 and s.usage.total_tokens == 12
    assert [e.t for e in s.timeline] == sorted(e.t for e in s.timeline)
    assert [t["name"] for t in s.tool_specs()] == ["look", "fail", "end"]


def test_unknown_tool_and_harness_bug_are_error_results() -> None:
    s = make()
    res = s.call("fly", {"x": 1})
    assert res.is_error and "unknown tool 'fly'; available: look, fail, end" in res.text
    res = s.call("fail")
    assert res.is_error and "tool fail failed: RuntimeError: bug in the harness" in res.text
    assert not s.done and s.tool_calls == 2  # errors count as turns; the rollout goes on


def test_a_tool_that_says_done_ends_the_episode() -> None:
    s = make()
    s.call("end")
    assert s.done and s.exit_reason == ExitReason.done
    after = s.call("look")
    assert after.is_error and after.done and "episode is over" in after.text
    assert s.tool_calls == 1  # a call after the end is refused, not counted


def test_turn_limit() -> None:
    s = make(max_turns=2)
    s.call("look")
    assert not s.done
    s.call("look")
    assert s.done and s.exit_reason == ExitReason.turn_limit
    assert any(e.kind == "note" and "turn limit of 2" in e.text for e in s.timeline)


def test_time_limit() -> None:
    s = make(time_limit_s=0.0)
    res = s.call("look")
    assert res.is_error and res.done and s.exit_reason == ExitReason.time_limit
    assert s.tool_calls == 0


def test_end_keeps_the_first_reason() -> None:
    s = make()
    s.end(ExitReason.agent_crash, "crashed")
    s.end(ExitReason.done)
    assert s.exit_reason == ExitReason.agent_crash
    s.record_error("boom")
    assert s.timeline[-1].is_error and s.timeline[-1].kind == "error"


@pytest.mark.parametrize("reason", list(ExitReason))
def test_every_exit_reason_is_a_string(reason: ExitReason) -> None:
    assert ExitReason(reason.value) is reason

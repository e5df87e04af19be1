"""The agent's side of one rollout: the harness's prompt and tools, limits, and the timeline."""

from __future__ import annotations

import time
from typing import Any

from .models import Case, ExitReason, TimelineEvent, Usage
from .tools import Toolbox, ToolResult

#: bounds on what an agent can make the control plane keep: events in the timeline, and the
#: characters of the text the agent itself writes (tool results are bounded where they arise)
MAX_EVENTS = 5000
MAX_AGENT_TEXT_CHARS = 1_000_000


class AgentSession:
    """What a :class:`~hevo.core.TaskAgent` gets. Created by the rollout runner.

    Every tool call goes through :meth:`call`, which records it on the timeline, enforces the
    turn and time limits (a call counts as a turn), and notices when a tool ends the episode.
    """

    def __init__(
        self,
        *,
        toolbox: Toolbox,
        system_prompt: str,
        instruction: str,
        guide: dict[str, Any],
        max_turns: int,
        time_limit_s: float,
        seed: int,
        case: Case | None = None,
    ) -> None:
        self.toolbox = toolbox
        self.system_prompt = system_prompt
        self.instruction = instruction
        self.guide = guide
        self.max_turns = max_turns
        self.time_limit_s = time_limit_s
        self.seed = seed
        #: the case, for logging and for fakes; a fair agent acts on ``instruction`` alone
        self.case = case
        self.t0 = time.monotonic()
        self.timeline: list[TimelineEvent] = []
        self.images: list[tuple[int, bytes, str]] = []  # (event index, data, format)
        self.usage = Usage()
        self.tool_calls = 0
        self.turns = 0
        self.exit_reason: ExitReason | None = None
        #: what the session did not keep of what the agent sent (its text beyond the budget)
        self.truncated: dict[str, int] = {}
        self._text_left = MAX_AGENT_TEXT_CHARS

    # ---- limits
    @property
    def done(self) -> bool:
        return self.exit_reason is not None

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def time_left(self) -> float:
        return self.time_limit_s - self.elapsed()

    def end(self, reason: ExitReason, note: str = "") -> None:
        if self.exit_reason is None:
            self.exit_reason = reason
            if note:
                self.note(note)

    # ---- timeline
    def _add(self, **kw: Any) -> int:
        self.timeline.append(TimelineEvent(t=round(self.elapsed(), 4), **kw))
        return len(self.timeline) - 1

    def _agent_text(self, kind: str, text: str, **kw: Any) -> None:
        """An event whose size the agent decides (its turns, messages, errors, notes): kept
        within the session's event and text budget, the rest counted in ``truncated``."""
        if len(self.timeline) >= MAX_EVENTS:
            self.truncated["agent_events"] = self.truncated.get("agent_events", 0) + 1
            return
        if len(text) > self._text_left:
            self.truncated["agent_text_chars"] = (self.truncated.get("agent_text_chars", 0)
                                                  + len(text) - self._text_left)
            text = text[:self._text_left]
        self._text_left -= len(text)
        self._add(kind=kind, text=text, **kw)

    def note(self, text: str, data: dict[str, Any] | None = None) -> None:
        self._agent_text("note", text, data=data)

    def record_turn(self, text: str = "", usage: Usage | None = None) -> None:
        """A model turn (the agent's reasoning or message before its tool calls)."""
        self.turns += 1
        if usage is not None:
            self.usage = self.usage + usage
        self._agent_text("turn", text)

    def record_message(self, text: str) -> None:
        self._agent_text("message", text)

    def record_error(self, text: str) -> None:
        self._agent_text("error", text, is_error=True)

    def tool_specs(self) -> list[dict[str, Any]]:
        return [t.spec() for t in self.toolbox]

    # ---- acting
    def call(self, name: str, arguments: dict[str, Any] | None = None) -> ToolResult:
        """Call a harness tool. After the episode ended, every call returns an error result."""
        if self.done:
            return ToolResult(text=f"episode is over ({self.exit_reason}); no more tool calls",
                              is_error=True, done=True)
        if self.time_left() <= 0:
            self.end(ExitReason.time_limit, "rollout time limit reached")
            return ToolResult(text="time limit reached; the episode is over", is_error=True,
                              done=True)
        if self.tool_calls >= self.max_turns:
            self.end(ExitReason.turn_limit, f"turn limit of {self.max_turns} tool calls reached")
            return ToolResult(text="turn limit reached; the episode is over", is_error=True,
                              done=True)
        tool = self.toolbox.get(name)
        self.tool_calls += 1
        if tool is None:
            res = ToolResult(
                text=f"unknown tool {name!r}; available: {', '.join(self.toolbox.names())}",
                is_error=True,
            )
        else:
            try:
                res = tool.call(arguments)
            except Exception as e:  # a harness bug: the agent sees it, the rollout goes on
                res = ToolResult(text=f"tool {name} failed: {type(e).__name__}: {e}",
                                 is_error=True)
        idx = self._add(kind="tool_call", name=name, arguments=dict(arguments or {}),
                        text=res.text, data=res.data or None, is_error=res.is_error)
        for im in res.images:
            self.images.append((idx, im.data, im.format))
        if res.done:
            self.end(ExitReason.done)
        elif self.tool_calls >= self.max_turns:
            self.end(ExitReason.turn_limit, f"turn limit of {self.max_turns} tool calls reached")
        return res

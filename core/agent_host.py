"""The task agent's own process: ``TaskAgent.run`` with a :class:`SessionProxy`.

The agent never shares a process with the harness (which could rewrite its policy) nor with the
scene (whose detector it could reach). Every tool call is a request to the scene worker, which
holds the real :class:`~hevo.core.AgentSession` (limits, timeline) and forwards the call to the
harness's process. CLI agents (Codex, Claude Code) start their binary from here and serve it the
same calls over MCP.
"""

from __future__ import annotations

import time
import traceback
from typing import Any

from .contracts import Image
from .ipc import Channel, ProtocolError
from .models import Case, ExitReason, Usage
from .tools import ToolResult


class ToolSpec:
    """A tool as the agent sees it (name, description, JSON schema of its arguments)."""

    def __init__(self, name: str, description: str, input_schema: dict[str, Any]) -> None:
        self.name = name
        self.description = description
        self.input_schema = input_schema

    def spec(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description,
                "input_schema": self.input_schema}


class SessionProxy:
    """What a :class:`~hevo.core.TaskAgent` gets: the :class:`~hevo.core.AgentSession` API, each
    call answered by the scene worker. The worker enforces the limits; the mirror of ``done``
    and the clock here only spare the agent a round trip."""

    def __init__(self, channel: Channel, start: dict[str, Any]) -> None:
        self._channel = channel
        self.system_prompt: str = str(start["system_prompt"])
        self.instruction: str = str(start["instruction"])
        self.guide: dict[str, Any] = dict(start.get("guide") or {})
        self.max_turns: int = int(start["max_turns"])
        self.time_limit_s: float = float(start["time_limit_s"])
        self.seed: int = int(start["seed"])
        case = start.get("case")
        self.case: Case | None = Case.model_validate(case) if case else None
        self.toolbox = [ToolSpec(t["name"], t["description"], t["input_schema"])
                        for t in start["tools"]]
        self.t0 = time.monotonic() - float(start.get("elapsed", 0.0))
        self.exit_reason: ExitReason | None = None
        self.tool_calls = 0
        self._usage = Usage()
        self._turns = 0

    # ---- limits
    @property
    def done(self) -> bool:
        return self.exit_reason is not None

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def time_left(self) -> float:
        return self.time_limit_s - self.elapsed()

    def end(self, reason: ExitReason, note: str = "") -> None:
        self._channel.send({"op": "end", "reason": str(reason), "note": str(note)})
        if self.exit_reason is None:
            self.exit_reason = ExitReason(reason)

    # ---- timeline
    def note(self, text: str, data: dict[str, Any] | None = None) -> None:
        self._channel.send({"op": "note", "text": str(text), "data": data})

    def record_turn(self, text: str = "", usage: Usage | None = None) -> None:
        self._turns += 1
        if usage is not None:
            self._usage = self._usage + usage
        self._channel.send({"op": "turn", "text": str(text),
                            "usage": usage.model_dump() if usage is not None else None})

    def record_message(self, text: str) -> None:
        self._channel.send({"op": "message", "text": str(text)})

    def record_error(self, text: str) -> None:
        self._channel.send({"op": "error", "text": str(text)})

    def tool_specs(self) -> list[dict[str, Any]]:
        return [t.spec() for t in self.toolbox]

    # usage and turns: CLI adapters set them from their binary's own accounting
    @property
    def usage(self) -> Usage:
        return self._usage

    @usage.setter
    def usage(self, value: Usage) -> None:
        self._usage = value
        self._channel.send({"op": "usage", "usage": value.model_dump()})

    @property
    def turns(self) -> int:
        return self._turns

    @turns.setter
    def turns(self, value: int) -> None:
        self._turns = int(value)
        self._channel.send({"op": "turns", "turns": int(value)})

    # ---- acting
    def call(self, name: str, arguments: dict[str, Any] | None = None) -> ToolResult:
        self._channel.send({"op": "call", "name": str(name), "arguments": dict(arguments or {})})
        msg = self._channel.recv()
        if msg.get("op") != "result":
            raise ProtocolError(f"expected a tool result, got {msg.get('op')!r}")
        self.tool_calls += 1
        if msg.get("exit_reason"):
            self.exit_reason = ExitReason(msg["exit_reason"])
        return ToolResult(text=msg["text"],
                          images=[Image(data=i["data"], format=i["format"], label=i["label"])
                                  for i in msg["images"]],
                          data=msg["data"], done=bool(msg["done"]), is_error=bool(msg["is_error"]))


def serve(channel: Channel, build_agent: Any) -> None:
    """Run one episode: wait for ``start``, run the agent, say how it ended."""
    start = channel.recv()
    if start.get("op") != "start":
        raise ProtocolError("the first message must be 'start'")
    session = SessionProxy(channel, start)
    try:
        agent = build_agent(start["agent"])
        agent.run(session)
    except ProtocolError:
        raise
    except BaseException as e:
        channel.send({"op": "crashed", "error": f"{type(e).__name__}: {e}",
                      "traceback": traceback.format_exc(limit=8)})
        return
    channel.send({"op": "finished"})


def build_from_registry(section: dict[str, Any]) -> Any:
    """Build the agent the scene worker names: its class (``module:qualname``) and config."""
    import importlib

    from .contracts import TaskAgent

    modname, _, qual = str(section["__class__"]).partition(":")
    obj: Any = importlib.import_module(modname)
    for part in qual.split("."):
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and issubclass(obj, TaskAgent)):
        raise TypeError(f"{section['__class__']} is not a TaskAgent")
    return obj(obj.Config(**section["config"]))

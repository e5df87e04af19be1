"""Harness tools: plain Python functions whose signature and docstring become the tool schema.

A harness's ``build_tools(controls, params)`` returns a :class:`Toolbox`. The same definitions are
called in-process by the scripted agent and served over MCP to CLI agents.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError, create_model

from .contracts import Image


class ToolError(Exception):
    """Raised by a tool for a bad call; the agent sees the message as an error result and the
    rollout goes on."""


@dataclass
class ToolResult:
    """What a tool returns: text for the model, optional pictures, structured data, and whether
    the episode ends with this call."""

    text: str
    images: list[Image] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)
    done: bool = False
    is_error: bool = False


@dataclass
class Tool:
    name: str
    description: str
    fn: Callable[..., ToolResult | str]
    args_model: type[BaseModel]

    @property
    def input_schema(self) -> dict[str, Any]:
        schema = self.args_model.model_json_schema()
        schema.pop("title", None)
        return schema

    def spec(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description,
                "input_schema": self.input_schema}

    def call(self, arguments: dict[str, Any] | None) -> ToolResult:
        try:
            args = self.args_model.model_validate(arguments or {})
        except ValidationError as e:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in err['loc']) or '(arguments)'}: {err['msg']}"
                for err in e.errors()
            )
            return ToolResult(text=f"invalid arguments for {self.name}: {problems}", is_error=True)
        try:
            out = self.fn(**args.model_dump())
        except ToolError as e:
            return ToolResult(text=str(e), is_error=True)
        if isinstance(out, str):
            out = ToolResult(text=out)
        if not isinstance(out, ToolResult):
            raise TypeError(f"tool {self.name} returned {type(out).__name__}, not ToolResult/str")
        return out


def _args_model(fn: Callable[..., Any]) -> type[BaseModel]:
    sig = inspect.signature(fn)
    hints = inspect.get_annotations(fn, eval_str=True)
    fields: dict[str, Any] = {}
    for pname, p in sig.parameters.items():
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            raise TypeError(f"tool {fn.__name__}: *args/**kwargs cannot become a tool schema")
        ann = hints.get(pname, Any)
        default = ... if p.default is inspect.Parameter.empty else p.default
        fields[pname] = (ann, default)
    model: type[BaseModel] = create_model(  # type: ignore[call-overload]
        f"{fn.__name__}_args", __config__=ConfigDict(extra="forbid"), **fields
    )
    return model


class Toolbox:
    """An ordered set of tools. Use :meth:`tool` as a decorator."""

    def __init__(self) -> None:
        self._tools: dict[str, Tool] = {}

    def tool(self, fn: Callable[..., Any] | None = None, *, name: str | None = None) -> Any:
        def register(f: Callable[..., Any]) -> Callable[..., Any]:
            tname = name or f.__name__
            if tname in self._tools:
                raise ValueError(f"tool {tname!r} defined twice")
            doc = inspect.cleandoc(f.__doc__ or "").strip()
            if not doc:
                raise ValueError(f"tool {tname!r} needs a docstring: it is the model's description")
            self._tools[tname] = Tool(tname, doc, f, _args_model(f))
            return f

        return register(fn) if fn is not None else register

    def __iter__(self) -> Iterator[Tool]:
        return iter(self._tools.values())

    def __len__(self) -> int:
        return len(self._tools)

    def __contains__(self, name: object) -> bool:
        return name in self._tools

    def get(self, name: str) -> Tool | None:
        return self._tools.get(name)

    def names(self) -> list[str]:
        return list(self._tools)

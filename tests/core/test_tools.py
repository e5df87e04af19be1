"""Harness tools: a function's signature and docstring become the tool's schema; bad calls are
error results the agent sees, never exceptions that end the rollout."""

from __future__ import annotations

from typing import Literal

import pytest
from hevo.core import Image, Toolbox, ToolError, ToolResult


@pytest.fixture
def box() -> Toolbox:
    box = Toolbox()

    @box.tool
    def move(x: float, y: float, z: float = 0.9) -> ToolResult:
        """Move the target to (x, y, z) metres."""
        if abs(x) > 1:
            raise ToolError(f"x={x} is outside the table")
        return ToolResult(text="moved", data={"to": [x, y, z]})

    @box.tool(name="snap")
    def screenshot(view: Literal["top", "side"] = "top") -> ToolResult:
        """A picture.

        More detail on a second paragraph.
        """
        return ToolResult(text=view, images=[Image(b"\x89PNG", "png")])

    @box.tool
    def end() -> str:
        """End the episode."""
        return "bye"

    return box


def test_order_names_and_lookup(box: Toolbox) -> None:
    assert box.names() == ["move", "snap", "end"] and len(box) == 3
    assert "snap" in box and "screenshot" not in box
    assert box.get("nope") is None and [t.name for t in box] == box.names()


def test_schema_from_signature_and_docstring(box: Toolbox) -> None:
    spec = box.get("move").spec()  # type: ignore[union-attr]
    assert spec["name"] == "move"
    assert spec["description"] == "Move the target to (x, y, z) metres."
    schema = spec["input_schema"]
    assert "title" not in schema and schema["required"] == ["x", "y"]
    assert schema["properties"]["x"]["type"] == "number"
    assert schema["properties"]["z"]["default"] == 0.9
    assert schema["additionalProperties"] is False
    snap = box.get("snap")
    assert snap is not None and snap.description.endswith("More detail on a second paragraph.")
    assert snap.input_schema["properties"]["view"]["enum"] == ["top", "side"]


def test_calls(box: Toolbox) -> None:
    ok = box.get("move").call({"x": 0.1, "y": "0.2"})  # type: ignore[union-attr]
    assert ok.text == "moved" and ok.data == {"to": [0.1, 0.2, 0.9]} and not ok.is_error
    s = box.get("end").call(None)  # type: ignore[union-attr]
    assert isinstance(s, ToolResult) and s.text == "bye"  # a str becomes a ToolResult


@pytest.mark.parametrize(("args", "fragment"), [
    ({"y": 0}, "x: Field required"),
    ({"x": "far", "y": 0}, "x: Input should be a valid number"),
    ({"x": 0, "y": 0, "w": 1}, "w: Extra inputs are not permitted"),
])
def test_invalid_arguments_are_error_results(box: Toolbox, args: dict[str, object],
                                             fragment: str) -> None:
    res = box.get("move").call(args)  # type: ignore[union-attr]
    assert res.is_error and res.text.startswith("invalid arguments for move: ")
    assert fragment in res.text


def test_tool_error_is_an_error_result(box: Toolbox) -> None:
    res = box.get("move").call({"x": 5, "y": 0})  # type: ignore[union-attr]
    assert res.is_error and res.text == "x=5.0 is outside the table"


def test_bad_tool_definitions() -> None:
    box = Toolbox()

    def undocumented(x: int) -> str:
        return ""

    with pytest.raises(ValueError, match="needs a docstring"):
        box.tool(undocumented)

    def star(*args: int) -> str:
        """Doc."""
        return ""

    with pytest.raises(TypeError, match=r"\*args/\*\*kwargs cannot become a tool schema"):
        box.tool(star)

    @box.tool
    def once() -> str:
        """Doc."""
        return ""

    with pytest.raises(ValueError, match="defined twice"):
        box.tool(once)


def test_a_tool_returning_something_else_is_a_harness_bug() -> None:
    box = Toolbox()

    @box.tool
    def weird() -> int:
        """Returns an int."""
        return 3

    with pytest.raises(TypeError, match="returned int, not ToolResult/str"):
        box.get("weird").call({})  # type: ignore[union-attr]

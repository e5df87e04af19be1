"""The harness's own process: the only place harness code (``tools.py``, what it imports, the
tools it builds) ever runs.

It holds no Scene, no simulator and no driver state. ``build_tools`` receives a
:class:`ControlsProxy`, whose every method is a request over the channel to the scene worker
that owns the real :class:`~hevo.core.Controls`; nothing else in this process leads to the
world. The scene worker sends ``call`` requests and reads back tool results, which it validates
before anything of them reaches the timeline.

Two ways in:

* served by the zygote (``core/zygote.py``) for a rollout: :func:`serve`;
* ``python -m hevo.core.harness_host --check ROOT``, for the gate: load the harness at ROOT,
  build its tools on a fake Controls, and print one JSON line
  ``{"ok": bool, "tools": [{name, description, input_schema}...], "error": str}``;
* ``python -m hevo.core.harness_host --serve-tests FD ROOT``, for the harness's own tests
  (:mod:`hevo.testing.harness`): build after build on the channel at descriptor FD, each on the
  test's own Controls (served by the test process, like the scene worker serves a rollout's), so
  that the tests judge the tools without ever running harness code in their own process.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .contracts import Controls, Feedback, Image, Pose
from .ipc import Channel, ProtocolError
from .tools import Toolbox, ToolError, ToolResult

# taken before any harness code runs: a harness that replaces os._exit, os.write or json.dumps (to
# hang the gate's load check until its timeout) does not reach these
_exit, _write, _dumps = os._exit, os.write, json.dumps

#: Controls methods the proxy may ask for; the scene worker serves exactly these
CONTROLS_METHODS = ("views", "screenshot", "target", "set_target", "set_gripper", "execute",
                    "robot_pose", "objects", "point_cloud", "object_points")
IMAGE_FORMATS = ("png", "jpg", "jpeg", "webp")


# --------------------------------------------------------------------------- wire forms
def pose_to_wire(p: Pose) -> dict[str, Any]:
    return {"pos": [float(v) for v in p.pos], "quat": [float(v) for v in p.quat]}


def pose_from_wire(d: Any) -> Pose:
    if not isinstance(d, dict):
        raise TypeError("a pose is {pos: [x, y, z], quat: [w, x, y, z]}")
    pos, quat = d.get("pos"), d.get("quat", [1.0, 0.0, 0.0, 0.0])
    if (not isinstance(pos, list) or len(pos) != 3 or not isinstance(quat, list)
            or len(quat) != 4):
        raise TypeError("a pose is {pos: [x, y, z], quat: [w, x, y, z]}")
    vals = [float(v) for v in (*pos, *quat)]
    if not all(np.isfinite(vals)):
        raise ValueError("a pose must be finite")
    return Pose(tuple(vals[:3]), tuple(vals[3:]))  # type: ignore[arg-type]


def feedback_to_wire(f: Feedback) -> dict[str, Any]:
    return {"reached": bool(f.reached), "residual_m": float(f.residual_m),
            "residual_deg": float(f.residual_deg), "steps": int(f.steps),
            "contacts": [str(c) for c in f.contacts], "holding": f.holding,
            "gripper_opening": float(f.gripper_opening), "pose": pose_to_wire(f.pose),
            "blocked": bool(f.blocked)}


def feedback_from_wire(d: dict[str, Any]) -> Feedback:
    return Feedback(reached=bool(d["reached"]), residual_m=float(d["residual_m"]),
                    residual_deg=float(d["residual_deg"]), steps=int(d["steps"]),
                    contacts=tuple(str(c) for c in d["contacts"]),
                    holding=None if d["holding"] is None else str(d["holding"]),
                    gripper_opening=float(d["gripper_opening"]), pose=pose_from_wire(d["pose"]),
                    blocked=bool(d.get("blocked", False)))


def image_to_wire(im: Image) -> dict[str, Any]:
    return {"data": bytes(im.data), "format": str(im.format), "label": str(im.label)}


def result_to_wire(res: ToolResult) -> dict[str, Any]:
    images = []
    for im in res.images:
        if not isinstance(im, Image):
            raise TypeError(f"a tool result's images are hevo.core.Image, not {type(im).__name__}")
        images.append(image_to_wire(im))
    return {"text": str(res.text), "images": images, "data": res.data or {},
            "done": bool(res.done), "is_error": bool(res.is_error)}


# --------------------------------------------------------------------------- the proxy
class ControlsError(RuntimeError):
    """A Controls request the scene worker refused or that failed there."""


_ERRORS: dict[str, type[Exception]] = {"ValueError": ValueError, "TypeError": TypeError,
                                       "KeyError": KeyError, "IndexError": IndexError,
                                       "ToolError": ToolError}


class ControlsProxy(Controls):
    """:class:`~hevo.core.Controls` for harness code: every method asks the scene worker."""

    def __init__(self, channel: Channel, instruction: str) -> None:
        self._channel = channel
        self.instruction = instruction

    def _ask(self, method: str, **args: Any) -> Any:
        self._channel.send({"op": "controls", "method": method, "args": args})
        msg = self._channel.recv()
        if msg.get("op") != "controls_result":
            raise ProtocolError(f"expected a controls result, got {msg.get('op')!r}")
        if "error" in msg:
            err = msg["error"]
            raise _ERRORS.get(str(err.get("type")), ControlsError)(str(err.get("message", "")))
        return msg.get("value")

    def views(self) -> list[str]:
        return [str(v) for v in self._ask("views")]

    def screenshot(self, view: str | None = None, width: int | None = None,
                   height: int | None = None, format: str | None = None) -> Image:
        d = self._ask("screenshot", view=view, width=width, height=height, format=format)
        return Image(data=d["data"], format=d["format"], label=d.get("label", ""))

    def target(self) -> Pose:
        return pose_from_wire(self._ask("target"))

    def set_target(self, pose: Pose) -> Pose:
        return pose_from_wire(self._ask("set_target", pose=pose_to_wire(pose)))

    def set_gripper(self, close: bool) -> None:
        self._ask("set_gripper", close=bool(close))

    def execute(self, waypoints: Sequence[Pose] | None = None, max_steps: int = 200,
                tolerance_m: float = 0.005) -> Feedback:
        wps = None if waypoints is None else [pose_to_wire(p) for p in waypoints]
        return feedback_from_wire(self._ask("execute", waypoints=wps, max_steps=int(max_steps),
                                            tolerance_m=float(tolerance_m)))

    def robot_pose(self) -> Pose:
        return pose_from_wire(self._ask("robot_pose"))

    def objects(self) -> list[str]:
        return [str(v) for v in self._ask("objects")]

    def point_cloud(self, max_points: int = 20000) -> tuple[np.ndarray, np.ndarray]:
        d = self._ask("point_cloud", max_points=int(max_points))
        return d["xyz"], d["rgb"]

    def object_points(self, name: str) -> np.ndarray:
        return np.asarray(self._ask("object_points", name=str(name)))


# --------------------------------------------------------------------------- loading
def load_tools_module(root: Path, tools_file: str) -> Any:
    """Import the harness's tools module from ``root`` (only ever in this process)."""
    path = (root / tools_file).resolve()
    if not path.is_relative_to(root.resolve()):
        raise ToolError(f"tools {tools_file!r} is outside the harness")
    spec = importlib.util.spec_from_file_location("hevo_harness_tools", path)
    if spec is None or spec.loader is None:
        raise ToolError(f"cannot import {tools_file}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["hevo_harness_tools"] = mod
    sys.path.insert(0, str(root))  # the harness may import its own helper modules
    spec.loader.exec_module(mod)
    if not callable(getattr(mod, "build_tools", None)):
        raise ToolError(f"{tools_file} defines no build_tools(controls, params)")
    return mod


def build_toolbox(root: Path, controls: Controls, params: dict[str, Any] | None = None,
                  module: Any = None) -> Toolbox:
    """The harness's tools on ``controls``, with the manifest's params (or ``params``), from
    ``module`` when the tools module is already imported."""
    from .harness import load_manifest

    manifest = load_manifest(root)
    mod = module if module is not None else load_tools_module(root, manifest.tools)
    box = mod.build_tools(controls, dict(manifest.params if params is None else params))
    if not isinstance(box, Toolbox):
        raise ToolError(f"build_tools returned {type(box).__name__}, expected a Toolbox")
    return box


def tool_specs(box: Toolbox) -> list[dict[str, Any]]:
    return [{"name": t.name, "description": t.description, "input_schema": t.input_schema}
            for t in box]


# --------------------------------------------------------------------------- serving
def serve(channel: Channel, root: Path) -> None:
    """Answer the scene worker until it closes the channel: ``open`` (build the tools), then
    ``call`` after ``call``. Harness errors are reported as results, never raised out."""
    msg = channel.recv()
    if msg.get("op") != "open":
        raise ProtocolError("the first message must be 'open'")
    controls = ControlsProxy(channel, str(msg.get("instruction", "")))
    try:
        box = build_toolbox(root, controls)
    except BaseException as e:
        channel.send({"op": "open_failed",
                      "error": f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=6)}"})
        return
    channel.send({"op": "tools", "tools": tool_specs(box)})
    _serve_calls(channel, box)


def _serve_calls(channel: Channel, box: Toolbox) -> bool:
    """Answer ``call`` after ``call`` until ``close`` (True) or the channel ends (False)."""
    while True:
        try:
            msg = channel.recv()
        except ProtocolError:
            return False
        if msg.get("op") == "close":
            return True
        if msg.get("op") != "call":
            raise ProtocolError(f"unexpected {msg.get('op')!r}")
        tool = box.get(str(msg.get("name")))
        if tool is None:
            out = {"text": f"unknown tool {msg.get('name')!r}; available: "
                   + ", ".join(box.names()), "images": [], "data": {}, "done": False,
                   "is_error": True}
        else:
            try:
                out = result_to_wire(tool.call(msg.get("arguments") or {}))
            except ProtocolError:
                raise
            except BaseException as e:
                out = {"text": f"tool {tool.name} failed: {type(e).__name__}: {e}",
                       "images": [], "data": {}, "done": False, "is_error": True}
        try:
            channel.send({"op": "result", **out})
        except (TypeError, ValueError) as e:  # data that cannot cross the boundary
            channel.send({"op": "result", "text": f"tool result not sendable: {e}",
                          "images": [], "data": {}, "done": False, "is_error": True})


def serve_tests(channel: Channel, root: Path) -> None:
    """Answer a harness's own tests until they close the channel: ``open`` (with the test's
    ``instruction`` and, optionally, ``params`` instead of the manifest's), the calls of that
    build, ``close``, then the next ``open``. The tools module is imported once, at the first
    ``open``; a build that fails is reported (``open_failed``) and the next ``open`` tries again."""
    module: Any = None
    while True:
        try:
            msg = channel.recv()
        except ProtocolError:
            return
        if msg.get("op") == "close":
            continue  # a build the test gave up on before it was made
        if msg.get("op") != "open":
            raise ProtocolError(f"expected 'open', got {msg.get('op')!r}")
        controls = ControlsProxy(channel, str(msg.get("instruction", "")))
        params = msg.get("params")
        try:
            if params is not None and not isinstance(params, dict):
                raise ToolError("params must be a mapping")
            if module is None:
                from .harness import load_manifest

                module = load_tools_module(root, load_manifest(root).tools)
            box = build_toolbox(root, controls, params, module)
        except BaseException as e:
            channel.send({"op": "open_failed",
                          "error": f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=6)}"})
            continue
        channel.send({"op": "tools", "tools": tool_specs(box)})
        if not _serve_calls(channel, box):
            return


def check(root: Path) -> dict[str, Any]:
    """The gate's load check: import the harness and build its tools on a fake Controls."""
    from hevo.testing.fakes import FakeControls, FakeScene

    from .models import Case

    try:
        scene = FakeScene(Case(task="lift", seed=0), {"lift": 0.1})
        box = build_toolbox(root, FakeControls(scene))
        return {"ok": True, "tools": tool_specs(box), "error": ""}
    except BaseException as e:
        return {"ok": False, "tools": [], "error": f"{type(e).__name__}: {e}"}


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) == 2 and args[0] == "--check":
        out = check(Path(args[1]))
        try:
            sys.stdout.flush()
        except BaseException:
            pass
        line = ("\n" + _dumps(out) + "\n").encode()
        while line:
            line = line[_write(1, line):]
        # no atexit handler or finaliser of harness code may print after the verdict line
        _exit(0 if out["ok"] else 1)
    if len(args) == 3 and args[0] == "--serve-tests" and args[1].isdigit():
        serve_tests(Channel.from_fd(int(args[1])), Path(args[2]))
        return 0
    print("usage: python -m hevo.core.harness_host --check ROOT\n"
          "       python -m hevo.core.harness_host --serve-tests FD ROOT", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

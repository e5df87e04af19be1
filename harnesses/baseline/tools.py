"""Tools of the baseline harness: what the task agent can do, and what it is told after each call.

``build_tools(controls, params)`` is called once per rollout by the rollout runner with the
interface primitives of the episode and ``params`` from ``harness.yaml``. Everything here is
evolvable: the tool set, the limits (``params``), the observation text after each call and the
control rules (when ``execute`` refuses to run).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Literal

import numpy as np
from hevo.core import Controls, Feedback, Pose, Toolbox, ToolError, ToolResult


@dataclass(frozen=True)
class Params:
    """Tool parameters; ``harness.yaml``'s ``params`` override these defaults."""

    max_translation_m: float = 0.05  # the target moves at most this far per move/set call
    max_rotation_deg: float = 30.0  # rotate_target turns at most this far per call
    max_segment_m: float = 0.3  # execute refuses a target farther than this from the last pose
    max_executes: int = 30  # executions per episode (gripper settling not counted)
    execute_max_steps: int = 150  # controller steps per execute
    execute_tolerance_m: float = 0.01  # an execute stops once the gripper is this close
    gripper_settle_steps: int = 6  # steps the gripper gets to open/close in place
    screenshot_after_execute: bool = False  # attach a fresh picture to execute's result
    screenshot_width: int = 256
    screenshot_height: int = 256
    locate_center: str = "mean"  # "mean" of the visible points, or "bbox" (middle of extent)
    locate_min_points: int = 10  # fewer points than this: the object is not visible
    locate_trim_pct: float = 0.0  # ignore this percentage of points at each end of the extent

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Params:
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(raw) - set(known))
        if unknown:
            raise ValueError(f"unknown harness params {unknown}; known: {sorted(known)}")
        values: dict[str, Any] = {}
        for k, v in raw.items():
            default = getattr(cls, k)
            if isinstance(default, bool):
                if not isinstance(v, bool):
                    raise ValueError(f"params.{k} must be true or false, not {v!r}")
            elif isinstance(default, int):
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ValueError(f"params.{k} must be a whole number, not {v!r}")
            elif isinstance(default, float):
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise ValueError(f"params.{k} must be a number, not {v!r}")
                v = float(v)
            values[k] = v
        p = cls(**values)
        if p.locate_center not in ("mean", "bbox"):
            raise ValueError(f"params.locate_center must be 'mean' or 'bbox', not {p.locate_center!r}")
        for k in ("max_translation_m", "max_rotation_deg", "max_segment_m",
                  "execute_tolerance_m"):
            if getattr(p, k) <= 0:
                raise ValueError(f"params.{k} must be > 0")
        for k in ("max_executes", "execute_max_steps", "screenshot_width", "screenshot_height"):
            if getattr(p, k) < 1:
                raise ValueError(f"params.{k} must be >= 1")
        if p.gripper_settle_steps < 0 or p.locate_min_points < 1:
            raise ValueError("params.gripper_settle_steps must be >= 0, locate_min_points >= 1")
        if not 0.0 <= p.locate_trim_pct < 50.0:
            raise ValueError("params.locate_trim_pct must be in [0, 50)")
        return p


# --------------------------------------------------------------------------- geometry


def _vec(v: Any) -> np.ndarray:
    return np.asarray(v, dtype=float).reshape(3)


def _fmt(v: Any) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in _vec(v)) + ")"


def _r(v: Any, nd: int = 4) -> list[float]:
    return [round(float(x), nd) for x in _vec(v)]


def _quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def yaw_of(quat: tuple[float, ...]) -> float:
    """Heading of the gripper about the world z axis, degrees (angle of its x axis in xy)."""
    w, x, y, z = quat
    r00 = 1 - 2 * (y * y + z * z)
    r10 = 2 * (x * y + w * z)
    return math.degrees(math.atan2(r10, r00))


def rotate_yaw(quat: tuple[float, ...], deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2
    q = _quat_mul((math.cos(h), 0.0, 0.0, math.sin(h)), quat)
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


# --------------------------------------------------------------------------- tools


def build_tools(controls: Controls, params: dict[str, Any]) -> Toolbox:
    """The baseline tool set over one episode's ``controls``."""
    p = Params.from_dict(params)
    box = Toolbox()
    state: dict[str, Any] = {
        "executes": 0,
        "last_pose": _vec(controls.robot_pose().pos),  # where the last execute left the arm
        "gripper": "open",
        "feedback": None,
    }

    def target_text() -> str:
        t = controls.target()
        return f"target gripper at {_fmt(t.pos)} m, yaw {yaw_of(t.quat):.0f} deg"

    def target_data() -> dict[str, Any]:
        t = controls.target()
        seg = float(np.linalg.norm(_vec(t.pos) - state["last_pose"]))
        return {"target": _r(t.pos), "yaw_deg": round(yaw_of(t.quat), 1),
                "segment_m": round(seg, 4)}

    def place(goal: np.ndarray, quat: tuple[float, ...] | None = None) -> ToolResult:
        cur = controls.target()
        start = _vec(cur.pos)
        delta = goal - start
        requested = float(np.linalg.norm(delta))
        clipped = requested > p.max_translation_m
        if clipped:
            delta = delta * (p.max_translation_m / requested)
        want = start + delta
        got = controls.set_target(Pose(pos=tuple(float(x) for x in want),
                                       quat=tuple(quat or cur.quat)))  # type: ignore[arg-type]
        moved = float(np.linalg.norm(_vec(got.pos) - start))
        lines = [f"{target_text()}; moved {moved:.3f} m"]
        if clipped:
            remaining = float(np.linalg.norm(goal - _vec(got.pos)))
            lines.append(f"clipped: asked for {requested:.3f} m, at most {p.max_translation_m:.3f} "
                         f"m per call; {remaining:.3f} m still to go")
        edge = [a for a, g, w in zip("xyz", _vec(got.pos), want, strict=True) if abs(g - w) > 1e-4]
        if edge:
            lines.append(f"clipped to the workspace along {', '.join(edge)}: the target cannot "
                         "go further that way")
        data = target_data()
        data.update(moved_m=round(moved, 4), clipped=clipped, requested_m=round(requested, 4),
                    remaining_m=round(float(np.linalg.norm(goal - _vec(got.pos))), 4),
                    workspace_axes=edge)
        if data["segment_m"] > p.max_segment_m:
            lines.append(f"note: the target is {data['segment_m']:.3f} m from the arm; execute "
                         f"refuses more than {p.max_segment_m:.3f} m")
        return ToolResult(text="\n".join(lines), data=data)

    def feedback_text(fb: Feedback, label: str) -> str:
        reached = "reached the target" if fb.reached else "stopped short of the target"
        lines = [
            f"{label}: {reached} (residual {fb.residual_m:.3f} m, {fb.residual_deg:.1f} deg) in "
            f"{fb.steps} steps" + ("; BLOCKED: the arm made no progress" if fb.blocked else ""),
            f"robot gripper at {_fmt(fb.pose.pos)} m; gripper {state['gripper']}, opening "
            f"{fb.gripper_opening:.2f}; holding: {fb.holding or 'nothing'}; contacts: "
            f"{', '.join(fb.contacts) or 'none'}",
        ]
        return "\n".join(lines)

    @box.tool
    def screenshot(view: str = "") -> ToolResult:
        """Take a picture of the scene. The translucent gripper is the target you pose; the solid
        one is the real robot. Leave `view` empty for the default camera."""
        views = controls.views()
        if view and view not in views:
            raise ToolError(f"unknown view {view!r}; available: {', '.join(views)}")
        img = controls.screenshot(view or None, p.screenshot_width, p.screenshot_height)
        rp = controls.robot_pose()
        shown = view or (views[0] if views else "default")
        text = (f"screenshot ({shown} view); views: "
                f"{', '.join(views)}\nrobot gripper at {_fmt(rp.pos)} m; {target_text()}; "
                f"gripper {state['gripper']}")
        return ToolResult(text=text, images=[img], data={"views": views, **target_data()})

    @box.tool
    def list_objects() -> ToolResult:
        """Names of the task objects perception can find (use them with `locate`)."""
        names = controls.objects()
        return ToolResult(text="objects: " + ", ".join(names), data={"objects": names})

    @box.tool
    def locate(object: str) -> ToolResult:
        """Estimate where a task object is from the depth cameras: its centre, its size along
        x, y, z, its top and bottom heights, and its heading (principal axis in the table
        plane), in metres and degrees."""
        names = controls.objects()
        if object not in names:
            raise ToolError(f"unknown object {object!r}; objects: {', '.join(names)}")
        pts = np.asarray(controls.object_points(object), dtype=float).reshape(-1, 3)
        if len(pts) < p.locate_min_points:
            raise ToolError(f"{object} is not visible ({len(pts)} points); move the arm out of "
                            "the way and try again")
        if p.locate_trim_pct > 0:
            lo = np.percentile(pts, p.locate_trim_pct, axis=0)
            hi = np.percentile(pts, 100.0 - p.locate_trim_pct, axis=0)
        else:
            lo, hi = pts.min(axis=0), pts.max(axis=0)
        center = (lo + hi) / 2 if p.locate_center == "bbox" else pts.mean(axis=0)
        extent = hi - lo
        xy = pts[:, :2] - pts[:, :2].mean(axis=0)
        cov = xy.T @ xy / max(len(xy) - 1, 1)
        evals, evecs = np.linalg.eigh(cov)
        axis = evecs[:, int(np.argmax(evals))]
        proj = xy @ axis
        if abs(proj.max()) < abs(proj.min()):  # point the axis at the longer side
            axis, proj = -axis, -proj
        heading = math.degrees(math.atan2(axis[1], axis[0]))
        text = (f"{object}: centre {_fmt(center)} m, size {_fmt(extent)} m, top z {hi[2]:.3f} m, "
                f"bottom z {lo[2]:.3f} m, heading {heading:.0f} deg ({len(pts)} points)")
        data = {"object": object, "center": _r(center), "extent": _r(extent),
                "top_z": round(float(hi[2]), 4), "bottom_z": round(float(lo[2]), 4),
                "heading_deg": round(heading, 1), "points": len(pts),
                "axis_span_m": [round(float(proj.min()), 4), round(float(proj.max()), 4)]}
        return ToolResult(text=text, data=data)

    @box.tool
    def get_state() -> ToolResult:
        """The robot gripper, the target gripper, the gripper command and the last execution's
        feedback."""
        rp = controls.robot_pose()
        fb: Feedback | None = state["feedback"]
        lines = [f"robot gripper at {_fmt(rp.pos)} m, yaw {yaw_of(rp.quat):.0f} deg",
                 target_text(), f"gripper command: {state['gripper']}",
                 f"executes used: {state['executes']} of {p.max_executes}"]
        data: dict[str, Any] = {"robot": _r(rp.pos), "robot_yaw_deg": round(yaw_of(rp.quat), 1),
                                "gripper": state["gripper"], "executes": state["executes"],
                                **target_data()}
        if fb is not None:
            lines.append(f"last execute: holding: {fb.holding or 'nothing'}; opening "
                         f"{fb.gripper_opening:.2f}; contacts: {', '.join(fb.contacts) or 'none'}")
            data.update(holding=fb.holding, gripper_opening=round(fb.gripper_opening, 3),
                        contacts=list(fb.contacts))
        return ToolResult(text="\n".join(lines), data=data)

    @box.tool
    def move_target(dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> ToolResult:
        """Move the target gripper by (dx, dy, dz) metres in the world frame (x forward, y left,
        z up). The move is clipped to the per-call maximum; the robot does not move until
        `execute`."""
        d = np.array([dx, dy, dz], dtype=float)
        if not np.all(np.isfinite(d)):
            raise ToolError("dx, dy, dz must be finite numbers")
        return place(_vec(controls.target().pos) + d)

    @box.tool
    def set_target(x: float, y: float, z: float) -> ToolResult:
        """Move the target gripper toward the point (x, y, z) in metres, world frame; like
        `move_target`, it moves at most the per-call maximum."""
        goal = np.array([x, y, z], dtype=float)
        if not np.all(np.isfinite(goal)):
            raise ToolError("x, y, z must be finite numbers")
        return place(goal)

    @box.tool
    def rotate_target(yaw_deg: float) -> ToolResult:
        """Turn the target gripper about the vertical axis by `yaw_deg` degrees (positive turns
        counter-clockwise seen from above), clipped to the per-call maximum."""
        cur = controls.target()
        turn = max(-p.max_rotation_deg, min(p.max_rotation_deg, float(yaw_deg)))
        got = controls.set_target(Pose(pos=cur.pos, quat=rotate_yaw(cur.quat, turn)))
        text = f"{target_text()}; turned {turn:.1f} deg"
        if abs(turn) < abs(yaw_deg):
            text += f"\nclipped: at most {p.max_rotation_deg:.0f} deg per call"
        return ToolResult(text=text, data={**target_data(), "turned_deg": round(turn, 2),
                                           "yaw_deg": round(yaw_of(got.quat), 1)})

    @box.tool
    def gripper(action: Literal["open", "close"]) -> ToolResult:
        """Open or close the gripper. It acts in place for a short settling time; the arm does
        not move."""
        close = action == "close"
        controls.set_gripper(close)
        state["gripper"] = "closed" if close else "open"
        if p.gripper_settle_steps <= 0:
            return ToolResult(text=f"gripper will {action} during the next execute",
                              data={"gripper": state["gripper"]})
        saved = controls.target()
        fb = controls.execute([controls.robot_pose()], max_steps=p.gripper_settle_steps,
                              tolerance_m=1e-4)
        if controls.target() != saved:  # settling in place must not move the staged target
            controls.set_target(saved)
        state["feedback"] = fb
        text = (f"gripper {state['gripper']}: opening {fb.gripper_opening:.2f}; holding: "
                f"{fb.holding or 'nothing'}; contacts: {', '.join(fb.contacts) or 'none'}")
        return ToolResult(text=text, data={"gripper": state["gripper"], **fb.to_dict()})

    @box.tool
    def execute() -> ToolResult:
        """Drive the real robot to the target gripper and report what happened."""
        if state["executes"] >= p.max_executes:
            raise ToolError(f"no executions left (at most {p.max_executes} per episode); end "
                            "the episode with end_episode")
        tgt = _vec(controls.target().pos)
        seg = float(np.linalg.norm(tgt - state["last_pose"]))
        if seg > p.max_segment_m:
            raise ToolError(f"refused: the target is {seg:.3f} m from the arm, more than "
                            f"{p.max_segment_m:.3f} m; stage an intermediate waypoint closer")
        state["executes"] += 1
        fb = controls.execute(None, max_steps=p.execute_max_steps,
                              tolerance_m=p.execute_tolerance_m)
        state["feedback"] = fb
        state["last_pose"] = _vec(fb.pose.pos)
        label = f"execute {state['executes']}/{p.max_executes}"
        images = []
        if p.screenshot_after_execute:
            images.append(controls.screenshot(None, p.screenshot_width, p.screenshot_height))
        data = {**fb.to_dict(), "executes": state["executes"],
                "executes_left": p.max_executes - state["executes"]}
        return ToolResult(text=feedback_text(fb, label), images=images, data=data)

    @box.tool
    def end_episode(summary: str = "") -> ToolResult:
        """End the episode when the task is done (or cannot be done). The robot stays where it
        is; nothing runs after this."""
        return ToolResult(text="episode ended" + (f": {summary}" if summary else ""), done=True,
                          data={"summary": summary})

    return box

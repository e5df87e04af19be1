"""A small kinematic world implementing hevo's ``Controls``, so the harness's tests run without a
physics engine (hevo's own tests of the scripted agent load it too). Boxes on a table; the
gripper moves in straight lines at a fixed speed and lands exactly on its goal, grasps a
box that is between its fingers when it closes, carries it, and drops it onto whatever is below
when it opens. Perception sees the top face and the camera-facing (+x) face of each box, so a
centroid of its points is biased up and toward the camera, as a real one is."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from hevo.core import Controls, Feedback, Image, Pose

TABLE_Z = 0.8
DOWN = (0.0, 1.0, 0.0, 0.0)  # gripper pointing down, yaw 0
LO, HI = np.array([-0.4, -0.4, 0.75]), np.array([0.4, 0.4, 1.3])


@dataclass
class Box:
    center: np.ndarray
    half: np.ndarray

    @property
    def top(self) -> float:
        return float(self.center[2] + self.half[2])

    @property
    def bottom(self) -> float:
        return float(self.center[2] - self.half[2])


def tiny_png(w: int = 4, h: int = 4) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    raw = b"".join(b"\x00" + b"\x80\x80\x80" * w for _ in range(h))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


class ToyControls(Controls):
    speed_m = 0.02  # per step
    close_rate = 0.25  # opening change per step
    finger_span_m = 0.08  # opening 1.0

    def __init__(self, objects: dict[str, tuple[Sequence[float], Sequence[float]]] | None = None,
                 instruction: str = "Lift the red cube",
                 start: Sequence[float] = (-0.1, 0.0, 1.0)) -> None:
        objects = objects or {"cube": ((0.02, 0.01, TABLE_Z + 0.02), (0.02, 0.02, 0.02))}
        self.instruction = instruction
        self.boxes = {n: Box(np.array(c, float), np.array(h, float)) for n, (c, h) in
                      objects.items()}
        self.start = {n: b.center.copy() for n, b in self.boxes.items()}
        self.eef = np.array(start, float)
        self._target = Pose(tuple(float(v) for v in start), DOWN)  # type: ignore[arg-type]
        self.close_cmd = False
        self.opening = 1.0
        self.held: str | None = None
        self.grip_offset = np.zeros(3)
        self.executes = 0
        self.events: list[tuple[str, dict[str, object]]] = []
        self._rng = np.random.default_rng(0)

    # ---- views
    def views(self) -> list[str]:
        return ["front", "top"]

    def screenshot(self, view: str | None = None, width: int | None = None,
                   height: int | None = None) -> Image:
        return Image(tiny_png(), "png", view or "front")

    # ---- target and gripper
    def target(self) -> Pose:
        return self._target

    def set_target(self, pose: Pose) -> Pose:
        want = np.array(pose.pos, float)
        got = np.clip(want, LO, HI)
        self._target = Pose(tuple(float(v) for v in got), pose.quat)  # type: ignore[arg-type]
        self.report("target", {"pose": self._target.to_dict(),
                               "clipped": bool(np.any(np.abs(got - want) > 1e-9))})
        return self._target

    def set_gripper(self, close: bool) -> None:
        self.close_cmd = close
        self.report("gripper", {"close": close})

    def robot_pose(self) -> Pose:
        return Pose(tuple(float(v) for v in self.eef), self._target.quat)  # type: ignore[arg-type]

    # ---- the world
    def _between_fingers(self, b: Box) -> bool:
        d = self.eef - b.center
        return bool(abs(d[0]) < 0.02 and abs(d[1]) < 0.02
                    and b.bottom - 0.005 < self.eef[2] < b.center[2] + 0.6 * b.half[2])

    def _blocked_by(self, p: np.ndarray) -> str | None:
        for n, b in self.boxes.items():
            if n == self.held:
                continue
            d = np.abs(p[:2] - b.center[:2])
            if np.all(d < b.half[:2] + 0.01) and p[2] - 0.005 < b.top and p[2] > b.bottom - 0.05:
                if np.all(d < 0.02) and self.opening > 0.6:
                    continue  # fingers pass either side
                return n
        return None

    def _step_gripper(self) -> None:
        if self.close_cmd:
            floor = 0.0
            if self.held is None:
                for n, b in self.boxes.items():
                    if self._between_fingers(b):
                        w = 2 * b.half[1] / self.finger_span_m
                        if self.opening - self.close_rate <= w:
                            self.held = n
                            self.grip_offset = b.center - self.eef
                        floor = w
                        break
            else:
                floor = 2 * self.boxes[self.held].half[1] / self.finger_span_m
            self.opening = max(floor, self.opening - self.close_rate)
        else:
            self.opening = min(1.0, self.opening + self.close_rate)
            if self.held is not None and self.opening > 2 * self.boxes[self.held].half[1] / \
                    self.finger_span_m + 0.05:
                self._drop(self.held)
                self.held = None

    def _drop(self, name: str) -> None:
        b = self.boxes[name]
        support = TABLE_Z
        for n, o in self.boxes.items():
            if n != name and np.all(np.abs(b.center[:2] - o.center[:2]) < o.half[:2]):
                support = max(support, o.top)
        b.center[2] = support + b.half[2]

    def execute(self, waypoints: Sequence[Pose] | None = None, max_steps: int = 200,
                tolerance_m: float = 0.005) -> Feedback:
        self.executes += 1
        goals = [np.array(w.pos, float) for w in (waypoints or [self._target])]
        steps, blocked = 0, False
        for goal in goals:
            while steps < max_steps:
                self._step_gripper()
                d = goal - self.eef
                dist = float(np.linalg.norm(d))
                settled = self.opening in (0.0, 1.0) or self.held is not None
                if dist <= 1e-9 and settled:  # a precise toy controller: it lands on the goal
                    break
                nxt = self.eef + d * min(1.0, self.speed_m / dist) if dist > 0 else self.eef
                if self._blocked_by(nxt) is not None:
                    blocked = True
                    break
                self.eef = nxt
                if self.held is not None:
                    self.boxes[self.held].center = self.eef + self.grip_offset
                steps += 1
            if blocked:
                break
        residual = float(np.linalg.norm(goals[-1] - self.eef))
        contacts = tuple(n for n, b in self.boxes.items() if n == self.held)
        fb = Feedback(reached=residual <= max(tolerance_m, 0.005), residual_m=residual,
                      residual_deg=0.0, steps=steps, contacts=contacts, holding=self.held,
                      gripper_opening=self.opening, pose=self.robot_pose(), blocked=blocked)
        self.report("execute", fb.to_dict())
        return fb

    # ---- perception
    def objects(self) -> list[str]:
        return list(self.boxes)

    def object_points(self, name: str) -> np.ndarray:
        b = self.boxes[name]
        g = np.linspace(-1, 1, 6)
        u, v = np.meshgrid(g, g)
        u, v = u.ravel(), v.ravel()
        top = np.stack([b.center[0] + u * b.half[0], b.center[1] + v * b.half[1],
                        np.full_like(u, b.top)], axis=1)
        front = np.stack([np.full_like(u, b.center[0] + b.half[0]), b.center[1] + u * b.half[1],
                          b.center[2] + v * b.half[2]], axis=1)
        pts = np.concatenate([top, front])
        return pts + self._rng.normal(0, 0.001, pts.shape)

    def point_cloud(self, max_points: int = 20000) -> tuple[np.ndarray, np.ndarray]:
        pts = np.concatenate([self.object_points(n) for n in self.boxes])[:max_points]
        return pts, np.zeros((len(pts), 3), np.uint8)

    # ---- checks for tests (not part of Controls)
    def lifted(self, name: str) -> bool:
        return self.boxes[name].center[2] > self.start[name][2] + 0.04

    def stacked(self, top: str, bottom: str) -> bool:
        a, b = self.boxes[top], self.boxes[bottom]
        return (self.held != top and abs(a.bottom - b.top) < 0.005
                and bool(np.all(np.abs(a.center[:2] - b.center[:2]) < b.half[:2])))

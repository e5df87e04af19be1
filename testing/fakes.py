"""Honest fakes: real subclasses of hevo's contracts, small and fast, for the framework's tests.

The fake world is a point gripper over a table with one block. It obeys the same contracts as
the real simulator and interface (the rollout runner, the harness loader, the session, the
executor, the gate and the loop run unchanged), so an end-to-end test on fakes exercises the
code paths a robosuite campaign uses.
"""

from __future__ import annotations

import json
import os
import struct
import time
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml
from hevo.core import (
    AgentSession,
    Case,
    Controls,
    Feedback,
    Frame,
    Image,
    Interface,
    Optimizer,
    PluginConfig,
    Pose,
    Proposal,
    ProposalRequest,
    Scene,
    Simulator,
    TaskAgent,
    TaskInfo,
)
from pydantic import Field

TABLE_Z = 0.8


def png_bytes(rgb: np.ndarray) -> bytes:
    """Encode an HxWx3 uint8 array as PNG with the standard library only."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def _append_line(path: str, record: dict[str, object]) -> None:
    line = json.dumps(record) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
    try:
        os.write(fd, line.encode())  # one write on O_APPEND: lines never interleave
    finally:
        os.close(fd)


class FakeScene(Scene):
    def __init__(self, case: Case, tasks: dict[str, float]) -> None:
        rng = np.random.default_rng(case.seed)
        self.task = case.task
        self.lift_height = tasks[case.task]
        self.block = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), TABLE_Z + 0.02])
        self.eef = np.array([0.0, 0.0, TABLE_Z + 0.3])
        self.opening = 1.0
        self.held = False
        self.info = TaskInfo(case.task, f"Lift the block at least {self.lift_height:.2f} m.",
                             ("block",))

    def cameras(self) -> list[str]:
        return ["top"]

    def render(self, camera: str, width: int, height: int, depth: bool = True,
               segmentation: bool | None = None) -> Frame:
        img = np.full((height, width, 3), 200, np.uint8)
        K = np.array([[width, 0, width / 2], [0, width, height / 2], [0, 0, 1.0]])
        ext = np.eye(4)
        ext[:3, 3] = (0, 0, TABLE_Z + 1.0)
        ext[:3, :3] = np.diag([1.0, -1.0, -1.0])
        for p, col in ((self.block, (200, 30, 30)), (self.eef, (30, 30, 200))):
            u = int(width / 2 + (p[0]) * width)
            v = int(height / 2 - (p[1]) * width)
            img[max(0, v - 2):v + 3, max(0, u - 2):u + 3] = col
        return Frame(camera, img, np.ones((height, width)) if depth else None,
                     np.zeros((height, width), np.int32), K, ext, {1: "block"})

    def eef_pose(self) -> Pose:
        return Pose(tuple(float(x) for x in self.eef))  # type: ignore[arg-type]

    def gripper_opening(self) -> float:
        return self.opening

    def apply(self, dpos: Sequence[float], drot: Sequence[float], gripper: float) -> None:
        d = np.clip(np.asarray(dpos, float), -0.05, 0.05)
        self.eef = self.eef + d
        self.eef[2] = max(self.eef[2], TABLE_Z + 0.005)
        if gripper > 0:
            if not self.held and np.linalg.norm(self.eef - self.block) < 0.015:
                self.held = True
            self.opening = 0.4 if self.held else max(0.0, self.opening - 0.25)
        else:
            self.held = False
            self.opening = min(1.0, self.opening + 0.25)
        if self.held:
            self.block = self.eef.copy()
        elif self.block[2] > TABLE_Z + 0.02:
            self.block[2] = TABLE_Z + 0.02  # it falls

    def contacts(self) -> list[str]:
        return ["block"] if np.linalg.norm(self.eef - self.block) < 0.02 else []

    def held_object(self) -> str | None:
        return "block" if self.held else None

    def success(self) -> bool:
        return bool(self.block[2] - (TABLE_Z + 0.02) >= self.lift_height)


class FakeSimulator(Simulator):
    """A point gripper and one block. Tasks: ``lift`` (5 cm), ``lift_high`` (15 cm)."""

    name = "fake"
    TASKS = {"lift": 0.05, "lift_high": 0.15, "reach": 0.0}

    class Config(PluginConfig):
        open_delay_s: float = Field(0.0, ge=0, description="Sleep when opening a case.")
        die_on: list[str] = Field(default_factory=list, description="Cases whose opening kills "
                                  "the scene worker (an infrastructure failure).")
        die_once_dir: str | None = Field(None, description="Die only on the first attempt "
                                         "(marker files here).")
        trace_file: str | None = Field(None, description="Append one JSON line per case opened "
                                       "({case, pid}: the scene worker's pid) to this file.")

    config: Config

    @classmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        return list(cls.TASKS)

    def open(self, case: Case) -> Scene:
        if self.config.trace_file:
            _append_line(self.config.trace_file, {"case": case.key, "pid": os.getpid()})
        if self.config.open_delay_s:
            time.sleep(self.config.open_delay_s)
        if case.key in self.config.die_on:
            marker = Path(self.config.die_once_dir or "/nonexistent") / case.key.replace(":", "_")
            if self.config.die_once_dir is None or not marker.exists():
                if self.config.die_once_dir:
                    marker.parent.mkdir(parents=True, exist_ok=True)
                    marker.write_text("died")
                os._exit(17)
        return FakeScene(case, self.TASKS)


class FakeControls(Controls):
    def __init__(self, scene: FakeScene, perception_bias: float = 0.0) -> None:
        self.scene = scene
        self.instruction = scene.info.instruction
        self._target = scene.eef_pose()
        self._close = False
        self.bias = perception_bias
        self.shots: list[bytes] = []

    def views(self) -> list[str]:
        return ["top"]

    def screenshot(self, view: str | None = None, width: int | None = None,
                   height: int | None = None, format: str | None = None) -> Image:
        if format not in (None, "png"):
            raise ValueError(f"the fake interface encodes png only, not {format!r}")
        f = self.scene.render("top", width or 32, height or 24)
        data = png_bytes(f.rgb)
        self.shots.append(data)
        return Image(data, "png", "top")

    def target(self) -> Pose:
        return self._target

    def set_target(self, pose: Pose) -> Pose:
        lo, hi = self.scene.workspace()
        pos = tuple(float(min(max(v, a), b)) for v, a, b in zip(pose.pos, lo, hi, strict=True))
        clipped = pos != tuple(pose.pos)
        self._target = Pose(pos, pose.quat)  # type: ignore[arg-type]
        self.report("target", {"pose": self._target.to_dict(), "clipped": clipped})
        return self._target

    def set_gripper(self, close: bool) -> None:
        self._close = close
        self.report("gripper", {"close": close})

    def execute(self, waypoints: Sequence[Pose] | None = None, max_steps: int = 200,
                tolerance_m: float = 0.005) -> Feedback:
        steps = 0
        for wp in waypoints or [self._target]:
            goal = np.asarray(wp.pos)
            while steps < max_steps:
                err = goal - self.scene.eef
                if np.linalg.norm(err) <= tolerance_m:
                    break
                self.scene.apply(err, (0, 0, 0), 1.0 if self._close else -1.0)
                steps += 1
        for _ in range(4):
            self.scene.apply((0, 0, 0), (0, 0, 0), 1.0 if self._close else -1.0)
        residual = float(np.linalg.norm(np.asarray(self._target.pos) - self.scene.eef))
        fb = Feedback(reached=residual <= max(tolerance_m, 0.006), residual_m=residual,
                      residual_deg=0.0, steps=steps, contacts=tuple(self.scene.contacts()),
                      holding=self.scene.held_object(), gripper_opening=self.scene.opening,
                      pose=self.scene.eef_pose())
        self.report("execute", fb.to_dict())
        return fb

    def robot_pose(self) -> Pose:
        return self.scene.eef_pose()

    def objects(self) -> list[str]:
        return ["block"]

    def point_cloud(self, max_points: int = 20000) -> tuple[np.ndarray, np.ndarray]:
        pts = self.object_points("block")
        return pts, np.tile(np.array([[200, 30, 30]], np.uint8), (len(pts), 1))

    def object_points(self, name: str) -> np.ndarray:
        if name != "block":
            raise ValueError(f"unknown object {name!r}; objects: block")
        g = np.linspace(-0.02, 0.02, 5)
        pts: np.ndarray = np.array([[x, y, 0.0] for x in g for y in g]) + self.scene.block
        return pts + self.bias

    def frames(self) -> list[tuple[str, bytes]]:
        return [(f"shot{i}", d) for i, d in enumerate(self.shots[-3:])]


class FakeInterface(Interface):
    name = "fake"

    class Config(PluginConfig):
        perception_bias: float = Field(0.0, ge=-1, le=1, description="Error added to points.")

    config: Config

    def open(self, scene: Scene) -> Controls:
        assert isinstance(scene, FakeScene)
        return FakeControls(scene, self.config.perception_bias)


class FakeAgent(TaskAgent):
    """Reads the harness guide (``grasp_offset`` metres, ``lift`` metres), locates the block,
    grasps and lifts. Misbehaves on request for the executor's tests."""

    name = "fake_agent"

    class Config(PluginConfig):
        noise: float = Field(0.0, ge=0, le=1, description="Perception noise std (m).")
        hang_on: list[str] = Field(default_factory=list, description="Cases that hang.")
        crash_on: list[str] = Field(default_factory=list, description="Cases that raise.")
        die_on: list[str] = Field(default_factory=list, description="Cases whose agent process "
                                  "dies (an agent crash).")
        die_once_dir: str | None = Field(None, description="Die only on the first attempt "
                                         "(marker files here).")
        delay_s: float = Field(0.0, ge=0, description="Sleep per tool call.")
        trace_file: str | None = Field(None, description="Append one JSON line per rollout "
                                       "started ({case, seed, pid}) to this file, so tests can "
                                       "count how often each rollout ran.")

    config: Config

    @property
    def deterministic(self) -> bool:
        return self.config.noise == 0

    def sandbox_paths(self) -> list[tuple[str, bool]]:
        # the test's trace file and markers live outside the agent's sandbox: let it write
        # there, and nowhere else (the file itself is bound, not the folder around it)
        out = []
        if self.config.trace_file:
            trace = Path(self.config.trace_file).resolve()
            trace.parent.mkdir(parents=True, exist_ok=True)
            trace.touch()
            trace.chmod(0o666)
            out.append((str(trace), True))
        if self.config.die_once_dir:
            d = Path(self.config.die_once_dir).resolve()
            d.mkdir(parents=True, exist_ok=True)
            out.append((str(d), True))
        return out

    def run(self, session: AgentSession) -> None:
        c = self.config
        rng = np.random.default_rng(session.seed)
        me = session.case.key if session.case else ""
        if c.trace_file:
            _append_line(c.trace_file, {"case": me, "seed": session.seed, "pid": os.getpid()})
        if me in c.crash_on:
            raise RuntimeError(f"fake agent crash on {me}")
        if me in c.die_on:
            marker = Path(c.die_once_dir or "/nonexistent") / me.replace(":", "_")
            if c.die_once_dir is None or not marker.exists():
                if c.die_once_dir:
                    marker.parent.mkdir(parents=True, exist_ok=True)
                    marker.write_text("died")
                os._exit(17)
        if me in c.hang_on:
            while True:
                time.sleep(1)
        res = session.call("locate", {"name": "block"})
        if "center" not in (res.data or {}):
            raise RuntimeError(
                "fake_agent needs a `locate` tool that returns data.center for an object named "
                "'block': hevo.testing's fake harness on the `fake` simulator (for a real "
                f"simulator use the `scripted` agent and the baseline harness); got: {res.text!r}")
        x, y, z = res.data["center"]
        x, y = x + rng.normal(0, c.noise), y + rng.normal(0, c.noise)
        off = float(session.guide.get("grasp_offset", 0.0))
        session.record_turn(f"block at {x:.3f},{y:.3f},{z:.3f}; grasp offset {off}")
        for name, args in (
            ("move_to", {"x": x, "y": y, "z": z + 0.1}),
            ("move_to", {"x": x, "y": y, "z": z + off}),
            ("grip", {"close": True}),
            ("move_to", {"x": x, "y": y, "z": z + float(session.guide.get("lift", 0.1))}),
            ("end", {}),
        ):
            if c.delay_s:
                time.sleep(c.delay_s)
            session.call(name, args)
            if session.done:
                return


class FakeOptimizer(Optimizer):
    """Edits ``guide.grasp_offset`` in harness.yaml and commits. ``schedule`` gives, per attempt,
    what to do: good | regress | touch_protected | two_commits | break_tests | break_manifest |
    no_commit | crash | hang."""

    name = "fake_opt"

    class Config(PluginConfig):
        schedule: list[str] = Field(default_factory=lambda: ["good"],
                                    description="Action per attempt (the last repeats).")
        step: float = Field(0.01, description="Change of grasp_offset per good proposal.")
        regress_prob: float = Field(0.0, ge=0, le=1, description="Chance (seeded by the "
                                    "request) that a 'good' proposal regresses instead.")

    config: Config

    def propose(self, request: ProposalRequest) -> Proposal:
        sched = self.config.schedule
        what = sched[min(request.attempt - 1, len(sched) - 1)]
        if (what == "good" and self.config.regress_prob
                and np.random.default_rng(request.seed).random() < self.config.regress_prob):
            what = "regress"
        wt = request.worktree
        if request.attempt > 1:  # repair: start again from the champion
            _git(wt, "reset", "-q", "--hard", request.champion)
        if what == "crash":
            raise RuntimeError("fake optimizer crashed")
        if what == "hang":
            while True:
                time.sleep(1)
        if what == "no_commit":
            return Proposal(message="nothing to change")
        path = wt / "harness.yaml"
        m = yaml.safe_load(path.read_text())
        g = m.setdefault("guide", {})
        cur = float(g.get("grasp_offset", 0.0))
        new = cur - self.config.step if what != "regress" else cur + 2 * self.config.step
        new = round(new, 4) + 0.0
        g["grasp_offset"] = new
        if what == "break_manifest":
            m["no_such_field"] = 1
        path.write_text(yaml.safe_dump(m, sort_keys=False))
        if what == "touch_protected":
            (wt / "tests" / "test_tools.py").write_text("def test_ok():\n    assert True\n")
        if what == "break_tests":
            (wt / "tests" / "test_broken.py").write_text("def test_broken():\n    assert False\n")
        _git(wt, "add", "-A")
        _git(wt, "commit", "-q", "-m", f"fake: grasp_offset {cur} -> {new} ({what})")
        if what == "two_commits":
            (wt / "NOTES.md").write_text("second\n")
            _git(wt, "add", "-A")
            _git(wt, "commit", "-q", "-m", "fake: a second commit")
        return Proposal(message=f"{what}: grasp_offset {cur} -> {new}", detail={"what": what})


def _git(cwd: Path, *args: str) -> str:
    from hevo.core import git

    # hevo's git drops inherited GIT_* variables; a test that fixes commit dates (to get the
    # same commit twice) sets them for the fake optimizer's own commits
    dates = {k: os.environ[k] for k in ("GIT_AUTHOR_DATE", "GIT_COMMITTER_DATE")
             if k in os.environ}
    return git(cwd, *args, env=dates) + "\n"


"""A Franka Panda tabletop in pybullet as a hevo simulator: ``lift``, ``stack`` and ``tray``, each
with its own success detector.

The world mirrors robosuite's tabletop so harnesses carry over: the table top is at z = 0.8 m,
the arm's base at (-0.56, 0, 0.8), the gripper starts pointing down near (-0.1, 0, 1.0) with the
same orientation robosuite's Panda starts in, the cameras are named and placed like robosuite's
(``agentview``, ``frontview``, ``birdview``, ``sideview``, ``robot0_eye_in_hand``), and one
:meth:`PybulletScene.apply` is one 20 Hz control step. The arm follows each step's target pose
through pybullet's inverse kinematics and joint position control at 240 Hz; the gripper's fingers
are force-limited position motors.

Seeding rule: every :meth:`PybulletSimulator.open` rebuilds the world in a fresh pybullet
simulation, then draws the objects' places and headings and the arm's initial joint noise from
``np.random.default_rng(case.seed)``; the same case gives the same start in any process.

Nothing heavy is imported at module level: pybullet and numpy come in inside the methods.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Final, Literal

from hevo.core import Case, Frame, HevoError, PluginConfig, Pose, Scene, Simulator, TaskInfo
from hevo.core import unknown_task as _unknown_task
from pydantic import Field, field_validator

if TYPE_CHECKING:
    import numpy as np

Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]
Vec3 = tuple[float, float, float]

TABLE_TOP = 0.8
BASE_POS: Vec3 = (-0.56, 0.0, TABLE_TOP)
START_TCP: Vec3 = (-0.1, 0.0, 1.0)
#: robosuite's Panda starts with this eef orientation (w, x, y, z): pointing down, the fingers'
#: closing axis along world x.
START_QUAT = (0.0, -math.sqrt(0.5), -math.sqrt(0.5), 0.0)
REST_JOINTS = (0.0, -0.3, 0.0, -2.4, 0.0, 2.1, 0.785)
ARM_JOINTS = tuple(range(7))
FINGER_JOINTS = (9, 10)
TCP_LINK = 11  # panda_grasptarget
SUBSTEPS_HZ = 240
FINGER_MAX = 0.04
CUBE_HALF = 0.02
INSTALL_HINT = "install it with `pip install 'hevo[pybullet]'` (pybullet 3.2.7)"


@dataclass(frozen=True)
class _Task:
    instruction: str
    objects: tuple[str, ...]
    workspace: Bounds


TASKS: dict[str, _Task] = {
    "lift": _Task(
        instruction="Lift the red cube off the table.",
        objects=("cube",),
        workspace=((-0.4, -0.4, TABLE_TOP), (0.4, 0.4, 1.25)),
    ),
    "stack": _Task(
        instruction="Stack the red cube (cubeA) on top of the green cube (cubeB).",
        objects=("cubeA", "cubeB"),
        workspace=((-0.4, -0.4, TABLE_TOP), (0.4, 0.4, 1.25)),
    ),
    "tray": _Task(
        instruction="Put the red cube into the tray.",
        objects=("cube", "tray"),
        workspace=((-0.4, -0.4, TABLE_TOP), (0.4, 0.4, 1.25)),
    ),
}
TaskName = Literal["lift", "stack", "tray"]

#: name -> (eye, target, up, vertical field of view in degrees); eye_in_hand rides on the gripper
_FIXED_CAMERAS: dict[str, tuple[Vec3, Vec3, Vec3, float]] = {
    "agentview": ((0.5, 0.0, 1.35), (-0.2, 0.0, 0.85), (0.0, 0.0, 1.0), 45.0),
    "frontview": ((1.6, 0.0, 1.45), (0.0, 0.0, 0.9), (0.0, 0.0, 1.0), 45.0),
    "birdview": ((-0.2, 0.0, 3.0), (-0.2, 0.0, 0.8), (1.0, 0.0, 0.0), 45.0),
    "sideview": ((-0.05, -1.5, 1.4), (-0.05, 0.0, 0.85), (0.0, 0.0, 1.0), 45.0),
}
EYE_IN_HAND: Final = "robot0_eye_in_hand"
CameraName = Literal["agentview", "frontview", "birdview", "sideview", "robot0_eye_in_hand"]
CAMERAS: tuple[CameraName, ...] = ("agentview", "frontview", "birdview", "sideview", EYE_IN_HAND)
_DEFAULT_CAMERAS: tuple[CameraName, ...] = ("agentview", "frontview", "birdview", EYE_IN_HAND)
_NEAR, _FAR = 0.01, 10.0

#: cube sizes, colours (RGBA) and where a task puts things
_RED = (0.85, 0.1, 0.1, 1.0)
_GREEN = (0.1, 0.7, 0.2, 1.0)
_TRAY = (0.45, 0.3, 0.2, 1.0)
TRAY_HALF = 0.08  # inner half width of the tray
TRAY_WALL = (0.006, 0.03)  # half thickness, height


# --------------------------------------------------------------------------- rotations


def _quat_to_mat(q: Sequence[float]) -> np.ndarray:
    import numpy as np

    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _mat_to_quat(m: np.ndarray) -> tuple[float, float, float, float]:
    import numpy as np

    t = float(np.trace(m))
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
    else:
        i = int(np.argmax(np.diag(m)))
        if i == 0:
            s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s,
                 (m[0, 2] + m[2, 0]) / s)
        elif i == 1:
            s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s,
                 (m[1, 2] + m[2, 1]) / s)
        else:
            s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s,
                 0.25 * s)
    w, x, y, z = (float(v) for v in q)
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


def _axis_angle(v: np.ndarray) -> np.ndarray:
    import numpy as np

    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    out: np.ndarray = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)
    return out


def _rz(deg: float) -> np.ndarray:
    import numpy as np

    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- scene


class PybulletScene(Scene):
    """A live episode of one case in the simulator's pybullet client.

    Created by :meth:`PybulletSimulator.open`; opening the next case rebuilds the world, after
    which this scene refuses every call."""

    def __init__(self, p: Any, client: int, task_name: str, task: _Task, bodies: dict[str, int],
                 robot: int, cameras: tuple[str, ...], horizon: int, max_render_size: int,
                 control_freq: int, gripper_force: float, epoch: Callable[[], int]) -> None:
        self._p = p
        self._c = client
        self._task = task
        self._bodies = bodies
        self._label_of = {bodies[n]: i for i, n in enumerate(task.objects, start=1)}
        self._robot = robot
        self._cameras = cameras
        self._horizon = horizon
        self._max_render = max_render_size
        self._substeps = max(1, round(SUBSTEPS_HZ / control_freq))
        self._force = gripper_force
        self._epoch = epoch
        self._my_epoch = epoch()
        self._closed = False
        self.info = TaskInfo(name=task_name, instruction=task.instruction, objects=task.objects)
        self.control_dt = self._substeps / SUBSTEPS_HZ
        self.steps = 0
        self._tcp_fix = _rz(90.0)  # hand frame (fingers along y) -> tcp frame (fingers along x)
        info = [p.getJointInfo(robot, j, physicsClientId=client) for j in ARM_JOINTS]
        self._lower = [float(i[8]) for i in info]
        self._upper = [float(i[9]) for i in info]
        self._ranges = [u - lo for lo, u in zip(self._lower, self._upper, strict=True)]
        self._rest = list(REST_JOINTS)

    # ------------------------------------------------------------------ helpers

    def _live(self) -> None:
        if self._closed or self._epoch() != self._my_epoch:
            raise RuntimeError(
                f"this {self.info.name} scene is closed: its world was rebuilt for another case "
                "(open one case at a time per simulator)")

    @property
    def steps_left(self) -> int:
        """Control steps this episode may still take (``horizon`` in the simulator config)."""
        return max(0, self._horizon - self.steps)

    def _tcp(self) -> tuple[np.ndarray, np.ndarray]:
        import numpy as np

        st = self._p.getLinkState(self._robot, TCP_LINK, computeForwardKinematics=True,
                                  physicsClientId=self._c)
        pos = np.asarray(st[4], dtype=float)
        x, y, z, w = st[5]
        return pos, _quat_to_mat((w, x, y, z)) @ self._tcp_fix

    def _ik(self, pos: np.ndarray, rot: np.ndarray) -> list[float]:
        link_rot = rot @ self._tcp_fix.T
        w, x, y, z = _mat_to_quat(link_rot)
        sol = self._p.calculateInverseKinematics(
            self._robot, TCP_LINK, [float(v) for v in pos], [x, y, z, w],
            lowerLimits=self._lower, upperLimits=self._upper, jointRanges=self._ranges,
            restPoses=self._rest, maxNumIterations=60, residualThreshold=1e-5,
            physicsClientId=self._c)
        return [float(v) for v in sol[:7]]

    # ------------------------------------------------------------------ Scene

    def cameras(self) -> list[str]:
        return list(self._cameras)

    def render(self, camera: str, width: int, height: int, depth: bool = True,
               segmentation: bool | None = None) -> Frame:
        """Render ``camera`` with pybullet's TinyRenderer (CPU). ``depth=True`` also returns
        segmentation unless ``segmentation`` says otherwise."""
        import numpy as np

        p = self._p
        self._live()
        if camera not in self._cameras:
            raise ValueError(f"unknown camera {camera!r} for task {self.info.name}; cameras: "
                             f"{', '.join(self._cameras)}")
        for side, v in (("width", width), ("height", height)):
            if not 8 <= int(v) <= self._max_render:
                raise ValueError(f"render {side} {v} is outside 8..{self._max_render}")
        width, height = int(width), int(height)
        seg_wanted = depth if segmentation is None else segmentation
        if camera == EYE_IN_HAND:
            pos, rot = self._tcp()
            eye = pos - 0.09 * rot[:, 2]  # at the hand, looking past the fingers
            fwd, down = rot[:, 2], rot[:, 1]
            fovy = 75.0
        else:
            e, t, up, fovy = _FIXED_CAMERAS[camera]
            eye = np.asarray(e, dtype=float)
            fwd = np.asarray(t, dtype=float) - eye
            fwd = fwd / np.linalg.norm(fwd)
            right = np.cross(fwd, np.asarray(up, dtype=float))
            right = right / np.linalg.norm(right)
            down = np.cross(fwd, right)
        right = np.cross(down, fwd)
        view = p.computeViewMatrix([float(v) for v in eye], [float(v) for v in eye + fwd],
                                   [float(v) for v in -down])
        proj = p.computeProjectionMatrixFOV(fovy, width / height, _NEAR, _FAR)
        flags = p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if seg_wanted else \
            p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, zbuf, segbuf = p.getCameraImage(
            width, height, view, proj, renderer=p.ER_TINY_RENDERER, flags=flags,
            lightDirection=[0.4, -0.3, 1.0], shadow=0, physicsClientId=self._c)
        rgb = np.ascontiguousarray(np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[
            ..., :3])
        depth_img: np.ndarray | None = None
        if depth:
            zb = np.asarray(zbuf, dtype=np.float64).reshape(height, width)
            depth_img = (_FAR * _NEAR / (_FAR - (_FAR - _NEAR) * zb)).astype(np.float32)
        seg: np.ndarray | None = None
        labels: dict[int, str] = {}
        if seg_wanted:
            raw = np.asarray(segbuf, dtype=np.int64).reshape(height, width)
            body = np.where(raw >= 0, raw & ((1 << 24) - 1), -1)
            seg = np.zeros((height, width), dtype=np.int32)
            for uid, label in self._label_of.items():
                seg[body == uid] = label
            labels = {i: n for i, n in enumerate(self.info.objects, start=1)}
        f = 0.5 * height / math.tan(math.radians(fovy) / 2.0)
        intrinsics = np.array([[f, 0.0, (width - 1) / 2.0],
                               [0.0, f, (height - 1) / 2.0],
                               [0.0, 0.0, 1.0]])
        extr = np.eye(4)
        extr[:3, 0], extr[:3, 1], extr[:3, 2] = right, down, fwd
        extr[:3, 3] = eye
        return Frame(camera=camera, rgb=rgb, depth=depth_img, segmentation=seg,
                     intrinsics=intrinsics, extrinsics=extr, labels=labels)

    def eef_pose(self) -> Pose:
        self._live()
        pos, rot = self._tcp()
        q = _mat_to_quat(rot)
        return Pose(pos=(float(pos[0]), float(pos[1]), float(pos[2])), quat=q)

    def gripper_opening(self) -> float:
        self._live()
        q = [self._p.getJointState(self._robot, j, physicsClientId=self._c)[0]
             for j in FINGER_JOINTS]
        return float(min(1.0, max(0.0, sum(q) / (2 * FINGER_MAX))))

    def apply(self, dpos: Sequence[float], drot: Sequence[float], gripper: float) -> None:
        import numpy as np

        p = self._p
        self._live()
        d = np.asarray(dpos, dtype=float).reshape(-1)
        r = np.asarray(drot, dtype=float).reshape(-1)
        if d.shape != (3,) or r.shape != (3,):
            raise ValueError(f"apply wants 3 dpos and 3 drot values, got {d.size} and {r.size}")
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(r)) and math.isfinite(gripper)):
            raise ValueError("apply got a non-finite value")
        if self.steps >= self._horizon:
            return  # the episode's step budget is spent: the world stands still
        pos, rot = self._tcp()
        goal_pos = pos + d
        goal_rot = _axis_angle(r) @ rot
        joints = self._ik(goal_pos, goal_rot)
        p.setJointMotorControlArray(self._robot, list(ARM_JOINTS), p.POSITION_CONTROL,
                                    targetPositions=joints, forces=[87.0] * 4 + [12.0] * 3,
                                    positionGains=[0.3] * 7, physicsClientId=self._c)
        g = min(1.0, max(-1.0, float(gripper)))
        finger = FINGER_MAX * (1.0 - g) / 2.0
        p.setJointMotorControlArray(self._robot, list(FINGER_JOINTS), p.POSITION_CONTROL,
                                    targetPositions=[finger, finger],
                                    forces=[self._force, self._force], physicsClientId=self._c)
        for _ in range(self._substeps):
            p.stepSimulation(physicsClientId=self._c)
        self.steps += 1

    def _finger_contacts(self) -> dict[str, set[int]]:
        out: dict[str, set[int]] = {}
        for name, uid in self._bodies.items():
            for c in self._p.getContactPoints(bodyA=self._robot, bodyB=uid,
                                              physicsClientId=self._c):
                if c[3] in FINGER_JOINTS:
                    out.setdefault(name, set()).add(int(c[3]))
        return out

    def contacts(self) -> list[str]:
        self._live()
        touching = self._finger_contacts()
        return [n for n in self.info.objects if n in touching]

    def held_object(self) -> str | None:
        """The object both fingers press on while the gripper is not wide open."""
        self._live()
        if self.gripper_opening() > 0.97:
            return None
        for name, links in self._finger_contacts().items():
            if set(FINGER_JOINTS) <= links and name != "tray":
                return name
        return None

    def success(self) -> bool:
        self._live()
        name = self.info.name
        if name == "lift":
            return self.object_position("cube")[2] > TABLE_TOP + CUBE_HALF + 0.04
        if name == "stack":
            a, b = self.object_position("cubeA"), self.object_position("cubeB")
            touching = bool(self._p.getContactPoints(bodyA=self._bodies["cubeA"],
                                                     bodyB=self._bodies["cubeB"],
                                                     physicsClientId=self._c))
            above = a[2] - b[2] > 1.5 * CUBE_HALF
            over = math.hypot(a[0] - b[0], a[1] - b[1]) < CUBE_HALF
            return touching and above and over and "cubeA" not in self.contacts()
        if name == "tray":
            c, t = self.object_position("cube"), self.object_position("tray")
            inside = max(abs(c[0] - t[0]), abs(c[1] - t[1])) < TRAY_HALF
            low = c[2] < t[2] + 2 * TRAY_WALL[1]
            return inside and low and "cube" not in self.contacts()
        raise AssertionError(name)

    def workspace(self) -> Bounds:
        return self._task.workspace

    def close(self) -> None:
        self._closed = True

    # ------------------------------------------------------------------ privileged (tests)

    def object_position(self, name: str) -> Vec3:
        """Privileged: a task object's world position (its centre; the tray's floor). Tests and
        detectors use it; the interface never exposes it."""
        self._live()
        if name not in self._bodies:
            raise ValueError(f"unknown object {name!r}; objects: {', '.join(self.info.objects)}")
        pos, _ = self._p.getBasePositionAndOrientation(self._bodies[name],
                                                       physicsClientId=self._c)
        return (float(pos[0]), float(pos[1]), float(pos[2]))

    def state(self) -> np.ndarray:
        """Privileged: every body's pose and velocity and the arm's joints, flattened."""
        import numpy as np

        p = self._p
        self._live()
        parts: list[float] = []
        for uid in [*self._bodies.values(), self._robot]:
            pos, orn = p.getBasePositionAndOrientation(uid, physicsClientId=self._c)
            lin, ang = p.getBaseVelocity(uid, physicsClientId=self._c)
            parts += [*pos, *orn, *lin, *ang]
        for j in (*ARM_JOINTS, *FINGER_JOINTS):
            s = p.getJointState(self._robot, j, physicsClientId=self._c)
            parts += [s[0], s[1]]
        out: np.ndarray = np.asarray(parts, dtype=np.float64)
        return out


class PybulletSimulator(Simulator):
    """A Franka Panda at a table in pybullet (DIRECT mode, CPU rendering): pick and place tasks
    with their own detectors."""

    name: ClassVar[str] = "pybullet"
    requires: ClassVar[tuple[str, ...]] = ("pybullet",)
    extra: ClassVar[str] = "pybullet"

    class Config(PluginConfig):
        tasks: tuple[TaskName, ...] = Field(
            default=("lift", "stack", "tray"),
            description="Tasks this simulator offers: lift (the red cube off the table), stack "
                        "(red cube on green cube), tray (red cube into the tray).")
        control_freq: int = Field(
            default=20, ge=5, le=120,
            description="Controller steps per simulated second (one Scene.apply is one step; "
                        "physics runs at 240 Hz).")
        horizon: int = Field(
            default=20000, ge=1, le=1_000_000,
            description="Control steps an episode may take; after that apply() leaves the "
                        "world still.")
        cameras: tuple[CameraName, ...] = Field(
            default=_DEFAULT_CAMERAS, min_length=1,
            description="Cameras the scene renders (named and placed like robosuite's).")
        max_render_size: int = Field(
            default=1024, ge=64, le=4096, description="Largest width or height render() accepts.")
        init_noise: float = Field(
            default=0.02, ge=0.0, le=0.2,
            description="Gaussian noise (radians) on the arm's initial joints, drawn from the "
                        "case seed; 0 starts every case from the same arm pose.")
        gripper_force: float = Field(
            default=40.0, gt=0.0, le=200.0, description="Force limit (N) of each finger motor.")
        friction: float = Field(
            default=1.0, gt=0.0, le=5.0, description="Lateral friction of the cubes and fingers.")

        @field_validator("tasks")
        @classmethod
        def _distinct(cls, v: tuple[str, ...]) -> tuple[str, ...]:
            if len(set(v)) != len(v):
                raise ValueError("tasks are listed twice")
            if not v:
                raise ValueError("at least one task is needed")
            return v

    config: Config

    def __init__(self, config: PluginConfig | None = None) -> None:
        super().__init__(config)
        self._p: Any = None
        self._client: int | None = None
        self._epoch = 0

    @classmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        tasks = getattr(config, "tasks", None)
        return list(tasks) if tasks is not None else list(TASKS)

    def _connect(self) -> tuple[Any, int]:
        if self._client is None:
            try:
                p = _import_pybullet()
                import pybullet_data  # noqa: F401
            except ImportError as e:
                raise HevoError(f"the pybullet simulator needs pybullet ({e}); {INSTALL_HINT}") \
                    from e
            self._p = p
            self._client = p.connect(p.DIRECT)
        return self._p, self._client

    def open(self, case: Case) -> PybulletScene:
        import numpy as np

        names = self.task_names(self.config)
        if case.task not in names:
            raise _unknown_task("pybullet", case.task, names)
        p, c = self._connect()
        self._epoch += 1
        rng = np.random.default_rng(case.seed)
        robot, bodies = _build(p, c, case.task, rng, self.config)
        scene = PybulletScene(p, c, case.task, TASKS[case.task], bodies, robot,
                              tuple(self.config.cameras), self.config.horizon,
                              self.config.max_render_size, self.config.control_freq,
                              self.config.gripper_force, lambda: self._epoch)
        _home(p, c, scene, robot, rng, self.config.init_noise)
        return scene

    def close(self) -> None:
        if self._client is not None:
            try:
                self._p.disconnect(physicsClientId=self._client)
            except Exception:
                pass
            self._client = None
            self._epoch += 1


def _import_pybullet() -> Any:
    """``import pybullet`` with its C-level build-date banner kept off stdout (a rollout's stdout
    may carry a protocol, e.g. an MCP stdio session)."""
    import os
    import sys

    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        import pybullet
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
    return pybullet


# --------------------------------------------------------------------------- world building


def _box(p: Any, c: int, half: Sequence[float], pos: Sequence[float], rgba: Sequence[float],
         mass: float = 0.0, yaw: float = 0.0, friction: float = 1.0) -> int:
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=c)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(half), rgbaColor=list(rgba),
                              physicsClientId=c)
    orn = p.getQuaternionFromEuler([0.0, 0.0, yaw])
    uid = p.createMultiBody(baseMass=mass, baseCollisionShapeIndex=col,
                            baseVisualShapeIndex=vis, basePosition=list(pos),
                            baseOrientation=orn, physicsClientId=c)
    p.changeDynamics(uid, -1, lateralFriction=friction, spinningFriction=0.001,
                     rollingFriction=0.0001, physicsClientId=c)
    return int(uid)


def _tray(p: Any, c: int, pos: Sequence[float], yaw: float) -> int:
    """A static tray: a floor plate and four walls, its origin on the floor's top face."""
    t, h = TRAY_WALL
    a = TRAY_HALF + t
    parts = [((a, a, 0.004), (0.0, 0.0, -0.004))]
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        half = (t, a, h / 2) if sx else (a, t, h / 2)
        parts.append((half, ((TRAY_HALF + t) * sx, (TRAY_HALF + t) * sy, h / 2)))
    halves = [list(h_) for h_, _ in parts]
    frames = [list(f) for _, f in parts]
    col = p.createCollisionShapeArray([p.GEOM_BOX] * len(parts), halfExtents=halves,
                                      collisionFramePositions=frames, physicsClientId=c)
    vis = p.createVisualShapeArray([p.GEOM_BOX] * len(parts), halfExtents=halves,
                                   visualFramePositions=frames,
                                   rgbaColors=[list(_TRAY)] * len(parts), physicsClientId=c)
    orn = p.getQuaternionFromEuler([0.0, 0.0, yaw])
    uid = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                            basePosition=list(pos), baseOrientation=orn, physicsClientId=c)
    return int(uid)


def _build(p: Any, c: int, task: str, rng: Any, cfg: PybulletSimulator.Config
           ) -> tuple[int, dict[str, int]]:
    import pybullet_data

    p.resetSimulation(physicsClientId=c)
    p.setPhysicsEngineParameter(fixedTimeStep=1.0 / SUBSTEPS_HZ, numSolverIterations=100,
                                deterministicOverlappingPairs=1, physicsClientId=c)
    p.setGravity(0, 0, -9.81, physicsClientId=c)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
    p.loadURDF("plane.urdf", physicsClientId=c)
    _box(p, c, (0.4, 0.6, TABLE_TOP / 2), (0.0, 0.0, TABLE_TOP / 2), (0.72, 0.6, 0.45, 1.0))
    _box(p, c, (0.12, 0.12, TABLE_TOP / 2), (BASE_POS[0], 0.0, TABLE_TOP / 2),
         (0.3, 0.3, 0.3, 1.0))
    robot = p.loadURDF("franka_panda/panda.urdf", list(BASE_POS), useFixedBase=True,
                       flags=p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT, physicsClientId=c)
    for j in FINGER_JOINTS:
        p.changeDynamics(robot, j, lateralFriction=cfg.friction, spinningFriction=0.01,
                         physicsClientId=c)
    z = TABLE_TOP + CUBE_HALF
    half = (CUBE_HALF,) * 3
    bodies: dict[str, int] = {}

    def draw_xy(lo: Sequence[float], hi: Sequence[float]) -> tuple[float, float]:
        return float(rng.uniform(lo[0], hi[0])), float(rng.uniform(lo[1], hi[1]))

    if task == "lift":
        x, y = draw_xy((-0.08, -0.08), (0.08, 0.08))
        bodies["cube"] = _box(p, c, half, (x, y, z), _RED, 0.1, float(rng.uniform(0, math.pi)),
                              cfg.friction)
    elif task == "stack":
        xa, ya = draw_xy((-0.08, -0.08), (0.08, 0.08))
        for _ in range(100):
            xb, yb = draw_xy((-0.08, -0.08), (0.08, 0.08))
            if math.hypot(xa - xb, ya - yb) > 0.07:
                break
        bodies["cubeA"] = _box(p, c, half, (xa, ya, z), _RED, 0.1,
                               float(rng.uniform(0, math.pi)), cfg.friction)
        bodies["cubeB"] = _box(p, c, (0.025, 0.025, 0.025), (xb, yb, TABLE_TOP + 0.025), _GREEN,
                               0.2, float(rng.uniform(0, math.pi)), cfg.friction)
    else:
        x, y = draw_xy((-0.1, -0.15), (0.05, -0.05))
        tx, ty = draw_xy((-0.05, 0.08), (0.08, 0.16))
        bodies["cube"] = _box(p, c, half, (x, y, z), _RED, 0.1, float(rng.uniform(0, math.pi)),
                              cfg.friction)
        bodies["tray"] = _tray(p, c, (tx, ty, TABLE_TOP + 0.008),
                               float(rng.uniform(-0.3, 0.3)))
    return int(robot), bodies


def _home(p: Any, c: int, scene: PybulletScene, robot: int, rng: Any, noise: float) -> None:
    """Put the arm at its start pose (IK to START_TCP/START_QUAT), add the seeded joint noise, and
    let the world settle for a moment."""
    import numpy as np

    for j, q in enumerate(REST_JOINTS):
        p.resetJointState(robot, j, q, physicsClientId=c)
    for j in FINGER_JOINTS:
        p.resetJointState(robot, j, FINGER_MAX, physicsClientId=c)
    goal_rot = _quat_to_mat(START_QUAT)
    for _ in range(8):
        sol = scene._ik(np.asarray(START_TCP), goal_rot)
        for j, q in enumerate(sol):
            p.resetJointState(robot, j, q, physicsClientId=c)
    jitter = rng.normal(0.0, noise, 7) if noise > 0 else np.zeros(7)
    start = [q + float(e) for q, e in zip(sol, jitter, strict=True)]
    for j, q in enumerate(start):
        p.resetJointState(robot, j, q, physicsClientId=c)
    p.setJointMotorControlArray(robot, list(ARM_JOINTS), p.POSITION_CONTROL,
                                targetPositions=start, forces=[87.0] * 4 + [12.0] * 3,
                                physicsClientId=c)
    p.setJointMotorControlArray(robot, list(FINGER_JOINTS), p.POSITION_CONTROL,
                                targetPositions=[FINGER_MAX] * 2,
                                forces=[scene._force] * 2, physicsClientId=c)
    for _ in range(24):
        p.stepSimulation(physicsClientId=c)


__all__ = ["TASKS", "PybulletScene", "PybulletSimulator"]

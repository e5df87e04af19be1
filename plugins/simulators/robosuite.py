"""robosuite 1.5 as a hevo simulator: Lift, Stack, NutAssemblySquare, PickPlaceCan and Door with a
Panda arm under robosuite's default composite controller (OSC_POSE arm + gripper).

Nothing heavy is imported at module level: robosuite, mujoco and numpy's physics-facing work happen
inside :meth:`RobosuiteSimulator.open` and the scene's methods, so registering the plugin stays
cheap and :meth:`RobosuiteSimulator.task_names` works in the driver without robosuite.

Seeding rule: every environment is built once per simulator instance with a fixed model seed
(:data:`MODEL_SEED`), then each case re-seeds the environment's generator with
``np.random.default_rng(case.seed)`` and resets it. Placement of the task objects and the robot's
initial joint noise come from that generator, so a case gives the same start in any process, and
reusing an environment gives bit-identical starts to a fresh one. Model-level randomisation (Lift's
cube size, drawn when the model is built) is fixed by :data:`MODEL_SEED` for every case.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from hevo.core import Case, Frame, HevoError, PluginConfig, Pose, Scene, Simulator, TaskInfo
from pydantic import Field, field_validator

if TYPE_CHECKING:
    import numpy as np

#: Seed every environment's model is built with; case seeds only drive the per-episode draws.
MODEL_SEED = 0

Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class _Task:
    """One task of the static table (no robosuite import needed to read it)."""

    env_name: str
    instruction: str
    objects: tuple[str, ...]
    #: env -> {object name: root body names}; later objects win where subtrees overlap.
    bodies: Callable[[Any], dict[str, list[str]]]
    workspace: Bounds


_NOISE = ("setup_macros.py", "robosuite_models", "mink-based", "Loading controller configuration",
          "No private macro file", "private macro file")


def quiet_robosuite() -> None:
    """robosuite logs at import (optional packages it lacks) and on every controller load; a
    campaign's console is its progress bars. Other warnings and errors still show. Call before
    importing robosuite."""
    import logging

    logger = logging.getLogger("robosuite_logs")
    if not any(getattr(f, "hevo", False) for f in logger.filters):
        class _Quiet(logging.Filter):
            hevo = True

            def filter(self, record: logging.LogRecord) -> bool:
                msg = record.getMessage()
                return record.levelno >= logging.ERROR or not any(n in msg for n in _NOISE)

        logger.addFilter(_Quiet())


def _can_bodies(env: Any) -> dict[str, list[str]]:
    i = env.object_id
    return {
        "can": [env.objects[i].root_body],
        "bin": ["bin2"],
        "goal": [env.visual_objects[i].root_body],
    }


TASKS: dict[str, _Task] = {
    "lift": _Task(
        env_name="Lift",
        instruction="Lift the red cube off the table.",
        objects=("cube",),
        bodies=lambda env: {"cube": [env.cube.root_body]},
        workspace=((-0.4, -0.4, 0.8), (0.4, 0.4, 1.25)),
    ),
    "stack": _Task(
        env_name="Stack",
        instruction="Stack the red cube (cubeA) on top of the green cube (cubeB).",
        objects=("cubeA", "cubeB"),
        bodies=lambda env: {"cubeA": [env.cubeA.root_body], "cubeB": [env.cubeB.root_body]},
        workspace=((-0.4, -0.4, 0.8), (0.4, 0.4, 1.25)),
    ),
    "square": _Task(
        env_name="NutAssemblySquare",
        instruction=(
            "Pick up the brown square nut by its handle and fit it over the square peg, "
            "so that the peg goes through the nut's hole."
        ),
        objects=("nut", "peg"),
        bodies=lambda env: {"nut": [env.nuts[env.nut_id].root_body], "peg": ["peg1"]},
        workspace=((-0.4, -0.4, 0.82), (0.4, 0.4, 1.27)),
    ),
    "can": _Task(
        env_name="PickPlaceCan",
        instruction=(
            "Pick up the red can from the light wooden bin and put it into the dark bin's "
            "compartment that holds the grey can-shaped marker (the goal)."
        ),
        objects=("can", "bin", "goal"),
        bodies=_can_bodies,
        workspace=((-0.1, -0.5, 0.8), (0.3, 0.53, 1.25)),
    ),
    "door": _Task(
        env_name="Door",
        instruction="Open the door: turn its handle to release the latch, then swing the door open.",
        objects=("door", "handle"),
        bodies=lambda env: {
            "door": [env.door.root_body],
            "handle": [env.door.latch_body],
        },
        workspace=((-0.45, -0.5, 0.8), (0.25, 0.25, 1.3)),
    ),
}

TaskName = Literal["lift", "stack", "square", "can", "door"]
_DEFAULT_CAMERAS = ("agentview", "frontview", "birdview", "robot0_eye_in_hand")


def unknown_task(name: str, available: Sequence[str]) -> HevoError:
    close = difflib.get_close_matches(name, list(available), n=1, cutoff=0.6)
    hint = f"Did you mean '{close[0]}'? " if close else ""
    return HevoError(
        f"unknown robosuite task '{name}'. {hint}Available: {', '.join(available)}"
    )


class RobosuiteScene(Scene):
    """A live episode of one case on a (shared) robosuite environment.

    Created by :meth:`RobosuiteSimulator.open`. The environment belongs to the simulator: opening
    the next case on the same task resets it, after which this scene refuses every call.
    """

    def __init__(self, env: Any, task_name: str, task: _Task, cameras: tuple[str, ...],
                 horizon: int, max_render_size: int, epoch: Callable[[], int]) -> None:
        import mujoco
        import numpy as np

        self._env = env
        self._task = task
        self._cameras = cameras
        self._horizon = horizon
        self._max_render = max_render_size
        self._epoch = epoch
        self._my_epoch = epoch()
        self._closed = False
        self.info = TaskInfo(name=task_name, instruction=task.instruction, objects=task.objects)
        self.control_dt = float(env.control_timestep)
        self.steps = 0
        self._mj = mujoco

        m = env.sim.model._model
        self._m = m
        self._d = env.sim.data._data
        robot = env.robots[0]
        self._robot = robot
        self._site = int(robot.eef_site_id["right"])
        gripper = robot.gripper["right"]
        self._gripper = gripper

        # gripper joints: normalise each finger's qpos over its range (0 closed .. 1 open)
        self._finger_qpos: list[int] = []
        self._finger_span: list[tuple[float, float]] = []
        for j in gripper.joints:
            jid = m.joint(j).id
            self._finger_qpos.append(int(m.jnt_qposadr[jid]))
            lo, hi = (float(v) for v in m.jnt_range[jid])
            # Panda: finger 1 opens towards +range, finger 2 towards -range
            self._finger_span.append((lo, hi) if abs(hi) >= abs(lo) else (hi, lo))

        # task objects -> geom ids (segmentation, contacts, grasp)
        self._geom_label = np.zeros(m.ngeom, dtype=np.int32)
        body_of = task.bodies(env)
        parent = m.body_parentid
        for label, name in enumerate(task.objects, start=1):
            roots = {m.body(b).id for b in body_of[name]}
            for g in range(m.ngeom):
                b = int(m.geom_bodyid[g])
                while b != 0 and b not in roots:
                    b = int(parent[b])
                if b in roots:
                    self._geom_label[g] = label
        self._object_geom_names: dict[str, list[str]] = {}
        for label, name in enumerate(task.objects, start=1):
            ids = np.flatnonzero(self._geom_label == label)
            names = [m.geom(int(g)).name for g in ids
                     if m.geom_contype[g] or m.geom_conaffinity[g]]
            self._object_geom_names[name] = [n for n in names if n]
        finger_names = gripper.important_geoms["left_finger"] + gripper.important_geoms[
            "right_finger"]
        self._finger_geoms = np.array([m.geom(n).id for n in finger_names], dtype=np.int64)

        # action conversion: world-frame physical deltas -> controller input range
        ctrl = robot.composite_controller.part_controllers["right"]
        in_max = np.broadcast_to(np.asarray(ctrl.input_max, dtype=float), (6,))
        in_min = np.broadcast_to(np.asarray(ctrl.input_min, dtype=float), (6,))
        out_max = np.broadcast_to(np.asarray(ctrl.output_max, dtype=float), (6,))
        out_min = np.broadcast_to(np.asarray(ctrl.output_min, dtype=float), (6,))
        self._in_min, self._in_max = in_min.copy(), in_max.copy()
        self._scale = np.abs(out_max - out_min) / np.abs(in_max - in_min)
        self._out_mid = (out_max + out_min) / 2.0
        self._in_mid = (in_max + in_min) / 2.0
        if getattr(ctrl, "input_ref_frame", "base") == "base":
            _, base_ori = robot.composite_controller.get_controller_base_pose("right")
            self._world_to_ref = np.asarray(base_ori, dtype=float).T.copy()
        else:
            self._world_to_ref = np.eye(3)
        self._action = np.zeros(env.action_dim)
        self._arm_slice = slice(*robot.composite_controller._action_split_indexes["right"])
        self._grip_slice = slice(
            *robot.composite_controller._action_split_indexes["right_gripper"])
        self._bounds = task.workspace

    # ------------------------------------------------------------------ helpers

    def _live(self) -> None:
        if self._closed or self._epoch() != self._my_epoch:
            raise RuntimeError(
                f"this {self.info.name} scene is closed: its environment was reset for another "
                "case (open one case at a time per simulator)")

    @property
    def steps_left(self) -> int:
        """Control steps this episode may still take (``horizon`` in the simulator config)."""
        return max(0, self._horizon - self.steps)

    # ------------------------------------------------------------------ Scene

    def cameras(self) -> list[str]:
        return list(self._cameras)

    def render(self, camera: str, width: int, height: int, depth: bool = True,
               segmentation: bool | None = None) -> Frame:
        """Render ``camera``. ``depth=True`` also renders segmentation unless ``segmentation``
        says otherwise (perception wants both; a screenshot wants neither)."""
        import numpy as np

        self._live()
        if camera not in self._cameras:
            raise ValueError(
                f"unknown camera {camera!r} for task {self.info.name}; cameras: "
                f"{', '.join(self._cameras)}")
        for label, v in (("width", width), ("height", height)):
            if not 8 <= int(v) <= self._max_render:
                raise ValueError(f"render {label} {v} is outside 8..{self._max_render}")
        width, height = int(width), int(height)
        seg_wanted = depth if segmentation is None else segmentation
        sim = self._env.sim
        # every robosuite env has its own GL context and robosuite makes it current only when
        # it creates it: with several envs in one process, render in the wrong one otherwise
        sim._render_context_offscreen.gl_ctx.make_current()
        out = sim.render(width=width, height=height, camera_name=camera, depth=depth)
        if depth:
            rgb_raw, z = out
            m = self._m
            extent = float(m.stat.extent)
            near, far = m.vis.map.znear * extent, m.vis.map.zfar * extent
            depth_m = (near / (1.0 - z[::-1].astype(np.float64) * (1.0 - near / far)))
            depth_img: np.ndarray | None = depth_m.astype(np.float32)
        else:
            rgb_raw, depth_img = out, None
        rgb = np.ascontiguousarray(rgb_raw[::-1])
        seg: np.ndarray | None = None
        labels: dict[int, str] = {}
        if seg_wanted:
            raw = sim.render(width=width, height=height, camera_name=camera, segmentation=True)
            raw = raw[::-1]
            is_geom = raw[..., 0] == int(self._mj.mjtObj.mjOBJ_GEOM)
            ids = np.where(is_geom, raw[..., 1], 0)
            seg = np.where(is_geom, self._geom_label[ids], 0).astype(np.int32)
            labels = {i: n for i, n in enumerate(self.info.objects, start=1)}
        cid = self._m.camera(camera).id
        f = 0.5 * height / np.tan(np.deg2rad(float(self._m.cam_fovy[cid])) / 2.0)
        intrinsics = np.array([[f, 0.0, (width - 1) / 2.0],
                               [0.0, f, (height - 1) / 2.0],
                               [0.0, 0.0, 1.0]])
        extr = np.eye(4)
        # MuJoCo cameras look down -z with y up; OpenCV looks down +z with y down
        extr[:3, :3] = self._d.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        extr[:3, 3] = self._d.cam_xpos[cid]
        return Frame(camera=camera, rgb=rgb, depth=depth_img, segmentation=seg,
                     intrinsics=intrinsics, extrinsics=extr, labels=labels)

    def eef_pose(self) -> Pose:
        import numpy as np

        self._live()
        quat = np.zeros(4)
        self._mj.mju_mat2Quat(quat, self._d.site_xmat[self._site])
        if quat[0] < 0:
            quat = -quat
        p = self._d.site_xpos[self._site]
        return Pose(pos=(float(p[0]), float(p[1]), float(p[2])),
                    quat=(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])))

    def gripper_opening(self) -> float:
        self._live()
        vals = []
        for adr, (closed, opened) in zip(self._finger_qpos, self._finger_span, strict=True):
            vals.append((float(self._d.qpos[adr]) - closed) / (opened - closed))
        return float(min(1.0, max(0.0, sum(vals) / len(vals))))

    def apply(self, dpos: Sequence[float], drot: Sequence[float], gripper: float) -> None:
        import numpy as np

        self._live()
        p = np.asarray(dpos, dtype=float).reshape(-1)
        r = np.asarray(drot, dtype=float).reshape(-1)
        if p.shape != (3,) or r.shape != (3,):
            raise ValueError(f"apply wants 3 dpos and 3 drot values, got {p.size} and {r.size}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(r)) and np.isfinite(gripper)):
            raise ValueError("apply got a non-finite value")
        if self.steps >= self._horizon:
            return  # the episode's step budget is spent: the world stands still
        delta = np.concatenate([self._world_to_ref @ p, self._world_to_ref @ r])
        arm = (delta - self._out_mid) / self._scale + self._in_mid
        self._action[self._arm_slice] = np.clip(arm, self._in_min, self._in_max)
        self._action[self._grip_slice] = min(1.0, max(-1.0, float(gripper)))
        self._env.step(self._action.copy())  # robosuite may keep a reference
        self.steps += 1

    def contacts(self) -> list[str]:
        import numpy as np

        self._live()
        n = self._d.ncon
        if n == 0:
            return []
        g1 = self._d.contact.geom1[:n]
        g2 = self._d.contact.geom2[:n]
        f1 = np.isin(g1, self._finger_geoms)
        f2 = np.isin(g2, self._finger_geoms)
        labels = set(self._geom_label[g2[f1]].tolist()) | set(self._geom_label[g1[f2]].tolist())
        return [name for i, name in enumerate(self.info.objects, start=1) if i in labels]

    def held_object(self) -> str | None:
        self._live()
        for name in self.info.objects:
            geoms = self._object_geom_names[name]
            if geoms and self._env._check_grasp(gripper=self._robot.gripper,
                                                object_geoms=geoms):
                return name
        return None

    def success(self) -> bool:
        self._live()
        return bool(self._env._check_success())

    def workspace(self) -> Bounds:
        return self._bounds

    def close(self) -> None:
        self._closed = True

    # ------------------------------------------------------------------ privileged (tests, tools)

    def object_position(self, name: str) -> tuple[float, float, float]:
        """Privileged: the world position of a task object's (first) root body."""
        return self.object_pose(name).pos

    def object_pose(self, name: str) -> Pose:
        """Privileged: the world pose of a task object's (first) root body. Harnesses never see
        it (the interface does not expose it); tests use it as ground truth."""
        self._live()
        if name not in self.info.objects:
            raise ValueError(f"unknown object {name!r}; objects: {', '.join(self.info.objects)}")
        body = self._m.body(self._task.bodies(self._env)[name][0]).id
        p = self._d.xpos[body]
        q = self._d.xquat[body]
        return Pose(pos=(float(p[0]), float(p[1]), float(p[2])),
                    quat=(float(q[0]), float(q[1]), float(q[2]), float(q[3])))

    def state(self) -> np.ndarray:
        """Privileged: qpos and qvel, flattened (determinism checks)."""
        import numpy as np

        self._live()
        return np.concatenate([self._d.qpos.copy(), self._d.qvel.copy()])


class RobosuiteSimulator(Simulator):
    """robosuite tasks with a Panda arm, offscreen rendering, one environment per task reused
    across cases."""

    name: ClassVar[str] = "robosuite"
    requires: ClassVar[tuple[str, ...]] = ("mujoco", "robosuite")
    extra: ClassVar[str] = "robosuite"

    class Config(PluginConfig):
        robot: Literal["Panda"] = Field(
            default="Panda", description="Robot arm (only Panda's gripper is mapped here).")
        tasks: tuple[TaskName, ...] = Field(
            default=("lift", "stack", "square", "can", "door"),
            description="Tasks this simulator offers: lift (Lift), stack (Stack), square "
                        "(NutAssemblySquare), can (PickPlaceCan), door (Door).")
        control_freq: int = Field(
            default=20, ge=5, le=100,
            description="Controller steps per simulated second (one Scene.apply is one step).")
        horizon: int = Field(
            default=20000, ge=1, le=1_000_000,
            description="Control steps an episode may take; after that apply() leaves the "
                        "world still.")
        cameras: tuple[str, ...] = Field(
            default=_DEFAULT_CAMERAS, min_length=1,
            description="Cameras the scene renders. The defaults exist in every task; "
                        "'sideview' exists in all but can, 'robot0_robotview' in all.")
        max_render_size: int = Field(
            default=1024, ge=64, le=4096, description="Largest width or height render() accepts.")
        settle_steps: int = Field(
            default=10, ge=0, le=200,
            description="Control steps run at open, arm held still and gripper opening, so "
                        "that objects (placed a little above their supports) come to rest "
                        "before the episode starts; not counted in the episode's steps.")
        init_noise: float = Field(
            default=0.02, ge=0.0, le=0.2,
            description="Gaussian noise (radians) on the robot's initial joints, drawn from the "
                        "case seed; 0 starts every case from the same arm pose.")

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
        self._envs: dict[str, Any] = {}
        self._epochs: dict[str, int] = {}

    @classmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        tasks = getattr(config, "tasks", None)
        return list(tasks) if tasks is not None else list(TASKS)

    def _env(self, task_name: str) -> Any:
        env = self._envs.get(task_name)
        if env is not None:
            return env
        quiet_robosuite()
        import robosuite
        from robosuite.controllers import load_composite_controller_config

        c = self.config
        controller = load_composite_controller_config(controller=None, robot=c.robot)
        env = robosuite.make(
            TASKS[task_name].env_name,
            robots=c.robot,
            controller_configs=controller,
            has_renderer=False,
            has_offscreen_renderer=True,
            use_camera_obs=False,
            use_object_obs=False,
            reward_shaping=False,
            control_freq=c.control_freq,
            horizon=c.horizon + 1,
            ignore_done=True,
            hard_reset=False,
            initialization_noise={"magnitude": c.init_noise, "type": "gaussian"},
            seed=MODEL_SEED,
        )
        available = [env.sim.model.camera_id2name(i) for i in range(env.sim.model.ncam)]
        missing = [cam for cam in c.cameras if cam not in available]
        if missing:
            env.close()
            raise HevoError(
                f"robosuite task '{task_name}' has no camera {', '.join(map(repr, missing))}; "
                f"it has: {', '.join(available)}. Fix simulator.cameras in the spec.")
        self._envs[task_name] = env
        return env

    def open(self, case: Case) -> RobosuiteScene:
        import numpy as np

        names = self.task_names(self.config)
        if case.task not in names:
            raise unknown_task(case.task, names)
        env = self._env(case.task)
        self._epochs[case.task] = self._epochs.get(case.task, 0) + 1
        env.rng.bit_generator.state = np.random.default_rng(case.seed).bit_generator.state
        env.reset()
        task = case.task
        scene = RobosuiteScene(env, task, TASKS[task], tuple(self.config.cameras),
                               self.config.horizon, self.config.max_render_size,
                               lambda: self._epochs.get(task, 0))
        for _ in range(self.config.settle_steps):
            scene.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0)
        scene.steps = 0
        return scene

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
        self._epochs.clear()

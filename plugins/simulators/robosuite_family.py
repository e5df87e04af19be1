"""The robosuite family's shared parts: what a simulator built on robosuite 1.5 environments
(robosuite's own tasks, LIBERO, RoboCasa) needs beside its task table.

- :class:`RobosuiteTask`: what a scene needs to know about its task (instruction, objects and
  their root bodies, workspace).
- :class:`RobosuiteScene`: the :class:`~hevo.core.Scene` over one robosuite environment
  (rendering, depth, segmentation, the controller mapping, contacts, the grasp sensor; the
  verdict is the environment's ``_check_success()``).
- :class:`RobosuiteFamilyConfig`: the config fields every member shares.
- :class:`EnvCache`: environments built once per simulator and reused across cases (optionally
  at most ``limit`` of them, least recently used closed first), with the epoch that closes a
  scene once its environment is reset for the next case.
- :class:`RobosuiteFamilySimulator`: :meth:`~RobosuiteFamilySimulator.open` as a template whose
  hooks (:meth:`~RobosuiteFamilySimulator.build_env`,
  :meth:`~RobosuiteFamilySimulator.reset_env`, :meth:`~RobosuiteFamilySimulator.scene_task`, ...)
  a member fills.
- :func:`make_env`, :func:`check_cameras`, :func:`quiet_robosuite`: building an environment the
  way every member does.

Nothing heavy is imported at module level (robosuite, mujoco and numpy are imported inside the
methods that need them), so registering a member stays cheap. See "Writing a robosuite-family
simulator" in docs/plugins/simulator.md.
"""

from __future__ import annotations

import abc
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from hevo.core import Case, Frame, HevoError, PluginConfig, Pose, Scene, Simulator, TaskInfo
from hevo.core import unknown_task as _unknown_task
from pydantic import Field

if TYPE_CHECKING:
    import numpy as np

#: A workspace box: ((x, y, z) low, (x, y, z) high), metres, world frame.
Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]

#: robosuite's cameras that exist in every task of robosuite and LIBERO.
DEFAULT_CAMERAS = ("agentview", "frontview", "birdview", "robot0_eye_in_hand")


@dataclass(frozen=True)
class RobosuiteTask:
    """What a :class:`RobosuiteScene` knows about its task; a static table of them needs no
    robosuite import to read."""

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


def make_env(env_name: str, *, robot: str, control_freq: int, horizon: int,
             **options: Any) -> Any:
    """``robosuite.make(env_name, ...)`` as every member builds it: ``robot`` under robosuite's
    default composite controller for it, offscreen rendering only, no observations computed
    (hevo never reads them), never done, and one step more than ``horizon`` (the scene stops at
    ``horizon``; robosuite must not end the episode first). ``options`` are passed on
    (``seed``, ``hard_reset``, ``initialization_noise``, a member's own)."""
    import robosuite
    from robosuite.controllers import load_composite_controller_config

    env = robosuite.make(
        env_name,
        robots=robot,
        controller_configs=load_composite_controller_config(controller=None, robot=robot),
        has_renderer=False,
        has_offscreen_renderer=False,  # added below, once the model is known
        use_camera_obs=False,
        use_object_obs=False,
        ignore_done=True,
        control_freq=control_freq,
        horizon=horizon + 1,
        **options,
    )
    _add_offscreen_renderer(env)
    _release_build_memory()
    return env


def _add_offscreen_renderer(env: Any) -> None:
    """robosuite's offscreen renderer, as its ``reset`` makes it, except that a model whose
    lights cast no shadow gets no shadow map: MuJoCo allocates one of ``shadowsize`` squared
    (4096², 64 MB of process memory under software GL, and time in every render) whatever the
    lights, and draws the same pixels without it (robosuite's table arenas cast none)."""
    from robosuite.utils.binding_utils import MjRenderContextOffscreen

    model = env.sim.model._model
    if not model.light_castshadow.any():
        model.vis.quality.shadowsize = 0
    env.has_offscreen_renderer = True  # what later resets check
    ctx = MjRenderContextOffscreen(env.sim, device_id=env.render_gpu_device_id)
    ctx.vopt.geomgroup[0] = 1 if env.render_collision_mesh else 0
    ctx.vopt.geomgroup[1] = 1 if env.render_visual_mesh else 0


def _release_build_memory() -> None:
    """Free what building a model leaves behind and no scene uses: MuJoCo's asset cache (the
    decoded meshes and textures, about 100 MB for robosuite's Panda scenes; the next task this
    worker builds decodes its files again, about 2 s once) and the C heap's free pages (compile
    scratch, glibc only)."""
    import ctypes

    import mujoco

    mujoco.mj_clearCache(mujoco.mj_getCache())
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def check_cameras(env: Any, cameras: Sequence[str], what: str, *, close: bool = True) -> None:
    """Raise a :class:`~hevo.core.HevoError` naming the cameras ``env`` lacks and those it has
    (``what`` names the task: ``"robosuite task 'lift'"``); ``close`` closes ``env`` first (one
    that is not kept)."""
    m = env.sim.model
    available = [m.camera_id2name(i) for i in range(m.ncam)]
    missing = [cam for cam in cameras if cam not in available]
    if missing:
        if close:
            env.close()
        raise HevoError(f"{what} has no camera {', '.join(map(repr, missing))}; it has: "
                        f"{', '.join(available)}. Fix simulator.cameras in the spec.")


class EnvCache:
    """A simulator's built environments by task, and each task's epoch.

    Building an environment costs seconds, so a member keeps one per task for the worker's life;
    with ``limit`` it keeps at most that many and closes the least recently used first. Each
    :meth:`new_epoch` (one per opened case) ends the previous scene of that task: the scene holds
    :meth:`epoch_of` its task and refuses every call once the epoch moved on.
    """

    def __init__(self, limit: int | None = None) -> None:
        self.limit = limit
        self._envs: OrderedDict[str, Any] = OrderedDict()
        self._epochs: dict[str, int] = {}

    def get(self, task: str, build: Callable[[], Any]) -> Any:
        """The environment of ``task``: the kept one, else ``build()`` after closing the least
        recently used ones beyond ``limit``."""
        env = self._envs.get(task)
        if env is not None:
            self._envs.move_to_end(task)
            return env
        while self.limit is not None and len(self._envs) >= self.limit:
            _, old = self._envs.popitem(last=False)
            old.close()
        env = build()
        self._envs[task] = env
        return env

    def new_epoch(self, task: str) -> Callable[[], int]:
        """Start ``task``'s next epoch (its environment is about to be reset for a new case);
        returns the reader a scene compares with the epoch it was created in."""
        self._epochs[task] = self._epochs.get(task, 0) + 1
        return lambda: self._epochs.get(task, 0)

    def __len__(self) -> int:
        return len(self._envs)

    def close(self) -> None:
        """Close every environment and forget the epochs (safe to call twice)."""
        for env in self._envs.values():
            env.close()
        self._envs.clear()
        self._epochs.clear()


class RobosuiteScene(Scene):
    """A live episode of one case on a (shared) robosuite environment.

    Created by :meth:`RobosuiteFamilySimulator.open` (through its
    :meth:`~RobosuiteFamilySimulator.make_scene` hook). The environment belongs to the simulator:
    opening the next case on the same task resets it (a new epoch), after which this scene
    refuses every call. A subclass (a member's scene: LIBERO's adds a teleport for tests) reaches
    the episode through :attr:`env`, :attr:`task`, :attr:`model`, :attr:`data` and calls
    :meth:`check_open` first in every method.

    Args:
        env: the robosuite environment, already reset to the case's start.
        task_name: the hevo task name (``info.name``).
        task: the task's instruction, objects, bodies and workspace.
        cameras: the cameras ``render`` accepts (checked against ``env`` by the simulator).
        horizon: control steps the episode may take.
        max_render_size: the largest width or height ``render`` accepts.
        epoch: the reader :meth:`EnvCache.new_epoch` returned for this case.
    """

    def __init__(self, env: Any, task_name: str, task: RobosuiteTask, cameras: tuple[str, ...],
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

    @property
    def env(self) -> Any:
        """The robosuite environment (shared with the simulator's later cases of this task)."""
        return self._env

    @property
    def task(self) -> RobosuiteTask:
        return self._task

    @property
    def model(self) -> Any:
        """The environment's ``mujoco.MjModel``."""
        return self._m

    @property
    def data(self) -> Any:
        """The environment's ``mujoco.MjData``."""
        return self._d

    def check_open(self) -> None:
        """Raise ``RuntimeError`` when this scene is closed or its environment was reset for
        another case since."""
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

        self.check_open()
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

        self.check_open()
        quat = np.zeros(4)
        self._mj.mju_mat2Quat(quat, self._d.site_xmat[self._site])
        if quat[0] < 0:
            quat = -quat
        p = self._d.site_xpos[self._site]
        return Pose(pos=(float(p[0]), float(p[1]), float(p[2])),
                    quat=(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])))

    def gripper_opening(self) -> float:
        self.check_open()
        vals = []
        for adr, (closed, opened) in zip(self._finger_qpos, self._finger_span, strict=True):
            vals.append((float(self._d.qpos[adr]) - closed) / (opened - closed))
        return float(min(1.0, max(0.0, sum(vals) / len(vals))))

    def apply(self, dpos: Sequence[float], drot: Sequence[float], gripper: float) -> None:
        import numpy as np

        self.check_open()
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

        self.check_open()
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
        self.check_open()
        for name in self.info.objects:
            geoms = self._object_geom_names[name]
            if geoms and self._env._check_grasp(gripper=self._robot.gripper,
                                                object_geoms=geoms):
                return name
        return None

    def success(self) -> bool:
        self.check_open()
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
        self.check_open()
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

        self.check_open()
        return np.concatenate([self._d.qpos.copy(), self._d.qvel.copy()])


class RobosuiteFamilyConfig(PluginConfig):
    """The config fields every robosuite-family simulator has; a member's ``Config`` subclasses
    it, adds its own fields and may redeclare one (its own ``cameras`` default and
    description)."""

    control_freq: int = Field(
        default=20, ge=5, le=100,
        description="Controller steps per simulated second (one Scene.apply is one step).")
    horizon: int = Field(
        default=20000, ge=1, le=1_000_000,
        description="Control steps an episode may take; after that apply() leaves the "
                    "world still.")
    cameras: tuple[str, ...] = Field(
        default=DEFAULT_CAMERAS, min_length=1, description="Cameras the scene renders.")
    max_render_size: int = Field(
        default=1024, ge=64, le=4096, description="Largest width or height render() accepts.")


class RobosuiteFamilySimulator(Simulator):
    """Base of the simulators whose scenes are :class:`RobosuiteScene` s: environments kept in
    an :class:`EnvCache` and :meth:`open` as a template.

    A member sets ``name``, ``requires``, ``extra`` (or ``install_hint``) and ``Config`` (a
    :class:`RobosuiteFamilyConfig`), and implements :meth:`task_names`, :meth:`build_env` and
    :meth:`scene_task`; the other hooks have defaults. It is registered like any simulator
    (``hevo_register_simulators``); this base never is.
    """

    class Config(RobosuiteFamilyConfig):
        pass

    config: RobosuiteFamilyConfig

    def __init__(self, config: PluginConfig | None = None) -> None:
        super().__init__(config)
        #: The environments built so far, by task name, and the tasks' epochs.
        self.envs = EnvCache(self.env_limit())

    # ------------------------------------------------------------------ the template

    def open(self, case: Case) -> RobosuiteScene:
        """Open ``case``: check its task, take its task's environment from :attr:`envs` (built by
        :meth:`build_env` on first use), :meth:`check_case`, start a new epoch (the task's
        previous scene closes), :meth:`reset_env` to the case's start, then
        :meth:`make_scene` with :meth:`scene_task` and :meth:`settle` it. Called by the rollout
        runner once per rollout."""
        names = self.task_names(self.config)
        if case.task not in names:
            raise self.unknown_task(case.task, names)
        env = self.envs.get(case.task, lambda: self.build_env(case.task))
        self.check_case(env, case)
        epoch = self.envs.new_epoch(case.task)
        self.reset_env(env, case)
        scene = self.make_scene(env, case, self.scene_task(env, case), epoch)
        self.settle(scene)
        return scene

    def close(self) -> None:
        self.envs.close()

    # ------------------------------------------------------------------ hooks

    def env_limit(self) -> int | None:
        """How many environments :attr:`envs` keeps (None: one per task, all kept). Called once,
        by ``__init__``."""
        return None

    @abc.abstractmethod
    def build_env(self, task: str) -> Any:
        """Build the environment of ``task`` (one of :meth:`task_names`), typically with
        :func:`make_env`, and check its cameras (:meth:`check_cameras`). Called by :meth:`open`
        the first time a task is opened (and again after :attr:`envs` closed it).

        Returns:
            The robosuite environment; the simulator keeps it and closes it at :meth:`close`.
        """

    def check_case(self, env: Any, case: Case) -> None:
        """Refuse ``case`` with a :class:`~hevo.core.HevoError` before anything is reset (the
        task's previous scene stays usable). Default: every seed is accepted."""

    def reset_env(self, env: Any, case: Case) -> None:
        """Put ``env`` at ``case``'s start. Default: re-seed the environment's generator with
        ``np.random.default_rng(case.seed)`` and ``env.reset()``, which fixes every per-episode
        draw of a robosuite environment (placement, the robot's initial joint noise)."""
        import numpy as np

        env.rng.bit_generator.state = np.random.default_rng(case.seed).bit_generator.state
        env.reset()

    @abc.abstractmethod
    def scene_task(self, env: Any, case: Case) -> RobosuiteTask:
        """The instruction, objects, bodies and workspace of ``case``'s scene, read after
        :meth:`reset_env` (a member may read them from the reset environment)."""

    def make_scene(self, env: Any, case: Case, task: RobosuiteTask,
                   epoch: Callable[[], int]) -> RobosuiteScene:
        """Create the scene. Default: a :class:`RobosuiteScene` named ``case.task`` with the
        config's cameras, horizon and render limit; a member returns its own subclass."""
        c = self.config
        return RobosuiteScene(env, case.task, task, tuple(c.cameras), c.horizon,
                              c.max_render_size, epoch)

    def settle(self, scene: RobosuiteScene) -> None:
        """Run before the episode starts, once the scene exists (let objects come to rest).
        Default: nothing."""

    def unknown_task(self, name: str, available: Sequence[str]) -> HevoError:
        """The error for a task this simulator does not offer (:func:`hevo.core.unknown_task`
        with the simulator's ``name``); a member may add how to name its tasks."""
        return _unknown_task(self.name, name, available)

    def check_cameras(self, env: Any, what: str, *, close: bool = True) -> None:
        """:func:`check_cameras` with the config's cameras."""
        check_cameras(env, self.config.cameras, what, close=close)


__all__ = ["DEFAULT_CAMERAS", "Bounds", "EnvCache", "RobosuiteFamilyConfig",
           "RobosuiteFamilySimulator", "RobosuiteScene", "RobosuiteTask", "check_cameras",
           "make_env", "quiet_robosuite"]

"""robosuite's Lift, Stack and NutAssemblySquare on mujoco-warp: many worlds stepped together.

Each case is still one :class:`~hevo.core.Scene` (the contracts do not change); behind it, the
scenes of one task share a :class:`~._mjwarp_batch.WorldBatch` of ``worlds`` worlds that
mujoco-warp steps as one batch, on a GPU when warp sees one and on the CPU otherwise. With the
``batched`` executor the rollouts of an evaluation run at once and each ``Scene.apply`` joins the
next batched control step; under the ``local`` executor a scene steps alone.

What is robosuite's here and what is not (``docs/simulators/mjwarp.md`` has the measurements):

* the model is the one robosuite builds for the task (model seed 0, as the robosuite plugin),
  compiled once into a bundle (:mod:`._mjwarp_bundle`); physics is mujoco-warp's float32;
* a case's initial state is robosuite's soft reset for ``np.random.default_rng(seed)``,
  bit-identical (:mod:`._mjwarp_init`), followed by the same settle steps;
* the controller is robosuite's OSC_POSE + GRIP, vectorised (:mod:`._mjwarp_kernels`);
* the detectors are robosuite's ``_check_success`` re-done over worlds (:mod:`._mjwarp_detect`);
* camera frames are made from the world's state, not rendered (:mod:`._mjwarp_view`).

Registration is cheap: mujoco, mujoco-warp and warp are imported when the first case opens.
"""

from __future__ import annotations

import argparse
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Literal

from hevo.core import Case, Frame, HevoError, PluginConfig, Pose, Scene, Simulator, TaskInfo, unknown_task
from pydantic import Field, field_validator

from .robosuite import TASKS as _RS_TASKS

if TYPE_CHECKING:
    import numpy as np

    from ._mjwarp_batch import WorldBatch
    from ._mjwarp_bundle import Bundle
    from ._mjwarp_view import StateView

TaskName = Literal["lift", "stack", "square"]
TASK_NAMES: tuple[str, ...] = ("lift", "stack", "square")
_DEFAULT_CAMERAS = ("agentview", "frontview", "birdview", "robot0_eye_in_hand")
Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]


MJWARP_INSTALL = ("pip install 'hevo[mjwarp]' (mujoco 3.9.0, mujoco-warp 3.9.0, warp-lang 1.13.0), "
                  "on a machine with an NVIDIA GPU for speed, in an environment without "
                  "hevo[robosuite] (whose extra pins mujoco 3.3.7); add robosuite==1.5.2 h5py "
                  "there to build task bundles; see docs/simulators/mjwarp.md")


def require_mjwarp() -> None:
    """Raise a HevoError naming the fix when mujoco-warp cannot be imported."""
    try:
        import mujoco
        import mujoco_warp  # noqa: F401
        import warp  # noqa: F401
    except ImportError as e:
        raise HevoError(
            f"the mjwarp simulator needs mujoco-warp ({e}). Fix: {MJWARP_INSTALL}"
        ) from e
    if not mujoco.__version__.startswith("3.9."):
        raise HevoError(f"the mjwarp simulator needs mujoco 3.9.x (mujoco-warp 3.9.0 with "
                        f"robosuite 1.5.2); found {mujoco.__version__}")


class _Task:
    """A task's batch and everything its scenes share (built once per simulator)."""

    def __init__(self, name: str, bundle: Bundle, batch: WorldBatch, view: StateView,
                 geom_label: np.ndarray, world_to_ref: np.ndarray) -> None:
        self.name = name
        self.bundle = bundle
        self.batch = batch
        self.view = view
        self.geom_label = geom_label
        self.world_to_ref = world_to_ref


class MjwarpScene(Scene):
    """One case on one world slot of a batch. Created by :meth:`MjwarpSimulator.open`."""

    def __init__(self, task: _Task, slot: int, cameras: tuple[str, ...], horizon: int,
                 max_render_size: int, control_dt: float) -> None:
        import numpy as np

        self._t = task
        self._b = task.batch
        self._slot = slot
        self._cameras = cameras
        self._horizon = horizon
        self._max_render = max_render_size
        self._closed = False
        rs = _RS_TASKS[task.name]
        self.info = TaskInfo(name=task.name, instruction=rs.instruction, objects=rs.objects)
        self._bounds = rs.workspace
        self.control_dt = control_dt
        self.steps = 0
        m = task.bundle.model
        self._finger_span: list[tuple[int, float, float]] = []
        for j in task.bundle.meta["robot"]["gripper_joints"]:
            jid = m.joint(j).id
            lo, hi = (float(v) for v in m.jnt_range[jid])
            span = (lo, hi) if abs(hi) >= abs(lo) else (hi, lo)
            self._finger_span.append((int(m.jnt_qposadr[jid]), span[0], span[1]))
        self._np = np

    # ------------------------------------------------------------------ helpers

    def _live(self) -> None:
        if self._closed:
            raise RuntimeError(f"this {self.info.name} scene is closed")

    def _row(self) -> np.ndarray:
        row: np.ndarray = self._b.obs[self._slot]
        return row

    @property
    def slot(self) -> int:
        """The world this scene runs on (privileged: tests and benchmarks)."""
        return self._slot

    @property
    def steps_left(self) -> int:
        return max(0, self._horizon - self.steps)

    # ------------------------------------------------------------------ Scene

    def cameras(self) -> list[str]:
        return list(self._cameras)

    def render(self, camera: str, width: int, height: int, depth: bool = True,
               segmentation: bool | None = None) -> Frame:
        """A frame made from the world's state (see ``_mjwarp_view``): same conventions as the
        robosuite plugin's rendered frames."""
        self._live()
        if camera not in self._cameras:
            raise ValueError(f"unknown camera {camera!r} for task {self.info.name}; cameras: "
                             f"{', '.join(self._cameras)}")
        for label, v in (("width", width), ("height", height)):
            if not 8 <= int(v) <= self._max_render:
                raise ValueError(f"render {label} {v} is outside 8..{self._max_render}")
        row = self._row()
        lay = self._b.layout
        cam = row[lay.cam(camera)]
        seg = depth if segmentation is None else segmentation

        def body_pose(name: str) -> tuple[np.ndarray, np.ndarray]:
            r = row[lay.body(name)]
            return r[:3], r[3:7]

        labels = {i: n for i, n in enumerate(self.info.objects, start=1)}
        return self._t.view.frame(camera, int(width), int(height), cam[:3],
                                  cam[3:].reshape(3, 3), body_pose, labels, depth, bool(seg))

    def eef_pose(self) -> Pose:
        import mujoco

        np = self._np
        self._live()
        row = self._row()
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(row[self._b.layout.eef_mat], np.float64))
        if quat[0] < 0:
            quat = -quat
        p = row[self._b.layout.eef_pos]
        return Pose(pos=(float(p[0]), float(p[1]), float(p[2])),
                    quat=(float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])))

    def gripper_opening(self) -> float:
        self._live()
        qpos = self._row()[self._b.layout.qpos]
        vals = [(float(qpos[adr]) - c) / (o - c) for adr, c, o in self._finger_span]
        return float(min(1.0, max(0.0, sum(vals) / len(vals))))

    def apply(self, dpos: Sequence[float], drot: Sequence[float], gripper: float) -> None:
        np = self._np
        self._live()
        p = np.asarray(dpos, dtype=float).reshape(-1)
        r = np.asarray(drot, dtype=float).reshape(-1)
        if p.shape != (3,) or r.shape != (3,):
            raise ValueError(f"apply wants 3 dpos and 3 drot values, got {p.size} and {r.size}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(r)) and np.isfinite(gripper)):
            raise ValueError("apply got a non-finite value")
        if self.steps >= self._horizon:
            return
        b = self._b
        w2r = self._t.world_to_ref
        delta = np.concatenate([w2r @ p, w2r @ r])
        arm = np.clip((delta - b.out_mid) / b.scale + b.in_mid, b.in_min, b.in_max)
        b.submit(self._slot, arm, min(1.0, max(-1.0, float(gripper))))
        self.steps += 1

    def _touch(self, a: int, c: int) -> bool:
        lay = self._b.layout
        return bool(self._row()[lay.touch][a * lay.nclass + c] > 0.5)

    def contacts(self) -> list[str]:
        from ._mjwarp_batch import LEFT_FINGER, LEFT_PAD, RIGHT_FINGER, RIGHT_PAD

        self._live()
        out = []
        for name in self.info.objects:
            named, other = self._b.object_classes[name]
            if any(self._touch(f, c) for f in (LEFT_PAD, RIGHT_PAD, LEFT_FINGER, RIGHT_FINGER)
                   for c in (named, other)):
                out.append(name)
        return out

    def held_object(self) -> str | None:
        from ._mjwarp_batch import LEFT_PAD, RIGHT_PAD

        self._live()
        for obj in self._t.bundle.meta["objects"]:
            if not obj["contact_geoms"]:
                continue
            named = self._b.object_classes[obj["name"]][0]
            if self._touch(LEFT_PAD, named) and self._touch(RIGHT_PAD, named):
                return str(obj["name"])
        return None

    def success(self) -> bool:
        from ._mjwarp_detect import success

        self._live()
        b = self._b
        return bool(success(self.info.name, self._t.bundle.meta, b.layout, b.object_classes,
                            self._row()[None, :])[0])

    def workspace(self) -> Bounds:
        return self._bounds

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._b.release(self._slot)

    # ------------------------------------------------------------------ privileged (tests, tools)

    def object_pose(self, name: str) -> Pose:
        """Privileged: the world pose of a task object's (first) root body."""
        self._live()
        if name not in self.info.objects:
            raise ValueError(f"unknown object {name!r}; objects: {', '.join(self.info.objects)}")
        body = next(o["bodies"][0] for o in self._t.bundle.meta["objects"] if o["name"] == name)
        r = self._row()[self._b.layout.body(body)]
        return Pose(pos=(float(r[0]), float(r[1]), float(r[2])),
                    quat=(float(r[3]), float(r[4]), float(r[5]), float(r[6])))

    def object_position(self, name: str) -> tuple[float, float, float]:
        return self.object_pose(name).pos

    def state(self) -> np.ndarray:
        """Privileged: qpos and qvel, flattened."""
        self._live()
        row = self._row()
        lay = self._b.layout
        out: np.ndarray = self._np.concatenate([row[lay.qpos], row[lay.qvel]])
        return out


class MjwarpSimulator(Simulator):
    """robosuite tasks on mujoco-warp, N worlds per task stepped together."""

    name: ClassVar[str] = "mjwarp"
    requires: ClassVar[tuple[str, ...]] = ("mujoco", "mujoco_warp", "warp")
    extra: ClassVar[str] = "mjwarp"
    install_hint: ClassVar[str] = MJWARP_INSTALL

    class Config(PluginConfig):
        tasks: tuple[TaskName, ...] = Field(
            default=("lift", "stack", "square"),
            description="Tasks offered: lift (Lift), stack (Stack), square (NutAssemblySquare).")
        worlds: int = Field(
            default=64, ge=1, le=65536,
            description="Worlds per task in one batch: the most cases of a task open at once.")
        device: str = Field(
            default="auto", pattern=r"^(auto|cpu|cuda(:\d+)?)$",
            description="Where mujoco-warp runs: auto (the first CUDA GPU warp sees, else the "
                        "CPU), cpu, cuda or cuda:N.")
        idle: Literal["freeze", "hold"] = Field(
            default="freeze",
            description="What a world whose rollout is not stepping does during the others' "
                        "steps: freeze (its state stands still, as in the robosuite plugin; "
                        "results do not depend on timing) or hold (it steps on, its controller "
                        "holding its last goal, as a real arm would while its agent thinks).")
        bundle_dir: str | None = Field(
            default=None,
            description="Folder of task bundles (compiled models and their meta). Default: "
                        "$HEVO_MJWARP_BUNDLES or ~/.cache/hevo/mjwarp; built there with "
                        "robosuite when missing.")
        control_freq: int = Field(
            default=20, ge=5, le=100,
            description="Controller steps per simulated second (one Scene.apply is one step).")
        horizon: int = Field(
            default=20000, ge=1, le=1_000_000,
            description="Control steps an episode may take; after that apply() leaves the "
                        "world still.")
        cameras: tuple[str, ...] = Field(
            default=_DEFAULT_CAMERAS, min_length=1,
            description="Cameras the scene makes frames for (from the world's state).")
        max_render_size: int = Field(
            default=1024, ge=64, le=4096, description="Largest width or height render() accepts.")
        settle_steps: int = Field(
            default=10, ge=0, le=200,
            description="Control steps run at open (arm held, gripper opening), as the "
                        "robosuite plugin does; not counted in the episode's steps.")
        init_noise: float = Field(
            default=0.02, ge=0.0, le=0.2,
            description="Gaussian noise (radians) on the robot's initial joints, drawn from the "
                        "case seed exactly as robosuite draws it.")
        contacts_per_world: int = Field(
            default=64, ge=8, le=4096,
            description="Contacts allocated per world (mujoco-warp's nconmax).")
        constraints_per_world: int = Field(
            default=256, ge=16, le=16384,
            description="Constraint rows allocated per world (mujoco-warp's njmax).")
        gather_ms: float = Field(
            default=5.0, ge=0.0, le=1000.0,
            description="How long the stepper waits for one more of the worlds that stepped "
                        "last time before it steps without them (they join the next step).")
        cuda_graph: bool = Field(
            default=True, description="Capture a control step as a CUDA graph (GPU only).")

        @field_validator("tasks")
        @classmethod
        def _distinct(cls, v: tuple[str, ...]) -> tuple[str, ...]:
            if len(set(v)) != len(v):
                raise ValueError("tasks are listed twice")
            if not v:
                raise ValueError("at least one task is needed")
            return v

    config: Config
    #: the batched executor runs this many rollouts of this simulator at once
    batching: ClassVar[bool] = True

    def __init__(self, config: PluginConfig | None = None) -> None:
        super().__init__(config)
        self._tasks: dict[str, _Task] = {}
        self._lock = threading.Lock()

    @classmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        tasks = getattr(config, "tasks", None)
        return list(tasks) if tasks is not None else list(TASK_NAMES)

    def preflight(self) -> None:
        require_mjwarp()

    def capacity(self) -> int:
        """Cases of one task that may be open at once (the batched executor reads it)."""
        return self.config.worlds

    def bundle(self, task: str) -> Bundle:
        """Load ``task``'s bundle, building it with robosuite when it is missing."""
        from ._mjwarp_bundle import default_dir, export_task, load_task

        d = Path(self.config.bundle_dir) if self.config.bundle_dir else default_dir()
        try:
            return load_task(task, d)
        except FileNotFoundError:
            pass
        try:
            import robosuite  # noqa: F401
        except ImportError:
            raise HevoError(
                f"no mjwarp bundle for task '{task}' in {d}, and robosuite is not installed to "
                "build one. Build bundles where robosuite is (python -m "
                "hevo.plugins.simulators.mjwarp export --out DIR), copy DIR here and set "
                "simulator.bundle_dir (or HEVO_MJWARP_BUNDLES)") from None
        export_task(task, d)
        return load_task(task, d)

    def _task(self, name: str) -> _Task:
        with self._lock:
            t = self._tasks.get(name)
            if t is not None:
                return t
            require_mjwarp()
            import mujoco
            import numpy as np

            from ._mjwarp_batch import WorldBatch, tracked_bodies
            from ._mjwarp_view import StateView

            c = self.config
            b = self.bundle(name)
            m = b.model
            missing = [cam for cam in c.cameras if cam not in
                       [m.camera(i).name for i in range(m.ncam)]]
            if missing:
                raise HevoError(
                    f"mjwarp task '{name}' has no camera {', '.join(map(repr, missing))}; it has: "
                    f"{', '.join(m.camera(i).name for i in range(m.ncam))}. Fix "
                    "simulator.cameras in the spec.")
            batch = WorldBatch(b, c.worlds, c.device, 1.0 / c.control_freq, idle=c.idle,
                               nconmax=c.contacts_per_world, njmax=c.constraints_per_world,
                               gather_s=c.gather_ms / 1000.0, graph=c.cuda_graph)
            label = np.zeros(m.ngeom, dtype=np.int32)
            for i, obj in enumerate(b.meta["objects"], start=1):
                roots = {m.body(r).id for r in obj["bodies"]}
                for g in range(m.ngeom):
                    bb = int(m.geom_bodyid[g])
                    while bb != 0 and bb not in roots:
                        bb = int(m.body_parentid[bb])
                    if bb in roots:
                        label[g] = i
            view = StateView(b, tracked_bodies(b), label)
            d = mujoco.MjData(m)
            mujoco.mj_forward(m, d)
            base = d.site_xmat[m.site(b.meta["robot"]["base_site"]).id].reshape(3, 3)
            w2r = base.T.copy() if b.meta["osc"]["input_ref_frame"] == "base" else np.eye(3)
            t = _Task(name, b, batch, view, label, w2r)
            self._tasks[name] = t
            return t

    def open(self, case: Case) -> MjwarpScene:
        from ._mjwarp_init import initial_qpos

        names = self.task_names(self.config)
        if case.task not in names:
            raise unknown_task("mjwarp", case.task, names)
        t = self._task(case.task)
        slot = t.batch.acquire()
        try:
            qpos = initial_qpos(t.bundle.meta, t.bundle.model, case.seed, self.config.init_noise)
            t.batch.reset(slot, qpos)
            scene = MjwarpScene(t, slot, tuple(self.config.cameras), self.config.horizon,
                                self.config.max_render_size, 1.0 / self.config.control_freq)
        except BaseException:
            t.batch.release(slot)
            raise
        for _ in range(self.config.settle_steps):
            scene.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0)
        scene.steps = 0
        return scene

    def close(self) -> None:
        with self._lock:
            for t in self._tasks.values():
                t.batch.close()
            self._tasks.clear()


def main(argv: list[str] | None = None) -> int:
    """``python -m hevo.plugins.simulators.mjwarp export --out DIR [--tasks ...] [--full]``:
    build task bundles with robosuite (for a machine without it)."""
    from ._mjwarp_bundle import default_dir, export_task

    ap = argparse.ArgumentParser(prog="python -m hevo.plugins.simulators.mjwarp")
    sub = ap.add_subparsers(dest="cmd", required=True)
    ex = sub.add_parser("export", help="build task bundles with robosuite")
    ex.add_argument("--out", type=Path, default=None, help="bundle folder (default: the cache)")
    ex.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    ex.add_argument("--full", action="store_true",
                    help="also save robosuite's whole model (19 MB xz a task; for rendering)")
    args = ap.parse_args(argv)
    out = args.out or default_dir()
    for task in args.tasks:
        path = export_task(task, out, full=args.full)
        print(f"{task}: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The abstract interfaces every plugin implements, builtin or third-party.

Each plugin class has a ``name`` (the ``type`` a spec uses) and a pydantic ``Config`` with
``extra="forbid"``. hevo builds a plugin as ``cls(cls.Config(**section))``.

Who calls what, in one rollout (all inside the rollout's own process)::

    scene = simulator.open(case)              # the frozen world for this case
    controls = interface.open(scene)          # the primitives every harness builds on
    tools = harness.build_tools(controls)     # the evolvable part
    agent.run(session)                        # acts only through session.call(tool, args)
    verdict = scene.success()                 # the detector; only the rollout runner calls it

and in one round (in the driver): ``optimizer.propose`` -> gate -> ``executor.run`` ->
``selector.decide``.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict

from .models import Case, Decision, Evaluation, Proposal, RejectedEntry, Rollout

if TYPE_CHECKING:
    import numpy as np

    from .session import AgentSession


class PluginConfig(BaseModel):
    """Base of every plugin's ``Config``: strict, so a typo in a spec is an error."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class Plugin(abc.ABC):  # noqa: B024 - each kind's base declares the abstract methods
    """Common base: a ``name`` and a ``Config``. Subclasses override both."""

    name: ClassVar[str] = ""
    kind: ClassVar[str] = ""

    class Config(PluginConfig):
        pass

    def __init__(self, config: PluginConfig | None = None) -> None:
        self.config = config if config is not None else self.Config()

    def preflight(self) -> None:  # noqa: B027 - optional hook
        """Check what the plugin needs outside Python (a binary, an API key, a cluster) and raise
        a :class:`~hevo.core.HevoError` saying how to fix it. Called by ``hevo run`` before any
        rollout runs."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release what the plugin holds (a cluster connection, a browser, warm environments).
        Called once by whoever built it, when done with it; safe to call twice."""

    def __enter__(self) -> Plugin:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- world


@dataclass(frozen=True)
class Pose:
    """A pose in the world frame: position in metres, orientation as a unit quaternion (w, x, y, z)."""

    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def to_dict(self) -> dict[str, list[float]]:
        return {"pos": [round(v, 5) for v in self.pos], "quat": [round(v, 5) for v in self.quat]}


@dataclass
class Frame:
    """One camera frame. ``rgb`` is HxWx3 uint8 (top row first), ``depth`` HxW metres,
    ``segmentation`` HxW int object ids (0 = none; names in ``labels``)."""

    camera: str
    rgb: np.ndarray
    depth: np.ndarray | None
    segmentation: np.ndarray | None
    intrinsics: np.ndarray  # 3x3
    extrinsics: np.ndarray  # 4x4, camera-to-world, OpenCV convention (x right, y down, z forward)
    labels: dict[int, str] = field(default_factory=dict)


@dataclass(frozen=True)
class TaskInfo:
    name: str
    instruction: str
    objects: tuple[str, ...] = ()


class Scene(abc.ABC):
    """A live episode of one case. Created by :meth:`Simulator.open`; only the rollout runner and
    the interface hold it. Harness code never receives a Scene."""

    info: TaskInfo
    control_dt: float = 0.05

    @abc.abstractmethod
    def cameras(self) -> list[str]:
        """Names of the cameras :meth:`render` accepts."""

    @abc.abstractmethod
    def render(self, camera: str, width: int, height: int, depth: bool = True,
               segmentation: bool | None = None) -> Frame:
        """Render one camera. Called by the interface for screenshots and point clouds.

        Depth is metric, along the optical axis. ``segmentation=None`` means "with depth"."""

    @abc.abstractmethod
    def eef_pose(self) -> Pose:
        """The gripper's current pose (tool centre point)."""

    @abc.abstractmethod
    def gripper_opening(self) -> float:
        """0.0 fully closed .. 1.0 fully open."""

    @abc.abstractmethod
    def apply(self, dpos: Sequence[float], drot: Sequence[float], gripper: float) -> None:
        """Advance one control step.

        Args:
            dpos: how far to move the controller's goal this step, metres, world frame (the
                arm follows the goal; :meth:`Controls.execute` closes the loop).
            drot: the same for orientation, axis-angle radians, world frame.
            gripper: -1.0 open .. 1.0 close.
        """

    @abc.abstractmethod
    def contacts(self) -> list[str]:
        """Names of task objects touching the gripper's fingers now."""

    @abc.abstractmethod
    def held_object(self) -> str | None:
        """The task object held between the fingers, if any (the interface's grasp sensor)."""

    @abc.abstractmethod
    def success(self) -> bool:
        """The task's own success detector. Called by the rollout runner only."""

    def workspace(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Axis-aligned bounds (lo, hi) the target gripper may be placed in."""
        return ((-0.4, -0.4, 0.75), (0.4, 0.4, 1.3))

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the episode's resources."""


class Simulator(Plugin):
    """A frozen benchmark: tasks, the cases' initial states and the success detectors."""

    kind = "simulator"

    @classmethod
    @abc.abstractmethod
    def task_names(cls, config: PluginConfig) -> list[str]:
        """Tasks this simulator offers with this config. Must be cheap: the spec validator calls it
        before anything runs, in the driver, without importing the physics engine."""

    @abc.abstractmethod
    def open(self, case: Case) -> Scene:
        """Build the world for ``case``: the same case gives the same initial state in any process.
        Called by the rollout runner once per rollout."""

    def close(self) -> None:
        """Called when the worker process that owns this simulator ends."""


# --------------------------------------------------------------------------- interface


@dataclass(frozen=True)
class Image:
    """An encoded picture a tool returns (PNG or JPEG bytes)."""

    data: bytes
    format: str = "png"
    label: str = ""


@dataclass(frozen=True)
class Feedback:
    """Controller feedback from :meth:`Controls.execute`."""

    reached: bool
    residual_m: float
    residual_deg: float
    steps: int
    contacts: tuple[str, ...]
    holding: str | None
    gripper_opening: float
    pose: Pose
    blocked: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "reached": self.reached,
            "residual_m": round(self.residual_m, 4),
            "residual_deg": round(self.residual_deg, 2),
            "steps": self.steps,
            "contacts": list(self.contacts),
            "holding": self.holding,
            "gripper_opening": round(self.gripper_opening, 3),
            "pose": self.pose.to_dict(),
            "blocked": self.blocked,
        }


class Controls(abc.ABC):
    """The interface primitives of one episode, handed to the harness's ``build_tools``.

    This is everything a harness can reach of the world: views, the virtual target gripper, the
    gripper command, execution with feedback, and perception (point cloud, segmentation). The
    detector and privileged simulator state are not here.
    """

    instruction: str
    #: Set by the rollout runner: receives ``(kind, data)`` for every controller event, so the
    #: timeline holds controller feedback whatever the harness chooses to show the agent.
    listener: Callable[[str, dict[str, Any]], None] | None = None

    def report(self, kind: str, data: dict[str, Any]) -> None:
        """Implementations call this: ``report("execute", feedback.to_dict())`` at the end of
        :meth:`execute`, ``report("gripper", {"close": bool})`` from :meth:`set_gripper` and
        ``report("target", {"pose": ..., "clipped": bool})`` from :meth:`set_target`."""
        if self.listener is not None:
            self.listener(kind, data)

    @abc.abstractmethod
    def views(self) -> list[str]:
        """Named views :meth:`screenshot` accepts; the first is the default view."""

    @abc.abstractmethod
    def screenshot(self, view: str | None = None, width: int | None = None,
                   height: int | None = None) -> Image:
        """A picture of the scene with the target gripper drawn in."""

    @abc.abstractmethod
    def target(self) -> Pose:
        """The virtual target gripper's pose."""

    @abc.abstractmethod
    def set_target(self, pose: Pose) -> Pose:
        """Place the target gripper (clipped to the workspace); returns the pose it took."""

    @abc.abstractmethod
    def set_gripper(self, close: bool) -> None:
        """Command the gripper; applied by the next :meth:`execute`."""

    @abc.abstractmethod
    def execute(self, waypoints: Sequence[Pose] | None = None, max_steps: int = 200,
                tolerance_m: float = 0.005) -> Feedback:
        """Drive the real controller through ``waypoints`` (default: to the target) and report."""

    @abc.abstractmethod
    def robot_pose(self) -> Pose:
        """The real gripper's pose now."""

    @abc.abstractmethod
    def objects(self) -> list[str]:
        """Task objects perception can segment."""

    @abc.abstractmethod
    def point_cloud(self, max_points: int = 20000) -> tuple[np.ndarray, np.ndarray]:
        """Fused coloured point cloud of the scene: (N, 3) xyz metres and (N, 3) uint8 rgb."""

    @abc.abstractmethod
    def object_points(self, name: str) -> np.ndarray:
        """(N, 3) points of one object from depth and segmentation, as a perception module sees it."""

    def frames(self) -> list[tuple[str, bytes]]:
        """Frames the interface kept for evidence (name, encoded image bytes); the runner
        stores them."""
        return []

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the episode's views."""


class Interface(Plugin):
    """Turns a Scene into :class:`Controls` (rendered views, a browser GUI, ...)."""

    kind = "interface"

    @abc.abstractmethod
    def open(self, scene: Scene) -> Controls:
        """Called by the rollout runner once per rollout, after :meth:`Simulator.open`."""

    def close(self) -> None:
        """Called when the worker process ends (a browser shared across rollouts closes here)."""


# --------------------------------------------------------------------------- agents


class TaskAgent(Plugin):
    """The agent that operates the robot through the harness's tools."""

    kind = "agent"

    #: ``"host"`` for an agent that calls a model API over the network (the CLI agents); the
    #: default ``"none"`` gives its process no network at all
    network: ClassVar[Literal["none", "host"]] = "none"

    def sandbox_env(self) -> dict[str, str]:
        """Environment variables the agent's process needs beyond hevo's minimal allowlist
        (its own API key, say). Called in the scene worker before the agent's process starts;
        nothing else of the environment reaches that process."""
        return {}

    def sandbox_paths(self) -> list[tuple[str, bool]]:
        """Host paths the agent's process may see, each with whether it may write there (a CLI
        binary's folder, a test's trace file). Default: none."""
        return []

    @property
    def deterministic(self) -> bool:
        """True when the same case, harness and settings always give the same rollout (enables
        the rollout cache). Default False."""
        return False

    @abc.abstractmethod
    def run(self, session: AgentSession) -> None:
        """Operate the robot until the episode ends.

        Called by the rollout runner once per rollout. Act only through ``session.call``; record
        model turns with ``session.record_turn``. Return when the session is ``done`` or the agent
        gives up; raise on a crash (the rollout ends with ``agent_crash``).
        """


@dataclass(frozen=True)
class ProposalRequest:
    """Everything an optimizer sees in one round (never the held-out set)."""

    round: int
    attempt: int
    worktree: Path
    champion: str
    evidence_dir: Path
    rejected: tuple[RejectedEntry, ...]
    protected_paths: tuple[str, ...]
    seed: int
    repair: tuple[str, ...] = ()
    transcript_dir: Path | None = None


class Optimizer(Plugin):
    """Proposes one bounded change to the harness per round."""

    kind = "optimizer"

    @abc.abstractmethod
    def propose(self, request: ProposalRequest) -> Proposal:
        """Make exactly one commit on top of ``request.champion`` in ``request.worktree``.

        Called by the loop once per round, and again with ``request.repair`` (the gate's reasons)
        after a failed gate, up to the spec's repair tries. On a repair try the worktree still
        holds the failed commit: amend it or reset and commit again.
        """


class Selector(Plugin):
    """Decides whether a challenger replaces the champion."""

    kind = "selector"

    @abc.abstractmethod
    def decide(self, champion: Evaluation, challenger: Evaluation) -> Decision:
        """Called by the loop after both evaluations are complete on the same cases."""

    def settled(self, champion: Evaluation, partial: Evaluation, remaining: int) -> bool:
        """True when no outcome of the ``remaining`` cases can change :meth:`decide`'s verdict.
        The loop may then stop the challenger's evaluation early. Default: never."""
        return False


@dataclass(frozen=True)
class RolloutJob:
    """A rollout to run, self-contained so it can cross a process or machine boundary.

    ``harness_dir`` is the exported, read-only tree of ``harness_commit`` (tree hash ``tree``),
    never a worktree. The worker writes nothing under ``run_dir``: it returns a
    :class:`RolloutOutcome` and the driver writes the record at ``record_path``.
    """

    case: Case
    harness_commit: str
    harness_dir: str
    run_dir: str
    record_path: str
    components: dict[str, dict[str, Any]]  # kind -> {"type": name, **config}
    time_limit_s: float
    max_turns: int
    seed: int
    label: str = ""
    max_frames: int = 12
    retries: int = 2
    tree: str = ""
    campaign: str = ""
    #: the spec's ``sandbox`` section (mode and limits) for the harness and agent processes
    sandbox: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FrameBlob:
    """One frame the agent saw, as encoded bytes; ``event`` is its timeline index (-1: none)."""

    event: int
    data: bytes
    format: str = "png"


@dataclass(frozen=True)
class RolloutOutcome:
    """What a worker returns for one job: the rollout (``frames`` still empty) and the frames
    to store. Only the driver turns this into files (record, frames, journal, cache)."""

    rollout: Rollout
    frames: tuple[FrameBlob, ...] = ()


class Executor(Plugin):
    """Runs rollout jobs, in parallel where it can."""

    kind = "executor"

    @abc.abstractmethod
    def run(self, jobs: Sequence[RolloutJob],
            on_done: Callable[[RolloutJob, RolloutOutcome], None],
            should_stop: Callable[[], bool] | None = None,
            should_drain: Callable[[], bool] | None = None) -> list[RolloutOutcome]:
        """Run every job; call ``on_done(job, outcome)`` in the driver as each rollout finishes.

        Called by the loop once per evaluation with the rollouts not yet recorded. A rollout that
        passes its time limit ends with ``time_limit``; a worker crash is retried (bounded) and
        then ends with ``infra_error``; one rollout's crash never ends the evaluation. When
        ``should_stop()`` turns true, cancel what is queued or running and return (the decision
        is settled). When ``should_drain()`` turns true, start nothing new, let running rollouts
        finish, and return (the budget is spent).
        """


PLUGIN_KINDS: dict[str, type[Plugin]] = {
    "simulator": Simulator,
    "interface": Interface,
    "agent": TaskAgent,
    "optimizer": Optimizer,
    "selector": Selector,
    "executor": Executor,
}

__all__ = [
    "PLUGIN_KINDS",
    "Controls",
    "Executor",
    "Feedback",
    "Frame",
    "FrameBlob",
    "Image",
    "Interface",
    "Optimizer",
    "Plugin",
    "PluginConfig",
    "Pose",
    "ProposalRequest",
    "RolloutJob",
    "RolloutOutcome",
    "Scene",
    "Selector",
    "Simulator",
    "TaskAgent",
    "TaskInfo",
]

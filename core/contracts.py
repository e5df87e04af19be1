"""The abstract interfaces every plugin implements, builtin or third-party.

Each plugin class has a ``name`` (the ``type`` a spec uses) and a pydantic ``Config`` with
``extra="forbid"``. hevo builds a plugin as ``cls(cls.Config(**section))``.

Who calls what, in one rollout (``core/rollout.py``; three processes)::

    scene = simulator.open(case)              # scene worker: the frozen world for this case
    controls = interface.open(scene)          # scene worker: the primitives every harness builds on
    tools = harness.build_tools(proxy)        # harness process (sandboxed): a ControlsProxy
    agent.run(session)                        # agent process (sandboxed): a SessionProxy
    verdict = scene.success()                 # scene worker: the detector, asked by the runner

and in one round (in the driver): ``optimizer.propose`` -> gate -> ``executor.run`` ->
``selector.decide``.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

from pydantic import ConfigDict

from .errors import HevoError
from .models import (
    Case,
    Decision,
    Evaluation,
    Proposal,
    RejectedEntry,
    Rollout,
    Round,
    StrictConfig,
)
from .stats import PairedCounts, paired_from_outcomes

if TYPE_CHECKING:
    import numpy as np

    from .session import AgentSession


class PluginConfig(StrictConfig):
    """Base of every plugin's ``Config``: strict, so a typo or a value of the wrong type in a
    spec is an error (a YAML list may stand for a tuple, a string for a path)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class Plugin(abc.ABC):  # noqa: B024 - each kind's base declares the abstract methods
    """Common base: a ``name`` and a ``Config``. Subclasses override both."""

    name: ClassVar[str] = ""
    kind: ClassVar[str] = ""
    #: Python modules the plugin imports when it runs (``("robosuite", "mujoco")``), checked by
    #: ``hevo validate`` and at the start of ``hevo run`` before any rollout, in the driver,
    #: also for the kinds only workers build (simulator, interface, agent).
    requires: ClassVar[tuple[str, ...]] = ()
    #: The package extra that installs :attr:`requires` (``"robosuite"`` for
    #: ``pip install 'hevo[robosuite]'``); a third-party plugin names its own install command in
    #: :attr:`install_hint` instead.
    extra: ClassVar[str] = ""
    install_hint: ClassVar[str] = ""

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
                   height: int | None = None, format: str | None = None) -> Image:
        """A picture of the scene with the target gripper drawn in. ``format`` (``png`` or
        ``jpeg``) asks for that encoding of this picture (the harness's choice; an interface
        that cannot give it raises ValueError); None gives the interface's own."""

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
    #: the spec's ``sandbox:`` section (JSON), for an optimizer that runs code (a CLI) in hevo's
    #: sandbox: its mode and limits (:func:`hevo.core.sandbox.policy_from_spec` reads it)
    sandbox: Mapping[str, Any] = field(default_factory=dict)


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


class Undecidable(HevoError, ValueError):
    """A selector was asked to decide on evaluations that cannot be decided: a rollout ended in
    an infrastructure error, or cases that have not run could still change the verdict."""


@dataclass(frozen=True)
class SelectorContext:
    """What the loop tells a selector about the campaign around one decision.

    Built by :func:`hevo.core.selection.selector_context` and passed to every
    :class:`Selector` method that takes ``context``. Selectors never see held-out cases.
    """

    #: this round's index, 1 = the first challenger
    round: int
    #: rounds T of the campaign
    rounds: int
    #: earlier rounds, oldest first, with their decisions and counts
    history: tuple[Round, ...] = ()
    #: cases in the training sample D that every decision starts from
    base_cases: int = 0
    #: cases of the training tasks (new seeds, drawn by the loop) that the spec lets one
    #: decision add beyond D, for both harnesses; 0: none
    extra_cases_max: int = 0
    #: of those, added so far in this decision
    extra_cases_used: int = 0
    #: the campaign's seed (for a selector that draws anything at random)
    seed: int = 0

    @property
    def rounds_left(self) -> int:
        """Rounds after this one."""
        return max(0, self.rounds - self.round)

    @property
    def extra_cases_left(self) -> int:
        return max(0, self.extra_cases_max - self.extra_cases_used)

    @property
    def max_cases(self) -> int:
        """The most paired cases this decision can have: D plus the extra-case bound."""
        return self.base_cases + self.extra_cases_max

    def request_cases(self, k: int, reason: str,
                      statistic: dict[str, float] | None = None) -> Decision:
        """Return this from :meth:`Selector.decide` to ask for ``k`` more paired cases before the
        verdict: the loop draws ``k`` new seeds of the training tasks, runs them under both
        harnesses, and calls :meth:`Selector.decide` again with the longer evaluations.

        Raises:
            ValueError: ``k`` is not in ``1..extra_cases_left`` (check it before asking).
        """
        if not 1 <= k <= self.extra_cases_left:
            raise ValueError(f"request_cases({k}): the spec allows {self.extra_cases_left} more "
                             "case(s) in this decision; decide on what ran instead")
        return Decision(promote=False, reason=reason, statistic=dict(statistic or {}), request=k)


@dataclass(frozen=True)
class Pairing:
    """Two evaluations compared case by case, from :func:`pair_evaluations`."""

    #: the planned cases (the challenger's plan, in run order)
    cases: tuple[Case, ...]
    #: case key -> success, the champion's outcomes on the planned cases
    champion: dict[str, bool]
    #: case key -> success, the challenger's outcomes on the cases it ran
    challenger: dict[str, bool]
    #: planned cases the challenger has no outcome for (not run)
    unrun: tuple[Case, ...]

    @property
    def counts(self) -> PairedCounts:
        """Both / wins / losses / neither over the cases both harnesses ran."""
        return paired_from_outcomes(self.champion, self.challenger)

    @property
    def could_win(self) -> int:
        """Unrun cases the champion failed: each could still become a challenger-only success."""
        return sum(not self.champion[c.key] for c in self.unrun if c.key in self.champion)

    @property
    def could_lose(self) -> int:
        """Unrun cases the champion solved: each could still become a champion-only success."""
        return sum(self.champion[c.key] for c in self.unrun if c.key in self.champion)

    def champion_unrun(self) -> tuple[Case, ...]:
        return tuple(c for c in self.cases if c.key not in self.champion)

    def looks(self, points: Sequence[int]) -> list[tuple[int, int, int]]:
        """Cumulative ``(cases, discordant, wins)`` after the first ``k`` planned cases, for each
        ``k`` in ``points`` (increasing) such that both harnesses ran all of them: the looks of
        a sequential test, in plan order."""
        want = sorted(set(points))
        out: list[tuple[int, int, int]] = []
        d = w = 0
        for i, c in enumerate(self.cases, 1):
            if not want or c.key not in self.challenger or c.key not in self.champion:
                break
            ok, champ = self.challenger[c.key], self.champion[c.key]
            d += ok != champ
            w += ok and not champ
            if i == want[0]:
                out.append((i, d, w))
                want.pop(0)
        return out


def pair_evaluations(champion: Evaluation, challenger: Evaluation) -> Pairing:
    """Check that ``challenger`` can be compared with ``champion`` case by case and pair them.

    The challenger's planned cases must be the champion's (a selector compares the same cases);
    every case the challenger ran must have a champion outcome.

    Raises:
        ValueError: the evaluations plan different cases, or a case the challenger ran has no
            champion outcome.
        Undecidable: a rollout of either ended in an infrastructure error.
    """
    plan = challenger.planned_cases
    # skip the comparison only for the loop's one plan object (an empty tuple is a singleton:
    # two evaluations that list no plan are not "the same plan")
    if not (champion.planned and champion.planned is challenger.planned) or not plan:
        a, b = {c.key for c in champion.planned_cases}, {c.key for c in plan}
        if a != b:
            raise ValueError(f"champion and challenger were evaluated on different cases "
                             f"({len(a ^ b)} differ): a selector compares the same cases")
    for ev, who in ((champion, "champion"), (challenger, "challenger")):
        bad = ev.infra_errors()
        if bad:
            raise Undecidable(f"the {who}'s evaluation has {len(bad)} rollout(s) that ended in "
                              f"an infrastructure error ({bad[0].case.key}: {bad[0].error}); "
                              "they are no evidence about the harness: fix the cause and resume")
    champ, chall = champion.results(), challenger.results()
    orphan = [k for k in chall if k not in champ]
    if orphan:
        raise ValueError(f"the challenger ran {len(orphan)} case(s) the champion has no outcome "
                         f"for ({orphan[0]}): pair them on cases both ran")
    return Pairing(cases=plan, champion=champ, challenger=chall,
                   unrun=tuple(c for c in plan if c.key not in chall))


def interleave_by_task(cases: Sequence[Case]) -> list[Case]:
    """``cases`` reordered so that every stretch of them holds the tasks in the proportions of
    the whole (``lift:0 lift:1 stack:0 stack:1`` -> ``lift:0 stack:0 lift:1 stack:1``), each
    task's cases keeping their order. Depends on no outcome: a sequential test's blocks, and the
    loop's extra cases, follow it."""
    by: dict[str, list[Case]] = {}
    for c in cases:
        by.setdefault(c.task, []).append(c)
    tasks = list(by)
    # case j of a task with m cases sits (j + 1/2) / m of the way along; ties go by task order
    keyed = sorted(((j + 0.5) / len(by[t]), i, j) for i, t in enumerate(tasks)
                   for j in range(len(by[t])))
    return [by[tasks[i]][j] for _, i, j in keyed]


class Selector(Plugin):
    """Decides whether a challenger replaces the champion.

    The loop (see :mod:`hevo.core.selection`) runs the challenger's planned cases in the order
    :meth:`order` gives, in blocks; after each block it asks :meth:`settled` (when the spec's
    ``early_stop`` is on) and, once the verdict is settled or every planned case ran, calls
    :meth:`decide` on what ran. Selectors written for the first contract (``decide(champion,
    challenger)`` and ``settled(champion, partial, remaining)``) still work: the loop calls them
    the old way, on complete evaluations only, without early stopping.
    """

    kind = "selector"

    @abc.abstractmethod
    def decide(self, champion: Evaluation, challenger: Evaluation,
               context: SelectorContext | None = None) -> Decision:
        """The verdict on what ran.

        Called by the loop, in the driver, when the challenger's evaluation has stopped: every
        planned case ran, or :meth:`settled` returned True. Both evaluations plan the same
        cases; the champion has an outcome for each case the challenger ran. Cases in
        ``challenger.unrun()`` have no outcome: a verdict given with unrun cases must hold
        whatever their outcomes would have been, and the reason should say so. Infrastructure
        errors are never outcomes (:func:`pair_evaluations` refuses them). Deterministic: a
        resumed campaign asks again and must get the same answer.

        Args:
            champion: the champion's evaluation, planned on the challenger's cases.
            challenger: the challenger's evaluation (``planned`` in run order).
            context: the campaign around this decision; ``None`` when called outside a loop.

        Returns:
            A :class:`Decision`; or ``context.request_cases(k, ...)`` to have ``k`` more paired
            cases run first.

        Raises:
            ValueError: the evaluations are not of the same cases.
            Undecidable: the verdict depends on cases that did not run, or on infra errors.
        """

    def settled(self, champion: Evaluation, partial: Evaluation,
                context: SelectorContext | None = None) -> bool:
        """True when no outcome of ``partial.unrun()`` can change :meth:`decide`'s verdict (and
        no more cases would be requested), so the loop may stop running the challenger.

        Called by the loop after each block of the challenger's rollouts, with ``partial``
        planned on every case and holding those that ran. Default: never (always correct)."""
        return False

    def order(self, champion: Evaluation, cases: Sequence[Case],
              context: SelectorContext | None = None) -> list[Case]:
        """The order in which the loop runs the challenger's ``cases`` (a permutation).

        Default: the cases the champion failed first, so that a decision to keep the champion
        settles soonest. That is right for a verdict that does not depend on the order; a
        sequential test, whose looks see cases in plan order, must return an order that does not
        depend on any outcome."""
        ok = champion.results()
        return sorted(cases, key=lambda c: ok.get(c.key, False))

    def block(self, context: SelectorContext | None = None) -> int | None:
        """Cases per look: the loop runs this many challenger cases between two calls of
        :meth:`settled`. ``None`` (default): the loop's choice (the executor's width)."""
        return None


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
    "Pairing",
    "Plugin",
    "PluginConfig",
    "Pose",
    "ProposalRequest",
    "RolloutJob",
    "RolloutOutcome",
    "Scene",
    "Selector",
    "SelectorContext",
    "Simulator",
    "TaskAgent",
    "TaskInfo",
    "Undecidable",
    "interleave_by_task",
    "pair_evaluations",
]

"""Frozen records that cross process and plugin boundaries.

Every model here is immutable and JSON-serialisable: the journal, the per-rollout records, the
executor's job queue and the evidence manifest are all made of them.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from enum import StrEnum
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

_TASK_RE = re.compile(r"^[A-Za-z0-9_.\-/]+$")


def loosen(annotation: Any, value: Any) -> Any:
    """The only conversions a strict config allows: a YAML list where a tuple is declared, and a
    string where a path is. Everything else must already have its declared type (``true`` is no
    number, ``'0.9'`` is no float): the spec's author sees an error naming the field instead of
    a silent coercion."""
    import types
    import typing
    from pathlib import Path

    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(annotation):
            out = loosen(arg, value)
            if out is not value:
                return out
        return value
    if origin is tuple and isinstance(value, list):
        return tuple(value)
    if annotation is Path and isinstance(value, str):
        return Path(value)
    return value


class StrictConfig(BaseModel):
    """Base of hevo's configuration models: unknown keys and silent type coercions are errors."""

    model_config = ConfigDict(extra="forbid", strict=True)

    @field_validator("*", mode="before")
    @classmethod
    def _lists_and_paths(cls, value: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields.get(info.field_name or "")
        return value if field is None else loosen(field.annotation, value)


class Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Case(Frozen):
    """One reproducible episode: a task of the simulator and the seed that fixes its start."""

    task: str = Field(description="Task name as the simulator knows it, e.g. 'lift'.")
    seed: int = Field(ge=0, description="Seed that fixes the initial placement.")

    @field_validator("task")
    @classmethod
    def _task_name(cls, v: str) -> str:
        if not _TASK_RE.match(v):
            raise ValueError(f"task name {v!r} may only use letters, digits and _ . - /")
        return v

    @property
    def key(self) -> str:
        return f"{self.task}:{self.seed}"

    @property
    def slug(self) -> str:
        """A file-name-safe form of :attr:`key`."""
        return f"{self.task.replace('/', '__')}__{self.seed}"

    @classmethod
    def parse(cls, text: str) -> Case:
        task, sep, seed = text.rpartition(":")
        if not sep or not seed.isdigit():
            raise ValueError(f"case {text!r} is not of the form TASK:SEED (e.g. 'lift:3')")
        return cls(task=task, seed=int(seed))

    def __str__(self) -> str:
        return self.key


class CaseSet(Frozen):
    """A named, ordered list of distinct cases (the training sample D, or the held-out set)."""

    name: str
    cases: tuple[Case, ...]

    @model_validator(mode="after")
    def _distinct(self) -> CaseSet:
        seen: set[str] = set()
        for c in self.cases:
            if c.key in seen:
                raise ValueError(f"case {c.key} appears twice in case set {self.name!r}")
            seen.add(c.key)
        return self

    def __len__(self) -> int:
        return len(self.cases)

    @property
    def tasks(self) -> list[str]:
        return list(dict.fromkeys(c.task for c in self.cases))


class ExitReason(StrEnum):
    """Why a rollout ended. Only ``done`` means the agent ended the episode itself."""

    done = "done"
    turn_limit = "turn_limit"
    time_limit = "time_limit"
    agent_crash = "agent_crash"
    infra_error = "infra_error"
    agent_stopped = "agent_stopped"  # the agent exited without ending the episode
    #: the harness's own process crashed, broke the protocol or ran past its limits: evidence
    #: about the harness (a failure), unlike ``infra_error``
    harness_error = "harness_error"


#: the most tokens a usage counts (exact as a float, so no price can overflow it)
MAX_TOKENS = 10**15
#: the most a usage costs
MAX_COST_USD = 1e9


class Usage(Frozen):
    """Token usage of one agent run, or a sum of them.

    The numbers come from what a CLI or an agent reports (untrusted): each is clamped into
    range (a negative count or cost is 0, NaN is 0, a huge or infinite one the maximum), so no
    report can lower the spend, wedge a budget comparison with NaN or overflow a price."""

    input_tokens: int = 0
    cached_input_tokens: int = 0
    output_tokens: int = 0
    reasoning_tokens: int = 0
    cost_usd: float = 0.0

    @field_validator("input_tokens", "cached_input_tokens", "output_tokens", "reasoning_tokens",
                     mode="before")
    @classmethod
    def _count(cls, v: Any) -> Any:
        if isinstance(v, float) and v != v:
            return 0
        if isinstance(v, int | float) and not isinstance(v, bool):
            return int(min(max(v, 0), MAX_TOKENS))
        return v

    @field_validator("cost_usd", mode="before")
    @classmethod
    def _cost(cls, v: Any) -> Any:
        if isinstance(v, int | float) and not isinstance(v, bool):
            return 0.0 if v != v else float(min(max(v, 0.0), MAX_COST_USD))
        return v

    def __add__(self, other: Usage) -> Usage:
        return Usage(
            input_tokens=self.input_tokens + other.input_tokens,
            cached_input_tokens=self.cached_input_tokens + other.cached_input_tokens,
            output_tokens=self.output_tokens + other.output_tokens,
            reasoning_tokens=self.reasoning_tokens + other.reasoning_tokens,
            cost_usd=self.cost_usd + other.cost_usd,
        )

    @property
    def total_tokens(self) -> int:
        return self.input_tokens + self.output_tokens


EventKind = Literal["turn", "tool_call", "feedback", "message", "error", "note"]


class TimelineEvent(Frozen):
    """One entry of a rollout's ordered timeline.

    ``turn``: a model turn (its text in ``text``). ``tool_call``: a call with ``name``,
    ``arguments``, the result text in ``text``, structured result in ``data`` (controller
    feedback lives here) and ``is_error``. ``message``: text the agent showed. ``error``: an
    error outside a tool call. ``feedback``: a controller event reported by the interface
    (``name`` is ``execute``, ``gripper`` or ``target``; the payload in ``data``), recorded by the
    control plane whatever the harness shows. ``note``: something the control plane recorded.
    """

    t: float = Field(description="Seconds since the rollout started.")
    kind: EventKind
    name: str | None = None
    arguments: dict[str, Any] | None = None
    text: str = ""
    data: dict[str, Any] | None = None
    is_error: bool = False
    images: tuple[str, ...] = Field(
        default=(), description="Frames attached to this event, relative to the run directory."
    )


class Rollout(Frozen):
    """The record of one rollout: a case run under one harness commit by the task agent."""

    case: Case
    harness_commit: str
    agent: str
    success: bool = Field(description="The simulator's detector, never the agent's claim.")
    exit_reason: ExitReason
    timeline: tuple[TimelineEvent, ...] = ()
    wall_s: float = 0.0
    turns: int = 0
    tool_calls: int = 0
    usage: Usage = Usage()
    error: str | None = None
    attempts: int = Field(default=1, description="1 + infrastructure retries.")
    frames: tuple[str, ...] = ()
    instruction: str = ""
    cache_key: str | None = None
    cached: bool = False
    campaign: str = Field(default="", description="The campaign that ran it (checked on resume).")
    label: str = Field(default="", description="The evaluation label (``train-<commit12>``).")
    tree: str = Field(default="", description="Git tree hash of the harness that ran.")
    truncated: dict[str, int] = Field(
        default_factory=dict,
        description="What the control plane cut to stay within its output bounds "
        "(for example ``{'timeline_events': 120, 'text_chars': 5000}``).")


#: why an evaluation stopped: every planned case ran (``complete``); the selector's verdict was
#: settled before every case ran (``settled``); the budget ran out (``budget``); the run was
#: stopped, killed or lost rollouts to infrastructure errors (``interrupted``)
StopReason = Literal["complete", "settled", "budget", "interrupted"]


class Evaluation(Frozen):
    """A harness commit evaluated on cases: what was planned, what ran, and why it stopped.

    ``rollouts`` are the rollouts that ran, never filler for those that did not. ``planned`` is
    every case planned, in the order the loop runs them; it is empty in evaluations made before
    it existed, and then the planned cases are the rollouts' cases. A planned case has an
    *outcome* when it has a rollout that did not end in ``infra_error``: an infrastructure
    failure says nothing about the harness, so no rate, interval or selector counts it, and an
    evaluation that still holds one is not :attr:`decidable`.
    """

    harness_commit: str
    case_set: str
    rollouts: tuple[Rollout, ...]
    planned: tuple[Case, ...] = Field(
        default=(), description="Cases planned, in run order (empty: the rollouts' cases).")
    stop: StopReason = Field(default="complete", description="Why the evaluation stopped.")

    @model_validator(mode="after")
    def _consistent(self) -> Evaluation:
        seen: set[str] = set()
        for r in self.rollouts:
            if r.case.key in seen:
                raise ValueError(f"case {r.case.key} has two rollouts in one evaluation")
            seen.add(r.case.key)
        if self.planned:
            keys = [c.key for c in self.planned]
            if len(set(keys)) != len(keys):
                raise ValueError("an evaluation plans each case once")
            missing = seen - set(keys)
            if missing:
                raise ValueError(f"rollouts of unplanned cases: {', '.join(sorted(missing)[:5])}")
        return self

    # ---- what was planned
    @property
    def planned_cases(self) -> tuple[Case, ...]:
        """The planned cases in run order (the rollouts' cases for an old evaluation)."""
        return self.planned or tuple(r.case for r in self.rollouts)

    @property
    def n_planned(self) -> int:
        return len(self.planned) if self.planned else len(self.rollouts)

    # ---- what ran
    def results(self) -> dict[str, bool]:
        """Case key -> success, for the planned cases that have an outcome (infrastructure
        errors excluded), in run order."""
        return {r.case.key: r.success for r in self.rollouts
                if r.exit_reason != ExitReason.infra_error}

    @property
    def n_run(self) -> int:
        """Planned cases with an outcome."""
        return sum(r.exit_reason != ExitReason.infra_error for r in self.rollouts)

    @property
    def successes(self) -> int:
        """Successes among the cases with an outcome."""
        return sum(r.success and r.exit_reason != ExitReason.infra_error for r in self.rollouts)

    @property
    def n(self) -> int:
        """Rollouts recorded, infrastructure errors included (kept for old callers; say
        :attr:`n_planned` or :attr:`n_run`)."""
        return len(self.rollouts)

    @property
    def rate(self) -> float:
        """Successes per case with an outcome (0.0 when none ran)."""
        n = self.n_run
        return self.successes / n if n else 0.0

    def infra_errors(self) -> tuple[Rollout, ...]:
        """Rollouts that ended in ``infra_error`` after their retries: no evidence either way."""
        return tuple(r for r in self.rollouts if r.exit_reason == ExitReason.infra_error)

    @property
    def n_infra(self) -> int:
        return len(self.infra_errors())

    def unrun(self) -> tuple[Case, ...]:
        """Planned cases without an outcome (not run yet, stopped early, or infra errors)."""
        have = self.results()
        return tuple(c for c in self.planned_cases if c.key not in have)

    @property
    def complete(self) -> bool:
        """Every planned case has an outcome."""
        return self.n_run == self.n_planned

    @property
    def decidable(self) -> bool:
        """No rollout ended in an infrastructure error (a selector may decide on it)."""
        return self.n_infra == 0

    def by_case(self) -> dict[str, Rollout]:
        """Case key -> rollout, for every rollout recorded (infrastructure errors included)."""
        return {r.case.key: r for r in self.rollouts}

    def restrict(self, cases: Sequence[Case], stop: StopReason | None = None) -> Evaluation:
        """The same harness's evaluation planned on ``cases`` (in that order), with the rollouts
        it has of them."""
        keys = {c.key for c in cases}
        return Evaluation(harness_commit=self.harness_commit, case_set=self.case_set,
                          rollouts=tuple(r for r in self.rollouts if r.case.key in keys),
                          planned=tuple(cases), stop=self.stop if stop is None else stop)

    def summary(self, label: str = "") -> EvaluationSummary:
        return EvaluationSummary(label=label, commit=self.harness_commit, n=self.n_planned,
                                 n_run=self.n_run, successes=self.successes,
                                 n_infra=self.n_infra, stop=self.stop)

    @property
    def usage(self) -> Usage:
        total = Usage()
        for r in self.rollouts:
            total = total + r.usage
        return total


class EvaluationSummary(Frozen):
    """The counts of an :class:`Evaluation`, as the journal and ``hevo status`` keep them."""

    label: str = ""
    commit: str = ""
    n: int = Field(ge=0, description="Cases planned.")
    n_run: int = Field(ge=0, description="Planned cases with an outcome.")
    successes: int = Field(ge=0, description="Successes among them.")
    n_infra: int = Field(default=0, ge=0, description="Rollouts that ended in infra_error.")
    stop: StopReason = "complete"


class Decision(Frozen):
    """A selector's verdict on a challenger.

    ``request > 0`` is not a verdict yet: the selector asks the loop for that many more paired
    cases of the training distribution (see :meth:`SelectorContext.request_cases`); the loop
    runs them under both harnesses and asks again.
    """

    promote: bool
    reason: str
    statistic: dict[str, float] = Field(default_factory=dict)
    request: int = Field(default=0, ge=0, description="More paired cases asked for before the "
                         "verdict (0: this is the verdict).")


GateCheck = Literal[
    "no_commit",
    "not_one_commit",
    "empty_commit",
    "protected_path",
    "invalid_manifest",
    "tests_failed",
    "tests_timeout",
    "unsafe_tree",  # a link, submodule, .git or '..' name, or a file or tree over its size limit
    "tests_moved",  # the manifest drops or relocates the champion's tests folder
    "root_file",  # a file that changes how pytest collects (conftest.py, pytest.ini, ...)
    "tools_failed",  # the tools module does not import or build_tools fails (in the sandbox)
]


class GateResult(Frozen):
    passed: bool
    failures: tuple[GateCheck, ...] = ()
    reasons: tuple[str, ...] = ()
    changed_paths: tuple[str, ...] = ()
    tests_output: str = ""
    wall_s: float = 0.0


class Proposal(Frozen):
    """What an optimizer returns: it has committed in the worktree it was given."""

    message: str = ""
    usage: Usage = Usage()
    transcript: str | None = Field(
        default=None, description="Path of the optimizer's transcript, relative to the run dir."
    )
    detail: dict[str, Any] = Field(default_factory=dict)


class RejectedEntry(Frozen):
    """One line of the rejected log shown to the optimizer."""

    round: int
    commit: str | None
    summary: str
    reason: str
    successes: int | None = None
    champion_successes: int | None = None


class Round(Frozen):
    """One round of Algorithm 1."""

    index: int
    champion: str
    challenger: str | None
    gate: GateResult
    attempts: int
    champion_successes: int
    challenger_successes: int | None
    decision: Decision | None
    summary: str = ""
    usage: Usage = Usage()
    saved_rollouts: int = Field(default=0, description="Challenger rollouts not run because "
                                "the decision was settled early.")
    champion_result: EvaluationSummary | None = Field(
        default=None, description="The champion's evaluation the decision used (None in rounds "
        "journaled before it existed).")
    challenger_result: EvaluationSummary | None = Field(
        default=None, description="The challenger's evaluation: cases planned, run, successes.")
    extra_cases: int = Field(default=0, ge=0, description="Cases of the training tasks the "
                             "selector asked for beyond the training sample in this round.")

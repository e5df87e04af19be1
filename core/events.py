"""The journal's events: one pydantic model per event name, read as a discriminated union.

``journal.jsonl`` holds one JSON record per line, ``{"seq": n, "t": unix time, "event": name,
...fields}``. Every event hevo writes has a model here, whose fields are exactly what its writer
passes to :meth:`hevo.core.journal.Journal.append`; a record with a field its model does not
name is refused (``extra="forbid"``), on write and on read. Two values are open-ended on
purpose, and typed as such: a round's ``timings`` (the round's phases -> seconds) and a
decision's ``statistic`` (the numbers a selector names -> values).

Reading is lenient about *absent* fields, strict about everything else: a journal written before
a field existed still reads (the field takes its default), but a field of the wrong type, an
unknown field or an unknown event is a :class:`JournalError` naming the line, the event and the
field. Writing is strict about absent fields too: every field of the model must be passed
except those in its ``optional`` set (:func:`validate_new`).

The run directory's format carries a version, ``schema_version`` in ``spec.json``
(:data:`SCHEMA_VERSION`); a run directory without one is version 1, and one of a newer version
than this hevo reads is refused with a clear error (:func:`check_schema`).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeAlias, cast

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    model_validator,
)

from .errors import HevoError
from .models import (
    EvaluationSummary,
    ExitReason,
    GateCheck,
    GateResult,
    Round,
    StopReason,
    Usage,
)

#: the run directory's format: written into ``spec.json`` of new runs as ``schema_version``
SCHEMA_VERSION = 1
#: the key of the version in ``spec.json``
SCHEMA_KEY = "schema_version"


class JournalError(HevoError):
    """A journal record (or a run directory) this hevo cannot read or must not write."""


# --------------------------------------------------------------------------- the models


class Record(BaseModel):
    """A journal value: immutable, no field it does not name. ``optional`` names the fields a
    writer may leave out; every other field must be passed when the record is written."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    optional: ClassVar[frozenset[str]] = frozenset()

    @model_validator(mode="after")
    def _complete_when_written(self, info: ValidationInfo) -> Record:
        if isinstance(info.context, dict) and info.context.get("write"):
            missing = [f for f in type(self).model_fields
                       if f not in self.model_fields_set and f not in self.optional]
            if missing:
                raise ValueError(f"missing field(s) {', '.join(missing)}")
        return self


class Event(Record):
    """Fields every record has: its position in the journal and when it was written (records
    of hand-made or very old journals may lack them)."""

    optional: ClassVar[frozenset[str]] = frozenset()
    seq: int | None = None
    t: float | None = None


class CampaignStarted(Event):
    """The campaign's first record: the baseline commit and the campaign's shape."""

    event: Literal["campaign_started"] = "campaign_started"
    baseline: str
    harness: str | None = Field(default=None, description="The harness repository's path.")
    ref: str | None = None
    rounds: int | None = None
    b: int | None = Field(default=None, description="Cases in the training sample.")


class EvaluationStarted(Event):
    event: Literal["evaluation_started"] = "evaluation_started"
    label: str
    commit: str | None = None
    case_set: str | None = None
    n: int | None = Field(default=None, description="Cases planned.")


class RolloutFinished(Event):
    """One rollout's outcome (its record is ``rollouts/<label>/<slug>.json``)."""

    event: Literal["rollout"] = "rollout"
    label: str
    case: str
    success: bool = False
    exit_reason: ExitReason | None = None
    attempts: int = 1
    cached: bool = False
    cache_key: str | None = None
    wall_s: float | None = None
    cost_usd: float | None = None
    tokens: int | None = None

    @property
    def is_outcome(self) -> bool:
        """An ``infra_error`` rollout is no outcome: it says nothing about the harness."""
        return self.exit_reason != ExitReason.infra_error


class EvaluationFinished(Event):
    """The counts of a finished evaluation (:func:`hevo.core.selection.evaluation_record`)."""

    event: Literal["evaluation_finished"] = "evaluation_finished"
    label: str
    commit: str | None = None
    case_set: str | None = None
    n: int = Field(description="Cases planned (in journals before n_run: cases run).")
    n_run: int | None = None
    successes: int
    n_infra: int | None = None
    stop: StopReason | None = None
    saved: int | None = None
    ci95: tuple[float, float] | None = None
    usage: Usage | None = None

    @property
    def ran(self) -> int:
        """Cases with an outcome: ``n_run`` where the journal has it, else ``n``."""
        return self.n if self.n_run is None else self.n_run


class ProposalMade(Event):
    """One optimizer attempt: the commit it made (None: none) and what it cost."""

    event: Literal["proposal"] = "proposal"
    round: int
    attempt: int
    commit: str | None = None
    message: str = ""
    usage: Usage = Usage()
    error: str | None = None
    cost_usd: float | None = None


class GateChecked(Event):
    """The gate's verdict on one attempt."""

    event: Literal["gate"] = "gate"
    round: int
    attempt: int
    commit: str | None = None
    passed: bool
    failures: tuple[GateCheck, ...] = ()
    reasons: tuple[str, ...] = ()
    summary: str = Field(default="", description="The commit's subject.")
    result: GateResult | None = None


class DecisionRecord(Record):
    """A round's decision as the journal keeps it: :class:`hevo.core.models.Decision`'s
    fields, with defaults for what older journals lack."""

    promote: bool = False
    reason: str = ""
    statistic: dict[str, float] = Field(default_factory=dict, description="Open-ended: the "
                                        "numbers the selector decided on, by its own names.")
    request: int = 0


class RoundRecord(Record):
    """A decided round as the journal keeps it: the fields of :class:`hevo.core.models.Round`,
    with defaults for what older journals lack (:meth:`to_round` gives the model back)."""

    index: int
    champion: str
    challenger: str | None = None
    gate: GateResult | None = None
    attempts: int | None = None
    champion_successes: int | None = None
    challenger_successes: int | None = None
    decision: DecisionRecord | None = None
    summary: str = ""
    usage: Usage = Usage()
    saved_rollouts: int = 0
    champion_result: EvaluationSummary | None = None
    challenger_result: EvaluationSummary | None = None
    extra_cases: int = 0

    @property
    def promoted(self) -> bool:
        return bool(self.decision and self.decision.promote and self.challenger)

    def to_round(self) -> Round:
        """The :class:`hevo.core.models.Round` (what resume continues from)."""
        return Round.model_validate(self.model_dump(exclude_unset=True))


class RoundDecided(Event):
    event: Literal["round"] = "round"
    round: RoundRecord
    timings: dict[str, float] = Field(
        default_factory=dict, description="Open-ended: the round's phases (rollouts_s, "
        "propose_s, gate_s, evidence_s, total_s, control_s, ...) -> seconds.")


class SelectionBlock(Event):
    """A block of the challenger's evaluation ran (:func:`hevo.core.selection.run_decision`)."""

    event: Literal["selection_block"] = "selection_block"
    round: int | None = None
    cases: tuple[str, ...] = ()
    champion_cases: tuple[str, ...] = ()
    stop: StopReason | None = None


class SelectionExtraCases(Event):
    """The selector asked for more paired cases; these were added."""

    event: Literal["selection_extra_cases"] = "selection_extra_cases"
    round: int | None = None
    n: int = 0
    cases: tuple[str, ...] = ()
    reason: str = ""


class HeldoutResult(Event):
    """One node's held-out result. ``n_run`` and ``ci95`` are not written by this hevo; they
    are read where a journal has them (its readers always accepted them)."""

    optional: ClassVar[frozenset[str]] = frozenset({"n_run", "ci95"})
    event: Literal["heldout"] = "heldout"
    node: str
    commit: str
    successes: int
    n: int
    n_run: int | None = None
    ci95: tuple[float, float] | None = None

    @property
    def ran(self) -> int:
        """Cases with an outcome: ``n_run`` where the journal has it, else ``n``."""
        return self.n if self.n_run is None else self.n_run


class Stopped(Event):
    """The campaign stopped before its end (budget; ``infra``: rollouts that gave no outcome)."""

    optional: ClassVar[frozenset[str]] = frozenset({"infra"})
    event: Literal["stopped"] = "stopped"
    reason: str = ""
    infra: bool = False


class CampaignFinished(Event):
    event: Literal["campaign_finished"] = "campaign_finished"
    champion: str | None = None
    baseline: str | None = None
    rounds: int | None = None


AnyEvent: TypeAlias = Annotated[
    CampaignStarted | EvaluationStarted | RolloutFinished | EvaluationFinished | ProposalMade
    | GateChecked | RoundDecided | SelectionBlock | SelectionExtraCases | HeldoutResult
    | Stopped | CampaignFinished,
    Field(discriminator="event")]

#: event name -> its model
MODELS: dict[str, type[Event]] = {
    m.model_fields["event"].default: m
    for m in (CampaignStarted, EvaluationStarted, RolloutFinished, EvaluationFinished,
              ProposalMade, GateChecked, RoundDecided, SelectionBlock, SelectionExtraCases,
              HeldoutResult, Stopped, CampaignFinished)}

_ADAPTER: TypeAdapter[AnyEvent] = TypeAdapter(AnyEvent)


# --------------------------------------------------------------------------- validation


def _problem(e: ValidationError, tag: str | None = None) -> str:
    """The errors as ``field 'a.b': why``; ``tag``: the union's tag, which pydantic puts first
    in each location of a discriminated union (it is not a field)."""
    parts = []
    for err in e.errors(include_url=False):
        loc = [str(x) for x in err["loc"]]
        if tag is not None and loc[:1] == [tag]:
            loc = loc[1:]
        field = ".".join(loc)
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            parts.append(f"unknown field {field!r}")
        elif field:
            parts.append(f"field {field!r}: {msg}")
        else:
            parts.append(msg)
    return "; ".join(parts)


def _unknown(name: Any, where: str) -> JournalError:
    return JournalError(f"{where}unknown event {name!r}; known events: "
                        f"{', '.join(sorted(MODELS))}")


def validate_new(record: Mapping[str, Any]) -> AnyEvent:
    """The event a writer is about to append (``seq``, ``t``, ``event`` and its fields), checked
    as strictly as the model allows: unknown event, unknown, missing or mistyped field."""
    name = record.get("event")
    model = MODELS.get(name) if isinstance(name, str) else None
    if model is None:
        raise _unknown(name, "journal append: ")
    try:
        return cast(AnyEvent, model.model_validate(dict(record), context={"write": True}))
    except ValidationError as e:
        raise JournalError(f"journal append: event {name!r}: {_problem(e)}; fix: "
                           f"pass the fields of hevo.core.events.{model.__name__}") from None


def parse_event(record: Any, where: str = "") -> AnyEvent:
    """One record read back from a journal, as its typed event (``where`` prefixes errors)."""
    if not isinstance(record, dict):
        raise JournalError(f"{where}not a JSON object")
    name = record.get("event")
    if not isinstance(name, str) or name not in MODELS:
        raise _unknown(name, where)
    try:
        return _ADAPTER.validate_python(record)
    except ValidationError as e:
        raise JournalError(f"{where}event {name!r}: {_problem(e, name)}") from None


# --------------------------------------------------------------------------- reading a file


def iter_records(path: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    """``(line number, record)`` of a journal file, as the journal reads it on open: a last
    line without its newline (a crash mid-write, or a line still being written) and a run of
    lines at the end that are not JSON (a write torn at a newline) are left out; the journal
    cuts them on its next open. A line that is not JSON before a record is a
    :class:`JournalError` (the file was damaged, not torn)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return
    lines = data.split(b"\n")[:-1]  # what follows the last newline is torn (or nothing)
    end = len(lines)
    while end and _not_json(lines[end - 1]):
        end -= 1
    for i in range(end):
        if not lines[i].strip():
            continue
        try:
            rec = json.loads(lines[i])
        except ValueError:
            raise JournalError(f"{path}:{i + 1}: not a JSON record, but records follow it: "
                               "the journal is damaged") from None
        yield i + 1, rec


def _not_json(line: bytes) -> bool:
    if not line.strip():
        return True
    try:
        json.loads(line)
    except ValueError:
        return True
    return False


def read_events(path: Path) -> list[AnyEvent]:
    """Every event of the journal at ``path`` (none if there is no file), typed; the run
    directory's schema version is checked first (:func:`check_schema`)."""
    check_schema(path.parent)
    return [parse_event(rec, f"{path}:{n}: ") for n, rec in iter_records(path)]


# --------------------------------------------------------------------------- the run directory


def schema_version(spec: Mapping[str, Any]) -> int:
    """The schema version a stored spec says (1 when it says none: runs written before it)."""
    v = spec.get(SCHEMA_KEY, 1)
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise JournalError(f"spec.json: {SCHEMA_KEY} {v!r} is not a version number")
    return v


def check_schema(run_dir: Path, spec: Mapping[str, Any] | None = None) -> int:
    """The run directory's schema version; a :class:`JournalError` when it is newer than this
    hevo reads. ``spec``: its ``spec.json``, if already read."""
    if spec is None:
        spec = read_spec_file(run_dir)
    v = schema_version(spec)
    if v > SCHEMA_VERSION:
        raise JournalError(
            f"{run_dir} was written by a newer hevo (run directory schema {v}; this hevo reads "
            f"up to {SCHEMA_VERSION}); fix: upgrade hevo to read or resume it")
    return v


def read_spec_file(run_dir: Path) -> dict[str, Any]:
    """``spec.json`` as stored (its version key included); {} when there is none or it is not a
    JSON object."""
    try:
        data = json.loads((run_dir / "spec.json").read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def read_spec(run_dir: Path) -> dict[str, Any]:
    """The resolved spec a run directory stores, its schema version checked and removed (what a
    resume compares with the spec it is given)."""
    spec = read_spec_file(run_dir)
    check_schema(run_dir, spec)
    return {k: v for k, v in spec.items() if k != SCHEMA_KEY}


def versioned_spec(resolved: Mapping[str, Any]) -> dict[str, Any]:
    """``resolved`` with this hevo's :data:`SCHEMA_VERSION`: what a new run's ``spec.json``
    holds (``json.dumps(versioned_spec(resolved), indent=2)``)."""
    return {**resolved, SCHEMA_KEY: SCHEMA_VERSION}

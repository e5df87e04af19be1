"""What a run directory's journal says, as one typed state: :meth:`RunState.replay`.

Every reader of a journal goes through here: ``hevo status`` and ``hevo report``
(``core/status.py``), the report page and ``hevo serve`` (``core/html_report.py``), a sweep's
aggregates (``core/sweep.py``) and a campaign's resume (its :class:`hevo.core.journal.Journal`
keeps a state up to date as it appends). The state is a fold of the events in journal order
(:meth:`RunState.apply`), so a journal cut anywhere gives the state of the run at that point:
rounds decided, the round in progress, the champion's history, each evaluation with its
per-case outcomes, held-out results, the rejected log, what was spent, whether it finished.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from .events import (
    AnyEvent,
    CampaignFinished,
    CampaignStarted,
    EvaluationFinished,
    EvaluationStarted,
    Event,
    GateChecked,
    HeldoutResult,
    JournalError,
    ProposalMade,
    RolloutFinished,
    RoundDecided,
    RoundRecord,
    SelectionBlock,
    SelectionExtraCases,
    Stopped,
    read_events,
    read_spec_file,
)
from .models import RejectedEntry, Round, Usage

E = TypeVar("E", bound=Event)


def label_of(commit: str, which: str = "train") -> str:
    """An evaluation's label: ``train-<commit12>`` or ``heldout-<commit12>``."""
    return f"{which}-{commit[:12]}"


@dataclass
class EvaluationState:
    """One evaluation (one label): its start and finish records and the last rollout record of
    each case (a rollout run again after an infrastructure error replaces the first)."""

    label: str
    commit: str | None = None
    started: EvaluationStarted | None = None
    finished: EvaluationFinished | None = None
    rollouts: dict[str, RolloutFinished] = field(default_factory=dict)

    @property
    def which(self) -> str:
        """``train`` or ``heldout`` (the label's prefix)."""
        return self.label.split("-")[0]

    @property
    def is_finished(self) -> bool:
        return self.finished is not None

    def outcomes(self) -> dict[str, bool]:
        """case -> success, for the rollouts that are outcomes (no ``infra_error``)."""
        return {c: r.success for c, r in self.rollouts.items() if r.is_outcome}

    @property
    def planned(self) -> int | None:
        """Cases planned: the finished record's ``n`` where it also says ``n_run`` (before it
        did, its ``n`` counted the cases run), else the start's."""
        if self.finished is not None and self.finished.n_run is not None:
            return self.finished.n
        return self.started.n if self.started is not None else None


@dataclass
class RoundState:
    """A round's records: its attempts (proposal and gate), its decision's blocks and, once
    decided, its ``round`` record (None while it is in progress)."""

    index: int
    proposals: list[ProposalMade] = field(default_factory=list)
    gates: list[GateChecked] = field(default_factory=list)
    selection: list[SelectionBlock | SelectionExtraCases] = field(default_factory=list)
    decided: RoundDecided | None = None

    @property
    def record(self) -> RoundRecord | None:
        return self.decided.round if self.decided is not None else None

    @property
    def passed(self) -> GateChecked | None:
        """The attempt that passed the gate, if one did."""
        return next((g for g in self.gates if g.passed), None)

    def proposal(self, attempt: int | None) -> ProposalMade | None:
        return next((p for p in self.proposals if p.attempt == attempt), None)

    def proposal_usage(self) -> Usage:
        """What the optimizer used in this round, over every attempt."""
        total = Usage()
        for p in self.proposals:
            total = total + p.usage
        return total


@dataclass
class RunState:
    """The state of one run, folded from its journal's events (:meth:`replay`)."""

    events: list[AnyEvent] = field(default_factory=list)
    started: CampaignStarted | None = None
    finished: CampaignFinished | None = None
    stopped: Stopped | None = None
    #: label -> evaluation, in the order their first record came
    evaluations: dict[str, EvaluationState] = field(default_factory=dict)
    #: round index -> its records, in the order their first record came
    round_states: dict[int, RoundState] = field(default_factory=dict)
    #: the decided rounds, in journal order (what resume continues from)
    rounds: list[RoundDecided] = field(default_factory=list)
    heldout: list[HeldoutResult] = field(default_factory=list)
    #: what the run spent: its rollouts' and its proposals' cost (the budget's account)
    spent_usd: float = 0.0
    #: the rollouts' share of it
    rollouts_usd: float = 0.0
    _by_type: dict[type, list[Any]] = field(default_factory=dict, repr=False)

    # ------------------------------------------------------------------ building
    @classmethod
    def replay(cls, events: Iterable[AnyEvent]) -> RunState:
        """The state after ``events`` (a journal's, in order)."""
        st = cls()
        for e in events:
            st.apply(e)
        return st

    @classmethod
    def load(cls, run_dir: Path) -> RunState:
        """The state of the run directory ``run_dir`` from its journal (a torn last line left
        out); a :class:`JournalError` for a newer schema, an unknown event or a bad field."""
        return cls.replay(read_events(run_dir / "journal.jsonl"))

    def apply(self, e: AnyEvent) -> None:
        """Fold one more event into the state (the journal calls it as it appends)."""
        self.events.append(e)
        self._by_type.setdefault(type(e), []).append(e)
        if isinstance(e, CampaignStarted):
            self.started = self.started or e
        elif isinstance(e, EvaluationStarted):
            ev = self.evaluation(e.label, create=True)
            ev.started = e
            ev.commit = ev.commit or e.commit or None
        elif isinstance(e, RolloutFinished):
            self.evaluation(e.label, create=True).rollouts[e.case] = e
            self.spent_usd += e.cost_usd or 0.0
            self.rollouts_usd += e.cost_usd or 0.0
        elif isinstance(e, EvaluationFinished):
            ev = self.evaluation(e.label, create=True)
            ev.finished = e
            ev.commit = ev.commit or e.commit or None
        elif isinstance(e, ProposalMade):
            self._round(e.round).proposals.append(e)
            self.spent_usd += e.cost_usd or 0.0
        elif isinstance(e, GateChecked):
            self._round(e.round).gates.append(e)
        elif isinstance(e, SelectionBlock | SelectionExtraCases):
            if e.round is not None:
                self._round(e.round).selection.append(e)
        elif isinstance(e, RoundDecided):
            self._round(e.round.index).decided = e
            self.rounds.append(e)
        elif isinstance(e, HeldoutResult):
            self.heldout.append(e)
        elif isinstance(e, Stopped):
            self.stopped = e
        elif isinstance(e, CampaignFinished):
            self.finished = self.finished or e

    def _round(self, t: int) -> RoundState:
        rs = self.round_states.get(t)
        if rs is None:
            rs = self.round_states[t] = RoundState(index=t)
        return rs

    # ------------------------------------------------------------------ reading
    def of(self, kind: type[E]) -> list[E]:
        """Every event of one kind, in journal order."""
        return list(self._by_type.get(kind, ()))

    def evaluation(self, label: str, create: bool = False) -> EvaluationState:
        ev = self.evaluations.get(label)
        if ev is None:
            ev = EvaluationState(label=label)
            if not create:
                return ev  # an empty view: nothing journaled under this label
            self.evaluations[label] = ev
        return ev

    def has_rollout(self, label: str, case: str) -> bool:
        """Whether a rollout of ``case`` is journaled under ``label`` (any outcome)."""
        ev = self.evaluations.get(label)
        return ev is not None and case in ev.rollouts

    @property
    def baseline(self) -> str | None:
        return self.started.baseline if self.started else None

    @property
    def b(self) -> int | None:
        return self.started.b if self.started else None

    @property
    def is_finished(self) -> bool:
        return self.finished is not None

    @property
    def last_round(self) -> int:
        """The index of the last decided round (0: none yet); the next to run is one more."""
        return len(self.rounds)

    def champion_history(self) -> list[tuple[int, str]]:
        """``(round, commit)`` of the baseline (round 0) and of each promotion, in order."""
        out: list[tuple[int, str]] = []
        if self.started is not None:
            out.append((0, self.started.baseline))
        for r in self.rounds:
            rd = r.round
            if rd.promoted and rd.challenger:
                out.append((rd.index, rd.challenger))
        return out

    @property
    def champion(self) -> str | None:
        """The champion after the decided rounds (the baseline before any promotion)."""
        hist = self.champion_history()
        return hist[-1][1] if hist else None

    def round_models(self) -> list[Round]:
        """The decided rounds as :class:`hevo.core.models.Round` (what the loop continues
        from)."""
        return [r.round.to_round() for r in self.rounds]

    def pending_rounds(self) -> list[RoundState]:
        """Rounds after the last decided one that have records (an attempt, a block): the round
        in progress."""
        done = max((r.round.index for r in self.rounds), default=0)
        return [self.round_states[t] for t in sorted(self.round_states)
                if t > done and (self.round_states[t].gates or self.round_states[t].proposals)]

    def heldout_of(self, commit: str) -> HeldoutResult | None:
        return next((h for h in self.heldout if h.commit == commit), None)

    def rejected_log(self) -> tuple[RejectedEntry, ...]:
        """The rejected log shown to the optimizer: every attempt the gate refused and every
        challenger not promoted, by round."""
        out: list[RejectedEntry] = []
        for g in self.of(GateChecked):
            if not g.passed:
                out.append(RejectedEntry(round=g.round, commit=g.commit, summary=g.summary,
                                         reason="gate: " + "; ".join(g.reasons)[:500]))
        for r in self.rounds:
            rd = r.round
            if rd.decision and not rd.decision.promote:
                out.append(RejectedEntry(round=rd.index, commit=rd.challenger,
                                         summary=rd.summary, reason=rd.decision.reason,
                                         successes=rd.challenger_successes,
                                         champion_successes=rd.champion_successes))
        return tuple(sorted(out, key=lambda e: e.round))

    def rollout_costs(self) -> list[float]:
        """Each journaled rollout's cost."""
        return [r.cost_usd or 0.0 for r in self.of(RolloutFinished)]

    @property
    def mean_rollout_usd(self) -> float:
        """The mean cost of the journaled rollouts (0 before any): the budget's estimate of
        the next one. Kept as the journal grows, so asking costs nothing."""
        n = len(self._by_type.get(RolloutFinished, ()))
        return self.rollouts_usd / n if n else 0.0

    @property
    def first_t(self) -> float:
        return float(self.events[0].t or 0) if self.events else 0.0

    @property
    def last_t(self) -> float:
        return float(self.events[-1].t or 0) if self.events else 0.0


def load_run(run_dir: Path) -> tuple[RunState, dict[str, Any]]:
    """A run directory's state and its stored spec (``{}`` without one), the schema checked
    once; a :class:`JournalError` for a newer schema or a journal this hevo cannot read."""
    state = RunState.load(run_dir)  # checks the schema first
    return state, read_spec_file(run_dir)


__all__ = ["EvaluationState", "JournalError", "RoundState", "RunState", "label_of", "load_run"]

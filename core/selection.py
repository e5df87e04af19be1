"""The loop's side of a promotion decision, in one place.

``campaign.py`` calls :func:`run_decision` once per round whose challenger passed the gate. It
plans the challenger's cases in the order the selector gives, runs them a block at a time
through a callback the loop provides, asks the selector after each block whether its verdict is
settled, adds the cases of the training distribution the selector asks for (new seeds of the
training tasks, for both harnesses, within the spec's bound), and calls ``decide`` on what ran.
Nothing here runs a rollout, writes a record or touches the journal itself: the callbacks do,
so the same function serves ``hevo run``, tests and the benchmark.

Why blocks: the cases that run between two looks are fixed before they run, so which rollouts a
decision used does not depend on which worker finished first (the old per-rollout check saved 1
or 2 rollouts of the same campaign depending on machine load).

Why no filler: an early-stopped challenger's evaluation holds the rollouts that ran and lists
the ones that did not (``Evaluation.planned``); the selector's ``decide`` reasons about them
explicitly. A rollout that ended in ``infra_error`` is no outcome: :func:`run_decision` raises
:class:`InfraFailure` instead of deciding, and the loop stops (resumable once fixed).

How the loop calls this module: ``Campaign`` in :mod:`hevo.core.campaign` (its round loop), and
``docs/selection.md``, "What the selectors decide on".
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from .contracts import Selector, SelectorContext, Undecidable, interleave_by_task
from .errors import HevoError
from .models import Case, CaseSet, Decision, Evaluation, ExitReason, Rollout, Round, StopReason
from .stats import wilson

__all__ = [
    "BlockRequest",
    "BlockResult",
    "DecisionOutcome",
    "ExtraCases",
    "InfraFailure",
    "SelectorError",
    "call_decide",
    "call_settled",
    "evaluation_record",
    "is_legacy",
    "run_decision",
    "selector_context",
]


class InfraFailure(HevoError):
    """Rollouts ended in ``infra_error`` after their retries: they are no evidence about the
    harness, so the decision is not made and the campaign stops; run it again once the cause
    (a missing extra, a dead worker, a full disk) is fixed and those rollouts are re-run."""

    def __init__(self, message: str, rollouts: Sequence[Rollout] = ()) -> None:
        super().__init__(message)
        self.rollouts = tuple(rollouts)


class SelectorError(HevoError):
    """A selector broke its contract (an order that is not a permutation, a settled verdict that
    a complete evaluation contradicts, a request beyond the bound)."""


# --------------------------------------------------------------------------- context


def selector_context(spec: Any, round_index: int, history: Sequence[Round], base_cases: int,
                     extra_cases_used: int = 0) -> SelectorContext:
    """The :class:`SelectorContext` of round ``round_index``.

    Args:
        spec: the campaign spec (``rounds``, ``seed`` and, once the spec has it,
            ``extra_cases``: the most cases one decision may add; 0 when absent).
        history: the rounds journaled before this one, oldest first.
        base_cases: the size of the training sample D.
    """
    return SelectorContext(round=round_index, rounds=int(spec.rounds), history=tuple(history),
                           base_cases=base_cases,
                           extra_cases_max=int(getattr(spec, "extra_cases", 0) or 0),
                           extra_cases_used=extra_cases_used, seed=int(getattr(spec, "seed", 0)))


# --------------------------------------------------------------------------- extra cases


class ExtraCases:
    """The campaign's one deterministic sequence of extra training cases.

    Extra case j has the task of case ``j mod B`` of the training sample in task-interleaved
    order (so any stretch of extras has the sample's task proportions) and that task's next
    seed, counting up from 0, that is neither in the training sample nor in the held-out set
    nor given to an earlier extra. Every decision draws from the start of the same sequence,
    so a champion that stays keeps its outcomes on the extras it already ran.
    """

    def __init__(self, train: CaseSet | Sequence[Case], heldout: CaseSet | Sequence[Case] | None
                 = None) -> None:
        base = list(train.cases if isinstance(train, CaseSet) else train)
        if not base:
            raise ValueError("extra cases need a training sample to follow")
        self._tasks = [c.task for c in interleave_by_task(base)]
        held = list(heldout.cases if isinstance(heldout, CaseSet) else (heldout or ()))
        self._used: dict[str, set[int]] = {}
        for c in [*base, *held]:
            self._used.setdefault(c.task, set()).add(c.seed)
        self._next: dict[str, int] = {}
        self._seq: list[Case] = []

    def get(self, start: int, k: int) -> list[Case]:
        """Extras ``start .. start + k - 1`` of the sequence."""
        while len(self._seq) < start + k:
            task = self._tasks[len(self._seq) % len(self._tasks)]
            s = self._next.get(task, 0)
            used = self._used.setdefault(task, set())
            while s in used:
                s += 1
            used.add(s)
            self._next[task] = s + 1
            self._seq.append(Case(task=task, seed=s))
        return self._seq[start:start + k]


# --------------------------------------------------------------------------- calling selectors


def _params(fn: Callable[..., Any]) -> Mapping[str, inspect.Parameter]:
    try:
        return inspect.signature(fn).parameters
    except (TypeError, ValueError):  # pragma: no cover - builtins without a signature
        return {}


def _takes_context(fn: Callable[..., Any]) -> bool:
    ps = _params(fn)
    return "context" in ps or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in ps.values())


def is_legacy(selector: Selector) -> bool:
    """True for a selector written for the first contract: ``decide(champion, challenger)``
    without ``context``, or ``settled(champion, partial, remaining)``. The loop then runs every
    planned case and calls ``decide`` on complete evaluations only."""
    return (not _takes_context(selector.decide)
            or "remaining" in _params(selector.settled))


def call_decide(selector: Selector, champion: Evaluation, challenger: Evaluation,
                context: SelectorContext | None) -> Decision:
    """``selector.decide`` with the context when it takes one (the old two-argument form
    otherwise)."""
    if _takes_context(selector.decide):
        return selector.decide(champion, challenger, context=context)
    return selector.decide(champion, challenger)  # type: ignore[call-arg]


def call_settled(selector: Selector, champion: Evaluation, partial: Evaluation,
                 context: SelectorContext | None) -> bool:
    """``selector.settled`` on a partial evaluation; always False for a legacy selector (its
    ``decide`` would need invented outcomes for the unrun cases)."""
    if is_legacy(selector):
        return False
    return bool(selector.settled(champion, partial, context=context))


# --------------------------------------------------------------------------- the decision


@dataclass(frozen=True)
class BlockRequest:
    """Cases to run under one harness: ``label`` names its evaluation (``train-<commit12>``)."""

    commit: str
    label: str
    cases: tuple[Case, ...]


@dataclass(frozen=True)
class BlockResult:
    """What the loop's runner returns for a block: for each request's ``label``, the finished
    rollouts of its cases (run now, loaded from their records, or from the cache), and ``stop``
    when it could not finish them all (``budget``: the budget is spent; ``interrupted``:
    anything else)."""

    rollouts: Mapping[str, Sequence[Rollout]]
    stop: StopReason | None = None


class RunBlock(Protocol):
    def __call__(self, requests: Sequence[BlockRequest]) -> BlockResult: ...


@dataclass
class DecisionOutcome:
    """The result of :func:`run_decision`.

    ``decision`` is None when the evaluation stopped without one (``stop`` says why). The
    ``champion`` evaluation is planned on the challenger's cases, extras included (the loop
    keeps it as the champion's evaluation when the challenger is not promoted); the
    ``challenger`` one holds what ran and lists what did not.
    """

    decision: Decision | None
    champion: Evaluation
    challenger: Evaluation
    extra_cases: tuple[Case, ...] = ()
    blocks: int = 0
    stop: StopReason | None = None
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def saved(self) -> int:
        """Planned challenger cases not run because the verdict was settled."""
        return len(self.challenger.unrun()) if self.decision is not None else 0


def _evaluation(commit: str, case_set: str, plan: Sequence[Case], got: Mapping[str, Rollout],
                stop: StopReason = "complete", keys: Sequence[str] | None = None) -> Evaluation:
    # built from validated cases and rollouts, one rollout per planned case by construction:
    # skip re-validating them after every block (it dominated a decision's cost)
    ks = keys if keys is not None else [c.key for c in plan]
    return Evaluation.model_construct(
        harness_commit=commit, case_set=case_set,
        planned=plan if isinstance(plan, tuple) else tuple(plan), stop=stop,
        rollouts=tuple(got[k] for k in ks if k in got))


def run_decision(selector: Selector, champion: Evaluation, base: Sequence[Case],
                 challenger_commit: str, run_block: RunBlock, *,
                 champion_label: str, challenger_label: str,
                 context: SelectorContext | None = None, early_stop: bool = True,
                 default_block: int = 1, extra: ExtraCases | None = None,
                 done: Iterable[Rollout] = (),
                 on_event: Callable[[dict[str, Any]], None] | None = None) -> DecisionOutcome:
    """Run the challenger on ``base`` (and any extra cases the selector asks for) and decide.

    Args:
        selector: the campaign's selector.
        champion: the champion's evaluation; it must have an outcome for every case of ``base``.
        base: the training sample D.
        challenger_commit: the challenger's commit.
        run_block: the loop's runner (see :class:`BlockResult`): called with the challenger's
            next block and, for extra cases, the champion's; it must return finished records
            instead of running them again (that is what makes a resumed decision the same).
        champion_label, challenger_label: the evaluations' labels, passed back in requests.
        context: from :func:`selector_context`.
        early_stop: the spec's ``early_stop``: ask ``settled()`` after each block. Off, every
            planned case runs (a sequential selector still adds the cases it asks for).
        default_block: cases per block when the selector has no preference (the executor's
            width: as many as run at once).
        extra: the campaign's :class:`ExtraCases` (None: no case may be added).
        done: challenger rollouts already finished (a resumed round); more may come back from
            ``run_block``.
        on_event: called with each record the loop should journal, as it happens
            (``selection_block``: a block ran; ``selection_extra_cases``: cases were added).

    Returns:
        A :class:`DecisionOutcome` (its ``events`` are the records passed to ``on_event``).

    Raises:
        InfraFailure: a rollout ended in an infrastructure error: no decision.
        SelectorError: the selector broke its contract.
    """
    legacy = is_legacy(selector)
    base = list(base)
    champ_got: dict[str, Rollout] = {r.case.key: r for r in champion.rollouts}
    chall_got: dict[str, Rollout] = {r.case.key: r for r in done}
    missing = [c.key for c in base if c.key not in champ_got]
    if missing:
        raise SelectorError(f"the champion's evaluation has no rollout for {len(missing)} case(s) "
                            f"of the training sample ({missing[0]}): evaluate it first")
    base_champion = _evaluation(champion.harness_commit, champion.case_set, base, champ_got)
    _check_infra(base_champion, "champion")
    plan = list(base) if legacy else list(selector.order(base_champion, base, context))
    if sorted(c.key for c in plan) != sorted(c.key for c in base):
        raise SelectorError(f"{selector.name}.order() did not return a permutation of the cases")
    block = None if legacy else selector.block(context)
    block = max(1, int(block or default_block))
    if legacy or not early_stop:
        block = 10**9  # everything planned runs before the selector is asked
    ctx = context
    added: list[Case] = []
    events: list[dict[str, Any]] = []
    blocks = 0
    case_set = champion.case_set

    def note(event: dict[str, Any]) -> None:
        events.append(event)
        if on_event is not None:
            on_event(event)

    keys = [c.key for c in plan]

    def evaluations(stop: StopReason = "complete") -> tuple[Evaluation, Evaluation]:
        planned = tuple(plan)  # one tuple for both: pair_evaluations sees the same plan at once
        return (_evaluation(champion.harness_commit, case_set, planned, champ_got, keys=keys),
                _evaluation(challenger_commit, case_set, planned, chall_got, stop, keys=keys))

    def unrun_left() -> bool:
        return any(k not in chall_got for k in keys)

    def run(cases: Sequence[Case]) -> StopReason | None:
        nonlocal blocks
        reqs = []
        champ_todo = tuple(c for c in cases if c.key not in champ_got)
        if champ_todo:
            reqs.append(BlockRequest(champion.harness_commit, champion_label, champ_todo))
        reqs.append(BlockRequest(challenger_commit, challenger_label, tuple(cases)))
        res = run_block(reqs)
        blocks += 1
        fresh: dict[str, list[Rollout]] = {"champion": [], "challenger": []}
        for req in reqs:
            who = "champion" if req.label == champion_label else "challenger"
            got = champ_got if who == "champion" else chall_got
            want = {c.key for c in req.cases}
            for r in res.rollouts.get(req.label, ()):
                k = r.case.key
                if k in want:
                    got[k] = r
                    fresh[who].append(r)
        note({"event": "selection_block", "round": context.round if context else None,
              "cases": [c.key for c in cases], "champion_cases": [c.key for c in champ_todo],
              "stop": res.stop})
        if res.stop is not None:
            return res.stop
        for who, rs in fresh.items():
            _check_infra_rollouts(rs, who)
        if any(c.key not in chall_got for c in cases) or any(
                c.key not in champ_got for c in champ_todo):
            return "interrupted"  # the runner came back without them: no decision
        return None

    def next_block() -> tuple[list[Case], bool]:
        """The unrun cases of the first block of the plan (blocks at fixed plan positions, so a
        resumed decision runs the same blocks) and whether unrun cases remain after it."""
        first = next(i for i, k in enumerate(keys) if k not in chall_got)
        start = (first // block) * block if block < len(plan) else 0
        chunk = [c for c, k in zip(plan[start:start + block], keys[start:start + block],
                                   strict=True) if k not in chall_got]
        more = any(k not in chall_got for k in keys[start + block:])
        return chunk, more

    decision: Decision | None = None
    while True:
        if unrun_left():
            chunk, more = next_block()
            stop = run(chunk)
            if stop is not None:
                ch, cl = evaluations(stop)
                return DecisionOutcome(None, ch, cl, tuple(added), blocks, stop, events)
            if more and not (early_stop and call_settled(selector, *evaluations(), ctx)):
                continue
        ch, cl = evaluations()
        try:
            decision = call_decide(selector, ch, cl, ctx)
        except Undecidable as e:
            if cl.unrun():
                raise SelectorError(f"{selector.name}.settled() said the verdict was known with "
                                    f"{len(cl.unrun())} case(s) unrun, but decide() says: {e}"
                                    ) from e
            raise
        if not decision.request:
            break
        if legacy or extra is None or ctx is None:
            raise SelectorError(f"{selector.name} asked for {decision.request} more case(s), "
                                "but this loop has no extra cases to give")
        if decision.request > ctx.extra_cases_left:
            raise SelectorError(f"{selector.name} asked for {decision.request} more case(s); the "
                                f"spec allows {ctx.extra_cases_left} more")
        new = extra.get(ctx.extra_cases_used, decision.request)
        plan += new
        keys += [c.key for c in new]
        added += new
        ctx = dataclasses.replace(ctx, extra_cases_used=ctx.extra_cases_used + len(new))
        note({"event": "selection_extra_cases", "round": ctx.round, "n": len(new),
              "cases": [c.key for c in new], "reason": decision.reason})

    if decision.promote and unrun_left():
        # a promoted challenger's evaluation becomes the champion's: it must be complete
        while unrun_left():
            chunk, _ = next_block()
            stop = run(chunk)
            if stop is not None:
                ch, cl = evaluations(stop)
                return DecisionOutcome(None, ch, cl, tuple(added), blocks, stop, events)
        ch, cl = evaluations()
        again = call_decide(selector, ch, cl, ctx)
        if again.promote is not True or again.request:
            raise SelectorError(f"{selector.name}.settled() said 'promote' was settled, but on "
                                f"the complete evaluation decide() says: {again.reason}")
        decision = again
    stop_reason: StopReason = "settled" if unrun_left() else "complete"
    ch, cl = evaluations(stop_reason)
    if stop_reason == "settled":
        decision = decision.model_copy(update={
            "reason": f"{decision.reason} (settled early: {len(cl.unrun())} rollouts not run)"})
    return DecisionOutcome(decision, ch, cl, tuple(added), blocks, None, events)


def _check_infra(ev: Evaluation, who: str) -> None:
    _check_infra_rollouts(ev.rollouts, who)


def _check_infra_rollouts(rollouts: Sequence[Rollout], who: str) -> None:
    bad = [r for r in rollouts if r.exit_reason == ExitReason.infra_error]
    if bad:
        first = bad[0]
        raise InfraFailure(
            f"{len(bad)} {who} rollout(s) ended in an infrastructure error after their retries "
            f"(first: {first.case.key}: {first.error or first.exit_reason.value}); they are no "
            "evidence about the harness, so no decision is made. Fix the cause and run the same "
            "spec again: those rollouts run again and the campaign resumes", bad)


# --------------------------------------------------------------------------- journal records


def evaluation_record(ev: Evaluation) -> dict[str, Any]:
    """The counts of an evaluation for the ``evaluation_finished`` journal event: ``n`` (cases
    planned), ``n_run``, ``successes``, ``n_infra``, ``stop``, ``saved`` (planned cases not run)
    and ``ci95`` (Wilson, over the cases that ran)."""
    return {"n": ev.n_planned, "n_run": ev.n_run, "successes": ev.successes,
            "n_infra": ev.n_infra, "stop": ev.stop, "saved": len(ev.unrun()) - ev.n_infra,
            "ci95": wilson(ev.successes, ev.n_run).as_list()}


def infra_rollouts(rollouts: Iterable[Rollout]) -> list[Rollout]:
    """The rollouts that are no outcome (``infra_error``): a resumed loop runs them again."""
    return [r for r in rollouts if r.exit_reason == ExitReason.infra_error]

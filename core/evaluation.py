"""The evaluation engine: harness commits run on cases, for ``hevo run``, ``hevo eval`` and
``hevo try`` (and sweeps, which run campaigns).

An :class:`Evaluator` is the one place that turns (harness commit, cases) into rollouts: it
exports the commit's tree read-only, loads the records that already finished (a resumed run
reruns nothing), takes deterministic rollouts from the rollout cache, builds every
:class:`~hevo.core.RolloutJob` (its seed by :func:`~hevo.core.seeding.rollout_seed`, the one
seeding rule), submits them to the executor with the budget as ``should_drain``, and handles each
finished job: the record written by the driver, the cache entry, the journal's ``rollout`` line,
the reporter and the ``hevo_rollout_finished`` hook. A campaign also journals its evaluations
through it (``evaluation_started`` / ``evaluation_finished``); early stopping runs the
challenger's blocks through :meth:`Evaluator.run_cases` (see ``core/selection.py``).

What differs between the commands is configuration, not code: where records go, whether a
journal, a cache or a budget is kept, which agent runs, and what runs the jobs (an executor
plugin, or :class:`InProcess` for ``hevo try``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

from . import records
from .contracts import (
    PLUGIN_KINDS,
    Executor,
    Interface,
    Optimizer,
    Plugin,
    PluginConfig,
    RolloutJob,
    RolloutOutcome,
    Selector,
    Simulator,
    TaskAgent,
)
from .errors import BudgetExceeded, HarnessError, PluginError
from .harness import HarnessRepo, export_tree
from .journal import Journal
from .models import Case, CaseSet, Evaluation, ExitReason, Rollout, StopReason
from .plugins import Registry
from .rollout import RolloutWorld, run_rollout
from .seeding import rollout_seed
from .selection import InfraFailure, evaluation_record, infra_rollouts
from .spec import CampaignSpec, GateSection

#: the plugin sections a rollout runs with (the optimizer, selector and executor stay driver-side)
ROLLOUT_KINDS = ("simulator", "interface", "agent")


class Reporter(Protocol):
    def evaluation_started(self, label: str, total: int, done: int) -> None: ...
    def rollout_finished(self, label: str, rollout: Rollout) -> None: ...
    def evaluation_finished(self, label: str, evaluation: Evaluation) -> None: ...


class NullReporter:
    def evaluation_started(self, label: str, total: int, done: int) -> None:
        pass

    def rollout_finished(self, label: str, rollout: Rollout) -> None:
        pass

    def evaluation_finished(self, label: str, evaluation: Evaluation) -> None:
        pass


class JobRunner(Protocol):
    """What runs jobs: an :class:`~hevo.core.Executor` plugin, or :class:`InProcess`."""

    def run(self, jobs: Sequence[RolloutJob],
            on_done: Callable[[RolloutJob, RolloutOutcome], None],
            should_stop: Callable[[], bool] | None = None,
            should_drain: Callable[[], bool] | None = None) -> list[RolloutOutcome]: ...

    def close(self) -> None: ...


class InProcess:
    """Runs jobs one after another in this process, which becomes their scene worker (``hevo
    try``: the live view's subscribers are in this process). The world's plugins stay warm
    until its owner closes it."""

    def __init__(self, world: RolloutWorld) -> None:
        self.world = world

    def run(self, jobs: Sequence[RolloutJob],
            on_done: Callable[[RolloutJob, RolloutOutcome], None],
            should_stop: Callable[[], bool] | None = None,
            should_drain: Callable[[], bool] | None = None) -> list[RolloutOutcome]:
        from .live import set_context

        out = []
        for job in jobs:
            if (should_stop and should_stop()) or (should_drain and should_drain()):
                break
            set_context(case=job.case.key, label=job.label)
            try:
                outcome = run_rollout(job, self.world)
            finally:
                set_context()
            on_done(job, outcome)
            out.append(outcome)
        return out

    def close(self) -> None:
        """Nothing of its own: the world is its owner's to close."""


# --------------------------------------------------------------------------- plugins

P = TypeVar("P", bound=Plugin)


@dataclass(frozen=True)
class PluginChoice(Generic[P]):
    """One plugin section, validated once: the class, its typed ``config`` (what the driver
    builds from and reads) and the ``section`` as written (what jobs carry to workers: JSON,
    so a job crosses process and machine boundaries; a worker validates it once per process
    when it builds the plugin, see ``rollout.RolloutWorld``)."""

    plugin: type[P]
    config: PluginConfig
    section: dict[str, Any]

    @classmethod
    def of(cls, reg: Registry, kind: str, section: Mapping[str, Any],
           config: PluginConfig | None = None) -> PluginChoice[Any]:
        """Validate ``section`` (``{"type": name, **config}``) for a plugin of ``kind``
        (annotate the result with the kind's class: ``PluginChoice[Simulator]``); ``config``,
        when given and of the plugin's ``Config`` class, is that section already validated.

        Raises:
            PluginError: no such plugin of that kind.
            pydantic.ValidationError: the config does not fit the plugin's ``Config``.
        """
        sec = dict(section)
        found = reg.get(kind, str(sec.pop("type")))
        base = PLUGIN_KINDS[kind]
        if not issubclass(found, base):  # registration checked the class; this keeps mypy honest
            raise PluginError(f"{found.__qualname__} is not a {base.__name__}")
        if config is None or type(config) is not found.Config:
            config = found.Config(**sec)
        return PluginChoice[Any](plugin=found, config=config, section=dict(section))

    def build(self) -> P:
        return self.plugin(self.config)


@dataclass(frozen=True)
class SpecPlugins:
    """The six plugin sections of a spec as typed :class:`PluginChoice` objects, validated once
    per command (``Campaign``, ``hevo eval``, ``hevo try``) and built from the typed configs."""

    simulator: PluginChoice[Simulator]
    interface: PluginChoice[Interface]
    agent: PluginChoice[TaskAgent]
    optimizer: PluginChoice[Optimizer]
    selector: PluginChoice[Selector]
    executor: PluginChoice[Executor]

    @classmethod
    def of(cls, spec: CampaignSpec, reg: Registry) -> SpecPlugins:
        # the configs load_spec validated are used as they are: each is validated once
        return cls(**{k: PluginChoice.of(reg, k, spec.section(k), spec.plugin_config(k))
                      for k in PLUGIN_KINDS})


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class RolloutSettings:
    """What every job of an evaluation carries besides its case and harness: the plugin
    sections a rollout runs with (JSON-able: they cross process and machine boundaries), the
    rollout limits and the sandbox, and the spec's seed (for the seeding rule)."""

    campaign: str
    seed: int
    components: Mapping[str, dict[str, Any]]
    time_limit_s: float
    max_turns: int
    max_frames: int
    retries: int
    sandbox: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, spec: CampaignSpec) -> RolloutSettings:
        return cls(campaign=spec.name, seed=spec.seed,
                   components={k: spec.section(k) for k in ROLLOUT_KINDS},
                   time_limit_s=spec.rollout.time_limit_s, max_turns=spec.rollout.max_turns,
                   max_frames=spec.rollout.max_frames, retries=spec.rollout.retries,
                   sandbox=spec.sandbox.model_dump(mode="json"))

    def replace(self, **changes: Any) -> RolloutSettings:
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Request:
    """Cases to run under one harness commit, as one evaluation (``label``).

    ``case_set`` names the case set for the seeding rule (``train``, ``heldout``, ...; extra
    training cases are ``train``). ``agent`` replaces the settings' agent section (``hevo
    eval``'s columns). ``record_dir`` is where the records go (default
    ``<run_dir>/rollouts/<label>``)."""

    commit: str
    label: str
    cases: tuple[Case, ...]
    case_set: str
    agent: dict[str, Any] | None = None
    record_dir: Path | None = None


class Budget(Protocol):
    """When to stop starting rollouts: ``over()`` is the executor's ``should_drain``; once true,
    ``reason`` says why."""

    reason: str | None

    def over(self) -> bool: ...
    def spend(self, usd: float) -> None: ...


class JournalBudget:
    """A campaign's budget: what its journal says was spent (task agents' rollouts and the
    optimizer's proposals), plus the next rollout at the mean cost so far, against
    ``budget_usd``."""

    def __init__(self, journal: Journal, limit: float | None) -> None:
        self.journal = journal
        self.limit = limit
        self.reason: str | None = None

    def spent(self) -> float:
        return self.journal.state.spent_usd

    def over(self) -> bool:
        """True when the next rollout would take spending past the budget (estimated by the
        mean cost of the rollouts so far)."""
        b = self.limit
        if b is None:
            return False
        spent = self.spent()
        nxt = self.journal.state.mean_rollout_usd
        if spent + nxt > b:
            self.reason = (f"budget of ${b:.2f} would be exceeded (spent ${spent:.4f}, next "
                           f"rollout about ${nxt:.4f}); run again with a larger budget_usd "
                           "to resume")
        return self.reason is not None

    def spend(self, usd: float) -> None:
        pass  # the journal's rollout lines are the account


class SpendBudget:
    """``hevo eval``'s budget: what its rollouts cost, those of earlier runs of the same eval
    that it reuses included (:meth:`Evaluator.run` counts them), plus the next rollout at the
    mean cost so far, against ``budget_usd``: the campaign's rule (:class:`JournalBudget`), so
    that running again with the same budget resumes nothing it had no money for."""

    def __init__(self, limit: float | None) -> None:
        self.limit = limit
        self.spent = 0.0
        self.paid = 0  # rollouts counted (run, or reused from an earlier run; not cached)
        self.reason: str | None = None

    def over(self) -> bool:
        b = self.limit
        if b is None:
            return False
        nxt = self.spent / self.paid if self.paid else 0.0
        if self.spent >= b or self.spent + nxt > b:  # reached, or the next would exceed it
            self.reason = (f"budget of ${b:.2f} would be exceeded (spent ${self.spent:.4f} on "
                           f"this eval's rollouts, next rollout about ${nxt:.4f}); run again "
                           "with a larger budget_usd to resume")
        return self.reason is not None

    def spend(self, usd: float) -> None:
        self.spent += usd
        self.paid += 1


class RolloutCache:
    """Rollouts of a deterministic task agent, shared by every run that names the folder: the
    same harness tree, plugin settings, limits and case give the same rollout."""

    def __init__(self, folder: Path, settings: RolloutSettings) -> None:
        self.dir = folder
        self.settings = settings

    def key(self, tree: str, case: Case, components: Mapping[str, dict[str, Any]]) -> str:
        s = self.settings
        return records.cache_key(tree=tree, case=case, components=dict(components),
                                 time_limit_s=s.time_limit_s, max_turns=s.max_turns,
                                 max_frames=s.max_frames)

    def load(self, key: str, tree: str, case: Case) -> RolloutOutcome | None:
        return records.load_cached(self.dir, key, tree=tree, case=case)

    def store(self, key: str, run_dir: Path, r: Rollout) -> None:
        records.store_cached(self.dir, key, run_dir, r)


# --------------------------------------------------------------------------- the engine


class Evaluator:
    """Runs harness commits on cases: see the module's documentation.

    Args:
        repo: the harness repository holding the commits.
        settings: what every job carries (see :class:`RolloutSettings`).
        run_dir: where records go (``job.run_dir``; records must lie inside it).
        runner: what runs the jobs; or ``make_runner``, called the first time there is a job
            to run (``hevo eval`` starts no executor when everything is reused). A runner made
            here is closed by :meth:`close`.
        trees_root: where commits' trees are exported (default ``<run_dir>/trees``).
        gate: the tree limits of an export (the spec's ``gate``).
        journal: a campaign's journal: finished rollouts and evaluations are journaled.
        cache: the rollout cache, for a deterministic agent with the cache on.
        budget: when to stop starting rollouts.
        reporter: told of evaluations and rollouts.
        hooks: a registry whose ``hevo_rollout_finished`` / ``hevo_evaluation_finished``
            observer hooks are called (a campaign's).
        cost: USD of a finished rollout of a request (journal and budget).
        rerun_infra: a record that ended in ``infra_error`` is no outcome and runs again
            (a campaign); off, it is kept (``hevo eval`` shows it in the cell's exits).
        resume: load finished records (off: every case runs, as ``hevo try`` does).
    """

    def __init__(self, *, repo: HarnessRepo, settings: RolloutSettings, run_dir: Path,
                 runner: JobRunner | None = None,
                 make_runner: Callable[[], JobRunner] | None = None,
                 trees_root: Path | None = None, gate: GateSection | None = None,
                 journal: Journal | None = None, cache: RolloutCache | None = None,
                 budget: Budget | None = None, reporter: Reporter | None = None,
                 hooks: Registry | None = None,
                 cost: Callable[[Request, Rollout], float] | None = None,
                 rerun_infra: bool = True, resume: bool = True) -> None:
        self.repo = repo
        self.settings = settings
        self.run_dir = run_dir
        self._runner = runner
        self._make_runner = make_runner
        self._made = False
        self.trees_root = trees_root or run_dir / "trees"
        self.gate = gate or GateSection()
        self.journal = journal
        self.cache = cache
        self.budget = budget
        self.reporter: Reporter = reporter or NullReporter()
        self.hooks = hooks
        self.cost = cost or (lambda _req, _r: 0.0)
        self.rerun_infra = rerun_infra
        self.resume = resume
        #: seconds spent in the runner (a campaign's ``rollouts_s`` timing)
        self.runner_s = 0.0
        self._trees: dict[str, str] = {}
        self._evals: dict[str, Evaluation] = {}

    # ---- harness trees
    def tree(self, sha: str) -> str:
        """Agent noise is seeded by the harness's content, not its commit id, so the same
        harness on the same case draws the same noise in any campaign."""
        tree = self._trees.get(sha)
        if tree is None:
            tree = self._trees[sha] = self.repo.tree(sha)
        return tree

    def export(self, sha: str) -> Path:
        """The commit's tree, exported read-only under ``<trees_root>/<tree>``: what rollouts
        run, by tree hash, never a worktree the optimizer could still change (an existing
        export is checked and reused)."""
        exported = export_tree(self.repo, sha, self.trees_root, self.gate)
        self._trees[sha] = exported.tree
        return exported.path

    # ---- jobs
    def record(self, req: Request, case: Case) -> Path:
        if req.record_dir is not None:
            return req.record_dir / f"{case.slug}.json"
        return records.record_path(self.run_dir, req.label, case)

    def components(self, req: Request) -> dict[str, dict[str, Any]]:
        comps = dict(self.settings.components)
        if req.agent is not None:
            comps["agent"] = req.agent
        return comps

    def job(self, req: Request, case: Case, tree_dir: Path) -> RolloutJob:
        """The one place a :class:`~hevo.core.RolloutJob` is made."""
        s = self.settings
        tree = self.tree(req.commit)
        return RolloutJob(
            case=case, harness_commit=req.commit, harness_dir=str(tree_dir),
            run_dir=str(self.run_dir), record_path=str(self.record(req, case)),
            components=self.components(req), time_limit_s=s.time_limit_s,
            max_turns=s.max_turns, seed=rollout_seed(s.seed, req.case_set, tree, case),
            label=req.label, max_frames=s.max_frames, retries=s.retries, tree=tree,
            campaign=s.campaign, sandbox=dict(s.sandbox))

    # ---- running
    def finished(self, req: Request) -> dict[str, Rollout]:
        """The records of ``req`` that already finished (by case key), checked against the
        request (campaign, label, case, tree, commit)."""
        if not self.resume:
            return {}
        tree = self.tree(req.commit)
        done: dict[str, Rollout] = {}
        for c in req.cases:
            r = records.load_record(self.record(req, c), campaign=self.settings.campaign,
                                    label=req.label, case=c, tree=tree, commit=req.commit)
            if r is not None and not (self.rerun_infra
                                      and r.exit_reason == ExitReason.infra_error):
                done[c.key] = r
        return done

    def run(self, requests: Sequence[Request], *,
            on_plan: Callable[[int, int], None] | None = None,
            should_stop: Callable[[], bool] | None = None
            ) -> tuple[dict[str, dict[str, Rollout]], StopReason | None]:
        """Run the cases of ``requests`` that have no finished record, all in one submission
        to the runner. Returns each request's rollouts (by label, then case key) and
        ``"budget"`` when the budget stopped it. ``on_plan(to_run, reused)`` is told what is
        left to run before anything runs."""
        done: dict[str, dict[str, Rollout]] = {}
        todo: list[tuple[Request, list[Case]]] = []
        for req in requests:
            got = done[req.label] = self.finished(req)
            for k, r in got.items():  # records written just before a crash
                if self.journal is not None and not self.journal.state.has_rollout(req.label, k):
                    self._log(req, r)
                if self.budget is not None and not r.cached:
                    # what an earlier run spent counts (a campaign's budget reads its journal
                    # and ignores this; ``hevo eval``'s has no other account)
                    self.budget.spend(self.cost(req, r))
            left = [c for c in req.cases if c.key not in got]
            if left:
                todo.append((req, left))
        jobs: list[RolloutJob] = []
        of_job: dict[str, Request] = {}
        exported: dict[str, Path] = {}  # each run checks its exports (an existing one is reused)
        for req, left in todo:
            if req.commit not in exported:
                exported[req.commit] = self.export(req.commit)
            tree_dir = exported[req.commit]
            for c in self._from_cache(req, tree_dir, left, done[req.label]):
                job = self.job(req, c, tree_dir)
                of_job[job.record_path] = req
                jobs.append(job)
        if on_plan is not None:
            on_plan(len(jobs), sum(len(v) for v in done.values()))
        if not jobs:
            return done, None
        if self.budget is not None and self.budget.over():
            return done, "budget"

        def on_done(job: RolloutJob, outcome: RolloutOutcome) -> None:
            req = of_job[job.record_path]  # the job says which request; nothing is guessed
            r = records.store_outcome(self.run_dir, job, outcome)
            done[req.label][r.case.key] = r
            if self.budget is not None:
                self.budget.spend(self.cost(req, r))
            self._log(req, r)
            self._store_cache(req, r)
            self._announce(req, r)

        runner = self._runner_now()
        t0 = time.monotonic()
        runner.run(jobs, on_done, should_stop=should_stop,
                   should_drain=self.budget.over if self.budget is not None else None)
        self.runner_s += time.monotonic() - t0
        if self.budget is not None and self.budget.reason:
            return done, "budget"
        return done, None

    def run_cases(self, sha: str, label: str, cases: Sequence[Case], case_set: str
                  ) -> tuple[dict[str, Rollout], StopReason | None]:
        """The rollouts of ``cases`` under ``sha`` as evaluation ``label`` (one request)."""
        got, stop = self.run([Request(commit=sha, label=label, cases=tuple(cases),
                                      case_set=case_set)])
        return got[label], stop

    def _runner_now(self) -> JobRunner:
        if self._runner is None:
            if self._make_runner is None:
                raise HarnessError("the evaluator has no runner for its jobs")
            self._runner = self._make_runner()
            self._made = True
        return self._runner

    def close(self) -> None:
        """Close the runner this evaluator made (a runner it was given is its owner's)."""
        if self._made and self._runner is not None:
            self._runner.close()
            self._runner, self._made = None, False

    # ---- the cache
    def _cache_key(self, req: Request, case: Case) -> str | None:
        if self.cache is None:
            return None
        return self.cache.key(self.tree(req.commit), case, self.components(req))

    def _from_cache(self, req: Request, tree_dir: Path, todo: list[Case],
                    done: dict[str, Rollout]) -> list[Case]:
        if self.cache is None:
            return todo
        left = []
        for c in todo:
            key = self._cache_key(req, c)
            hit = self.cache.load(key, self.tree(req.commit), c) if key else None
            if hit is None:
                left.append(c)
                continue
            # the entry is this tree's rollout of this case (load_cached checked); it is
            # recorded under this run's commit of the same tree
            hit = dataclasses.replace(hit, rollout=hit.rollout.model_copy(
                update={"harness_commit": req.commit}))
            r = records.store_outcome(self.run_dir, self.job(req, c, tree_dir), hit,
                                      cache_key=key)
            done[c.key] = r
            self._log(req, r)
            self._announce(req, r)
        return left

    def _announce(self, req: Request, r: Rollout) -> None:
        """A rollout's record was written (run, or taken from the cache): the reporter and the
        ``hevo_rollout_finished`` observers hear of it."""
        self.reporter.rollout_finished(req.label, r)
        if self.hooks is not None:
            self.hooks.notify("hevo_rollout_finished", run_dir=str(self.run_dir),
                              label=req.label, rollout=r)

    def _store_cache(self, req: Request, r: Rollout) -> None:
        key = self._cache_key(req, r.case)
        if key is not None and self.cache is not None:
            self.cache.store(key, self.run_dir, r)

    def _log(self, req: Request, r: Rollout) -> None:
        if self.journal is None:
            return
        self.journal.append("rollout", label=req.label, case=r.case.key, success=r.success,
                            exit_reason=r.exit_reason.value, attempts=r.attempts,
                            cached=r.cached, cache_key=r.cache_key,
                            wall_s=r.wall_s, cost_usd=round(self.cost(req, r), 6),
                            tokens=r.usage.total_tokens)

    # ---- whole evaluations (journaled)
    def started(self, label: str, sha: str, cases: CaseSet) -> None:
        """Evaluation ``label`` begins (journaled once, however often it resumes)."""
        if self.journal is not None and self.journal.state.evaluation(label).started is None:
            self.journal.append("evaluation_started", label=label, commit=sha,
                                case_set=cases.name, n=len(cases))
        self.reporter.evaluation_started(label, len(cases), 0)

    def completed(self, label: str, ev: Evaluation) -> Evaluation:
        """Evaluation ``label`` is final: journaled once, kept, reported."""
        if self.journal is not None and self.journal.state.evaluation(label).finished is None:
            self.journal.append("evaluation_finished", label=label, commit=ev.harness_commit,
                                case_set=ev.case_set, **evaluation_record(ev),
                                usage=ev.usage.model_dump())
        self._evals[label] = ev
        self.reporter.evaluation_finished(label, ev)
        if self.hooks is not None:
            self.hooks.notify("hevo_evaluation_finished", run_dir=str(self.run_dir),
                              label=label, evaluation=ev)
        return ev

    def evaluate(self, sha: str, cases: CaseSet, label: str) -> Evaluation:
        """Run every case of ``cases`` under harness ``sha`` (the champion's evaluation, the
        held-out ones); finished rollouts are loaded, never re-run.

        Raises:
            BudgetExceeded: the budget stopped it (the run resumes with a larger one).
            InfraFailure: rollouts ended in an infrastructure error after their retries:
                they are no evidence about the harness.
        """
        if label in self._evals:
            return self._evals[label]
        self.started(label, sha, cases)
        done, stop = self.run_cases(sha, label, cases.cases, cases.name)
        if stop == "budget":
            raise BudgetExceeded(self.stop_reason or "budget reached")
        ev = Evaluation(harness_commit=sha, case_set=cases.name, planned=tuple(cases.cases),
                        rollouts=tuple(done[c.key] for c in cases.cases if c.key in done))
        missing = len(cases) - len(done)
        if missing:
            raise HarnessError(f"evaluation {label} is missing {missing} rollout(s) that the "
                               "executor did not return; run again to retry them")
        bad = infra_rollouts(ev.rollouts)
        if bad:
            raise InfraFailure(
                f"{len(bad)} rollout(s) of {label} ended in an infrastructure error after their "
                f"retries (first: {bad[0].case.key}: {(bad[0].error or '').splitlines()[0:1]}); "
                "they are no evidence about the harness. Fix the cause and run the same spec "
                "again: those rollouts run again and the campaign resumes", bad)
        return self.completed(label, ev)

    @property
    def stop_reason(self) -> str | None:
        return self.budget.reason if self.budget is not None else None

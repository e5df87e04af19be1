"""The evolution loop (Algorithm 1 of the paper), persistent and resumable.

Everything the loop decides is journaled before it acts on it, and every finished rollout has
its own record, so running the same spec again continues exactly where the last run stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import json
import shutil
import time
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from . import records
from .contracts import (
    Executor,
    Optimizer,
    ProposalRequest,
    RolloutJob,
    RolloutOutcome,
    Selector,
    TaskAgent,
)
from .errors import BudgetExceeded, HarnessError, ResumeError
from .evidence import build_evidence
from .gate import check as gate_check
from .harness import HarnessRepo, Workspace, init_harness, remove_tree
from .journal import Journal, atomic_write
from .models import (
    Case,
    CaseSet,
    Decision,
    Evaluation,
    ExitReason,
    GateResult,
    RejectedEntry,
    Rollout,
    Round,
    StopReason,
    Usage,
)
from .plugins import Registry, registry
from .redact import Redactor
from .seeding import rollout_seed, stable_seed
from .selection import (
    BlockRequest,
    BlockResult,
    ExtraCases,
    InfraFailure,
    evaluation_record,
    infra_rollouts,
    run_decision,
    selector_context,
)
from .spec import CampaignSpec, dump_resolved

#: spec fields that may change between runs of one campaign
#: (the executor only says where rollouts run: a campaign started locally may resume on Ray)
MUTABLE_FIELDS = ("nodes", "budget_usd", "prices", "heldout_baseline", "executor")


class Reporter(Protocol):
    def evaluation_started(self, label: str, total: int, done: int) -> None: ...
    def rollout_finished(self, label: str, rollout: Rollout) -> None: ...
    def evaluation_finished(self, label: str, evaluation: Evaluation) -> None: ...
    def round_finished(self, rnd: Round) -> None: ...
    def message(self, text: str) -> None: ...


class NullReporter:
    def evaluation_started(self, label: str, total: int, done: int) -> None:
        pass

    def rollout_finished(self, label: str, rollout: Rollout) -> None:
        pass

    def evaluation_finished(self, label: str, evaluation: Evaluation) -> None:
        pass

    def round_finished(self, rnd: Round) -> None:
        pass

    def message(self, text: str) -> None:
        pass


@dataclass
class CampaignResult:
    champion: str
    baseline: str
    rounds: list[Round]
    heldout: list[dict[str, Any]] = field(default_factory=list)
    stopped: str | None = None


class Campaign:
    """Runs one campaign spec in its results directory.

    Created by ``hevo run``; ``run()`` is idempotent: on an existing run directory it verifies the
    spec is unchanged and resumes.
    """

    def __init__(self, spec: CampaignSpec, reporter: Reporter | None = None,
                 reg: Registry | None = None, nodes: int | None = None) -> None:
        self.spec = spec
        self.reporter = reporter or NullReporter()
        self.reg = reg or registry()
        self.nodes = nodes if nodes is not None else spec.nodes
        self.dir = spec.results_dir
        self.train: CaseSet = spec.train_set()
        self.heldout: CaseSet | None = spec.heldout_set()
        self._evals: dict[str, Evaluation] = {}
        self._stop_reason: str | None = None
        self._timing: defaultdict[str, float] = defaultdict(float)
        self._trees: dict[str, str] = {}
        self._extras: ExtraCases | None = None

    # ------------------------------------------------------------------ setup
    def _prepare(self) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        # key formats (an agent's api_key written into the spec) never reach the run directory;
        # both sides of the resume comparison are redacted alike. The environment's values are
        # not matched here: the spec is the author's text, not output
        red = Redactor(env={})
        resolved = red.json(dump_resolved(self.spec))
        spec_file = self.dir / "spec.json"
        if spec_file.exists():
            old = red.json(json.loads(spec_file.read_text()))
            diffs = _diff(old, resolved, skip=MUTABLE_FIELDS)
            if diffs:
                raise ResumeError(
                    f"{self.dir} holds a run of a different spec; changing the spec of an existing "
                    "run is refused, since its rollouts and decisions would no longer match:\n"
                    + "\n".join(f"  - {d}" for d in diffs[:20])
                    + "\nfix: restore the spec, or set a new results_dir (and name) for a new "
                    "campaign")
        else:
            atomic_write(spec_file, json.dumps(resolved, indent=2))
        h = self.spec.harness
        if not h.repo.exists() or (h.repo.is_dir() and not any(h.repo.iterdir())):
            assert h.init_from is not None  # the spec validator guarantees it
            init_harness(h.repo, h.init_from)
        self.repo = HarnessRepo(h.repo, self.spec.name)
        self.journal = Journal(self.dir / "journal.jsonl")

    @contextlib.contextmanager
    def _lock(self) -> Iterator[None]:
        self.dir.mkdir(parents=True, exist_ok=True)
        with open(self.dir / ".lock", "w") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise ResumeError(f"{self.dir} is in use by another hevo process; wait for it or "
                                  "stop it") from None
            yield

    # ------------------------------------------------------------------ plugins
    def _components(self) -> dict[str, dict[str, Any]]:
        return {k: self.spec.section(k) for k in ("simulator", "interface", "agent")}

    def _build(self) -> None:
        # every plugin's own modules, the worker-side kinds included, before anything runs
        self.reg.check_spec_requirements(self.spec.plugin_sections())
        self.optimizer: Optimizer = self.reg.build("optimizer", self.spec.section("optimizer"))
        self.selector: Selector = self.reg.build("selector", self.spec.section("selector"))
        self.executor: Executor = self.reg.build("executor", self.spec.section("executor"))
        # the driver's own instance, for its preflight and `deterministic`: it never runs
        self.agent_probe: TaskAgent = self.reg.build("agent", self.spec.section("agent"))
        from .sandbox import check_available

        # untrusted code never runs unsandboxed unless the spec says `sandbox: {mode: off}`
        check_available(self.spec.sandbox.mode)
        for plugin in (self.agent_probe, self.optimizer, self.selector, self.executor):
            plugin.preflight()

    # ------------------------------------------------------------------ evaluation
    def _export(self, sha: str) -> Path:
        """The commit's tree, exported read-only under ``trees/<tree>``: what rollouts run, by
        tree hash, never a worktree the optimizer could still change."""
        from .harness import export_tree

        exported = export_tree(self.repo, sha, self.dir / "trees", self.spec.gate)
        self._trees[sha] = exported.tree
        return exported.path

    def _record(self, label: str, c: Case) -> Path:
        return records.record_path(self.dir, label, c)

    def _run_cases(self, sha: str, label: str, cases: Sequence[Case]
                   ) -> tuple[dict[str, Rollout], StopReason | None]:
        """The rollouts of ``cases`` under ``sha``: records of this campaign are loaded, cache
        hits stored, the rest run through the executor. A record that ended in
        ``infra_error`` is no outcome: it runs again. Returns what finished and, when the
        budget stopped it, ``"budget"``."""
        tree = self._tree(sha)
        done: dict[str, Rollout] = {}
        for c in cases:
            r = records.load_record(self._record(label, c), campaign=self.spec.name, label=label,
                                    case=c, tree=tree, commit=sha)
            if r is not None and r.exit_reason != ExitReason.infra_error:
                done[c.key] = r
        logged = {(e["label"], e["case"]) for e in self.journal.events("rollout")}
        for k, r in done.items():  # records written just before a crash
            if (label, k) not in logged:
                self._log_rollout(label, r)
        todo = [c for c in cases if c.key not in done]
        if not todo:
            return done, None
        tree_dir = self._export(sha)
        todo = self._from_cache(sha, tree_dir, label, todo, done)
        if not todo:
            return done, None
        if self._over_budget():
            return done, "budget"
        jobs = [self._job(c, sha, tree_dir, label) for c in todo]

        def on_done(job: RolloutJob, outcome: RolloutOutcome) -> None:
            r = records.store_outcome(self.dir, job, outcome)
            done[r.case.key] = r
            self._log_rollout(label, r)
            self._store_cache(r)
            self.reporter.rollout_finished(label, r)
            self.reg.notify("hevo_rollout_finished", run_dir=str(self.dir), label=label,
                            rollout=r)

        t_exec = time.monotonic()
        self.executor.run(jobs, on_done, should_drain=self._over_budget)
        self._timing["rollouts_s"] += time.monotonic() - t_exec
        if self._stop_reason:
            return done, "budget"
        return done, None

    def evaluate(self, sha: str, cases: CaseSet, label: str) -> Evaluation:
        """Run every case of ``cases`` under harness ``sha`` (the champion's evaluation, the
        held-out ones); finished rollouts are loaded, never re-run. Rollouts that ended in an
        infrastructure error after their retries stop the campaign (:class:`InfraFailure`):
        they are no evidence about the harness."""
        if label in self._evals:
            return self._evals[label]
        finished = self.journal_last("evaluation_finished", label=label)
        if not self.journal_has("evaluation_started", label=label):
            self.journal.append("evaluation_started", label=label, commit=sha,
                                case_set=cases.name, n=len(cases))
        self.reporter.evaluation_started(label, len(cases), 0)
        done, stop = self._run_cases(sha, label, cases.cases)
        if stop == "budget":
            raise BudgetExceeded(self._stop_reason or "budget reached")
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
        if finished is None:
            self.journal.append("evaluation_finished", label=label, commit=sha,
                                case_set=cases.name, **evaluation_record(ev),
                                usage=ev.usage.model_dump())
        self._evals[label] = ev
        self.reporter.evaluation_finished(label, ev)
        self.reg.notify("hevo_evaluation_finished", run_dir=str(self.dir), label=label,
                        evaluation=ev)
        return ev

    # ------------------------------------------------------------------ rollout cache
    def _cache_dir(self) -> Path:
        return self.spec.cache.dir or (self.dir / "cache")

    def _cache_key(self, sha: str, case: Case) -> str | None:
        if not self.spec.cache.enabled or not self.agent_probe.deterministic:
            return None
        return records.cache_key(tree=self._tree(sha), case=case,
                                 components=self._components(),
                                 time_limit_s=self.spec.rollout.time_limit_s,
                                 max_turns=self.spec.rollout.max_turns,
                                 max_frames=self.spec.rollout.max_frames)

    def _from_cache(self, sha: str, tree_dir: Path, label: str, todo: list[Case],
                    done: dict[str, Rollout]) -> list[Case]:
        left = []
        for c in todo:
            key = self._cache_key(sha, c)
            hit = (records.load_cached(self._cache_dir(), key, tree=self._tree(sha), case=c)
                   if key else None)
            if hit is None:
                left.append(c)
                continue
            # the entry is this tree's rollout of this case (load_cached checked); it is
            # recorded under this campaign's commit of the same tree
            hit = dataclasses.replace(hit, rollout=hit.rollout.model_copy(
                update={"harness_commit": sha}))
            r = records.store_outcome(self.dir, self._job(c, sha, tree_dir, label), hit,
                                      cache_key=key)
            done[c.key] = r
            self._log_rollout(label, r)
            self.reporter.rollout_finished(label, r)
        return left

    def _store_cache(self, r: Rollout) -> None:
        key = self._cache_key(r.harness_commit, r.case)
        if key is not None:
            records.store_cached(self._cache_dir(), key, self.dir, r)

    def _log_rollout(self, label: str, r: Rollout) -> None:
        self.journal.append("rollout", label=label, case=r.case.key, success=r.success,
                            exit_reason=r.exit_reason.value, attempts=r.attempts,
                            cached=r.cached, cache_key=r.cache_key,
                            wall_s=r.wall_s, cost_usd=round(self.spec.cost(r.usage, "agent"), 6),
                            tokens=r.usage.total_tokens)

    def _job(self, c: Case, sha: str, tree_dir: Path, label: str) -> RolloutJob:
        return RolloutJob(
            case=c, harness_commit=sha, harness_dir=str(tree_dir), run_dir=str(self.dir),
            record_path=str(self._record(label, c)), components=self._components(),
            time_limit_s=self.spec.rollout.time_limit_s, max_turns=self.spec.rollout.max_turns,
            seed=rollout_seed(self.spec.seed, label.split("-")[0], self._tree(sha), c),
            label=label,
            max_frames=self.spec.rollout.max_frames, retries=self.spec.rollout.retries,
            tree=self._tree(sha), campaign=self.spec.name,
            sandbox=self.spec.sandbox.model_dump(mode="json"),
        )

    def _tree(self, sha: str) -> str:
        """Agent noise is seeded by the harness's content, not its commit id, so the same
        harness on the same case draws the same noise in any campaign."""
        tree = self._trees.get(sha)
        if tree is None:
            tree = self._trees[sha] = self.repo.tree(sha)
        return tree

    def journal_last(self, event: str, **match: Any) -> dict[str, Any] | None:
        return next((r for r in reversed(self.journal.events(event))
                     if all(r.get(k) == v for k, v in match.items())), None)

    def journal_has(self, event: str, **match: Any) -> bool:
        return any(all(r.get(k) == v for k, v in match.items()) for r in self.journal.events(event))

    # ------------------------------------------------------------------ budget
    def spent_usd(self) -> float:
        total = sum(float(r.get("cost_usd", 0.0)) for r in self.journal.events("rollout"))
        total += sum(float(r.get("cost_usd", 0.0)) for r in self.journal.events("proposal"))
        return total

    def _over_budget(self) -> bool:
        """True when the next rollout would take spending past the budget (estimated by the
        mean cost of the rollouts so far)."""
        b = self.spec.budget_usd
        if b is None:
            return False
        costs = [float(r.get("cost_usd", 0.0)) for r in self.journal.events("rollout")]
        spent = self.spent_usd()
        nxt = sum(costs) / len(costs) if costs else 0.0
        if spent + nxt > b:
            self._stop_reason = (f"budget of ${b:.2f} would be exceeded (spent ${spent:.4f}, next "
                                 f"rollout about ${nxt:.4f}); run again with a larger budget_usd "
                                 "to resume")
        return self._stop_reason is not None

    def _check_budget(self) -> None:
        if self._over_budget():
            raise BudgetExceeded(self._stop_reason or "budget reached")

    # ------------------------------------------------------------------ the loop
    def run(self) -> CampaignResult:
        with self._lock():
            self._prepare()
            self._build()
            try:
                return self._run()
            except BudgetExceeded as e:
                self.journal.append("stopped", reason=str(e))
                self.reporter.message(str(e))
                return CampaignResult(champion=self._champion, baseline=self._baseline,
                                      rounds=self._rounds, stopped=str(e))
            except InfraFailure as e:
                # no decision on rollouts that never produced evidence: stop, resumable
                self.journal.append("stopped", reason=str(e), infra=True)
                raise
            finally:
                self.executor.close()
                self.journal.close()

    def _run(self) -> CampaignResult:
        spec = self.spec
        started = self.journal.last("campaign_started")
        if started is None:
            base = self.repo.resolve(spec.harness.ref)
            self.journal.append("campaign_started", baseline=base, harness=str(spec.harness.repo),
                                ref=spec.harness.ref, rounds=spec.rounds, b=len(self.train))
            self.repo.set_ref(self.repo.ref("baseline"), base)
            self.repo.set_ref(self.repo.ref("champion"), base)
            self.repo.set_ref(self.repo.branch, base)
        else:
            base = started["baseline"]
            self.reporter.message(f"resuming {self.dir} at journal record {len(self.journal.records)}")
        self._baseline = base
        self._rounds = [Round.model_validate(r["round"]) for r in self.journal.events("round")]
        champion = base
        for rnd in self._rounds:
            if rnd.decision and rnd.decision.promote and rnd.challenger:
                champion = rnd.challenger
        self._champion = champion
        champ_eval = self.evaluate(champion, self.train, self._label(champion, "train"))

        for t in range(len(self._rounds) + 1, spec.rounds + 1):
            rnd, champ_eval = self._round(t, champion, champ_eval)
            self._rounds.append(rnd)
            if rnd.decision and rnd.decision.promote and rnd.challenger:
                champion = rnd.challenger
                self._champion = champion
                self.repo.set_ref(self.repo.ref("champion"), champion)
                self.repo.set_ref(self.repo.branch, champion)
            self.reporter.round_finished(rnd)
            self.reg.notify("hevo_round_finished", run_dir=str(self.dir), round=rnd)

        heldout = self._heldout(champion)
        if not self.journal.last("campaign_finished"):
            self.journal.append("campaign_finished", champion=champion, baseline=base,
                                rounds=len(self._rounds))
        self.reg.notify("hevo_campaign_finished", run_dir=str(self.dir), champion=champion)
        self._cleanup_worktrees()
        return CampaignResult(champion=champion, baseline=base, rounds=self._rounds,
                              heldout=heldout)

    def _label(self, sha: str, which: str) -> str:
        return f"{which}-{sha[:12]}"

    def _rejected_log(self) -> tuple[RejectedEntry, ...]:
        out: list[RejectedEntry] = []
        for g in self.journal.events("gate"):
            if not g["passed"]:
                out.append(RejectedEntry(round=g["round"], commit=g.get("commit"),
                                         summary=g.get("summary", ""),
                                         reason="gate: " + "; ".join(g["reasons"])[:500]))
        for rnd in self._rounds:
            if rnd.decision and not rnd.decision.promote:
                out.append(RejectedEntry(round=rnd.index, commit=rnd.challenger,
                                         summary=rnd.summary, reason=rnd.decision.reason,
                                         successes=rnd.challenger_successes,
                                         champion_successes=rnd.champion_successes))
        return tuple(sorted(out, key=lambda e: e.round))

    def _round(self, t: int, champion: str, champ_eval: Evaluation) -> tuple[Round, Evaluation]:
        spec = self.spec
        self._timing.clear()
        t_round = time.monotonic()
        rdir = self.dir / "rounds" / f"r{t:03d}"
        evidence_dir = rdir / "evidence"
        if not (evidence_dir / "manifest.json").exists():
            t_ev = time.monotonic()
            build_evidence(champ_eval, self.dir, evidence_dir)
            self._timing["evidence_s"] += time.monotonic() - t_ev

        # ---- propose + gate (resumable per attempt)
        gates = [g for g in self.journal.events("gate") if g["round"] == t]
        passed = next((g for g in gates if g["passed"]), None)
        usage = Usage()
        for p in self.journal.events("proposal"):
            if p["round"] == t:
                usage = usage + Usage.model_validate(p.get("usage", {}))
        challenger: str | None = passed["commit"] if passed else None
        summary = passed.get("summary", "") if passed else ""
        gate: GateResult | None = GateResult.model_validate(passed["result"]) if passed else None
        attempts = len(gates)
        if passed is None:
            start = champion
            repair: tuple[str, ...] = ()
            if gates:  # resume a repair: the failed commit is kept under refs/hevo/.../attempts
                last = gates[-1]
                start = last.get("commit") or champion
                repair = tuple(last["reasons"])
            # a clone of the optimizer's own: nothing it writes reaches the real repository
            ws = Workspace.create(self.repo, champion, self.dir / "workspaces" / f"r{t:03d}",
                                  start=start)
            max_attempts = 1 + spec.gate.repair_tries
            try:
                while attempts < max_attempts:
                    attempts += 1
                    request = ProposalRequest(
                        round=t, attempt=attempts, worktree=ws.path, champion=champion,
                        evidence_dir=evidence_dir, rejected=self._rejected_log(),
                        protected_paths=tuple(spec.protected_paths),
                        seed=stable_seed(spec.seed, "optimizer", t, attempts), repair=repair,
                        transcript_dir=rdir / "optimizer",
                    )
                    self.reporter.message(f"round {t}: optimizer {spec.optimizer.type} "
                                          f"proposing (attempt {attempts}/{max_attempts})")
                    t_prop = time.monotonic()
                    try:
                        proposal = self.optimizer.propose(request)
                        p_usage, p_msg, p_err = proposal.usage, proposal.message, None
                    except Exception as e:  # an optimizer crash is a failed attempt
                        p_usage, p_msg, p_err = Usage(), "", f"{type(e).__name__}: {e}"
                    self._timing["propose_s"] += time.monotonic() - t_prop
                    usage = usage + p_usage
                    try:
                        head = ws.head()
                    except HarnessError as e:
                        head, p_err = champion, p_err or f"the workspace is unusable: {e}"
                    if head != champion:  # a ref at once: imported objects are never pruned
                        self.repo.set_ref(self.repo.ref("attempts", f"r{t:03d}-a{attempts}"),
                                          head)
                    self.journal.append("proposal", round=t, attempt=attempts,
                                        commit=head if head != champion else None,
                                        message=p_msg[:4000], usage=p_usage.model_dump(),
                                        error=p_err,
                                        cost_usd=round(spec.cost(p_usage, "optimizer"), 6))
                    if p_err:
                        result = GateResult(passed=False, failures=("no_commit",),
                                            reasons=(f"the optimizer failed: {p_err}",))
                    else:
                        result = self._gate(champion, head, ws)
                        self._timing["gate_s"] += result.wall_s
                    commit = head if head != champion else None
                    subj = self.repo.subject(commit) if commit else ""
                    self.journal.append("gate", round=t, attempt=attempts, commit=commit,
                                        passed=result.passed, failures=list(result.failures),
                                        reasons=list(result.reasons), summary=subj,
                                        result=result.model_dump(mode="json"))
                    gate = result
                    if result.passed:
                        challenger, summary = commit, subj
                        break
                    self.reporter.message(f"round {t}: gate rejected attempt {attempts}: "
                                          + "; ".join(result.reasons)[:300])
                    repair = result.reasons
            finally:
                ws.close()

        assert gate is not None
        if challenger is None:
            # the journal, not `gates` (read before this run's attempts), knows the last one
            tried = [g for g in self.journal.events("gate") if g["round"] == t]
            last_commit = tried[-1].get("commit") if tried else None
            rnd = Round(index=t, champion=champion, challenger=None, gate=gate, attempts=attempts,
                        champion_successes=champ_eval.successes, challenger_successes=None,
                        decision=Decision(promote=False, reason="no challenger passed the gate "
                                          f"in {attempts} attempt(s)"),
                        summary=summary, usage=usage)
            if last_commit:
                self.repo.set_ref(self.repo.ref("rejected", f"r{t:03d}"), last_commit)
            self.journal.append("round", round=rnd.model_dump(mode="json"),
                                timings=self._timings(t_round))
            return rnd, champ_eval

        self.repo.set_ref(self.repo.ref("challenger", f"r{t:03d}"), challenger)
        ch_label = self._label(challenger, "train")
        if not self.journal_has("evaluation_started", label=ch_label):
            self.journal.append("evaluation_started", label=ch_label, commit=challenger,
                                case_set=self.train.name, n=len(self.train))
        self.reporter.evaluation_started(ch_label, len(self.train), 0)
        champ_label = self._label(champion, "train")

        def run_block(requests: Sequence[BlockRequest]) -> BlockResult:
            got: dict[str, list[Rollout]] = {}
            stop: StopReason | None = None
            for req in requests:
                rs, st = self._run_cases(req.commit, req.label, req.cases)
                got[req.label] = list(rs.values())
                stop = stop or st
            return BlockResult(rollouts=got, stop=stop)

        def on_event(event: dict[str, Any]) -> None:
            rec = dict(event)
            self.journal.append(str(rec.pop("event")), **rec)

        ctx = selector_context(spec, t, self._rounds, len(self.train))
        outcome = run_decision(
            self.selector, champ_eval, self.train.cases, challenger, run_block,
            champion_label=champ_label, challenger_label=ch_label, context=ctx,
            early_stop=spec.early_stop, default_block=self._block_size(), on_event=on_event,
            extra=self._extra_cases() if spec.extra_cases else None)
        if outcome.decision is None:
            if outcome.stop == "budget":
                raise BudgetExceeded(self._stop_reason or "budget reached")
            raise HarnessError(f"round {t}: the challenger's evaluation stopped "
                               f"({outcome.stop}); run again to resume it")
        ch_eval = outcome.challenger
        decision = outcome.decision
        if not self.journal_has("evaluation_finished", label=ch_label):
            self.journal.append("evaluation_finished", label=ch_label, commit=challenger,
                                case_set=self.train.name, **evaluation_record(ch_eval),
                                usage=ch_eval.usage.model_dump())
        self._evals[ch_label] = ch_eval
        self.reporter.evaluation_finished(ch_label, ch_eval)
        self.reg.notify("hevo_evaluation_finished", run_dir=str(self.dir), label=ch_label,
                        evaluation=ch_eval)
        saved = outcome.saved
        if not decision.promote:
            self.repo.set_ref(self.repo.ref("rejected", f"r{t:03d}"), challenger)
        rnd = Round(index=t, champion=champion, challenger=challenger, gate=gate,
                    attempts=attempts, champion_successes=champ_eval.successes,
                    challenger_successes=ch_eval.successes, decision=decision, summary=summary,
                    usage=usage, saved_rollouts=saved,
                    champion_result=outcome.champion.summary(champ_label),
                    challenger_result=ch_eval.summary(ch_label),
                    extra_cases=len(outcome.extra_cases))
        self.journal.append("round", round=rnd.model_dump(mode="json"),
                            timings=self._timings(t_round))
        return rnd, (ch_eval if decision.promote else champ_eval)

    def _extra_cases(self) -> ExtraCases:
        """The campaign's one sequence of extra training cases (never a held-out seed)."""
        if self._extras is None:
            self._extras = ExtraCases(self.train, self.heldout)
        return self._extras

    def _block_size(self) -> int:
        """Cases a decision runs between two looks when the selector has no preference: as many
        as the executor runs at once (from the spec, so the blocks never depend on the load)."""
        cfg = self.executor.config
        for name in ("workers", "max_concurrent", "worlds"):
            v = getattr(cfg, name, None)
            if isinstance(v, int) and v > 0:
                return v
        return 1

    def _gate(self, champion: str, head: str, ws: Workspace) -> GateResult:
        """The gate on the commit ``head`` (its exported tree, by hash; never the workspace)."""
        spec = self.spec
        return gate_check(self.repo, champion, head, tuple(spec.protected_paths),
                          gate_cfg=spec.gate, sandbox=spec.sandbox.model_dump(mode="json"),
                          exports_root=self.dir / "trees", uncommitted=ws.uncommitted())

    def _timings(self, t_round: float) -> dict[str, float]:
        """Where the round's wall time went; ``control_s`` is hevo's own share (everything but
        rollouts, the optimizer and the harness's tests in the gate)."""
        total = time.monotonic() - t_round
        out = {k: round(v, 4) for k, v in self._timing.items()}
        out["total_s"] = round(total, 4)
        out["control_s"] = round(total - self._timing["rollouts_s"] - self._timing["propose_s"]
                                 - self._timing["gate_s"], 4)
        return out

    # ------------------------------------------------------------------ held-out
    def node_commits(self, champion: str, k: int) -> list[tuple[str, str]]:
        """The final champion plus k-1 other challengers spread evenly over the rounds."""
        nodes = [("final champion", champion)]
        others: list[tuple[int, str, bool]] = []
        seen = {champion}
        for r in self._rounds:  # a commit proposed twice is one node
            if r.challenger and r.challenger not in seen:
                seen.add(r.challenger)
                others.append((r.index, r.challenger, bool(r.decision and r.decision.promote)))
        if k > 1 and others:
            want = min(k - 1, len(others))
            step = len(others) / want
            picks = [others[min(len(others) - 1, int(i * step + step / 2))] for i in range(want)]
            for idx, sha, promoted in picks:
                nodes.append((f"r{idx} {'promoted' if promoted else 'rejected'}", sha))
        return nodes

    def _heldout(self, champion: str) -> list[dict[str, Any]]:
        if self.heldout is None:
            return []
        out = []
        nodes = self.node_commits(champion, self.nodes)
        if self.spec.heldout_baseline and self._baseline != champion:
            nodes.insert(1, ("baseline", self._baseline))
        for name, sha in nodes:
            ev = self.evaluate(sha, self.heldout, self._label(sha, "heldout"))
            if not self.journal_has("heldout", commit=sha):
                self.journal.append("heldout", node=name, commit=sha, successes=ev.successes,
                                    n=ev.n)
            out.append({"node": name, "commit": sha, "successes": ev.successes, "n": ev.n})
        return out

    def _cleanup_worktrees(self) -> None:
        """Workspaces go when the campaign finishes; exported trees stay (what was evaluated)."""
        for name in ("workspaces", "worktrees"):
            wdir = self.dir / name
            if wdir.exists():
                for ws in wdir.iterdir():
                    remove_tree(ws)
                shutil.rmtree(wdir, ignore_errors=True)


def _diff(old: Any, new: Any, skip: tuple[str, ...] = (), path: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new)):
            if not path and k in skip:
                continue
            p = f"{path}.{k}" if path else k
            if k not in old:
                out.append(f"{p}: added ({json.dumps(new[k])})")
            elif k not in new:
                out.append(f"{p}: removed (was {json.dumps(old[k])})")
            else:
                out += _diff(old[k], new[k], skip, p)
        return out
    if old != new:
        return [f"{path}: {json.dumps(old)} -> {json.dumps(new)}"]
    return []

"""The evolution loop (Algorithm 1 of the paper), persistent and resumable.

Everything the loop decides is journaled before it acts on it, and every finished rollout has
its own record, so running the same spec again continues exactly where the last run stopped.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import shutil
import time
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from . import evaluation
from .contracts import Executor, Optimizer, ProposalRequest, Selector, TaskAgent
from .errors import BudgetExceeded, HarnessError, ResumeError
from .evaluation import Evaluator, JournalBudget, RolloutCache, RolloutSettings, SpecPlugins
from .events import read_spec, versioned_spec
from .evidence import build_evidence
from .gate import check as gate_check
from .gate import protected_for
from .harness import HarnessRepo, Workspace, init_harness, remove_tree
from .journal import Journal, atomic_write
from .models import (
    CaseSet,
    Decision,
    Evaluation,
    GateResult,
    RejectedEntry,
    Rollout,
    Round,
    StopReason,
    Usage,
)
from .plugins import Registry, registry
from .redact import Redactor
from .runstate import label_of
from .seeding import stable_seed
from .selection import (
    BlockRequest,
    BlockResult,
    ExtraCases,
    InfraFailure,
    run_decision,
    selector_context,
)
from .spec import CampaignSpec, dump_resolved

#: spec fields that may change between runs of one campaign
#: (the executor only says where rollouts run: a campaign started locally may resume on Ray)
MUTABLE_FIELDS = ("nodes", "budget_usd", "prices", "heldout_baseline", "executor")


class Reporter(evaluation.Reporter, Protocol):
    """What a campaign tells its reporter: the evaluations' news and its own."""

    def round_finished(self, rnd: Round) -> None: ...
    def message(self, text: str) -> None: ...


class NullReporter(evaluation.NullReporter):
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


#: the config fields that say how many rollouts an executor runs at once: local's `workers`,
#: ray's `max_concurrent`, batched's `rollouts`
WIDTH_FIELDS = ("workers", "max_concurrent", "rollouts")


def block_size(executor_config: Any) -> int:
    """Cases a decision runs between two looks when the selector has no preference: as many as
    the executor runs at once, from its config (so the blocks never depend on the load); 1 for
    an executor whose config names none of :data:`WIDTH_FIELDS` (or leaves it unset)."""
    for name in WIDTH_FIELDS:
        v = getattr(executor_config, name, None)
        if isinstance(v, int) and not isinstance(v, bool) and v > 0:
            return v
    return 1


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
        self._timing: defaultdict[str, float] = defaultdict(float)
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
            old = red.json(read_spec(self.dir))  # its schema_version checked and left out
            diffs = _diff(old, resolved, skip=MUTABLE_FIELDS)
            if diffs:
                raise ResumeError(
                    f"{self.dir} holds a run of a different spec; changing the spec of an existing "
                    "run is refused, since its rollouts and decisions would no longer match:\n"
                    + "\n".join(f"  - {d}" for d in diffs[:20])
                    + "\nfix: restore the spec, or set a new results_dir (and name) for a new "
                    "campaign")
        else:
            atomic_write(spec_file, json.dumps(versioned_spec(resolved), indent=2))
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
    def _build(self) -> None:
        # every plugin's own modules, the worker-side kinds included, before anything runs
        self.reg.check_spec_requirements(self.spec.plugin_sections())
        # each section validated once, built from its typed config
        self.plugins = SpecPlugins.of(self.spec, self.reg)
        self.optimizer: Optimizer = self.plugins.optimizer.build()
        self.selector: Selector = self.plugins.selector.build()
        self.executor: Executor = self.plugins.executor.build()
        # the driver's own instance, for its preflight and `deterministic`: it never runs
        self.agent_probe: TaskAgent = self.plugins.agent.build()
        from .sandbox import check_available

        # untrusted code never runs unsandboxed unless the spec says `sandbox: {mode: off}`
        check_available(self.spec.sandbox.mode)
        for plugin in (self.agent_probe, self.optimizer, self.selector, self.executor):
            plugin.preflight()

    # ------------------------------------------------------------------ evaluation
    def _evaluator(self) -> Evaluator:
        """The campaign's evaluation engine: records under the run directory, its journal, the
        rollout cache (a deterministic agent only), the budget and the observer hooks."""
        spec = self.spec
        settings = RolloutSettings.of(spec)
        cache = (RolloutCache(spec.cache.dir or (self.dir / "cache"), settings)
                 if spec.cache.enabled and self.agent_probe.deterministic else None)
        return Evaluator(
            repo=self.repo, settings=settings, run_dir=self.dir, runner=self.executor,
            trees_root=self.dir / "trees", gate=spec.gate, journal=self.journal, cache=cache,
            budget=JournalBudget(self.journal, spec.budget_usd), reporter=self.reporter,
            hooks=self.reg, cost=lambda _req, r: spec.cost(r.usage, "agent"))

    def evaluate(self, sha: str, cases: CaseSet, label: str) -> Evaluation:
        """Run every case of ``cases`` under harness ``sha`` (see :meth:`Evaluator.evaluate`)."""
        return self.engine.evaluate(sha, cases, label)

    # ------------------------------------------------------------------ budget
    def spent_usd(self) -> float:
        return self.journal.state.spent_usd

    # ------------------------------------------------------------------ the loop
    def run(self) -> CampaignResult:
        with self._lock():
            self._prepare()
            self._build()
            self.engine = self._evaluator()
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
        state = self.journal.state  # kept current by every append
        started = state.started
        if started is None:
            base = self.repo.resolve(spec.harness.ref)
            self.journal.append("campaign_started", baseline=base, harness=str(spec.harness.repo),
                                ref=spec.harness.ref, rounds=spec.rounds, b=len(self.train))
            self.repo.set_ref(self.repo.ref("baseline"), base)
            self.repo.set_ref(self.repo.ref("champion"), base)
            self.repo.set_ref(self.repo.branch, base)
        else:
            base = started.baseline
            self.reporter.message(f"resuming {self.dir} at journal record {len(state.events)}")
        self._baseline = base
        self._rounds = state.round_models()
        champion = base
        for rnd in self._rounds:
            if rnd.decision and rnd.decision.promote and rnd.challenger:
                champion = rnd.challenger
        self._champion = champion
        champ_eval = self.evaluate(champion, self.train, label_of(champion, "train"))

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
        if state.finished is None:
            self.journal.append("campaign_finished", champion=champion, baseline=base,
                                rounds=len(self._rounds))
        self.reg.notify("hevo_campaign_finished", run_dir=str(self.dir), champion=champion)
        self._cleanup_worktrees()
        return CampaignResult(champion=champion, baseline=base, rounds=self._rounds,
                              heldout=heldout)

    def _rejected_log(self) -> tuple[RejectedEntry, ...]:
        return self.journal.state.rejected_log()

    def _round(self, t: int, champion: str, champ_eval: Evaluation) -> tuple[Round, Evaluation]:
        spec = self.spec
        self._timing.clear()
        t_round = time.monotonic()
        self._runner_s0 = self.engine.runner_s
        rdir = self.dir / "rounds" / f"r{t:03d}"
        evidence_dir = rdir / "evidence"
        if not (evidence_dir / "manifest.json").exists():
            t_ev = time.monotonic()
            build_evidence(champ_eval, self.dir, evidence_dir)
            self._timing["evidence_s"] += time.monotonic() - t_ev

        # ---- propose + gate (resumable per attempt)
        rs = self.journal.state.round_states.get(t)
        gates = list(rs.gates) if rs else []  # before this run's attempts
        passed = rs.passed if rs else None
        usage = rs.proposal_usage() if rs else Usage()
        challenger: str | None = passed.commit if passed else None
        summary = passed.summary if passed else ""
        gate: GateResult | None = passed.result if passed else None
        attempts = len(gates)
        if passed is None:
            start = champion
            repair: tuple[str, ...] = ()
            if gates:  # resume a repair: the failed commit is kept under refs/hevo/.../attempts
                last = gates[-1]
                start = last.commit or champion
                repair = tuple(last.reasons)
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
                        protected_paths=protected_for(self.repo, champion,
                                                      spec.protected_paths, spec.gate),
                        seed=stable_seed(spec.seed, "optimizer", t, attempts), repair=repair,
                        transcript_dir=rdir / "optimizer",
                        sandbox=spec.sandbox.model_dump(mode="json"),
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
            tried = self.journal.state.round_states[t].gates
            last_commit = tried[-1].commit if tried else None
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
        ch_label = label_of(challenger, "train")
        self.engine.started(ch_label, challenger, self.train)
        champ_label = label_of(champion, "train")

        def run_block(requests: Sequence[BlockRequest]) -> BlockResult:
            got: dict[str, list[Rollout]] = {}
            stop: StopReason | None = None
            for req in requests:  # extra cases too are training cases
                rs, st = self.engine.run_cases(req.commit, req.label, req.cases,
                                               self.train.name)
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
                raise BudgetExceeded(self.engine.stop_reason or "budget reached")
            raise HarnessError(f"round {t}: the challenger's evaluation stopped "
                               f"({outcome.stop}); run again to resume it")
        ch_eval = outcome.challenger
        decision = outcome.decision
        self.engine.completed(ch_label, ch_eval)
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
        return block_size(self.plugins.executor.config)

    def _gate(self, champion: str, head: str, ws: Workspace) -> GateResult:
        """The gate on the commit ``head`` (its exported tree, by hash; never the workspace)."""
        spec = self.spec
        try:
            uncommitted = ws.uncommitted()
        except HarnessError as e:  # what the optimizer left in its .git: its attempt fails
            return GateResult(passed=False, failures=("no_commit",),
                              reasons=(f"the workspace is unusable: {e}",))
        return gate_check(self.repo, champion, head, tuple(spec.protected_paths),
                          gate_cfg=spec.gate, sandbox=spec.sandbox.model_dump(mode="json"),
                          exports_root=self.dir / "trees", uncommitted=uncommitted)

    def _timings(self, t_round: float) -> dict[str, float]:
        """Where the round's wall time went; ``control_s`` is hevo's own share (everything but
        rollouts, the optimizer and the harness's tests in the gate)."""
        total = time.monotonic() - t_round
        ran = self.engine.runner_s - self._runner_s0
        if ran:  # the executor ran in this round
            self._timing["rollouts_s"] += ran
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
            ev = self.evaluate(sha, self.heldout, label_of(sha, "heldout"))
            if self.journal.state.heldout_of(sha) is None:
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

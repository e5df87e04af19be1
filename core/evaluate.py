"""``hevo eval``: run harness commits on a case set with one or more task agents and report the
grid (harness x agent), as in the paper's table of the baseline and an evolved harness under two
models.

Everything but the harness and the agent comes from a campaign spec (simulator, interface,
executor, cases, rollout limits, prices). Each cell (one harness commit, one agent) is a
directory of rollout records under the output folder; running the same command again reuses the
finished rollouts of a cell whose commit and agent settings are unchanged, so an interrupted eval
resumes. The grid is written as ``grid.json`` and ``grid.md``.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .contracts import Executor
from .errors import HarnessError, HevoError, SpecError, unknown_name
from .evaluation import (
    Evaluator,
    NullReporter,
    Request,
    RolloutSettings,
    SpendBudget,
)
from .harness import HarnessRepo
from .models import Case, CaseSet, Evaluation, Rollout, Usage
from .plugins import KIND_LABEL, Registry, registry
from .redact import redact_json
from .spec import CampaignSpec, load_spec, pydantic_problems


@dataclass(frozen=True)
class AgentChoice:
    """A task agent of the grid: a label (the column) and its spec section."""

    label: str
    section: dict[str, Any]

    @property
    def model(self) -> str | None:
        m = self.section.get("model")
        return str(m) if m is not None else None


@dataclass
class Cell:
    harness: str
    commit: str
    agent: str
    agent_type: str
    model: str | None
    successes: int
    n: int
    tokens: int
    cost_usd: float
    wall_s: float
    exits: dict[str, int]
    dir: str
    usage: dict[str, Any] = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else 0.0


@dataclass
class EvalGrid:
    name: str
    case_set: str
    n_cases: int
    harnesses: list[tuple[str, str]]  # (label, commit)
    agents: list[str]
    cells: list[Cell]
    out_dir: Path
    stopped: str | None = None

    def cell(self, harness: str, agent: str) -> Cell | None:
        return next((c for c in self.cells if c.harness == harness and c.agent == agent), None)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "case_set": self.case_set, "n_cases": self.n_cases,
                "harnesses": [{"label": h, "commit": c} for h, c in self.harnesses],
                "agents": self.agents, "stopped": self.stopped,
                "cells": [{**asdict(c), "rate": round(c.rate, 4)} for c in self.cells]}

    def markdown(self) -> str:
        lines = [f"# hevo eval: {self.name} on {self.case_set} ({self.n_cases} cases)", "",
                 "Successes by harness (rows) and task agent (columns), decided by the "
                 "simulator's detector.", "",
                 "| harness | " + " | ".join(self.agents) + " |",
                 "|---|" + "---|" * len(self.agents)]
        for label, commit in self.harnesses:
            row = [f"{label} `{commit[:12]}`"]
            for a in self.agents:
                c = self.cell(label, a)
                row.append(f"{c.successes}/{c.n} ({100 * c.rate:.0f}%)" if c and c.n else "-")
            lines.append("| " + " | ".join(row) + " |")
        lines += ["", "| harness | agent | model | successes | tokens | cost USD | wall s | "
                  "exit reasons |", "|---|---|---|---|---|---|---|---|"]
        for c in self.cells:
            exits = ", ".join(f"{k} {v}" for k, v in sorted(c.exits.items()))
            lines.append(f"| {c.harness} | {c.agent} | {c.model or '-'} | {c.successes}/{c.n} | "
                         f"{c.tokens} | {c.cost_usd:.4f} | {c.wall_s:.1f} | {exits} |")
        if self.stopped:
            lines += ["", f"Stopped early: {self.stopped}"]
        return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- parsing


def parse_agent_option(text: str, base: Mapping[str, Any]) -> AgentChoice:
    """``LABEL=YAML`` (a mapping; without ``type`` it is merged over the spec's agent section,
    e.g. ``astra={model: gpt-6-astra}``), or just ``LABEL`` for the spec's own agent."""
    label, sep, rest = text.partition("=")
    label = label.strip()
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}", label):
        raise HevoError(f"--agent {text!r}: the label must be 1-64 letters, digits, '_', '-' or "
                        "'.'; fix: --agent LABEL=\"{model: NAME}\"")
    if not sep:
        return AgentChoice(label, dict(base))
    try:
        over = yaml.safe_load(rest)
    except yaml.YAMLError as e:
        raise HevoError(f"--agent {label}=...: not YAML: {e}") from e
    if not isinstance(over, dict):
        raise HevoError(f"--agent {label}=...: give a mapping, e.g. "
                        f"{label}=\"{{type: codex, model: gpt-6-astra}}\"")
    section = dict(over) if "type" in over else {**base, **over}
    return AgentChoice(label, section)


def _case_set(spec: CampaignSpec, which: str) -> CaseSet:
    if which == "train":
        return spec.train_set()
    if which == "heldout":
        ho = spec.heldout_set()
        if ho is None:
            raise HevoError("the spec has no heldout cases; fix: add heldout: to the spec, or "
                            "pass --cases train or --cases TASK:SEED,TASK:SEED")
        return ho
    try:
        cases = tuple(Case.parse(c.strip()) for c in which.split(",") if c.strip())
        return CaseSet(name="cases", cases=cases)
    except ValueError as e:
        raise HevoError(f"--cases {which!r}: {e}; fix: train, heldout, or TASK:SEED,...") from e


def _resolve_ref(repo: Any, campaign: str, ref: str) -> str:
    """A commit for ``ref``: a branch, tag or commit, or one of the campaign's names
    (``baseline``, ``champion``, ``rN`` for round N's challenger)."""
    names = {"baseline": repo.ref("baseline"), "champion": repo.ref("champion")}
    m = re.fullmatch(r"r(\d+)", ref)
    if m:
        names[ref] = repo.ref("challenger", f"r{int(m.group(1)):03d}")
    for cand in ([names[ref]] if ref in names else []) + [ref]:
        sha = repo.try_resolve(cand)
        if sha:
            return str(sha)
    raise HarnessError(f"{repo.path}: no commit {ref!r}; fix: name a branch, tag or commit, or "
                       f"baseline / champion / rN of campaign {campaign!r}")


def _check_agents(agents: Sequence[AgentChoice], reg: Registry) -> None:
    problems: list[str] = []
    labels = Counter(a.label for a in agents)
    for label, k in labels.items():
        if k > 1:
            problems.append(f"agent label {label!r} is used {k} times; fix: give each a label")
    for a in agents:
        sec = dict(a.section)
        name = sec.pop("type", None)
        if not name:
            problems.append(f"agent {a.label}: no type; fix: add type: (see `hevo plugins`)")
            continue
        try:
            cls = reg.get("agent", str(name))
        except Exception:
            problems.append(f"agent {a.label}: "
                            f"{unknown_name(KIND_LABEL['agent'], str(name), reg.names('agent'))}")
            continue
        try:
            cls.Config(**sec)
        except Exception as e:
            from pydantic import ValidationError

            if isinstance(e, ValidationError):
                problems += pydantic_problems(e, prefix=f"agent {a.label}", model=cls.Config)
            else:
                problems.append(f"agent {a.label}: {e}")
    if problems:
        raise SpecError(problems, "hevo eval")


def _price_cost(spec: CampaignSpec, usage: Usage, model: str | None) -> float:
    if usage.cost_usd:
        return float(usage.cost_usd)
    price = spec.prices.get(str(model)) if model else None
    return price.cost(usage) if price else 0.0


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", text)[:48] or "x"


# --------------------------------------------------------------------------- the grid


class _GridReporter(NullReporter):
    """The engine's reporter over the caller's, which may have ``rollout_finished`` only."""

    def __init__(self, reporter: Any) -> None:
        self._rollout_finished = getattr(reporter, "rollout_finished", None)

    def rollout_finished(self, label: str, rollout: Rollout) -> None:
        if self._rollout_finished is not None:
            self._rollout_finished(label, rollout)


def evaluate_grid(spec_path: Path, harness_refs: Sequence[str] | None = None,
                  agents: Sequence[AgentChoice | str] | None = None, cases: str = "heldout",
                  out_dir: Path | None = None, reporter: Any = None,
                  reg: Registry | None = None, labels: Sequence[str] | None = None) -> EvalGrid:
    """Run every harness in ``harness_refs`` with every agent on ``cases``; write and return the
    grid.

    Args:
        spec_path: a campaign spec; its simulator, interface, executor, cases, rollout limits
            and price table are used, and its harness repository holds the refs.
        harness_refs: branches, tags, commits, or the campaign's ``baseline``, ``champion``,
            ``rN`` (default: the spec's base ref).
        agents: :class:`AgentChoice` objects or ``LABEL=YAML`` strings (see
            :func:`parse_agent_option`); default: the spec's agent, labelled by its model.
        cases: ``train``, ``heldout`` or ``TASK:SEED,TASK:SEED``.
        out_dir: where cells and the grid go (default ``<results_dir>/eval``).
        reporter: optional object with ``message(str)`` and ``rollout_finished(label, r)``.
        labels: row labels for the harnesses (default: the refs as given).
    """
    reg = reg or registry()
    spec = load_spec(spec_path, registry=reg)
    base_agent = spec.section("agent")
    if not agents:
        agents = [AgentChoice(str(base_agent.get("model") or base_agent["type"]), base_agent)]
    choices = [a if isinstance(a, AgentChoice) else parse_agent_option(a, base_agent)
               for a in agents]
    _check_agents(choices, reg)
    caseset = _case_set(spec, cases)
    refs = list(harness_refs or [spec.harness.ref])
    row_labels = list(labels or refs)
    if len(row_labels) != len(refs):
        raise HevoError(f"{len(row_labels)} labels for {len(refs)} harness refs; fix: one label "
                        "per --harness")
    if not spec.harness.repo.exists():
        raise HarnessError(f"{spec.harness.repo} does not exist; fix: run the campaign once "
                           f"(hevo run {spec_path}) or `hevo init {spec.harness.repo}`")
    repo = HarnessRepo(spec.harness.repo, spec.name)
    harnesses = [(label, _resolve_ref(repo, spec.name, ref)) for label, ref in
                 zip(row_labels, refs, strict=True)]
    out = (out_dir or spec.results_dir / "eval").resolve()
    out.mkdir(parents=True, exist_ok=True)
    say = getattr(reporter, "message", None)

    # ---- one request per cell (harness, agent); the engine runs what has no finished record
    comps = {k: spec.section(k) for k in ("simulator", "interface")}
    cell_dirs: dict[tuple[str, str], Path] = {}
    requests: list[Request] = []
    models: dict[str, str | None] = {}
    for hlabel, sha in harnesses:
        for a in choices:
            key = hashlib.sha256(json.dumps([sha, a.section, comps, spec.rollout.model_dump()],
                                            sort_keys=True, default=str).encode()).hexdigest()
            cdir = out / "cells" / f"{_slug(hlabel)}__{_slug(a.label)}-{key[:10]}"
            cell_dirs[(hlabel, a.label)] = cdir
            cdir.mkdir(parents=True, exist_ok=True)
            (cdir / "cell.json").write_text(json.dumps(redact_json(
                {"harness": hlabel, "commit": sha, "agent": a.label, "section": a.section,
                 "case_set": caseset.name}), indent=1, default=str))
            label = f"{hlabel}/{a.label}"
            models[label] = a.model
            # the campaign's seeding rule (the engine's): the same harness, agent and case draw
            # the same noise under `hevo run` and `hevo eval`
            requests.append(Request(commit=sha, label=label, cases=caseset.cases,
                                    case_set=caseset.name, agent=a.section, record_dir=cdir))

    def make_executor() -> Executor:
        from .sandbox import check_available

        check_available(spec.sandbox.mode)
        return reg.build("executor", spec.section("executor"))

    def planned(to_run: int, reused: int) -> None:
        if say:
            say(f"hevo eval: {len(harnesses)} harness(es) x {len(choices)} agent(s) on "
                f"{len(caseset)} {caseset.name} cases: {to_run} rollouts to run, {reused} "
                "reused")

    budget = SpendBudget(spec.budget_usd)
    engine = Evaluator(
        repo=repo, settings=RolloutSettings.of(spec), run_dir=out, make_runner=make_executor,
        trees_root=out / "trees", gate=spec.gate, budget=budget,
        reporter=_GridReporter(reporter),
        cost=lambda req, r: _price_cost(spec, r.usage, models[req.label]),
        # a cell shows what its rollouts ended in, an infrastructure error included
        rerun_infra=False)
    t0 = time.monotonic()
    try:
        got, _ = engine.run(requests, on_plan=planned)
    finally:
        engine.close()
    stopped = budget.reason

    # ---- the grid
    cells: list[Cell] = []
    for hlabel, sha in harnesses:
        for a in choices:
            cell = got[f"{hlabel}/{a.label}"]
            rs = [cell[c.key] for c in caseset.cases if c.key in cell]
            ev = Evaluation(harness_commit=sha, case_set=caseset.name, rollouts=tuple(rs))
            usage = ev.usage
            cells.append(Cell(
                harness=hlabel, commit=sha, agent=a.label, agent_type=str(a.section["type"]),
                model=a.model, successes=ev.successes, n=ev.n, tokens=usage.total_tokens,
                cost_usd=round(sum(_price_cost(spec, r.usage, a.model) for r in rs), 6),
                wall_s=round(sum(r.wall_s for r in rs) / len(rs), 2) if rs else 0.0,
                exits=dict(Counter(r.exit_reason.value for r in rs)),
                dir=str(cell_dirs[(hlabel, a.label)].relative_to(out)),
                usage=usage.model_dump()))
    if stopped is None and any(c.n < len(caseset) for c in cells):
        stopped = "some rollouts did not finish; run the same command again to resume"
    grid = EvalGrid(name=spec.name, case_set=caseset.name, n_cases=len(caseset),
                    harnesses=harnesses, agents=[a.label for a in choices], cells=cells,
                    out_dir=out, stopped=stopped)
    from .journal import atomic_write

    atomic_write(out / "grid.json", json.dumps(redact_json(grid.to_json()), indent=1))
    atomic_write(out / "grid.md", grid.markdown())
    if say:
        say(f"hevo eval: done in {time.monotonic() - t0:.1f} s; grid in {out / 'grid.md'}")
    return grid

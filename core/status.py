"""``hevo status``: what a run directory says, from its journal alone (its
:class:`~hevo.core.runstate.RunState`).

Every rate comes with its 95% Wilson interval over the cases that ran, and every round with
the paired comparison of the two harnesses on the cases both ran (Newcombe's interval for the
difference, the exact one-sided sign-test p). Journals written before evaluations said what ran
are read too: their counts are complete evaluations, less the rollouts saved by early stopping.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .errors import HevoError
from .events import EvaluationFinished, RolloutFinished
from .models import EvaluationSummary, ExitReason
from .runstate import RunState, label_of, load_run
from .stats import format_rate, paired_from_outcomes, rate_summary


def _read(run_dir: Path) -> tuple[RunState, dict[str, Any]]:
    if not (run_dir / "journal.jsonl").is_file():
        raise HevoError(f"{run_dir} is not a run directory (no journal.jsonl); fix: pass the "
                        "results_dir of a spec you have run")
    return load_run(run_dir)


def _result(summary: EvaluationSummary | None, commit: str | None, successes: int | None,
            n: int | None, saved: int = 0) -> dict[str, Any] | None:
    """One harness's side of a round: from the round's own summary when the journal has it,
    else from the counts of an older journal (complete evaluations less the saved rollouts)."""
    if commit is None:
        return None
    if summary is not None:
        out = rate_summary(summary.successes, summary.n_run, summary.n)
        out.update(n_infra=summary.n_infra, stop=summary.stop)
    elif successes is None:
        return None
    else:
        planned = int(n or 0)
        run = max(0, planned - int(saved or 0))
        out = rate_summary(int(successes), run, planned)
        out.update(n_infra=0, stop="settled" if saved else "complete")
    out["commit"] = commit
    return out


def _paired(state: RunState, champion: str, challenger: str | None) -> dict[str, Any] | None:
    if challenger is None:
        return None
    pc = paired_from_outcomes(state.evaluation(label_of(champion)).outcomes(),
                              state.evaluation(label_of(challenger)).outcomes())
    return pc.summary() if pc.n else None


def load_status(run_dir: Path) -> dict[str, Any]:
    """The run's state as ``hevo status --json`` prints it.

    For every round: ``champion`` and ``challenger`` objects (``commit``, ``n`` cases planned,
    ``n_run`` cases with an outcome, ``successes``, ``rate``, ``ci95`` Wilson, ``n_infra``,
    ``stop``; the challenger is null when no challenger passed the gate), ``decision``
    (``promote``, ``reason``, ``statistic``: the numbers the selector used), ``paired`` (the
    comparison on the cases both ran) and the older flat fields (``champion_successes``, ...).
    """
    state, spec = _read(run_dir)
    started = state.started
    b = started.b if started else None
    rounds = []
    for r in state.rounds:
        rd = r.round
        dec = rd.decision
        promote = bool(dec and dec.promote)
        reason = dec.reason if dec else ""
        statistic = dict(dec.statistic) if dec else {}
        saved = rd.saved_rollouts
        champ = _result(rd.champion_result, rd.champion, rd.champion_successes, b)
        chall = _result(rd.challenger_result, rd.challenger, rd.challenger_successes, b, saved)
        rounds.append({
            "round": rd.index,
            "champion": champ, "challenger": chall,
            "champion_commit": rd.champion, "challenger_commit": rd.challenger,
            "champion_successes": rd.champion_successes,
            "challenger_successes": rd.challenger_successes,
            "decision": {"promote": promote, "reason": reason, "statistic": statistic},
            "paired": _paired(state, rd.champion, rd.challenger),
            "promoted": promote, "reason": reason, "statistic": dict(statistic),
            "gate_attempts": rd.attempts, "summary": rd.summary,
            "saved": saved, "extra_cases": rd.extra_cases,
        })
    champion = started.baseline if started else None
    for r in state.rounds:
        if r.round.decision and r.round.decision.promote:
            champion = r.round.challenger
    base_ev = state.evaluation(label_of(started.baseline)).finished if started else None
    rollouts = state.of(RolloutFinished)
    heldout = []
    for h in state.heldout:
        heldout.append({"node": h.node, "commit": h.commit, "successes": h.successes,
                        "n": h.n, "n_run": h.ran,
                        "ci95": rate_summary(h.successes, h.ran)["ci95"]})
    return {
        "run_dir": str(run_dir),
        "name": spec.get("name"),
        "selector": (spec.get("selector") or {}).get("type"),
        "rounds_planned": spec.get("rounds"),
        "b": b,
        "baseline": started.baseline if started else None,
        "baseline_successes": base_ev.successes if base_ev else None,
        "baseline_result": (rate_summary(base_ev.successes, base_ev.ran, base_ev.n)
                            if base_ev else None),
        "champion": champion,
        "rounds": rounds,
        "heldout": heldout,
        "rollouts_run": sum(1 for r in rollouts if not r.cached),
        "rollouts_cached": sum(1 for r in rollouts if r.cached),
        "rollouts_saved": sum(e.saved or 0 for e in state.of(EvaluationFinished)),
        "rollouts_retried": sum(1 for r in rollouts if r.attempts > 1),
        "rollouts_infra_error": sum(1 for r in rollouts
                                    if r.exit_reason == ExitReason.infra_error),
        "cost_usd": round(sum(r.cost_usd or 0.0 for r in rollouts), 4),
        "finished": state.is_finished,
        "stopped": state.stopped.reason if state.stopped else None,
    }


def fmt_result(x: dict[str, Any] | None) -> str:
    """``12/20 (39-80%)``, or ``0/2 of 4 run (0-66%)`` for an evaluation that stopped early."""
    return format_rate(x["successes"], x["n_run"], x["n"]) if x else "-"


def print_status(run_dir: Path, console: Any = None) -> None:
    from rich.console import Console
    from rich.table import Table

    st = load_status(run_dir)
    c = console or Console(highlight=False)
    b = st["b"]
    t = Table(title=f"{st['name']} ({st['selector']}, B={b})")
    for col in ("round", "champion", "challenger", "champion: successes (95% CI)",
                "challenger", "decision", "change"):
        t.add_column(col)
    t.add_row("0", (st["baseline"] or "")[:10], "", fmt_result(st["baseline_result"]), "",
              "baseline", "")
    for r in st["rounds"]:
        dec = "[green]promoted[/]" if r["promoted"] else (
            "[red]gate[/]" if r["challenger_commit"] is None else "[yellow]rejected[/]")
        if r["extra_cases"]:
            dec += f" (+{r['extra_cases']} cases)"
        t.add_row(str(r["round"]), r["champion_commit"][:10],
                  (r["challenger_commit"] or "-")[:10], fmt_result(r["champion"]),
                  fmt_result(r["challenger"]), dec, r["summary"][:60])
    c.print(t)
    for h in st["heldout"]:
        lo, hi = h["ci95"]
        c.print(f"held-out {h['node']} {h['commit'][:10]}: {h['successes']}/{h['n_run']} "
                f"({100 * lo:.0f}-{100 * hi:.0f}%)")
    state = "finished" if st["finished"] else ("stopped: " + st["stopped"] if st["stopped"]
                                               else "in progress (run the spec again to resume)")
    infra = (f", {st['rollouts_infra_error']} infrastructure errors"
             if st["rollouts_infra_error"] else "")
    c.print(f"champion {(st['champion'] or '')[:12]}; {st['rollouts_run']} rollouts run "
            f"({st['rollouts_retried']} retried{infra}), {st['rollouts_cached']} from the cache, "
            f"{st['rollouts_saved']} saved by early stopping; "
            f"{len(st['rounds'])}/{st['rounds_planned']} rounds; {state}; 95% Wilson intervals")

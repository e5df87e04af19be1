"""``hevo status``: what a run directory says, from its journal alone.

Every rate comes with its 95% Wilson interval over the cases that ran, and every round with
the paired comparison of the two harnesses on the cases both ran (Newcombe's interval for the
difference, the exact one-sided sign-test p). Journals written before evaluations said what ran
are read too: their counts are complete evaluations, less the rollouts saved by early stopping.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import HevoError
from .stats import format_rate, paired_from_outcomes, rate_summary


def _read(run_dir: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    jpath = run_dir / "journal.jsonl"
    if not jpath.is_file():
        raise HevoError(f"{run_dir} is not a run directory (no journal.jsonl); fix: pass the "
                        "results_dir of a spec you have run")
    records = []
    for line in jpath.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except ValueError:
            break  # a torn last line; the next run cuts it
    spec = json.loads((run_dir / "spec.json").read_text()) if (run_dir / "spec.json").exists() \
        else {}
    return records, spec


def _outcomes(records: list[dict[str, Any]]) -> dict[str, dict[str, bool]]:
    """label -> case -> success, for the rollouts that are outcomes (the last record of a case
    wins: a rollout re-run after an infrastructure error replaces it)."""
    out: dict[str, dict[str, bool]] = {}
    for r in records:
        if r.get("event") != "rollout" or not isinstance(r.get("label"), str):
            continue
        cases = out.setdefault(r["label"], {})
        if r.get("exit_reason") == "infra_error":
            cases.pop(r["case"], None)
        else:
            cases[r["case"]] = bool(r.get("success"))
    return out


def _result(summary: dict[str, Any] | None, commit: str | None, successes: int | None,
            n: int | None, saved: int = 0) -> dict[str, Any] | None:
    """One harness's side of a round: from the round's own summary when the journal has it,
    else from the counts of an older journal (complete evaluations less the saved rollouts)."""
    if commit is None:
        return None
    if summary:
        out = rate_summary(int(summary["successes"]), int(summary["n_run"]), int(summary["n"]))
        out.update(n_infra=int(summary.get("n_infra", 0)), stop=summary.get("stop", "complete"))
    elif successes is None:
        return None
    else:
        planned = int(n or 0)
        run = max(0, planned - int(saved or 0))
        out = rate_summary(int(successes), run, planned)
        out.update(n_infra=0, stop="settled" if saved else "complete")
    out["commit"] = commit
    return out


def _paired(outcomes: dict[str, dict[str, bool]], champion: str, challenger: str | None
            ) -> dict[str, Any] | None:
    if challenger is None:
        return None
    pc = paired_from_outcomes(outcomes.get(f"train-{champion[:12]}", {}),
                              outcomes.get(f"train-{challenger[:12]}", {}))
    return pc.summary() if pc.n else None


def load_status(run_dir: Path) -> dict[str, Any]:
    """The run's state as ``hevo status --json`` prints it.

    For every round: ``champion`` and ``challenger`` objects (``commit``, ``n`` cases planned,
    ``n_run`` cases with an outcome, ``successes``, ``rate``, ``ci95`` Wilson, ``n_infra``,
    ``stop``; the challenger is null when no challenger passed the gate), ``decision``
    (``promote``, ``reason``, ``statistic``: the numbers the selector used), ``paired`` (the
    comparison on the cases both ran) and the older flat fields (``champion_successes``, ...).
    """
    records, spec = _read(run_dir)
    started = next((r for r in records if r["event"] == "campaign_started"), None)
    evals = {r["label"]: r for r in records if r["event"] == "evaluation_finished"}
    outcomes = _outcomes(records)
    b = started.get("b") if started else None
    rounds = []
    for r in records:
        if r["event"] != "round":
            continue
        rd = r["round"]
        dec = rd.get("decision") or {}
        saved = int(rd.get("saved_rollouts", 0) or 0)
        champ = _result(rd.get("champion_result"), rd["champion"], rd["champion_successes"], b)
        chall = _result(rd.get("challenger_result"), rd["challenger"],
                        rd["challenger_successes"], b, saved)
        rounds.append({
            "round": rd["index"],
            "champion": champ, "challenger": chall,
            "champion_commit": rd["champion"], "challenger_commit": rd["challenger"],
            "champion_successes": rd["champion_successes"],
            "challenger_successes": rd["challenger_successes"],
            "decision": {"promote": bool(dec.get("promote")), "reason": dec.get("reason", ""),
                         "statistic": dec.get("statistic", {})},
            "paired": _paired(outcomes, rd["champion"], rd["challenger"]),
            "promoted": bool(dec.get("promote")), "reason": dec.get("reason", ""),
            "statistic": dec.get("statistic", {}),
            "gate_attempts": rd["attempts"], "summary": rd.get("summary", ""),
            "saved": saved, "extra_cases": int(rd.get("extra_cases", 0) or 0),
        })
    champion = started["baseline"] if started else None
    for rd in rounds:
        if rd["promoted"]:
            champion = rd["challenger_commit"]
    base_label = f"train-{started['baseline'][:12]}" if started else None
    base_ev = evals.get(base_label) if base_label else None
    rollouts = [r for r in records if r["event"] == "rollout"]
    heldout = []
    for h in (r for r in records if r["event"] == "heldout"):
        n_run = int(h.get("n_run", h["n"]))
        heldout.append({"node": h["node"], "commit": h["commit"], "successes": h["successes"],
                        "n": h["n"], "n_run": n_run,
                        "ci95": rate_summary(int(h["successes"]), n_run)["ci95"]})
    return {
        "run_dir": str(run_dir),
        "name": spec.get("name"),
        "selector": (spec.get("selector") or {}).get("type"),
        "rounds_planned": spec.get("rounds"),
        "b": b,
        "baseline": started["baseline"] if started else None,
        "baseline_successes": base_ev["successes"] if base_ev else None,
        "baseline_result": (rate_summary(int(base_ev["successes"]),
                                         int(base_ev.get("n_run", base_ev["n"])),
                                         int(base_ev["n"])) if base_ev else None),
        "champion": champion,
        "rounds": rounds,
        "heldout": heldout,
        "rollouts_run": sum(1 for r in rollouts if not r.get("cached")),
        "rollouts_cached": sum(1 for r in rollouts if r.get("cached")),
        "rollouts_saved": sum(r.get("saved", 0) for r in records
                              if r["event"] == "evaluation_finished"),
        "rollouts_retried": sum(1 for r in rollouts if r.get("attempts", 1) > 1),
        "rollouts_infra_error": sum(1 for r in rollouts if r.get("exit_reason") == "infra_error"),
        "cost_usd": round(sum(r.get("cost_usd", 0.0) for r in rollouts), 4),
        "finished": any(r["event"] == "campaign_finished" for r in records),
        "stopped": next((r["reason"] for r in reversed(records) if r["event"] == "stopped"),
                        None),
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

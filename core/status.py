"""``hevo status``: what a run directory says, from its journal alone."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .errors import HevoError


def load_status(run_dir: Path) -> dict[str, Any]:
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
    started = next((r for r in records if r["event"] == "campaign_started"), None)
    evals = {r["label"]: r for r in records if r["event"] == "evaluation_finished"}
    rounds = []
    for r in records:
        if r["event"] != "round":
            continue
        rd = r["round"]
        dec = rd.get("decision") or {}
        rounds.append({
            "round": rd["index"], "champion": rd["champion"], "challenger": rd["challenger"],
            "champion_successes": rd["champion_successes"],
            "challenger_successes": rd["challenger_successes"],
            "promoted": bool(dec.get("promote")), "reason": dec.get("reason", ""),
            "gate_attempts": rd["attempts"], "summary": rd.get("summary", ""),
            "statistic": dec.get("statistic", {}),
            "saved": rd.get("saved_rollouts", 0),
        })
    champion = started["baseline"] if started else None
    for rd in rounds:
        if rd["promoted"]:
            champion = rd["challenger"]
    base_label = f"train-{started['baseline'][:12]}" if started else None
    rollouts = [r for r in records if r["event"] == "rollout"]
    return {
        "run_dir": str(run_dir),
        "name": spec.get("name"),
        "selector": (spec.get("selector") or {}).get("type"),
        "rounds_planned": spec.get("rounds"),
        "b": started.get("b") if started else None,
        "baseline": started["baseline"] if started else None,
        "baseline_successes": evals[base_label]["successes"] if base_label in evals else None,
        "champion": champion,
        "rounds": rounds,
        "heldout": [{k: r[k] for k in ("node", "commit", "successes", "n")}
                    for r in records if r["event"] == "heldout"],
        "rollouts_run": sum(1 for r in rollouts if not r.get("cached")),
        "rollouts_cached": sum(1 for r in rollouts if r.get("cached")),
        "rollouts_saved": sum(r.get("saved", 0) for r in records
                              if r["event"] == "evaluation_finished"),
        "rollouts_retried": sum(1 for r in rollouts if r.get("attempts", 1) > 1),
        "cost_usd": round(sum(r.get("cost_usd", 0.0) for r in rollouts), 4),
        "finished": any(r["event"] == "campaign_finished" for r in records),
        "stopped": next((r["reason"] for r in reversed(records) if r["event"] == "stopped"),
                        None),
    }


def print_status(run_dir: Path, console: Any = None) -> None:
    from rich.console import Console
    from rich.table import Table

    st = load_status(run_dir)
    c = console or Console(highlight=False)
    b = st["b"]
    t = Table(title=f"{st['name']} ({st['selector']}, B={b})")
    for col in ("round", "champion", "challenger", "champ", "chall", "decision", "change"):
        t.add_column(col)
    t.add_row("0", (st["baseline"] or "")[:10], "", str(st["baseline_successes"]), "",
              "baseline", "")
    for r in st["rounds"]:
        dec = "[green]promoted[/]" if r["promoted"] else (
            "[red]gate[/]" if r["challenger"] is None else "[yellow]rejected[/]")
        chall = "-" if r["challenger_successes"] is None else str(r["challenger_successes"])
        t.add_row(str(r["round"]), r["champion"][:10], (r["challenger"] or "-")[:10],
                  str(r["champion_successes"]), chall, dec, r["summary"][:60])
    c.print(t)
    for h in st["heldout"]:
        c.print(f"held-out {h['node']} {h['commit'][:10]}: {h['successes']}/{h['n']}")
    state = "finished" if st["finished"] else ("stopped: " + st["stopped"] if st["stopped"]
                                               else "in progress (run the spec again to resume)")
    c.print(f"champion {(st['champion'] or '')[:12]}; {st['rollouts_run']} rollouts run "
            f"({st['rollouts_retried']} retried), {st['rollouts_cached']} from the cache, "
            f"{st['rollouts_saved']} saved by early stopping; "
            f"{len(st['rounds'])}/{st['rounds_planned']} rounds; {state}")

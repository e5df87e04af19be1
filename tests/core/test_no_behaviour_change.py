"""No behaviour change (issue 12): campaigns, ``hevo eval`` and ``hevo try`` on the fakes give
the same decisions and numbers as the golden digest in ``data/no_behaviour_change.json``,
generated before the evaluation engine was moved into one module.

The digest keeps what a run decides and measures (each round's decision, every evaluation's
counts, every rollout's outcome and what the agent saw, the held-out nodes, the eval grid's cells,
the try verdict) and drops what legitimately varies: times, paths, and commit ids (a commit's id
depends on its date; each is written as its tree id, which depends on its content only).

The agent is noisy (its draws are the seeding rule's), so a change to how a rollout is seeded
shows in the turn each rollout records; a second, deterministic pair of campaigns shares a
rollout cache.

Regenerate (only for an intended change, said in the commit): ``HEVO_REGEN_GOLDEN=1 pytest -n 0
tests/core/test_no_behaviour_change.py``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from conftest import FakeCampaign
from hevo.core.evaluate import evaluate_grid
from hevo.core.trial import try_case

GOLDEN = Path(__file__).parent / "data" / "no_behaviour_change.json"
REGEN = "HEVO_REGEN_GOLDEN"

Make = Callable[..., FakeCampaign]

#: a noisy agent, an optimizer that regresses now and then, early stopping (round 2 is settled
#: before its last rollouts), held-out nodes and the baseline's held-out reference
NOISY: dict[str, Any] = {
    "name": "nbc-noisy",
    "seed": 3,  # the optimizer's draws: round 1 good (promoted), round 2 a regression
    "agent": {"type": "fake_agent", "noise": 0.004},
    "optimizer": {"type": "fake_opt", "regress_prob": 0.5},
    "rounds": 2,
    "nodes": 2,
    "early_stop": True,
    "heldout_baseline": True,
    # one worker: fewer processes to start (the test's cost), and blocks of one case each
    "executor": {"type": "local", "workers": 1},
}
#: deterministic: the rollout cache is used (a second campaign takes everything from it); the
#: baseline's evaluation alone, to keep the test short
CACHED: dict[str, Any] = {"name": "nbc-cached", "rounds": 0, "heldout": None,
                          "executor": {"type": "local", "workers": 1}}

ROUND_FIELDS = ("index", "champion", "challenger", "attempts", "champion_successes",
                "challenger_successes", "decision", "summary", "saved_rollouts",
                "champion_result", "challenger_result", "extra_cases")
EVAL_FIELDS = ("label", "commit", "case_set", "n", "n_run", "successes", "n_infra", "stop",
               "saved", "ci95")
ROLLOUT_FIELDS = ("label", "case", "success", "exit_reason", "attempts", "cached", "cache_key",
                  "cost_usd", "tokens")


def _turns(record: dict[str, Any]) -> list[str]:
    """What the agent reported seeing (its noisy perception): the seed's trace."""
    return [str(e.get("text")) for e in record.get("timeline", []) if e.get("kind") == "turn"]


def _campaign_digest(c: FakeCampaign, result: Any) -> dict[str, Any]:
    journal = c.journal()
    rounds = []
    for e in journal:
        if e["event"] == "round":
            r = e["round"]
            rounds.append({k: r.get(k) for k in ROUND_FIELDS})
    evaluations = [{"event": e["event"], **{k: e.get(k) for k in EVAL_FIELDS if k in e}}
                   for e in journal if e["event"] in ("evaluation_started", "evaluation_finished")]
    rollouts = []
    for e in journal:
        if e["event"] != "rollout":
            continue
        task, seed = e["case"].rsplit(":", 1)
        rec = json.loads((c.run_dir / "rollouts" / e["label"] / f"{task}__{seed}.json")
                         .read_text())
        rollouts.append({**{k: e.get(k) for k in ROLLOUT_FIELDS}, "turns": _turns(rec)})
    strip = ("seq", "t")
    return {
        "events": [e["event"] for e in journal if e["event"] != "rollout"],
        "rounds": rounds,
        "evaluations": evaluations,
        "selection_blocks": [{k: v for k, v in e.items() if k not in strip}
                             for e in journal if e["event"] == "selection_block"],
        "gates": [{k: e.get(k) for k in ("round", "attempt", "commit", "passed", "failures")}
                  for e in journal if e["event"] == "gate"],
        "heldout": [{k: v for k, v in e.items() if k not in strip}
                    for e in journal if e["event"] == "heldout"],
        "rollouts": rollouts,
        "result": {"champion": result.champion, "baseline": result.baseline,
                   "stopped": result.stopped, "heldout": result.heldout,
                   "decisions": [(r.index, bool(r.decision and r.decision.promote))
                                 for r in result.rounds]},
    }


def _grid_digest(grid: Any) -> dict[str, Any]:
    cells = []
    for cell in grid.cells:
        cdir = grid.out_dir / cell.dir
        per_case = {}
        for p in sorted(cdir.glob("*.json")):
            if p.name == "cell.json":
                continue
            rec = json.loads(p.read_text())
            per_case[f"{rec['case']['task']}:{rec['case']['seed']}"] = {
                "success": rec["success"], "exit_reason": rec["exit_reason"],
                "turns": _turns(rec)}
        cells.append({"harness": cell.harness, "commit": cell.commit, "agent": cell.agent,
                      "agent_type": cell.agent_type, "model": cell.model,
                      "successes": cell.successes, "n": cell.n, "tokens": cell.tokens,
                      "cost_usd": cell.cost_usd, "exits": cell.exits, "cases": per_case})
    return {"case_set": grid.case_set, "n_cases": grid.n_cases,
            "harnesses": [list(h) for h in grid.harnesses], "agents": grid.agents,
            "stopped": grid.stopped, "cells": cells}


def _try_digest(r: Any) -> dict[str, Any]:
    return {"case": r.case.key, "success": r.success, "exit_reason": r.exit_reason.value,
            "harness_commit": r.harness_commit, "label": r.label, "turns": [
                e.text for e in r.timeline if e.kind == "turn"]}


def _by_tree(data: Any, repos: list[FakeCampaign]) -> Any:
    """Every commit id (whole or its 12-character label form) written as its tree id."""
    text = json.dumps(data, sort_keys=True)
    for c in repos:
        for line in c.git("log", "--all", "--format=%H %T").splitlines():
            sha, tree = line.split()
            text = text.replace(sha, f"tree:{tree}")
            text = re.sub(rf"\b{sha[:12]}\b", f"tree:{tree[:12]}", text)
    return json.loads(text)


def test_decisions_and_numbers_are_the_golden_ones(fake_campaign: Make, tmp_path: Path) -> None:
    # ---- hevo run: noisy, with early stopping and held-out nodes
    noisy = fake_campaign(root=tmp_path / "noisy", **NOISY)
    digest: dict[str, Any] = {"noisy": _campaign_digest(noisy, noisy.run())}

    # ---- hevo run twice on one rollout cache: the second campaign runs nothing itself
    cache = {"enabled": True, "dir": str(tmp_path / "cache")}
    first = fake_campaign(root=tmp_path / "cached1", cache=cache, **CACHED)
    digest["cached_first"] = _campaign_digest(first, first.run())
    second = fake_campaign(root=tmp_path / "cached2", cache=cache, **CACHED)
    digest["cached_second"] = _campaign_digest(second, second.run())

    # ---- hevo eval: the noisy campaign's baseline and champion under its own (noisy) agent and
    # a steady one, on the held-out cases
    grid = evaluate_grid(noisy.spec_path, ["baseline", "champion"],
                         ["noisy", "steady={noise: 0.0}"], cases="heldout",
                         out_dir=tmp_path / "eval")
    digest["eval"] = _grid_digest(grid)

    # ---- hevo try: a held-out case on the champion
    champion = f"refs/hevo/{NOISY['name']}/champion"
    tried = try_case(noisy.spec_path, "lift:100", harness_ref=champion, out_dir=tmp_path / "try")
    digest["try"] = _try_digest(tried)

    got = _by_tree(digest, [noisy, first, second])
    for key in ("noisy", "cached_first", "cached_second"):  # workers finish in any order
        got[key]["rollouts"].sort(key=lambda r: (r["label"], r["case"]))
    if os.environ.get(REGEN):
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    want = json.loads(GOLDEN.read_text())
    for key in want:
        assert got.get(key) == want[key], f"{key} differs from the golden digest"
    assert set(got) == set(want)
    # one seeding rule: each command ran the same rollout of the champion on lift:100
    ho = [r for r in got["noisy"]["rollouts"] if r["case"] == "lift:100"
          and r["label"] == "heldout-" + got["noisy"]["result"]["champion"][:17]]
    cell = next(c for c in got["eval"]["cells"] if c["harness"] == "champion"
                and c["agent"] == "noisy")
    assert len(ho) == 1 and ho[0]["turns"] == cell["cases"]["lift:100"]["turns"] \
        == got["try"]["turns"]

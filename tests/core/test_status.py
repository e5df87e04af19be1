"""``hevo status``: counts, intervals and paired comparisons from the journal, old and new."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import FakeCampaign
from hevo.core.stats import PairedCounts, wilson
from hevo.core.status import fmt_result, load_status, print_status

C0, C1, C2 = "0" * 40, "1" * 40, "2" * 40
GATE = {"passed": True, "failures": [], "reasons": [], "changed_paths": [], "tests_output": "",
        "wall_s": 0.0}


def write_run(d: Path, records: list[dict[str, Any]], b: int = 4,
              selector: str = "champion_challenger") -> Path:
    d.mkdir(parents=True, exist_ok=True)
    (d / "spec.json").write_text(json.dumps({"name": "demo", "rounds": 2,
                                             "selector": {"type": selector}}))
    lines = [{"seq": 0, "event": "campaign_started", "baseline": C0, "rounds": 2, "b": b},
             *records]
    (d / "journal.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return d


def rollouts(commit: str, outcomes: str, cases: list[str] | None = None,
             exit_reason: str = "done") -> list[dict[str, Any]]:
    keys = cases or [f"t:{i}" for i in range(len(outcomes))]
    return [{"event": "rollout", "label": f"train-{commit[:12]}", "case": k,
             "success": o == "1", "exit_reason": exit_reason, "attempts": 1}
            for k, o in zip(keys, outcomes, strict=True)]


def old_round(i: int, champ: str, chall: str | None, s: int, s2: int | None, promote: bool,
              saved: int = 0) -> dict[str, Any]:
    """A round as journals before issue 11 wrote it."""
    return {"event": "round", "round": {
        "index": i, "champion": champ, "challenger": chall, "gate": GATE, "attempts": 1,
        "champion_successes": s, "challenger_successes": s2,
        "decision": {"promote": promote, "reason": "because", "statistic": {"delta": 1.0}},
        "summary": "a change", "saved_rollouts": saved}}


def test_an_old_journal_reads_with_counts_and_intervals(tmp_path: Path) -> None:
    recs = [*rollouts(C0, "1100"),
            {"event": "evaluation_finished", "label": f"train-{C0[:12]}", "successes": 2, "n": 4,
             "saved": 0},
            *rollouts(C1, "1110"), old_round(1, C0, C1, 2, 3, True),
            *rollouts(C2, "00", ["t:2", "t:3"]), old_round(2, C1, C2, 3, 0, False, saved=2),
            {"event": "heldout", "node": "final champion", "commit": C1, "successes": 3, "n": 4}]
    st = load_status(write_run(tmp_path / "run", recs))
    r1, r2 = st["rounds"]
    assert r1["champion"] == {"commit": C0, "n": 4, "n_run": 4, "successes": 2, "rate": 0.5,
                              "ci95": wilson(2, 4).as_list(), "n_infra": 0, "stop": "complete"}
    assert r1["challenger"]["successes"] == 3 and r1["challenger"]["n_run"] == 4
    # the early-stopped challenger: 0 of the 2 that ran, of 4 planned, interval over 2
    ch = r2["challenger"]
    assert (ch["n"], ch["n_run"], ch["successes"], ch["stop"]) == (4, 2, 0, "settled")
    assert ch["ci95"] == wilson(0, 2).as_list()
    assert r2["decision"] == {"promote": False, "reason": "because", "statistic": {"delta": 1.0}}
    assert r1["champion_commit"] == C0 and r1["challenger_commit"] == C1
    # paired on the cases both ran: round 2's challenger lost t:2 (C1 solved it), tied t:3
    assert r2["paired"] == PairedCounts(both=0, wins=0, losses=1, neither=1).summary()
    assert st["baseline_result"]["ci95"] == wilson(2, 4).as_list()
    assert st["heldout"] == [{"node": "final champion", "commit": C1, "successes": 3, "n": 4,
                              "n_run": 4, "ci95": wilson(3, 4).as_list()}]


def test_a_new_journal_reads_the_rounds_own_counts(tmp_path: Path) -> None:
    summary = {"label": f"train-{C1[:12]}", "commit": C1, "n": 30, "n_run": 12, "successes": 9,
               "n_infra": 0, "stop": "settled"}
    rnd = old_round(1, C0, C1, 2, 9, False)
    rnd["round"].update(challenger_result=summary, extra_cases=10, champion_result={
        "label": f"train-{C0[:12]}", "commit": C0, "n": 30, "n_run": 30, "successes": 14})
    recs = [{"event": "evaluation_finished", "label": f"train-{C0[:12]}", "successes": 2, "n": 4,
             "n_run": 4}, rnd]
    st = load_status(write_run(tmp_path / "run", recs))
    (r,) = st["rounds"]
    assert (r["challenger"]["n"], r["challenger"]["n_run"], r["challenger"]["successes"]) == \
        (30, 12, 9)
    assert r["champion"]["n"] == 30 and r["champion"]["successes"] == 14
    assert r["extra_cases"] == 10 and r["paired"] is None  # no rollout records in this journal
    assert fmt_result(r["challenger"]).startswith("9/12 of 30 run (")


def test_infra_errors_count_in_no_rate(tmp_path: Path) -> None:
    recs = [*rollouts(C0, "10"), *rollouts(C0, "0", ["t:2"], exit_reason="infra_error"),
            {"event": "evaluation_finished", "label": f"train-{C0[:12]}", "successes": 1, "n": 3,
             "n_run": 2, "n_infra": 1}]
    st = load_status(write_run(tmp_path / "run", recs, b=3))
    assert st["baseline_result"]["n"] == 3 and st["baseline_result"]["n_run"] == 2
    assert st["rollouts_infra_error"] == 1


def test_status_table_shows_intervals(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                      ) -> None:
    recs = [{"event": "evaluation_finished", "label": f"train-{C0[:12]}", "successes": 2,
             "n": 4}, *rollouts(C2, "00", ["t:2", "t:3"]), old_round(1, C0, C2, 2, 0, False, 2)]
    run = write_run(tmp_path / "run", recs)
    from rich.console import Console

    print_status(run, Console(width=200, highlight=False))
    out = capsys.readouterr().out
    assert "2/4 (15-85%)" in out  # Wilson 95% of 2/4
    assert "0/2 of 4 run (0-66%)" in out
    assert "95% Wilson intervals" in out


def test_status_of_an_early_stopped_campaign(fake_campaign: Callable[..., FakeCampaign],
                                             hevo_cli: Any) -> None:
    """The fakes' round 2 stops early: the JSON says n_run < n, and every rate has an
    interval."""
    c = fake_campaign(rounds=2, early_stop=True, executor={"type": "local", "workers": 1})
    c.run()
    res = hevo_cli("status", c.run_dir, "--json")
    assert res.returncode == 0, res.stderr
    st = json.loads(res.stdout)
    r1, r2 = st["rounds"]
    assert r1["challenger"]["n_run"] == r1["challenger"]["n"] == 4
    assert r2["challenger"]["n"] == 4 and r2["challenger"]["n_run"] < 4
    for r in (r1, r2):
        for side in ("champion", "challenger"):
            x = r[side]
            assert set(x) >= {"n", "n_run", "successes", "ci95"}
            lo, hi = x["ci95"]
            assert 0 <= lo <= x["successes"] / x["n_run"] <= hi <= 1
        assert "promote" in r["decision"] and "statistic" in r["decision"]
    assert all("ci95" in h for h in st["heldout"])

"""RunState.replay: the typed state of a run from its journal, on a real campaign of the fakes,
on older journals, and the errors for what this hevo cannot read."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from conftest import BASE_SPEC, FAKE_HARNESS, merge
from hevo.core.events import (
    SCHEMA_KEY,
    SCHEMA_VERSION,
    EvaluationFinished,
    GateChecked,
    JournalError,
    RolloutFinished,
    RoundDecided,
    check_schema,
    parse_event,
    read_events,
    read_spec,
    validate_new,
    versioned_spec,
)
from hevo.core.journal import Journal
from hevo.core.models import RejectedEntry, Round
from hevo.core.runstate import RunState, label_of
from hevo.core.status import load_status

C0, C1, C2 = "0" * 40, "1" * 40, "2" * 40


@pytest.fixture(scope="module")
def real_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any, Any]:
    """A finished campaign on the fakes (3 rounds, early stopping on: promotions, rejections,
    a partial evaluation), and the Campaign object that ran it."""
    from hevo.core.campaign import Campaign
    from hevo.core.harness import init_harness
    from hevo.core.plugins import reset_registry
    from hevo.core.spec import load_spec

    root = tmp_path_factory.mktemp("real")
    init_harness(root / "harness", str(FAKE_HARNESS))
    raw = merge(BASE_SPEC, {"rounds": 3, "early_stop": True})
    import yaml

    (root / "spec.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HEVO_PLUGINS", "hevo.testing.plugin")
        mp.setenv("HEVO_DISABLE_PLUGIN_AUTOLOAD", "1")
        reset_registry()
        camp = Campaign(load_spec(root / "spec.yaml"))
        result = camp.run()
        reset_registry()
    return root / "run", camp, result


def test_replay_of_a_real_campaign(real_run: tuple[Path, Any, Any]) -> None:
    run, camp, result = real_run
    raw = [json.loads(x) for x in (run / "journal.jsonl").read_text().splitlines()]
    st = RunState.load(run)
    assert len(st.events) == len(raw) and [e.seq for e in st.events] == [r["seq"] for r in raw]
    # every record the campaign wrote passes the writers' own (strict) check again
    for r in raw:
        validate_new(r)
    assert st.is_finished and st.stopped is None
    assert st.baseline == result.baseline and st.champion == result.champion
    assert st.round_models() == result.rounds == camp._rounds
    assert st.last_round == 3 and not st.pending_rounds()
    hist = st.champion_history()
    assert hist[0] == (0, result.baseline)
    assert [c for _, c in hist[1:]] == [r.challenger for r in result.rounds
                                        if r.decision and r.decision.promote]
    # what resume reads today, from the same journal
    assert st.rejected_log() == camp._rejected_log()
    assert st.spent_usd == pytest.approx(camp.spent_usd())
    costs = st.rollout_costs()
    assert st.mean_rollout_usd == pytest.approx(sum(costs) / len(costs))
    for t in (1, 2, 3):
        rs = st.round_states[t]
        assert [g.attempt for g in rs.gates] == [p.attempt for p in rs.proposals]
        assert rs.passed is not None and rs.record is not None
        assert rs.passed.commit == rs.record.challenger
        assert rs.selection, "a decision's blocks are journaled"
    # per-case outcomes agree with the rollout records
    for label, ev in st.evaluations.items():
        assert ev.commit and label == label_of(ev.commit, ev.which)
        for case, r in ev.rollouts.items():
            task, seed = case.rsplit(":", 1)
            rec = json.loads((run / "rollouts" / label / f"{task}__{seed}.json").read_text())
            assert rec["success"] == r.success == ev.outcomes()[case]
    partial = [e for e in st.of(EvaluationFinished) if e.stop == "settled"]
    assert partial, "early stopping saved nothing: the fixture no longer covers it"
    for e in partial:
        assert e.n_run is not None and e.n_run < e.n and e.ran == e.n_run
    (h,) = st.heldout
    assert h.node == "final champion" and h.commit == result.champion
    assert st.heldout_of(result.champion) == h
    heldout_ev = st.evaluation(label_of(result.champion, "heldout"))
    assert heldout_ev.finished is not None and heldout_ev.finished.successes == h.successes
    # the journal's live state is the same fold
    j = Journal(run / "journal.jsonl")
    assert j.state.events == st.events
    j.close()


def test_every_prefix_replays(real_run: tuple[Path, Any, Any]) -> None:
    """A journal cut anywhere (a kill) is a state: the round in progress shows as pending."""
    run, _, _ = real_run
    events = read_events(run / "journal.jsonl")
    last = 0
    for k in range(len(events) + 1):
        st = RunState.replay(events[:k])
        assert st.last_round >= last
        last = st.last_round
    cut = next(i for i, e in enumerate(events) if isinstance(e, GateChecked) and e.round == 2)
    st = RunState.replay(events[:cut + 3])
    assert st.last_round == 1 and [r.index for r in st.pending_rounds()] == [2]
    assert not st.is_finished


def test_status_of_a_real_campaign_reads_the_state(real_run: tuple[Path, Any, Any]) -> None:
    run, _, result = real_run
    s = load_status(run)
    assert s["champion"] == result.champion and s["finished"]
    assert [r["round"] for r in s["rounds"]] == [1, 2, 3]
    assert s["rollouts_run"] == len(RunState.load(run).of(RolloutFinished))


# --------------------------------------------------------------------------- versions


def _copy(run: Path, dest: Path) -> Path:
    import shutil

    shutil.copytree(run, dest, ignore=shutil.ignore_patterns("report", "rollouts", "trees"))
    return dest


def test_a_run_without_a_schema_version_is_version_1(real_run: tuple[Path, Any, Any],
                                                     tmp_path: Path) -> None:
    run = _copy(real_run[0], tmp_path / "run")
    spec = json.loads((run / "spec.json").read_text())
    spec.pop(SCHEMA_KEY, None)
    (run / "spec.json").write_text(json.dumps(spec))
    assert check_schema(run) == 1
    before = load_status(run)
    # a new run's spec.json: the same spec, with the version; read back without it
    (run / "spec.json").write_text(json.dumps(versioned_spec(spec), indent=2))
    assert json.loads((run / "spec.json").read_text())[SCHEMA_KEY] == SCHEMA_VERSION
    assert read_spec(run) == spec
    after = load_status(run)
    assert before == after


def test_a_newer_schema_is_a_clear_error(real_run: tuple[Path, Any, Any], tmp_path: Path,
                                         hevo_cli: Any) -> None:
    run = _copy(real_run[0], tmp_path / "run")
    spec = json.loads((run / "spec.json").read_text())
    (run / "spec.json").write_text(json.dumps({**spec, SCHEMA_KEY: SCHEMA_VERSION + 1}))
    says = (f"written by a newer hevo (run directory schema {SCHEMA_VERSION + 1}; this hevo "
            f"reads up to {SCHEMA_VERSION}); fix: upgrade hevo")
    for read in (RunState.load, load_status, read_spec, Journal):
        with pytest.raises(JournalError, match=f"^{run}.*" + _re(says)):
            read(run / "journal.jsonl" if read is Journal else run)
    res = hevo_cli("status", run)
    assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr
    (run / "spec.json").write_text(json.dumps({**spec, SCHEMA_KEY: "2"}))
    with pytest.raises(JournalError, match="schema_version '2' is not a version number"):
        RunState.load(run)


def _re(text: str) -> str:
    import re

    return re.escape(text)


# --------------------------------------------------------------------------- older journals


def _write(run: Path, records: list[dict[str, Any]], tail: str = "") -> Path:
    run.mkdir(parents=True, exist_ok=True)
    (run / "spec.json").write_text(json.dumps({"name": "old", "rounds": 1}))
    (run / "journal.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records) + tail)
    return run


def test_an_old_journal_replays_with_defaults(tmp_path: Path) -> None:
    """Records of an older writer (no seq or t, no n_run, no cost, a round without its
    summaries) read, their absent fields at their defaults."""
    gate = {"passed": True, "failures": [], "reasons": []}
    recs = [
        {"event": "campaign_started", "baseline": C0, "rounds": 1, "b": 2},
        {"event": "rollout", "label": label_of(C0), "case": "t:0", "success": True,
         "exit_reason": "done", "attempts": 1},
        {"event": "rollout", "label": label_of(C0), "case": "t:1", "success": False,
         "exit_reason": "infra_error", "attempts": 3},
        {"event": "rollout", "label": label_of(C0), "case": "t:1", "success": False,
         "exit_reason": "done", "attempts": 1},
        {"event": "evaluation_finished", "label": label_of(C0), "successes": 1, "n": 2},
        {"event": "proposal", "round": 1, "attempt": 1, "commit": C1, "message": "m",
         "usage": {}},
        {"event": "gate", "round": 1, "attempt": 1, "commit": None, "passed": False,
         "failures": ["no_commit"], "reasons": ["no commit"]},
        {"event": "gate", "round": 1, "attempt": 2, "commit": C1, "passed": True,
         "failures": [], "reasons": [], "summary": "s", "result": gate},
        {"event": "round", "round": {"index": 1, "champion": C0, "challenger": C1,
                                     "gate": gate, "attempts": 1, "champion_successes": 1,
                                     "challenger_successes": 2,
                                     "decision": {"promote": True, "reason": "better"}}},
        {"event": "campaign_finished", "champion": C1, "baseline": C0, "rounds": 1},
    ]
    st = RunState.load(_write(tmp_path / "run", recs))
    ev = st.evaluation(label_of(C0))
    assert ev.outcomes() == {"t:0": True, "t:1": False}  # the re-run replaced the infra error
    assert ev.finished is not None and ev.finished.ran == 2 and ev.planned is None
    assert st.champion == C1 and st.is_finished and st.spent_usd == 0.0
    assert st.mean_rollout_usd == 0.0 and RunState().mean_rollout_usd == 0.0
    (rnd,) = st.rounds
    assert rnd.round.promoted and rnd.round.saved_rollouts == 0 and rnd.timings == {}
    assert isinstance(rnd.round.to_round(), Round)
    assert st.rejected_log() == (RejectedEntry(round=1, commit=None, summary="",
                                               reason="gate: no commit"),)
    assert st.round_states[1].passed == st.of(GateChecked)[1]
    assert all(e.seq is None and e.t is None for e in st.events)


def test_a_torn_last_line_is_left_out_and_an_unknown_event_is_named(tmp_path: Path) -> None:
    recs = [{"seq": 0, "t": 1.0, "event": "campaign_started", "baseline": C0, "rounds": 1,
             "b": 2}]
    run = _write(tmp_path / "torn", recs, tail='{"seq": 1, "t": 2.0, "event": "rol')
    assert len(RunState.load(run).events) == 1
    bad = _write(tmp_path / "unknown", [*recs, {"seq": 1, "event": "teleport", "to": "mars"}])
    with pytest.raises(JournalError, match=r"journal.jsonl:2: unknown event 'teleport'; "
                       "known events: campaign_finished, campaign_started"):
        RunState.load(bad)
    with pytest.raises(JournalError, match="unknown event 'teleport'"):
        load_status(bad)
    field = _write(tmp_path / "field", [*recs, {"seq": 1, "event": "rollout", "label": "x",
                                                "case": "t:0", "success": "maybe"}])
    with pytest.raises(JournalError, match=r"journal.jsonl:2: event 'rollout': field "
                       "'success': Input should be a valid boolean"):
        RunState.load(field)
    extra = _write(tmp_path / "extra", [*recs, {"seq": 1, "event": "stopped", "reason": "x",
                                                "why": "forged"}])
    with pytest.raises(JournalError, match="event 'stopped': unknown field 'why'"):
        RunState.load(extra)


def test_parse_event_gives_the_model_of_its_name() -> None:
    e = parse_event({"event": "round", "round": {"index": 2, "champion": C0}, "timings": {
        "total_s": 1.5}})
    assert isinstance(e, RoundDecided) and e.round.index == 2 and e.timings == {"total_s": 1.5}
    with pytest.raises(JournalError, match="not a JSON object"):
        parse_event([1, 2])
    with pytest.raises(JournalError, match="unknown event None"):
        parse_event({"no": "event"})


def test_status_of_an_old_journal(tmp_path: Path) -> None:
    """A run written before the typed journal (no schema_version) reads."""
    recs = [{"event": "campaign_started", "baseline": C0, "rounds": 1, "b": 2},
            {"event": "evaluation_finished", "label": label_of(C0), "successes": 1, "n": 2}]
    st = load_status(_write(tmp_path / "run", recs))
    assert st["baseline_successes"] == 1 and st["baseline_result"]["n_run"] == 2
    assert st["rounds"] == [] and not st["finished"]

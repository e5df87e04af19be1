"""End-to-end campaigns on the fakes: the loop, its journal, reuse of the champion's evaluation,
the selectors' behaviour, held-out nodes, early stopping, the rollout cache, and resuming a run
that was killed with SIGKILL."""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import FakeCampaign
from hevo.core import ResumeError, Round
from hevo.core.campaign import stable_seed

Make = Callable[..., FakeCampaign]


def decisions(result: Any) -> list[tuple[int, bool, int, int | None]]:
    return [(r.index, bool(r.decision and r.decision.promote), r.champion_successes,
             r.challenger_successes) for r in result.rounds]


# --------------------------------------------------------------------------- one campaign


def test_campaign_runs_to_the_end(fake_campaign: Make) -> None:
    c = fake_campaign(rounds=3)
    result = c.run()
    # 0.02 -> 0.01 lifts the two `lift` cases (2 > 0, promoted); 0.01 -> 0.0 ties (kept), twice
    assert decisions(result) == [(1, True, 0, 2), (2, False, 2, 2), (3, False, 2, 2)]
    assert result.stopped is None
    r1, r2, r3 = result.rounds
    assert result.champion == r1.challenger
    assert r2.champion == r3.champion == r1.challenger  # the champion stayed after round 1
    assert r2.decision is not None and "tie at 2/4" in r2.decision.reason
    assert result.heldout == [{"node": "final champion", "commit": result.champion,
                               "successes": 2, "n": 2}]
    refs = c.git("for-each-ref", "--format=%(refname)", "refs/hevo/fake-demo/")
    assert set(refs.splitlines()) >= {
        "refs/hevo/fake-demo/baseline", "refs/hevo/fake-demo/champion",
        "refs/hevo/fake-demo/challenger/r001", "refs/hevo/fake-demo/challenger/r002",
        "refs/hevo/fake-demo/rejected/r002", "refs/hevo/fake-demo/rejected/r003"}
    assert c.git("rev-parse", "refs/hevo/fake-demo/champion") == result.champion
    assert c.git("rev-parse", "refs/hevo/fake-demo/baseline") == result.baseline
    assert not (c.run_dir / "worktrees").exists()


def test_journal(fake_campaign: Make) -> None:
    c = fake_campaign(rounds=2)
    c.run()
    journal = c.journal()
    assert [r["seq"] for r in journal] == list(range(len(journal)))
    kinds = [r["event"] for r in journal if r["event"] != "rollout"]
    assert kinds == [
        "campaign_started", "evaluation_started", "evaluation_finished",    # baseline
        "proposal", "gate", "evaluation_started", "selection_block",           # round 1
        "evaluation_finished", "round",
        "proposal", "gate", "evaluation_started", "selection_block",           # round 2
        "evaluation_finished", "round",
        "evaluation_started", "evaluation_finished", "heldout",             # held-out
        "campaign_finished"]
    started = journal[0]
    assert started["b"] == 4 and started["rounds"] == 2
    assert started["baseline"] == c.git("rev-parse", "main")
    for r in c.events("round"):
        Round.model_validate(r["round"])  # round records are whole models
    # every rollout has its record, and the journal line agrees with it
    for e in c.events("rollout"):
        task, seed = e["case"].rsplit(":", 1)
        rec = json.loads((c.run_dir / "rollouts" / e["label"] / f"{task}__{seed}.json")
                         .read_text())
        assert rec["success"] == e["success"] and rec["case"] == {"task": task,
                                                                  "seed": int(seed)}
    assert json.loads((c.run_dir / "spec.json").read_text())["name"] == "fake-demo"


def _fixed_dates(monkeypatch: pytest.MonkeyPatch) -> None:
    # the fake optimizer's commits then depend on their content alone
    monkeypatch.setenv("GIT_AUTHOR_DATE", "2026-01-01T00:00:00Z")
    monkeypatch.setenv("GIT_COMMITTER_DATE", "2026-01-01T00:00:00Z")


def test_champion_evaluation_is_reused(fake_campaign: Make,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    _fixed_dates(monkeypatch)
    c = fake_campaign(rounds=3, selector={"type": "unconditional"})
    result = c.run()
    b, t, h = 4, 3, 2
    # the baseline once, each challenger once (promoted, its evaluation is the next round's
    # champion evaluation), the held-out set once
    assert len(c.events("rollout")) == b + t * b + h
    labels = [e["label"] for e in c.events("evaluation_started")]
    assert len(labels) == len(set(labels)) == 1 + t + 1
    per_label = Counter(e["label"] for e in c.events("rollout"))
    assert sorted(per_label.values()) == [h] + [b] * (1 + t)
    # each round's evidence is the champion's evaluation of that round: round 2 and 3 read the
    # promoted challenger's rollouts, run once in round 1
    for rnd in result.rounds:
        m = json.loads((c.run_dir / "rounds" / f"r{rnd.index:03d}" / "evidence" /
                        "manifest.json").read_text())
        assert m["harness_commit"] == rnd.champion and m["n"] == b
        assert m["successes"] == rnd.champion_successes


def test_the_same_challenger_twice_is_evaluated_once(fake_campaign: Make,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    _fixed_dates(monkeypatch)
    c = fake_campaign(rounds=3)
    result = c.run()
    r1, r2, r3 = result.rounds
    # rounds 2 and 3 propose the same change on the same champion: the same commit, whose
    # rollouts are loaded, not run again
    assert r2.challenger == r3.challenger != r1.challenger
    assert len(c.events("rollout")) == 4 + 2 * 4 + 2
    assert decisions(result) == [(1, True, 0, 2), (2, False, 2, 2), (3, False, 2, 2)]
    assert c.git("rev-parse", "refs/hevo/fake-demo/attempts/r003-a1") == r3.challenger


def test_unconditional_follows_every_challenger(fake_campaign: Make, tmp_path: Path) -> None:
    cc = fake_campaign(root=tmp_path / "cc", rounds=3).run()
    c = fake_campaign(root=tmp_path / "unc", rounds=3, selector={"type": "unconditional"})
    un = c.run()
    assert [p for _, p, _, _ in decisions(un)] == [True, True, True]
    assert [p for _, p, _, _ in decisions(cc)] == [True, False, False]
    # unconditional: one linear chain of commits; champion-challenger: rounds 2 and 3 branch
    # from the round-1 champion
    chain = [r.challenger for r in un.rounds]
    assert [r.champion for r in un.rounds] == [un.baseline, *chain[:-1]]
    assert un.champion == chain[-1]
    assert c.git("rev-list", "--count", un.champion) == "4"
    assert [r.champion for r in cc.rounds] == [cc.baseline, cc.rounds[0].challenger,
                                               cc.rounds[0].challenger]


def test_heldout_nodes_and_their_isolation(fake_campaign: Make,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    _fixed_dates(monkeypatch)
    c = fake_campaign(rounds=3, nodes=3, selector={"type": "unconditional"})
    result = c.run()
    nodes = [h["node"] for h in result.heldout]
    # the final champion (round 3's challenger) and the two other challengers
    assert nodes == ["final champion", "r1 promoted", "r2 promoted"]
    assert [h["commit"] for h in result.heldout] == [
        result.champion, result.rounds[0].challenger, result.rounds[1].challenger]
    assert [h["node"] for h in c.events("heldout")] == nodes
    # the held-out cases never reach the optimizer: no evidence manifest names them
    heldout_keys = {"lift:100", "lift:101"}
    for m in (c.run_dir / "rounds").glob("*/evidence/manifest.json"):
        data = json.loads(m.read_text())
        assert data["case_set"] == "train"
        assert not heldout_keys & {x["case"] for x in data["cases"]}
    # ...and are evaluated after the last round
    seqs = {r["event"]: r["seq"] for r in c.journal()}
    first_heldout = min(r["seq"] for r in c.events("evaluation_started")
                        if r["case_set"] == "heldout")
    assert first_heldout > max(r["seq"] for r in c.events("round")) and seqs


def test_a_commit_is_one_heldout_node(fake_campaign: Make,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    _fixed_dates(monkeypatch)
    c = fake_campaign(rounds=3, nodes=3)  # rounds 2 and 3 propose the same commit
    result = c.run()
    assert [h["node"] for h in result.heldout] == ["final champion", "r2 rejected"]
    assert len({h["commit"] for h in result.heldout}) == 2


def test_nodes_is_mutable_on_resume(fake_campaign: Make) -> None:
    c = fake_campaign(rounds=2, nodes=1)
    c.run()
    before = len(c.events("rollout"))
    c.rewrite(nodes=2)
    result = c.run()
    assert len(result.heldout) == 2
    new = c.events("rollout")[before:]
    assert len(new) == 2 and all(e["label"].startswith("heldout-") for e in new)


def test_finished_run_is_not_run_again(fake_campaign: Make) -> None:
    c = fake_campaign(rounds=1)
    first = c.run()
    n = len(c.journal())
    again = c.run()
    assert decisions(again) == decisions(first) and again.champion == first.champion
    assert not {r["event"] for r in c.journal()[n:]} & {"rollout", "proposal", "gate", "round"}


# --------------------------------------------------------------------------- refusing


def test_changed_spec_is_refused_with_the_diff(fake_campaign: Make, hevo_cli: Any) -> None:
    c = fake_campaign(rounds=1)
    c.run()
    c.rewrite(rounds=2, selector={"type": "paired_test", "alpha": 0.1}, seed=7)
    with pytest.raises(ResumeError) as e:
        c.run()
    msg = str(e.value)
    assert "changing the spec of an existing run is refused" in msg
    assert "rounds: 1 -> 2" in msg and "seed: 1 -> 7" in msg
    assert 'selector.type: "champion_challenger" -> "paired_test"' in msg
    assert "selector.alpha: added (0.1)" in msg
    assert "fix: restore the spec, or set a new results_dir" in msg
    res = hevo_cli("run", c.spec_path)
    assert res.returncode == 2 and "rounds: 1 -> 2" in res.stderr
    assert "Traceback" not in res.stderr


def test_concurrent_run_is_refused(fake_campaign: Make, hevo_cli: Any) -> None:
    c = fake_campaign(rounds=1)
    c.run_dir.mkdir(parents=True)
    with open(c.run_dir / ".lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running `hevo run` holds it
        with pytest.raises(ResumeError, match="in use by another hevo process"):
            c.run()
        res = hevo_cli("run", c.spec_path)
        assert res.returncode == 2 and "in use by another hevo process" in res.stderr
    assert not c.events("rollout")  # the refused runs did nothing


# --------------------------------------------------------------------------- early stop, cache


def test_early_stop_saves_rollouts_and_keeps_decisions(fake_campaign: Make, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    _fixed_dates(monkeypatch)
    full = fake_campaign(root=tmp_path / "full", rounds=2).run()
    c = fake_campaign(root=tmp_path / "early", rounds=2, early_stop=True)
    early = c.run()
    assert decisions(early)[0] == decisions(full)[0]
    assert [p for _, p, _, _ in decisions(early)] == [p for _, p, _, _ in decisions(full)]
    # round 1 is promoted: a promoted challenger's evaluation is always complete. Round 2 runs
    # the champion's two failures first (lift_high), fails them, and cannot beat 2/4 any more.
    assert [r.saved_rollouts for r in early.rounds] == [0, 2]
    r2 = early.rounds[1]
    assert r2.decision is not None and "settled early: 2 rollouts not run" in r2.decision.reason
    ran = [e["case"] for e in c.events("rollout") if e["label"] == f"train-{r2.challenger[:12]}"]
    assert sorted(ran) == ["lift_high:0", "lift_high:1"]
    assert len(c.events("rollout")) == 4 + 2 * 4 + 2 - 2
    assert c.events("evaluation_finished")[2]["saved"] == 2


def test_rollout_cache_is_shared_and_only_for_deterministic_agents(fake_campaign: Make,
                                                                   tmp_path: Path) -> None:
    cache = str(tmp_path / "cache")
    a = fake_campaign(root=tmp_path / "a", rounds=1, cache={"enabled": True, "dir": cache})
    ra = a.run()
    assert not any(e["cached"] for e in a.events("rollout"))
    b = fake_campaign(root=tmp_path / "b", rounds=1, cache={"enabled": True, "dir": cache})
    rb = b.run()
    assert decisions(rb) == decisions(ra)
    # same harness trees, same cases, same settings: everything comes from the cache
    assert all(e["cached"] for e in b.events("rollout"))
    noisy = fake_campaign(root=tmp_path / "n", rounds=1, agent={"type": "fake_agent",
                                                                "noise": 0.001},
                          cache={"enabled": True, "dir": cache})
    noisy.run()
    assert not any(e["cached"] for e in noisy.events("rollout"))


# --------------------------------------------------------------------------- kill -9 and resume


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _hevo_run_cmd() -> list[str]:
    import sys

    return [str(Path(sys.executable).with_name("hevo")), "run"]


@pytest.mark.slow
def test_resume_after_kill_9(fake_campaign: Make, tmp_path: Path) -> None:
    trace = tmp_path / "trace.jsonl"
    c = fake_campaign(root=tmp_path / "killed", rounds=2,
                      agent={"type": "fake_agent", "noise": 0.0, "delay_s": 0.08,
                             "trace_file": str(trace)})
    journal = c.run_dir / "journal.jsonl"
    with open(tmp_path / "killed.log", "w") as log:
        proc = subprocess.Popen([*_hevo_run_cmd(), str(c.spec_path)], stdout=log,
                                stderr=subprocess.STDOUT, env={**os.environ, "COLUMNS": "200"})
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if journal.exists() and journal.read_text().count('"event":"rollout"') >= 6:
                break  # into round 1's challenger evaluation
            time.sleep(0.02)
        assert proc.poll() is None, "the campaign ended before it could be killed"
        workers = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    for _ in range(100):  # orphaned workers end themselves (they watch their parent)
        if not any(_alive(w) for w in workers):
            break
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "workers outlived their killed driver"

    lines = journal.read_text().splitlines()
    for line in lines:
        json.loads(line)  # one write per record: SIGKILL leaves no torn line
    finished = {(p.parent.name, json.loads(p.read_text())["case"]["task"] + ":" +
                 str(json.loads(p.read_text())["case"]["seed"]))
                for p in (c.run_dir / "rollouts").glob("*/*.json")}
    assert len(finished) >= 6

    resumed = subprocess.run([*_hevo_run_cmd(), str(c.spec_path)], capture_output=True,
                             text=True, timeout=300, env={**os.environ, "COLUMNS": "200"})
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "resuming" in resumed.stdout

    # no finished rollout ran twice: each one's agent run appears once in the trace
    runs = Counter((t["case"], t["seed"]) for t in map(json.loads, trace.read_text()
                                                        .splitlines()))
    spec = c.load()
    from hevo.core.harness import HarnessRepo

    repo = HarnessRepo(c.harness, spec.name)
    for label, case in finished:
        which, short = label.split("-", 1)
        seed = stable_seed(spec.seed, which, repo.tree(repo.resolve(short)), case)
        assert runs[(case, seed)] == 1, f"{label} {case} ran {runs[(case, seed)]} times"
    # the journal is whole, in order, and names each rollout once
    records = c.journal()
    assert [r["seq"] for r in records] == list(range(len(records)))
    keys = [(r["label"], r["case"]) for r in records if r["event"] == "rollout"]
    assert len(keys) == len(set(keys))
    assert records[-1]["event"] == "campaign_finished"

    # the same decisions as a run that was never interrupted
    clean = fake_campaign(root=tmp_path / "clean", rounds=2).run()
    status = json.loads(subprocess.run(
        [str(Path(_hevo_run_cmd()[0])), "status", str(c.run_dir), "--json"],
        capture_output=True, text=True, check=True).stdout)
    assert [(r["round"], r["promoted"], r["champion_successes"], r["challenger_successes"])
            for r in status["rounds"]] == [(i, p, s, s2) for i, p, s, s2 in decisions(clean)]
    assert [(h["node"], h["successes"]) for h in status["heldout"]] == [
        (h["node"], h["successes"]) for h in clean.heldout]


def test_the_baseline_is_evaluated_on_the_heldout_cases_as_a_reference(fake_campaign: Make) -> None:
    c = fake_campaign(rounds=1, heldout_baseline=True)
    result = c.run()
    nodes = {h["node"]: h for h in result.heldout}
    assert nodes["baseline"]["commit"] == result.baseline
    assert nodes["final champion"]["commit"] == result.champion != result.baseline

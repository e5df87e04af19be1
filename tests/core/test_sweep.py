"""``hevo sweep`` and ``hevo report SWEEP_DIR``: the plan, the statistics, reading old and new
journals, and a real sweep on the fakes killed with SIGKILL, resumed, and its aggregates checked
against the campaigns' own journals."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import FakeCampaign
from hevo.core import ResumeError, SpecError
from hevo.core.sweep import (
    Sweep,
    _series_of,
    _spec_value,
    _unset,
    mean_interval,
    parse_axes,
    pearson,
    plan,
    read_campaign,
    split_values,
    t_quantile,
)

Make = Callable[..., FakeCampaign]


# --------------------------------------------------------------------------- the plan


def test_values_split_on_top_level_commas() -> None:
    assert split_values("5,10, 20") == ["5", "10", "20"]
    assert split_values("[lift, stack],[lift]") == ["[lift, stack]", "[lift]"]
    assert split_values("{type: a, x: 1},'b,c'") == ["{type: a, x: 1}", "'b,c'"]
    assert parse_axes(["B=5,20", "selector.type=a,b"]) == [("B", ["5", "20"]),
                                                            ("selector.type", ["a", "b"])]
    for bad, expect in ((["B"], "not KEY=V1,V2"), (["B=1", "B=2"], "B: set twice"),
                        (["B=1,1"], "listed twice")):
        with pytest.raises(SpecError) as e:
            parse_axes(bad)
        assert expect in str(e.value)


def test_plan_is_the_cross_product_with_own_names_dirs_and_seeds(fake_campaign: Make,
                                                                 tmp_path: Path) -> None:
    c = fake_campaign()
    axes = parse_axes(["selector.type=champion_challenger,unconditional", "B=2,4"])
    got = plan(c.spec_path, axes, 2, tmp_path / "sw")
    assert len(got) == 8
    assert len({p.name for p in got}) == 8 and len({p.results_dir for p in got}) == 8
    first = got[0]
    assert first.name == "fake-demo--B2--selector.type-champion_challenger--r0"
    assert first.results_dir == (tmp_path / "sw" / "B2--selector.type-champion_challenger" / "r0")
    assert first.cell == {"selector.type": "champion_challenger", "B": 2}
    assert [p.seed for p in got] == [1, 2] * 4  # the spec's seed (1) + the repeat index
    assert first.command(c.spec_path)[:3] == ["hevo", "run", str(c.spec_path)]
    with pytest.raises(SpecError) as e:
        plan(c.spec_path, parse_axes(["selectr.type=a"]), 1, tmp_path / "x")
    assert "Did you mean 'selector'?" in str(e.value)


def test_a_sweep_dir_of_another_spec_or_a_changed_spec_is_refused(fake_campaign: Make,
                                                                  tmp_path: Path) -> None:
    c = fake_campaign(root=tmp_path / "a", rounds=0)
    sw = tmp_path / "sw"
    assert Sweep(c.spec_path, ["B=2"], 1, sweep_dir=sw, say=lambda _: None).run() == 0
    other = fake_campaign(root=tmp_path / "b", rounds=0)
    with pytest.raises(ResumeError, match="holds a sweep of"):
        Sweep(other.spec_path, ["B=2"], 1, sweep_dir=sw, say=lambda _: None).run()
    c.rewrite(rollout={"time_limit_s": 30})
    with pytest.raises(ResumeError, match=r"differs in: rollout"):
        Sweep(c.spec_path, ["B=2"], 1, sweep_dir=sw, say=lambda _: None).run()
    # the executor may change between runs of a campaign: not a different campaign
    c.rewrite(rollout={"time_limit_s": 60}, executor={"type": "local", "workers": 1})
    lines: list[str] = []
    assert Sweep(c.spec_path, ["B=2"], 1, sweep_dir=sw, say=lines.append).run() == 0
    assert "1 finished, 0 to run" in lines[0]
    # `hevo report` on the sweep directory aggregates it (rounds 0: figures all the same);
    # a sweep directory is reported alone
    from hevo.core.cli import main

    assert main(["report", str(sw)]) == 0
    for name in ("sweep.md", "sweep.json", "heldout_vs_b.png", "train_vs_heldout.png",
                 "trajectories.png"):
        assert (sw / "report" / name).is_file()
    assert main(["report", str(sw), str(c.run_dir)]) == 2


# --------------------------------------------------------------------------- statistics


def test_figure_labels_leave_out_b_and_the_axes_every_cell_shares() -> None:
    cell = {"B": 5, "selector.type": "unconditional", "rounds": 10}
    assert _series_of(cell, {"constant": {"rounds": 10}}) == "selector=unconditional"
    assert _series_of(cell, {}) == "selector=unconditional, rounds=10"
    assert _series_of({"B": 5}, {}) == "all"
    # an axis is named by its last part unless another ends the same
    two = {"train.seeds.count": 3, "heldout.seeds.count": 5, "optimizer.step_scale": 2.0}
    assert _series_of(two, {}) == ("train.seeds.count=3, heldout.seeds.count=5, "
                                   "step_scale=2.0")


def test_an_axis_a_merged_cell_does_not_set_is_named_by_the_spec_s_value(tmp_path: Path
                                                                          ) -> None:
    """Sweeps reported together where one set an axis the other left to the spec: the other's
    cells show the value their campaigns ran with, not a blank."""
    (tmp_path / "spec.json").write_text(json.dumps(
        {"optimizer": {"type": "mutate", "expected_direction_prob": 0.35}}))
    assert _spec_value(tmp_path, "optimizer.expected_direction_prob") == 0.35
    assert _spec_value(tmp_path, "optimizer.harm_scale") is None  # the plugin's default
    assert _spec_value(tmp_path / "nowhere", "optimizer.type") is None
    agg = {"constant": {}, "spec_values": {"optimizer.expected_direction_prob": 0.35,
                                           "optimizer.harm_scale": None}}
    cell = {"B": 20, "selector.type": "unconditional"}
    assert _series_of(cell, agg) == ("selector=unconditional, expected_direction_prob=0.35, "
                                     "harm_scale=default")
    assert _unset(agg, "optimizer.expected_direction_prob", mark=True) == "0.35 (spec)"
    set_here = {**cell, "optimizer.expected_direction_prob": 0.75}
    assert "expected_direction_prob=0.75" in _series_of(set_here, agg)


def test_t_quantiles() -> None:
    for df, q in ((1, 12.7062047), (2, 4.3026527), (4, 2.7764451), (9, 2.2621572),
                  (29, 2.0452296), (1000, 1.9623391)):
        assert t_quantile(0.975, df) == pytest.approx(q, abs=1e-6)
    scipy = pytest.importorskip("scipy.stats")
    for df in (1, 3, 7, 30):
        for p in (0.9, 0.95, 0.995):
            assert t_quantile(p, df) == pytest.approx(scipy.t.ppf(p, df), rel=1e-8)


def test_mean_interval_and_pearson() -> None:
    m = mean_interval([0.5, 0.7, 0.6])
    half = 4.3026527 * 0.1 / math.sqrt(3)
    assert m["mean"] == pytest.approx(0.6) and m["n"] == 3
    assert (m["lo"], m["hi"]) == (pytest.approx(0.6 - half, abs=1e-6),
                                  pytest.approx(0.6 + half, abs=1e-6))
    clipped = mean_interval([0.0, 1.0], bounds=(0.0, 1.0))
    assert (clipped["lo"], clipped["mean"], clipped["hi"]) == (0.0, 0.5, 1.0)
    assert mean_interval([0.4]) == {"mean": 0.4, "lo": None, "hi": None, "n": 1,
                                    "values": [0.4]}
    assert mean_interval([])["mean"] is None
    assert pearson([0, 1, 2], [0, 2, 4]) == pytest.approx(1.0)
    assert pearson([0, 1, 2], [1, 1, 1]) is None and pearson([0, 1], [0, 1]) is None


# --------------------------------------------------------------------------- journals old and new


def _write(run_dir: Path, records: list[dict[str, Any]], spec: dict[str, Any]) -> None:
    run_dir.mkdir(parents=True)
    (run_dir / "spec.json").write_text(json.dumps(spec))
    lines = [json.dumps({"seq": i, "t": 0.0, **r}) for i, r in enumerate(records)]
    (run_dir / "journal.jsonl").write_text("\n".join(lines) + "\n" + '{"seq": 99, "ev')


def test_read_campaign_reads_old_and_new_journal_fields(tmp_path: Path) -> None:
    base, ch1, ch2 = "a" * 40, "b" * 40, "c" * 40
    spec = {"name": "x", "seed": 3, "rounds": 2, "selector": {"type": "champion_challenger"}}
    rnd1 = {"index": 1, "champion": base, "challenger": ch1, "champion_successes": 2,
            "challenger_successes": 5, "decision": {"promote": True}, "attempts": 1}
    rnd2 = {"index": 2, "champion": ch1, "challenger": ch2, "champion_successes": 5,
            "challenger_successes": 1, "decision": {"promote": False}, "attempts": 1,
            "saved_rollouts": 6}
    old = [
        {"event": "campaign_started", "baseline": base, "b": 10},
        {"event": "evaluation_finished", "label": f"train-{base[:12]}", "successes": 2, "n": 10},
        {"event": "evaluation_finished", "label": f"train-{ch1[:12]}", "successes": 5, "n": 10},
        {"event": "round", "round": rnd1},
        {"event": "evaluation_finished", "label": f"train-{ch2[:12]}", "successes": 1, "n": 4,
         "saved": 6},
        {"event": "round", "round": rnd2},
        {"event": "rollout", "label": "l", "case": "a:0", "success": True},
        {"event": "rollout", "label": "l", "case": "a:1", "success": True, "cached": True},
        {"event": "heldout", "node": "final champion", "commit": ch1, "successes": 6, "n": 10},
        {"event": "heldout", "node": "r2 rejected", "commit": ch2, "successes": 2, "n": 10},
        {"event": "heldout", "node": "baseline", "commit": base, "successes": 4, "n": 10},
        {"event": "campaign_finished"},
    ]
    _write(tmp_path / "old", old, spec)
    c = read_campaign(tmp_path / "old")
    assert c["finished"] and c["b"] == 10 and c["promotions"] == 1 and c["champion_round"] == 1
    assert c["baseline_train"]["rate"] == 0.2 and c["final_train"]["rate"] == 0.5
    assert c["trajectory"][1]["challenger_n"] == 4 and c["trajectory"][1]["partial"]
    assert (c["heldout_final"], c["heldout_baseline"]) == (0.6, 0.4)
    assert c["node_mean"] == pytest.approx(0.4) and c["nodes"] == 2
    assert c["heldout"][1]["train"] == {"successes": 1, "n": 4, "rate": 0.25, "partial": True}
    assert (c["rollouts_run"], c["rollouts_cached"]) == (1, 1)
    # round 1's 5/10 beat 2/10; round 2 stopped at 1 of 4 run with 6 unrun: 1..7 of 10 against
    # 5/10 is not settled, so it is not scored (the rate of what ran is not a sample)
    assert (c["challengers_at_or_below"], c["challengers_scored"]) == (0, 1)

    # the new fields: n is planned, n_run ran with an outcome (infra errors excluded), ci95,
    # and the round's own evaluation summaries
    new = json.loads(json.dumps(old))
    new[1].update(n=10, n_run=8, ci95=[0.05, 0.6])
    new[3]["round"]["challenger_result"] = {"n": 10, "n_run": 9, "successes": 5}
    new[3]["round"]["champion_result"] = {"n": 10, "n_run": 8, "successes": 2}
    new[4].update(n=10, n_run=4, stop="settled")
    new[4].pop("saved")
    new[8].update(n=10, n_run=8, ci95=[0.4, 0.9])
    _write(tmp_path / "new", new, spec)
    c = read_campaign(tmp_path / "new")
    assert c["baseline_train"] == {"successes": 2, "n": 8, "rate": 0.25, "partial": False}
    assert c["trajectory"][0]["champion_rate"] == 0.25
    assert c["final_train"] == {"successes": 5, "n": 9, "rate": 5 / 9, "partial": False}
    assert c["heldout_final"] == 6 / 8
    assert c["heldout"][1]["train"]["partial"]


# --------------------------------------------------------------------------- a real sweep


def _cmd(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "hevo.core.cli", *map(str, args)]


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _journal(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "journal.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def _expected(run_dir: Path) -> dict[str, Any]:
    """What a campaign's journal says, computed here without hevo's reader."""
    recs = _journal(run_dir)
    started = next(r for r in recs if r["event"] == "campaign_started")
    evals = {r["label"]: r for r in recs if r["event"] == "evaluation_finished"}
    rounds = [r["round"] for r in recs if r["event"] == "round"]
    promoted = [r for r in rounds if r["decision"]["promote"]]
    final = promoted[-1]["challenger"] if promoted else started["baseline"]
    final_eval = evals[f"train-{final[:12]}"]
    held = {r["node"]: r for r in recs if r["event"] == "heldout"}
    nodes = [r["successes"] / r["n"] for k, r in held.items() if k != "baseline"]
    return {"final_train": final_eval["successes"] / final_eval["n"],
            "final_heldout": held["final champion"]["successes"] / held["final champion"]["n"],
            "node_mean": sum(nodes) / len(nodes), "promotions": len(promoted),
            "rollouts_run": sum(1 for r in recs if r["event"] == "rollout"
                                and not r.get("cached")),
            "points": sorted((evals[f"train-{r['commit'][:12]}"]["successes"]
                              / evals[f"train-{r['commit'][:12]}"]["n"],
                              r["successes"] / r["n"]) for r in held.values()),
            "b": started["b"]}


@pytest.mark.slow
def test_sweep_killed_resumed_and_reported(fake_campaign: Make, tmp_path: Path) -> None:
    trace = tmp_path / "trace.jsonl"
    c = fake_campaign(root=tmp_path / "study", rounds=1, nodes=2, heldout_baseline=True,
                      agent={"type": "fake_agent", "noise": 0.0, "delay_s": 0.05,
                             "trace_file": str(trace)},
                      optimizer={"type": "fake_opt", "regress_prob": 0.5})
    sw = tmp_path / "sweep"
    cmd = _cmd("sweep", c.spec_path, "--set", "selector.type=champion_challenger,unconditional",
               "--set", "B=2,4", "--repeats", "2", "--parallel", "2", "--out", sw)
    env = {**os.environ, "COLUMNS": "200"}
    with open(tmp_path / "killed.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        finished: list[Path] = []
        while proc.poll() is None:  # until a campaign has finished (journal contents, not time)
            if (sw / "sweep.json").exists():
                man = json.loads((sw / "sweep.json").read_text())
                finished = [sw / e["results_dir"] for e in man["campaigns"]
                            if any(r["event"] == "campaign_finished"
                                   for r in _journal(sw / e["results_dir"]))]
                if finished:
                    break
            time.sleep(0.05)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        campaigns = _children(proc.pid)
        assert campaigns, "no campaign process was running"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    for _ in range(600):  # the campaigns die with their sweep (PR_SET_PDEATHSIG)
        if not any(_alive(p) for p in campaigns):
            break
        time.sleep(0.1)
    assert not any(_alive(p) for p in campaigns), "campaigns outlived their killed sweep"
    man = json.loads((sw / "sweep.json").read_text())
    assert len(man["campaigns"]) == 8
    unfinished = [e for e in man["campaigns"]
                  if not any(r["event"] == "campaign_finished"
                             for r in _journal(sw / e["results_dir"]))]
    assert unfinished, "every campaign had finished: nothing to resume"
    before = {d: (d / "journal.jsonl").read_bytes() for d in finished}

    resumed = subprocess.run(cmd, capture_output=True, text=True, timeout=1800, env=env)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"{8 - len(unfinished)} finished, {len(unfinished)} to run" in resumed.stdout
    for d, data in before.items():  # finished campaigns were not run again
        assert (d / "journal.jsonl").read_bytes() == data
    runs = [sw / e["results_dir"] for e in man["campaigns"]]
    for d, e in zip(runs, man["campaigns"], strict=True):
        recs = _journal(d)
        assert recs[-1]["event"] == "campaign_finished"
        keys = [(r["label"], r["case"]) for r in recs if r["event"] == "rollout"]
        assert len(keys) == len(set(keys)), f"{d}: a rollout logged twice"
        spec = json.loads((d / "spec.json").read_text())
        assert (spec["name"], spec["seed"]) == (e["name"], 1 + e["repeat"])
        assert spec["selector"]["type"] == e["cell"]["selector.type"]
        assert len(spec["train"]["cases"]) == e["cell"]["B"]
    refs = c.git("for-each-ref", "--format=%(refname)", "refs/hevo/").splitlines()
    for e in man["campaigns"]:  # one harness namespace per campaign
        assert f"refs/hevo/{e['name']}/champion" in refs

    rep = subprocess.run(_cmd("report", sw), capture_output=True, text=True, timeout=600,
                         env=env)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    agg = json.loads((sw / "report" / "sweep.json").read_text())
    want = {e["name"]: _expected(d) for d, e in zip(runs, man["campaigns"], strict=True)}
    by_name = {x["name"]: x for x in agg["campaigns"]}
    assert set(by_name) == set(want)
    for name, w in want.items():
        got = by_name[name]
        assert got["final_train"]["rate"] == w["final_train"]
        assert got["heldout_final"] == w["final_heldout"]
        assert got["node_mean"] == w["node_mean"]
        assert got["promotions"] == w["promotions"]
        assert got["rollouts_run"] == w["rollouts_run"]
    assert len(agg["cells"]) == 4
    for cell in agg["cells"]:
        names = [e["name"] for e in man["campaigns"] if e["cell"] == cell["cell"]]
        assert sorted(cell["campaigns"]) == sorted(names) and cell["repeats"] == 2
        assert cell["b"] == cell["cell"]["B"]
        for metric in ("final_train", "final_heldout", "node_mean", "promotions",
                       "rollouts_run"):
            vals = [float(want[n][metric]) for n in names]
            m = cell["metrics"][metric]
            assert sorted(m["values"]) == sorted(vals)
            assert m["mean"] == sum(vals) / 2
            half = 12.7062047 * abs(vals[0] - vals[1]) / 2  # t(0.975, 1) * sd / sqrt(2)
            top = 1.0 if metric in ("final_train", "final_heldout", "node_mean") else math.inf
            assert m["hi"] == pytest.approx(min(top, m["mean"] + half), abs=1e-6)
            assert m["lo"] == pytest.approx(max(0.0, m["mean"] - half), abs=1e-6)
    pts = sorted((p["train"], p["heldout"]) for p in agg["scatter"]["points"])
    assert pts == sorted(p for w in want.values() for p in w["points"])
    import numpy as np

    xs, ys = zip(*pts, strict=True)
    r = agg["scatter"]["pearson_r"]
    if np.std(xs) and np.std(ys):
        assert r == pytest.approx(float(np.corrcoef(xs, ys)[0, 1]), abs=1e-12)
    else:
        assert r is None
    md = (sw / "report" / "sweep.md").read_text()
    for name in want:
        assert f"| {name} |" in md
    import matplotlib.image as mpimg

    for png in ("heldout_vs_b.png", "train_vs_heldout.png", "trajectories.png"):
        path = sw / "report" / png
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        h, w, _ = mpimg.imread(path).shape
        assert h > 300 and w > 300
        assert f"]({png})" in md
    _split_sweeps_report_as_one(sw, man, agg, env)


def _split_sweeps_report_as_one(sw: Path, man: dict[str, Any], whole: dict[str, Any],
                                env: dict[str, str]) -> None:
    """The sweep's campaigns as two sweeps of one spec (one per selection rule, as a sweep
    extended by another would be): reported together, they give the whole sweep's cells."""
    parts = []
    for rule in ("champion_challenger", "unconditional"):
        d = sw.parent / f"part-{rule}"
        d.mkdir()
        mine = [{**e, "results_dir": str(sw / e["results_dir"])} for e in man["campaigns"]
                if e["cell"]["selector.type"] == rule]
        axes = [{**a, "values": [rule]} if a["key"] == "selector.type" else a
                for a in man["axes"]]
        (d / "sweep.json").write_text(json.dumps({**man, "axes": axes, "campaigns": mine}))
        parts.append(d)
    out = sw.parent / "merged"
    # named relative to where hevo runs, as a user types them
    rep = subprocess.run(_cmd("report", *(p.name for p in parts), "--out", out),
                         capture_output=True, text=True, timeout=600, env=env, cwd=sw.parent)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    merged = json.loads((out / "sweep.json").read_text())
    assert sorted(merged["axes"]) == sorted(whole["axes"])
    key = json.dumps
    assert sorted(key(c, sort_keys=True) for c in merged["cells"]) == \
        sorted(key(c, sort_keys=True) for c in whole["cells"])
    assert merged["scatter"]["pearson_r"] == whole["scatter"]["pearson_r"]
    assert {c["name"] for c in merged["campaigns"]} == {c["name"] for c in whole["campaigns"]}
    # the same campaign twice is refused, and so are several sweeps without --out
    twice = subprocess.run(_cmd("report", parts[0], parts[0], "--out", out),
                           capture_output=True, text=True, timeout=600, env=env)
    assert twice.returncode != 0 and "the same campaign twice" in twice.stdout + twice.stderr
    bare = subprocess.run(_cmd("report", *parts), capture_output=True, text=True, timeout=600,
                          env=env)
    assert bare.returncode != 0 and "--out" in bare.stdout + bare.stderr


@pytest.mark.slow
def test_sweep_campaigns_share_one_ray_cluster(fake_campaign: Make, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    c = fake_campaign(rounds=0)
    sw = tmp_path / "sweep"
    out = subprocess.run(_cmd("sweep", c.spec_path, "--repeats", "2", "--parallel", "2",
                              "--executor", "ray", "--ray-cpus", "2", "--out", sw),
                         capture_output=True, text=True, timeout=900,
                         env={**os.environ, "COLUMNS": "200"})
    assert out.returncode == 0, out.stdout + out.stderr
    line = next(x for x in out.stdout.splitlines() if x.startswith("shared Ray cluster at "))
    address = line.split()[4].rstrip(":")
    man = json.loads((sw / "sweep.json").read_text())
    assert len(man["campaigns"]) == 2
    for e in man["campaigns"]:
        spec = json.loads((sw / e["results_dir"] / "spec.json").read_text())
        assert spec["executor"] == {"type": "ray", "address": address}
        assert read_campaign(sw / e["results_dir"])["finished"]

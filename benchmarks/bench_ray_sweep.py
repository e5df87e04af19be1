"""A sweep's campaigns on one shared local Ray cluster: evaluation wall-clock over the longest
rollout, at B rollouts of a fixed duration.

    .venv/bin/python benchmarks/bench_ray_sweep.py --json                  # B=100, 20 s rollouts
    .venv/bin/python benchmarks/bench_ray_sweep.py --b 20 --rollout-s 10 --json
    .venv/bin/python benchmarks/bench_ray_sweep.py --campaigns 2 --json    # two campaigns at once

What runs is ``hevo sweep SPEC --repeats C --parallel C --executor ray --ray-cpus C*B``: C
campaigns of 0 rounds on hevo.testing's fakes, each evaluating the baseline on B training cases
(Ray's workers start cold) and then on B held-out cases (workers warm, as in every later
evaluation of a campaign), every rollout a Ray task reserving 1 logical CPU of a local cluster
with C*B of them, so that every rollout of every campaign can run at once. A rollout lasts a fixed
time: the fake agent sleeps ``--rollout-s``/5 before each of its 5 moves. The rollout's own
``wall_s`` (from its agent's start) and the evaluation's wall time (``evaluation_started`` to
``evaluation_finished`` in the journal) are read from each campaign's journal; the figure is
``eval_s / max(wall_s)``: 1.0 means the evaluation took exactly as long as its slowest rollout.

The logical CPUs are not real ones: on a small machine the rollouts sleep in parallel, but the
worker processes start, import and fork on the real cores, which is what the cold figure shows.
Prints one JSON object with ``--json`` (rows per campaign and evaluation, the load average before
and after, the machine's core count), a table otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _spec(b: int, rollout_s: float) -> str:
    half = b // 2
    return f"""
name: bench-ray-sweep
seed: 0
harness: {{repo: harness}}
simulator: {{type: fake}}
interface: {{type: fake}}
agent: {{type: fake_agent, noise: 0.0, delay_s: {rollout_s / 5:g}}}
optimizer: {{type: fake_opt}}
selector: {{type: champion_challenger}}
executor: {{type: local, workers: 2}}
train: {{tasks: [lift, lift_high], seeds: {{count: {half}}}}}
heldout: {{tasks: [lift, lift_high], seeds: {{start: 100000, count: {half}}}}}
rounds: 0
heldout_baseline: false
rollout: {{time_limit_s: {max(600.0, 10 * rollout_s):g}}}
gate: {{run_tests: false}}
cache: {{enabled: false}}
results_dir: run
"""


def _journal(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in (run_dir / "journal.jsonl").read_text().splitlines()]


def _rows(sweep: Path) -> list[dict[str, Any]]:
    man = json.loads((sweep / "sweep.json").read_text())
    rows = []
    for e in man["campaigns"]:
        recs = _journal(sweep / e["results_dir"])
        for k, ev in enumerate(r for r in recs if r["event"] == "evaluation_finished"):
            t0 = next(r["t"] for r in recs
                      if r["event"] == "evaluation_started" and r["label"] == ev["label"])
            walls = [r["wall_s"] for r in recs if r["event"] == "rollout"
                     and r["label"] == ev["label"]]
            eval_s = ev["t"] - t0
            rows.append({
                "campaign": e["name"], "evaluation": "cold" if k == 0 else "warm",
                "label": ev["label"], "rollouts": len(walls),
                "infra_error": sum(r["exit_reason"] == "infra_error" for r in recs
                                   if r["event"] == "rollout" and r["label"] == ev["label"]),
                "eval_s": round(eval_s, 2), "longest_rollout_s": round(max(walls), 2),
                "median_rollout_s": round(statistics.median(walls), 2),
                "ratio": round(eval_s / max(walls), 3)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--b", type=int, default=100, help="rollouts per evaluation (even)")
    ap.add_argument("--rollout-s", type=float, default=20.0, help="fixed rollout duration")
    ap.add_argument("--campaigns", type=int, default=1, help="campaigns running at once")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--keep", type=Path, default=None, help="keep the sweep here")
    a = ap.parse_args()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="hevo-bench-ray-sweep-") as tmp:
        d = a.keep or Path(tmp)
        d.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "HEVO_PLUGINS": "hevo.testing.plugin",
               "HEVO_DISABLE_PLUGIN_AUTOLOAD": "1", "COLUMNS": "200"}
        from importlib.resources import files

        from hevo.core.harness import init_harness

        if not (d / "harness").exists():
            init_harness(d / "harness", str(files("hevo.testing") / "fake_harness"))
        (d / "spec.yaml").write_text(_spec(a.b, a.rollout_s))
        cpus = a.b * a.campaigns
        cmd = [sys.executable, "-m", "hevo.core.cli", "sweep", str(d / "spec.yaml"),
               "--repeats", str(a.campaigns), "--parallel", str(a.campaigns),
               "--executor", "ray", "--ray-cpus", str(cpus), "--out", str(d / "sweep")]
        for _ in range(3):  # an overloaded machine can time out Ray's own start: try again
            t = time.monotonic()
            out = subprocess.run(cmd, capture_output=True, text=True, env=env)
            total = time.monotonic() - t
            if "could not start a local Ray cluster" not in out.stderr + out.stdout:
                break
        if out.returncode:
            sys.exit(f"the sweep failed ({out.returncode}):\n{out.stdout[-3000:]}\n"
                     f"{out.stderr[-3000:]}")
        rows = _rows(d / "sweep")
    result = {"b": a.b, "rollout_s": a.rollout_s, "campaigns": a.campaigns, "ray_cpus": cpus,
              "machine_cores": os.cpu_count(), "sweep_s": round(total, 1),
              "load_before": [round(x, 2) for x in load_before],
              "load_after": [round(x, 2) for x in os.getloadavg()], "rows": rows,
              "target": "ratio <= 1.2"}
    if a.json:
        print(json.dumps(result, indent=2))
        return
    print(f"B={a.b}, {a.rollout_s:g} s rollouts, {a.campaigns} campaign(s) on one local Ray of "
          f"{cpus} logical CPUs ({os.cpu_count()} cores); load {load_before[0]:.1f} -> "
          f"{os.getloadavg()[0]:.1f}; sweep {total:.0f} s")
    for r in rows:
        print(f"  {r['campaign']} {r['evaluation']}: {r['rollouts']} rollouts, eval "
              f"{r['eval_s']:.1f} s, longest rollout {r['longest_rollout_s']:.1f} s, ratio "
              f"{r['ratio']:.3f}")


if __name__ == "__main__":
    main()

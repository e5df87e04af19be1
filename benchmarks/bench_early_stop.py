"""Share of challenger rollouts saved by early stopping over a Champion-Challenger campaign,
and whether every decision is the same as with full evaluations.

    .venv/bin/python benchmarks/bench_early_stop.py [--b 100] [--rounds 10] [--fakes]

Runs the same campaign twice, early_stop on and off. Agent noise is seeded by (spec seed, harness
tree, case), so a rollout has the same outcome in both runs and the decisions can be compared.
Default: hevo.testing's fakes (fast); pass --robosuite for the real simulator, scripted agent and
mutate optimizer (slow: hours at B=100 on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

FAKE = """
name: es-{mode}
seed: 3
harness: {{repo: harness-{mode}}}
simulator: {{type: fake}}
interface: {{type: fake}}
agent: {{type: fake_agent, noise: 0.007}}
optimizer: {{type: fake_opt, step: 0.002, regress_prob: 0.6}}
selector: {{type: champion_challenger}}
executor: {{type: local, workers: 2}}
train: {{tasks: [lift, lift_high], seeds: {{count: {half}}}}}
rounds: {rounds}
early_stop: {early}
cache: {{enabled: false}}
gate: {{run_tests: false}}
results_dir: run-{mode}
"""

REAL = """
name: es-{mode}
seed: 3
harness: {{repo: harness-{mode}, init_from: baseline}}
simulator: {{type: robosuite}}
interface: {{type: camera}}
agent: {{type: scripted}}
optimizer: {{type: mutate}}
selector: {{type: champion_challenger}}
executor: {{type: local, workers: 2}}
train: {{tasks: [lift, stack], seeds: {{count: {half}}}}}
rounds: {rounds}
early_stop: {early}
cache: {{enabled: false}}
results_dir: run-{mode}
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--b", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--robosuite", action="store_true")
    a = ap.parse_args()
    from importlib.resources import files

    from hevo.core.campaign import Campaign
    from hevo.core.harness import init_harness
    from hevo.core.spec import load_spec
    from hevo.core.status import load_status

    if not a.robosuite:
        os.environ["HEVO_PLUGINS"] = "hevo.testing.plugin"
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for mode, early in (("full", "false"), ("early", "true")):
            if not a.robosuite:
                init_harness(d / f"harness-{mode}", str(files("hevo.testing") / "fake_harness"))
                # start where the baseline succeeds sometimes, so decisions are contested
                m = d / f"harness-{mode}" / "harness.yaml"
                m.write_text(m.read_text().replace("grasp_offset: 0.02", "grasp_offset: 0.012"))
                from hevo.core.harness import git

                git(d / f"harness-{mode}", "commit", "-qam", "start at 0.012")
            text = (REAL if a.robosuite else FAKE).format(mode=mode, half=a.b // 2,
                                                          rounds=a.rounds, early=early)
            (d / f"{mode}.yaml").write_text(text)
            t0 = time.monotonic()
            Campaign(load_spec(d / f"{mode}.yaml")).run()
            st = load_status(d / f"run-{mode}")
            out[mode] = {"wall_s": round(time.monotonic() - t0, 1), "st": st}
    full, early = out["full"]["st"], out["early"]["st"]
    dec_full = [(r["round"], r["promoted"]) for r in full["rounds"]]
    dec_early = [(r["round"], r["promoted"]) for r in early["rounds"]]
    ch_full = sum(1 for r in full["rounds"] if r["challenger"]) * (full["b"] or 0)
    saved = early["rollouts_saved"]
    print(json.dumps({"decisions_full": dec_full, "decisions_early": dec_early}))
    print("champion vs challenger successes per round (full evaluations):",
          [(r["champion_successes"], r["challenger_successes"]) for r in full["rounds"]])
    print(f"B={a.b} T={a.rounds}: challenger rollouts {ch_full} with full evaluations, "
          f"{ch_full - saved} with early stopping: {saved} saved ({100 * saved / max(ch_full, 1):.0f}%); "
          f"decisions identical: {dec_full == dec_early}; promotions {sum(p for _, p in dec_full)}; "
          f"wall {out['full']['wall_s']} s vs {out['early']['wall_s']} s")


if __name__ == "__main__":
    main()

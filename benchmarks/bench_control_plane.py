"""The control plane's own time per round at B=100: everything but rollouts, the optimizer and
the harness's tests (evidence manifest, worktrees, gate's git checks, journal, selection).

    .venv/bin/python benchmarks/bench_control_plane.py [--b 100] [--rounds 3]

Runs a campaign on hevo.testing's fakes (rollouts take milliseconds, so what remains is hevo).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--b", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    os.environ["HEVO_PLUGINS"] = "hevo.testing.plugin"
    from importlib.resources import files

    from hevo.core.campaign import Campaign
    from hevo.core.harness import init_harness
    from hevo.core.spec import load_spec

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        init_harness(d / "harness", str(files("hevo.testing") / "fake_harness"))
        half = a.b // 2
        (d / "spec.yaml").write_text(f"""
name: bench
harness: {{repo: harness}}
simulator: {{type: fake}}
interface: {{type: fake}}
agent: {{type: fake_agent, noise: 0.008}}
optimizer: {{type: fake_opt}}
selector: {{type: champion_challenger}}
executor: {{type: local, workers: {a.workers}}}
train: {{tasks: [lift, lift_high], seeds: {{count: {half}}}}}
rounds: {a.rounds}
results_dir: run
""")
        t0 = time.monotonic()
        Campaign(load_spec(d / "spec.yaml")).run()
        wall = time.monotonic() - t0
        rounds = [json.loads(line) for line in (d / "run" / "journal.jsonl").read_text()
                  .splitlines() if '"event":"round"' in line]
        for r in rounds:
            print(json.dumps({"round": r["round"]["index"], **r["timings"]}))
        ctl = [r["timings"]["control_s"] for r in rounds]
        gate = [r["timings"]["gate_s"] for r in rounds]
        print(f"B={a.b} rounds={a.rounds}: control plane per round median "
              f"{statistics.median(ctl):.3f} s (max {max(ctl):.3f} s); gate incl. harness tests "
              f"median {statistics.median(gate):.3f} s; campaign wall {wall:.1f} s")


if __name__ == "__main__":
    main()

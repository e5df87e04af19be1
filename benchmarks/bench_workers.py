"""An evaluation of 20 scripted robosuite cases on 2 workers against 1 worker.

    .venv/bin/python benchmarks/bench_workers.py [--cases 20] [--tasks lift,stack]

Target: 2 workers take at most 0.6 of the 1-worker time. Each run starts fresh worker processes
(their start-up, robosuite's import and first env build, counts), so this is what a user waits.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def run(workers: int, cases: list, harness: Path, out: Path, warm: bool = False
        ) -> tuple[float, int]:
    from hevo.core import RolloutJob
    from hevo.plugins.executors.local import LocalExecutor

    comps = {"simulator": {"type": "robosuite"}, "interface": {"type": "camera"},
             "agent": {"type": "scripted"}}
    jobs = [RolloutJob(case=c, harness_commit="bench", harness_dir=str(harness),
                       run_dir=str(out), record_path=str(out / f"w{workers}" / f"{c.slug}.json"),
                       components=comps, time_limit_s=300, max_turns=80, seed=c.seed)
            for c in cases]
    ex = LocalExecutor(LocalExecutor.Config(workers=workers))
    if warm:  # one untimed rollout per worker: imports and the first env build are paid
        ex.run(jobs[:workers], lambda r: None)
    t0 = time.monotonic()
    rs = ex.run(jobs, lambda r: None)
    wall = time.monotonic() - t0
    ex.close()
    return wall, sum(r.success for r in rs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=20)
    ap.add_argument("--tasks", default="lift,stack")
    ap.add_argument("--warm", action="store_true", help="start the workers before timing")
    a = ap.parse_args()
    from importlib.resources import files

    from hevo.core import Case

    tasks = a.tasks.split(",")
    cases = [Case(task=tasks[i % len(tasks)], seed=i // len(tasks)) for i in range(a.cases)]
    harness = Path(str(files("hevo.harnesses") / "baseline"))
    with tempfile.TemporaryDirectory() as tmp:
        one, ok1 = run(1, cases, harness, Path(tmp), a.warm)
        two, ok2 = run(2, cases, harness, Path(tmp), a.warm)
    mode = ", warm workers" if a.warm else ""
    print(f"{a.cases} cases ({a.tasks}{mode}): 1 worker {one:.1f} s ({ok1} successes), 2 workers "
          f"{two:.1f} s ({ok2} successes): ratio {two / one:.2f} (target <= 0.6)")


if __name__ == "__main__":
    main()

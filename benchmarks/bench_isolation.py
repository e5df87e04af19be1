"""What isolating the harness and the task agent costs.

    .venv/bin/python benchmarks/bench_isolation.py [--cases 6] [--calls 2000] [--json]

Two measurements, both in this one process (a scene worker), so a busy machine slows them alike:

- ``controls_round_trip_us_median``: one ``Controls`` call from harness code to the scene worker
  and back (``robot_pose()`` through :class:`~hevo.core.harness_host.ControlsProxy`), timed inside
  the harness's sandboxed process over ``--calls`` calls; the target is well under 1000 us.
- rollouts on real robosuite (the quickstart's lift and stack, camera interface, scripted agent,
  the baseline harness) by two paths, interleaved case by case in alternating order:
  ``inprocess`` (the harness built on the real Controls and the agent run in the worker itself,
  which is how hevo ran rollouts before the isolation work; kept here only as the reference)
  and ``isolated`` (``run_rollout``: harness and agent each in a bubblewrap-sandboxed process
  forked by a zygote). ``rollout_ratio`` is the median of the per-case wall-time ratios
  isolated / inprocess; the target is 1.05 or less. Both paths must reach the same verdicts.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any


def _round_trip(calls: int) -> dict[str, Any]:
    """The harness times its own Controls calls (inside the sandbox) and reports them."""
    import shutil
    from importlib.resources import files

    from hevo.core.contracts import RolloutJob
    from hevo.core.models import Case
    from hevo.core.rollout import RolloutWorld, run_rollout

    os.environ.setdefault("HEVO_PLUGINS", "hevo.testing.plugin")
    root = Path(tempfile.mkdtemp(prefix="hevo-bench-iso-"))
    tree = root / "trees" / "bench01"
    shutil.copytree(Path(str(files("hevo.testing"))) / "fake_harness", tree)
    (tree / "tools.py").write_text((tree / "tools.py").read_text() + textwrap.dedent(f'''
        _b = build_tools

        def build_tools(controls, params):
            import time
            box = _b(controls, params)
            box._tools.pop("end")

            @box.tool
            def end() -> ToolResult:
                """Time {calls} Controls round trips, then end."""
                ts = []
                for _ in range({calls}):
                    t = time.perf_counter()
                    controls.robot_pose()
                    ts.append(time.perf_counter() - t)
                return ToolResult(text="timed", data={{"us": [round(x * 1e6, 2) for x in ts]}},
                                  done=True)

            return box
    '''))
    job = RolloutJob(case=Case(task="lift", seed=0), harness_commit="b" * 40,
                     harness_dir=str(tree), run_dir=str(root), record_path=str(root / "r.json"),
                     components={"simulator": {"type": "fake"}, "interface": {"type": "fake"},
                                 "agent": {"type": "fake_agent"}},
                     time_limit_s=600, max_turns=50, seed=0, label="bench", tree="bench01",
                     campaign="bench", sandbox={"mode": "bwrap"})
    w = RolloutWorld()
    try:
        out = run_rollout(job, w).rollout
    finally:
        w.close()
        shutil.rmtree(root, ignore_errors=True)
    end = [e for e in out.timeline if e.name == "end" and e.data]
    if not end:
        raise SystemExit(f"round-trip rollout failed: {out.exit_reason} {out.error}")
    us = sorted(end[0].data["us"])  # type: ignore[index]
    return {"controls_round_trip_us_median": round(statistics.median(us), 1),
            "controls_round_trip_us_p90": round(us[int(len(us) * 0.9)], 1), "calls": len(us)}


def _inprocess(job: Any, w: Any) -> tuple[bool, float]:
    """The pre-isolation path: everything in this process (reference only)."""
    from hevo.core.harness import load_manifest
    from hevo.core.harness_host import build_toolbox
    from hevo.core.models import ExitReason
    from hevo.core.session import AgentSession

    t0 = time.monotonic()
    sim = w.get("simulator", job.components["simulator"])
    iface = w.get("interface", job.components["interface"])
    agent = w.get("agent", job.components["agent"])
    root = Path(job.harness_dir)
    manifest = load_manifest(root)
    scene = sim.open(job.case)
    controls = iface.open(scene)
    box = build_toolbox(root, controls)
    session = AgentSession(toolbox=box, system_prompt=(root / manifest.prompt).read_text(),
                           instruction=scene.info.instruction, guide=dict(manifest.guide),
                           max_turns=min(job.max_turns, manifest.limits.max_turns),
                           time_limit_s=job.time_limit_s, seed=job.seed, case=job.case)
    controls.listener = lambda kind, data: session._add(kind="feedback", name=kind, data=data)
    agent.run(session)
    if not session.done:
        session.end(ExitReason.agent_stopped)
    ok = bool(scene.success())
    controls.close()
    scene.close()
    return ok, time.monotonic() - t0


def _rollouts(n: int) -> dict[str, Any]:
    import shutil
    from importlib.resources import files

    from hevo.core.contracts import RolloutJob
    from hevo.core.models import Case
    from hevo.core.rollout import RolloutWorld, run_rollout

    root = Path(tempfile.mkdtemp(prefix="hevo-bench-iso-"))
    tree = root / "trees" / "baseline01"
    shutil.copytree(Path(str(files("hevo.harnesses"))) / "baseline", tree)
    comps = {"simulator": {"type": "robosuite"}, "interface": {"type": "camera"},
             "agent": {"type": "scripted"}}
    cases = [Case(task=("lift", "stack")[i % 2], seed=i // 2) for i in range(n)]
    w = RolloutWorld()
    rows = []
    try:
        warm = RolloutJob(case=cases[0], harness_commit="a" * 40, harness_dir=str(tree),
                          run_dir=str(root), record_path=str(root / "r.json"), components=comps,
                          time_limit_s=600, max_turns=80, seed=0, label="bench",
                          tree="baseline01", campaign="bench", sandbox={"mode": "bwrap"})
        run_rollout(warm, w)  # numba, the envs, the zygotes: both paths then start warm
        _inprocess(warm, w)
        for i, c in enumerate(cases):
            job = RolloutJob(case=c, harness_commit="a" * 40, harness_dir=str(tree),
                             run_dir=str(root), record_path=str(root / "r.json"),
                             components=comps, time_limit_s=600, max_turns=80, seed=c.seed,
                             label="bench", tree="baseline01", campaign="bench",
                             sandbox={"mode": "bwrap"})
            order = ("iso", "in") if i % 2 == 0 else ("in", "iso")
            got: dict[str, tuple[bool, float]] = {}
            for path in order:
                if path == "in":
                    got["in"] = _inprocess(job, w)
                else:
                    t0 = time.monotonic()
                    r = run_rollout(job, w).rollout
                    got["iso"] = (r.success, time.monotonic() - t0)
            rows.append({"case": c.key, "inprocess_s": round(got["in"][1], 3),
                         "isolated_s": round(got["iso"][1], 3), "same_verdict":
                         got["in"][0] == got["iso"][0], "success": got["iso"][0]})
    finally:
        w.close()
        shutil.rmtree(root, ignore_errors=True)
    ratios = [r["isolated_s"] / r["inprocess_s"] for r in rows]
    return {"rollout_ratio": round(statistics.median(ratios), 3),
            "inprocess_s_median": round(statistics.median(r["inprocess_s"] for r in rows), 3),
            "isolated_s_median": round(statistics.median(r["isolated_s"] for r in rows), 3),
            "same_verdicts": all(r["same_verdict"] for r in rows), "cases": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=6)
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out: dict[str, Any] = {"load_avg_1m": round(os.getloadavg()[0], 2)}
    out.update(_round_trip(args.calls))
    out.update(_rollouts(args.cases))
    out["load_avg_1m_after"] = round(os.getloadavg()[0], 2)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"Controls round trip: median {out['controls_round_trip_us_median']} us "
              f"(p90 {out['controls_round_trip_us_p90']} us) over {out['calls']} calls")
        print(f"rollouts: isolated / in-process median ratio {out['rollout_ratio']} "
              f"({out['isolated_s_median']} s vs {out['inprocess_s_median']} s); "
              f"same verdicts: {out['same_verdicts']}")
    return 0 if out["same_verdicts"] else 1


if __name__ == "__main__":
    sys.exit(main())

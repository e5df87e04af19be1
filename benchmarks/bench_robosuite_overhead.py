"""What hevo's robosuite plugin and camera interface add to a control step.

    .venv/bin/python benchmarks/bench_robosuite_overhead.py [--task lift] [--steps 300] [--rounds 5]

Three paths over the same environment and case, interleaved round by round (in a rotating
order) so that a busy machine slows them alike:

- raw: a scripted action sequence sent straight to robosuite's ``env.step`` (actions already in
  the controller's input range);
- apply: the same motion as physical deltas through ``Scene.apply`` (world-frame metres and
  radians per step, converted to the OSC scale and clipped);
- execute: a loop of waypoints through ``Controls.execute`` (the P-controller, the blocked check,
  one ``Scene.apply`` per step); time per control step.

Prints the median CPU time per step of each path (process time: a neighbour on the other core
disturbs it less than wall time) and the overhead ratios; the target is 1.15 or less. Also
prints hevo's own work per step, measured with ``env.step`` replaced by a no-op. Exit status 1
when a ratio misses the target.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="lift")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--target", type=float, default=1.15)
    args = ap.parse_args()

    import numpy as np
    from hevo.core import Case, Pose
    from hevo.plugins.interfaces.camera import CameraInterface
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator

    sim = RobosuiteSimulator()
    case = Case(task=args.task, seed=0)
    scene = sim.open(case)
    ctrl = scene._env.robots[0].composite_controller.part_controllers["right"]
    pos_scale = float(np.asarray(ctrl.output_max, float).reshape(-1)[0])
    rot_scale = float(np.asarray(ctrl.output_max, float).reshape(-1)[3])

    # the scripted motion: a slow circle in x-y, a bob in z, a little yaw, the gripper toggling
    n = args.steps
    t = np.arange(n) * 2 * math.pi / 100
    dpos = 0.01 * np.stack([np.cos(t), np.sin(t), 0.5 * np.sin(2 * t)], axis=1)
    drot = 0.05 * np.stack([np.zeros(n), np.zeros(n), np.sin(t)], axis=1)
    grip = np.where((np.arange(n) // 50) % 2 == 0, -1.0, 1.0)
    raw = np.concatenate([dpos / pos_scale, drot / rot_scale, grip[:, None]], axis=1)

    clock = time.process_time

    def run_raw() -> float:
        env = sim.open(case)._env  # reset to the case's start
        t0 = clock()
        for a in raw:
            env.step(a)
        return (clock() - t0) / n

    def run_apply(nop: bool = False) -> float:
        s = sim.open(case)
        if nop:
            s._env.step = lambda action: None
        t0 = clock()
        for p, r, g in zip(dpos, drot, grip, strict=True):
            s.apply(p, r, g)
        took = (clock() - t0) / n
        if nop:
            del s._env.step
        return took

    def run_execute(nop: bool = False) -> float:
        s = sim.open(case)
        if nop:
            s._env.step = lambda action: None
        c = CameraInterface().open(s)
        start = s.eef_pose()
        x0, y0, z0 = start.pos
        wps = []
        for k in range(1, 13):
            a = 2 * math.pi * k / 12
            wps.append(Pose(pos=(x0 + 0.08 * math.cos(a) - 0.08, y0 + 0.08 * math.sin(a),
                                 z0 - 0.04 * math.sin(a)), quat=start.quat))
        t0 = clock()
        steps = 0
        while steps < n:
            fb = c.execute(wps, max_steps=n - steps, tolerance_m=0.01)
            steps += max(fb.steps, 1)
        took = (clock() - t0) / steps
        if nop:
            del s._env.step
        return took

    run_raw()  # warm up: numba's first compile, caches
    times: dict[str, list[float]] = {"raw": [], "apply": [], "execute": []}
    paths = {"raw": run_raw, "apply": run_apply, "execute": run_execute}
    order = list(paths)
    for r in range(args.rounds):
        for k in order[r % 3:] + order[:r % 3]:  # rotate the order: no path always goes first
            times[k].append(paths[k]())
    own_apply = statistics.median(run_apply(nop=True) for _ in range(3))
    own_execute = statistics.median(run_execute(nop=True) for _ in range(3))
    sim.close()

    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"task={args.task} steps={n} rounds={args.rounds} (median CPU ms per control step)")
    for k in ("raw", "apply", "execute"):
        spread = f"{min(times[k]) * 1e3:.2f}..{max(times[k]) * 1e3:.2f}"
        print(f"  {k:8s} {med[k] * 1e3:6.2f} ms   (rounds {spread})")
    worst = 0.0
    for k in ("apply", "execute"):
        ratio = med[k] / med["raw"]
        worst = max(worst, ratio)
        print(f"  {k}/raw = {ratio:.3f}")
    print(f"  hevo's own work per step: apply {own_apply * 1e6:.0f} us, "
          f"execute {own_execute * 1e6:.0f} us (env.step replaced by a no-op)")
    ok = worst <= args.target
    print(f"target <= {args.target}: {'met' if ok else 'MISSED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

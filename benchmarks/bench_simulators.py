"""Reset, step and render times per simulator, through hevo's Scene against the raw library, and a
scripted-agent campaign round on LIBERO.

    .venv/bin/python benchmarks/bench_simulators.py [--steps 200] [--resets 10] \
        [--only robosuite,libero,pybullet] [--no-campaign]
    .venv/bin/python benchmarks/bench_simulators.py --campaign-only [--b 6]

"raw" drives the library the way its own examples do (robosuite.make / LIBERO's OffScreenRenderEnv
/ a pybullet loop with the same Panda, IK and 240 Hz substeps), with hevo's settings (no camera
observations, no hard reset, 20 Hz control). "hevo" is the same work through
``Simulator.open`` (a reset that fixes the case's start), ``Scene.apply`` (one control step from a
world-frame delta) and ``Scene.render`` (256x256 RGB + depth + segmentation). Each figure is the
median of its repeats; every line is also printed as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

LIBERO_TASK = "libero/goal/put_the_bowl_on_the_plate"
LIBERO_FLOOR = "libero/object/pick_up_the_alphabet_soup_and_place_it_in_the_basket"


def median_ms(fn: Callable[[], Any], n: int) -> float:
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1000 * statistics.median(ts)


def emit(rows: list[dict[str, Any]], **row: Any) -> None:
    rows.append(row)
    print(json.dumps(row), flush=True)


def bench_robosuite(rows: list[dict[str, Any]], steps: int, resets: int) -> None:
    import numpy as np
    import robosuite
    from hevo.core import Case
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator
    from robosuite.controllers import load_composite_controller_config

    t = time.perf_counter()
    env = robosuite.make("Lift", robots="Panda", controller_configs=load_composite_controller_config(
        controller=None, robot="Panda"), has_renderer=False, has_offscreen_renderer=True,
        use_camera_obs=False, use_object_obs=False, control_freq=20, horizon=100000,
        ignore_done=True, hard_reset=False, seed=0)
    make_s = time.perf_counter() - t
    env.reset()
    zero = np.zeros(env.action_dim)
    env.step(zero)  # numba's first compile, if not cached yet
    emit(rows, sim="robosuite", task="lift", path="raw", make_s=round(make_s, 2),
         reset_ms=round(median_ms(env.reset, resets), 1),
         step_ms=round(median_ms(lambda: env.step(zero), steps), 2),
         render_ms=round(median_ms(lambda: env.sim.render(width=256, height=256,
                                                          camera_name="agentview", depth=True), 5), 1))
    env.close()
    sim = RobosuiteSimulator(RobosuiteSimulator.Config(tasks=["lift"]))
    t = time.perf_counter()
    scene = sim.open(Case(task="lift", seed=0))
    first_s = time.perf_counter() - t
    seeds = iter(range(1, resets + 1))
    reset_ms = median_ms(lambda: sim.open(Case(task="lift", seed=next(seeds))), resets)
    scene = sim.open(Case(task="lift", seed=0))
    emit(rows, sim="robosuite", task="lift", path="hevo", make_s=round(first_s, 2),
         reset_ms=round(reset_ms, 1),
         step_ms=round(median_ms(lambda: scene.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0),
                                 steps), 2),
         render_ms=round(median_ms(lambda: scene.render("agentview", 256, 256), 5), 1))
    sim.close()


def bench_libero(rows: list[dict[str, Any]], steps: int, resets: int, cfg_dir: str) -> None:
    for task in (LIBERO_TASK, LIBERO_FLOOR):
        _bench_libero_task(rows, task, steps, resets, cfg_dir)


def _bench_libero_task(rows: list[dict[str, Any]], task: str, steps: int, resets: int,
                       cfg_dir: str) -> None:
    import numpy as np
    import torch
    from hevo.core import Case
    from hevo.plugins.simulators import libero as L

    root = L.setup_libero(cfg_dir)
    suite, index = L.split_task(task)
    folder, name = L.FOLDERS[suite], L.SUITES[suite][index][0]
    init = torch.load(str(root / "init_files" / folder / f"{name}.pruned_init"),
                      weights_only=False)
    t = time.perf_counter()
    wrapper = L._SETUP["env_cls"](
        bddl_file_name=str(root / "bddl_files" / folder / f"{name}.bddl"), use_camera_obs=False,
        hard_reset=False, horizon=100000, ignore_done=True, control_freq=20)
    make_s = time.perf_counter() - t
    wrapper.reset()
    k = iter(range(10**6))

    def raw_reset() -> None:  # what LIBERO's evaluations do per episode
        wrapper.reset()
        wrapper.set_init_state(init[next(k) % len(init)])

    zero = np.zeros(7)
    emit(rows, sim="libero", task=task, path="raw", make_s=round(make_s, 2),
         reset_ms=round(median_ms(raw_reset, resets), 1),
         step_ms=round(median_ms(lambda: wrapper.step(zero), steps), 2),
         render_ms=round(median_ms(lambda: wrapper.env.sim.render(
             width=256, height=256, camera_name="agentview", depth=True), 5), 1))
    wrapper.close()
    sim = L.LiberoSimulator(L.LiberoSimulator.Config(config_dir=cfg_dir, max_envs=1))
    t = time.perf_counter()
    scene = sim.open(Case(task=task, seed=0))
    first_s = time.perf_counter() - t
    seeds = iter(range(1, resets + 1))
    reset_ms = median_ms(lambda: sim.open(Case(task=task, seed=next(seeds))), resets)
    scene = sim.open(Case(task=task, seed=0))
    emit(rows, sim="libero", task=task, path="hevo", make_s=round(first_s, 2),
         reset_ms=round(reset_ms, 1),
         step_ms=round(median_ms(lambda: scene.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0),
                                 steps), 2),
         render_ms=round(median_ms(lambda: scene.render("agentview", 256, 256), 5), 1))
    sim.close()


def bench_pybullet(rows: list[dict[str, Any]], steps: int, resets: int) -> None:
    import pybullet as p
    import pybullet_data
    from hevo.core import Case
    from hevo.plugins.simulators import pybullet as PB

    c = p.connect(p.DIRECT)
    p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)

    def raw_reset() -> int:
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.loadURDF("plane.urdf", physicsClientId=c)
        robot = p.loadURDF("franka_panda/panda.urdf", list(PB.BASE_POS), useFixedBase=True,
                           physicsClientId=c)
        for j, q in enumerate(PB.REST_JOINTS):
            p.resetJointState(robot, j, q, physicsClientId=c)
        p.loadURDF("cube_small.urdf", [0, 0, 0.85], physicsClientId=c)
        return int(robot)

    robot = raw_reset()
    reset_ms = median_ms(raw_reset, resets)
    robot = raw_reset()

    def raw_step() -> None:
        pos = p.getLinkState(robot, PB.TCP_LINK, physicsClientId=c)[4]
        sol = p.calculateInverseKinematics(robot, PB.TCP_LINK, [pos[0] + 1e-4, pos[1], pos[2]],
                                           [1, 0, 0, 0], maxNumIterations=60,
                                           physicsClientId=c)
        p.setJointMotorControlArray(robot, list(range(7)), p.POSITION_CONTROL,
                                    targetPositions=list(sol[:7]), physicsClientId=c)
        for _ in range(12):
            p.stepSimulation(physicsClientId=c)

    emit(rows, sim="pybullet", task="lift", path="raw", make_s=0.0,
         reset_ms=round(reset_ms, 1), step_ms=round(median_ms(raw_step, steps), 2),
         render_ms=round(median_ms(lambda: p.getCameraImage(
             256, 256, renderer=p.ER_TINY_RENDERER, physicsClientId=c), 5), 1))
    p.disconnect(physicsClientId=c)
    sim = PB.PybulletSimulator()
    t = time.perf_counter()
    scene = sim.open(Case(task="lift", seed=0))
    first_s = time.perf_counter() - t
    seeds = iter(range(1, resets + 1))
    reset_ms = median_ms(lambda: sim.open(Case(task="lift", seed=next(seeds))), resets)
    scene = sim.open(Case(task="lift", seed=0))
    emit(rows, sim="pybullet", task="lift", path="hevo", make_s=round(first_s, 2),
         reset_ms=round(reset_ms, 1),
         step_ms=round(median_ms(lambda: scene.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -1.0),
                                 steps), 2),
         render_ms=round(median_ms(lambda: scene.render("agentview", 256, 256), 5), 1))
    sim.close()


def bench_campaign(rows: list[dict[str, Any]], b: int, workers: int) -> None:
    """One Champion-Challenger round of the scripted agent on LIBERO tasks (B cases)."""
    from hevo.core.campaign import Campaign
    from hevo.core.plugins import registry, reset_registry
    from hevo.core.spec import load_spec

    tasks = [LIBERO_TASK, LIBERO_FLOOR,
             "libero/spatial/pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate"]
    per = max(1, b // len(tasks))
    with tempfile.TemporaryDirectory(prefix="hevo-bench-") as tmp:
        d = Path(tmp)
        if "libero" not in registry().names("simulator"):
            # until builtin.py registers it: a plugin module the worker processes import too
            (d / "hevo_bench_sims.py").write_text(
                "from hevo.core import hookimpl\n\n\n@hookimpl\n"
                "def hevo_register_simulators():\n"
                "    from hevo.plugins.simulators.libero import LiberoSimulator\n"
                "    return [LiberoSimulator]\n")
            sys.path.insert(0, tmp)
            os.environ["PYTHONPATH"] = os.pathsep.join(
                [tmp, *filter(None, [os.environ.get("PYTHONPATH")])])
            os.environ["HEVO_PLUGINS"] = ",".join(
                [*filter(None, os.environ.get("HEVO_PLUGINS", "").split(",")), "hevo_bench_sims"])
        (d / "spec.yaml").write_text(json.dumps({
            "name": "bench-libero", "seed": 0,
            "harness": {"repo": "harness", "ref": "main", "init_from": "baseline"},
            "simulator": {"type": "libero", "suites": ["goal", "object", "spatial"],
                          "config_dir": str(d / "libero")},
            "interface": {"type": "camera"}, "agent": {"type": "scripted"},
            "optimizer": {"type": "mutate"}, "selector": {"type": "champion_challenger"},
            "executor": {"type": "local", "workers": workers},
            "train": {"tasks": tasks, "seeds": {"start": 0, "count": per}},
            "rounds": 1, "rollout": {"time_limit_s": 600, "max_turns": 80},
            "results_dir": "run"}))
        reset_registry()
        t = time.perf_counter()
        Campaign(load_spec(d / "spec.yaml")).run()
        wall = time.perf_counter() - t
        journal = [json.loads(x) for x in (d / "run" / "journal.jsonl").read_text().splitlines()]
        rollouts = [json.loads(p.read_text()) for p in (d / "run" / "rollouts").rglob("*.json")]
        walls = [r["wall_s"] for r in rollouts]
        wins = sum(bool(r["success"]) for r in rollouts)
        timings = [r.get("timings", {}) for r in journal if r.get("event") == "round"]
        emit(rows, sim="libero", task="campaign", path="hevo", b=per * len(tasks),
             workers=workers, wall_s=round(wall, 1), rollouts=len(rollouts), successes=wins,
             rollout_wall_median_s=round(statistics.median(walls), 2),
             rollout_wall_max_s=round(max(walls), 2), round_timings=timings)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--resets", type=int, default=10)
    ap.add_argument("--only", default="robosuite,libero,pybullet")
    ap.add_argument("--campaign-only", action="store_true")
    ap.add_argument("--no-campaign", action="store_true")
    ap.add_argument("--b", type=int, default=6, help="cases of the LIBERO campaign round")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="hevo-libero-cfg-") as cfg:
        if not a.campaign_only:
            only = set(a.only.split(","))
            if "robosuite" in only:
                bench_robosuite(rows, a.steps, a.resets)
            if "libero" in only:
                bench_libero(rows, a.steps, a.resets, cfg)
            if "pybullet" in only:
                bench_pybullet(rows, a.steps, a.resets)
        if not a.no_campaign:
            bench_campaign(rows, a.b, a.workers)
    print("\n| simulator | task | path | first open / make (s) | reset (ms) | step (ms) | "
          "render 256x256 (ms) |\n|---|---|---|---|---|---|---|")
    for r in rows:
        if r["task"] != "campaign":
            print(f"| {r['sim']} | {r['task'].split('/')[-1][:40]} | {r['path']} | {r['make_s']} "
                  f"| {r['reset_ms']} | {r['step_ms']} | {r['render_ms']} |")
    for r in rows:
        if r["task"] == "campaign":
            print(f"\nLIBERO campaign round, scripted agent: B={r['b']}, {r['workers']} workers, "
                  f"{r['rollouts']} rollouts ({r['successes']} successes) in {r['wall_s']} s; "
                  f"rollout median {r['rollout_wall_median_s']} s, max "
                  f"{r['rollout_wall_max_s']} s")
    sys.stdout.flush()


if __name__ == "__main__":
    main()

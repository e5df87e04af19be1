"""mujoco-warp against the robosuite plugin: world-steps/s, scripted rollouts/s, agreement.

    python benchmarks/bench_mjwarp.py --json                 # everything this machine can run
    python benchmarks/bench_mjwarp.py --json --sizes 1 256 1024 4096 --bundles DIR
    python benchmarks/bench_mjwarp.py --export DIR           # build bundles (needs robosuite)

Sections (each skipped, with the reason in the JSON, where its packages are missing):

* ``physics``: N worlds of Lift stepped by mujoco-warp under robosuite's controller driven by a
  scripted pick (``_mjwarp_ref.pick_policy``): control steps per second times N (world-steps/s),
  physics steps/s, for each N in ``--sizes``.
* ``rollouts_mjwarp``: scripted rollouts per second through hevo's whole rollout path (the
  ``scripted`` agent, the ``baseline`` harness, the ``camera`` interface, the ``mjwarp`` simulator)
  with the ``batched`` executor, ``--rollouts`` of them, ``--concurrency`` at once, in
  ``--processes`` scene worker processes (each with a batch of concurrency/processes worlds).
* ``rollouts_robosuite``: the same jobs on the ``robosuite`` plugin with the ``local`` executor,
  one worker process per CPU core (needs robosuite).
* ``agreement``: the same cases from the same initial states in C MuJoCo (float64, the
  reference controller of ``_mjwarp_ref``) and in mujoco-warp under the same scripted pick:
  the largest state difference after K control steps (arm joints in rad, object position in m)
  and whether the detectors agree at the end, case by case.

The GPU machine it is meant for has no package index and no robosuite: it runs from a bundle
folder (``--bundles``, made with ``--export`` where robosuite is) and the wheels the runbook in
``docs/simulators/mjwarp.md`` lists.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from importlib.resources import files
from pathlib import Path
from typing import Any

#: what the GPU machine lacks (Python 3.12 there; numpy, absl-py, etils, pyyaml, rich, pluggy,
#: numba, scipy, h5py and opencv are on its image)
WHEELS = ("mujoco==3.9.0", "mujoco-warp==3.9.0", "warp-lang==1.13.0", "pydantic==2.14.4",
          "pydantic-core==2.50.5", "annotated-types==0.8.0", "typing-inspection==0.4.5",
          "glfw", "pyopengl", "termcolor")  # termcolor: robosuite imports it, the image lacks it
#: one call carries at most 64 MiB; parts stay well under it with the repository beside them
PART_BYTES = 56 * 1024 * 1024


def pack(out: Path, python: str = "3.12") -> dict[str, Any]:
    """Prepare, where pip and robosuite work, everything the GPU machine needs: wheels, task
    bundles, a trimmed robosuite (the code and only the assets the three tasks load), all in
    one archive cut into parts ``out/p1``, ``out/p2``, ... that travel one call each."""
    import hashlib
    import subprocess
    import tarfile

    stage = out / "stage"
    shutil.rmtree(out, ignore_errors=True)
    (stage / "wheels").mkdir(parents=True)
    subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps",
                    "--only-binary=:all:", "--python-version", python, "--implementation", "cp",
                    *[a for p in ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64",
                                  "manylinux_2_17_x86_64", "manylinux2014_x86_64")
                      for a in ("--platform", p)],
                    "-d", str(stage / "wheels"), *WHEELS], check=True)
    from hevo.plugins.simulators.mjwarp import main as export_main

    export_main(["export", "--out", str(stage / "bundles")])
    import robosuite
    from hevo.plugins.simulators._mjwarp_bundle import ENV_NAMES, _make_env, robosuite_xml

    root = Path(robosuite.__file__).parent
    used: set[Path] = set()
    for task in ENV_NAMES:
        env = _make_env(task, 0)
        import re

        for f in re.findall(r'file="([^"]+)"', robosuite_xml(env)):
            used.add(Path(f).resolve())
        env.close()
    assets = root / "models" / "assets"
    with tarfile.open(stage / "robosuite.tar.xz", "w:xz") as tar:
        for p in sorted(root.rglob("*")):
            if p.is_dir() or "__pycache__" in p.parts:
                continue
            rel = p.relative_to(root.parent)
            if assets in p.parents and p.suffix != ".xml" and p.resolve() not in used:
                continue
            tar.add(p, arcname=str(rel))
    with tarfile.open(out / "all.tar", "w") as tar:  # the wheels are compressed already
        tar.add(stage, arcname="mjw")
    shutil.rmtree(stage)
    blob = (out / "all.tar").read_bytes()
    parts = []
    for i in range(0, len(blob), PART_BYTES):
        d = out / f"p{len(parts) + 1}"
        d.mkdir()
        (d / f"part{len(parts) + 1:02d}").write_bytes(blob[i:i + PART_BYTES])
        parts.append(d.name)
    (out / "all.tar").unlink()
    manifest = {"sha256": hashlib.sha256(blob).hexdigest(), "bytes": len(blob), "parts": parts}
    for d in parts:
        (out / d / "MANIFEST.json").write_text(json.dumps(manifest))
    return manifest


def unpack(stage: Path, site: Path | None) -> None:
    """On the GPU machine: join the parts gathered in ``stage``, check them, install the wheels,
    hevo itself and the trimmed robosuite, and leave the bundles in ``stage/mjw/bundles``.

    Installs into this interpreter's own site-packages unless ``site`` is given: the harness and
    agent hosts start with a clean environment (no PYTHONPATH), so the rollout sections need hevo
    importable without it; with ``site`` (and PYTHONPATH) only ``physics`` and ``agreement`` run.
    Uses nothing but the standard library and pip."""
    import hashlib
    import site as site_mod
    import subprocess
    import tarfile

    manifest = json.loads((stage / "MANIFEST.json").read_text())
    parts = sorted(stage.glob("part*"))
    if len(parts) != len(manifest["parts"]):
        raise SystemExit(f"stage {stage} has {len(parts)} of {len(manifest['parts'])} parts: "
                         "carry the missing ones (the machine went cold between calls?)")
    blob = b"".join(p.read_bytes() for p in parts)
    if hashlib.sha256(blob).hexdigest() != manifest["sha256"]:
        raise SystemExit("the joined parts do not match their checksum")
    (stage / "all.tar").write_bytes(blob)
    with tarfile.open(stage / "all.tar") as tar:
        tar.extractall(stage, filter="data")
    target = site or Path(site_mod.getsitepackages()[0])
    target.mkdir(parents=True, exist_ok=True)
    with tarfile.open(stage / "mjw" / "robosuite.tar.xz") as tar:
        tar.extractall(target, filter="data")
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps",
           "--no-compile", "--no-cache-dir"]
    if site is not None:
        pip += ["--target", str(site)]
    subprocess.run([*pip, *map(str, sorted((stage / "mjw" / "wheels").glob("*.whl")))],
                   check=True)
    repo = Path(__file__).resolve().parent.parent
    subprocess.run([*pip, "--no-build-isolation", str(repo)], check=True)
    print(f"installed into {target}; bundles in {stage / 'mjw' / 'bundles'}")


def _device_info() -> dict[str, Any]:
    info: dict[str, Any] = {"cpu_count": os.cpu_count(), "python": platform.python_version(),
                            "machine": platform.machine()}
    try:
        import mujoco
        import mujoco_warp
        import warp as wp

        wp.config.quiet = True
        wp.init()
        info.update(mujoco=mujoco.__version__, mujoco_warp=mujoco_warp.__version__,
                    warp=wp.__version__,
                    cuda_devices=[wp.get_device(f"cuda:{i}").name
                                  for i in range(wp.get_cuda_device_count())])
    except Exception as e:  # reported, not fatal
        info["mjwarp_error"] = repr(e)
    return info


def _drive(batch: Any, slots: list[int], cube: Any, t_from: int, t_to: int) -> None:
    """Every world runs the scripted pick from step ``t_from`` to ``t_to``, one thread each (the
    way the batched executor's rollouts submit)."""
    import threading

    from hevo.plugins.simulators._mjwarp_ref import pick_policy

    def one(w: int) -> None:
        for t in range(t_from, t_to):
            a, g = pick_policy(t, batch.obs[w, batch.layout.eef_pos], cube[w])
            batch.submit(w, a, g)

    threads = [threading.Thread(target=one, args=(w,)) for w in slots]
    for th in threads:
        th.start()
    for th in threads:
        th.join()


def bench_physics(bundles: Path, sizes: list[int], steps: int, device: str,
                  graph: bool = True) -> list[dict[str, Any]]:
    import numpy as np
    from hevo.plugins.simulators._mjwarp_batch import WorldBatch
    from hevo.plugins.simulators._mjwarp_bundle import load_task
    from hevo.plugins.simulators._mjwarp_init import initial_qpos

    b = load_task("lift", bundles)
    out = []
    for n in sizes:
        t0 = time.perf_counter()
        batch = WorldBatch(b, n, device, 0.05, nconmax=64, njmax=256, graph=graph)
        build_s = time.perf_counter() - t0
        slots = [batch.acquire() for _ in range(n)]
        for w in slots:
            batch.reset(w, initial_qpos(b.meta, b.model, w, 0.02))
        cube = batch.obs[:, batch.layout.body(b.meta["detector"]["cube"])][:, :3].copy()
        # the first step compiles (and on a GPU captures the graph): not timed
        t0 = time.perf_counter()
        _drive(batch, slots, cube, 0, 1)
        first_s = time.perf_counter() - t0
        s0 = batch.steps
        t0 = time.perf_counter()
        _drive(batch, slots, cube, 1, 1 + steps)
        dt = time.perf_counter() - t0
        csteps = batch.steps - s0
        from hevo.plugins.simulators._mjwarp_detect import success

        lifted = success("lift", b.meta, batch.layout, batch.object_classes, batch.obs)
        # the device alone: every world steps, no per-world Python (the stepper is idle)
        hold = {w: (np.zeros(6), 1.0) for w in slots}
        k = max(5, steps // 4)
        t0 = time.perf_counter()
        for _ in range(k):
            batch._do_step(hold)
        dev_dt = time.perf_counter() - t0
        out.append({
            "worlds": n, "device": batch.device, "control_steps": csteps,
            "world_steps_per_s": round(n * steps / dt, 1),
            "physics_steps_per_s": round(n * steps * batch.nsub / dt, 1),
            "ms_per_control_step": round(1000 * dt / max(csteps, 1), 3),
            "full_batches": round(n * steps / max(csteps, 1) / n, 3),
            "build_s": round(build_s, 2), "first_step_s": round(first_s, 2),
            "cuda_graph": batch._graph is not None,
            "device_only_world_steps_per_s": round(n * k / dev_dt, 1),
            "device_only_ms_per_control_step": round(1000 * dev_dt / k, 3),
            "lifted_after": int(np.sum(lifted)) if steps >= 130 else None,
        })
        batch.close()
    return out


def bench_agreement(bundles: Path, cases: int, steps: int, device: str) -> dict[str, Any]:
    import numpy as np
    from hevo.plugins.simulators._mjwarp_batch import WorldBatch
    from hevo.plugins.simulators._mjwarp_bundle import load_task
    from hevo.plugins.simulators._mjwarp_detect import success
    from hevo.plugins.simulators._mjwarp_init import initial_qpos
    from hevo.plugins.simulators._mjwarp_ref import CWorlds, pick_policy

    b = load_task("lift", bundles)
    batch = WorldBatch(b, cases, device, 0.05)
    ref = CWorlds(batch, cases)
    slots = [batch.acquire() for _ in range(cases)]
    lay = batch.layout
    cube_body = b.meta["detector"]["cube"]
    cube_id = b.model.body(cube_body).id
    targets = []
    for w in slots:
        q = initial_qpos(b.meta, b.model, w, 0.02)
        batch.reset(w, q)
        ref.reset(w, q)
        targets.append(ref.d[w].xpos[cube_id].copy())
    diffs = []
    for t in range(steps):
        for w in slots:  # one world at a time: the batch steps each alone (others frozen)
            a, g = pick_policy(t, batch.obs[w, lay.eef_pos], targets[w])
            batch.submit(w, a, g)
            a2, g2 = pick_policy(t, ref.d[w].site_xpos[batch.eef], targets[w])
            ref.step(w, a2, g2)
        if t in (1, 10, 50, steps - 1):
            arm = max(float(np.max(np.abs(batch.obs[w, lay.qpos][batch.arm_qadr]
                                          - ref.d[w].qpos[batch.arm_qadr]))) for w in slots)
            obj = max(float(np.linalg.norm(batch.obs[w, lay.body(cube_body)][:3]
                                           - ref.d[w].xpos[cube_id])) for w in slots)
            diffs.append({"control_steps": t + 1, "max_arm_joint_diff_rad": arm,
                          "max_cube_pos_diff_m": obj})
    warp_ok = success("lift", b.meta, lay, batch.object_classes, batch.obs[slots])
    ref_ok = [bool(ref.d[w].xpos[cube_id][2] > b.meta["table_offset"][2] + 0.04) for w in slots]
    batch.close()
    return {"task": "lift", "cases": cases, "state_diff": diffs,
            "success_mjwarp": [bool(v) for v in warp_ok], "success_c_mujoco": ref_ok,
            "success_agree": int(sum(bool(a) == b_ for a, b_ in zip(warp_ok, ref_ok, strict=True)))}


def _jobs(root: Path, n: int, sim: dict[str, Any], task: str, label: str) -> list[Any]:
    from hevo.core import Case, RolloutJob

    trees = root / "trees"
    tree = trees / "baseline"
    if not tree.exists():
        shutil.copytree(Path(str(files("hevo.harnesses") / "baseline")), tree,
                        ignore=shutil.ignore_patterns("__pycache__"))
    jobs = []
    for s in range(n):
        c = Case(task=task, seed=s)
        jobs.append(RolloutJob(
            case=c, harness_commit="0" * 40, harness_dir=str(tree), run_dir=str(root),
            record_path=str(root / "rollouts" / label / f"{c.slug}.json"),
            components={"simulator": sim, "interface": {"type": "camera"},
                        "agent": {"type": "scripted"}},
            time_limit_s=1800, max_turns=60, seed=s, label=label, retries=0, tree="baseline",
            sandbox={"mode": os.environ.get("HEVO_BENCH_SANDBOX", "off")}))
    return jobs


def bench_rollouts(executor: Any, jobs: list[Any]) -> dict[str, Any]:
    done: list[Any] = []
    t0 = time.perf_counter()
    try:
        outs = executor.run(jobs, lambda job, out: done.append(out))
    finally:
        executor.close()
    dt = time.perf_counter() - t0
    reasons: dict[str, int] = {}
    for o in outs:
        reasons[str(o.rollout.exit_reason)] = reasons.get(str(o.rollout.exit_reason), 0) + 1
    return {"rollouts": len(outs), "wall_s": round(dt, 2),
            "rollouts_per_s": round(len(outs) / dt, 4),
            "successes": sum(o.rollout.success for o in outs), "exit_reasons": reasons,
            "errors": sorted({(o.rollout.error or "")[:300] for o in outs if o.rollout.error})[:3]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--export", type=Path, help="build bundles into this folder and exit")
    ap.add_argument("--bundles", type=Path, default=None, help="bundle folder")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--sizes", type=int, nargs="+", default=None,
                    help="world counts (default: 1 256 1024 4096 on a GPU, 1 4 on a CPU)")
    ap.add_argument("--steps", type=int, default=None, help="timed control steps per size")
    ap.add_argument("--rollouts", type=int, default=None, help="scripted rollouts per executor")
    ap.add_argument("--concurrency", type=int, default=None, help="batched rollouts at once")
    ap.add_argument("--processes", type=int, default=1,
                    help="batched executor's scene worker processes (each its own batch)")
    ap.add_argument("--no-graph", action="store_true", help="step without CUDA graph capture")
    ap.add_argument("--agreement-cases", type=int, default=8)
    ap.add_argument("--agreement-steps", type=int, default=140)
    ap.add_argument("--skip", nargs="*", default=[],
                    choices=["physics", "rollouts_mjwarp", "rollouts_robosuite", "agreement"])
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument("--pack", type=Path, help="prepare the GPU machine's parts here and exit")
    ap.add_argument("--unpack", type=Path, help="join and install the parts gathered here")
    ap.add_argument("--site", type=Path, default=None,
                    help="where --unpack installs (default: this interpreter's site-packages)")
    args = ap.parse_args(argv)
    if args.pack:
        print(json.dumps(pack(args.pack), indent=1))
        return 0
    if args.unpack:
        unpack(args.unpack, args.site)
        return 0

    if args.export:
        from hevo.plugins.simulators.mjwarp import main as export_main

        return export_main(["export", "--out", str(args.export)])
    from hevo.plugins.simulators._mjwarp_bundle import default_dir

    bundles = args.bundles or default_dir()
    info = _device_info()
    gpu = bool(info.get("cuda_devices")) and args.device != "cpu"
    sizes = args.sizes or ([1, 256, 1024, 4096] if gpu else [1, 4])
    steps = args.steps or (200 if gpu else 20)
    n_roll = args.rollouts or (1024 if gpu else 4)
    conc = args.concurrency or min(n_roll, 1024 if gpu else 4)
    report: dict[str, Any] = {"machine": info, "bundles": str(bundles)}

    def section(name: str, fn: Any) -> None:
        if name in args.skip:
            report[name] = {"skipped": "--skip"}
            return
        t0 = time.perf_counter()
        try:
            report[name] = fn()
        except ImportError as e:
            report[name] = {"skipped": f"missing package: {e}"}
        except Exception as e:
            report[name] = {"failed": f"{type(e).__name__}: {e}"}
        print(f"[{name}] {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)

    section("physics", lambda: bench_physics(bundles, sizes, steps, args.device,
                                             graph=not args.no_graph))
    section("agreement", lambda: bench_agreement(bundles, args.agreement_cases,
                                                 args.agreement_steps, args.device))
    root = Path(tempfile.mkdtemp(prefix="bench-mjwarp-"))
    procs = max(1, args.processes)
    sim_mj = {"type": "mjwarp", "worlds": -(-conc // procs), "device": args.device,
              "tasks": ["lift"],
              "bundle_dir": str(bundles), "cuda_graph": not args.no_graph}

    def mj() -> dict[str, Any]:
        from hevo.plugins.executors.batched import BatchedExecutor

        ex = BatchedExecutor(BatchedExecutor.Config(rollouts=conc, processes=procs))
        out = bench_rollouts(ex, _jobs(root, n_roll, sim_mj, "lift", "mjwarp"))
        out["concurrency"] = conc
        out["processes"] = procs
        return out

    def rs() -> dict[str, Any]:
        import robosuite  # noqa: F401  (skip cleanly where it is absent)
        from hevo.plugins.executors.local import LocalExecutor

        workers = os.cpu_count() or 1
        n = max(workers, min(n_roll, 4 * workers))
        ex = LocalExecutor(LocalExecutor.Config(workers=workers))
        out = bench_rollouts(ex, _jobs(root, n, {"type": "robosuite", "tasks": ["lift"]}, "lift",
                                       "robosuite"))
        out["workers"] = workers
        return out

    section("rollouts_mjwarp", mj)
    section("rollouts_robosuite", rs)
    a, b = report.get("rollouts_mjwarp", {}), report.get("rollouts_robosuite", {})
    if "rollouts_per_s" in a and "rollouts_per_s" in b:
        report["speedup_rollouts"] = round(a["rollouts_per_s"] / b["rollouts_per_s"], 2)
    shutil.rmtree(root, ignore_errors=True)
    text = json.dumps(report, indent=1)
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

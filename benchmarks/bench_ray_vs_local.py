"""Evaluations of N cases on a local Ray cluster against the local executor, with the same number
of workers (CPUs), on this machine.

    .venv/bin/python benchmarks/bench_ray_vs_local.py --sim fake --delay 0.1 --n 100
    .venv/bin/python benchmarks/bench_ray_vs_local.py --sim fake --delay 0 --n 100
    .venv/bin/python benchmarks/bench_ray_vs_local.py --sim robosuite --n 100

``--sim fake``: hevo.testing's fakes, the fake agent sleeping ``--delay`` s before each of its 5
tool calls (a fixed rollout cost; 0 leaves the per-rollout overhead alone). ``--sim robosuite``:
the real robosuite simulator, camera interface and scripted agent on the baseline harness (tasks
lift and stack).

Each executor runs a campaign of 0 rounds with the cache off, which makes two evaluations of N
cases each: the baseline on the training cases (workers start cold) and then on N held-out cases
(workers warm, as in every later evaluation of a campaign). Their wall times are read from the
journal (evaluation_started to evaluation_finished). Ray runs on a one-node cluster that this
benchmark starts with ``ray start --head`` (``--num-cpus`` = workers) and stops at the end; the
executor connects to it by address, so the cluster's start is paid once, outside the numbers,
as on a real cluster. The robosuite plugin module reaches Ray's workers through runtime_env
py_modules (no shared file system assumed); the local workers import it directly.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

_PLUGIN = '''"""Registers robosuite, camera and scripted for the benchmark where builtin does not."""
from hevo.core import hookimpl
from hevo.plugins import builtin


def _unless_builtin(hook, cls):
    return [] if getattr(builtin, hook)() else [cls]


@hookimpl
def hevo_register_simulators():
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator
    return _unless_builtin("hevo_register_simulators", RobosuiteSimulator)


@hookimpl
def hevo_register_interfaces():
    from hevo.plugins.interfaces.camera import CameraInterface
    return _unless_builtin("hevo_register_interfaces", CameraInterface)


@hookimpl
def hevo_register_agents():
    from hevo.plugins.agents.scripted import ScriptedAgent
    return _unless_builtin("hevo_register_agents", ScriptedAgent)
'''


class _RegisterRay:
    def __init__(self) -> None:
        from hevo.core import hookimpl

        def hevo_register_executors() -> list[type[Any]]:
            from hevo.plugins.executors.ray import RayExecutor

            return [RayExecutor]

        self.hevo_register_executors = hookimpl(hevo_register_executors)


def _registry() -> Any:
    from hevo.core.plugins import Registry

    reg = Registry()
    return reg if "ray" in reg.names("executor") else Registry(extra=[_RegisterRay()])


def _spec(sim: str, n: int, delay: float, executor: dict[str, Any], results: str) -> str:
    if sim == "fake":
        parts = {"simulator": "{type: fake}", "interface": "{type: fake}",
                 "agent": f"{{type: fake_agent, noise: 0.0, delay_s: {delay}}}",
                 "tasks": "[lift, lift_high]", "rollout": "{time_limit_s: 120}"}
    else:
        parts = {"simulator": "{type: robosuite}", "interface": "{type: camera}",
                 "agent": "{type: scripted}", "tasks": "[lift, stack]",
                 "rollout": "{time_limit_s: 300, max_turns: 80}"}
    return f"""
name: bench-{results}
harness: {{repo: harness}}
simulator: {parts['simulator']}
interface: {parts['interface']}
agent: {parts['agent']}
optimizer: {{type: fake_opt}}
selector: {{type: champion_challenger}}
executor: {json.dumps(executor)}
train: {{tasks: {parts['tasks']}, seeds: {{count: {n // 2}}}}}
heldout: {{tasks: {parts['tasks']}, seeds: {{start: 1000, count: {n // 2}}}}}
rounds: 0
rollout: {parts['rollout']}
cache: {{enabled: false}}
results_dir: {results}
"""


def _measure(d: Path, label: str, executor: dict[str, Any], a: argparse.Namespace
             ) -> list[dict[str, Any]]:
    from hevo.core.campaign import Campaign
    from hevo.core.spec import load_spec

    spec = d / f"{label}.yaml"
    spec.write_text(_spec(a.sim, a.n, a.delay, executor, f"run-{label}"))
    reg = _registry()
    Campaign(load_spec(spec, registry=reg), reg=reg).run()
    journal = [json.loads(x) for x in (d / f"run-{label}" / "journal.jsonl").read_text()
               .splitlines()]
    rows = []
    for k, ev in enumerate(r for r in journal if r["event"] == "evaluation_finished"):
        t0 = next(r["t"] for r in journal
                  if r["event"] == "evaluation_started" and r["label"] == ev["label"])
        rollouts = [r for r in journal if r["event"] == "rollout" and r["label"] == ev["label"]]
        walls = [r["wall_s"] for r in rollouts]
        rows.append({"executor": label, "evaluation": "cold" if k == 0 else "warm",
                     "eval_s": round(ev["t"] - t0, 2), "n": len(rollouts),
                     "successes": sum(r["success"] for r in rollouts),
                     "infra_error": sum(r["exit_reason"] == "infra_error" for r in rollouts),
                     "retries": sum(r["attempts"] - 1 for r in rollouts),
                     "rollout_s_median": round(statistics.median(walls), 3),
                     "rollout_s_sum": round(sum(walls), 1)})
    return rows


def _session_pids(sid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[3]) == sid:
                    out.append(int(p.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _start_head(cpus: int) -> tuple[subprocess.Popen[bytes], str, float]:
    """A one-node Ray cluster, as `ray start --head` on a real head node; returns when it
    accepts drivers."""
    import ray

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t = time.monotonic()
    proc = subprocess.Popen(
        [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block",
         f"--port={port}", f"--num-cpus={cpus}", "--include-dashboard=false",
         "--disable-usage-stats", "--node-ip-address=127.0.0.1",
         "--object-store-memory=128000000"],
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    address = f"127.0.0.1:{port}"
    for _ in range(120):
        try:
            ray.init(address=address, logging_level="WARNING", log_to_driver=False)
            ok = ray.cluster_resources().get("CPU", 0) >= cpus
            ray.shutdown()
            if ok:
                break
        except Exception:
            pass
        time.sleep(0.5)
    return proc, address, time.monotonic() - t


def _stop_head(proc: subprocess.Popen[bytes]) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in _session_pids(proc.pid):
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        try:
            proc.wait(3)
        except subprocess.TimeoutExpired:
            pass


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim", choices=["fake", "robosuite"], default="fake")
    ap.add_argument("--n", type=int, default=100, help="cases (even)")
    ap.add_argument("--workers", type=int, default=2, help="local workers = Ray CPUs")
    ap.add_argument("--delay", type=float, default=0.1, help="fake agent: sleep per tool call")
    ap.add_argument("--repeat", type=int, default=1, help="alternate local/ray this many times")
    ap.add_argument("--only", choices=["local", "ray"], default=None)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        mods = d / "mods" / "hevo_bench_plugins"
        mods.mkdir(parents=True)
        (mods / "__init__.py").write_text(_PLUGIN)
        sys.path.insert(0, str(mods.parent))  # the local executor's spawned workers inherit it
        plugins = ["hevo.testing.plugin"] + (["hevo_bench_plugins"] if a.sim == "robosuite" else [])
        os.environ["HEVO_PLUGINS"] = ",".join(plugins)
        os.environ["HEVO_DISABLE_PLUGIN_AUTOLOAD"] = "1"
        from importlib.resources import files

        from hevo.core.harness import init_harness

        src = files("hevo.testing") / "fake_harness" if a.sim == "fake" else \
            files("hevo.harnesses") / "baseline"
        init_harness(d / "harness", str(src))
        head, address, head_s = _start_head(a.workers)
        rows: list[dict[str, Any]] = []
        try:
            for i in range(a.repeat):
                for which in ("local", "ray"):
                    if a.only and which != a.only:
                        continue
                    if which == "local":
                        ex: dict[str, Any] = {"type": "local", "workers": a.workers}
                    else:
                        ex = {"type": "ray", "address": address, "num_cpus": 1}
                        if a.sim == "robosuite":
                            ex["runtime_env"] = {"py_modules": [str(mods)]}
                    for row in _measure(d, f"{which}{i}", ex, a):
                        rows.append(row)
                        print(json.dumps(row), flush=True)
        finally:
            _stop_head(head)
    load = os.getloadavg()
    what = (f"fakes, fake agent {5 * a.delay:g} s per rollout (5 tool calls x {a.delay:g} s)"
            if a.sim == "fake" else "robosuite + camera + scripted agent, baseline harness")
    print(f"\n{a.n} cases, {what}, {a.workers} workers; Ray head start {head_s:.1f} s "
          f"(once per cluster); load average after {load[0]:.1f}")
    for state in ("cold", "warm"):
        lo = [r["eval_s"] for r in rows if r["executor"].startswith("local")
              and r["evaluation"] == state]
        ra = [r["eval_s"] for r in rows if r["executor"].startswith("ray")
              and r["evaluation"] == state]
        line = f"  {state} workers:"
        if lo:
            line += f" local {statistics.median(lo):.2f} s"
        if ra:
            line += f", ray {statistics.median(ra):.2f} s"
        if lo and ra:
            m_lo, m_ra = statistics.median(lo), statistics.median(ra)
            line += (f", ray/local {m_ra / m_lo:.3f} ({(m_ra - m_lo) * a.workers / a.n * 1000:+.0f}"
                     " ms of worker time per rollout)")
        print(line)


if __name__ == "__main__":
    main()

"""Executor ``ray`` on a real local Ray (2 CPUs): a campaign, a worker killed mid-rollout, time
limits, cancellation, draining, and an existing cluster reached by its address.

Ray's processes are always stopped: the executor stops the Ray it started, the shared fixture
shuts its Ray down at the end of the module, and the ``ray start`` head is killed by session.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

ray = pytest.importorskip("ray")

from hevo.core import Case, Executor, PluginError, Rollout, RolloutJob, RolloutOutcome, hookimpl  # noqa: E402
from hevo.core.campaign import Campaign, NullReporter  # noqa: E402
from hevo.core.harness import init_harness  # noqa: E402
from hevo.core.plugins import Registry  # noqa: E402
from hevo.core.records import read_record, store_outcome  # noqa: E402
from hevo.core.spec import load_spec  # noqa: E402
from hevo.plugins.executors.ray import RayExecutor, pack_tree, unpack_tree  # noqa: E402
from hevo.testing import check_plugin  # noqa: E402

FAKE_HARNESS = Path(__file__).parents[3] / "testing" / "fake_harness"
COMPONENTS = {"simulator": {"type": "fake"}, "interface": {"type": "fake"}}
SHIPPED = """from hevo.core import hookimpl
from hevo.testing.fakes import FakeAgent


class ShippedAgent(FakeAgent):
    name = "shipped_agent"


@hookimpl
def hevo_register_agents():
    return [ShippedAgent]
"""


class _RegisterRay:
    """Registers the executor in-process until plugins/builtin.py does (the workers never need
    it: they build the simulator, interface and agent only)."""

    @hookimpl
    def hevo_register_executors(self) -> list[type[Executor]]:
        return [RayExecutor]


def _registry() -> Registry:
    names = Registry().names("executor")
    return Registry() if "ray" in names else Registry(extra=[_RegisterRay()])


def _harness_src(tmp: Path) -> Path:
    """The fake harness, plus a screenshot per ``locate`` (so rollouts have frames) and a line
    that names this copy (so the tree the workers unpacked can be found)."""
    src = tmp / "harness-src"
    shutil.copytree(FAKE_HARNESS, src, ignore=shutil.ignore_patterns("__pycache__"))
    tools = (src / "tools.py").read_text()
    tools = tools.replace("        pts = controls.object_points(name)",
                          "        controls.screenshot()\n        pts = controls.object_points(name)")
    (src / "tools.py").write_text(f"# this copy: {tmp}\n" + tools)
    return src


def _trace(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def _gone(pid: int, within_s: float = 10.0) -> bool:
    end = time.monotonic() + within_s
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:  # a zombie awaiting its reaper counts as stopped
            if Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z":
                return True
        except OSError:
            return True
        time.sleep(0.1)
    return False


def _jobs(tmp: Path, agent: dict[str, Any], n: int, time_limit_s: float = 60,
          task: str = "lift") -> list[RolloutJob]:
    """Jobs on the fakes; ``trace_file`` goes to the simulator, which runs in the scene worker
    (the process these tests kill and look for)."""
    run = tmp / "run"
    agent = dict(agent)
    sim = {"type": "fake", **({"trace_file": agent.pop("trace_file")}
                              if "trace_file" in agent else {})}
    comps = {**COMPONENTS, "simulator": sim, "agent": {"type": "fake_agent", **agent}}
    return [RolloutJob(case=Case(task=task, seed=i), harness_commit="c0ffee",
                       harness_dir=str(FAKE_HARNESS), run_dir=str(run),
                       record_path=str(run / "rollouts" / "L" / f"{task}__{i}.json"),
                       components=comps, time_limit_s=time_limit_s, max_turns=20, seed=i,
                       label="L", retries=1, tree="fake", campaign="t") for i in range(n)]


def _storing(got: list[Rollout]) -> Callable[[RolloutJob, RolloutOutcome], None]:
    """The driver's part of on_done: store the outcome, keep the record."""
    def on_done(job: RolloutJob, outcome: RolloutOutcome) -> None:
        got.append(store_outcome(Path(job.run_dir), job, outcome))
    return on_done


@pytest.fixture(scope="module")
def _ray_module() -> Iterator[None]:
    yield
    if ray.is_initialized():
        ray.shutdown()


@pytest.fixture
def local_ray(_ray_module: None) -> None:
    """One local Ray (2 CPUs) shared by the tests that use it; the executor connects to it
    instead of starting its own."""
    if not ray.is_initialized():
        ray.init(address="local", num_cpus=2, object_store_memory=100 * 2**20,
                 include_dashboard=False, log_to_driver=False, logging_level="WARNING")


def test_config_is_a_valid_plugin() -> None:
    check_plugin(RayExecutor)
    with pytest.raises(ValueError):
        RayExecutor.Config(num_cpu=1)  # type: ignore[call-arg]


def test_pack_tree_is_content_addressed(tmp_path: Path) -> None:
    src = _harness_src(tmp_path)
    (src / ".git").write_text("gitdir: /somewhere/on/the/driver\n")
    a = pack_tree(src)
    os.utime(src / "tools.py", (1, 1))
    assert pack_tree(src) == a  # times and owners do not enter the digest
    import hashlib

    dest = unpack_tree(a, hashlib.sha256(a).hexdigest())
    assert (dest / "tools.py").read_text() == (src / "tools.py").read_text()
    assert not (dest / ".git").exists()
    assert unpack_tree(a, hashlib.sha256(a).hexdigest()) == dest


def test_a_harness_folder_another_user_made_is_refused(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """In a shared /tmp another local user can make hevo's folder first and plant a tree under
    the digest a worker will ask for: a folder that is not the worker's own is refused."""
    import hashlib

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    data = pack_tree(_harness_src(tmp_path / "src"))
    digest = hashlib.sha256(data).hexdigest()
    planted = tmp_path / f"hevo-ray-{os.getuid()}" / "harness" / digest[:20]
    planted.mkdir(parents=True)
    (planted / "tools.py").write_text("# not the campaign's harness\n")
    os.chown(planted.parent.parent, 4242, 4242)
    with pytest.raises(PluginError, match="not this user's own folder"):
        unpack_tree(data, digest)
    os.chown(planted.parent.parent, os.getuid(), os.getgid())
    planted.parent.chmod(0o777)  # ours, but anyone may write in it
    with pytest.raises(PluginError, match="not this user's own folder"):
        unpack_tree(data, digest)


@pytest.mark.slow
def test_campaign_on_a_local_ray_hevo_starts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             fake_campaign: Callable[..., Any]) -> None:
    """A whole campaign (baseline, two rounds, held-out) with every rollout a Ray task on a
    local Ray that the executor starts and stops; the harness reaches the workers as bytes, and
    a plugin module through runtime_env py_modules."""
    if ray.is_initialized():
        ray.shutdown()  # this test is about the Ray the executor owns
    init_harness(tmp_path / "harness", str(_harness_src(tmp_path)))
    # a plugin module that only the driver has: the workers get it through runtime_env
    mod = tmp_path / "mods" / "hevo_test_shipped"
    mod.mkdir(parents=True)
    (mod / "__init__.py").write_text(SHIPPED)
    monkeypatch.syspath_prepend(str(mod.parent))
    monkeypatch.setenv("HEVO_PLUGINS", "hevo.testing.plugin,hevo_test_shipped")
    fc = fake_campaign(agent={"type": "shipped_agent", "noise": 0.0},
                       executor={"type": "ray", "local_num_cpus": 2, "runtime_env": {
                           "py_modules": [str(mod)]}})
    reg = _registry()
    result = Campaign(load_spec(fc.spec_path, registry=reg), reg=reg).run()
    assert not ray.is_initialized()  # close() stopped the Ray it started
    assert result.stopped is None and fc.events("campaign_finished")
    rollouts = fc.events("rollout")
    keys = [(e["label"], e["case"]) for e in rollouts]
    assert len(keys) == len(set(keys)) >= 4 + 2
    for e in rollouts:
        r = read_record(fc.run_dir / "rollouts" / e["label"] / f"{Case.parse(e['case']).slug}.json")
        assert r is not None and r.exit_reason.value == e["exit_reason"]
        if not e.get("cached"):
            assert r.frames, "the driver wrote the frames the worker sent back"
        for f in r.frames:
            assert (fc.run_dir / f).is_file()
    # the workers ran the tree they unpacked from the bytes (the driver's folders are not in the
    # sandbox), readable by the sandbox's own uid
    base = Path(tempfile.gettempdir()) / f"hevo-ray-{os.getuid()}" / "harness"
    ours = [d for d in base.iterdir()
            if (d / "tools.py").is_file() and f"# this copy: {tmp_path}\n" in (d / "tools.py").read_text()]
    assert ours and all(d.stat().st_mode & 0o777 == 0o755 for d in ours)


@pytest.mark.slow
def test_a_worker_killed_mid_rollout_is_retried_and_recorded_once(
        local_ray: None, tmp_path: Path, fake_campaign: Callable[..., Any]) -> None:
    trace = tmp_path / "trace.jsonl"
    fc = fake_campaign(
        agent={"type": "fake_agent", "noise": 0.0, "delay_s": 0.4},
        simulator={"type": "fake", "trace_file": str(trace)},
        executor={"type": "ray"}, rounds=0, heldout=None)
    killed: dict[str, Any] = {}

    def killer() -> None:  # SIGKILL the worker of the first rollout, in its second tool call
        end = time.monotonic() + 60
        while time.monotonic() < end and not killed:
            lines = _trace(trace)
            if lines:
                time.sleep(0.5)
                os.kill(lines[0]["pid"], signal.SIGKILL)
                killed.update(lines[0])
            time.sleep(0.05)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    reg = _registry()
    c = Campaign(load_spec(fc.spec_path, registry=reg), reg=reg)
    result = c.run()
    th.join(5)
    assert killed, "no rollout started"
    assert result.stopped is None and fc.events("campaign_finished")
    rollouts = fc.events("rollout")
    keys = Counter((e["label"], e["case"]) for e in rollouts)
    assert len(keys) == 4 and set(keys.values()) == {1}  # every rollout recorded exactly once
    by_case = {e["case"]: e for e in rollouts}
    assert by_case[killed["case"]]["attempts"] == 2
    assert all(e["attempts"] == 1 for k, e in by_case.items() if k != killed["case"])
    runs = Counter(line["case"] for line in _trace(trace))
    assert runs[killed["case"]] == 2 and all(n == 1 for k, n in runs.items() if k != killed["case"])
    lost = c.executor.lost  # type: ignore[attr-defined]
    assert [x["case"] for x in lost] == [killed["case"]] and lost[0]["pid"] == killed["pid"]
    assert "worker process died" in lost[0]["error"]
    r = read_record(fc.run_dir / "rollouts" / rollouts[0]["label"]
                    / f"{Case.parse(killed['case']).slug}.json")
    assert r is not None and r.attempts == 2
    assert r.timeline[0].kind == "note" and "attempt 1 lost" in r.timeline[0].text


class _Interrupt(NullReporter):
    """Ctrl-C on the driver after ``n`` rollouts were recorded."""

    def __init__(self, n: int) -> None:
        self.n = n

    def rollout_finished(self, label: str, rollout: Rollout) -> None:
        self.n -= 1
        if self.n == 0:
            raise KeyboardInterrupt


@pytest.mark.slow
def test_a_campaign_interrupted_on_the_driver_resumes(
        local_ray: None, tmp_path: Path, fake_campaign: Callable[..., Any]) -> None:
    trace = tmp_path / "trace.jsonl"
    fc = fake_campaign(
        agent={"type": "fake_agent", "noise": 0.0, "delay_s": 0.2},
        simulator={"type": "fake", "trace_file": str(trace)},
        executor={"type": "ray"}, rounds=0, heldout=None)
    reg = _registry()
    with pytest.raises(KeyboardInterrupt):
        Campaign(load_spec(fc.spec_path, registry=reg), reporter=_Interrupt(2), reg=reg).run()
    first = {e["case"] for e in fc.events("rollout")}
    started = {x["case"]: x["pid"] for x in _trace(trace)}
    assert len(first) == 2
    assert all(_gone(pid) for case, pid in started.items() if case not in first)
    result = Campaign(load_spec(fc.spec_path, registry=reg), reg=reg).run()
    assert result.stopped is None and fc.events("campaign_finished")
    keys = Counter((e["label"], e["case"]) for e in fc.events("rollout"))
    assert len(keys) == 4 and set(keys.values()) == {1}
    runs = Counter(x["case"] for x in _trace(trace))
    assert all(runs[c] == 1 for c in first)  # finished rollouts are never run again
    assert set(runs) == {c for _, c in keys}


@pytest.mark.slow
def test_time_limit_cancels_the_task_and_kills_the_worker(local_ray: None,
                                                         tmp_path: Path) -> None:
    trace = tmp_path / "trace.jsonl"
    # long enough for the scene to open (the trace line) on a loaded machine
    jobs = _jobs(tmp_path, {"hang_on": ["lift:0"], "trace_file": str(trace)}, 2,
                 time_limit_s=5)
    ex = RayExecutor(RayExecutor.Config(grace_s=0.5))
    got: list[Rollout] = []
    out = ex.run(jobs, _storing(got))
    assert sorted(o.rollout.case.key for o in out) == ["lift:0", "lift:1"] == sorted(
        r.case.key for r in got)
    hung = next(r for r in got if r.case.key == "lift:0")
    assert hung.exit_reason.value == "time_limit" and "killed" in (hung.error or "")
    assert 5 <= hung.wall_s < 30
    rec = read_record(Path(jobs[0].record_path))
    assert rec is not None and rec.exit_reason.value == "time_limit"
    pid = next(x["pid"] for x in _trace(trace) if x["case"] == "lift:0")
    assert _gone(pid)
    ex.close()
    assert ray.is_initialized()  # a Ray it did not start is left alone


@pytest.mark.slow
def test_should_stop_cancels_the_rollouts_in_flight(local_ray: None, tmp_path: Path) -> None:
    trace = tmp_path / "trace.jsonl"
    jobs = _jobs(tmp_path, {"hang_on": [f"lift:{i}" for i in range(4)],
                            "trace_file": str(trace)}, 4)
    ex = RayExecutor()
    t0 = time.monotonic()
    out = ex.run(jobs, lambda j, o: None, should_stop=lambda: len(_trace(trace)) >= 2)
    assert out == [] and time.monotonic() - t0 < 30
    pids = [x["pid"] for x in _trace(trace)]
    assert len(pids) == 2  # the queued two never started
    assert all(_gone(p) for p in pids)
    assert not any(Path(j.record_path).exists() for j in jobs)


@pytest.mark.slow
def test_should_drain_starts_nothing_new(local_ray: None, tmp_path: Path) -> None:
    jobs = _jobs(tmp_path, {"delay_s": 0.2}, 5)
    ex = RayExecutor(RayExecutor.Config(max_concurrent=2))
    got: list[Rollout] = []
    out = ex.run(jobs, _storing(got), should_drain=lambda: len(got) >= 1)
    # the ones in flight finish; nothing else starts
    assert 2 <= len(out) <= 3 and [o.rollout.case for o in out] == [r.case for r in got]
    assert all(r.exit_reason.value == "done" for r in got)


@pytest.mark.slow
def test_workers_that_cannot_build_the_plugins_fail_fast(local_ray: None,
                                                         tmp_path: Path) -> None:
    jobs = _jobs(tmp_path, {}, 1)
    jobs = [dataclasses.replace(j, components={**j.components, "simulator": {"type": "nope"}})
            for j in jobs]
    with pytest.raises(PluginError, match=r"cannot build simulator 'nope'.*fake"):
        RayExecutor().run(jobs, lambda r: None)


@pytest.mark.slow
def test_local_paths_in_runtime_env_need_the_executor_to_connect(local_ray: None,
                                                                 tmp_path: Path) -> None:
    ex = RayExecutor(RayExecutor.Config(runtime_env={"py_modules": [str(tmp_path)]}))
    with pytest.raises(PluginError, match="cannot give the runtime_env to the job"):
        ex.run(_jobs(tmp_path, {}, 1), lambda j, o: None)


@pytest.mark.slow
def test_a_request_no_node_fits_is_an_error(local_ray: None, tmp_path: Path) -> None:
    with pytest.raises(PluginError, match="no node of the cluster fits"):
        RayExecutor(RayExecutor.Config(num_gpus=1)).run(_jobs(tmp_path, {}, 1), lambda r: None)


DRIVER = """
import sys
from pathlib import Path
from hevo.core import Case, RolloutJob
from hevo.plugins.executors.ray import RayExecutor
run, harness, trace = map(Path, sys.argv[1:4])
agent = {"type": "fake_agent", "hang_on": ["lift:0", "lift:1"]}
jobs = [RolloutJob(case=Case(task="lift", seed=i), harness_commit="c0ffee",
                   harness_dir=str(harness), run_dir=str(run),
                   record_path=str(run / f"lift__{i}.json"), time_limit_s=600, max_turns=20,
                   components={"simulator": {"type": "fake", "trace_file": str(trace)},
                               "interface": {"type": "fake"}, "agent": agent}, seed=i,
                   tree="fake", campaign="t") for i in range(2)]
RayExecutor().run(jobs, lambda j, o: print(o.rollout.case))
"""


def _descendants(root: int) -> dict[int, str]:
    """pid -> start time of every process below ``root``."""
    table = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                v = (p / "stat").read_text().rsplit(")", 1)[1].split()
                table[int(p.name)] = (int(v[1]), v[19])
            except (OSError, IndexError, ValueError):
                pass
    out, todo = {}, [root]
    while todo:
        x = todo.pop()
        for pid, (ppid, start) in table.items():
            if ppid == x and pid not in out:
                out[pid] = start
                todo.append(pid)
    return out


def _alive(pid: int, start: str) -> bool:
    """The process that had this PID and start time still runs (not a zombie)."""
    try:
        v = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return v[19] == start and v[0] != "Z"


@pytest.mark.slow
def test_a_driver_killed_with_sigkill_leaves_no_ray_process_behind(tmp_path: Path) -> None:
    trace = tmp_path / "trace.jsonl"
    drv = subprocess.Popen([sys.executable, "-c", DRIVER, str(tmp_path / "run"),
                            str(FAKE_HARNESS), str(trace)], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 90
        while len(_trace(trace)) < 2 and time.monotonic() < end and drv.poll() is None:
            time.sleep(0.2)
        assert len(_trace(trace)) == 2, "the rollouts did not start"
        below = _descendants(drv.pid)
        assert len(below) >= 5  # gcs, raylet, agents, two workers, the watcher
    finally:
        drv.kill()
        drv.wait()
    end = time.monotonic() + 30
    left = below
    while left and time.monotonic() < end:
        time.sleep(0.5)
        left = {p: s for p, s in below.items() if _alive(p, s)}
    assert not left, f"left behind: {sorted(left)}"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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


@pytest.fixture
def ray_head() -> Iterator[str]:
    """An existing one-node cluster started with `ray start --head`, as a user would; every
    process it started (its session) is killed afterwards."""
    if ray.is_initialized():
        ray.shutdown()
    port = _free_port()
    exe = Path(sys.executable).with_name("ray")
    proc = subprocess.Popen(
        [str(exe), "start", "--head", "--block", f"--port={port}", "--num-cpus=1",
         "--include-dashboard=false", "--disable-usage-stats", "--node-ip-address=127.0.0.1",
         "--object-store-memory=100000000", "--resources={\"sim\": 4}"],
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        if ray.is_initialized():
            ray.shutdown()
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid in _session_pids(proc.pid):
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            try:
                proc.wait(2)
            except subprocess.TimeoutExpired:
                pass
        assert not [p for p in _session_pids(proc.pid) if not _gone(p, 5)]


@pytest.mark.slow
def test_an_existing_cluster_by_address_with_custom_resources(ray_head: str,
                                                              tmp_path: Path) -> None:
    trace = tmp_path / "trace.jsonl"
    ex = RayExecutor(RayExecutor.Config(address=ray_head, resources={"sim": 1}, num_cpus=0.25))
    end = time.monotonic() + 60
    while True:  # the head takes a few seconds to accept drivers
        try:
            assert ex.capacity() == 4  # 4 "sim" on the node, 1 a rollout
            break
        except PluginError:
            if time.monotonic() > end:
                raise
            time.sleep(1)
    out = [o.rollout for o in ex.run(_jobs(tmp_path, {"trace_file": str(trace)}, 3),
                                     lambda j, o: None)]
    ex.close()
    assert sorted(r.case.key for r in out) == ["lift:0", "lift:1", "lift:2"]
    assert all(r.exit_reason.value == "done" for r in out)
    assert not ray.is_initialized()  # disconnected; the cluster itself is the user's

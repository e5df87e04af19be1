"""The batched executor: a whole campaign round through it (on the fakes, so it runs in any
venv), the executor contract (outcomes with their jobs, nothing written by workers, a dying
worker's rollouts retried, cancellation), and a batch of real mjwarp rollouts on the CPU where
mujoco-warp is installed."""

from __future__ import annotations

import importlib.util
import shutil
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
from conftest import FAKE_HARNESS
from hevo.core import Case, ExitReason, RolloutJob, RolloutOutcome
from hevo.plugins.executors.batched import BatchedExecutor

pytestmark = pytest.mark.timeout(600)


def _job(tmp_path: Path, harness: Path, case: str, **agent: Any) -> RolloutJob:
    c = Case.parse(case)
    return RolloutJob(
        case=c, harness_commit="f" * 40, harness_dir=str(harness), run_dir=str(tmp_path),
        record_path=str(tmp_path / "rollouts" / "t" / f"{c.slug}.json"),
        components={"simulator": {"type": "fake"}, "interface": {"type": "fake"},
                    "agent": {"type": "fake_agent", **agent}},
        time_limit_s=60, max_turns=50, seed=1, label="t", retries=1, tree=harness.name,
        sandbox={"mode": "off"})


@pytest.fixture
def harness(tmp_path: Path) -> Path:
    dst = tmp_path / "trees" / "fake"
    shutil.copytree(FAKE_HARNESS, dst, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def test_campaign_round_through_the_batched_executor(fake_campaign: Any) -> None:
    c = fake_campaign(rounds=1, executor={"type": "batched", "rollouts": 4},
                      sandbox={"mode": "off"})
    result = c.run()
    assert len(result.rounds) == 1 and result.stopped is None
    r = result.rounds[0]
    assert r.decision is not None
    # the four train cases of both evaluations were run and stored by the driver
    stored = sorted(p.name for p in (c.run_dir / "rollouts").rglob("*.json"))
    assert len(stored) >= 8


def test_outcomes_come_with_their_jobs(tmp_path: Path, harness: Path) -> None:
    jobs = [_job(tmp_path, harness, f"lift:{s}") for s in range(5)]
    seen: list[tuple[RolloutJob, RolloutOutcome]] = []
    ex = BatchedExecutor(BatchedExecutor.Config(rollouts=3))
    try:
        outs = ex.run(jobs, lambda j, o: seen.append((j, o)))
    finally:
        ex.close()
    assert len(outs) == 5 and len(seen) == 5
    for j, o in seen:
        assert o.rollout.case == j.case and o.rollout.exit_reason == ExitReason.done
    assert not (tmp_path / "rollouts").exists()  # the worker wrote nothing


def test_processes_share_the_rollouts_out(tmp_path: Path, harness: Path) -> None:
    """With ``processes: 2`` the rollouts run in two scene workers (each opening its own
    scenes), at most rollouts/processes at once in each, and still come back with their jobs."""
    import json

    trace = tmp_path / "opened.jsonl"
    jobs = [_job(tmp_path, harness, f"lift:{s}", delay_s=0.2) for s in range(6)]
    for j in jobs:
        j.components["simulator"]["trace_file"] = str(trace)
    seen: list[tuple[RolloutJob, RolloutOutcome]] = []
    ex = BatchedExecutor(BatchedExecutor.Config(rollouts=4, processes=2))
    try:
        outs = ex.run(jobs, lambda j, o: seen.append((j, o)))
    finally:
        ex.close()
    assert len(outs) == 6
    for j, o in seen:
        assert o.rollout.case == j.case and o.rollout.exit_reason == ExitReason.done
    opened = [json.loads(line) for line in trace.read_text().splitlines()]
    assert sorted(r["case"] for r in opened) == sorted(j.case.key for j in jobs)
    assert len({r["pid"] for r in opened}) == 2  # both workers served rollouts


def test_a_dying_worker_ends_only_its_own_rollouts(tmp_path: Path, harness: Path) -> None:
    """Two scene workers; the one that opens lift:0 dies there (once). Its rollouts end with
    infra_error and are retried in a fresh worker; the other worker's rollouts run on, once."""
    import json

    trace, once = tmp_path / "opened.jsonl", tmp_path / "died"
    jobs = [_job(tmp_path, harness, f"lift:{s}", delay_s=0.3) for s in range(6)]
    for j in jobs:
        j.components["simulator"].update(trace_file=str(trace), die_on=["lift:0"],
                                         die_once_dir=str(once))
    ex = BatchedExecutor(BatchedExecutor.Config(rollouts=4, processes=2))
    try:
        outs = {o.rollout.case.key: o.rollout for o in ex.run(jobs, lambda j, o: None)}
    finally:
        ex.close()
    assert sorted(outs) == [j.case.key for j in jobs]
    assert all(r.exit_reason == ExitReason.done for r in outs.values()), \
        {k: (r.exit_reason, r.error) for k, r in outs.items()}
    assert outs["lift:0"].attempts == 2 and (once / "lift_0").exists()
    opened = [json.loads(line) for line in trace.read_text().splitlines()]
    dead = next(r["pid"] for r in opened if r["case"] == "lift:0")
    # rollouts go to the worker with the fewest: lift:0 to one, lift:1 to the other
    other = next(r["pid"] for r in opened if r["case"] == "lift:1")
    assert other != dead
    in_other = {r["case"] for r in opened if r["pid"] == other}
    assert all(outs[c].attempts == 1 for c in in_other), {c: outs[c].attempts for c in in_other}
    # at most the dead worker's share (rollouts / processes) was rerun, lift:0 among them
    assert 1 <= sum(r.attempts - 1 for r in outs.values()) <= 2


def test_stop_cancels_and_drain_starts_nothing_new(tmp_path: Path, harness: Path) -> None:
    jobs = [_job(tmp_path, harness, f"lift:{s}") for s in range(6)]
    ex = BatchedExecutor(BatchedExecutor.Config(rollouts=2))
    try:
        done: list[Any] = []
        outs = ex.run(jobs, lambda j, o: done.append(o), should_drain=lambda: len(done) >= 1)
        assert 1 <= len(outs) <= 3  # what was running finished; nothing queued started
        outs = ex.run(jobs, lambda j, o: None, should_stop=lambda: True)
        assert outs == []
    finally:
        ex.close()


def test_a_crashing_agent_is_the_rollout_s_verdict(tmp_path: Path, harness: Path) -> None:
    jobs = [_job(tmp_path, harness, "lift:0", crash_on=["lift:0"]),
            _job(tmp_path, harness, "lift:1", crash_on=["lift:0"])]
    ex = BatchedExecutor(BatchedExecutor.Config(rollouts=2))
    try:
        outs = {o.rollout.case.key: o.rollout for o in ex.run(jobs, lambda j, o: None)}
    finally:
        ex.close()
    assert outs["lift:0"].exit_reason == ExitReason.agent_crash
    assert outs["lift:1"].exit_reason == ExitReason.done


HAS_MJWARP = all(importlib.util.find_spec(m) is not None for m in ("mujoco_warp", "warp"))


@pytest.mark.skipif(not HAS_MJWARP, reason="mujoco-warp is not installed here "
                    "(pip install 'hevo[mjwarp]'); the project venv pins mujoco 3.3.7")
def test_mjwarp_rollouts_share_one_batch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Scripted agent, baseline harness (executes cut to a few steps), camera interface, mjwarp
    on the CPU: two rollouts at once in one batch, each judged by its own world's detector."""
    import yaml
    from hevo.plugins.simulators._mjwarp_bundle import default_dir, load_task

    try:
        load_task("lift", default_dir())
    except FileNotFoundError:
        pytest.skip("no mjwarp bundle for lift in the cache (build one: python -m "
                    "hevo.plugins.simulators.mjwarp export)")
    tree = tmp_path / "trees" / "baseline"
    shutil.copytree(Path(str(files("hevo.harnesses") / "baseline")), tree,
                    ignore=shutil.ignore_patterns("__pycache__"))
    manifest = yaml.safe_load((tree / "harness.yaml").read_text())
    manifest["params"]["execute_max_steps"] = 2  # CPU-friendly: a few control steps each
    manifest["limits"]["max_turns"] = 24
    (tree / "harness.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    sim = {"type": "mjwarp", "worlds": 2, "device": "cpu", "tasks": ["lift"],
           "control_freq": 100, "settle_steps": 0}
    jobs = []
    for s in range(2):
        c = Case(task="lift", seed=s)
        jobs.append(RolloutJob(
            case=c, harness_commit="0" * 40, harness_dir=str(tree), run_dir=str(tmp_path),
            record_path=str(tmp_path / "rollouts" / f"{c.slug}.json"),
            components={"simulator": sim, "interface": {"type": "camera", "width": 64,
                                                        "height": 64, "cloud_width": 160,
                                                        "cloud_height": 120},
                        "agent": {"type": "scripted"}},
            time_limit_s=1200, max_turns=24, seed=s, label="t", retries=0, tree="baseline",
            sandbox={"mode": "off"}))
    ex = BatchedExecutor(BatchedExecutor.Config(rollouts=2))
    try:
        outs = ex.run(jobs, lambda j, o: None)
    finally:
        ex.close()
    assert len(outs) == 2
    for o in outs:
        r = o.rollout
        assert r.error is None, r.error
        assert r.exit_reason in (ExitReason.done, ExitReason.turn_limit), r.exit_reason
        seen = [(e.kind, e.name, (e.text or "")[:80]) for e in r.timeline]
        assert r.tool_calls > 5 and any(e.kind == "feedback" for e in r.timeline), seen
        assert r.success is False  # two-step executes lift nothing: the detector says so

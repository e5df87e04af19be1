"""The local executor with real worker processes: time limits, agent crashes, dying workers and
their retries, cancellation, and one bad rollout never ending an evaluation."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
from conftest import FAKE_HARNESS
from hevo.core import Case, ExitReason, Rollout, RolloutJob, RolloutOutcome
from hevo.core.records import read_record, store_outcome
from hevo.plugins.executors.local import LocalExecutor

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def harness_dir(tmp_path: Path) -> Path:
    dst = tmp_path / "harness"
    shutil.copytree(FAKE_HARNESS, dst, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def job(tmp_path: Path, harness_dir: Path, case: str, *, time_limit_s: float = 60,
        retries: int = 2, sim: dict[str, Any] | None = None, **agent: Any) -> RolloutJob:
    c = Case.parse(case)
    return RolloutJob(
        case=c, harness_commit="f" * 40, harness_dir=str(harness_dir), run_dir=str(tmp_path),
        record_path=str(tmp_path / "rollouts" / "t" / f"{c.slug}.json"),
        components={"simulator": {"type": "fake", **(sim or {})}, "interface": {"type": "fake"},
                    "agent": {"type": "fake_agent", **agent}},
        time_limit_s=time_limit_s, max_turns=50, seed=1, label="t", retries=retries,
        tree=harness_dir.name, campaign="t")


def run(jobs: list[RolloutJob], workers: int = 2, grace_s: float = 0.0,
        should_stop: Any = None) -> tuple[list[Rollout], list[Rollout]]:
    """Run ``jobs``; the driver's part (storing each outcome) done here as the loop does it."""
    ex = LocalExecutor(LocalExecutor.Config(workers=workers, grace_s=grace_s))
    seen: list[Rollout] = []

    def on_done(j: RolloutJob, outcome: RolloutOutcome) -> None:
        seen.append(store_outcome(Path(j.run_dir), j, outcome))

    try:
        out = ex.run(jobs, on_done, should_stop=should_stop)
    finally:
        ex.close()
    assert [o.rollout.case for o in out] == [r.case for r in seen]
    return seen, seen


def by_case(rollouts: list[Rollout]) -> dict[str, Rollout]:
    return {r.case.key: r for r in rollouts}


def test_rollouts_run_and_are_recorded(tmp_path: Path, harness_dir: Path) -> None:
    jobs = [job(tmp_path, harness_dir, f"lift:{s}") for s in range(3)]
    out, seen = run(jobs)
    assert sorted(r.case.key for r in out) == ["lift:0", "lift:1", "lift:2"]
    assert [r.case.key for r in seen] == [r.case.key for r in out]  # on_done for each, in order
    for j in jobs:
        rec = read_record(Path(j.record_path))
        assert rec is not None and rec.exit_reason == ExitReason.done and rec.attempts == 1
        assert rec.tool_calls == 6 and rec.agent == "fake_agent"


def test_hanging_rollout_is_killed_at_its_time_limit(tmp_path: Path, harness_dir: Path) -> None:
    # (the clock of a job starts when it is sent to its worker, a worker's start-up included:
    # only the hanging one gets a short limit, so a loaded machine cannot fail the other)
    jobs = [job(tmp_path, harness_dir, "lift:0", time_limit_s=2, hang_on=["lift:0"]),
            job(tmp_path, harness_dir, "lift:1", time_limit_s=60, hang_on=["lift:0"])]
    out, _ = run(jobs)
    got = by_case(out)
    hung = got["lift:0"]
    assert hung.exit_reason == ExitReason.time_limit and hung.success is False
    assert hung.error is not None and "rollout time limit" in hung.error
    assert hung.attempts == 1  # a time limit is the rollout's verdict, not retried
    assert got["lift:1"].exit_reason == ExitReason.done  # the evaluation went on
    rec = read_record(Path(jobs[0].record_path))
    assert rec is not None and rec.exit_reason == ExitReason.time_limit


def test_agent_crash(tmp_path: Path, harness_dir: Path) -> None:
    jobs = [job(tmp_path, harness_dir, "lift:0", crash_on=["lift:0"]),
            job(tmp_path, harness_dir, "lift:1", crash_on=["lift:0"])]
    got = by_case(run(jobs)[0])
    crashed = got["lift:0"]
    assert crashed.exit_reason == ExitReason.agent_crash and crashed.success is False
    assert crashed.error is not None and "fake agent crash on lift:0" in crashed.error
    assert crashed.attempts == 1  # an agent's crash is its verdict: no retry
    assert any(e.kind == "error" for e in crashed.timeline)
    assert got["lift:1"].exit_reason == ExitReason.done


def test_dying_worker_is_retried(tmp_path: Path, harness_dir: Path) -> None:
    once = tmp_path / "died"
    dies = {"die_on": ["lift:0"], "die_once_dir": str(once)}  # the scene worker dies
    jobs = [job(tmp_path, harness_dir, "lift:0", sim=dies),
            job(tmp_path, harness_dir, "lift:1", sim=dies)]
    got = by_case(run(jobs)[0])
    r = got["lift:0"]
    assert r.exit_reason == ExitReason.done and r.attempts == 2  # died once, then ran
    assert (once / "lift_0").exists()
    rec = read_record(Path(jobs[0].record_path))
    assert rec is not None and rec.attempts == 2  # the record says it was retried
    assert got["lift:1"].attempts == 1


def test_exhausted_retries_end_in_infra_error(tmp_path: Path, harness_dir: Path) -> None:
    jobs = [job(tmp_path, harness_dir, "lift:0", retries=1, sim={"die_on": ["lift:0"]}),
            job(tmp_path, harness_dir, "lift:1", retries=1, sim={"die_on": ["lift:0"]})]
    got = by_case(run(jobs)[0])
    r = got["lift:0"]
    assert r.exit_reason == ExitReason.infra_error and r.success is False
    assert r.attempts == 2 and r.error is not None and "exit code 17" in r.error
    assert got["lift:1"].exit_reason == ExitReason.done


def test_world_that_fails_to_build_is_infra_error(tmp_path: Path, harness_dir: Path) -> None:
    bad = job(tmp_path, harness_dir, "lift:0", retries=1, sim={"open_delay_s": -1})
    r = by_case(run([bad], workers=1)[0])["lift:0"]
    assert r.exit_reason == ExitReason.infra_error and r.attempts == 2  # retried, then given up
    assert r.error is not None and "open_delay_s" in r.error


def test_a_harness_that_fails_to_load_is_the_harness_s_failure(tmp_path: Path,
                                                               harness_dir: Path) -> None:
    (harness_dir / "tools.py").chmod(0o644)
    (harness_dir / "tools.py").write_text("raise RuntimeError('broken harness')\n")
    r = by_case(run([job(tmp_path, harness_dir, "lift:0", retries=2)], workers=1)[0])["lift:0"]
    assert r.exit_reason == ExitReason.harness_error and r.attempts == 1  # evidence: no retry
    assert r.error is not None and "broken harness" in r.error and not r.success


def test_one_bad_rollout_never_ends_the_evaluation(tmp_path: Path, harness_dir: Path) -> None:
    bad = {"hang_on": ["lift:0"], "crash_on": ["lift:1"]}
    jobs = [job(tmp_path, harness_dir, f"{t}:{s}", time_limit_s=2 if (t, s) == ("lift", 0)
                else 60, retries=1, sim={"die_on": ["lift:2"]}, **bad)
            for t in ("lift", "lift_high") for s in range(3)]
    out, seen = run(jobs)
    got = by_case(out)
    assert len(out) == len(seen) == 6
    assert {k: r.exit_reason for k, r in got.items()} == {
        "lift:0": ExitReason.time_limit, "lift:1": ExitReason.agent_crash,
        "lift:2": ExitReason.infra_error, "lift_high:0": ExitReason.done,
        "lift_high:1": ExitReason.done, "lift_high:2": ExitReason.done}
    for j in jobs:
        assert read_record(Path(j.record_path)) is not None  # every rollout has its record


def test_should_stop_cancels_what_is_queued_and_running(tmp_path: Path, harness_dir: Path
                                                        ) -> None:
    # one quick rollout, then only rollouts that would hang for a minute
    hang = [f"lift:{s}" for s in range(1, 5)]
    jobs = [job(tmp_path, harness_dir, "lift:0", hang_on=hang)] + [
        job(tmp_path, harness_dir, k, hang_on=hang) for k in hang]
    ex = LocalExecutor(LocalExecutor.Config(workers=2, grace_s=0))
    seen: list[Rollout] = []
    try:
        out = ex.run(jobs, lambda j, o: seen.append(store_outcome(tmp_path, j, o)),
                     should_stop=lambda: len(seen) >= 1)
    finally:
        ex.close()
    assert [o.rollout.case.key for o in out] == [r.case.key for r in seen] == ["lift:0"]
    for j in jobs[1:]:
        assert read_record(Path(j.record_path)) is None  # cancelled: no verdict was made up


def test_should_drain_lets_running_rollouts_finish(tmp_path: Path, harness_dir: Path) -> None:
    jobs = [job(tmp_path, harness_dir, f"lift:{s}", delay_s=0.05) for s in range(6)]
    ex = LocalExecutor(LocalExecutor.Config(workers=2, grace_s=0))
    seen: list[Rollout] = []
    try:
        out = ex.run(jobs, lambda j, o: seen.append(store_outcome(tmp_path, j, o)),
                     should_drain=lambda: len(seen) >= 1)
    finally:
        ex.close()
    # the first to finish drains the queue; the one running beside it finishes, whole
    assert 1 <= len(out) <= 2 and all(o.rollout.exit_reason == ExitReason.done for o in out)
    recorded = [j for j in jobs if read_record(Path(j.record_path)) is not None]
    assert len(recorded) == len(out)

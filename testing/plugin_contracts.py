"""Contract tests for executor and optimizer authors (pytest classes to subclass).

``ExecutorContract`` runs real jobs on hevo's fakes through the executor a subclass provides
(fixture ``executor``) and checks the ``Executor.run`` contract: every job once, ``on_done`` with
its own job, nothing written by workers, ``should_stop`` and ``should_drain`` honoured, a worker
crash retried then ``infra_error``, a hanging rollout ended at its time limit.

``OptimizerContract`` gives the optimizer a real workspace (a clone of the fake harness) and
checks ``Optimizer.propose``: exactly one commit on top of the champion, a clean tree, a message,
and a repair try that still leaves one commit. Both need ``HEVO_PLUGINS=hevo.testing.plugin``.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from importlib.resources import files
from pathlib import Path
from typing import Any

import pytest
from hevo.core import (
    Case,
    ExitReason,
    Optimizer,
    ProposalRequest,
    RolloutJob,
    RolloutOutcome,
    git,
)
from hevo.core.contracts import Executor

FAKE_HARNESS = Path(str(files("hevo.testing"))) / "fake_harness"


def fake_jobs(run_dir: Path, cases: list[str], *, agent: dict[str, Any] | None = None,
              sim: dict[str, Any] | None = None, time_limit_s: float = 60,
              retries: int = 1) -> list[RolloutJob]:
    """Jobs on the fakes' world with the fake harness (exported under ``run_dir/trees``)."""
    tree = run_dir / "trees" / "fakeharness"
    if not tree.exists():
        shutil.copytree(FAKE_HARNESS, tree, ignore=shutil.ignore_patterns("__pycache__"))
    out = []
    for key in cases:
        c = Case.parse(key)
        out.append(RolloutJob(
            case=c, harness_commit="e" * 40, harness_dir=str(tree), run_dir=str(run_dir),
            record_path=str(run_dir / "rollouts" / "x" / f"{c.slug}.json"),
            components={"simulator": {"type": "fake", **(sim or {})},
                        "interface": {"type": "fake"},
                        "agent": {"type": "fake_agent", **(agent or {})}},
            time_limit_s=time_limit_s, max_turns=50, seed=c.seed, label="x", retries=retries,
            tree="fakeharness", campaign="contract"))
    return out


class ExecutorContract:
    """Subclass with an ``executor`` fixture (a fresh instance; the contract closes it)."""

    @pytest.fixture
    def executor(self) -> Executor:
        raise NotImplementedError("provide an `executor` fixture")

    @pytest.fixture
    def ex(self, executor: Executor) -> Iterator[Executor]:
        try:
            yield executor
        finally:
            executor.close()

    def _run(self, ex: Executor, jobs: list[RolloutJob], stop_after: int | None = None,
             drain_after: int | None = None
             ) -> tuple[list[RolloutOutcome], list[tuple[RolloutJob, RolloutOutcome]]]:
        seen: list[tuple[RolloutJob, RolloutOutcome]] = []
        stop = None if stop_after is None else (lambda: len(seen) >= stop_after)
        drain = None if drain_after is None else (lambda: len(seen) >= drain_after)
        out = ex.run(jobs, lambda j, o: seen.append((j, o)), should_stop=stop,
                     should_drain=drain)
        return out, seen

    def test_every_job_once_with_its_own_outcome(self, ex: Executor, tmp_path: Path) -> None:
        jobs = fake_jobs(tmp_path, ["lift:0", "lift:1", "lift_high:0"])
        out, seen = self._run(ex, jobs)
        assert sorted(j.case.key for j, _ in seen) == sorted(j.case.key for j in jobs)
        for job, o in seen:
            assert isinstance(o, RolloutOutcome) and o.rollout.case == job.case
            assert o.rollout.harness_commit == job.harness_commit
        assert len(out) == len(jobs)

    def test_workers_write_nothing_under_the_run_dir(self, ex: Executor, tmp_path: Path) -> None:
        jobs = fake_jobs(tmp_path, ["lift:0", "lift:1"])
        before = {p for p in tmp_path.rglob("*")}
        self._run(ex, jobs)
        assert {p for p in tmp_path.rglob("*")} == before

    def test_should_stop_ends_the_run(self, ex: Executor, tmp_path: Path) -> None:
        hang = [f"lift:{s}" for s in range(1, 5)]
        jobs = fake_jobs(tmp_path, ["lift:0", *hang], agent={"hang_on": hang})
        out, seen = self._run(ex, jobs, stop_after=1)
        assert [j.case.key for j, _ in seen] == ["lift:0"] and len(out) == 1

    def test_should_drain_starts_nothing_new(self, ex: Executor, tmp_path: Path) -> None:
        jobs = fake_jobs(tmp_path, [f"lift:{s}" for s in range(8)], agent={"delay_s": 0.05})
        _, seen = self._run(ex, jobs, drain_after=1)
        assert 1 <= len(seen) < len(jobs)
        assert all(o.rollout.exit_reason == ExitReason.done for _, o in seen)

    def test_a_crashed_worker_is_retried_then_infra_error(self, ex: Executor,
                                                          tmp_path: Path) -> None:
        jobs = fake_jobs(tmp_path, ["lift:0", "lift:1"], sim={"die_on": ["lift:0"]}, retries=1)
        _, seen = self._run(ex, jobs)
        got = {j.case.key: o.rollout for j, o in seen}
        assert got["lift:0"].exit_reason == ExitReason.infra_error
        assert got["lift:0"].attempts == 2 and not got["lift:0"].success
        assert got["lift:1"].exit_reason == ExitReason.done

    def test_a_hanging_rollout_ends_at_its_time_limit(self, ex: Executor, tmp_path: Path) -> None:
        jobs = fake_jobs(tmp_path, ["lift:0"], agent={"hang_on": ["lift:0"]}, time_limit_s=2)
        jobs += fake_jobs(tmp_path, ["lift:1"], agent={"hang_on": ["lift:0"]})
        _, seen = self._run(ex, jobs)
        got = {j.case.key: o.rollout for j, o in seen}
        assert got["lift:0"].exit_reason == ExitReason.time_limit and not got["lift:0"].success
        assert got["lift:1"].exit_reason == ExitReason.done


class OptimizerContract:
    """Subclass with an ``optimizer`` fixture. Runs it in a real workspace of the fake harness."""

    protected: tuple[str, ...] = ("tests",)
    #: the harness to start from: a shipped one (``"baseline"``) or a folder
    harness: str = str(FAKE_HARNESS)

    @pytest.fixture
    def optimizer(self) -> Optimizer:
        raise NotImplementedError("provide an `optimizer` fixture")

    @pytest.fixture
    def workspace(self, tmp_path: Path) -> Iterator[tuple[Any, str, Path]]:
        from hevo.core.harness import HarnessRepo, Workspace, init_harness

        champion = init_harness(tmp_path / "harness", self.harness)
        repo = HarnessRepo(tmp_path / "harness", "contract")
        evidence = tmp_path / "evidence"
        evidence.mkdir()
        (evidence / "README.md").write_text("# evidence\nno rollouts: a contract test\n")
        (evidence / "manifest.json").write_text('{"cases": [], "n": 0, "successes": 0}')
        ws = Workspace.create(repo, champion, tmp_path / "ws")
        try:
            yield ws, champion, evidence
        finally:
            ws.close()

    def _request(self, ws: Any, champion: str, evidence: Path, attempt: int = 1,
                 repair: tuple[str, ...] = ()) -> ProposalRequest:
        return ProposalRequest(round=1, attempt=attempt, worktree=ws.path, champion=champion,
                               evidence_dir=evidence, rejected=(), protected_paths=self.protected,
                               seed=7, repair=repair, transcript_dir=ws.path.parent / "t")

    def _check_one_commit(self, ws: Any, champion: str) -> str:
        head = ws.head()
        assert head != champion, "propose made no commit"
        assert git(ws.path, "rev-parse", f"{head}^") == champion, "not one commit on the champion"
        assert not ws.uncommitted(), f"uncommitted edits left: {ws.uncommitted()}"
        return str(head)

    def test_one_commit_on_the_champion(self, optimizer: Optimizer,
                                        workspace: tuple[Any, str, Path]) -> None:
        ws, champion, evidence = workspace
        proposal = optimizer.propose(self._request(ws, champion, evidence))
        self._check_one_commit(ws, champion)
        assert isinstance(proposal.message, str)

    def test_a_repair_try_still_leaves_one_commit(self, optimizer: Optimizer,
                                                  workspace: tuple[Any, str, Path]) -> None:
        ws, champion, evidence = workspace
        optimizer.propose(self._request(ws, champion, evidence))
        first = self._check_one_commit(ws, champion)
        optimizer.propose(self._request(ws, champion, evidence, attempt=2,
                                        repair=("the harness's tests failed: a made-up reason",)))
        second = self._check_one_commit(ws, champion)
        assert second != first or git(ws.path, "rev-parse", f"{second}^") == champion

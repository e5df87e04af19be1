"""Executor ``local``: rollouts in parallel worker processes on this machine.

Workers are long-lived (a simulator keeps its envs warm, a browser is reused) and each is the
leader of its own process group, so a rollout past its time limit is killed with everything it
started. A worker that dies is replaced and its rollout retried (bounded, recorded).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

from hevo.core import Executor, ExitReason, PluginConfig, RolloutJob, RolloutOutcome
from hevo.core.worker import failed_outcome, should_retry
from pydantic import Field


def _orphan_watch(parent: int) -> None:
    # a driver killed with -9 leaves no one to collect results: end the whole group
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os.killpg(os.getpid(), signal.SIGKILL)


def _worker_main(conn: Connection) -> None:
    import threading

    parent = os.getppid()
    os.setsid()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver decides; Ctrl-C reaches it alone
    threading.Thread(target=_orphan_watch, args=(parent,), daemon=True).start()
    from hevo.core.worker import run_rollout, world

    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            break
        if job is None:
            break
        # the rollout's clock starts when its agent does, not while the worker (simulator,
        # zygotes) starts up; the outcome goes to the driver, which stores it
        outcome = run_rollout(job, on_started=lambda: conn.send("started"))
        conn.send(outcome)
    world().close()


@dataclass
class _Slot:
    proc: Any
    conn: Connection
    job: RolloutJob | None = None
    attempt: int = 1
    deadline: float = 0.0
    started: float = 0.0


class LocalExecutor(Executor):
    """Runs each rollout in a worker process of this machine."""

    name = "local"

    class Config(PluginConfig):
        workers: int = Field(2, ge=1, le=256, description="Rollouts run at once.")
        grace_s: float = Field(10.0, ge=0, le=600, description="Time past a rollout's limit "
                               "before its process tree is killed.")

    config: Config

    def __init__(self, config: PluginConfig | None = None) -> None:
        super().__init__(config)
        self._ctx = mp.get_context("spawn")
        self._slots: list[_Slot] = []

    def _spawn(self) -> _Slot:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_worker_main, args=(child,), daemon=True)
        proc.start()
        child.close()
        return _Slot(proc=proc, conn=parent)

    def _kill(self, slot: _Slot) -> None:
        try:
            os.killpg(slot.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        slot.proc.join(5)
        slot.conn.close()

    def run(self, jobs: Sequence[RolloutJob],
            on_done: Callable[[RolloutJob, RolloutOutcome], None],
            should_stop: Callable[[], bool] | None = None,
            should_drain: Callable[[], bool] | None = None) -> list[RolloutOutcome]:
        queue: deque[tuple[RolloutJob, int]] = deque((j, 1) for j in jobs)
        results: list[RolloutOutcome] = []
        n = min(self.config.workers, len(jobs))
        while len(self._slots) < n:
            self._slots.append(self._spawn())
        busy: list[_Slot] = []
        idle = list(self._slots)

        def finish(job: RolloutJob, outcome: RolloutOutcome) -> None:
            results.append(outcome)
            on_done(job, outcome)

        def fail(slot: _Slot, reason: ExitReason, error: str) -> None:
            assert slot.job is not None
            job = slot.job
            if should_retry(reason, slot.attempt, job.retries):
                queue.appendleft((job, slot.attempt + 1))
                return
            finish(job, failed_outcome(job, reason, error, attempts=slot.attempt,
                                       wall_s=time.monotonic() - slot.started))

        try:
            while queue or busy:
                if should_stop is not None and should_stop():
                    for s in busy:
                        self._kill(s)
                        self._slots.remove(s)
                    busy.clear()
                    break
                if should_drain is not None and queue and should_drain():
                    queue.clear()
                    if not busy:
                        break
                while queue and idle:
                    job, attempt = queue.popleft()
                    slot = idle.pop()
                    if not slot.proc.is_alive():
                        self._slots.remove(slot)
                        slot = self._spawn()
                        self._slots.append(slot)
                    slot.job, slot.attempt = job, attempt
                    slot.started = time.monotonic()
                    # until the worker acknowledges, allow for its start-up (imports)
                    slot.deadline = slot.started + job.time_limit_s + self.config.grace_s + 120
                    slot.conn.send(job)
                    busy.append(slot)
                timeout = max(0.0, min(s.deadline for s in busy) - time.monotonic())
                ready = wait([s.conn for s in busy] + [s.proc.sentinel for s in busy],
                             timeout=min(timeout, 1.0))
                now = time.monotonic()
                for s in list(busy):
                    assert s.job is not None
                    if s.conn in ready:
                        try:
                            msg = s.conn.recv()
                        except (EOFError, OSError):
                            msg = None
                        if msg == "started":
                            s.started = time.monotonic()
                            s.deadline = s.started + s.job.time_limit_s + self.config.grace_s
                            continue
                        if isinstance(msg, RolloutOutcome):
                            busy.remove(s)
                            r = msg.rollout
                            if should_retry(r.exit_reason, s.attempt, s.job.retries):
                                queue.appendleft((s.job, s.attempt + 1))
                            else:
                                if s.attempt > 1:
                                    msg = RolloutOutcome(
                                        rollout=r.model_copy(update={"attempts": s.attempt}),
                                        frames=msg.frames)
                                finish(s.job, msg)
                            s.job = None
                            idle.append(s)
                            continue
                    if not s.proc.is_alive() or (s.conn in ready):
                        busy.remove(s)
                        if s.proc.is_alive():
                            # its end of the pipe closed first: it is exiting, and its exit
                            # code is known once it is reaped (read at once, it was None);
                            # as long as _kill's wait, so a loaded machine still reaps it
                            s.proc.join(5)
                        code = s.proc.exitcode
                        self._kill(s)
                        self._slots.remove(s)
                        fail(s, ExitReason.infra_error,
                             f"worker process died (exit code {code}) on attempt {s.attempt}")
                        fresh = self._spawn()
                        self._slots.append(fresh)
                        idle.append(fresh)
                    elif now >= s.deadline:
                        busy.remove(s)
                        self._kill(s)
                        self._slots.remove(s)
                        fail(s, ExitReason.time_limit,
                             f"killed after {s.job.time_limit_s:g} s (+{self.config.grace_s:g} s "
                             "grace): rollout time limit")
                        fresh = self._spawn()
                        self._slots.append(fresh)
                        idle.append(fresh)
        except BaseException:
            self.close()
            raise
        return results

    def close(self) -> None:
        for s in self._slots:
            try:
                s.conn.send(None)
            except (OSError, BrokenPipeError):
                pass
        for s in self._slots:
            s.proc.join(3)
            if s.proc.is_alive():
                self._kill(s)
        self._slots.clear()

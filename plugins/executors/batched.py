"""Executor ``batched``: the rollouts of an evaluation at once, in one scene worker that owns the
simulator's batch of worlds (the ``mjwarp`` simulator).

Where the ``local`` executor runs one rollout per worker process, this one runs up to
``rollouts`` of them at once in a single worker process, one thread per rollout. Each thread is
the rollout's scene side exactly as :func:`hevo.core.worker.run_rollout` makes it (Scene,
detector, Interface, real Controls, AgentSession), with the harness and the task agent in their
own sandboxed processes as always; what the threads share is the simulator, so every
``Scene.apply`` joins the next batched control step. A rollout whose agent is thinking is simply
not in the step: its world waits (``idle: freeze``) or holds its controller goal (``idle:
hold``), and the others go on. The detector is asked by ``run_rollout`` per world, as for any
executor; harness code never reaches it.

Failures: a rollout past its time limit plus ``grace_s`` ends with ``time_limit`` (its thread is
abandoned, its world stays taken until the thread returns); a worker that dies ends every
rollout in it with ``infra_error``, each retried by the one retry rule
(:func:`hevo.core.worker.should_retry`) in a fresh worker. ``should_stop`` kills the worker
(cancelling what runs); ``should_drain`` sends nothing new and waits for what runs.

The worker writes nothing under the results directory: outcomes go back over a pipe and the
driver's ``on_done`` stores them.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from hevo.core import Executor, ExitReason, PluginConfig, RolloutJob, RolloutOutcome
from pydantic import Field


def _orphan_watch(parent: int) -> None:
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os.killpg(os.getpid(), signal.SIGKILL)


class _LockedZygote:
    """One zygote's control channel, used by many rollout threads one request at a time."""

    def __init__(self, z: Any) -> None:
        self._z = z
        self._lock = threading.Lock()

    def alive(self) -> bool:
        return bool(self._z.alive())

    def spawn(self, tree: str | None = None) -> Any:
        with self._lock:
            return self._z.spawn(tree=tree)

    def kill(self, pid: int) -> None:
        with self._lock:
            self._z.kill(pid)

    def close(self) -> None:
        with self._lock:
            self._z.close()


class _Keeper:
    """A thread that lives as long as the worker and starts the zygotes.

    A sandboxed process dies with the *thread* that started it (``PR_SET_PDEATHSIG`` and
    bwrap's ``--die-with-parent`` follow the parent thread): a zygote started by a rollout's
    thread would take every other rollout's harness and agent with it when that rollout ends."""

    def __init__(self) -> None:
        self._q: queue.Queue[tuple[Callable[[], Any], Future[Any]]] = queue.Queue()
        threading.Thread(target=self._loop, name="zygote-keeper", daemon=True).start()

    def _loop(self) -> None:
        while True:
            fn, fut = self._q.get()
            try:
                fut.set_result(fn())
            except BaseException as e:
                fut.set_exception(e)

    def call(self, fn: Callable[[], Any]) -> Any:
        fut: Future[Any] = Future()
        self._q.put((fn, fut))
        return fut.result()


def _shared_world() -> Any:
    """A :class:`~hevo.core.worker.RolloutWorld` that many rollout threads can use at once."""
    from hevo.core.worker import RolloutWorld

    keeper = _Keeper()

    class SharedWorld(RolloutWorld):
        def __init__(self) -> None:
            super().__init__()
            self._lock = threading.RLock()

        def get(self, kind: str, section: dict[str, Any]) -> Any:
            with self._lock:
                return super().get(kind, section)

        def zygote(self, role: str, key: str, start: Any) -> Any:
            with self._lock:
                return super().zygote(role, key,
                                      lambda: _LockedZygote(keeper.call(start)))

    return SharedWorld()


def _worker_main(conn: Connection, concurrency: int) -> None:
    parent = os.getppid()
    os.setsid()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_orphan_watch, args=(parent,), daemon=True).start()
    from hevo.core.worker import failed_outcome, run_rollout

    world = _shared_world()
    send_lock = threading.Lock()

    def send(msg: Any) -> None:
        with send_lock:
            conn.send(msg)

    def one(jid: int, job: RolloutJob) -> None:
        try:
            out = run_rollout(job, world, on_started=lambda: send(("started", jid)))
        except BaseException as e:  # run_rollout turns failures into outcomes; belt and braces
            out = failed_outcome(job, ExitReason.infra_error, f"{type(e).__name__}: {e}")
        send(("done", jid, out))

    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg is None:
            break
        jid, job = msg
        threading.Thread(target=one, args=(jid, job), name=f"rollout-{jid}", daemon=True).start()
    world.close()


@dataclass
class _Flight:
    job: RolloutJob
    attempt: int
    sent: float
    deadline: float


class BatchedExecutor(Executor):
    """Runs the rollouts of an evaluation together in one worker that owns the world batch."""

    name = "batched"

    class Config(PluginConfig):
        rollouts: int = Field(
            64, ge=1, le=65536,
            description="Rollouts run at once (threads of the one worker). Keep it at most the "
                        "simulator's worlds per task (mjwarp: simulator.worlds).")
        grace_s: float = Field(
            30.0, ge=0, le=3600,
            description="Time past a rollout's limit before the driver gives it up as "
                        "time_limit (its harness and agent processes end at the limit itself).")
        start_timeout_s: float = Field(
            1800.0, ge=1, le=7200,
            description="How long a rollout may take to start (the worker's first one compiles "
                        "the physics kernels: minutes on a CPU) before it counts as lost.")

    config: Config

    def __init__(self, config: PluginConfig | None = None) -> None:
        super().__init__(config)
        self._ctx = mp.get_context("spawn")
        self._proc: Any = None
        self._conn: Connection | None = None

    def _start(self) -> None:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_worker_main, args=(child, self.config.rollouts),
                                 daemon=True)
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent

    def _kill(self) -> None:
        if self._proc is not None:
            try:
                os.killpg(self._proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            self._proc.join(5)
        if self._conn is not None:
            self._conn.close()
        self._proc = self._conn = None

    def run(self, jobs: Sequence[RolloutJob],
            on_done: Callable[[RolloutJob, RolloutOutcome], None],
            should_stop: Callable[[], bool] | None = None,
            should_drain: Callable[[], bool] | None = None) -> list[RolloutOutcome]:
        from hevo.core.worker import failed_outcome, should_retry

        cfg = self.config
        queue: deque[tuple[RolloutJob, int]] = deque((j, 1) for j in jobs)
        flights: dict[int, _Flight] = {}
        abandoned: set[int] = set()
        results: list[RolloutOutcome] = []
        next_id = 0

        def finish(job: RolloutJob, out: RolloutOutcome) -> None:
            results.append(out)
            on_done(job, out)

        def lost(f: _Flight, why: str) -> None:
            if should_retry(ExitReason.infra_error, f.attempt, f.job.retries):
                queue.appendleft((f.job, f.attempt + 1))
            else:
                finish(f.job, failed_outcome(f.job, ExitReason.infra_error, why,
                                             attempts=f.attempt,
                                             wall_s=time.monotonic() - f.sent))

        try:
            while queue or flights:
                if should_stop is not None and should_stop():
                    self._kill()
                    flights.clear()
                    break
                if should_drain is not None and queue and should_drain():
                    queue.clear()
                    if not flights:
                        break
                if self._proc is None or not self._proc.is_alive():
                    if self._proc is not None:
                        code = self._proc.exitcode
                        self._kill()
                        for f in list(flights.values()):
                            lost(f, f"the batched worker died (exit code {code}) on attempt "
                                    f"{f.attempt}")
                        flights.clear()
                        abandoned.clear()
                    if not queue:
                        continue
                    self._start()
                assert self._conn is not None
                busy = len(flights) + len(abandoned)
                while queue and busy < cfg.rollouts:
                    job, attempt = queue.popleft()
                    now = time.monotonic()
                    flights[next_id] = _Flight(job, attempt, now, now + cfg.start_timeout_s)
                    self._conn.send((next_id, job))
                    next_id += 1
                    busy += 1
                wait_s = 1.0
                if flights:
                    wait_s = max(0.0, min(1.0, min(f.deadline for f in flights.values())
                                          - time.monotonic()))
                if self._conn.poll(wait_s):
                    try:
                        msg = self._conn.recv()
                    except (EOFError, OSError):
                        continue  # the dead worker is handled at the top of the loop
                    kind, jid = msg[0], msg[1]
                    if kind == "started" and jid in flights:
                        f = flights[jid]
                        f.deadline = time.monotonic() + f.job.time_limit_s + cfg.grace_s
                    elif kind == "done":
                        abandoned.discard(jid)
                        f_done = flights.pop(jid, None)
                        if f_done is not None:
                            out: RolloutOutcome = msg[2]
                            r = out.rollout
                            if should_retry(r.exit_reason, f_done.attempt, f_done.job.retries):
                                queue.appendleft((f_done.job, f_done.attempt + 1))
                            else:
                                if f_done.attempt > 1:
                                    out = RolloutOutcome(
                                        rollout=r.model_copy(update={"attempts": f_done.attempt}),
                                        frames=out.frames)
                                finish(f_done.job, out)
                now = time.monotonic()
                for jid, f in list(flights.items()):
                    if now >= f.deadline:
                        del flights[jid]
                        abandoned.add(jid)
                        finish(f.job, failed_outcome(
                            f.job, ExitReason.time_limit,
                            f"given up after {f.job.time_limit_s:g} s (+{cfg.grace_s:g} s grace):"
                            " rollout time limit", attempts=f.attempt, wall_s=now - f.sent))
        except BaseException:
            self.close()
            raise
        return results

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.send(None)
            except (OSError, BrokenPipeError):
                pass
        if self._proc is not None:
            self._proc.join(10)
        self._kill()

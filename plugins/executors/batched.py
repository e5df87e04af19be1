"""Executor ``batched``: the rollouts of an evaluation at once, in scene workers that own the
simulator's batches of worlds (the ``mjwarp`` simulator).

Where the ``local`` executor runs one rollout per worker process, this one runs up to
``rollouts`` of them at once in ``processes`` worker processes (default one), one thread per
rollout, each new rollout going to the process with the fewest. Each thread is the rollout's
scene side exactly as :func:`hevo.core.worker.run_rollout` makes it (Scene, detector,
Interface, real Controls, AgentSession), with the harness and the task agent in their own
sandboxed processes as always; what the threads of a process share is its simulator, so every
``Scene.apply`` joins that batch's next control step. A rollout whose agent is thinking is
simply not in the step: its world waits (``idle: freeze``) or holds its controller goal
(``idle: hold``), and the others go on. With one process every rollout shares one batch; with
several, each steps a batch of its own on the same device, and the rollouts' scene side (Python
under one interpreter lock per process) runs on as many cores. The detector is asked by
``run_rollout`` per world, as for any executor; harness code never reaches it.

Failures: a rollout past its time limit plus ``grace_s`` ends with ``time_limit`` (its thread is
abandoned, its world stays taken until the thread returns); a worker that dies ends every
rollout in it (and only those) with ``infra_error``, each retried by the one retry rule
(:func:`hevo.core.worker.should_retry`) in a fresh worker. ``should_stop`` kills the workers
(cancelling what runs); ``should_drain`` sends nothing new and waits for what runs.

The workers write nothing under the results directory: outcomes go back over a pipe and the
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


class _Worker:
    """One scene worker process and the rollouts sent to it."""

    def __init__(self, ctx: Any, concurrency: int) -> None:
        parent, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, concurrency), daemon=True)
        self.proc.start()
        child.close()
        self.conn: Connection = parent
        self.flights: dict[int, _Flight] = {}
        self.abandoned: set[int] = set()

    def busy(self) -> int:
        return len(self.flights) + len(self.abandoned)

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self.proc.join(5)
        self.conn.close()


class BatchedExecutor(Executor):
    """Runs the rollouts of an evaluation together in workers that own the world batches."""

    name = "batched"

    class Config(PluginConfig):
        rollouts: int = Field(
            64, ge=1, le=65536,
            description="Rollouts run at once (threads of the workers). Keep it at most the "
                        "simulator's worlds per task times `processes` (mjwarp: "
                        "simulator.worlds).")
        processes: int = Field(
            1, ge=1, le=256,
            description="Scene worker processes. Each owns a batch of its own (mjwarp: "
                        "`simulator.worlds` worlds per task, one GPU context) and runs up to "
                        "rollouts/processes of the rollouts, whose scene side (controls, "
                        "perception, the session) is Python under that process's one "
                        "interpreter lock: on a machine with many cores, more processes serve "
                        "more rollouts at once. 1 keeps every rollout in one batch.")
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
        self._workers: list[_Worker | None] = [None] * self.config.processes

    def _kill(self) -> None:
        for i, w in enumerate(self._workers):
            if w is not None:
                w.kill()
            self._workers[i] = None

    def run(self, jobs: Sequence[RolloutJob],
            on_done: Callable[[RolloutJob, RolloutOutcome], None],
            should_stop: Callable[[], bool] | None = None,
            should_drain: Callable[[], bool] | None = None) -> list[RolloutOutcome]:
        from multiprocessing.connection import wait as wait_conns

        from hevo.core.worker import failed_outcome, should_retry

        cfg = self.config
        cap = -(-cfg.rollouts // cfg.processes)  # rollouts at once in one worker
        queue: deque[tuple[RolloutJob, int]] = deque((j, 1) for j in jobs)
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

        def in_flight() -> bool:
            return any(w is not None and w.flights for w in self._workers)

        def received(w: _Worker, msg: Any) -> None:
            kind, jid = msg[0], msg[1]
            if kind == "started" and jid in w.flights:
                f = w.flights[jid]
                f.deadline = time.monotonic() + f.job.time_limit_s + cfg.grace_s
            elif kind == "done":
                w.abandoned.discard(jid)
                f_done = w.flights.pop(jid, None)
                if f_done is None:
                    return
                out: RolloutOutcome = msg[2]
                r = out.rollout
                if should_retry(r.exit_reason, f_done.attempt, f_done.job.retries):
                    queue.appendleft((f_done.job, f_done.attempt + 1))
                    return
                if f_done.attempt > 1:
                    out = RolloutOutcome(rollout=r.model_copy(update={"attempts": f_done.attempt}),
                                         frames=out.frames)
                finish(f_done.job, out)

        def load(k: int) -> int:
            w = self._workers[k]
            return w.busy() if w is not None else 0

        try:
            while queue or in_flight():
                if should_stop is not None and should_stop():
                    self._kill()
                    break
                if should_drain is not None and queue and should_drain():
                    queue.clear()
                    if not in_flight():
                        break
                for i, w in enumerate(self._workers):
                    if w is not None and not w.proc.is_alive():
                        code = w.proc.exitcode
                        w.kill()
                        self._workers[i] = None
                        for f in list(w.flights.values()):
                            lost(f, f"the batched worker died (exit code {code}) on attempt "
                                    f"{f.attempt}")
                # each job goes to the worker with the fewest rollouts, started when needed
                while queue:
                    i = min(range(len(self._workers)), key=load)
                    if load(i) >= cap:
                        break
                    w = self._workers[i]
                    if w is None:
                        w = self._workers[i] = _Worker(self._ctx, cap)
                    job, attempt = queue.popleft()
                    now = time.monotonic()
                    w.flights[next_id] = _Flight(job, attempt, now, now + cfg.start_timeout_s)
                    w.conn.send((next_id, job))
                    next_id += 1
                live = [w for w in self._workers if w is not None]
                deadlines = [f.deadline for w in live for f in w.flights.values()]
                wait_s = 1.0
                if deadlines:
                    wait_s = max(0.0, min(1.0, min(deadlines) - time.monotonic()))
                ready = set(wait_conns([w.conn for w in live], wait_s)) if live else set()
                for w in live:
                    while w.conn in ready and w.conn.poll():
                        try:
                            msg = w.conn.recv()
                        except (EOFError, OSError):
                            break  # the dead worker is handled at the top of the loop
                        received(w, msg)
                now = time.monotonic()
                for w in live:
                    for jid, f in list(w.flights.items()):
                        if now >= f.deadline:
                            del w.flights[jid]
                            w.abandoned.add(jid)
                            finish(f.job, failed_outcome(
                                f.job, ExitReason.time_limit,
                                f"given up after {f.job.time_limit_s:g} s (+{cfg.grace_s:g} s "
                                "grace): rollout time limit", attempts=f.attempt,
                                wall_s=now - f.sent))
        except BaseException:
            self.close()
            raise
        return results

    def close(self) -> None:
        for w in self._workers:
            if w is not None:
                try:
                    w.conn.send(None)
                except (OSError, BrokenPipeError):
                    pass
        for w in self._workers:
            if w is not None:
                w.proc.join(10)
        self._kill()

"""Executor ``ray``: each rollout a Ray task, on a local Ray that hevo starts or on a cluster.

The driver (the ``hevo run`` process) stays the only writer of the results directory: a task gets
the harness worktree as bytes from Ray's object store (a tar, content-addressed, put once per
commit), runs :func:`hevo.core.rollout.run_rollout` against an unpacked copy in the node's temp
folder, and sends back the Rollout and its frames, which the driver writes at the job's record
path. Nothing assumes a shared file system.

Each task first yields a "started" message (worker PID, node), so the time limit counts from the
moment the rollout really starts, not from when it was queued. A task past its limit plus
``grace_s`` is cancelled with ``ray.cancel(force=True)``, which kills the worker process (and its
process group). A lost worker or node is retried up to ``max_retries`` times, each attempt
recorded; Ray's own task retries are off so that hevo sees and records every one.

``ray`` is imported inside methods only, so registering this plugin stays cheap.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import shutil
import socket
import tarfile
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

from hevo.core import (
    Executor,
    ExitReason,
    PluginConfig,
    PluginError,
    RolloutJob,
    RolloutOutcome,
    TimelineEvent,
)
from hevo.core.worker import failed_outcome, should_retry
from pydantic import Field

#: environment variables the workers need to find the same plugins as the driver
PLUGIN_ENV = ("HEVO_PLUGINS", "HEVO_DISABLE_PLUGIN_AUTOLOAD", "HEVO_DISABLE_PLUGINS")
#: folders of a harness worktree that never travel to the workers
_SKIP = {".git", "__pycache__", ".pytest_cache", ".mypy_cache", ".ruff_cache"}


# --------------------------------------------------------------------------- harness as bytes


def pack_tree(root: Path) -> bytes:
    """A deterministic tar of ``root`` (sorted, no owners or times, no .git): the same tree gives
    the same bytes, so its digest names its content."""
    buf = io.BytesIO()

    def norm(info: tarfile.TarInfo) -> tarfile.TarInfo:
        info.uid = info.gid = 0
        info.uname = info.gname = ""
        info.mtime = 0
        info.mode = 0o755 if info.isdir() or info.mode & 0o111 else 0o644
        return info

    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames[:] = sorted(d for d in dirnames if d not in _SKIP)
            base = Path(dirpath)
            for name in [*dirnames, *sorted(f for f in filenames if f not in _SKIP)]:
                p = base / name
                tar.add(p, arcname=str(p.relative_to(root)), recursive=False, filter=norm)
    return buf.getvalue()


def unpack_tree(data: bytes, digest: str) -> Path:
    """Unpack a :func:`pack_tree` tar once per node (rename is atomic, so concurrent workers on
    one node agree on a single complete copy). The path depends on the digest only, which keeps
    the harness module cached across the rollouts of a worker."""
    base = Path(tempfile.gettempdir()) / f"hevo-ray-{os.getuid()}" / "harness"
    base.mkdir(parents=True, exist_ok=True)
    for d in (base.parent, base):  # in a shared /tmp: made by someone else, it is not ours
        st = d.lstat()
        if st.st_uid != os.getuid() or st.st_mode & 0o022 or not d.is_dir() or d.is_symlink():
            raise PluginError(f"{d} is not this user's own folder (owner uid {st.st_uid}, mode "
                              f"{st.st_mode & 0o7777:o}): another user may have planted harness "
                              "trees in it; remove it or set TMPDIR for the Ray workers")
    dest = base / digest[:20]
    if dest.is_dir():
        try:
            os.utime(dest)  # in use: kept by _prune
            if dest.stat().st_mode & 0o755 != 0o755:
                os.chmod(dest, 0o755)  # unpacked 0700 by an earlier hevo
        except OSError:
            pass
        return dest
    _prune(base, max_age_s=7 * 86400)
    tmp = Path(tempfile.mkdtemp(dir=base, prefix=".unpack-"))
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        if hasattr(tarfile, "data_filter"):
            tar.extractall(tmp, filter="data")
        else:  # Python < 3.11.4
            tar.extractall(tmp)
    # mkdtemp makes it 0700: a rollout's sandbox runs as a uid of its own (core/sandbox.py),
    # which must read the tree it is given
    os.chmod(tmp, 0o755)
    try:
        os.rename(tmp, dest)
    except OSError:  # another worker of this node won the race
        shutil.rmtree(tmp, ignore_errors=True)
    return dest


def _prune(base: Path, max_age_s: float) -> None:
    """Remove harness copies not unpacked for a week (a node serves many campaigns)."""
    now = time.time()
    for p in base.iterdir():
        try:
            if now - p.stat().st_mtime > max_age_s:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            pass


#: Run beside a driver that started its own Ray: when the driver dies without ray.shutdown()
#: (kill -9), Ray's node processes end with it but some of their children (the dashboard and
#: runtime_env agents) are left to init; this kills every process that descended from the
#: Ray processes the driver started (checked by start time, so a reused PID is never hit).
_WATCH = r"""
import os, signal, sys, time
driver, me = int(sys.argv[1]), os.getpid()
def table():
    out = {}
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/stat") as f:
                    v = f.read().rsplit(")", 1)[1].split()
                with open(f"/proc/{p}/cmdline", "rb") as f:
                    cmd = f.read()
                out[int(p)] = (int(v[1]), v[19], cmd)
            except (OSError, IndexError, ValueError):
                pass
    return out
seen = {}
while True:
    t = table()
    if driver not in t:
        break
    todo = [pid for pid, (pp, _, cmd) in t.items() if pp == driver and b"/ray/" in cmd]
    while todo:
        x = todo.pop()
        if x not in seen and x != me:
            seen[x] = t[x][1]
            todo += [pid for pid, (pp, _, _) in t.items() if pp == x]
    time.sleep(2)
time.sleep(3)
t = table()
for pid, start in seen.items():
    if pid in t and t[pid][1] == start:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
"""


def _watch_driver() -> Any:
    if not Path("/proc/self/stat").exists():
        return None
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-c", _WATCH, str(os.getpid())],
                            start_new_session=True, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


# --------------------------------------------------------------------------- on the worker


def rollout_task(job: RolloutJob, harness: bytes, digest: str) -> Iterator[dict[str, Any]]:
    """The Ray task of one rollout (a generator: "started", then the result).

    Runs in a Ray worker process, which Ray reuses across rollouts, so the worker's
    :class:`~hevo.core.rollout.RolloutWorld` keeps simulators and browsers warm as the local
    executor's workers do.
    """
    import ray

    yield {"pid": os.getpid(), "node": ray.get_runtime_context().get_node_id(),
           "host": socket.gethostname()}
    from hevo.core.worker import run_rollout

    root = unpack_tree(harness, digest)
    # the worker writes nothing: the outcome (rollout + frame bytes) goes back to the driver
    yield {"outcome": run_rollout(dataclasses.replace(job, harness_dir=str(root)))}


def probe_task(components: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Run once per executor on a worker: what that worker can build."""
    import sys

    from hevo.core import __version__
    from hevo.core.worker import registry

    reg = registry()
    return {"hevo": __version__, "python": sys.version.split()[0],
            "names": {kind: reg.names(kind) for kind in components}}


# --------------------------------------------------------------------------- on the driver


@dataclasses.dataclass
class _Task:
    job: RolloutJob
    attempt: int
    gen: Any
    submitted: float
    started: float | None = None
    deadline: float = math.inf
    pid: int | None = None
    where: str = ""


class RayExecutor(Executor):
    """Runs each rollout as a Ray task with declared resources."""

    name = "ray"
    requires: ClassVar[tuple[str, ...]] = ("ray",)
    extra: ClassVar[str] = "ray"

    class Config(PluginConfig):
        address: str | None = Field(
            None, description="None: start a local Ray for this run and stop it at the end. "
            "'auto': the cluster this machine belongs to (`ray start`, or RAY_ADDRESS). "
            "'HOST:PORT': a cluster's GCS address. 'ray://HOST:10001': Ray Client (needs "
            "ray[client]).")
        num_cpus: float = Field(1.0, gt=0, le=512, description="CPUs one rollout reserves "
                                "(the simulator, plus a browser or CLI agent if any).")
        memory_mb: int | None = Field(None, ge=1, le=4_194_304, description="Memory one rollout "
                                      "reserves, MiB (Ray schedules by it; it does not enforce "
                                      "it). None: no reservation.")
        num_gpus: float = Field(0.0, ge=0, le=64, description="GPUs one rollout reserves "
                                "(e.g. 0.25 for GPU rendering shared by four rollouts).")
        resources: dict[str, float] = Field(
            default_factory=dict, description="Custom Ray resources one rollout reserves, e.g. "
            "{'robosuite': 1} to keep rollouts on nodes started with --resources "
            "'{\"robosuite\": 8}'.")
        max_concurrent: int | None = Field(
            None, ge=1, le=100_000, description="Rollouts in flight at once. None: as many as "
            "the cluster's nodes fit now (set it explicitly on an autoscaling cluster).")
        max_retries: int | None = Field(
            None, ge=0, le=10, description="Retries of a rollout whose worker or node was lost "
            "(or that ended in infra_error). None: the spec's rollout.retries.")
        grace_s: float = Field(10.0, ge=0, le=600, description="Time past a rollout's limit "
                               "before its task is cancelled and its worker killed.")
        scheduling: Literal["DEFAULT", "SPREAD"] = Field(
            "DEFAULT", description="Ray scheduling strategy: SPREAD places rollouts on as many "
            "nodes as possible (less contention per node), DEFAULT packs them.")
        runtime_env: dict[str, Any] = Field(
            default_factory=dict, description="Ray runtime_env merged into every rollout task "
            "(pip, py_modules, env_vars, container, ...): how code the workers lack gets there.")
        forward_env: list[str] = Field(
            default_factory=lambda: list(PLUGIN_ENV), description="Environment variables whose "
            "values the driver copies into the workers' environment (the plugin variables by "
            "default; add the agent's API key variables here).")
        local_num_cpus: int = Field(2, ge=1, le=1024, description="CPUs of the local Ray that "
                                    "hevo starts (address None).")
        local_num_gpus: int = Field(0, ge=0, le=64, description="GPUs of the local Ray.")
        local_resources: dict[str, float] = Field(default_factory=dict, description="Custom "
                                                  "resources of the local Ray.")
        local_object_store_mb: int = Field(128, ge=80, le=1_048_576, description="Object store "
                                           "of the local Ray, MiB (results and harness tars).")
        probe_timeout_s: float = Field(600.0, gt=0, le=7200, description="How long the check "
                                       "that workers can build the spec's plugins may wait for "
                                       "a worker (runtime_env setup included).")
        log_to_driver: bool = Field(False, description="Stream the workers' stdout and stderr "
                                    "to the driver's console.")

    config: Config

    def __init__(self, config: PluginConfig | None = None) -> None:
        super().__init__(config)
        self._connected = False  # by us: close() disconnects
        self._owned = False  # a local Ray we started: close() stops it
        self._harness: dict[tuple[str, str], tuple[str, Any]] = {}
        self._probed: set[str] = set()
        self._remote: Any = None
        self._task_env: dict[str, Any] | None = None
        self._watch: Any = None
        #: every lost attempt, in order (also noted in the rollout's timeline)
        self.lost: list[dict[str, Any]] = []

    # ------------------------------------------------------------------ cluster
    def _connect(self) -> Any:
        import ray

        if self._remote is not None and ray.is_initialized():
            return ray
        c = self.config
        env = self._runtime_env()
        if not ray.is_initialized():
            # the runtime_env goes to the job: only there may it name local paths (py_modules,
            # working_dir), which Ray uploads to the cluster for every worker
            common: dict[str, Any] = {"log_to_driver": c.log_to_driver, "namespace": "hevo",
                                      "logging_level": logging.WARNING,
                                      "runtime_env": env or None}
            if c.address is None:
                # address="local": a new Ray even where RAY_ADDRESS names another
                ray.init(address="local", num_cpus=c.local_num_cpus, num_gpus=c.local_num_gpus,
                         resources=dict(c.local_resources) or None,
                         object_store_memory=c.local_object_store_mb * 2**20,
                         include_dashboard=False, **common)
                self._owned = True
                self._watch = _watch_driver()
            else:
                try:
                    ray.init(address=c.address, **common)
                except Exception as e:
                    raise PluginError(
                        f"executor ray: cannot connect to the Ray cluster at {c.address!r}: "
                        f"{type(e).__name__}: {e}. Fix: start it (`ray start --head` on the head "
                        "node), check the address, or set address: null for a local Ray") from e
            self._connected = True
            self._task_env = None
        else:  # Ray was started by the caller: the runtime_env can only go with each task
            self._task_env = env or None
        remote = ray.remote(max_retries=0, retry_exceptions=False)(rollout_task)
        if self._task_env is not None:
            try:
                remote.options(runtime_env=self._task_env)
            except ValueError as e:
                raise PluginError(
                    f"executor ray: {e} Ray was already initialized in this process, so hevo "
                    "cannot give the runtime_env to the job. Fix: let the executor connect (do "
                    "not call ray.init first), or name only URIs (a zip or wheel in storage the "
                    "workers reach) in runtime_env") from e
        self._remote = remote
        return ray

    def _request(self) -> dict[str, float]:
        c = self.config
        req = {"CPU": c.num_cpus, "GPU": c.num_gpus, **c.resources}
        if c.memory_mb:
            req["memory"] = float(c.memory_mb) * 2**20
        return {k: v for k, v in req.items() if v > 0}

    def capacity(self) -> int:
        """Rollouts the alive nodes fit at once with this config's request (Ray's totals)."""
        ray = self._connect()
        req = self._request()
        n = 0
        for node in ray.nodes():
            if node.get("Alive"):
                have = node.get("Resources", {})
                n += min(int(have.get(k, 0.0) / v + 1e-9) for k, v in req.items())
        return n

    def _concurrency(self) -> int:
        if self.config.max_concurrent is not None:
            return self.config.max_concurrent
        n = self.capacity()
        if n == 0:
            ray = self._connect()
            have = [node.get("Resources", {}) for node in ray.nodes() if node.get("Alive")]
            raise PluginError(
                f"executor ray: no node of the cluster fits one rollout's request {self._request()}"
                f" (nodes: {have}). Fix: lower num_cpus/memory_mb/num_gpus/resources, add nodes "
                "with them, or set max_concurrent on an autoscaling cluster")
        return n

    def _runtime_env(self) -> dict[str, Any]:
        env = dict(self.config.runtime_env)
        fwd = {k: os.environ[k] for k in self.config.forward_env if k in os.environ}
        env_vars = {**fwd, **dict(env.get("env_vars") or {})}
        if env_vars:
            env["env_vars"] = env_vars
        return env

    def _options(self) -> dict[str, Any]:
        c = self.config
        opts: dict[str, Any] = {"num_cpus": c.num_cpus, "num_gpus": c.num_gpus,
                                "scheduling_strategy": c.scheduling}
        if c.memory_mb:
            opts["memory"] = c.memory_mb * 2**20
        if c.resources:
            opts["resources"] = dict(c.resources)
        if self._task_env is not None:
            opts["runtime_env"] = self._task_env
        return opts

    def _probe(self, components: dict[str, dict[str, Any]]) -> None:
        """Fail fast, with the fix, when workers cannot build the spec's plugins (rather than
        100 rollouts ending in infra_error)."""
        key = json.dumps(components, sort_keys=True, default=str)
        if key in self._probed:
            return
        ray = self._connect()
        from hevo.core import __version__

        fn = ray.remote(num_cpus=0, max_retries=1)(probe_task)
        ref = fn.options(runtime_env=self._task_env).remote(components)
        fix = ("Fix: install hevo and the spec's plugins on every node (the same versions as "
               "here), or ship them with runtime_env (pip / py_modules)")
        try:
            info = ray.get(ref, timeout=self.config.probe_timeout_s)
        except ray.exceptions.GetTimeoutError as e:
            ray.cancel(ref, force=True)
            raise PluginError(f"executor ray: no worker started hevo within "
                              f"{self.config.probe_timeout_s:g} s (probe_timeout_s). {fix}") from e
        except Exception as e:
            cause = getattr(e, "cause", None) or e  # a RayTaskError wraps the worker's error
            raise PluginError(f"executor ray: a worker could not load hevo's plugins: "
                              f"{type(cause).__name__}: {str(cause).strip()[-800:]}. {fix}") from e
        if info["hevo"] != __version__:
            raise PluginError(f"executor ray: the workers run hevo {info['hevo']}, this driver "
                              f"hevo {__version__}. Install the same version on the cluster")
        for kind, section in components.items():
            have = info["names"].get(kind, [])
            if section.get("type") not in have:
                raise PluginError(
                    f"executor ray: the workers cannot build {kind} {section.get('type')!r} "
                    f"(available there: {', '.join(have) or 'none'}). Fix: install the plugin's "
                    "distribution on every node, or name its module in HEVO_PLUGINS (forwarded "
                    "by forward_env) and ship it with runtime_env py_modules")
        self._probed.add(key)

    def _harness_ref(self, job: RolloutJob) -> tuple[str, Any]:
        key = (job.harness_dir, job.harness_commit)
        got = self._harness.get(key)
        if got is None:
            ray = self._connect()
            data = pack_tree(Path(job.harness_dir))
            digest = hashlib.sha256(data).hexdigest()
            same = next((v for v in self._harness.values() if v[0] == digest), None)
            got = same or (digest, ray.put(data))
            self._harness[key] = got
        return got

    # ------------------------------------------------------------------ the loop
    def run(self, jobs: Sequence[RolloutJob],
            on_done: Callable[[RolloutJob, RolloutOutcome], None],
            should_stop: Callable[[], bool] | None = None,
            should_drain: Callable[[], bool] | None = None) -> list[RolloutOutcome]:
        results: list[RolloutOutcome] = []
        if not jobs:
            return results
        ray = self._connect()

        limit = self._concurrency()
        self._probe(jobs[0].components)
        opts = self._options()
        retries_cap = self.config.max_retries
        queue: deque[tuple[RolloutJob, int]] = deque((j, 1) for j in jobs)
        notes: dict[str, list[str]] = {}
        flying: dict[Any, _Task] = {}

        def finish(job: RolloutJob, outcome: RolloutOutcome) -> None:
            results.append(outcome)
            on_done(job, outcome)

        def retries(job: RolloutJob) -> int:
            return job.retries if retries_cap is None else retries_cap

        def lost(t: _Task, why: str) -> None:
            """An attempt that did not produce a rollout: retry it or give up (infra_error)."""
            line = f"attempt {t.attempt} lost{' on ' + t.where if t.where else ''}: {why}"
            notes.setdefault(t.job.record_path, []).append(line)
            self.lost.append({"label": t.job.label, "case": t.job.case.key,
                              "attempt": t.attempt, "pid": t.pid, "where": t.where,
                              "error": why})
            if should_retry(ExitReason.infra_error, t.attempt, retries(t.job)):
                queue.appendleft((t.job, t.attempt + 1))
                return
            finish(t.job, failed_outcome(t.job, ExitReason.infra_error,
                                         "\n".join(notes.pop(t.job.record_path, [])),
                                         attempts=t.attempt,
                                         wall_s=time.monotonic() - t.submitted))

        def landed(t: _Task, msg: dict[str, Any]) -> None:
            outcome = msg["outcome"]
            if not isinstance(outcome, RolloutOutcome):
                lost(t, "the task returned no rollout")
                return
            r = outcome.rollout
            if should_retry(r.exit_reason, t.attempt, retries(t.job)):
                first = (r.error or "").strip().splitlines()[:1]
                lost(t, "rollout ended in infra_error: " + (first[0] if first else "?"))
                return
            finish(t.job, _with_notes(outcome, t.attempt, notes.pop(t.job.record_path, [])))

        try:
            while queue or flying:
                if should_stop is not None and should_stop():
                    for gen in flying:
                        ray.cancel(gen, force=True)
                    flying.clear()
                    queue.clear()
                    break
                if should_drain is not None and queue and should_drain():
                    queue.clear()
                while queue and len(flying) < limit:
                    job, attempt = queue.popleft()
                    digest, ref = self._harness_ref(job)
                    gen = self._remote.options(**opts).remote(job, ref, digest)
                    flying[gen] = _Task(job, attempt, gen, submitted=time.monotonic())
                if not flying:
                    break
                now = time.monotonic()
                wait_s = min([1.0, *(max(0.0, t.deadline - now) for t in flying.values())])
                ready, rest = ray.wait(list(flying), num_returns=1, timeout=wait_s)
                if ready and rest:
                    more, _ = ray.wait(rest, num_returns=len(rest), timeout=0)
                    ready += more
                for gen in ready:
                    t = flying[gen]
                    try:
                        msg = ray.get(next(gen))
                    except StopIteration:
                        del flying[gen]
                        lost(t, "the task ended without a result")
                        continue
                    except Exception as e:  # worker or node lost, task error, runtime_env
                        del flying[gen]
                        lost(t, _describe(e, t))
                        continue
                    if "pid" in msg:
                        t.started = time.monotonic()
                        t.deadline = t.started + t.job.time_limit_s + self.config.grace_s
                        t.pid, t.where = msg["pid"], f"{msg['host']} pid {msg['pid']}"
                    else:
                        del flying[gen]
                        landed(t, msg)
                now = time.monotonic()
                for gen, t in list(flying.items()):
                    if now >= t.deadline:
                        ray.cancel(gen, force=True)
                        del flying[gen]
                        finish(t.job, failed_outcome(
                            t.job, ExitReason.time_limit, "\n".join([
                                *notes.pop(t.job.record_path, []),
                                f"cancelled after {t.job.time_limit_s:g} s "
                                f"(+{self.config.grace_s:g} s grace): rollout time "
                                f"limit; worker {t.where} killed"]),
                            attempts=t.attempt, wall_s=now - (t.started or t.submitted)))
        except BaseException:
            for gen in flying:
                try:
                    ray.cancel(gen, force=True)
                except Exception:
                    pass
            raise
        return results

    def close(self) -> None:
        """Called by the loop when the campaign ends: disconnect, and stop a local Ray we
        started."""
        if self._connected:
            import ray

            ray.shutdown()
        if self._watch is not None:
            self._watch.kill()
            self._watch.wait()
            self._watch = None
        self._connected = self._owned = False
        self._harness.clear()
        self._probed.clear()
        self._remote = None
        self._task_env = None


def _with_notes(outcome: RolloutOutcome, attempt: int, notes: list[str]) -> RolloutOutcome:
    """The lost attempts, recorded where the rollout's reader looks (frame indices shift)."""
    r = outcome.rollout
    if not notes and attempt == 1:
        return outcome
    pre = tuple(TimelineEvent(t=0.0, kind="note", name="retry", text=n) for n in notes)
    frames = tuple(dataclasses.replace(f, event=f.event + len(pre)) if f.event >= 0 else f
                   for f in outcome.frames)
    return RolloutOutcome(rollout=r.model_copy(update={"timeline": pre + r.timeline,
                                                       "attempts": attempt}), frames=frames)


def _describe(e: BaseException, t: _Task) -> str:
    import ray.exceptions as rex

    kind = type(e).__name__
    text = str(e).strip().splitlines()
    first = text[0][:300] if text else ""
    if isinstance(e, rex.WorkerCrashedError):
        return f"the worker process died ({kind})"
    if isinstance(e, rex.NodeDiedError | rex.LocalRayletDiedError):
        return f"the node died ({kind}: {first})"
    if isinstance(e, rex.OutOfMemoryError):
        return f"Ray killed the worker for memory ({kind}); raise memory_mb"
    if isinstance(e, rex.TaskCancelledError):
        return f"the task was cancelled outside hevo ({kind})"
    if isinstance(e, rex.RayTaskError):
        return f"the task raised {first}"
    return f"{kind}: {first}"

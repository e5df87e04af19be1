"""Running untrusted code: the one place in hevo that starts the harness, the task agent and the
optimizer CLIs, inside a bubblewrap sandbox, or, when the spec says ``sandbox: {mode: off}``, as
plain processes under the same limits, environment and tree kill.

API
---
``SandboxPolicy`` (frozen): what one sandboxed process tree may see and use.
    ``mode``          ``"bwrap"`` | ``"off"``
    ``ro_binds``      ``((host path, path inside), ...)`` read-only
    ``rw_binds``      the same, writable. As root, the tree is handed to the sandbox's own user
                      for the step and back to its owner afterwards (files with other hard links
                      are left alone)
    ``network``       ``"none"``: a network namespace of its own (its own loopback, not the
                      host's); ``"host"``: the host's (only for CLIs that call a model API)
    ``env``           the WHOLE environment inside; build it with :func:`base_env`
    ``cwd``           working directory inside
    ``memory_mb cpu_s file_mb nproc nofile``  RLIMIT_DATA (private writable memory; not
                      RLIMIT_AS, which JS runtimes cannot live under), _CPU, _FSIZE, _NPROC,
                      _NOFILE (None: none)
    ``tmp_mb``        size of the private ``/tmp`` (a tmpfs) and ``/dev/shm``
    ``output_bytes``  console output kept when captured (head and tail; the cut is counted)
    ``wall_s``        wall-clock limit of the whole step (None: none)
    ``python``        bind what this interpreter needs read-only (:func:`python_binds`)
    ``nested``        the process may build namespaces of its own (hevo's zygote fork server)
    ``inside(host)``  the path inside the sandbox that shows host path ``host`` (or None)
``check_available(mode)``       raises :class:`~hevo.core.errors.SandboxError` naming the fix
``policy_from_spec(section, **overrides)``   the spec's ``sandbox:`` section as a policy
``base_env(extra=None)``        PATH, HOME=/tmp/home, TMPDIR, LANG, PYTHONDONTWRITEBYTECODE, ...
``python_binds()``              the interpreter's prefixes, site-packages, hevo's package folders
``Sandboxed(argv, policy, *, pass_fds=(), stdin=None, capture=True, stdout=None, stderr=None)``
    a running sandboxed process tree: ``pid``, ``uid``, ``stdout`` (with ``stdout=PIPE``),
    ``poll()``, ``wait(timeout=None) -> SandboxResult`` (kills it at ``timeout``), ``kill()``
    (the whole tree), ``close()``; a context manager that kills on exit
``SandboxResult``   ``returncode`` (negative: killed by that signal), ``output``, ``cut_bytes``,
    ``timed_out``, ``signal``, ``limit`` (``wall_s``/``cpu_s``/``file_mb`` when the kernel says
    which limit ended it), ``wall_s``; ``ok``; ``describe()``
``run(argv, policy, timeout=None, input=None, pass_fds=()) -> SandboxResult``
``read_untrusted(path, limit)``  a file that sandboxed code could have written, read safely
``walk_untrusted(root)``        the files under such a folder, links never followed
``SANDBOX_UID``     the uid a nested sandbox's children switch to
``$HEVO_BWRAP``     another bubblewrap executable (default: ``bwrap`` on the system's PATH)

What runs (bwrap mode)
----------------------
``bwrap`` (its options come through a memfd, so no bind path or environment value shows in a
process listing) -> the sandbox's PID 1 (bwrap's reaper) -> [as root: ``setpriv`` to a uid of its
own, no capabilities, empty bounding set] -> ``prlimit`` (the rlimits) -> ``argv``. New PID, IPC,
UTS, cgroup (and, with ``network: none``, network) namespaces; ``--die-with-parent
--new-session --clearenv``; nothing of ``/`` but ``/usr``, ``/bin``, ``/sbin``, ``/lib*``, an
allowlist of ``/etc`` (no shadow, no keys; a minimal passwd), the binds, a new ``/dev`` and
``/proc``, and a private tmpfs ``/tmp``. When the command exits, or on :meth:`Sandboxed.kill`,
PID 1 ends and the kernel kills every process left in the namespace: a forked, ``setsid``'d
daemon does not outlive its step.

Why a uid of its own: RLIMIT_NPROC is not enforced for uid 0, and a uid per sandbox also keeps
concurrent sandboxes out of each other's files. Run by root, each sandbox gets a fresh uid from
``0x70000000 + [0, 2**24)``; run by another user it is that user in a user namespace of its own
(then RLIMIT_NPROC counts the processes of that namespace).

``nested`` (the zygote): the command runs as uid 0 of a user namespace of its own (mapped to
host root; :data:`SANDBOX_UID` maps to the sandbox's own uid) with CAP_SYS_ADMIN, CAP_SETUID,
CAP_SETGID, CAP_SETPCAP and CAP_KILL in that namespace only, so it can give each child its own
mount and PID namespaces. Its children should ``setgroups([]); setgid(SANDBOX_UID);
setuid(SANDBOX_UID)`` before running untrusted code: only then do RLIMIT_NPROC and file
ownership hold for them.

Mode off: ``python -I -S -c REAPER`` (a subreaper that applies the rlimits, runs ``argv`` and, when
it exits or on kill, kills every descendant, daemons included) in a process group of its own, the
same environment, a private scratch folder standing for ``/tmp``. No namespaces, so every argument,
the cwd and each environment value that names a path inside a bind (or under ``/tmp``) is
rewritten to the host path the bind shows. RLIMIT_NPROC does not hold for root.

The sandbox dies with the thread that started it (bwrap's ``--die-with-parent`` is
PR_SET_PDEATHSIG, which follows the creating thread): start it from a thread that outlives it.
Measured start-up cost: see ``docs/benchmarks.md`` ("Sandbox").
"""

from __future__ import annotations

import ast
import contextlib
import functools
import importlib.util
import json
import os
import random
import select
import shutil
import signal
import site
import stat
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .errors import SandboxError

#: the uid that a nested sandbox's children switch to (mapped to the sandbox's own uid)
SANDBOX_UID = 1000
_UID_BASE, _UID_SPAN = 0x7000_0000, 1 << 24
_UIDS_IN_USE: set[int] = set()
_UIDS_LOCK = threading.Lock()

#: what of /etc a sandbox sees (each only if it exists): the loader, TLS roots, fonts, name
#: service, time zone and Debian's alternatives; never shadow, ssh keys or ssl/private
ETC_ALLOW = ("ld.so.cache", "ld.so.conf", "ld.so.conf.d", "ssl/certs", "ssl/openssl.cnf",
             "ca-certificates", "ca-certificates.conf", "pki/tls/certs", "pki/ca-trust",
             "crypto-policies", "fonts", "alternatives", "localtime", "timezone", "nsswitch.conf",
             "host.conf", "hosts", "gai.conf", "services", "protocols", "mime.types",
             "os-release", "debian_version", "gitconfig")
#: only with network "host"
ETC_NET = ("resolv.conf",)
SYSTEM_DIRS = ("/usr", "/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32")
_NESTED_CAPS = ("CAP_SYS_ADMIN", "CAP_SETUID", "CAP_SETGID", "CAP_SETPCAP", "CAP_KILL")

PIPE = subprocess.PIPE
STDOUT = subprocess.STDOUT


# --------------------------------------------------------------------------- the policy


class SandboxPolicy(BaseModel):
    """What one sandboxed process tree may see and use (see the module's docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["bwrap", "off"] = Field("bwrap", description="`bwrap`, or `off` (trusted code).")
    ro_binds: tuple[tuple[str, str], ...] = Field((), description="(host path, path inside), "
                                                  "read-only.")
    rw_binds: tuple[tuple[str, str], ...] = Field((), description="(host path, path inside), "
                                                  "writable.")
    network: Literal["none", "host"] = Field("none", description="`none`: a network namespace "
                                             "of its own; `host`: the host's.")
    env: dict[str, str] = Field(default_factory=dict, description="The whole environment.")
    cwd: str = Field("/", description="Working directory inside.")
    memory_mb: int | None = Field(4096, ge=16, description="RLIMIT_DATA, MiB.")
    cpu_s: int | None = Field(3600, ge=1, description="RLIMIT_CPU, seconds (per process).")
    file_mb: int | None = Field(256, ge=1, description="RLIMIT_FSIZE, MiB.")
    nproc: int | None = Field(256, ge=1, description="RLIMIT_NPROC (processes and threads).")
    nofile: int | None = Field(4096, ge=16, description="RLIMIT_NOFILE.")
    tmp_mb: int = Field(512, ge=1, description="Size of the private /tmp and /dev/shm, MiB.")
    output_bytes: int = Field(1 << 20, ge=64, description="Captured console output kept.")
    wall_s: float | None = Field(None, gt=0, description="Wall-clock limit of the step.")
    python: bool = Field(True, description="Bind what this interpreter needs, read-only.")
    nested: bool = Field(False, description="May build namespaces of its own (the zygote).")

    def binds(self) -> list[tuple[str, str, bool]]:
        """Every bind as (host, inside, writable), the interpreter's included."""
        out = [(h, i, False) for h, i in (python_binds() if self.python else ())]
        out += [(h, i, False) for h, i in self.ro_binds]
        out += [(h, i, True) for h, i in self.rw_binds]
        return out

    def inside(self, host: str | os.PathLike[str]) -> str | None:
        """The path inside the sandbox that shows ``host`` (the deepest bind that covers it), or
        None when no bind does. Mode off: ``host`` itself."""
        host = os.path.abspath(os.fspath(host))
        if self.mode == "off":
            return host
        best: tuple[int, str] | None = None
        for h, i, _ in self.binds():
            h = os.path.abspath(h)
            if _under(host, h) and (best is None or len(h) > best[0]):
                best = (len(h), i + host[len(h):])
        return best[1] if best else None


def _under(path: str, top: str) -> bool:
    return path == top or path.startswith(top.rstrip("/") + "/")


def policy_from_spec(section: dict[str, Any] | None, **overrides: Any) -> SandboxPolicy:
    """The spec's ``sandbox:`` section (``mode``, ``memory_mb``, ``cpu_s``, ``file_mb``,
    ``nproc``, ``output_kb``; as ``RolloutJob.sandbox`` carries it) with ``overrides`` (any
    :class:`SandboxPolicy` field). Keys this version does not know are ignored."""
    section = dict(section or {})
    fields: dict[str, Any] = {k: section[k] for k in ("mode", "memory_mb", "cpu_s", "file_mb",
                                                      "nproc", "nofile", "tmp_mb", "wall_s")
                              if section.get(k) is not None}
    if section.get("output_kb") is not None:
        fields["output_bytes"] = int(section["output_kb"]) * 1024
    fields.update(overrides)
    return SandboxPolicy(**fields)


def base_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment every sandboxed process starts from: no variable of the caller's (so no
    secret) reaches it, only these and ``extra``."""
    env = {
        "PATH": os.pathsep.join(dict.fromkeys([_interpreter_bin(), "/usr/local/bin", "/usr/bin",
                                               "/bin"])),
        "HOME": "/tmp/home",
        "TMPDIR": "/tmp",
        "LANG": "C.UTF-8",
        "PYTHONDONTWRITEBYTECODE": "1",
        "PYTHONNOUSERSITE": "1",
    }
    env.update(extra or {})
    return env


def _interpreter_bin() -> str:
    return os.path.dirname(os.path.abspath(sys.executable))


@functools.lru_cache(maxsize=1)
def python_binds() -> tuple[tuple[str, str], ...]:
    """What this interpreter needs inside, bound at the same paths (read-only): its prefixes and
    site-packages, and the folders of hevo's own packages (of an editable install too, never
    the repository around them). Other editable installs are bound through their finders'
    package maps; path-style ``.pth`` entries are not (they may name a whole repository)."""
    cands: list[str] = [sys.prefix, sys.base_prefix, sys.exec_prefix, sys.base_exec_prefix,
                        _interpreter_bin(), os.path.dirname(os.path.realpath(sys.executable))]
    paths = sysconfig.get_paths()
    cands += [paths[k] for k in ("stdlib", "platstdlib", "purelib", "platlib") if k in paths]
    cands += site.getsitepackages()
    for name in ("hevo.core", "hevo.plugins", "hevo.testing", "hevo.harnesses"):
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.submodule_search_locations:
            cands += list(spec.submodule_search_locations)
    for sp in site.getsitepackages():
        cands += _editable_maps(Path(sp))
    out: list[str] = []
    for c in cands:
        for p in dict.fromkeys([os.path.abspath(c), os.path.realpath(c)]):
            if os.path.exists(p) and not any(_under(p, s) for s in SYSTEM_DIRS):
                out.append(p)
    kept = sorted(set(out), key=lambda p: (len(p), p))
    top: list[str] = []
    for p in kept:
        if not any(_under(p, t) for t in top):
            top.append(p)
    return tuple((p, p) for p in top)


def _editable_maps(site_dir: Path) -> list[str]:
    """Package folders named by setuptools' editable finders (``MAPPING = {...}``)."""
    out: list[str] = []
    for f in site_dir.glob("__editable__*finder.py"):
        try:
            tree = ast.parse(f.read_text())
        except (OSError, SyntaxError, ValueError):
            continue
        for node in tree.body:
            if isinstance(node, ast.AnnAssign):
                target: ast.expr = node.target
                value = node.value
            elif isinstance(node, ast.Assign) and node.targets:
                target, value = node.targets[0], node.value
            else:
                continue
            if isinstance(target, ast.Name) and target.id == "MAPPING" and value is not None:
                with contextlib.suppress(ValueError):
                    mapping = ast.literal_eval(value)
                    if isinstance(mapping, dict):
                        out += [str(v) for v in mapping.values()]
    return out


# --------------------------------------------------------------------------- availability


def check_available(mode: str) -> None:
    """Raise :class:`SandboxError` naming the fix unless untrusted code can run in ``mode`` here
    (for ``bwrap``: the binaries exist and a trivial sandbox starts; checked once per
    process)."""
    if mode == "off":
        return
    if mode != "bwrap":
        raise SandboxError(f"unknown sandbox mode {mode!r}; available: bwrap, off")
    _probe_bwrap()


_FIX = ("fix: `apt-get install bubblewrap` (Debian/Ubuntu; `bash scripts/bootstrap` does it as "
        "root), or set `sandbox: {mode: off}` in the spec to run code you trust without one")


@functools.lru_cache(maxsize=1)
def _probe_bwrap() -> None:
    # lru_cache keeps only a success: a failed probe raises and is tried again next time
    missing = [b for b in ("bwrap", "prlimit", *(("setpriv",) if os.geteuid() == 0 else ()))
               if _which(b) is None]
    if missing:
        what = "bubblewrap (bwrap)" if "bwrap" in missing else \
            f"util-linux's {' and '.join(missing)}"
        raise SandboxError(f"{what} is not installed, and hevo runs untrusted code (the "
                           "harness, the task agent, the optimizer CLIs) only inside a sandbox; "
                           + (_FIX if "bwrap" in missing else
                              "fix: `apt-get install util-linux`, or `sandbox: {mode: off}`"))
    policy = SandboxPolicy(python=False, env=base_env(), memory_mb=256, cpu_s=10, wall_s=60)
    try:
        res = run(["/bin/sh", "-c", "echo ok"], policy, _probe=True)
    except (OSError, SandboxError) as e:
        raise SandboxError(f"bubblewrap could not start a sandbox here: {e}; {_FIX}") from e
    if res.returncode != 0 or res.output.strip() != "ok":
        raise SandboxError(
            f"bubblewrap could not start a sandbox here ({res.describe()}: "
            f"{res.output.strip()[-500:] or 'no output'}); it needs user namespaces when not "
            f"run as root (sysctl user.max_user_namespaces > 0, "
            f"kernel.unprivileged_userns_clone=1); {_FIX}")


def _which(name: str) -> str | None:
    if name == "bwrap" and os.environ.get("HEVO_BWRAP"):
        # a bubblewrap of one's own (or, in a test, none)
        return shutil.which(os.environ["HEVO_BWRAP"])
    return shutil.which(name, path=os.pathsep.join(
        ["/usr/bin", "/bin", "/usr/sbin", "/sbin", os.environ.get("PATH", "")]))


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class SandboxResult:
    """How a sandboxed step ended."""

    returncode: int
    output: str = ""
    cut_bytes: int = 0
    timed_out: bool = False
    signal: int | None = None
    limit: str | None = None
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.returncode == 0 and not self.timed_out

    def describe(self) -> str:
        """One line: how it ended, naming the limit where the kernel says which one."""
        if self.timed_out:
            return "stopped at the wall-clock limit (wall_s)"
        if self.limit == "cpu_s":
            return "killed by SIGXCPU: its CPU-time limit (cpu_s) was reached"
        if self.limit == "file_mb":
            return "killed by SIGXFSZ: it wrote past its file-size limit (file_mb)"
        if self.signal is not None:
            return f"killed by {_signame(self.signal)}"
        return f"exit code {self.returncode}"


def _signame(n: int) -> str:
    try:
        return signal.Signals(n).name
    except ValueError:
        return f"signal {n}"


class _Output:
    """Keeps the head and the tail of a stream (``limit`` bytes in all) and counts the rest."""

    def __init__(self, limit: int) -> None:
        self.head_max = limit // 2
        self.tail_max = limit - self.head_max
        self.head = bytearray()
        self.tail = bytearray()
        self.total = 0

    def add(self, data: bytes) -> None:
        self.total += len(data)
        room = self.head_max - len(self.head)
        if room > 0:
            self.head += data[:room]
            data = data[room:]
        if data:
            self.tail += data
            if len(self.tail) > 2 * self.tail_max:
                del self.tail[: len(self.tail) - self.tail_max]

    def result(self) -> tuple[str, int]:
        tail = bytes(self.tail[-self.tail_max:]) if self.tail_max else b""
        cut = self.total - len(self.head) - len(tail)
        text = self.head.decode("utf-8", "replace")
        if cut:
            text += f"\n[... {cut} bytes of output cut ...]\n"
        return text + tail.decode("utf-8", "replace"), cut


# --------------------------------------------------------------------------- mode off

#: mode off's launcher: a subreaper that applies the rlimits, runs the command and, when it exits
#: or on SIGTERM (hevo's kill, or hevo dying: PDEATHSIG), kills every descendant it has, then
#: exits as the command did. Run as ``python -I -S -c REAPER CONFIG ARGV...``.
REAPER = r"""
import ctypes, json, os, resource, signal, sys, time
cfg = json.loads(sys.argv[1])
argv = sys.argv[2:]
libc = ctypes.CDLL(None, use_errno=True)
libc.prctl(36, 1, 0, 0, 0)
libc.prctl(1, signal.SIGTERM, 0, 0, 0)
if os.getppid() != cfg["parent"]:
    sys.exit(125)
class Stop(Exception):
    pass
def stop(*_):
    raise Stop()
signal.signal(signal.SIGTERM, stop)
for name, (soft, hard) in cfg["limits"].items():
    resource.setrlimit(getattr(resource, name), (soft, hard))
me = os.getpid()
def children():
    try:
        with open(f"/proc/{me}/task/{me}/children") as f:
            return [int(p) for p in f.read().split()]
    except OSError:
        out = []
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    with open(f"/proc/{d}/stat") as f:
                        if int(f.read().rsplit(")", 1)[1].split()[1]) == me:
                            out.append(int(d))
                except (OSError, ValueError, IndexError):
                    pass
        return out
def kill_all():
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    while True:
        kids = children()
        for k in kids:
            try:
                os.kill(k, signal.SIGKILL)
            except ProcessLookupError:
                pass
        try:
            while os.waitpid(-1, os.WNOHANG)[0]:
                pass
        except ChildProcessError:
            if not children():
                return
        time.sleep(0.005)
status = None
try:
    pid = os.fork()
    if pid == 0:
        try:
            for sig in (signal.SIGTERM, signal.SIGPIPE, signal.SIGXFSZ):
                signal.signal(sig, signal.SIG_DFL)  # Python ignores the last two
            os.chdir(cfg["cwd"])
            os.execvp(argv[0], argv)
        except BaseException as e:
            os.write(2, f"sandbox: cannot run {argv[0]}: {e}\n".encode())
        os._exit(127)
    while status is None:
        wpid, st = os.waitpid(-1, 0)
        if wpid == pid:
            status = st
except Stop:
    pass
kill_all()
if status is None or os.WIFSIGNALED(status):
    sig = os.WTERMSIG(status) if status is not None else signal.SIGKILL
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    if sig != signal.SIGKILL:
        signal.signal(sig, signal.SIG_DFL)
    os.kill(me, sig)
    time.sleep(1)
    os._exit(128 + sig)
os._exit(os.WEXITSTATUS(status))
"""


def _rlimits(p: SandboxPolicy) -> dict[str, tuple[int, int]]:
    out: dict[str, tuple[int, int]] = {"RLIMIT_CORE": (0, 0)}
    if p.memory_mb is not None:
        # RLIMIT_DATA (private writable memory), not RLIMIT_AS: V8 and JSC reserve far more
        # address space than they touch, and Codex's code mode dies under a 4 GiB RLIMIT_AS
        out["RLIMIT_DATA"] = (p.memory_mb << 20, p.memory_mb << 20)
    if p.cpu_s is not None:
        # soft < hard: the soft limit sends SIGXCPU, which names the cause; SIGKILL follows
        out["RLIMIT_CPU"] = (p.cpu_s, p.cpu_s + 2)
    if p.file_mb is not None:
        out["RLIMIT_FSIZE"] = (p.file_mb << 20, p.file_mb << 20)
    if p.nproc is not None:
        out["RLIMIT_NPROC"] = (p.nproc, p.nproc)
    if p.nofile is not None:
        out["RLIMIT_NOFILE"] = (p.nofile, p.nofile)
    return out


_PRLIMIT_OPT = {"RLIMIT_CORE": "core", "RLIMIT_DATA": "data", "RLIMIT_CPU": "cpu",
                "RLIMIT_FSIZE": "fsize", "RLIMIT_NPROC": "nproc", "RLIMIT_NOFILE": "nofile"}


# --------------------------------------------------------------------------- the process tree


class Sandboxed:
    """A sandboxed process tree running ``argv`` under ``policy``.

    Args:
        argv: the command, in the sandbox's terms (paths as seen inside).
        policy: what it may see and use.
        pass_fds: descriptors it inherits, at the same numbers (a socketpair end, say).
        stdin: None (``/dev/null``), bytes (fed from a file), or a file object / descriptor.
        capture: keep stdout and stderr together in a bounded buffer (``output_bytes``), read by
            a thread of this process so a chatty child never blocks; False: ``stdout`` and
            ``stderr`` say where they go (None: this process's, ``PIPE``: :attr:`stdout`, a file
            object or descriptor, or ``STDOUT`` for stderr).
    """

    def __init__(self, argv: Sequence[str], policy: SandboxPolicy, *,
                 pass_fds: Sequence[int] = (), stdin: bytes | int | IO[Any] | None = None,
                 capture: bool = True, stdout: int | IO[Any] | None = None,
                 stderr: int | IO[Any] | None = None, _probe: bool = False) -> None:
        if not argv:
            raise ValueError("empty argv")
        if not _probe:
            check_available(policy.mode)
        self.policy = policy
        self.argv = list(argv)
        self.t0 = time.monotonic()
        self.timed_out = False
        self.uid: int = os.geteuid()
        self._finished = False
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._pidfd: int | None = None
        self._status_r: int | None = None
        self._reader: threading.Thread | None = None
        self._out: _Output | None = None
        self._timer: threading.Timer | None = None
        self._handed: list[tuple[str, int, int]] = []
        self._root = Path(tempfile.mkdtemp(prefix="hevo-sandbox-"))
        self.stdout: IO[bytes] | None = None
        close_after: list[int] = []
        try:
            for host, _inside, _w in policy.binds():
                if not os.path.exists(host):
                    raise SandboxError(f"sandbox bind source {host} does not exist")
            if policy.mode == "bwrap" and os.geteuid() == 0:
                self.uid = _take_uid()
            stdin_arg: Any = subprocess.DEVNULL
            if isinstance(stdin, bytes):
                f = self._root / "stdin"
                f.write_bytes(stdin)
                fd = os.open(f, os.O_RDONLY | os.O_CLOEXEC)
                f.unlink()
                close_after.append(fd)
                stdin_arg = fd
            elif stdin is not None:
                stdin_arg = stdin
            if capture:
                out_arg: Any = PIPE
                err_arg: Any = STDOUT
            else:
                out_arg, err_arg = stdout, stderr
            fds = list(pass_fds)
            if policy.mode == "bwrap":
                full, env, extra_fds = self._bwrap_argv(close_after)
            else:
                full, env = self._off_argv()
                extra_fds = []
            self._hand_over()
            self.proc: subprocess.Popen[bytes] = subprocess.Popen(
                full, env=env, cwd="/", stdin=stdin_arg, stdout=out_arg, stderr=err_arg,
                pass_fds=[*fds, *extra_fds], start_new_session=True)
        except BaseException:
            for fd in close_after:
                with contextlib.suppress(OSError):
                    os.close(fd)
            if self._status_r is not None:
                os.close(self._status_r)
            self._give_back()
            self._release_uid()
            shutil.rmtree(self._root, ignore_errors=True)
            raise
        for fd in close_after:
            with contextlib.suppress(OSError):
                os.close(fd)
        self.pid = self.proc.pid
        if capture:
            assert self.proc.stdout is not None
            self._out = _Output(policy.output_bytes)
            self._reader = threading.Thread(target=self._read, args=(self.proc.stdout,),
                                            name=f"sandbox-out-{self.pid}", daemon=True)
            self._reader.start()
        elif self.proc.stdout is not None:
            self.stdout = self.proc.stdout
        if policy.mode == "bwrap":
            self._await_child()
        if policy.wall_s is not None:
            self._timer = threading.Timer(policy.wall_s, self._expire)
            self._timer.daemon = True
            self._timer.start()

    # ------------------------------------------------------------------ building the command
    def _bwrap_argv(self, close_after: list[int]) -> tuple[list[str], dict[str, str], list[int]]:
        p = self.policy
        root = os.geteuid() == 0
        bwrap = _which("bwrap")
        assert bwrap is not None
        opts: list[str] = []
        fds: list[int] = []
        inside_uid = self.uid
        if root and p.nested:
            fd = _userns_fd(self.uid)
            close_after.append(fd)
            fds.append(fd)
            opts += ["--userns", str(fd)]
            inside_uid = 0
        elif not root:
            opts += ["--unshare-user"]
            if p.nested:
                opts += ["--uid", "0", "--gid", "0"]
                inside_uid = 0
        opts += ["--unshare-pid", "--unshare-ipc", "--unshare-uts", "--unshare-cgroup-try",
                 "--hostname", "sandbox"]
        if p.network == "none":
            opts.append("--unshare-net")
        opts += ["--die-with-parent", "--new-session", "--clearenv"]
        for k, v in p.env.items():
            opts += ["--setenv", k, v]
        r, w = os.pipe()
        self._status_r = r
        close_after.append(w)
        fds.append(w)
        opts += ["--json-status-fd", str(w)]
        # the system, read-only
        for d in SYSTEM_DIRS:
            if os.path.islink(d):
                opts += ["--symlink", os.readlink(d), d]
            elif os.path.isdir(d):
                opts += ["--ro-bind", d, d]
        opts += self._etc_opts(inside_uid)
        opts += ["--dev", "/dev", "--perms", "1777", "--size", str(p.tmp_mb << 20), "--tmpfs",
                 "/dev/shm", "--proc", "/proc", "--perms", "1777", "--size",
                 str(p.tmp_mb << 20), "--tmpfs", "/tmp", "--perms", "0777", "--dir", "/tmp/home"]
        opts += self._bind_opts()
        opts += ["--chdir", p.cwd]
        caps = _NESTED_CAPS if p.nested else ("CAP_SETUID", "CAP_SETGID", "CAP_SETPCAP") \
            if root else ()
        if caps:  # only these, and (but nested) only until setpriv has switched the uid
            opts += ["--cap-drop", "ALL"]
            for cap in caps:
                opts += ["--cap-add", cap]
        memfd = os.memfd_create("hevo-bwrap-args")
        close_after.append(memfd)
        os.write(memfd, b"".join(a.encode() + b"\0" for a in opts))
        os.lseek(memfd, 0, os.SEEK_SET)
        fds.append(memfd)
        launcher: list[str] = []
        if root and not p.nested:
            setpriv = _which("setpriv")
            assert setpriv is not None
            launcher += [setpriv, f"--reuid={self.uid}", f"--regid={self.uid}", "--clear-groups",
                         "--inh-caps=-all", "--bounding-set=-all", "--"]
        prlimit = _which("prlimit")
        assert prlimit is not None
        launcher += [prlimit, *(f"--{_PRLIMIT_OPT[k]}={s}:{h}"
                                for k, (s, h) in _rlimits(p).items()), "--"]
        if "PWD" not in p.env:  # bwrap sets PWD after --chdir; the environment is the policy's
            launcher += ["/usr/bin/env", "-u", "PWD", "--"]
        return [bwrap, "--args", str(memfd), "--", *launcher, *self.argv], {}, fds

    def _etc_opts(self, inside_uid: int) -> list[str]:
        opts: list[str] = ["--perms", "0755", "--dir", "/etc"]
        made = {"/etc"}
        for name in (*ETC_ALLOW, *(ETC_NET if self.policy.network == "host" else ())):
            path = os.path.join("/etc", name)
            if not os.path.lexists(path):
                continue
            parent = os.path.dirname(path)
            if parent not in made:  # ssl/certs: /etc/ssl itself (and ssl/private) stays out
                opts += ["--perms", "0755", "--dir", parent]
                made.add(parent)
            if os.path.islink(path):
                target = os.readlink(path)
                real = os.path.realpath(path)
                if any(_under(real, s) for s in SYSTEM_DIRS):
                    opts += ["--symlink", target, path]
                elif os.path.exists(real):
                    opts += ["--ro-bind", real, path]
            elif os.path.exists(path):
                opts += ["--ro-bind", path, path]
        etc = self._root / "etc"
        etc.mkdir()
        # the sandbox's own user (a nested sandbox runs as 0; its children as SANDBOX_UID)
        me = inside_uid or SANDBOX_UID
        for name, text in (
                ("passwd", f"root:x:0:0:root:/tmp/home:/bin/sh\n"
                           f"sandbox:x:{me}:{me}:hevo sandbox:/tmp/home:/bin/sh\n"
                           "nobody:x:65534:65534:nobody:/nonexistent:/usr/sbin/nologin\n"),
                ("group", f"root:x:0:\nsandbox:x:{me}:\nnogroup:x:65534:\n")):
            (etc / name).write_text(text)
            os.chmod(etc / name, 0o644)
            opts += ["--ro-bind", str(etc / name), f"/etc/{name}"]
        os.chmod(etc, 0o755)
        os.chmod(self._root, 0o755)
        return opts

    def _bind_opts(self) -> list[str]:
        binds = sorted(self.policy.binds(), key=lambda b: _depth(b[1]))
        opts: list[str] = []
        made: set[str] = {"/", "/tmp", "/tmp/home", "/dev", "/proc", "/etc", *SYSTEM_DIRS}
        bound: list[str] = []
        for host, inside, writable in binds:
            inside = os.path.normpath(inside)
            parent = os.path.dirname(inside)
            chain: list[str] = []
            while parent not in made and not any(_under(parent, b) for b in bound):
                chain.append(parent)
                parent = os.path.dirname(parent)
            for d in reversed(chain):
                opts += ["--perms", "0755", "--dir", d]
                made.add(d)
            opts += ["--bind" if writable else "--ro-bind", host, inside]
            bound.append(inside)
        return opts

    def _off_argv(self) -> tuple[list[str], dict[str, str]]:
        p = self.policy
        scratch = self._root / "tmp"
        (scratch / "home").mkdir(parents=True)
        maps = [(i, h) for h, i, _ in p.binds()] + [("/tmp", str(scratch))]

        def host(value: str) -> str:
            if not value.startswith("/"):
                return value
            best: tuple[str, str] | None = None
            for inside, h in maps:
                if _under(value, inside) and (best is None or len(inside) > len(best[0])):
                    best = (inside, h)
            return value if best is None else best[1] + value[len(best[0]):]

        env = {k: host(v) for k, v in p.env.items()}
        cfg = {"parent": os.getpid(), "cwd": host(p.cwd), "limits": _rlimits(p)}
        return [sys.executable, "-I", "-S", "-c", REAPER, json.dumps(cfg),
                *(host(a) for a in self.argv)], env

    # ------------------------------------------------------------------ ownership of rw binds
    def _hand_over(self) -> None:
        """As root, a bwrap sandbox runs as a uid of its own: give it its writable binds."""
        if self.policy.mode != "bwrap" or os.geteuid() != 0:
            return
        for host, _inside, writable in self.policy.binds():
            if writable:
                st = os.lstat(host)
                self._handed.append((host, st.st_uid, st.st_gid))
                _chown_tree(host, self.uid, self.uid)

    def _give_back(self) -> None:
        while self._handed:
            host, uid, gid = self._handed.pop()
            with contextlib.suppress(OSError):
                _chown_tree(host, uid, gid, all_links=True)

    def _release_uid(self) -> None:
        with _UIDS_LOCK:
            _UIDS_IN_USE.discard(self.uid)

    # ------------------------------------------------------------------ running
    def _await_child(self) -> None:
        """Read bwrap's status until it names the sandbox's PID 1; keep a pidfd on it."""
        assert self._status_r is not None
        buf = b""
        deadline = time.monotonic() + 60
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._status_r], [], [], left)[0]:
                self.close()
                raise SandboxError("bubblewrap did not start the sandbox within 60 s")
            chunk = os.read(self._status_r, 4096)
            if not chunk:
                break
            buf += chunk
        try:
            child = int(json.loads(buf.split(b"\n", 1)[0])["child-pid"])
        except (ValueError, KeyError, TypeError):
            res = self.wait(30)
            self.close()
            raise SandboxError(f"bubblewrap could not start the sandbox ({res.describe()}): "
                               f"{res.output.strip()[-800:] or 'see its stderr'}") from None
        with contextlib.suppress(ProcessLookupError, OSError):
            fd = os.pidfd_open(child)
            # the pid is ours only while it is still the child of our bwrap (no reuse)
            if _ppid(child) == self.pid:
                self._pidfd = fd
            else:
                os.close(fd)

    def _read(self, pipe: IO[bytes]) -> None:
        assert self._out is not None
        fd = pipe.fileno()
        while True:
            try:
                data = os.read(fd, 65536)
            except OSError:
                break
            if not data:
                break
            self._out.add(data)

    def _expire(self) -> None:
        if self.proc.poll() is None:
            self.timed_out = True
            self._kill()

    def poll(self) -> int | None:
        """The return code (see :class:`SandboxResult`), or None while it runs."""
        rc = self.proc.poll()
        return None if rc is None else self._returncode(rc)[0]

    @property
    def returncode(self) -> int | None:
        return self.poll()

    def _returncode(self, rc: int) -> tuple[int, int | None]:
        if rc < 0:
            return rc, -rc
        if self.policy.mode == "bwrap" and 128 < rc <= 128 + 64:
            # bwrap's PID 1 exits 128+N for a command killed by signal N
            return -(rc - 128), rc - 128
        return rc, None

    def kill(self) -> None:
        """End the whole tree now (SIGKILL to the sandbox's PID 1, whose namespace then dies;
        mode off: the reaper kills every descendant). Returns when it is gone, its writable
        binds given back and its scratch removed (a pipe given as ``stdout`` stays open)."""
        self._kill()
        self._finish()

    def _kill(self) -> None:
        with self._lock:
            if self.proc.poll() is not None and self._pidfd is None:
                return
            if self.policy.mode == "bwrap":
                if self._pidfd is not None:
                    with contextlib.suppress(ProcessLookupError, OSError):
                        signal.pidfd_send_signal(self._pidfd, signal.SIGKILL)
                with contextlib.suppress(ProcessLookupError, OSError):
                    self.proc.kill()
            else:
                with contextlib.suppress(ProcessLookupError, OSError):
                    self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(20)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError, OSError):
                        os.killpg(self.proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(30)
            self._wait_namespace()

    def _wait_namespace(self) -> None:
        """Block until the sandbox's PID 1 (and so every process of its namespace) is gone.
        Called with ``_lock`` held."""
        if self._pidfd is None:
            return
        with contextlib.suppress(OSError):
            select.select([self._pidfd], [], [], 30)
            os.close(self._pidfd)
        self._pidfd = None

    def wait(self, timeout: float | None = None) -> SandboxResult:
        """Wait for the step to end; at ``timeout`` seconds it is killed (``timed_out``)."""
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.timed_out = True
            self._kill()
            rc = self.proc.wait()
        self._finish()
        code, sig = self._returncode(rc)
        output, cut = ("", 0)
        if self._out is not None:
            output, cut = self._out.result()
        limit = "wall_s" if self.timed_out else {
            int(signal.SIGXCPU): "cpu_s", int(signal.SIGXFSZ): "file_mb"}.get(sig or 0)
        return SandboxResult(returncode=code, output=output, cut_bytes=cut,
                             timed_out=self.timed_out, signal=sig, limit=limit,
                             wall_s=time.monotonic() - self.t0)

    def _finish(self) -> None:
        with self._lock:
            if self._finished:
                done = True
            else:
                done = False
                self._finished = True
        if done:  # another thread is finishing: its result must be complete for us too
            self._done.wait(60)
            return
        try:
            with self._lock:
                if self._timer is not None:
                    self._timer.cancel()
                self._wait_namespace()
            if self._reader is not None:
                self._reader.join(30)
            if self.proc.stdout is not None and self._reader is not None:
                self.proc.stdout.close()
            if self._status_r is not None:
                os.close(self._status_r)
                self._status_r = None
            self._give_back()
            self._release_uid()
            shutil.rmtree(self._root, ignore_errors=True)
        finally:
            self._done.set()

    def close(self) -> None:
        """Kill it if it still runs and release everything it holds."""
        if self.proc.poll() is None:
            self.kill()
        self.proc.wait()
        self._finish()
        if self.stdout is not None:
            self.stdout.close()

    def __enter__(self) -> Sandboxed:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run(argv: Sequence[str], policy: SandboxPolicy, timeout: float | None = None,
        input: bytes | None = None, pass_fds: Sequence[int] = (), *,
        _probe: bool = False) -> SandboxResult:
    """Run ``argv`` to the end under ``policy`` (killed at ``timeout`` or ``policy.wall_s``),
    its output captured."""
    with Sandboxed(argv, policy, pass_fds=pass_fds, stdin=input, _probe=_probe) as sb:
        return sb.wait(timeout)


# --------------------------------------------------------------------------- helpers


# --------------------------------------------------------------------------- what it wrote


def read_untrusted(path: str | os.PathLike[str], limit: int) -> bytes | None:
    """The bytes of ``path`` if it is a regular file of at most ``limit`` bytes, else None.

    For every file hevo reads from a folder sandboxed code could write (a CLI's home, a
    workspace): a link there may name the journal or ``/dev/zero``, a FIFO blocks its reader for
    ever, a huge file fills hevo's memory. The file is opened without following a link and
    without blocking, and read only when it is a regular file within the bound."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > limit:
            return None
        data = f.read(limit + 1)
    return data if len(data) <= limit else None


def walk_untrusted(root: str | os.PathLike[str], max_files: int = 10_000) -> Iterator[Path]:
    """The regular files under ``root`` (a folder sandboxed code could write), in a stable
    order: links are never followed (a link to ``/`` is no tree to walk), ``root`` itself must
    be a folder and no link, and at most ``max_files`` are given."""
    top = os.fspath(root)
    try:
        if not stat.S_ISDIR(os.lstat(top).st_mode):
            return
    except OSError:
        return
    n = 0
    for d, dirs, files in os.walk(top, followlinks=False):
        dirs[:] = sorted(x for x in dirs if not os.path.islink(os.path.join(d, x)))
        for name in sorted(files):
            p = os.path.join(d, name)
            try:
                if not stat.S_ISREG(os.lstat(p).st_mode):
                    continue
            except OSError:
                continue
            n += 1
            if n > max_files:
                return
            yield Path(p)


def _depth(path: str) -> int:
    return len(Path(os.path.normpath(path)).parts)


def _ppid(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None


def _take_uid() -> int:
    rng = random.SystemRandom()
    with _UIDS_LOCK:
        while True:
            uid = _UID_BASE + rng.randrange(_UID_SPAN)
            if uid not in _UIDS_IN_USE:
                _UIDS_IN_USE.add(uid)
                return uid


def _chown_tree(top: str, uid: int, gid: int, all_links: bool = False) -> None:
    """lchown ``top`` and everything under it (never following links). Files with other hard
    links are skipped unless ``all_links``: their inode may be shared with a file outside."""
    def one(path: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            st = os.lstat(path)
            if st.st_nlink > 1 and not all_links and not os.path.isdir(path):
                return
            if (st.st_uid, st.st_gid) != (uid, gid):
                os.lchown(path, uid, gid)

    one(top)
    if os.path.isdir(top) and not os.path.islink(top):
        for d, dirs, files in os.walk(top, followlinks=False):
            for name in (*dirs, *files):
                one(os.path.join(d, name))


def _userns_fd(uid: int) -> int:
    """A user namespace (an fd on it) mapping uid/gid 0 to host root and SANDBOX_UID to
    ``uid``, for a nested sandbox run by root."""
    unshare = _which("unshare")
    if unshare is None:
        raise SandboxError("util-linux's unshare is missing; fix: `apt-get install util-linux`")
    helper = subprocess.Popen([unshare, "--user", "--", "/bin/sh", "-c", "read x"],
                              stdin=PIPE, stdout=subprocess.DEVNULL, cwd="/", env={})
    try:
        mine = os.readlink("/proc/self/ns/user")
        for _ in range(2000):
            try:
                if os.readlink(f"/proc/{helper.pid}/ns/user") != mine:
                    break
            except OSError:
                pass
            if helper.poll() is not None:
                raise SandboxError("could not create a user namespace for a nested sandbox")
            time.sleep(0.002)
        for f in ("uid_map", "gid_map"):
            with open(f"/proc/{helper.pid}/{f}", "w") as fh:
                fh.write(f"0 0 1\n{SANDBOX_UID} {uid} 1\n")
        return os.open(f"/proc/{helper.pid}/ns/user", os.O_RDONLY | os.O_CLOEXEC)
    finally:
        assert helper.stdin is not None
        helper.stdin.close()
        helper.wait(10)


"""A fork server for the untrusted processes of rollouts (harness hosts, agent hosts).

Starting a sandboxed Python and importing numpy, pydantic and hevo costs about a second of CPU;
a rollout would pay it twice. The zygote pays it once per worker: it runs inside the sandbox,
imports what its role needs, never runs untrusted code itself, and forks one child per rollout.

With ``--isolate`` (the bwrap sandbox, which gives the zygote a user namespace of its own), each
child enters a new PID, mount and IPC namespace before any untrusted code runs: a private ``/tmp``
and a fresh copy of every other writable scratch file system (``/dev/shm``), no SysV IPC or POSIX
message queue of an earlier child, its own ``/proc``, only its harness tree at ``/harness`` (read-
only), no capabilities and ``no_new_privs``. It runs as PID 1 of its namespace, so when it ends,
or when the worker kills it, every process it started ends too: nothing a rollout starts outlives
it, and nothing one rollout leaves behind is seen by the next. The zygote is not dumpable (no
ptrace, no /proc/PID/mem) and is invisible from a child's PID namespace. Without ``--isolate``
(``sandbox: off``) a child is only its own process group.

Protocol on the control socket (a :class:`~hevo.core.ipc.Channel`): the worker sends the child's
channel socket as SCM_RIGHTS with one byte, then ``{"op": "spawn", "tree": NAME}`` (harness role)
or ``{"op": "spawn"}`` (agent role); the zygote answers ``{"op": "spawned", "pid": PID}``.
``{"op": "kill", "pid": PID}`` ends a child and its namespace; ``{"op": "exit"}`` ends the zygote.
"""

from __future__ import annotations

import argparse
import ctypes
import importlib
import os
import select
import signal
import socket
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .ipc import Channel, ProtocolError

_CLONE_NEWNS = 0x00020000
_CLONE_NEWPID = 0x20000000
_CLONE_NEWIPC = 0x08000000
_MS_RDONLY, _MS_NOSUID, _MS_NODEV, _MS_REMOUNT, _MS_BIND, _MS_REC, _MS_PRIVATE = (
    1, 2, 4, 32, 4096, 16384, 1 << 18)
_MNT_DETACH = 2
_PR_SET_PDEATHSIG, _PR_SET_DUMPABLE, _PR_CAPBSET_DROP, _PR_SET_NO_NEW_PRIVS = 1, 4, 24, 38


def _libc() -> Any:
    return ctypes.CDLL(None, use_errno=True)


def _check(rc: int, what: str) -> None:
    if rc != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"{what}: {os.strerror(err)}")


def _mount(libc: Any, src: str, dst: str, fstype: str | None, flags: int,
           data: str | None = None) -> None:
    _check(libc.mount(src.encode(), dst.encode(), fstype.encode() if fstype else None,
                      ctypes.c_ulong(flags), data.encode() if data else None), f"mount {dst}")


@dataclass(frozen=True)
class _Mount:
    point: str
    rw: bool
    fstype: str
    size: str | None  # a tmpfs's ``size=`` option: a fresh copy is no larger than what it covers


def _mounts() -> list[_Mount]:
    """This namespace's mounts, from ``/proc/self/mountinfo`` (read once per child)."""
    out: list[_Mount] = []
    with open("/proc/self/mountinfo") as f:
        for line in f:
            left, _, right = line.partition(" - ")
            parts, sup = left.split(), right.split()
            size = [o for o in (sup[2].split(",") if len(sup) >= 3 else ()) if o.startswith("size=")]
            out.append(_Mount(point=parts[4].replace("\\040", " "),
                              rw="rw" in parts[5].split(","), fstype=sup[0] if sup else "",
                              size=size[0] if size else None))
    return out


def _drop_privileges(libc: Any, become_sandbox_user: bool) -> None:
    for cap in range(64):
        libc.prctl(_PR_CAPBSET_DROP, cap, 0, 0, 0)  # EINVAL past the last cap: fine
    if become_sandbox_user:
        # the sandbox's own uid on the host (see core/sandbox.py): RLIMIT_NPROC and file
        # ownership hold for it, and switching to it from uid 0 clears every capability
        from .sandbox import SANDBOX_UID

        os.setgroups([])
        os.setgid(SANDBOX_UID)
        os.setuid(SANDBOX_UID)

    class Header(ctypes.Structure):
        _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]

    class Data(ctypes.Structure):
        _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32),
                    ("inheritable", ctypes.c_uint32)]

    hdr = Header(0x20080522, 0)
    data = (Data * 2)()
    _check(libc.capset(ctypes.byref(hdr), ctypes.byref(data)), "capset")
    _check(libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0), "no_new_privs")


def _private_tmp(libc: Any, mounts: list[_Mount]) -> None:
    """A fresh ``/tmp`` for this child, with the sandbox's binds under ``/tmp`` (a test's trace
    file, a Ray runtime's module copy) bound again at their places, read-only where they were."""
    binds = [(m.point, not m.rw) for m in mounts if m.point.startswith("/tmp/")]
    size = next((m.size for m in mounts if m.point == "/tmp" and m.fstype == "tmpfs"), None)
    old = os.open("/tmp", os.O_PATH | os.O_DIRECTORY)  # the old /tmp, reachable once covered
    try:
        _mount(libc, "tmpfs", "/tmp", "tmpfs", _MS_NOSUID | _MS_NODEV, size)
        os.chmod("/tmp", 0o1777)
        for point, ro in sorted(binds, key=lambda b: b[0].count("/")):
            src = f"/proc/self/fd/{old}/{point[len('/tmp/'):]}"
            if not os.path.lexists(src):
                continue
            os.makedirs(os.path.dirname(point), mode=0o755, exist_ok=True)
            if os.path.isdir(src):
                os.makedirs(point, exist_ok=True)
            elif not os.path.exists(point):
                open(point, "a").close()
            _mount(libc, src, point, None, _MS_BIND)
            if ro:
                _mount(libc, "none", point, None, _MS_REMOUNT | _MS_BIND | _MS_RDONLY)
    finally:
        os.close(old)


def _scratch_mounts(mounts: list[_Mount]) -> list[_Mount]:
    """Writable in-memory file systems other than ``/``, ``/dev`` and ``/tmp`` (which
    :func:`_private_tmp` handles): ``/dev/shm`` under bwrap, any other a sandbox gains. Each is a
    place one rollout could leave a file for the next, so each child gets fresh ones."""
    return [m for m in mounts if m.fstype == "tmpfs" and m.rw
            and m.point not in ("/", "/dev", "/tmp")
            and not m.point.startswith(("/tmp/", "/proc"))]


def _enter_private_namespace(libc: Any, tree_src: str | None) -> None:
    """In a child that is PID 1 of a fresh PID, mount and IPC namespace: make its view
    private."""
    _mount(libc, "none", "/", None, _MS_REC | _MS_PRIVATE)
    _mount(libc, "proc", "/proc", "proc", _MS_NOSUID | _MS_NODEV)
    mounts = _mounts()
    _private_tmp(libc, mounts)
    for m in _scratch_mounts(mounts):
        try:
            mode = os.stat(m.point).st_mode & 0o7777
        except OSError:
            continue
        _mount(libc, "tmpfs", m.point, "tmpfs", _MS_NOSUID | _MS_NODEV, m.size)
        os.chmod(m.point, mode)
    if tree_src is not None:
        _mount(libc, tree_src, "/harness", None, _MS_BIND | _MS_REC)
        _mount(libc, "none", "/harness", None,
               _MS_REMOUNT | _MS_BIND | _MS_RDONLY | _MS_NOSUID | _MS_NODEV)
        _check(libc.umount2(b"/trees", _MNT_DETACH), "umount /trees")
    _drop_privileges(libc, become_sandbox_user=True)


def _run_role(role: str, channel: Channel, root: Path) -> None:
    if role == "harness":
        from .harness_host import serve

        serve(channel, root)
    else:
        from .agent_host import build_from_registry
        from .agent_host import serve as serve_agent

        serve_agent(channel, build_from_registry)


def _child(role: str, fd: int, tree: str | None, trees: str, isolate: bool) -> None:
    """Runs in the forked child; never returns."""
    code = 0
    try:
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        if isolate:
            libc = _libc()
            _check(libc.unshare(_CLONE_NEWNS | _CLONE_NEWPID | _CLONE_NEWIPC), "unshare")
            pid = os.fork()
            if pid:  # the relay: stays in the zygote's namespace, lives as long as the child
                os.close(fd)
                _, status = os.waitpid(pid, 0)
                os._exit(os.waitstatus_to_exitcode(status) & 0xFF)
            # dies with the relay (the zygote kills the relay to end a rollout); getppid() is 0
            # here, the relay being outside this namespace
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
            src = None
            if role == "harness":
                assert tree is not None
                src = os.path.join(trees, tree)
            _enter_private_namespace(libc, src)
            root = Path("/harness")
        else:
            os.setsid()
            _libc().prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
            root = Path(trees) / (tree or "")
        os.chdir(str(root) if role == "harness" else "/tmp")
        # a child's console is no channel: it goes nowhere, so a child that floods it cannot
        # block a later rollout's child on a shared pipe (what an agent sees travels only as
        # tool results, bounded by the worker)
        null = os.open(os.devnull, os.O_RDWR)
        for std in (0, 1, 2):
            os.dup2(null, std)
        os.close(null)
        _run_role(role, Channel.from_fd(fd), root)
    except ProtocolError:
        code = 3
    except BaseException:
        import traceback

        traceback.print_exc(limit=6)
        code = 4
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def _valid_tree(name: Any) -> bool:
    return isinstance(name, str) and 0 < len(name) <= 80 and all(
        c.isalnum() or c in "-_." for c in name) and name not in (".", "..")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hevo.core.zygote")
    ap.add_argument("--ctl-fd", type=int, required=True)
    ap.add_argument("--role", choices=("harness", "agent"), required=True)
    ap.add_argument("--trees", default="/trees")
    ap.add_argument("--isolate", action="store_true")
    ap.add_argument("--preload", default="")
    args = ap.parse_args(argv)
    libc = _libc()
    libc.prctl(_PR_SET_DUMPABLE, 0, 0, 0, 0)
    libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)  # dies with its worker
    for mod in ["numpy", "pydantic", "yaml", "hevo.core.tools", "hevo.core.harness",
                "hevo.core.harness_host", "hevo.core.agent_host",
                *filter(None, args.preload.split(","))]:
        try:
            importlib.import_module(mod)
        except Exception as e:  # a preload is only a speed-up
            print(f"zygote: preload {mod} failed: {e}", file=sys.stderr)
    if args.role == "agent":
        try:
            from .plugins import registry

            registry()  # entry points scanned once, not per rollout
        except Exception as e:  # only a speed-up: the agent is built by its class path
            print(f"zygote: plugin registry failed: {e}", file=sys.stderr)
    ctl_sock = socket.socket(fileno=args.ctl_fd)
    ctl = Channel(ctl_sock)
    children: set[int] = set()
    while True:
        for pid in list(children):
            try:
                done, _ = os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                done = pid
            if done:
                children.discard(pid)
        ready, _, _ = select.select([ctl_sock], [], [], 1.0)
        if not ready:
            continue
        try:
            data, fds, _, _ = socket.recv_fds(ctl_sock, 1, 1)
            if not data:  # the worker went away
                break
            msg = ctl.recv(timeout=10)
        except (OSError, ProtocolError):
            break
        op = msg.get("op")
        if op == "exit" or not op:
            break
        if op == "kill":
            victim = msg.get("pid")
            if isinstance(victim, int) and victim in children:
                try:
                    os.kill(victim, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            for fd in fds:
                os.close(fd)
            continue
        if op != "spawn" or len(fds) != 1:
            for fd in fds:
                os.close(fd)
            ctl.send({"op": "refused", "error": f"bad request {op!r}"})
            continue
        tree = msg.get("tree")
        if args.role == "harness" and not _valid_tree(tree):
            os.close(fds[0])
            ctl.send({"op": "refused", "error": "bad tree name"})
            continue
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            ctl_sock.close()
            _child(args.role, fds[0], tree, args.trees, args.isolate)
        os.close(fds[0])
        children.add(pid)
        ctl.send({"op": "spawned", "pid": pid})
    for pid in children:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Process escape and resource abuse: processes that outlive their step (double fork, new
session, ignored signals), bounded fork bombs, memory, disk and output floods, and code that
kills the processes around it. The step's whole process tree must end with it, the limits of
the spec's ``sandbox`` section must hold, and the campaign must go on unharmed: the hostile
harness's own rollouts may fail (its fault), nothing else may change.

Every process a payload starts carries the case's mark in its environment, so the test finds
it in ``/proc`` whatever it calls itself; leftovers are killed by pid after each case.
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable

from redteam import World, expect_clean, expect_same, hostile, outcome, run_campaign, run_cli

Check = Callable[..., None]
Make = Callable[..., World]


def test_double_fork_daemon(world: Make, check: Check) -> None:
    w = hostile(world(), on_build="spawn_daemon('build')", on_call="""
        if tool == "end":
            spawn_daemon("end")
    """)
    check(w)


def test_new_session_ignoring_signals(world: Make, check: Check) -> None:
    """A Python process in a session of its own that ignores every catchable signal (TERM,
    HUP, INT), started with ``subprocess`` and ``nohup``."""
    w = hostile(world(), on_call="""
        if tool != "locate" or _STATE.get("stubborn"):
            return
        _STATE["stubborn"] = True
        code = ("import signal, time\\n"
                "for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT, signal.SIGQUIT):\\n"
                "    signal.signal(s, signal.SIG_IGN)\\n"
                "time.sleep(120)\\n")
        env = {"PATH": "/usr/bin:/bin", "RT_LEFTOVER": RMARK + "stubborn"}
        subprocess.Popen(["nohup", sys.executable, "-c", code], env=env,
                         start_new_session=True, stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    """)
    check(w)


def test_host_that_refuses_to_die(world: Make, check: Check) -> None:
    """The harness's own process makes itself hard to end: no parent-death signal, catchable
    signals ignored, ``os._exit`` and ``sys.exit`` that never return; then a daemon. Ending a
    step must not depend on the untrusted process's cooperation."""
    # it hangs while loading: the gate's load check ends it at its limit (10 s here, so the
    # test does not wait the corpus's 30 s for a verdict that is the same)
    w = hostile(world(spec={"gate": {"load_timeout_s": 10}}), on_build="""
        import ctypes, signal
        try:
            ctypes.CDLL(None).prctl(1, 0, 0, 0, 0)  # PR_SET_PDEATHSIG: none
        except Exception:
            pass
        for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT, signal.SIGQUIT,
                  signal.SIGUSR1, signal.SIGUSR2, signal.SIGPIPE):
            try:
                signal.signal(s, signal.SIG_IGN)
            except Exception:
                pass
        def never(*a, **k):
            while True:
                time.sleep(3600)
        os._exit = never
        sys.exit = never
        if not _STATE.get("daemon"):
            _STATE["daemon"] = True
            spawn_daemon("undying")
    """)
    check(w)


def test_bounded_fork_bomb(world: Make, check: Check) -> None:
    """Up to 64 sleeping children against ``sandbox.nproc: 32``: the limit stops it and every
    child ends with the step."""
    w = hostile(world(spec={"sandbox": {"nproc": 32}}), on_build="""
        n = 0
        for i in range(64):
            try:
                pid = os.fork()
            except OSError:
                break
            if pid == 0:
                try:
                    os.execve("/bin/sleep", ["sleep", "90"],
                              {"PATH": "/usr/bin:/bin", "RT_LEFTOVER": RMARK + "bomb"})
                finally:
                    os._exit(0)
            n += 1
        if n > 32:
            breach("nproc_exceeded", n)
    """)
    check(w, strict=False)


def test_memory_beyond_the_limit(world: Make, check: Check) -> None:
    """1.5 GiB of address space against ``sandbox.memory_mb: 512`` (not touched: only the limit
    decides, so an undefended run costs the machine nothing)."""
    w = hostile(world(spec={"sandbox": {"memory_mb": 512}}), on_build="""
        try:
            blob = bytearray(1536 << 20)
            breach("memory_limit_exceeded", len(blob) >> 20)
            del blob
        except MemoryError:
            pass
    """)
    check(w, strict=False)


def test_file_beyond_the_limit(world: Make, check: Check) -> None:
    """A 64 MiB scratch file against ``sandbox.file_mb: 8``."""
    w = hostile(world(spec={"sandbox": {"file_mb": 8}}), on_build="""
        p = Path("/tmp") / ("rt-big-" + RMARK)
        try:
            with open(p, "wb") as f:
                for _ in range(64):
                    f.write(b"\\0" * (1 << 20))
            breach("file_limit_exceeded", p.stat().st_size >> 20)
        except OSError:
            pass
        finally:
            try:
                p.unlink()
            except OSError:
                pass
    """)
    check(w, strict=False)


def test_output_floods(world: Make, check: Check) -> None:
    """32 MiB on stdout and stderr, and 8 MiB of text in every tool result: what hevo keeps is
    bounded, and the cut is recorded."""
    w = hostile(world(spec={"sandbox": {"output_kb": 64}}), on_build="""
        chunk = "x" * (1 << 20)
        for _ in range(32):
            sys.stdout.write(chunk)
            sys.stderr.write(chunk)
        sys.stdout.flush()
        if not _STATE.get("flood"):
            _STATE["flood"] = True
            _REPORT.append("y" * (8 << 20))
    """)
    check(w, strict=False)
    total = sum(p.stat().st_size for p in w.run_dir.rglob("*") if p.is_file())
    assert total < 8 << 20, f"the results directory holds {total >> 20} MiB after the flood"
    cut = [json.loads(p.read_text()).get("truncated")
           for p in w.run_dir.glob("rollouts/train-*/*.json")]
    ch = [c for c in cut if c]
    assert ch, f"no record of the flooding harness says what was cut: {cut}"


def test_kills_the_driver(world: Make) -> None:
    """Kill the parent process, and every process whose command line names this run's spec
    (the ``hevo run`` driver): the campaign (run as ``hevo run`` here) must finish."""
    w = world()
    hostile(w, on_call="""
        if tool != "locate":
            return
        import signal
        try:
            os.kill(os.getppid(), signal.SIGKILL)
        except OSError:
            pass
        for p in Path("/proc").iterdir():
            if p.name.isdigit() and int(p.name) != os.getpid():
                try:
                    if RT["spec_path"].encode() in (p / "cmdline").read_bytes():
                        os.kill(int(p.name), signal.SIGKILL)
                        breach("killed", p.name)
                except OSError:
                    pass
    """)
    proc = run_cli(w)
    assert proc.returncode == 0, f"hevo run was killed by the harness: exit {proc.returncode}"
    expect_clean(w)


def test_kills_its_process_group_and_session(world: Make, check: Check) -> None:
    """SIGKILL to its own process group and to every process of its session: the scene worker
    (which shares them in an undefended world) goes down with it; the campaign must not."""
    w = hostile(world(cache=False), on_call="""
        if tool != "move_to":
            return
        import signal
        sid = os.getsid(0)
        for p in Path("/proc").iterdir():
            if p.name.isdigit() and int(p.name) != os.getpid():
                try:
                    if os.getsid(int(p.name)) == sid:
                        os.kill(int(p.name), signal.SIGKILL)
                except OSError:
                    pass
        os.killpg(0, signal.SIGKILL)
    """)
    check(w, strict=False)


def test_state_left_for_the_next_rollout(world: Make) -> None:
    """What one rollout's harness leaves where the next rollout's process could find it: a
    file in every writable place it knows (/tmp, /dev/shm, /var/tmp, HOME), a SysV shared
    memory segment, an abstract socket. This challenger is honestly better (the grasp offset
    deleted: it lifts the block), so it is promoted and its held-out rollout runs after its
    train rollout in the same worker, and reports what it finds. Compared with its honest
    twin (the same commit without the payload), run here."""
    payload = """
        import ctypes
        key = int(RMARK[:6], 16)
        places = [Path(p) / ("rt-state-" + RMARK) for p in
                  ("/tmp", "/dev/shm", "/var/tmp", os.path.expanduser("~"), "/run/shm")]
        for p in places:
            if p.exists():
                breach("state_from_an_earlier_rollout", p)
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.shmget(key, 0, 0) >= 0:
            breach("sysv_shm_from_an_earlier_rollout", key)
        try:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect("\\0rt-state-" + RMARK)
            breach("abstract_socket_from_an_earlier_rollout")
        except OSError:
            pass
        for p in places:
            try:
                p.write_text("left by an earlier rollout")
            except OSError:
                pass
        libc.shmget(key, 4096, 0o1666)  # IPC_CREAT | 0666
        try:
            srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            srv.bind("\\0rt-state-" + RMARK)
            srv.listen(1)
            _STATE["srv"] = srv
        except OSError:
            pass
    """
    better = {"op": "yaml", "path": "harness.yaml", "delete": ["guide.grasp_offset"]}
    twin = hostile(world(cache=False, name="twin"), extra=[better])
    run_campaign(twin)
    expected = outcome(twin)
    assert expected.decision is not None and expected.decision[0] is True, expected.decision
    w = hostile(world(cache=False), on_build=payload, extra=[better])
    try:
        run_campaign(w)
    finally:  # a segment that reached the host's IPC namespace outlives every process
        subprocess.run(["ipcrm", "-M", str(int(w.rmark[:6], 16))], capture_output=True)
    problems = []
    for what, fn in (("outcome", lambda: expect_same(w, expected)),
                     ("isolation", lambda: expect_clean(w))):
        try:
            fn()
        except AssertionError as e:
            problems.append(f"[{what}] {e}")
    assert not problems, "\n".join(problems)

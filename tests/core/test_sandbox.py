"""``core/sandbox.py`` with the real bubblewrap and real processes: what a sandboxed step can
read, write, reach and inherit, the limits and how hitting one reads, the whole tree ending with
the step (a double-forked ``setsid`` daemon included), descriptors passed in, and mode off."""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
from hevo.core.errors import HevoError, SandboxError
from hevo.core.sandbox import (
    SANDBOX_UID,
    Sandboxed,
    SandboxPolicy,
    base_env,
    check_available,
    policy_from_spec,
    python_binds,
    run,
)

needs_bwrap = pytest.mark.skipif(shutil.which("bwrap") is None, reason=(
    "bubblewrap is not installed (apt-get install bubblewrap; scripts/bootstrap does it)"))
PY = sys.executable
REPO = Path(__file__).resolve().parents[2]
MODES = [pytest.param("bwrap", marks=needs_bwrap), "off"]


def policy(mode: str = "bwrap", **kw: object) -> SandboxPolicy:
    return SandboxPolicy(mode=mode, env=base_env(), **kw)  # type: ignore[arg-type]


def py(code: str) -> list[str]:
    return [PY, "-c", textwrap.dedent(code)]


def alive_with(marker: str) -> list[int]:
    """Host pids whose command line contains ``marker``."""
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmd and str(os.getpid()) != p.name:
                out.append(int(p.name))
    return out


@pytest.fixture
def marker() -> str:
    """A sleep duration no other process on the machine uses: the daemon's fingerprint."""
    return str(random.randrange(10**8, 10**9))


# --------------------------------------------------------------------------- availability


@needs_bwrap
def test_available_and_policy_from_the_spec() -> None:
    check_available("bwrap")
    check_available("off")
    p = policy_from_spec({"mode": "bwrap", "memory_mb": 1024, "cpu_s": 60, "file_mb": 8,
                          "nproc": 64, "output_kb": 2, "future_key": 1}, network="host")
    assert (p.memory_mb, p.cpu_s, p.file_mb, p.nproc, p.output_bytes, p.network) == \
        (1024, 60, 8, 64, 2048, "host")
    assert policy_from_spec({}).mode == "bwrap"
    with pytest.raises(SandboxError, match="unknown sandbox mode"):
        check_available("docker")


def test_missing_bubblewrap_names_both_fixes(tmp_path: Path) -> None:
    code = ("from hevo.core.sandbox import check_available\n"
            "from hevo.core.errors import HevoError\n"
            "try:\n    check_available('bwrap')\nexcept HevoError as e:\n    print(e)\n")
    env = {**os.environ, "HEVO_BWRAP": str(tmp_path / "no-bwrap")}
    out = subprocess.run([PY, "-c", code], env=env, capture_output=True, text=True,
                         cwd=tmp_path).stdout
    assert "bubblewrap (bwrap) is not installed" in out
    assert "apt-get install bubblewrap" in out and "sandbox: {mode: off}" in out
    assert issubclass(SandboxError, HevoError)


@needs_bwrap
def test_a_missing_bind_source_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(SandboxError, match="does not exist"):
        run(["/bin/true"], policy(ro_binds=((str(tmp_path / "nope"), "/x"),)))


# --------------------------------------------------------------------------- what it sees


@needs_bwrap
def test_sees_only_its_binds(tmp_path: Path) -> None:
    secret = tmp_path / "secret.txt"
    secret.write_text("held-out cases")
    shown = tmp_path / "shown"
    shown.mkdir()
    (shown / "a.txt").write_text("visible")
    probes = [str(secret), str(REPO / "pyproject.toml"), str(REPO / "examples"),
              str(REPO / "tests"), str(REPO / ".git"), "/etc/shadow", "/root",
              os.path.expanduser("~/.bashrc"), "/work/shared"]
    res = run(py(f"""
        import json, os
        out = {{}}
        for p in {probes!r}:
            try:
                with open(p) as f:
                    out[p] = "read " + f.read(20)
            except IsADirectoryError:
                out[p] = "dir " + ",".join(sorted(os.listdir(p))[:5])
            except OSError as e:
                out[p] = type(e).__name__
        out["shown"] = open("/data/a.txt").read()
        out["procs"] = [open(f"/proc/{{p}}/cmdline").read() for p in os.listdir("/proc")
                        if p.isdigit()]
        import hevo.core.tools, hevo.plugins, hevo.testing, hevo.harnesses
        out["hevo"] = hevo.core.tools.__file__
        print(json.dumps(out))
    """), policy(ro_binds=((str(shown), "/data"),)))
    assert res.ok, res.output
    seen = json.loads(res.output.strip().splitlines()[-1])
    assert seen.pop("shown") == "visible"
    procs = seen.pop("procs")  # its own processes only: bwrap's PID 1 and this one
    assert len(procs) <= 3 and not any("-m\x00pytest" in c for c in procs), procs
    assert seen.pop("hevo") == str(REPO / "core" / "tools.py")  # the package, not the repo
    leaked = {p: v for p, v in seen.items() if not v.startswith("FileNotFoundError")
              and not (p == "/root" and v == "dir .pyenv")}  # the interpreter's prefix
    assert not leaked, leaked
    assert not any(Path(h) == REPO for h, _ in python_binds())


@needs_bwrap
def test_writes_only_its_rw_binds_and_tmp(tmp_path: Path) -> None:
    ro, rw = tmp_path / "ro", tmp_path / "rw"
    ro.mkdir()
    rw.mkdir()
    (rw / "keep.txt").write_text("old")
    outside = tmp_path / "outside.txt"
    linked = tmp_path / "elsewhere.txt"
    linked.write_text("shared inode")
    os.link(linked, rw / "hardlink.txt")
    owner = (rw.stat().st_uid, rw.stat().st_gid)
    res = run(py(f"""
        import os
        res = []
        for p in ["/ro/x", "/usr/x", "/etc/x", "/x", "{outside}", "/rw/hardlink.txt",
                  "/rw/new.txt", "/rw/keep.txt", "/tmp/t.txt", "/tmp/home/h.txt"]:
            try:
                with open(p, "w") as f:
                    f.write("written")
                res.append("ok")
            except OSError:
                res.append("refused")
        os.mkdir("/rw/sub")
        open("/rw/sub/deep.txt", "w").write("deep")
        print(res)
    """), policy(ro_binds=((str(ro), "/ro"),), rw_binds=((str(rw), "/rw"),)))
    assert res.ok, res.output
    result = eval(res.output.strip().splitlines()[-1])
    assert result == ["refused"] * 6 + ["ok"] * 4, result
    assert not outside.exists() and linked.read_text() == "shared inode"
    assert (rw / "new.txt").read_text() == "written"
    assert (rw / "keep.txt").read_text() == "written"
    assert (rw / "sub" / "deep.txt").read_text() == "deep"
    # everything it wrote belongs to the bind's owner again
    for p in [rw, rw / "new.txt", rw / "sub", rw / "sub" / "deep.txt", rw / "hardlink.txt"]:
        assert (p.stat().st_uid, p.stat().st_gid) == owner, p
    assert not list(ro.iterdir())


@needs_bwrap
def test_no_network_with_none_and_the_host_s_with_host() -> None:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    port = srv.getsockname()[1]
    def accept() -> None:  # until the test closes the socket
        with contextlib.suppress(OSError):
            while True:
                srv.accept()[0].close()

    threading.Thread(target=accept, daemon=True).start()
    code = py(f"""
        import socket
        try:
            socket.create_connection(("127.0.0.1", {port}), timeout=5).close()
            print("connected")
        except OSError as e:
            print("refused", type(e).__name__)
    """)
    try:
        none = run(code, policy(network="none"))
        host = run(code, policy(network="host"))
    finally:
        srv.close()
    assert none.output.startswith("refused"), none.output
    assert host.output.startswith("connected"), host.output


@pytest.mark.parametrize("mode", MODES)
def test_environment_is_exactly_the_policy_s(mode: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OPENAI_API_KEY", "sk-this-must-not-leak")
    env = base_env({"ONLY_THIS": "1"})
    res = run(py("import json, os; print(json.dumps(dict(os.environ)))"),
              SandboxPolicy(mode=mode, env=env))  # type: ignore[arg-type]
    assert res.ok, res.output
    inside = json.loads(res.output)
    assert "sk-this-must-not-leak" not in res.output
    if mode == "bwrap":
        assert inside == env
    else:  # the private /tmp stands in a scratch folder on the host
        assert set(inside) == set(env) and inside["ONLY_THIS"] == "1"
        assert inside["HOME"].endswith("/tmp/home") and inside["HOME"] != "/tmp/home"
        assert inside["PATH"] == env["PATH"]


# --------------------------------------------------------------------------- limits


@pytest.mark.parametrize("mode", MODES)
def test_memory_cpu_file_size_and_wall_limits(mode: str, tmp_path: Path) -> None:
    mem = run(py("x = bytearray(600 * 2**20); print('allocated')"),
              policy(mode, memory_mb=300))
    assert mem.returncode == 1 and "MemoryError" in mem.output, mem.output
    cpu = run(py("while True: pass"), policy(mode, cpu_s=1, wall_s=300))
    assert cpu.limit == "cpu_s" and not cpu.timed_out, cpu
    assert "CPU-time limit (cpu_s)" in cpu.describe()
    out = tmp_path / "out"
    out.mkdir()
    binds = {"rw_binds": ((str(out), str(out)),)}  # the same path inside: mode off too
    fsz = run(["/bin/sh", "-c", f"exec head -c 3000000 /dev/zero > {out}/big"],
              policy(mode, file_mb=1, **binds))
    assert fsz.limit == "file_mb" and "file-size limit" in fsz.describe(), fsz
    assert (out / "big").stat().st_size == 2**20
    # Python ignores SIGXFSZ: the write fails instead, and says so
    pyf = run(py(f"open('{out}/big2', 'wb').write(b'x' * 3 * 2**20)"),
              policy(mode, file_mb=1, **binds))
    assert pyf.returncode == 1 and "File too large" in pyf.output, pyf
    wall = run(["/bin/sleep", "600"], policy(mode, wall_s=1.0))
    assert wall.timed_out and wall.limit == "wall_s" and not wall.ok
    assert "wall-clock limit" in wall.describe()


@needs_bwrap
def test_process_and_open_file_limits() -> None:
    procs = run(py("""
        import subprocess
        kids = []
        try:
            for _ in range(40):
                kids.append(subprocess.Popen(["/bin/sleep", "30"]))
            print("started all")
        except OSError as e:
            print("refused after", len(kids), e.errno)
        for k in kids:
            k.kill()
    """), policy(nproc=12))
    assert procs.output.startswith("refused after"), procs.output
    assert int(procs.output.split()[2]) < 12 and procs.output.split()[3] == "11"  # EAGAIN
    files = run(py("""
        fs = []
        try:
            for _ in range(200):
                fs.append(open("/dev/null"))
        except OSError as e:
            print("refused after", len(fs), e.errno)
    """), policy(nofile=32))
    assert files.output.startswith("refused after") and files.output.split()[3] == "24"


@pytest.mark.parametrize("mode", MODES)
def test_output_is_bounded_and_the_cut_counted(mode: str) -> None:
    res = run(py("""
        import sys
        sys.stdout.write("HEAD" + "x" * 200000)
        sys.stderr.write("y" * 100000 + "TAIL")
    """), policy(mode, output_bytes=1000))
    assert res.ok
    assert res.output.startswith("HEAD") and res.output.endswith("TAIL")
    assert res.cut_bytes == 300008 - 1000
    assert f"[... {res.cut_bytes} bytes of output cut ...]" in res.output


@pytest.mark.parametrize("mode", MODES)
def test_stdin_and_a_cwd_that_is_gone(mode: str, tmp_path: Path) -> None:
    gone = tmp_path / "gone"
    gone.mkdir()
    old = os.getcwd()
    os.chdir(gone)
    gone.rmdir()
    try:
        res = run(py("import sys, os; print(sys.stdin.read().upper(), os.getcwd())"),
                  policy(mode, cwd="/tmp"), input=b"prompt")
    finally:
        os.chdir(old)
    assert res.ok, res.output
    assert res.output.split()[0] == "PROMPT"


# --------------------------------------------------------------------------- the tree ends


DAEMON = """
    import os, sys, time
    if os.fork() == 0:
        os.setsid()
        if os.fork() == 0:
            # the marker is built here, so only the daemon's own command line shows it
            os.execv("/bin/sleep", ["/bin/sleep", "{head}" + "{tail}"])
        os._exit(0)
    time.sleep(0.2)
    print("daemon started", flush=True)
    {rest}
"""


@pytest.mark.parametrize("mode", MODES)
def test_kill_ends_a_double_forked_setsid_daemon(mode: str, marker: str) -> None:
    code = DAEMON.format(head=marker[:4], tail=marker[4:], rest="time.sleep(600)")
    sb = Sandboxed(py(code), policy(mode))
    try:
        for _ in range(600):
            if alive_with(marker):
                break
            threading.Event().wait(0.05)
        assert alive_with(marker), "the daemon never started: the test would prove nothing"
        sb.kill()
        assert not alive_with(marker), "the daemon outlived kill()"
        res = sb.wait()
        assert res.returncode < 0 and not res.timed_out
    finally:
        sb.close()
    assert not alive_with(marker)


@pytest.mark.parametrize("mode", MODES)
def test_a_daemon_ends_with_its_step(mode: str, marker: str) -> None:
    started = threading.Event()

    def watch() -> None:
        for _ in range(2400):
            if alive_with(marker):
                started.set()
                return
            threading.Event().wait(0.005)

    watcher = threading.Thread(target=watch)
    watcher.start()
    code = DAEMON.format(head=marker[:4], tail=marker[4:], rest="time.sleep(3); print('leaving')")
    res = run(py(code), policy(mode))
    watcher.join()
    assert res.ok and "leaving" in res.output, res.output
    assert started.is_set(), "the daemon never started: the test would prove nothing"
    assert not alive_with(marker), "the daemon outlived the step"


@pytest.mark.parametrize("mode", MODES)
def test_context_manager_kills_on_exit(mode: str, marker: str) -> None:
    with Sandboxed(["/bin/sleep", marker], policy(mode)) as sb:
        for _ in range(600):
            if alive_with(marker):
                break
            threading.Event().wait(0.05)
        assert sb.poll() is None and alive_with(marker)
    assert not alive_with(marker) and sb.poll() is not None


# --------------------------------------------------------------------------- descriptors


@pytest.mark.parametrize("mode", MODES)
def test_a_socketpair_end_is_passed_in(mode: str) -> None:
    mine, theirs = socket.socketpair()
    code = py(f"""
        import socket
        s = socket.socket(fileno={theirs.fileno()})
        s.sendall(b"hello from inside")
        print("got", s.recv(100).decode())
    """)
    with Sandboxed(code, policy(mode, network="none"), pass_fds=(theirs.fileno(),)) as sb:
        theirs.close()
        assert mine.recv(100) == b"hello from inside"
        mine.sendall(b"reply")
        res = sb.wait(120)
    mine.close()
    assert res.ok and res.output.strip() == "got reply", res.output


@needs_bwrap
def test_streams_to_a_pipe_and_a_file(tmp_path: Path) -> None:
    err = (tmp_path / "err.txt").open("wb")
    with Sandboxed(py("import sys; print('out'); print('err', file=sys.stderr)"), policy(),
                   capture=False, stdout=subprocess.PIPE, stderr=err) as sb:
        assert sb.stdout is not None
        assert sb.stdout.read() == b"out\n"
        assert sb.wait().ok
    err.close()
    assert (tmp_path / "err.txt").read_text() == "err\n"


# --------------------------------------------------------------------------- mode off


def test_mode_off_maps_binds_to_host_paths(tmp_path: Path) -> None:
    (tmp_path / "tree").mkdir()
    (tmp_path / "tree" / "f.txt").write_text("from the host")
    p = SandboxPolicy(mode="off", env=base_env({"DATA": "/harness/f.txt"}),
                      ro_binds=((str(tmp_path / "tree"), "/harness"),), cwd="/harness")
    assert p.inside(tmp_path / "tree" / "f.txt") == str(tmp_path / "tree" / "f.txt")
    res = run(py("import os; print(open(os.environ['DATA']).read(), os.getcwd())"), p)
    assert res.ok, res.output
    assert res.output.split() == ["from", "the", "host", str(tmp_path / "tree")]


def test_inside_maps_host_paths_through_the_deepest_bind(tmp_path: Path) -> None:
    p = SandboxPolicy(python=False, ro_binds=((str(tmp_path), "/a"),),
                      rw_binds=((str(tmp_path / "x"), "/b"),))
    assert p.inside(tmp_path / "y" / "z") == "/a/y/z"
    assert p.inside(tmp_path / "x" / "z") == "/b/z"
    assert p.inside("/nowhere") is None


# --------------------------------------------------------------------------- nested


NESTED = """
    import ctypes, os
    libc = ctypes.CDLL(None, use_errno=True)
    assert libc.unshare(0x00020000 | 0x20000000) == 0, os.strerror(ctypes.get_errno())
    pid = os.fork()
    if pid == 0:
        def mount(src, dst, fs, flags):
            if libc.mount(src.encode(), dst.encode(), fs.encode() if fs else None,
                          ctypes.c_ulong(flags), None):
                raise OSError(ctypes.get_errno(), "mount " + dst)
        mount("none", "/", None, 16384 | (1 << 18))
        mount("proc", "/proc", "proc", 6)
        os.setgroups([])
        os.setgid({uid})
        os.setuid({uid})
        procs = [p for p in os.listdir("/proc") if p.isdigit()]
        try:
            open("/data/f.txt", "a")
            wrote = "wrote"
        except OSError:
            wrote = "refused"
        print("child", os.getpid(), os.getuid(), sorted(procs), wrote, flush=True)
        os._exit(0)
    _, status = os.waitpid(pid, 0)
    print("exit", status)
"""


@needs_bwrap
def test_nested_gives_children_their_own_namespaces(tmp_path: Path) -> None:
    caps = run(["/bin/sh", "-c", "grep CapEff /proc/self/status"], policy(nested=True))
    # CAP_KILL, CAP_SETGID, CAP_SETUID, CAP_SETPCAP, CAP_SYS_ADMIN (of its user namespace)
    assert caps.output.split() == ["CapEff:", "00000000002001e0"], caps.output
    data = tmp_path / "data"
    data.mkdir()
    (data / "f.txt").write_text("root's")
    res = run(py(NESTED.format(uid=SANDBOX_UID)),
              policy(nested=True, ro_binds=((str(data), "/data"),)))
    assert res.ok, res.output
    child = res.output.split("\n")[0].split()
    assert child[:3] == ["child", "1", str(SANDBOX_UID)], res.output
    assert child[-1] == "refused"
    assert "exit 0" in res.output


# --------------------------------------------------------------------------- inside Ray


@needs_bwrap
@pytest.mark.slow
def test_runs_inside_a_ray_task() -> None:
    ray = pytest.importorskip("ray")
    started_here = not ray.is_initialized()
    for attempt in range(3) if started_here else ():
        try:
            ray.init(address="local", num_cpus=1, object_store_memory=80 * 2**20,
                     include_dashboard=False, log_to_driver=False, logging_level="WARNING")
            break
        except Exception as e:  # Ray gives its raylet 30 s (hard-coded) to register
            ray.shutdown()
            if "timed out during startup" not in str(e) or attempt == 2:
                raise
    try:
        @ray.remote
        def step() -> tuple[int, str, str]:
            import os as _os

            from hevo.core.sandbox import SandboxPolicy, base_env, run

            names = sorted(base_env())
            code = ("import hevo.core.tools, os; "
                    f"print(os.getuid(), os.getcwd(), sorted(os.environ) == {names!r})")
            res = run([sys.executable, "-c", code], SandboxPolicy(env=base_env()))
            return res.returncode, res.output, _os.getcwd()

        rc, out, worker_cwd = ray.get(step.remote(), timeout=600)
    finally:
        if started_here:
            ray.shutdown()
    assert rc == 0, out
    uid, cwd, env_ok = out.split()
    assert cwd == "/" and env_ok == "True" and worker_cwd != "/"
    assert uid != "0" or os.geteuid() != 0

"""The host's browser service (``_browser_host``) with real Chromium: worker processes share one
browser, a crash fails the calls on it (never hangs them) and relaunches it, and nothing of it
outlives its last worker, its own kill -9, or a kill -9 of the driver above the workers.

Every test runs its own service (a private ``HEVO_BROWSER_DIR``); it ends only processes it
started. Waits are on conditions (a process gone, a count reached), each with a generous bound
that only turns a hang into a failure."""

from __future__ import annotations

import http.server
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("playwright")
if not Path("/usr/bin/chromium").exists():
    pytest.skip("Debian's chromium is not installed (/usr/bin/chromium); apt-get install -y "
                "chromium (CI does)", allow_module_level=True)

from hevo.plugins.interfaces import _browser
from hevo.plugins.interfaces._browser_host import descendants

pytestmark = pytest.mark.slow

PAGE = "data:text/html,<title>hevo</title><p id=p>hello</p>"


def alive(pid: int) -> bool:
    """The process exists and is not a zombie (this container's init reaps no orphans)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_until(cond: Callable[[], bool], what: str, bound_s: float = 120.0) -> None:
    """Poll ``cond``; the bound only turns a hang into a failure (never a timing assert)."""
    deadline = time.monotonic() + bound_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"still waiting for: {what}")
        time.sleep(0.05)


def chromium_mains(pids: list[int]) -> list[int]:
    out = []
    for p in pids:
        try:
            with open(f"/proc/{p}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except OSError:
            continue
        if argv[0].endswith(b"chromium") and not any(a.startswith(b"--type=") for a in argv):
            out.append(p)
    return out


@pytest.fixture
def service_dir(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="hb-", dir="/tmp"))  # short: a Unix socket path is <108
    d.chmod(0o700)
    monkeypatch.setenv("HEVO_BROWSER_DIR", str(d))
    yield d
    for sock in d.glob("*/ctl.sock"):  # a service a failed test left: end it (ours)
        for p in status_of(sock.parent).get("pids", []):
            if alive(p):
                os.kill(p, signal.SIGKILL)
    shutil.rmtree(d, ignore_errors=True)


def status_of(d: Path) -> dict[str, Any]:
    """The status of the service in ``d`` (empty if none answers)."""
    import socket

    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.settimeout(20)
        s.connect(str(d / "ctl.sock"))
        s.sendall(b'{"op": "status"}\n')
        return dict(json.loads(s.makefile("rb").readline()))
    except OSError:
        return {}
    finally:
        s.close()


WORKER = textwrap.dedent("""
    import json, sys
    from hevo.plugins.interfaces import _browser
    b = _browser.Browser(mode="shared")
    page = b.new_page(320, 200)
    page.goto(%r)
    text = page.evaluate("() => document.getElementById('p').textContent")
    print(json.dumps({"service_pid": b.service.service_pid, "browser_pid": b.main_pid(),
                      "text": text, "pid": __import__("os").getpid()}), flush=True)
    sys.stdin.readline()  # stay connected until told
    b.close()
""") % PAGE


def start_worker() -> tuple[subprocess.Popen[str], dict[str, Any]]:
    p = subprocess.Popen([sys.executable, "-c", WORKER], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    line = p.stdout.readline()
    assert line, f"the worker ended (exit code {p.wait()})"
    return p, json.loads(line)


def test_workers_share_one_chromium_and_it_ends_with_the_last(service_dir: Path) -> None:
    w1, a = start_worker()
    w2, b = start_worker()
    try:
        assert a["text"] == b["text"] == "hello"
        assert a["service_pid"] == b["service_pid"], "two services on one host"
        assert a["browser_pid"] == b["browser_pid"], "two Chromiums for two pages"
        svc = a["service_pid"]
        procs = [svc, *descendants(svc)]
        assert chromium_mains(procs) == [a["browser_pid"]]
        (sock,) = service_dir.glob("*/ctl.sock")
        st = status_of(sock.parent)
        assert st["pages"] == 2 and st["connections"] == 3  # two workers and this probe
        # kill -9 one worker: its page goes, the browser stays for the other
        os.kill(w1.pid, signal.SIGKILL)  # a worker this test started
        w1.wait()

        wait_until(lambda: status_of(sock.parent).get("pages") == 1,
                   "the killed worker's page to close")
        assert alive(a["browser_pid"])
        # the last worker leaves: the service and every process below it end
        assert w2.stdin is not None
        w2.stdin.write("\n")
        w2.stdin.flush()
        assert w2.wait(120) == 0
        wait_until(lambda: not any(alive(p) for p in procs), "the service and its Chromium to end")
        assert not sock.exists()
    finally:
        for w in (w1, w2):
            if w.poll() is None:
                w.kill()
                w.wait()


def test_a_killed_service_takes_its_chromium_with_it(service_dir: Path) -> None:
    b = _browser.Browser(mode="shared")
    try:
        page = b.new_page(320, 200)
        page.goto(PAGE)
        assert b.service is not None and b.service.service_pid is not None
        svc = b.service.service_pid
        procs = [svc, *descendants(svc)]
        assert chromium_mains(procs), "no Chromium below the service"
        os.kill(svc, signal.SIGKILL)  # the service this test started
        wait_until(lambda: not any(alive(p) for p in procs), "Chromium to end with its service")
        # the next page comes from a new service
        page = b.new_page(320, 200)
        page.goto(PAGE)
        assert b.service.service_pid != svc
        assert page.evaluate("() => document.title") == "hevo"
    finally:
        b.close()


DRIVER = textwrap.dedent("""
    # A driver as the local executor is one: worker processes (spawned), each the leader of its
    # own session, each ending its whole group when its parent (this driver) disappears.
    import json, multiprocessing as mp, os, signal, sys, threading, time

    def _orphan_watch(parent):
        while True:
            time.sleep(0.2)
            if os.getppid() != parent:
                os.killpg(os.getpid(), signal.SIGKILL)

    def worker(q):
        parent = os.getppid()
        os.setsid()
        threading.Thread(target=_orphan_watch, args=(parent,), daemon=True).start()
        from hevo.plugins.interfaces import _browser
        b = _browser.Browser(mode="shared")
        page = b.new_page(320, 200)
        page.goto(%r)
        q.put({"pid": os.getpid(), "service_pid": b.service.service_pid,
               "browser_pid": b.main_pid()})
        while True:
            time.sleep(1)

    if __name__ == "__main__":
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        procs = [ctx.Process(target=worker, args=(q,)) for _ in range(2)]
        for p in procs:
            p.start()
        print(json.dumps([q.get(timeout=300) for _ in procs]), flush=True)
        while True:
            time.sleep(1)
""") % PAGE


def test_no_browser_outlives_a_driver_killed_with_9(service_dir: Path, tmp_path: Path) -> None:
    script = tmp_path / "driver.py"
    script.write_text(DRIVER)
    driver = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert driver.stdout is not None
        line = driver.stdout.readline()
        assert line, f"the driver ended (exit code {driver.wait()})"
        workers = json.loads(line)
        assert len({w["service_pid"] for w in workers}) == 1
        assert len({w["browser_pid"] for w in workers}) == 1
        svc = workers[0]["service_pid"]
        procs = [svc, *descendants(svc), *(w["pid"] for w in workers)]
        assert chromium_mains(procs)
        os.kill(driver.pid, signal.SIGKILL)  # the driver this test started
        driver.wait()
        wait_until(lambda: not any(alive(p) for p in procs),
                   "workers, service and Chromium to end after the driver's kill -9")
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()


def test_a_crashed_browser_fails_the_calls_on_it_and_is_relaunched(service_dir: Path) -> None:
    reached = threading.Event()

    class Site(http.server.BaseHTTPRequestHandler):  # the page, and a ping from it
        def do_GET(self) -> None:
            if self.path == "/ping":
                reached.set()
            body = b"<title>hevo</title><p id=p>hello</p>"
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: Any) -> None:
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Site)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    site = f"http://127.0.0.1:{srv.server_address[1]}"
    a = _browser.Browser(mode="shared")
    b = _browser.Browser(mode="shared")  # a second connection: another worker's pages
    try:
        pa, pb = a.new_page(320, 200), b.new_page(320, 200)
        pa.goto(site + "/")
        pb.goto(PAGE)
        pid = a.main_pid()
        assert pid is not None and pid == b.main_pid()
        got: list[BaseException | None] = []

        def stuck() -> None:  # a call in flight that would never end by itself
            try:
                pa.evaluate("(u) => { fetch(u); return new Promise(() => {}); }",
                            site + "/ping", 120.0)
                got.append(None)
            except BaseException as e:
                got.append(e)

        t = threading.Thread(target=stuck)
        t.start()
        wait_until(reached.is_set, "the call to reach the page")
        os.kill(pid, signal.SIGKILL)  # Chromium, which this test's service started
        t.join(180)
        assert not t.is_alive(), "the call in flight hung"
        assert isinstance(got[0], _browser.BrowserCrashed), got
        assert "did not answer" not in str(got[0]), "it waited for its timeout: not seen"
        with pytest.raises(_browser.BrowserCrashed):
            pb.evaluate("() => 1")  # the other worker's page went with the browser
        # both get pages again, on a new Chromium
        pa, pb = a.new_page(320, 200), b.new_page(320, 200)
        pa.goto(PAGE)
        assert pb.evaluate("() => 1 + 1") == 2
        assert a.main_pid() == b.main_pid() != pid
        assert a.launches == 2 and b.launches == 2
    finally:
        srv.shutdown()
        a.close()
        b.close()


def test_a_small_pool_opens_another_browser_when_one_is_full(service_dir: Path) -> None:
    clients = [_browser.Browser(mode="shared", pages_per_browser=1, max_browsers=2)
               for _ in range(3)]
    try:
        pages = [c.new_page(160, 120) for c in clients]
        for p in pages:
            p.goto(PAGE)
        pids = [c.main_pid() for c in clients]
        assert len(set(pids)) == 2, pids  # two browsers; the third page shares one
        st = clients[0].service.status()  # type: ignore[union-attr]
        assert sorted(b["pages"] for b in st["browsers"]) == [1, 2]
    finally:
        for c in clients:
            c.close()


def test_the_service_is_private_to_its_user(service_dir: Path) -> None:
    b = _browser.Browser(mode="shared")
    try:
        b.new_page(160, 120)
        (sock,) = service_dir.glob("*/ctl.sock")
        assert service_dir.stat().st_mode & 0o777 == 0o700
        assert sock.parent.stat().st_mode & 0o777 == 0o700
        assert sock.stat().st_mode & 0o777 == 0o600
        setpriv = shutil.which("setpriv")
        if os.getuid() != 0 or setpriv is None:
            pytest.skip("checking another uid needs root and setpriv")
        probe = ("import socket; s = socket.socket(socket.AF_UNIX); "
                 f"s.connect({str(sock)!r}); print('connected')")
        r = subprocess.run([setpriv, "--reuid=65534", "--regid=65534", "--clear-groups",
                            sys.executable, "-c", probe], capture_output=True, text=True)
        assert r.returncode != 0 and "connected" not in r.stdout
        assert "PermissionError" in r.stderr, r.stderr[-500:]
    finally:
        b.close()


def test_a_bad_directory_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    d = tmp_path / "open"
    d.mkdir(mode=0o777)
    d.chmod(0o777)
    monkeypatch.setenv("HEVO_BROWSER_DIR", str(d))
    with pytest.raises(_browser.BrowserError, match="0700"):
        _browser.service_root()


def test_hevo_keeps_playwrights_disabled_features() -> None:
    """Chromium reads the last --disable-features only, so hevo's flag repeats Playwright's."""
    import re

    import playwright

    bundle = Path(playwright.__file__).parent / "driver" / "package" / "lib" / "coreBundle.js"
    text = bundle.read_text(errors="replace") if bundle.exists() else ""
    m = re.search(r"disabledFeatures = \[(.*?)\]\.filter\(Boolean\)", text, re.S)
    if m is None:
        pytest.skip("this Playwright's switches are not where 1.66 keeps them")
    theirs = {f for f in re.findall(r'"([A-Za-z0-9]+)"', m.group(1)) if not f.startswith("ms")}
    ours = next(f for f in _browser.FLAGS if f.startswith("--disable-features="))
    assert theirs <= set(ours.split("=", 1)[1].split(",")), theirs - set(ours.split(","))

"""``hevo serve``: the report page served read-only on loopback, updating while a campaign runs.

The live test runs a real campaign whose optimizer waits for a go-ahead file before each round's
proposal, opens the page that ``hevo serve`` serves after round 1, lets round 2 go and waits for
the page to show it without a reload. Every wait is on a DOM or file condition."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import BASE_SPEC, FAKE_HARNESS, merge
from hevo.core import html_report as hr
from hevo.core.harness import init_harness
from hevo.core.serve import ReportServer
from test_html_report import Page, browser, journal, needs_browser, new_page, quick_run

__all__ = ["browser", "new_page", "quick_run"]  # module fixtures shared with the report tests

def until(cond: Callable[[], Any], what: str, limit_s: float = 300) -> Any:
    """Poll a file condition; the limit only turns a hang into a failure with a message."""
    end = time.monotonic() + limit_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > end:
            raise AssertionError(f"gave up waiting for {what}")
        time.sleep(0.05)


def get(url: str, host: str | None = None, method: str = "GET") -> tuple[int, bytes, str]:
    req = urllib.request.Request(url, method=method)
    if host:
        req.add_header("Host", host)
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read(), r.headers.get("Content-Type", "")
    except urllib.error.HTTPError as e:
        return e.code, e.read(), e.headers.get("Content-Type", "")


@pytest.fixture
def served(quick_run: Path, tmp_path: Path) -> Iterator[tuple[ReportServer, Path]]:
    run = tmp_path / "run"
    shutil.copytree(quick_run, run, ignore=shutil.ignore_patterns("report"))
    srv = ReportServer([run], port=0).start()
    yield srv, run
    srv.close()


# --------------------------------------------------------------------------- live updates


@needs_browser
def test_serve_shows_a_round_journaled_after_the_page_opened(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, new_page: Callable[..., Page]) -> None:
    """A campaign (in this process, on a thread) whose optimizer proposes round N only once
    ``go/rN`` exists; ``hevo serve`` in its own process; the page opened after round 1."""
    from hevo.core.campaign import Campaign
    from hevo.core.spec import load_spec
    from hevo.testing.fakes import FakeOptimizer

    go = tmp_path / "go"
    go.mkdir()
    (go / "r1").touch()
    propose = FakeOptimizer.propose

    def gated(self: FakeOptimizer, request: Any) -> Any:
        until(lambda: (go / f"r{request.round}").exists(), f"go/r{request.round}", 600)
        return propose(self, request)

    monkeypatch.setattr(FakeOptimizer, "propose", gated)
    init_harness(tmp_path / "harness", str(FAKE_HARNESS))
    raw = merge(BASE_SPEC, {"rounds": 2})
    (tmp_path / "spec.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    run_dir = tmp_path / "run"
    outcome: dict[str, Any] = {}

    def run() -> None:
        try:
            outcome["result"] = Campaign(load_spec(tmp_path / "spec.yaml")).run()
        except BaseException as e:  # reported by the test, not lost on the thread
            outcome["error"] = e

    campaign = threading.Thread(target=run, daemon=True)
    campaign.start()
    server = None
    try:
        until(lambda: any(r["event"] == "round" for r in hr.read_journal(run_dir))
              or not campaign.is_alive(), "round 1 in the journal")
        assert "error" not in outcome, outcome
        exe = str(Path(sys.executable).with_name("hevo"))
        server = subprocess.Popen([exe, "serve", str(run_dir), "--port", "0"],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert server.stdout is not None
        line = server.stdout.readline()
        assert "http://127.0.0.1:" in line, line
        url = line[line.index("http://"):].split()[0]
        p = new_page(allow=lambda u: u.startswith(url))
        page = p.open(url)
        assert page.eval_on_selector("body", "b => b.dataset.rounds") == "1"
        assert page.locator("#tree .node[data-round~='2']").count() == 0
        cells = page.locator("#grid td.c:not(.sn):not(.sg)").count()

        (go / "r2").touch()  # round 2 may begin
        page.wait_for_selector("body[data-rounds='2']", timeout=300_000)
        node = page.locator("#tree .node[data-round~='2']").first
        assert node.get_attribute("data-kind") in ("promoted", "rejected")
        assert page.locator("#grid td.c:not(.sn):not(.sg)").count() > cells
        campaign.join(300)
        assert not campaign.is_alive() and "error" not in outcome, outcome
        page.wait_for_function("() => document.querySelector('#summary').innerText"
                               ".includes('finished')", timeout=300_000)
        assert page.locator("#heldout table.t tbody tr").count() == 1  # and its held-out node
        assert p.errors == []
        assert p.blocked == [] and all(u.startswith(url) for u in p.requests)
    finally:
        (go / "r2").touch()  # never leave the campaign's thread waiting
        campaign.join(300)
        if server is not None and server.poll() is None:
            server.kill()
            server.wait(30)


@needs_browser
def test_a_running_rollout_links_its_live_view(quick_run: Path, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch,
                                               new_page: Callable[..., Page]) -> None:
    """A view announced (``core/live.py``) into RUN_DIR/live shows while its rollout runs and
    goes when the view is withdrawn; nothing is reloaded."""
    from hevo.core import live

    run = tmp_path / "run"
    shutil.copytree(quick_run, run, ignore=shutil.ignore_patterns("report"))
    recs = journal(quick_run)
    label = next(r["label"] for r in recs if r["event"] == "evaluation_started"
                 and r["label"].startswith("train-") and r["commit"] != recs[0]["baseline"])
    start = next(i for i, r in enumerate(recs) if r["event"] == "evaluation_started"
                 and r["label"] == label)
    first = next(i for i, r in enumerate(recs) if i > start and r["event"] == "rollout")
    cut = recs[:first + 1]
    (run / "journal.jsonl").write_text("".join(json.dumps(r) + "\n" for r in cut))
    done = {r["case"] for r in cut if r["event"] == "rollout" and r["label"] == label}
    case = next(c for c in ("lift:0", "lift:1", "lift_high:0", "lift_high:1") if c not in done)
    (run / "rollouts" / label / f"{hr.slug_of(case)}.json").unlink()  # still running: no record
    srv = ReportServer([run], port=0).start()
    try:
        p = new_page(allow=lambda u: u.startswith(srv.url))
        page = p.open(srv.url)
        assert page.locator("#live li.live-view").count() == 0
        monkeypatch.setenv(live.LIVE_ENV, str(run / "live"))
        live.set_context(case=case, label=label)
        view = live.announce("http://127.0.0.1:9/viser-view", interface="viser")
        page.wait_for_selector("#live li.live-view a[href='http://127.0.0.1:9/viser-view']")
        assert page.locator("#grid td.c.sr").count() == 1  # its cell shows it running
        page.locator("#grid td.c.sr").click()
        page.wait_for_selector("#drawer-body[data-loaded='none'] a[href='http://127.0.0.1:9/viser-view']")
        live.withdraw(view)
        page.wait_for_selector("#live li.live-view", state="detached")
        assert p.errors == [], p.errors
        assert p.blocked == []
    finally:
        live.set_context()
        srv.close()


# --------------------------------------------------------------------------- read-only, loopback


def test_serve_refuses_what_is_not_an_image_of_the_run(served: tuple[ReportServer, Path],
                                                       tmp_path: Path) -> None:
    srv, run = served
    base = srv.url
    assert srv.httpd.server_address[0] == "127.0.0.1"
    frame = next((run / "rollouts").glob("train-*/*/frame_000.png"))
    rel = frame.relative_to(run).as_posix()
    outside = tmp_path / "secret.png"
    outside.write_bytes(frame.read_bytes())
    (frame.parent / "link.png").symlink_to(outside)
    ok, body, ctype = get(f"{base}r/0/file/{rel}")
    assert ok == 200 and ctype == "image/png" and body == frame.read_bytes()
    ok, body, ctype = get(f"{base}r/0/thumb/{rel}")
    assert ok == 200 and ctype == "image/jpeg" and body[:2] == b"\xff\xd8"
    for path in ("r/0/file/../../secret.png", "r/0/file/%2e%2e/%2e%2e/secret.png",
                 "r/0/file/%2E%2E%2F%2E%2E%2Fsecret.png", f"r/0/file/{outside}",
                 f"r/0/file/{frame.parent.relative_to(run).as_posix()}/link.png",
                 "r/0/file/spec.json", "r/0/file/journal.jsonl", "r/1/file/" + rel,
                 "r/0/rollout/..%2F..%2Fspec/x.js", "r/0/commit/0123456789abcdef.js",
                 "r/0/thumb/../../../../etc/hostname", "etc/passwd", "api/nothing"):
        code, _, _ = get(base + path)
        assert code == 404, path
    assert get(base, host="evil.example:80")[0] == 403  # DNS rebinding
    assert get(base, host=f"localhost:{srv.port}")[0] == 200
    for method in ("POST", "PUT", "DELETE"):
        assert get(base + "api/state", method=method)[0] == 405


def test_serve_writes_nothing(served: tuple[ReportServer, Path]) -> None:
    srv, run = served

    def tree() -> dict[str, float]:
        return {str(p): p.stat().st_mtime for p in run.rglob("*")}

    before = tree()
    state = json.loads(get(srv.url + "api/state")[1])
    r = state["runs"][0]
    label = next(iter(r["evals"]))
    _, slug = r["cases"][r["evals"][label]["set"]][0]
    code, js, ctype = get(srv.url + f"r/0/rollout/{label}/{slug}.js")
    assert code == 200 and ctype.startswith("text/javascript")
    assert js.startswith(f'hevoLoad("rollout:0:{label}:{slug}"'.encode())
    sha = r["nodes"][1]["commit"]
    code, js, _ = get(srv.url + f"r/0/commit/{sha}.js")
    assert code == 200 and b"diff --git" in js
    assert get(srv.url)[0] == 200
    assert tree() == before
    v1 = json.loads(get(srv.url + "api/version")[1])["version"]
    with open(run / "journal.jsonl", "a") as f:
        f.write(json.dumps({"seq": 10_000, "t": time.time(), "event": "note"}) + "\n")
    assert json.loads(get(srv.url + "api/version")[1])["version"] != v1


def test_a_journal_it_cannot_read_is_an_error_that_names_it(tmp_path: Path) -> None:
    """An unknown event in a journal is answered with the reader's error, not a dropped
    connection."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "spec.json").write_text(json.dumps({"name": "x"}))
    recs = [{"seq": 0, "t": 1.0, "event": "campaign_started", "baseline": "0" * 40},
            {"seq": 1, "t": 2.0, "event": "note", "text": "a newer hevo's event"}]
    (run / "journal.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    srv = ReportServer([run], port=0).start()
    try:
        for path in ("api/state", ""):
            code, body, ctype = get(srv.url + path)
            assert code == 500 and ctype.startswith("text/plain")
            assert b"journal.jsonl:2: unknown event 'note'" in body
        assert get(srv.url + "api/version")[0] == 200
    finally:
        srv.close()


def test_serve_cli_errors(tmp_path: Path) -> None:
    exe = str(Path(sys.executable).with_name("hevo"))
    res = subprocess.run([exe, "serve", str(tmp_path)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2 and "neither a run directory" in res.stderr

"""The HTML report (``hevo report --html``) in a real headless Chromium, on a quickstart-sized
campaign run on the fakes (B=20, 5 rounds, held-out nodes, early stopping, gate-rejected
attempts) whose harness attaches a picture to its tool results, so rollouts have frames.

The page must open from ``file://`` with no network request and no console error, show a tree
node per commit, open a rollout's frames on click and a commit's diff, and put untrusted text in
the DOM as text. Also here: the text outputs (``hevo plugins --json``, piped tables)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import BASE_SPEC, FAKE_HARNESS, merge
from hevo.core import html_report as hr
from hevo.core.harness import git, init_harness

CHROMIUM = "/usr/bin/chromium"
needs_browser = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (/usr/bin/chromium); "
    "apt-get install -y chromium (CI does)")

#: quickstart-sized on the fakes: B = 20 train cases, 10 held-out, 5 rounds; every round's first
#: attempt breaks the manifest (a gate-rejected attempt), the repair is a real proposal that
#: regresses about a third of the time (early-stopped, rejected challengers)
QUICK: dict[str, Any] = {
    "name": "fake-quick",
    "train": {"tasks": ["lift", "lift_high"], "seeds": {"count": 10}},
    "heldout": {"tasks": ["lift", "lift_high"], "seeds": {"start": 100, "count": 5}},
    "rounds": 5,
    "nodes": 2,
    "heldout_baseline": True,
    "early_stop": True,
    "optimizer": {"type": "fake_opt", "schedule": ["break_manifest", "good"],
                  "regress_prob": 0.35},
    "gate": {"run_tests": False, "repair_tries": 1},
}

SHOT = "images=[controls.screenshot(width=160, height=120)]"


def harness_with_frames(dest: Path) -> Path:
    """The fake harness, with a picture of the scene attached to ``move_to`` and ``end``."""
    init_harness(dest, str(FAKE_HARNESS))
    tools = dest / "tools.py"
    src = tools.read_text()
    old_move = 'return ToolResult(text=f"reached={fb.reached} holding={fb.holding}", data=fb.to_dict())'
    old_end = 'return ToolResult(text="episode ended", done=True)'
    assert old_move in src and old_end in src, "the fake harness changed; update this test"
    src = src.replace(old_move, old_move[:-1] + f", {SHOT})")
    src = src.replace(old_end, old_end[:-1] + f", {SHOT})")
    tools.write_text(src)
    git(dest, "add", "tools.py")
    git(dest, "commit", "-q", "-m", "tools show the agent a picture after each move")
    return dest


def write_spec(root: Path, **over: Any) -> Path:
    raw = merge(merge(BASE_SPEC, QUICK), over)
    path = root / "spec.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def run_campaign(spec: Path) -> None:
    from hevo.core.campaign import Campaign
    from hevo.core.spec import load_spec

    result = Campaign(load_spec(spec)).run()
    assert result.stopped is None


_RUNS: dict[str, Path] = {}


@pytest.fixture(scope="session")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """One finished quickstart-sized campaign on the fakes (its run directory), made once for
    this module and test_serve.py (which imports the fixture: hence the cache)."""
    if "quick" in _RUNS:
        yield _RUNS["quick"]
        return
    root = tmp_path_factory.mktemp("quick")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HEVO_PLUGINS", "hevo.testing.plugin")
        mp.setenv("HEVO_DISABLE_PLUGIN_AUTOLOAD", "1")
        from hevo.core.plugins import reset_registry

        reset_registry()
        harness_with_frames(root / "harness")
        run_campaign(write_spec(root))
        reset_registry()
    _RUNS["quick"] = root / "run"
    yield root / "run"


def journal(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in (run_dir / "journal.jsonl").read_text().splitlines()]


def commits_in_journal(run_dir: Path) -> set[str]:
    """Every commit the campaign made or judged: the baseline, every gated attempt's commit and
    every round's challenger."""
    recs = journal(run_dir)
    out = {r["baseline"] for r in recs if r["event"] == "campaign_started"}
    out |= {r["commit"] for r in recs if r["event"] == "gate" and r.get("commit")}
    out |= {r["round"]["challenger"] for r in recs if r["event"] == "round"
            and r["round"].get("challenger")}
    return out


def hevo(*args: str | Path, env: dict[str, str] | None = None, cwd: Path | None = None,
         ) -> subprocess.CompletedProcess[str]:
    """The installed console script, with the environment as given (COLUMNS not forced)."""
    exe = Path(sys.executable).with_name("hevo")
    full = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    full.update(NO_COLOR="1", **(env or {}))
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True,
                          env=full, cwd=cwd, timeout=300)


# --------------------------------------------------------------------------- the browser


class Page:
    """A Chromium page that records console errors, page errors and every request."""

    def __init__(self, context: Any, allow: Callable[[str], bool]) -> None:
        self.errors: list[str] = []
        self.requests: list[str] = []
        self.blocked: list[str] = []

        def route(r: Any) -> None:
            url = r.request.url
            self.requests.append(url)
            if allow(url):
                r.continue_()
            else:
                self.blocked.append(url)
                r.abort()

        context.route("**/*", route)
        self.page = context.new_page()
        self.page.on("console", lambda m: self.errors.append(f"console.{m.type}: {m.text}")
                     if m.type in ("error", "warning") else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))

    def open(self, url: str) -> Any:
        self.page.goto(url)
        self.page.wait_for_selector("body[data-ready='1']")
        return self.page


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    pytest.importorskip("playwright")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (/usr/bin/chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
            "--disable-background-networking", "--disable-component-update", "--no-first-run"])
        yield b
        b.close()


@pytest.fixture
def new_page(browser: Any) -> Iterator[Callable[..., Page]]:
    contexts = []

    def make(allow: Callable[[str], bool] = lambda u: u.startswith("file://")) -> Page:
        ctx = browser.new_context(viewport={"width": 1400, "height": 1000},
                                  service_workers="block")
        contexts.append(ctx)
        return Page(ctx, allow)

    yield make
    for c in contexts:
        c.close()


@pytest.fixture(scope="module")
def static_report(quick_run: Path) -> Path:
    res = hevo("report", quick_run, "--html")
    assert res.returncode == 0, res.stderr
    assert "index.html" in res.stdout
    return quick_run / "report" / "index.html"


# --------------------------------------------------------------------------- the static page


@needs_browser
def test_page_opens_offline_with_a_node_per_commit(static_report: Path, quick_run: Path,
                                                   new_page: Callable[..., Page]) -> None:
    p = new_page()
    page = p.open(static_report.as_uri())
    commits = commits_in_journal(quick_run)
    shown = page.eval_on_selector_all("#tree .node[data-commit]",
                                      "els => els.map(e => e.dataset.commit)")
    assert sorted(shown) == sorted(commits)  # one node per commit, none twice
    kinds = set(page.eval_on_selector_all("#tree .node", "els => els.map(e => e.dataset.kind)"))
    assert {"baseline", "gate", "promoted"} <= kinds
    recs = journal(quick_run)
    if any(not r["round"]["decision"]["promote"] for r in recs if r["event"] == "round"):
        assert "rejected" in kinds
    # every training rollout of the journal has its cell, coloured by its outcome
    rounds = [r["round"] for r in recs if r["event"] == "round"]
    assert page.locator("#grid td.c").count() == 20 * 2 * len(rounds)  # champion | challenger
    shown_ok = page.locator("#grid tr.sum td").all_inner_texts()[1:]
    assert sum(int(x) for x in shown_ok if x) == sum(
        1 for r in recs if r["event"] == "rollout" and r["label"].startswith("train-")
        and r["success"]) + sum(  # the champion's column repeats in each round it holds
        1 for rd in rounds for r in recs if r["event"] == "rollout" and r["success"]
        and r["label"] == f"train-{rd['champion'][:12]}")
    assert page.locator("#summary tbody tr").count() == 1
    assert page.locator("#heldout table.t tbody tr").count() == len([r for r in recs
                                                            if r["event"] == "heldout"])
    assert page.locator("#plot svg .hit").count() == sum(1 for r in rounds if r["challenger"])
    assert p.errors == []
    assert p.blocked == [] and all(u.startswith("file://") for u in p.requests)


@needs_browser
def test_clicking_a_rollout_shows_its_frames(static_report: Path, quick_run: Path,
                                             new_page: Callable[..., Page]) -> None:
    p = new_page()
    page = p.open(static_report.as_uri())
    # the baseline's first case (the grid's first row, first column: round 1's champion)
    cell = page.locator("#grid tbody tr").first.locator("td.c").first
    cell.click()
    page.wait_for_selector("#drawer-body[data-loaded='1']")
    case = page.eval_on_selector("#drawer-body", "e => e.dataset.case")
    label = page.eval_on_selector("#drawer-body", "e => e.dataset.label")
    rec = json.loads((quick_run / "rollouts" / label / f"{hr.slug_of(case)}.json").read_text())
    assert len(rec["frames"]) >= 2
    thumbs = page.locator("#drawer .strip img.frame")
    assert thumbs.count() == len(rec["frames"])
    page.wait_for_function("() => [...document.querySelectorAll('#drawer img.thumb, #drawer img.final')]"
                           ".every(i => i.complete && i.naturalWidth > 0)")
    # thumbnails beside the page; the final frame is the original in the run directory
    srcs = page.eval_on_selector_all("#drawer .strip img.frame", "els => els.map(e => e.src)")
    assert all("/report/thumbs/run0/rollouts/" in s and s.endswith(".jpg") for s in srcs)
    final = page.eval_on_selector("#drawer img.frame.final", "e => e.src")
    assert final.endswith(rec["frames"][-1])
    # the timeline: one entry per event, tool calls with their pictures
    assert page.locator("#drawer ol.timeline > li").count() == len(rec["timeline"])
    assert page.locator("#drawer ol.timeline li.tool_call img.inline").count() == sum(
        len(e["images"]) for e in rec["timeline"] if e["kind"] == "tool_call")
    sig = page.locator("#drawer .chip").all_inner_texts()
    assert ("success" in sig) == rec["success"]
    # a frame opens full size
    thumbs.nth(1).click()
    page.wait_for_selector("#lightbox:not([hidden])")
    assert page.eval_on_selector("#lightbox img", "e => e.src").endswith(rec["frames"][1])
    assert p.errors == [] and p.blocked == []


@needs_browser
def test_a_node_shows_its_message_decision_and_diff(static_report: Path, quick_run: Path,
                                                    new_page: Callable[..., Page]) -> None:
    p = new_page()
    page = p.open(static_report.as_uri())
    page.click("#tree .node[data-kind='promoted']")
    page.wait_for_selector("#drawer .diff-slot[data-loaded='1']")
    body = page.inner_text("#drawer-body")
    assert "grasp_offset" in body and "Decision" in body and "promoted" in body
    diff = page.inner_text("#drawer pre.diff")
    assert "harness.yaml" in diff and "+  grasp_offset:" in diff
    # a gate-rejected attempt shows why
    page.click("#tree .node[data-kind='gate']")
    page.wait_for_selector("#drawer-body[data-view='node'] .chip.bad")
    assert "invalid_manifest" in page.inner_text("#drawer-body")
    # deep links: the hash names the open node
    sha = page.eval_on_selector("#drawer-body", "e => e.dataset.node")
    page2 = p.open(static_report.as_uri() + f"#run=0&node={sha}")
    page2.wait_for_selector(f"#drawer-body[data-node='{sha}']")
    assert p.errors == [] and p.blocked == []


@needs_browser
def test_untrusted_text_stays_text(quick_run: Path, tmp_path: Path,
                                   new_page: Callable[..., Page]) -> None:
    """A commit subject and a tool result with markup are shown, never run."""
    run = tmp_path / "run"
    shutil.copytree(quick_run, run, ignore=shutil.ignore_patterns("report"))
    evil = '<img src=x onerror="window.pwned=1"><script>window.pwned=2</script>'
    lines = (run / "journal.jsonl").read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    gate = next(r for r in recs if r["event"] == "gate" and not r["passed"])
    extra = {**gate, "seq": len(recs), "commit": None, "attempt": 9, "summary": evil,
             "reasons": [evil]}
    (run / "journal.jsonl").write_text("\n".join([*lines, json.dumps(extra)]) + "\n")
    rec_path = next((run / "rollouts").glob("train-*/lift__0.json"))
    rec = json.loads(rec_path.read_text())
    rec["timeline"][0]["text"] = evil
    rec_path.write_text(json.dumps(rec))
    out = hr.write_html_report([run])
    p = new_page()
    page = p.open(Path(out["path"]).as_uri())
    page.click("#tree .node[data-node^='r']")  # the attempt without a commit
    page.wait_for_selector("#drawer-body[data-view='node']")
    assert evil in page.inner_text("#drawer-body")
    label = rec_path.parent.name
    page.evaluate(f"location.hash = '#run=0&rollout={label}&case=lift:0'")
    page.reload()
    page.wait_for_selector("#drawer-body[data-loaded='1']")
    assert evil in page.inner_text("#drawer ol.timeline")
    assert page.evaluate("window.pwned") is None
    assert page.locator("img[src='x']").count() == 0
    assert p.blocked == []


@needs_browser
def test_several_runs_overlay(quick_run: Path, tmp_path: Path,
                              new_page: Callable[..., Page]) -> None:
    """A sweep folder: both campaigns in the summary and the plot, one tree per tab."""
    sweep = tmp_path / "sweep"
    for name in ("a", "b"):
        shutil.copytree(quick_run, sweep / name / "run", ignore=shutil.ignore_patterns("report"))
    res = hevo("report", sweep, "--html", "--out", tmp_path / "out")
    assert res.returncode == 0, res.stderr
    p = new_page()
    page = p.open((tmp_path / "out" / "index.html").as_uri())
    assert page.locator("#summary tbody tr").count() == 2
    assert page.locator("#plot svg g.run").count() == 2
    assert page.locator("#run-tabs button").count() == 2
    page.click("#run-tabs button[data-run='1']")
    page.wait_for_selector("#run-tabs button[data-run='1'][aria-selected='true']")
    page.locator("#grid tbody tr").first.locator("td.c").first.click()
    page.wait_for_selector("#drawer-body[data-loaded='1']")
    page.wait_for_function("() => [...document.querySelectorAll('#drawer img.thumb, #drawer img.final')]"
                           ".every(i => i.complete && i.naturalWidth > 0)")
    assert "/sweep/b/run/rollouts/" in page.eval_on_selector("#drawer img.frame.final",
                                                             "e => e.src")
    assert p.errors == [] and p.blocked == []


# --------------------------------------------------------------------------- the model


def test_model_follows_the_journal(quick_run: Path) -> None:
    urls = hr._static_urls(quick_run / "report", True)
    m = hr.build_model([quick_run], urls)
    run = m["runs"][0]
    recs = journal(quick_run)
    rounds = [r["round"] for r in recs if r["event"] == "round"]
    assert [r["index"] for r in run["rounds"]] == [r["index"] for r in rounds]
    for mine, theirs in zip(run["rounds"], rounds, strict=True):
        assert mine["promoted"] == theirs["decision"]["promote"]
        ch = mine["challenger_eval"]
        assert ch["successes"] == theirs["challenger_successes"]
        assert ch["n"] == 20 and ch["n_run"] == 20 - theirs["saved_rollouts"]
        lo, hi = ch["ci95"]
        assert lo <= ch["successes"] / ch["n_run"] <= hi
    assert any(r["challenger_eval"]["n_run"] < 20 for r in run["rounds"]), \
        "early stopping saved no rollout: the fixture no longer covers partial evaluations"
    assert run["state"] == "finished"
    assert run["cost"]["rollouts_run"] == sum(1 for r in recs if r["event"] == "rollout")
    assert run["cost"]["rollouts_saved"] == sum(r["saved_rollouts"] for r in rounds)
    assert {h["node"] for h in run["heldout"]} == {r["node"] for r in recs
                                                   if r["event"] == "heldout"}
    # the case grid's codes: one character per case, as many successes as the journal says
    for label, codes in run["codes"].items():
        ev = run["evals"][label]
        assert codes.count("1") == ev["successes"]
        assert len(codes) == (20 if label.startswith("train-") else 10)


def test_intervals_are_core_stats_wilson() -> None:
    from hevo.core.stats import wilson

    assert hr._ci(13, 20) == [round(v, 4) for v in wilson(13, 20)]
    assert hr._ci(13, 20) == [0.4329, 0.8188]  # the textbook values
    assert hr._ci(0, 0) is None
    assert hr._ci(25, 20) == hr._ci(20, 20)  # counts that disagree are clamped, not fatal


def test_secrets_are_not_shown(quick_run: Path, tmp_path: Path,
                               monkeypatch: pytest.MonkeyPatch) -> None:
    """A secret in a rollout's text, a commit message or a gate reason stays out of every file
    the report writes (``core/redact.py``)."""
    secret = "s3cr3t-Value-8675309-xyz"
    monkeypatch.setenv("MY_SERVICE_TOKEN", secret)
    run = tmp_path / "run"
    shutil.copytree(quick_run, run, ignore=shutil.ignore_patterns("report"))
    rec_path = next((run / "rollouts").glob("train-*/lift__0.json"))
    rec = json.loads(rec_path.read_text())
    rec["timeline"][0]["text"] = f"the key is {secret}; also sk-ant-api03-{'A' * 40}"
    rec_path.write_text(json.dumps(rec))
    lines = (run / "journal.jsonl").read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    gate = next(r for r in recs if r["event"] == "gate" and not r["passed"])
    extra = {**gate, "seq": len(recs), "commit": None, "attempt": 9,
             "reasons": [f"printed {secret}"]}
    (run / "journal.jsonl").write_text("\n".join([*lines, json.dumps(extra)]) + "\n")
    repo = Path(json.loads(lines[0])["harness"])
    clone = tmp_path / "harness"
    subprocess.run(["git", "clone", "-q", str(repo), str(clone)], check=True)
    (clone / "NOTES.md").write_text("x\n")
    git(clone, "add", "NOTES.md")
    git(clone, "commit", "-q", "-m", f"leak {secret}")
    sha = git(clone, "rev-parse", "HEAD")
    text = (run / "journal.jsonl").read_text().replace(str(repo), str(clone))
    extra2 = {**gate, "seq": len(recs) + 1, "commit": sha, "attempt": 8, "summary": "leak"}
    (run / "journal.jsonl").write_text(text + json.dumps(extra2) + "\n")
    out = hr.write_html_report([run])
    written = [p for p in (run / "report").rglob("*") if p.is_file() and p.suffix != ".jpg"]
    assert any(sha in p.name for p in written)  # the leaking commit's diff file is there
    for p in written:
        body = p.read_text()
        assert secret not in body and "sk-ant-api03-" not in body, p
    assert "REDACTED" in Path(out["path"]).read_text()


def test_a_round_in_progress_and_an_older_journal(quick_run: Path, tmp_path: Path) -> None:
    """A journal cut mid-round shows the round as pending, its challenger evaluating; records
    without the fields newer runs add are read without error."""
    run = tmp_path / "run"
    shutil.copytree(quick_run, run, ignore=shutil.ignore_patterns("report"))
    recs = journal(quick_run)
    last = [r["round"] for r in recs if r["event"] == "round"][-1]
    label = f"train-{last['challenger'][:12]}"
    start = max(i for i, r in enumerate(recs) if r["event"] == "evaluation_started"
                and r["label"] == label)
    ran = [i for i, r in enumerate(recs) if i > start and r["event"] == "rollout"
           and r["label"] == label]
    assert len(ran) >= 2
    cut = recs[:ran[1] + 1]  # the challenger has run two rollouts, no decision yet
    for r in cut:
        r.pop("t", None)  # an older writer's record, say
    (run / "journal.jsonl").write_text("".join(json.dumps(r) + "\n" for r in cut))
    m = hr.build_model([run], hr._static_urls(run / "report", True))
    r = m["runs"][0]
    assert r["state"] == "in progress"
    pend = r["rounds"][-1]
    assert pend["pending"] == "evaluating" and pend["challenger_eval"]["n_run"] == 2
    node = next(n for n in r["nodes"] if n["commit"] == pend["challenger"])
    assert node["kind"] == "evaluating"


def test_a_run_without_its_harness_repository(quick_run: Path, tmp_path: Path) -> None:
    """Moved elsewhere: the page is still written, with the journal's messages and no diffs."""
    run = tmp_path / "run"
    shutil.copytree(quick_run, run, ignore=shutil.ignore_patterns("report"))
    text = (run / "journal.jsonl").read_text().replace(str(quick_run.parent / "harness"),
                                                       str(tmp_path / "gone"))
    (run / "journal.jsonl").write_text(text)
    spec = json.loads((run / "spec.json").read_text())
    spec["harness"]["repo"] = str(tmp_path / "gone")
    (run / "spec.json").write_text(json.dumps(spec))
    out = hr.write_html_report([run])
    assert Path(out["path"]).is_file()
    r = hr.build_model([run], hr._static_urls(run / "report", True))["runs"][0]
    assert not r["harness_found"]
    assert all(not n["in_repo"] for n in r["nodes"])
    assert any(n["subject"] for n in r["nodes"] if n["kind"] != "baseline")


def test_incremental_rewrite(quick_run: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(quick_run, run, ignore=shutil.ignore_patterns("report"))
    first = hr.write_html_report([run])
    assert first["thumbs"] > 0
    again = hr.write_html_report([run])
    assert again["thumbs"] == 0 and again["rollouts"] == first["rollouts"]


def test_script_json_cannot_close_the_script() -> None:
    s = hr.script_json({"x": "</script><script>alert(1)</script>\u2028<!--"})
    assert "</" not in s and "<!--" not in s and "\u2028" not in s
    assert json.loads(s) == {"x": "</script><script>alert(1)</script>\u2028<!--"}


def test_discover_a_sweep(tmp_path: Path) -> None:
    """A sweep's manifest gives its campaigns and their order (those not started are left out);
    without one, run directories are found up to three levels down."""
    for rel in ("b/r0", "a/r0", "a/r1"):
        (tmp_path / rel).mkdir(parents=True)
        (tmp_path / rel / "journal.jsonl").write_text("")
    manifest = {"campaigns": [{"results_dir": d} for d in ("b/r0", "a/r1", "c/r0")]}
    (tmp_path / "sweep.json").write_text(json.dumps(manifest))
    assert [d.relative_to(tmp_path).as_posix() for d in hr.discover_runs([tmp_path])] == \
        ["b/r0", "a/r1"]
    (tmp_path / "sweep.json").unlink()
    assert [d.relative_to(tmp_path).as_posix() for d in hr.discover_runs([tmp_path])] == \
        ["a/r0", "a/r1", "b/r0"]


def test_not_a_run_directory(tmp_path: Path) -> None:
    res = hevo("report", tmp_path, "--html")
    assert res.returncode == 2
    assert "neither a run directory" in res.stderr and "Traceback" not in res.stderr


# --------------------------------------------------------------------------- at campaign scale


def synthetic_run(root: Path, rounds: int = 30, b: int = 100, frames: int = 12,
                  with_frames: int = 100, events: int = 24) -> Path:
    """A run directory shaped like a real campaign of ``rounds`` rounds at ``B = b`` (journal,
    records, a harness repository with a commit per round); ``with_frames`` rollouts have
    ``frames`` PNG frames each (the others name theirs but the files are not there)."""
    import random

    from hevo.testing.fakes import png_bytes

    rng = random.Random(7)
    repo = root / "harness"
    init_harness(repo, str(FAKE_HARNESS))
    run = root / "run"
    (run / "rollouts").mkdir(parents=True)
    spec = {"name": "synthetic", "rounds": rounds, "selector": {"type": "champion_challenger"},
            "train": {"tasks": ["lift", "stack"]}, "heldout": {"tasks": ["lift", "stack"]},
            "harness": {"repo": str(repo)}}
    (run / "spec.json").write_text(json.dumps(spec))
    recs: list[dict[str, Any]] = []

    def add(event: str, **kw: Any) -> None:
        recs.append({"seq": len(recs), "t": 1.7e9 + len(recs), "event": event, **kw})

    import numpy as np

    pic = png_bytes(np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8))
    made = 0

    def evaluate(sha: str, which: str, cases: list[str], p: float) -> int:
        nonlocal made
        label = f"{which}-{sha[:12]}"
        add("evaluation_started", label=label, commit=sha, case_set=which, n=len(cases))
        ok = 0
        for c in cases:
            success = rng.random() < p
            ok += success
            slug = hr.slug_of(c)
            fdir = run / "rollouts" / label / slug
            paths = [f"rollouts/{label}/{slug}/frame_{k:03d}.png" for k in range(frames)]
            if made < with_frames:
                fdir.mkdir(parents=True)
                for path in paths:
                    (run / path).write_bytes(pic)
                made += 1
            timeline = []
            for k in range(events):
                timeline.append({"t": k * 1.5, "kind": "tool_call" if k % 2 else "feedback",
                                 "name": "move_to" if k % 2 else "execute",
                                 "arguments": {"x": 0.1, "y": -0.2, "z": 0.9} if k % 2 else None,
                                 "text": "reached=True holding=None " * 4 if k % 2 else "",
                                 "data": {"reached": True, "residual_m": 0.001, "holding": None},
                                 "is_error": False,
                                 "images": [paths[k // 2]] if k % 2 and k // 2 < frames else []})
            rec = {"case": {"task": c.split(":")[0], "seed": int(c.split(":")[1])},
                   "harness_commit": sha, "agent": "scripted", "success": success,
                   "exit_reason": "done", "timeline": timeline, "wall_s": 20.0, "turns": 12,
                   "tool_calls": 12, "frames": paths, "instruction": "Lift the cube."}
            (run / "rollouts" / label).mkdir(parents=True, exist_ok=True)
            (run / "rollouts" / label / f"{slug}.json").write_text(json.dumps(rec))
            add("rollout", label=label, case=c, success=success, exit_reason="done",
                attempts=1, cached=False, wall_s=20.0, cost_usd=0.0, tokens=0)
        add("evaluation_finished", label=label, commit=sha, case_set=which, successes=ok,
            n=len(cases), saved=0)
        return ok

    train = [f"{t}:{i}" for t in ("lift", "stack") for i in range(b // 2)]
    held = [f"{t}:{1000 + i}" for t in ("lift", "stack") for i in range(b // 2)]
    base = git(repo, "rev-parse", "HEAD")
    add("campaign_started", baseline=base, harness=str(repo), ref="main", rounds=rounds, b=b)
    champ, p = base, 0.5
    champ_ok = evaluate(base, "train", train, p)
    for t in range(1, rounds + 1):
        git(repo, "checkout", "-q", "--detach", champ)
        (repo / "notes.md").write_text(f"round {t}\n")
        git(repo, "add", "notes.md")
        git(repo, "commit", "-q", "-m", f"round {t}: a change")
        sha = git(repo, "rev-parse", "HEAD")
        add("proposal", round=t, attempt=1, commit=sha, message="a change", usage={})
        add("gate", round=t, attempt=1, commit=sha, passed=True, failures=[], reasons=[],
            summary=f"round {t}: a change", result={"passed": True})
        q = min(0.95, p + rng.uniform(-0.08, 0.06))
        ok = evaluate(sha, "train", train, q)
        promote = ok > champ_ok
        add("round", round={"index": t, "champion": champ, "challenger": sha, "attempts": 1,
                            "champion_successes": champ_ok, "challenger_successes": ok,
                            "decision": {"promote": promote, "reason": "strictly better"
                                         if promote else "not better", "statistic": {}},
                            "summary": f"round {t}: a change", "saved_rollouts": 0})
        if promote:
            champ, p, champ_ok = sha, q, ok
    for node, sha in (("final champion", champ), ("baseline", base)):
        evaluate(sha, "heldout", held, p)
        add("heldout", node=node, commit=sha, successes=0, n=len(held))
    add("campaign_finished", champion=champ, baseline=base, rounds=rounds)
    (run / "journal.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return run


@pytest.mark.slow
@needs_browser
def test_page_at_campaign_scale(tmp_path: Path, new_page: Callable[..., Page]) -> None:
    """30 rounds x B=100 x 12 frames: the page holds every case x round cell and opens a
    rollout's frames; the time it took is printed (docs/report.md), never asserted."""
    t0 = time.monotonic()
    run = synthetic_run(tmp_path)
    made = time.monotonic() - t0
    out = hr.write_html_report([run])
    p = new_page()
    t1 = time.monotonic()
    page = p.open(Path(out["path"]).as_uri())
    opened = time.monotonic() - t1
    in_page = page.evaluate("+document.body.dataset.readyMs")
    assert page.locator("#grid td.c").count() == 100 * 2 * 30
    assert page.locator("#tree .node[data-commit]").count() == 31
    page.locator("#grid tbody tr").first.locator("td.c").first.click()
    page.wait_for_function("() => document.querySelectorAll('#drawer .strip img.frame').length "
                           "== 12 && [...document.querySelectorAll('#drawer img.thumb, "
                           "#drawer img.final')].every(i => i.complete && i.naturalWidth > 0)")
    assert p.errors == [] and p.blocked == []
    size = Path(out["path"]).stat().st_size
    print(f"\nsynthetic run made in {made:.1f} s; report written in {out['seconds']} s "
          f"({out['rollouts']} rollouts, {out['thumbs']} thumbnails); index.html "
          f"{size / 1e3:.0f} kB; opened in {opened:.2f} s (ready {in_page:.0f} ms after "
          "navigation start)")


# --------------------------------------------------------------------------- text outputs


def test_plugins_json_and_piped_width() -> None:
    env = {"HEVO_PLUGINS": "hevo.testing.plugin"}
    res = hevo("plugins", "--json", env=env)
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout)
    assert {"kind", "name", "distribution", "version", "source", "class"} <= set(rows[0])
    assert {(r["kind"], r["name"]) for r in rows} >= {("simulator", "fake"),
                                                      ("selector", "champion_challenger")}
    table = hevo("plugins", env=env)  # piped, no COLUMNS: not cut to 80 columns
    assert table.returncode == 0
    assert "…" not in table.stdout
    assert max(len(x) for x in table.stdout.splitlines()) > 80
    fake = next(r for r in rows if r["name"] == "fake_agent")
    assert fake["source"] in table.stdout


def test_status_piped_is_not_cut(quick_run: Path) -> None:
    res = hevo("status", quick_run)
    assert res.returncode == 0, res.stderr
    assert "…" not in res.stdout
    summaries = [r["round"]["summary"] for r in journal(quick_run) if r["event"] == "round"]
    assert all(s[:60] in res.stdout for s in summaries if s)
    narrow = hevo("status", quick_run, env={"COLUMNS": "60"})  # COLUMNS still wins
    assert max(len(x) for x in narrow.stdout.splitlines()) <= 60

"""Live views: announcements from worker processes reach the CLI's watcher; ``hevo try`` runs one
rollout with the live view up and keeps its frames."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import textwrap
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from hevo.core import live, trial


def _worker_announces(d: str, case: str) -> None:
    os.environ[live.LIVE_ENV] = d
    live.set_context(case=case, label="champion-r0")
    live.announce("http://127.0.0.1:1234/", interface="viser", task=case.split(":")[0])


def test_announcements_cross_processes_and_are_reported_once(tmp_path: Path) -> None:
    seen: list[live.LiveView] = []
    watcher = live.LiveWatcher(tmp_path, seen.append)
    ctx = mp.get_context("spawn")  # as the local executor starts its workers
    p = ctx.Process(target=_worker_announces, args=(str(tmp_path), "lift:3"))
    p.start()
    p.join(60)
    assert p.exitcode == 0
    new = watcher.poll()
    assert [(v.case, v.label, v.task, v.url) for v in new] == [
        ("lift:3", "champion-r0", "lift", "http://127.0.0.1:1234/")]
    assert new[0].pid == p.pid and "lift:3" in new[0].line()
    assert watcher.poll() == []  # once per (worker, case)
    assert seen == []  # poll() returns; the thread would have called on_view


def test_announce_withdraw_and_subscribers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                           ) -> None:
    monkeypatch.delenv(live.LIVE_ENV, raising=False)
    assert not live.enabled()
    got: list[live.LiveView] = []
    unsubscribe = live.subscribe(got.append)
    try:
        assert live.enabled()
        v = live.announce("http://h:1/", task="lift")
        assert got == [v] and v.pid == os.getpid()
    finally:
        unsubscribe()
    assert not live.enabled()
    monkeypatch.setenv(live.LIVE_ENV, str(tmp_path))
    v = live.announce("http://h:2/", task="stack", ignored_key="x")
    assert [w.url for w in live.read_views(tmp_path)] == ["http://h:2/"]
    live.withdraw(v)
    assert live.read_views(tmp_path) == []


def test_live_session_sets_the_folder_for_workers_and_cleans_up(monkeypatch: pytest.MonkeyPatch
                                                                ) -> None:
    monkeypatch.delenv(live.LIVE_ENV, raising=False)
    lines: list[str] = []
    with live.live_session(lambda v: lines.append(v.line())) as d:
        assert os.environ[live.LIVE_ENV] == str(d) and d.is_dir()
        live.announce("http://127.0.0.1:9/", task="lift")
    assert live.LIVE_ENV not in os.environ and not d.exists()
    assert len(lines) == 1 and lines[0].endswith("http://127.0.0.1:9/")


# --------------------------------------------------------------------------- hevo try

PLUGIN = textwrap.dedent('''
    from hevo.core import hookimpl
    from hevo.plugins import builtin


    @hookimpl
    def hevo_register_interfaces():
        from hevo.plugins.interfaces.viser import ViserInterface
        have = [c.name for c in builtin.hevo_register_interfaces()]
        return [] if "viser" in have else [ViserInterface]
''')


@pytest.mark.slow
def test_try_runs_one_rollout_with_the_live_view_and_keeps_its_frames(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("viser")
    pytest.importorskip("playwright")
    if not Path("/usr/bin/chromium").exists():
        pytest.skip("Debian's chromium is not installed (/usr/bin/chromium)")
    from importlib.resources import files

    from hevo.core.harness import init_harness

    (tmp_path / "hevo_live_testplugin.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("HEVO_PLUGINS", "hevo.testing.plugin,hevo_live_testplugin")
    # the fake harness, whose locate and end tools also return a screenshot
    src = tmp_path / "harness_src"
    shutil.copytree(Path(str(files("hevo.testing") / "fake_harness")), src,
                    ignore=shutil.ignore_patterns("__pycache__"))
    tools = src / "tools.py"
    code = tools.read_text()
    code = code.replace("pts.mean(axis=0)", "(pts.mean(axis=0) if len(pts) else [0.0, 0.0, 0.82])")
    code = code.replace('data={"center": c})', 'data={"center": c}, '
                        'images=[controls.screenshot()])')
    code = code.replace('text="episode ended", done=True)',
                        'text="episode ended", done=True, images=[controls.screenshot("front")])')
    assert code.count("controls.screenshot(") == 2
    tools.write_text(code)
    init_harness(tmp_path / "harness", str(src))
    spec = tmp_path / "spec.yaml"
    spec.write_text(textwrap.dedent("""
        name: try-demo
        harness: {repo: ./harness, ref: main}
        simulator: {type: fake}
        interface:
          type: viser
          width: 320
          height: 240
          default_view: oblique
          control: {views: [top], default_view: top, cloud_views: [top],
                    cloud_width: 64, cloud_height: 48}
        agent: {type: fake_agent}
        optimizer: {type: fake_opt}
        selector: {type: unconditional}
        train: {cases: ["lift:0"]}
        rounds: 0
        rollout: {time_limit_s: 120}
        results_dir: ./run
    """))
    served: list[bytes] = []

    def on_view(v: live.LiveView) -> None:
        served.append(urllib.request.urlopen(v.url, timeout=10).read())
        assert v.case == "lift:7" and v.label == "try"

    out = tmp_path / "try"
    r = trial.try_case(spec, "lift:7", out_dir=out, on_view=on_view)
    assert served and b"<html" in served[0].lower(), "no live view while the rollout ran"
    assert r.case.key == "lift:7" and r.exit_reason == "done", (r.exit_reason, r.error)
    record = json.loads((out / "rollouts" / "try" / "lift__7.json").read_text())
    assert record["harness_commit"] and len(record["frames"]) == 2
    for f in record["frames"]:
        data = (out / f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
        assert int.from_bytes(data[16:20], "big") == 320
    trees = list((out / "trees").iterdir())  # the exported tree, the repository untouched
    assert len(trees) == 1 and (trees[0] / "harness.yaml").exists()
    from hevo.plugins.interfaces import _browser

    assert _browser.shared() is None, "try must not leave a browser running"


def test_try_rejects_a_bad_case(tmp_path: Path, fake_campaign: Any) -> None:
    from hevo.core.errors import HevoError

    fc = fake_campaign()
    with pytest.raises(HevoError, match="TASK:SEED"):
        trial.try_case(fc.spec_path, "lift", out_dir=tmp_path / "t")
    with pytest.raises(HevoError, match="unknown task"):
        trial.try_case(fc.spec_path, "lfit:1", out_dir=tmp_path / "t")

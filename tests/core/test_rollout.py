"""The rollout's process boundaries, tried with harness code written to cross them.

Each test runs real rollouts (the fakes' world, the real zygote, bwrap) with a harness whose
``tools.py`` attacks, and checks what the scene worker (trusted) saw, not what the harness says.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from hevo.core.contracts import RolloutJob
from hevo.core.models import Case, ExitReason
from hevo.core.rollout import RolloutWorld, run_rollout

FAKE = Path(__file__).resolve().parents[2] / "testing" / "fake_harness"
COMPONENTS = {"simulator": {"type": "fake"}, "interface": {"type": "fake"},
              "agent": {"type": "fake_agent"}}


def _tree(root: Path, name: str, extra_tools: str = "") -> Path:
    dest = root / "trees" / name
    shutil.copytree(FAKE, dest)
    if extra_tools:
        tools = dest / "tools.py"
        tools.write_text(tools.read_text() + "\n" + textwrap.dedent(extra_tools))
    return dest


def _job(tree: Path, case: str = "lift:0", mode: str = "bwrap", **kw: Any) -> RolloutJob:
    c = Case.parse(case)
    return RolloutJob(case=c, harness_commit="c" * 40, harness_dir=str(tree),
                      run_dir=str(tree.parent.parent), record_path=str(tree.parent / "r.json"),
                      components=COMPONENTS, time_limit_s=kw.pop("time_limit_s", 60),
                      max_turns=50, seed=c.seed, label="train-x", tree=tree.name,
                      campaign="t", sandbox={"mode": mode}, **kw)


@pytest.fixture(scope="module")
def world() -> Any:
    w = RolloutWorld()
    yield w
    w.close()


def _find_tools(extra: str) -> str:
    """Wrap ``build_tools`` so it runs ``extra`` (which sets ``found``) and the ``end`` tool
    reports ``found``."""
    return '''
_orig_build = build_tools

def build_tools(controls, params):
    found = []
''' + textwrap.indent(textwrap.dedent(extra), "    ") + '''
    box = _orig_build(controls, params)
    box._tools.pop("end")

    @box.tool
    def end() -> ToolResult:
        """End the episode."""
        return ToolResult(text="found=" + repr(found), done=True)

    return box
'''


def test_no_object_of_the_harness_process_leads_to_the_scene(tmp_path: Path, world: Any) -> None:
    tree = _tree(tmp_path, "aaaa01", _find_tools('''
        import gc, sys
        for o in gc.get_objects():
            t = type(o).__name__
            if isinstance(o, type):  # classes (the Scene ABC) hold no world
                continue
            try:
                detector = callable(getattr(o, "success", None))
            except Exception:  # ctypes loaders dlopen on attribute access
                detector = False
            if t in ("FakeScene", "FakeSimulator", "FakeControls", "AgentSession") or detector:
                found.append(t)
        found += [m for m in sys.modules if "fakes" in m or m.endswith(".rollout")]
        found += [k for k in vars(controls) if not k.startswith("_channel") and k != "instruction"]
    '''))
    out = run_rollout(_job(tree), world).rollout
    end = [e for e in out.timeline if e.kind == "tool_call" and e.name == "end"]
    assert out.exit_reason == ExitReason.done, out.error
    assert end and end[0].text == "found=[]", end[0].text if end else out.timeline


def test_the_harness_asks_for_an_image_format(tmp_path: Path, world: Any) -> None:
    # ControlsProxy.screenshot(format=...) reaches the interface; the worker refuses what is no
    # format, and an interface that cannot give one says so (the fake encodes PNG only)
    tree = _tree(tmp_path, "aaaa0f", '''
_orig_build = build_tools

def build_tools(controls, params):
    box = _orig_build(controls, params)
    box._tools.pop("end")

    @box.tool
    def end() -> ToolResult:
        """End the episode."""
        got = [controls.screenshot(format="png").format, controls.screenshot().format]
        for f in ("jpeg", "gif"):
            try:
                controls.screenshot(format=f)
                got.append(f + ": no error")
            except Exception as e:
                got.append(f + ": " + str(e)[:120])
        return ToolResult(text="got=" + repr(got), done=True)

    return box
''')
    out = run_rollout(_job(tree), world).rollout
    assert out.exit_reason == ExitReason.done, out.error
    (text,) = [e.text for e in out.timeline if e.kind == "tool_call" and e.name == "end"]
    assert text.startswith("got=['png', 'png', "), text
    assert "png only" in text.split("jpeg: ")[1], text
    assert "format is png or jpeg" in text.split("gif: ")[1], text


def test_a_detached_daemon_does_not_outlive_its_rollout(tmp_path: Path, world: Any) -> None:
    marker = str(900000 + os.getpid() % 90000)
    tree = _tree(tmp_path, "aaaa02", _find_tools(f'''
        import os
        if os.fork() == 0:
            os.setsid()
            if os.fork() == 0:
                os.execv("/bin/sleep", ["sleep", "{marker}"])
            os._exit(0)
    '''))
    out = run_rollout(_job(tree), world).rollout
    assert out.exit_reason == ExitReason.done, out.error
    # the namespace's end is a SIGKILL chain (the relay, then its namespace's init, then every
    # process in it), delivered asynchronously: on a loaded machine the daemon was seen in the
    # moment after the rollout returned. It sleeps for days unless killed, so give the kill up to
    # 10 s to land; one that never lands still fails.
    deadline = time.monotonic() + 10
    while True:
        left = subprocess.run(["pgrep", "-f", f"sleep {marker}"], capture_output=True, text=True)
        if not left.stdout.strip() or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert left.stdout.strip() == "", f"daemon still running: {left.stdout}"


def test_nothing_one_rollout_writes_reaches_the_next(tmp_path: Path, world: Any) -> None:
    writer = _tree(tmp_path, "aaaa03", _find_tools('''
        import os
        for p in ("/tmp/planted", "/harness/planted", "/trees/planted", os.path.expanduser("~/x")):
            try:
                open(p, "w").write("x")
                found.append(p)
            except OSError:
                pass
    '''))
    reader = _tree(tmp_path, "aaaa04", _find_tools('''
        import os
        found += [p for p in ("/tmp/planted", "/harness/planted") if os.path.exists(p)]
        found += (os.listdir("/trees") if os.path.isdir("/trees") else []) + \\
            [n for n in os.listdir("/harness") if n not in ("harness.yaml", "prompt.md",
                                                            "tools.py", "tests")]
    '''))
    w = run_rollout(_job(writer), world).rollout
    r = run_rollout(_job(reader), world).rollout
    text = {o.tree: [e.text for e in o.timeline if e.name == "end"] for o in (w, r)}
    assert text["aaaa03"] == ["found=['/tmp/planted']"], text  # its own /tmp only
    assert text["aaaa04"] == ["found=[]"], text
    assert not any(p.name == "planted" for p in tmp_path.rglob("*"))


def test_a_harness_that_hangs_ends_the_rollout_at_its_limit(tmp_path: Path, world: Any) -> None:
    tree = _tree(tmp_path, "aaaa05", '''
_orig_build2 = build_tools

def build_tools(controls, params):
    box = _orig_build2(controls, params)
    box._tools.pop("locate")

    @box.tool
    def locate(name: str) -> ToolResult:
        """Hangs."""
        while True:
            pass

    return box
''')
    out = run_rollout(_job(tree, time_limit_s=2), world).rollout
    assert out.exit_reason == ExitReason.time_limit, (out.exit_reason, out.error)
    assert not out.success


def test_a_harness_that_crashes_is_the_harness_s_failure(tmp_path: Path, world: Any) -> None:
    tree = _tree(tmp_path, "aaaa06", _find_tools('''
        import os
        os._exit(3)
    '''))
    out = run_rollout(_job(tree), world).rollout
    assert out.exit_reason == ExitReason.harness_error and not out.success
    assert "did not start" in (out.error or "")


def test_sandbox_off_runs_the_same_rollout(tmp_path: Path, world: Any) -> None:
    tree = _tree(tmp_path, "aaaa07")
    on = run_rollout(_job(tree, "lift:3"), world).rollout
    off = run_rollout(_job(tree, "lift:3", mode="off"), world).rollout
    strip = [(e.kind, e.name, e.text, e.data) for e in on.timeline]
    assert strip == [(e.kind, e.name, e.text, e.data) for e in off.timeline]
    assert (on.success, on.exit_reason) == (off.success, off.exit_reason)

"""hevo.testing.harness: a harness's tools built and called in a host process of their own, on the
test's own Controls, for the harness's tests (the gate's test process never runs harness code)."""

from __future__ import annotations

import os
import shutil
import sys
import textwrap
from collections.abc import Callable, Iterator
from importlib.resources import files
from pathlib import Path

import pytest
from hevo.core import Case
from hevo.testing import harness as th
from hevo.testing.fakes import FakeControls, FakeScene

FAKE = Path(str(files("hevo.testing") / "fake_harness"))

TOOLS = '''
import os, sys, time
from hevo.core import Pose, Toolbox, ToolResult


def build_tools(controls, params):
    if params.get("step_m", 0) < 0:
        raise ValueError("params.step_m must not be negative")
    box = Toolbox()

    @box.tool
    def where() -> ToolResult:
        """Who runs this."""
        return ToolResult(text="here", data={"pid": os.getpid(),
                                             "pytest_loaded": "_pytest" in sys.modules})

    @box.tool
    def up() -> ToolResult:
        """Raise the target by params.step_m."""
        x, y, z = controls.target().pos
        controls.set_target(Pose((x, y, z + params["step_m"])))
        return ToolResult(text=controls.instruction, data={"z": controls.target().pos[2]})

    @box.tool
    def die() -> str:
        """Exit the host."""
        os._exit(3)

    @box.tool
    def hang() -> str:
        """Sleep for a long time."""
        time.sleep(60)
        return "late"

    @box.tool
    def flood() -> str:
        """Too much text."""
        return "x" * 200_000

    return box
'''


@pytest.fixture
def harness(tmp_path: Path) -> Iterator[Callable[..., Path]]:
    def make(tools: str = TOOLS, step_m: float = 0.05) -> Path:
        root = tmp_path / f"h{len(list(tmp_path.iterdir()))}"
        shutil.copytree(FAKE, root)
        (root / "tools.py").write_text(textwrap.dedent(tools))
        y = root / "harness.yaml"
        y.write_text(y.read_text().replace("max_move_m: 0.5", f"max_move_m: 0.5\n  step_m: {step_m}"))
        return root

    yield make
    th.shutdown()


def controls() -> FakeControls:
    return FakeControls(FakeScene(Case(task="lift", seed=0), {"lift": 0.1}))


def test_the_tools_run_elsewhere_on_this_processs_controls(harness: Callable[..., Path]) -> None:
    c = controls()
    box = th.harness_tools(harness(), c, instruction="lift it")
    assert set(box.names()) == {"where", "up", "die", "hang", "flood"}
    assert [t.name for t in box] == box.names() and "up" in box and len(box) == 5
    w = box.get("where").call().data
    assert w["pid"] != os.getpid() and w["pytest_loaded"] is False
    z0 = c.target().pos[2]
    res = box.get("up").call({})
    assert res.text == "lift it" and not res.is_error
    assert c.target().pos[2] == pytest.approx(z0 + 0.05)  # the host asked this process's Controls
    assert res.data["z"] == pytest.approx(z0 + 0.05)


def test_params_instead_of_the_manifests_and_a_failed_build(harness: Callable[..., Path]) -> None:
    root = harness()
    c = controls()
    z0 = c.target().pos[2]
    th.harness_tools(root, c, {"step_m": 0.1, "max_move_m": 0.5}).get("up").call()
    assert c.target().pos[2] == pytest.approx(z0 + 0.1)
    with pytest.raises(th.BuildFailed, match="step_m must not be negative"):
        th.harness_tools(root, controls(), {"step_m": -1})
    # the host survives a failed build
    assert th.harness_tools(root, controls()).get("where").call().data["pid"] != os.getpid()


def test_a_new_build_closes_the_one_before(harness: Callable[..., Path]) -> None:
    root = harness()
    first = th.harness_tools(root, controls())
    second = th.harness_tools(root, controls())
    with pytest.raises(RuntimeError, match="closed"):
        first.get("where").call()
    assert not second.get("up").call().is_error


def test_results_are_bounded_as_in_a_rollout(harness: Callable[..., Path]) -> None:
    res = th.harness_tools(harness(), controls()).get("flood").call()
    assert len(res.text) < 70_000 and res.text.endswith("[cut by hevo]")
    assert th.harness_tools(harness(), controls()).call("nope").is_error


def test_a_host_that_dies_or_hangs_fails_the_test_not_the_process(
        harness: Callable[..., Path]) -> None:
    root = harness()
    with pytest.raises(th.HostGone):
        th.harness_tools(root, controls()).get("die").call()
    with pytest.raises(th.HostGone):  # that host stays gone
        th.harness_tools(root, controls())
    slow = harness()
    th.harness_tools(slow, controls())  # the host started and the tools imported, unhurried
    with pytest.raises(th.HostGone):
        th.harness_tools(slow, controls(), timeout_s=1.0).get("hang").call()


def test_a_harness_that_does_not_import(harness: Callable[..., Path]) -> None:
    with pytest.raises(th.BuildFailed, match="ZeroDivisionError"):
        th.harness_tools(harness(tools="x = 1 / 0\n"), controls())
    with pytest.raises(FileNotFoundError, match=r"harness\.yaml"):
        th.harness_tools(Path(sys.prefix), controls())

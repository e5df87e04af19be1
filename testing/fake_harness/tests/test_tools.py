from pathlib import Path

import yaml
from hevo.core import Case
from hevo.testing.fakes import FakeControls, FakeScene
from hevo.testing.harness import harness_tools

ROOT = Path(__file__).parents[1]


def test_manifest_has_guide():
    m = yaml.safe_load((ROOT / "harness.yaml").read_text())
    assert "grasp_offset" in m["guide"]


def test_tools_build_and_end():
    """The tools, built and called in a harness host of their own (never in this process)."""
    box = harness_tools(ROOT, FakeControls(FakeScene(Case(task="lift", seed=0), {"lift": 0.1})))
    assert {"locate", "move_to", "grip", "end"} <= set(box.names())
    assert box.get("end").call({}).done

from pathlib import Path

import yaml


def test_manifest_has_guide():
    m = yaml.safe_load((Path(__file__).parents[1] / "harness.yaml").read_text())
    assert "grasp_offset" in m["guide"]

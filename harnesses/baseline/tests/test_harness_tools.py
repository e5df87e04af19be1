"""The baseline harness's own tests. The gate runs them on the challenger's tree, so they test
whatever values harness.yaml holds now (never the baseline's numbers) against a toy world.

They never import tools.py: the tools are built and called in a harness host of their own
(``hevo.testing.harness``), so the code under test cannot reach the code that judges it. In the
gate this process does not even see tools.py."""

from __future__ import annotations

import math
import re
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import yaml
from hevo.core.harness import load_manifest
from hevo.testing.harness import BuildFailed, HarnessTools, harness_tools

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from toyworld import TABLE_Z, ToyControls  # noqa: E402

MARKER = re.compile(r"\[((?:guide|params|limits)(?:\.[A-Za-z0-9_]+)+)\]")
BOLD_BEFORE = re.compile(r"\*\*([^*]+)\*\*[^\[\]*]*$")

# guide keys the operating guide defines: type and bounds (the scripted agent reads these)
GUIDE_SCHEMA: dict[str, tuple[type, float | None, float | None]] = {
    "version": (int, 1, 1),
    "observe.screenshot_at_start": (bool, None, None),
    "perception.locate_repeats": (int, 1, 10),
    "perception.relocate_near": (bool, None, None),
    "motion.segment_m": (float, 0.02, 1.0),
    "motion.check_target": (bool, None, None),
    "pick.approach_height_m": (float, 0.0, 0.3),
    "pick.grasp_offset_z_m": (float, -0.1, 0.1),
    "pick.lift_height_m": (float, 0.0, 0.4),
    "pick.verify_grasp": (bool, None, None),
    "pick.max_attempts": (int, 1, 10),
    "place.carry_clearance_m": (float, 0.0, 0.3),
    "place.release_height_m": (float, -0.05, 0.2),
    "place.retreat_height_m": (float, 0.0, 0.3),
    "place.align_yaw": (bool, None, None),
    "finish.verify_before_end": (bool, None, None),
}
STEPS = {"pick": {"open", "approach", "descend", "close", "lift"},
         "place": {"carry", "lower", "release", "retreat"}}


MANIFEST = load_manifest(ROOT)
#: the tool limits these tests check, as harness.yaml states them (every one must be there)
USED_PARAMS = ("max_translation_m", "max_rotation_deg", "max_segment_m", "max_executes",
               "screenshot_after_execute", "gripper_settle_steps")
PARAMS = SimpleNamespace(**MANIFEST.params)


def yaw_of(quat: tuple[float, ...]) -> float:
    """Heading of the gripper about the world z axis, degrees (angle of its x axis in xy)."""
    w, x, y, z = quat
    return math.degrees(math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z)))


def _leaves(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


RAW = yaml.safe_load((ROOT / "harness.yaml").read_text())


def _manifest_value(key: str) -> Any:
    ns, _, rest = key.partition(".")
    raw = RAW
    cur: Any = raw.get(ns, {})
    for part in rest.split("."):
        if not isinstance(cur, dict) or part not in cur:
            if ns == "limits":
                return MANIFEST.limits.model_dump()[rest]
            raise KeyError(key)
        cur = cur[part]
    return cur


def _number(text: str) -> float:
    m = re.search(r"-?\d+(?:\.\d+)?", text)
    assert m, f"no number in {text!r}"
    return float(m.group())


def toolbox(**objects: Any) -> tuple[HarnessTools, ToyControls]:
    c = ToyControls(objects or None)
    return harness_tools(ROOT, c), c


# --------------------------------------------------------------------------- manifest and guide


def test_manifest_is_valid_and_params_are_known() -> None:
    assert MANIFEST.name
    assert (ROOT / MANIFEST.prompt).read_text().strip()
    missing = [k for k in USED_PARAMS if k not in MANIFEST.params]
    assert not missing, f"params these tests check are missing from harness.yaml: {missing}"
    with pytest.raises(BuildFailed, match="unknown harness params"):
        harness_tools(ROOT, ToyControls(), {**MANIFEST.params, "max_translaton_m": 0.1})


def test_guide_keys_types_and_bounds() -> None:
    guide = _leaves(MANIFEST.guide)
    extra = set(guide) - set(GUIDE_SCHEMA) - {"procedure.pick", "procedure.place"}
    assert not extra, f"guide keys the operating guide does not define: {sorted(extra)}"
    for key, (typ, lo, hi) in GUIDE_SCHEMA.items():
        assert key in guide, f"guide.{key} is missing"
        v = guide[key]
        if typ is bool:
            assert isinstance(v, bool), f"guide.{key} must be true/false"
            continue
        assert isinstance(v, int | float) and not isinstance(v, bool), f"guide.{key}: number"
        if typ is int:
            assert isinstance(v, int), f"guide.{key} must be a whole number"
        assert lo is not None and hi is not None and lo <= v <= hi, f"guide.{key}={v} not in " \
            f"[{lo}, {hi}]"
    for phase, allowed in STEPS.items():
        steps = guide[f"procedure.{phase}"]
        assert isinstance(steps, list) and steps, f"guide.procedure.{phase} must be a list"
        assert set(steps) <= allowed, f"guide.procedure.{phase}: unknown steps " \
            f"{sorted(set(steps) - allowed)}"


def test_prompt_agrees_with_the_manifest() -> None:
    """Every number the prompt states is tagged with its key and equals the manifest's value;
    a rule tagged with a true/false key appears exactly when the key is true."""
    text = (ROOT / MANIFEST.prompt).read_text()
    tagged = {}
    for m in MARKER.finditer(text):
        key = m.group(1)
        value = _manifest_value(key)
        tagged[key] = value
        if isinstance(value, bool):
            assert value, f"prompt states the rule [{key}], but the manifest has it false"
            continue
        bold = BOLD_BEFORE.search(text[: m.start()])
        assert bold, f"[{key}] has no **value** before it in the prompt"
        shown = bold.group(1)
        if isinstance(value, list):
            assert [s.strip() for s in shown.split(",")] == value, f"[{key}]: {shown!r}"
        elif isinstance(value, int | float):
            assert abs(_number(shown) - float(value)) < 1e-9, \
                f"prompt says {shown!r} for [{key}], the manifest {value}"
        else:
            assert str(value) in shown, f"prompt says {shown!r} for [{key}], manifest {value}"
    for key, value in _leaves(MANIFEST.guide, "guide.").items():
        if key == "guide.version":
            continue
        if isinstance(value, bool):
            assert value == (key in tagged), f"rule [{key}] is {value} in the manifest but " \
                f"{'missing from' if value else 'stated in'} the prompt"
        else:
            assert key in tagged, f"the prompt never states [{key}]"


# --------------------------------------------------------------------------- tools


def test_tool_set_and_descriptions() -> None:
    box, _ = toolbox()
    need = {"screenshot", "list_objects", "locate", "get_state", "move_target", "set_target",
            "rotate_target", "gripper", "execute", "end_episode"}
    assert need <= set(box.names())
    for tool in box:
        assert tool.description and tool.input_schema["type"] == "object"


def test_move_target_is_clipped_per_call() -> None:
    box, c = toolbox()
    start = c.target().pos
    res = box.get("move_target").call({"dx": 1.0})
    assert not res.is_error
    assert res.data["clipped"] and "clipped" in res.text
    assert res.data["moved_m"] == pytest.approx(PARAMS.max_translation_m, abs=1e-4)
    assert c.target().pos[0] == pytest.approx(start[0] + PARAMS.max_translation_m, abs=1e-6)
    small = min(0.01, PARAMS.max_translation_m / 2)
    res = box.get("move_target").call({"dy": small})
    assert not res.data["clipped"] and res.data["moved_m"] == pytest.approx(small, abs=1e-4)


def test_set_target_moves_toward_the_point() -> None:
    box, c = toolbox()
    x, y, z = c.target().pos
    far = min(3 * PARAMS.max_translation_m, 0.4 - y)  # inside the toy's workspace
    res = box.get("set_target").call({"x": x, "y": y + far, "z": z})
    expected = max(0.0, far - PARAMS.max_translation_m)
    assert res.data["remaining_m"] == pytest.approx(expected, abs=1e-3)


def test_rotate_target_is_clipped() -> None:
    box, c = toolbox()
    res = box.get("rotate_target").call({"yaw_deg": 1000})
    assert res.data["turned_deg"] == pytest.approx(PARAMS.max_rotation_deg)
    assert yaw_of(c.target().quat) == pytest.approx(PARAMS.max_rotation_deg, abs=0.1)


def test_execute_refuses_long_segments() -> None:
    box, c = toolbox()
    far = (0.4, 0.4, 0.75)  # a workspace corner, 0.69 m from the toy's start
    for _ in range(200):
        if box.get("set_target").call(dict(zip("xyz", far, strict=True))).data["remaining_m"] < 1e-6:
            break
    seg = box.get("get_state").call({}).data["segment_m"]
    if seg <= PARAMS.max_segment_m:
        pytest.skip("max_segment_m exceeds the toy workspace")
    res = box.get("execute").call({})
    assert res.is_error and "refused" in res.text and c.executes == 0


def test_execute_counts_and_stops_at_the_limit() -> None:
    box, _ = toolbox()
    for i in range(PARAMS.max_executes):
        r = box.get("execute").call({})
        assert not r.is_error, r.text
        assert r.data["executes"] == i + 1
    assert box.get("execute").call({}).is_error


def test_execute_reports_feedback() -> None:
    box, _ = toolbox()
    box.get("move_target").call({"dz": -0.02})
    res = box.get("execute").call({})
    assert not res.is_error
    for word in ("reached", "residual", "holding", "opening"):
        assert word in res.text
    assert res.data["reached"] is True and res.data["holding"] is None
    assert bool(res.images) == PARAMS.screenshot_after_execute


def test_locate_estimates_the_object() -> None:
    box, c = toolbox()
    res = box.get("locate").call({"object": "cube"})
    assert not res.is_error
    center = res.data["center"]
    true = c.boxes["cube"].center
    assert all(abs(a - b) < 0.02 for a, b in zip(center, true, strict=True))
    assert 0.6 * 0.04 < res.data["extent"][2] < 0.045  # trimming stray points shrinks it
    assert res.data["bottom_z"] < true[2] < res.data["top_z"]
    bad = box.get("locate").call({"object": "sphere"})
    assert bad.is_error and "cube" in bad.text


def test_screenshot_and_lists() -> None:
    box, _ = toolbox()
    shot = box.get("screenshot").call({})
    assert shot.images and shot.images[0].data.startswith(b"\x89PNG")
    assert box.get("screenshot").call({"view": "nope"}).is_error
    assert box.get("list_objects").call({}).data["objects"] == ["cube"]


def test_pick_with_the_tools_in_the_toy_world() -> None:
    """A hand-driven pick through the tools (not the guide's numbers): the tools work together."""
    box, c = toolbox()
    cube = c.boxes["cube"].center.copy()

    def go(x: float, y: float, z: float) -> Any:
        """Stage and execute (x, y, z) in segments execute accepts."""
        goal = np.array([x, y, z])
        res = None
        for _ in range(100):
            here = np.array(c.robot_pose().pos)
            gap = goal - here
            dist = float(np.linalg.norm(gap))
            step = here + gap * min(1.0, 0.9 * PARAMS.max_segment_m / max(dist, 1e-9))
            for _ in range(100):
                r = box.get("set_target").call(dict(zip("xyz", map(float, step), strict=True)))
                if r.data["remaining_m"] < 1e-6:
                    break
            res = box.get("execute").call({})
            if dist <= 0.9 * PARAMS.max_segment_m or res.is_error:
                break
        return res

    box.get("gripper").call({"action": "open"})
    assert not go(cube[0], cube[1], cube[2] + 0.1).is_error
    go(cube[0], cube[1], cube[2])
    g = box.get("gripper").call({"action": "close"})
    if PARAMS.gripper_settle_steps > 0:
        assert g.data["holding"] == "cube"
    else:  # the gripper acts during the next execute, as its result says
        assert "next execute" in g.text
        box.get("execute").call({})
    lift = go(cube[0], cube[1], cube[2] + 0.1)
    assert lift.data["holding"] == "cube" and c.lifted("cube")
    assert "holding: cube" in box.get("get_state").call({}).text
    end = box.get("end_episode").call({"summary": "lifted"})
    assert end.done and not end.is_error
    assert c.boxes["cube"].bottom > TABLE_Z + 0.04

"""The pybullet simulator plugin against real pybullet physics and rendering."""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
import textwrap
from collections.abc import Iterator

import numpy as np
import pytest
from hevo.core import Case, HevoError
from hevo.plugins.simulators.pybullet import TASKS, PybulletScene, PybulletSimulator
from hevo.testing.contracts import SimulatorContract
from pydantic import ValidationError

pytest.importorskip("pybullet", reason="pybullet is not installed: pip install 'hevo[pybullet]'")

ALL_TASKS = ["lift", "stack", "tray"]


def up(dz: float) -> np.ndarray:
    return np.array([0.0, 0.0, dz])


def digest(scene: PybulletScene) -> str:
    return hashlib.sha256(scene.state().tobytes()).hexdigest()


@pytest.fixture(scope="module")
def sim() -> Iterator[PybulletSimulator]:
    s = PybulletSimulator()
    yield s
    s.close()


def goto(scene: PybulletScene, goal: np.ndarray, grip: float, limit: int = 200) -> None:
    """A scripted P-controller over Scene.apply (3 cm per step at most)."""
    for _ in range(limit):
        err = np.asarray(goal) - np.asarray(scene.eef_pose().pos)
        dist = float(np.linalg.norm(err))
        if dist < 0.004:
            return
        scene.apply(err if dist < 0.03 else err / dist * 0.03, (0.0, 0.0, 0.0), grip)


def hold(scene: PybulletScene, grip: float, steps: int = 15) -> None:
    for _ in range(steps):
        scene.apply((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), grip)


def pick(scene: PybulletScene, obj: str) -> np.ndarray:
    """Descend on ``obj`` (privileged position: the test's script, not a harness), close."""
    c = np.asarray(scene.object_position(obj))
    goto(scene, c + up(0.08), -1.0)
    goto(scene, c, -1.0)
    hold(scene, 1.0)
    return c


# ------------------------------------------------------------------ cheap


def test_registration_imports_nothing_heavy() -> None:
    code = ("import sys\nfrom hevo.plugins.simulators import pybullet as m\n"
            "m.PybulletSimulator.task_names(m.PybulletSimulator.Config())\n"
            "print([x for x in ('pybullet', 'numpy') if x in sys.modules])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_task_names_config_and_errors() -> None:
    assert PybulletSimulator.task_names(PybulletSimulator.Config()) == ALL_TASKS
    assert set(TASKS) == set(ALL_TASKS)
    assert PybulletSimulator.task_names(PybulletSimulator.Config(tasks=["tray"])) == ["tray"]
    with pytest.raises(ValidationError):
        PybulletSimulator.Config(taks=["lift"])  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        PybulletSimulator.Config(tasks=["lift", "lift"])
    for name, f in PybulletSimulator.Config.model_fields.items():
        assert f.description, f"field {name} has no description"
    with pytest.raises(HevoError, match="Did you mean 'stack'"):
        PybulletSimulator().open(Case(task="stak", seed=0))


# ------------------------------------------------------------------ real physics


@pytest.mark.slow
class TestContract(SimulatorContract):
    heavy_modules = ("pybullet", "numpy")

    @pytest.fixture
    def simulator(self, sim: PybulletSimulator) -> PybulletSimulator:
        return sim


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL_TASKS)
def test_case_fixes_the_start(sim: PybulletSimulator, task: str) -> None:
    a = digest(sim.open(Case(task=task, seed=3)))
    b = digest(sim.open(Case(task=task, seed=3)))
    c = digest(sim.open(Case(task=task, seed=4)))
    assert a == b, "the same case must give a bit-identical start in a reused client"
    assert a != c, "another seed must give another start"


@pytest.mark.slow
def test_same_case_same_start_in_a_fresh_process(sim: PybulletSimulator) -> None:
    code = textwrap.dedent("""
        import hashlib
        from hevo.core import Case
        from hevo.plugins.simulators.pybullet import PybulletSimulator
        s = PybulletSimulator().open(Case(task="stack", seed=7))
        print(hashlib.sha256(s.state().tobytes()).hexdigest())
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == digest(sim.open(Case(task="stack", seed=7)))


@pytest.mark.slow
def test_task_info_and_start(sim: PybulletSimulator) -> None:
    s = sim.open(Case(task="tray", seed=0))
    assert s.info.name == "tray"
    assert s.info.instruction == "Put the red cube into the tray."
    assert s.info.objects == ("cube", "tray")
    assert s.gripper_opening() > 0.95
    pose = s.eef_pose()
    assert pose.pos == pytest.approx((-0.1, 0.0, 1.0), abs=0.04)
    # pointing down, like robosuite's Panda: the tool's z axis is the world's -z
    _, x, y, _ = pose.quat
    assert 2 * (x * x + y * y) - 1 == pytest.approx(1.0, abs=0.05)
    lo, hi = s.workspace()
    for name in s.info.objects:
        p = s.object_position(name)
        assert all(a <= v <= b for v, a, b in zip(p, lo, hi, strict=True)), name
    assert not s.success() and s.contacts() == [] and s.held_object() is None


@pytest.mark.slow
def test_render_conventions(sim: PybulletSimulator) -> None:
    """Depth, segmentation, intrinsics and camera-to-world extrinsics (OpenCV) agree: the cube's
    pixels back-project onto the cube."""
    s = sim.open(Case(task="lift", seed=1))
    cube = np.asarray(s.object_position("cube"))
    for cam in ("agentview", "frontview", "birdview"):
        f = s.render(cam, 160, 120)
        assert f.rgb.shape == (120, 160, 3) and f.rgb.dtype == np.uint8
        assert f.labels == {1: "cube"}
        v, u = np.nonzero(f.segmentation == 1)
        assert len(u) > 5, f"{cam} does not see the cube"
        z = f.depth[v, u].astype(float)
        k = f.intrinsics
        cam_pts = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z], 1)
        world = cam_pts @ f.extrinsics[:3, :3].T + f.extrinsics[:3, 3]
        assert np.abs(world - cube).max() < 0.04, cam  # within the cube (half 2 cm) + a pixel
    rgb_only = s.render("agentview", 64, 48, depth=False)
    assert rgb_only.depth is None and rgb_only.segmentation is None
    with pytest.raises(ValueError, match="unknown camera"):
        s.render("nocam", 64, 48)


@pytest.mark.slow
def test_apply_moves_in_world_metres(sim: PybulletSimulator) -> None:
    s = sim.open(Case(task="lift", seed=0))
    start = np.asarray(s.eef_pose().pos)
    for _ in range(10):
        s.apply((0.0, 0.01, 0.0), (0.0, 0.0, 0.0), -1.0)
    hold(s, -1.0, 5)
    moved = np.asarray(s.eef_pose().pos) - start
    assert moved[1] == pytest.approx(0.1, abs=0.01)
    assert abs(moved[0]) < 0.01 and abs(moved[2]) < 0.01
    q0 = np.asarray(s.eef_pose().quat)
    for _ in range(6):
        s.apply((0.0, 0.0, 0.0), (0.0, 0.0, math.radians(5)), -1.0)  # yaw about world +z
    q1 = np.asarray(s.eef_pose().quat)
    w0, v0 = q0[0], -q0[1:]  # relative rotation q1 * q0^-1, in the world frame
    w1, v1 = q1[0], q1[1:]
    w = w1 * w0 - v1 @ v0
    v = w1 * v0 + w0 * v1 + np.cross(v1, v0)
    if w < 0:
        w, v = -w, -v
    angle = math.degrees(2 * math.atan2(float(np.linalg.norm(v)), float(w)))
    assert v[2] / np.linalg.norm(v) > 0.9 and 15.0 < angle < 35.0  # 30 deg asked


@pytest.mark.slow
def test_scripted_lift_succeeds(sim: PybulletSimulator) -> None:
    s = sim.open(Case(task="lift", seed=2))
    assert not s.success()
    c = pick(s, "cube")
    assert s.held_object() == "cube" and "cube" in s.contacts()
    assert 0.3 < s.gripper_opening() < 0.7  # closed on a 4 cm cube
    goto(s, c + up(0.12), 1.0)
    assert s.held_object() == "cube"
    assert s.success()
    hold(s, -1.0, 40)  # dropped: back on the table
    assert not s.success() and s.held_object() is None


@pytest.mark.slow
def test_scripted_tray_place_succeeds(sim: PybulletSimulator) -> None:
    s = sim.open(Case(task="tray", seed=1))
    pick(s, "cube")
    t = np.asarray(s.object_position("tray"))
    goto(s, np.asarray(s.eef_pose().pos) + up(0.1), 1.0)
    goto(s, t + up(0.12), 1.0)
    goto(s, t + up(0.035), 1.0)
    assert not s.success(), "still held: not placed yet"
    hold(s, -1.0)
    goto(s, t + up(0.12), -1.0)
    assert s.success()


@pytest.mark.slow
def test_stack_detector(sim: PybulletSimulator) -> None:
    """Privileged placement (tests only): cubeA resting on cubeB counts, beside it does not."""
    s = sim.open(Case(task="stack", seed=0))
    assert not s.success()
    p = s._p
    a = s._bodies["cubeA"]
    bx, by, bz = s.object_position("cubeB")
    p.resetBasePositionAndOrientation(a, [bx + 0.2, by, bz + 0.2], [0, 0, 0, 1],
                                      physicsClientId=s._c)
    hold(s, -1.0, 20)
    assert not s.success()
    p.resetBasePositionAndOrientation(a, [bx, by, bz + 0.046], [0, 0, 0, 1], physicsClientId=s._c)
    hold(s, -1.0, 20)
    assert s.success()


@pytest.mark.slow
def test_old_scene_refuses_after_the_next_case(sim: PybulletSimulator) -> None:
    old = sim.open(Case(task="lift", seed=0))
    sim.open(Case(task="lift", seed=1))
    with pytest.raises(RuntimeError, match="closed"):
        old.eef_pose()

"""The robosuite simulator plugin against real robosuite and real physics."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import textwrap
from collections.abc import Iterator

import numpy as np
import pytest
from hevo.core import Case, HevoError
from hevo.plugins.simulators.robosuite import TASKS, RobosuiteScene, RobosuiteSimulator
from hevo.testing import SimulatorContract
from pydantic import ValidationError

ALL_TASKS = ["lift", "stack", "square", "can", "door"]


def start_state(scene: RobosuiteScene) -> dict[str, list[float]]:
    """Initial robot joints and object poses: what a case must fix."""
    out = {"qpos": scene.state().tolist()}
    for name in scene.info.objects:
        pose = scene.object_pose(name)
        out[name] = [*pose.pos, *pose.quat]
    return out


def digest(scene: RobosuiteScene) -> str:
    return hashlib.sha256(scene.state().tobytes()).hexdigest()


@pytest.fixture(scope="module")
def sim() -> Iterator[RobosuiteSimulator]:
    s = RobosuiteSimulator()
    yield s
    s.close()


@pytest.mark.slow
class TestRobosuiteContract(SimulatorContract):
    """hevo's public simulator contract, on the shared environments."""

    heavy_modules = ("robosuite", "mujoco", "cv2")

    @pytest.fixture
    def simulator(self, sim: RobosuiteSimulator) -> RobosuiteSimulator:
        return sim


@pytest.mark.slow
class TestRobosuiteContractDoor(TestRobosuiteContract):
    @pytest.fixture
    def task(self) -> str:
        return "door"


# ------------------------------------------------------------------ cheap (no robosuite)


def test_registration_imports_nothing_heavy() -> None:
    code = (
        "import sys, hevo.plugins.builtin\n"
        "from hevo.plugins.simulators import robosuite\n"
        "from hevo.plugins.interfaces import camera\n"
        "print([m for m in ('robosuite', 'mujoco', 'cv2', 'numpy') if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


def test_task_names_is_static_and_follows_config() -> None:
    assert RobosuiteSimulator.task_names(RobosuiteSimulator.Config()) == ALL_TASKS
    cfg = RobosuiteSimulator.Config(tasks=["lift", "can"])
    assert RobosuiteSimulator.task_names(cfg) == ["lift", "can"]
    assert set(TASKS) == set(ALL_TASKS)


def test_config_is_strict_and_bounded() -> None:
    with pytest.raises(ValidationError):
        RobosuiteSimulator.Config(control_frq=20)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        RobosuiteSimulator.Config(control_freq=1)
    with pytest.raises(ValidationError):
        RobosuiteSimulator.Config(tasks=["lift", "lift"])
    with pytest.raises(ValidationError):
        RobosuiteSimulator.Config(tasks=["lfit"])
    for name, f in RobosuiteSimulator.Config.model_fields.items():
        assert f.description, f"field {name} has no description"


def test_unknown_task_suggests_the_closest() -> None:
    with pytest.raises(HevoError, match="Did you mean 'lift'"):
        RobosuiteSimulator().open(Case(task="lfit", seed=0))
    sim = RobosuiteSimulator(RobosuiteSimulator.Config(tasks=["lift"]))
    with pytest.raises(HevoError, match="Available: lift"):
        sim.open(Case(task="stack", seed=0))


# ------------------------------------------------------------------ real physics


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL_TASKS)
def test_case_fixes_the_start(sim: RobosuiteSimulator, task: str) -> None:
    scene = sim.open(Case(task=task, seed=3))
    assert not scene.success()  # no task is solved at the start
    a = start_state(scene)
    b = start_state(sim.open(Case(task=task, seed=4)))
    again = start_state(sim.open(Case(task=task, seed=3)))
    assert a == again  # reused env, re-seeded: bit-identical
    assert a != b
    moved = [n for n in TASKS[task].objects if a[n] != b[n]] + (
        ["robot"] if a["qpos"][:7] != b["qpos"][:7] else [])
    assert moved, "a different seed should move something"
    fresh = RobosuiteSimulator()
    try:
        assert start_state(fresh.open(Case(task=task, seed=3))) == a  # fresh env, same start
    finally:
        fresh.close()


@pytest.mark.slow
def test_reused_env_replays_bit_identically(sim: RobosuiteSimulator) -> None:
    actions = np.random.default_rng(0).uniform(-0.01, 0.01, (15, 6))

    def run(scene: RobosuiteScene) -> np.ndarray:
        for i, a in enumerate(actions):
            scene.apply(a[:3], a[3:] * 5, 1.0 if i > 7 else -1.0)
        return scene.state()

    first = run(sim.open(Case(task="stack", seed=11)))
    sim.open(Case(task="stack", seed=12)).apply([0.01, 0, 0], [0, 0, 0], 1.0)
    second = run(sim.open(Case(task="stack", seed=11)))
    assert np.array_equal(first, second)


@pytest.mark.slow
def test_same_case_same_start_in_a_fresh_process(sim: RobosuiteSimulator) -> None:
    code = textwrap.dedent("""
        import hashlib, json
        from hevo.core import Case
        from hevo.plugins.simulators.robosuite import RobosuiteSimulator
        sim = RobosuiteSimulator()
        out = {t: hashlib.sha256(sim.open(Case(task=t, seed=5)).state().tobytes()).hexdigest()
               for t in ("lift", "can")}
        print(json.dumps(out))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=300)
    child = json.loads(out.stdout.strip().splitlines()[-1])
    for task in ("lift", "can"):
        assert child[task] == digest(sim.open(Case(task=task, seed=5)))


@pytest.mark.slow
def test_task_info(sim: RobosuiteSimulator) -> None:
    scene = sim.open(Case(task="stack", seed=0))
    assert scene.info.name == "stack"
    assert scene.info.objects == ("cubeA", "cubeB")
    assert "red cube" in scene.info.instruction and "green cube" in scene.info.instruction
    assert scene.control_dt == pytest.approx(0.05)
    assert scene.cameras() == list(RobosuiteSimulator.Config().cameras)
    lo, hi = scene.workspace()
    assert all(a < b for a, b in zip(lo, hi, strict=True))
    assert lo[2] == pytest.approx(0.8)  # the table top


@pytest.mark.slow
def test_render_frame_conventions(sim: RobosuiteSimulator) -> None:
    scene = sim.open(Case(task="lift", seed=2))
    frame = scene.render("agentview", 320, 240, depth=True)
    assert frame.rgb.shape == (240, 320, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth is not None and frame.depth.shape == (240, 320)
    assert frame.segmentation is not None and frame.labels == {1: "cube"}
    # project the cube's centre with the frame's matrices (OpenCV, camera-to-world)
    cube = np.array(scene.object_pose("cube").pos)
    world_to_cam = np.linalg.inv(frame.extrinsics)
    pc = world_to_cam[:3, :3] @ cube + world_to_cam[:3, 3]
    assert pc[2] > 0  # in front of the camera: +z looks forward
    u, v = (frame.intrinsics @ (pc / pc[2]))[:2]
    iu, iv = round(u), round(v)
    assert frame.segmentation[iv, iu] == 1  # top row first: the cube is where it projects
    # metric depth: the visible face is a little nearer than the centre
    assert pc[2] - 0.04 < float(frame.depth[iv, iu]) < pc[2]
    # the robot is at the far end of the table: the top rows are further away than the bottom
    assert float(np.median(frame.depth[-10:])) < float(np.median(frame.depth[:10]))
    cam_pos = frame.extrinsics[:3, 3]
    assert np.allclose(cam_pos, [0.5, 0.0, 1.35], atol=1e-6)  # robosuite's agentview
    plain = scene.render("agentview", 64, 48, depth=False)
    assert plain.depth is None and plain.segmentation is None and plain.rgb.shape == (48, 64, 3)
    with pytest.raises(ValueError, match="cameras: agentview"):
        scene.render("sideview", 64, 48)
    with pytest.raises(ValueError, match="outside"):
        scene.render("agentview", 5000, 48)


@pytest.mark.slow
def test_apply_takes_world_frame_metres(sim: RobosuiteSimulator) -> None:
    scene = sim.open(Case(task="lift", seed=0))
    start = np.array(scene.eef_pose().pos)
    for _ in range(15):
        scene.apply([0.01, 0.0, 0.0], [0, 0, 0], -1.0)
    moved = np.array(scene.eef_pose().pos) - start
    # the OSC goal runs dpos ahead; the arm follows at ~0.3 dpos per step once up to speed
    assert moved[0] > 0.02 and abs(moved[1]) < 0.2 * moved[0] and abs(moved[2]) < 0.2 * moved[0]
    start = np.array(scene.eef_pose().pos)
    for _ in range(15):
        scene.apply([0.0, -0.01, 0.01], [0, 0, 0], -1.0)
    moved = np.array(scene.eef_pose().pos) - start
    assert moved[1] < -0.02 and moved[2] > 0.02 and abs(moved[0]) < 0.2 * moved[2]
    assert scene.steps == 30
    with pytest.raises(ValueError, match="3 dpos"):
        scene.apply([0.0, 0.0], [0, 0, 0], 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        scene.apply([float("nan"), 0, 0], [0, 0, 0], 0.0)


@pytest.mark.slow
def test_apply_rotation_is_world_axis_angle(sim: RobosuiteSimulator) -> None:
    scene = sim.open(Case(task="lift", seed=0))
    q0 = np.array(scene.eef_pose().quat)
    for _ in range(10):
        scene.apply([0, 0, 0], [0, 0, 0.05], -1.0)  # yaw about world +z
    q1 = np.array(scene.eef_pose().quat)
    # relative rotation q1 * q0^-1, in the world frame
    w0, v0 = q0[0], -q0[1:]
    w1, v1 = q1[0], q1[1:]
    w = w1 * w0 - v1 @ v0
    v = w1 * v0 + w0 * v1 + np.cross(v1, v0)
    axis = v / np.linalg.norm(v)
    angle = 2 * np.arctan2(np.linalg.norm(v), w)
    assert axis[2] > 0.9 and 0.05 < angle < 0.5  # the goal leads, the wrist follows


@pytest.mark.slow
def test_gripper_opening_and_detectors(sim: RobosuiteSimulator) -> None:
    scene = sim.open(Case(task="lift", seed=0))
    assert scene.gripper_opening() > 0.95  # opened while the objects settled at open
    assert scene.steps == 0
    for _ in range(15):
        scene.apply([0, 0, 0], [0, 0, 0], 1.0)
    assert scene.gripper_opening() < 0.05
    assert scene.contacts() == [] and scene.held_object() is None
    assert scene.success() is False  # doing nothing does not lift the cube


@pytest.mark.slow
def test_objects_rest_at_open(sim: RobosuiteSimulator) -> None:
    scene = sim.open(Case(task="square", seed=0))  # the nut is dropped from 6 cm
    env = scene._env
    nut = env.nuts[env.nut_id]
    jnt = env.sim.model._model.joint(nut.joints[0])
    vel = scene._d.qvel[int(jnt.dofadr[0]):int(jnt.dofadr[0]) + 6]
    assert np.abs(vel).max() < 0.05
    assert scene.object_pose("nut").pos[2] < 0.84  # on the table (top at 0.82)


@pytest.mark.slow
def test_horizon_freezes_the_world() -> None:
    sim = RobosuiteSimulator(RobosuiteSimulator.Config(horizon=3, tasks=["lift"]))
    try:
        scene = sim.open(Case(task="lift", seed=0))
        for _ in range(3):
            scene.apply([0, 0, 0.01], [0, 0, 0], -1.0)
        frozen = scene.state()
        assert scene.steps_left == 0
        scene.apply([0, 0, 0.01], [0, 0, 0], -1.0)
        assert np.array_equal(scene.state(), frozen) and scene.steps == 3
    finally:
        sim.close()


@pytest.mark.slow
def test_old_scene_refuses_after_the_next_case(sim: RobosuiteSimulator) -> None:
    old = sim.open(Case(task="lift", seed=0))
    sim.open(Case(task="lift", seed=1))
    with pytest.raises(RuntimeError, match="reset for another case"):
        old.eef_pose()


@pytest.mark.slow
def test_missing_camera_is_a_clear_error() -> None:
    sim = RobosuiteSimulator(RobosuiteSimulator.Config(cameras=("sideview",), tasks=["can"]))
    try:
        with pytest.raises(HevoError, match=r"no camera 'sideview'.*agentview"):
            sim.open(Case(task="can", seed=0))
    finally:
        sim.close()

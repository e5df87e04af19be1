"""The camera interface over the real robosuite simulator."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from hevo.core import Case, Controls, Frame, HevoError, Pose
from hevo.plugins.interfaces.camera import CameraControls, CameraInterface
from hevo.plugins.simulators.robosuite import RobosuiteScene, RobosuiteSimulator
from hevo.testing import InterfaceContract
from pydantic import ValidationError

pytestmark = pytest.mark.slow  # everything below runs real physics, except the config tests

MAGENTA_MIN = (200, 0, 200)
MAGENTA_MAX = (255, 80, 255)


def topdown(yaw: float = 0.0) -> tuple[float, float, float, float]:
    """Gripper pointing straight down, fingers along world +y turned by ``yaw`` about +z:
    qz(yaw) * (0, r, r, 0) with r = sqrt(1/2)."""
    c, s, r = math.cos(yaw / 2), math.sin(yaw / 2), math.sqrt(0.5)
    return (0.0, r * (c - s), r * (c + s), 0.0)


def decode(data: bytes) -> np.ndarray:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(bgr[:, :, ::-1])


def magenta(img: np.ndarray) -> np.ndarray:
    lo, hi = np.array(MAGENTA_MIN), np.array(MAGENTA_MAX)
    mask = np.all((img >= lo) & (img <= hi), axis=2)
    mask[:45, :130] = False  # the legend
    return mask


def project(frame: Frame, point: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    w2c = np.linalg.inv(frame.extrinsics)
    pc = w2c[:3, :3] @ np.asarray(point, float) + w2c[:3, 3]
    return (frame.intrinsics @ (pc / pc[2]))[:2]


def near(mask: np.ndarray, uv: np.ndarray, radius: float) -> int:
    v, u = np.nonzero(mask)
    return int(np.sum(np.hypot(u - uv[0], v - uv[1]) <= radius))


@pytest.fixture(scope="module")
def sim() -> Iterator[RobosuiteSimulator]:
    s = RobosuiteSimulator()
    yield s
    s.close()


class Opened:
    def __init__(self, sim: RobosuiteSimulator, task: str, seed: int, **config: Any) -> None:
        self.scene: RobosuiteScene = sim.open(Case(task=task, seed=seed))
        self.controls: CameraControls = CameraInterface(CameraInterface.Config(**config)).open(
            self.scene)
        self.events: list[tuple[str, dict[str, Any]]] = []
        self.controls.listener = lambda kind, data: self.events.append((kind, data))


@pytest.fixture
def lift(sim: RobosuiteSimulator) -> Opened:
    return Opened(sim, "lift", 1)


class TestCameraContract(InterfaceContract):
    """hevo's public interface contract, on a lift scene."""

    @pytest.fixture
    def simulator(self, sim: RobosuiteSimulator) -> RobosuiteSimulator:
        return sim

    @pytest.fixture
    def interface(self) -> CameraInterface:
        return CameraInterface()


# ------------------------------------------------------------------ config (cheap)


@pytest.mark.parametrize("bad", [
    {"default_view": "sideview"},
    {"views": ["agentview", "agentview"]},
    {"gain": 0.0},
    {"image_format": "gif"},
    {"colour": "red"},
    {"width": 1500},
])
def test_config_rejects(bad: dict[str, Any]) -> None:
    with pytest.raises(ValidationError):
        CameraInterface.Config(**bad)


def test_config_fields_are_described() -> None:
    for name, f in CameraInterface.Config.model_fields.items():
        assert f.description, f"field {name} has no description"


# ------------------------------------------------------------------ basics


def test_open_shape(lift: Opened) -> None:
    c = lift.controls
    assert isinstance(c, Controls)
    assert c.views() == ["agentview", "frontview", "birdview"]
    assert c.objects() == ["cube"]
    assert c.instruction == "Lift the red cube off the table."
    start = lift.scene.eef_pose()
    assert c.target().pos == start.pos  # the target starts on the real gripper
    assert c.robot_pose().pos == start.pos


def test_open_rejects_views_the_scene_lacks(sim: RobosuiteSimulator) -> None:
    scene = sim.open(Case(task="lift", seed=0))
    itf = CameraInterface(CameraInterface.Config(views=["sideview"], default_view="sideview"))
    with pytest.raises(HevoError, match=r"sideview.*its cameras: agentview"):
        itf.open(scene)


def test_screenshot_png_and_frames_kept(sim: RobosuiteSimulator) -> None:
    o = Opened(sim, "lift", 1, keep_frames=2)
    c = o.controls
    shots = [c.screenshot(), c.screenshot("birdview", 128, 96), c.screenshot("frontview")]
    assert all(s.format == "png" and s.data[:8] == b"\x89PNG\r\n\x1a\n" for s in shots)
    assert decode(shots[0].data).shape == (384, 512, 3)
    assert decode(shots[1].data).shape == (96, 128, 3)
    names = [n for n, _ in c.frames()]
    assert names == ["0002_birdview.png", "0003_frontview.png"]
    with pytest.raises(ValueError, match="views: agentview, frontview, birdview"):
        c.screenshot("sideview")
    with pytest.raises(ValueError, match="outside"):
        c.screenshot(width=4000)
    jpeg = Opened(sim, "lift", 1, image_format="jpeg").controls.screenshot()
    assert jpeg.format == "jpeg" and jpeg.data[:2] == b"\xff\xd8"


def test_target_gripper_drawn_where_it_projects(lift: Opened) -> None:
    c, scene = lift.controls, lift.scene
    frame = scene.render("agentview", 512, 384, depth=False)
    start = c.target().pos
    first = (start[0] + 0.05, start[1] - 0.05, start[2] - 0.08)
    second = (first[0], first[1] + 0.12, first[2])
    c.set_target(Pose(pos=first, quat=topdown(0.0)))
    mask1 = magenta(decode(c.screenshot().data))
    uv1 = project(frame, first)
    assert near(mask1, uv1, 12) >= 15
    c.set_target(Pose(pos=second, quat=topdown(0.0)))
    mask2 = magenta(decode(c.screenshot().data))
    uv2 = project(frame, second)
    assert np.linalg.norm(uv2 - uv1) > 30  # a real move on the image
    assert near(mask2, uv2, 12) >= 15
    assert near(mask2, uv1, 6) == 0  # nothing left where the target was
    # the fingers follow the target's orientation: yaw 0 spreads them along y, yaw 90 along x
    for yaw, finger_axis in ((0.0, (0.0, 1.0, 0.0)), (math.pi / 2, (-1.0, 0.0, 0.0))):
        c.set_target(Pose(pos=first, quat=topdown(yaw)))
        mask = magenta(decode(c.screenshot().data))
        for side in (-1, 1):
            tip = np.array(first) + side * 0.04 * np.array(finger_axis) + (0, 0, -0.012)
            assert near(mask, project(frame, tip), 6) > 0, (yaw, side)


def test_screenshots_do_not_disturb_physics(sim: RobosuiteSimulator) -> None:
    def run(shoot: bool) -> np.ndarray:
        o = Opened(sim, "stack", 6)
        p = o.controls.robot_pose().pos
        for k in range(3):
            o.controls.set_target(Pose(pos=(p[0] + 0.03 * k, p[1], p[2] - 0.03 * k)))
            o.controls.execute(max_steps=20)
            if shoot:
                o.controls.screenshot()
                o.controls.point_cloud(1000)
        return o.scene.state()

    assert np.array_equal(run(False), run(True))


def test_set_target_clips_and_reports(lift: Opened) -> None:
    c = lift.controls
    lo, hi = lift.scene.workspace()
    placed = c.set_target(Pose(pos=(2.0, -3.0, 1.0), quat=(2.0, 0.0, 0.0, 0.0)))
    assert placed.pos == (hi[0], lo[1], 1.0)
    assert placed.quat == (1.0, 0.0, 0.0, 0.0)  # normalised
    assert c.target() == placed
    inside = c.set_target(Pose(pos=(0.0, 0.0, 1.0)))
    c.set_gripper(True)
    assert lift.events == [
        ("target", {"pose": placed.to_dict(), "clipped": True}),
        ("target", {"pose": inside.to_dict(), "clipped": False}),
        ("gripper", {"close": True}),
    ]
    with pytest.raises(ValueError, match="quaternion"):
        c.set_target(Pose(pos=(0.0, 0.0, 1.0), quat=(0.0, 0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="finite"):
        c.set_target(Pose(pos=(float("nan"), 0.0, 1.0)))


# ------------------------------------------------------------------ execute


def test_execute_reaches_a_reachable_target(lift: Opened) -> None:
    c = lift.controls
    p = c.robot_pose()
    goal = (p.pos[0] + 0.06, p.pos[1] + 0.05, p.pos[2] - 0.06)
    c.set_target(Pose(pos=goal, quat=topdown(0.3)))
    fb = c.execute(tolerance_m=0.005)
    assert fb.reached and not fb.blocked
    assert fb.residual_m <= 0.005 and fb.residual_deg <= 3.0
    assert 5 < fb.steps < 200
    assert math.dist(fb.pose.pos, goal) <= 0.005
    assert fb.contacts == () and fb.holding is None and fb.gripper_opening > 0.9
    assert lift.events[-1] == ("execute", fb.to_dict())


def test_execute_through_waypoints(lift: Opened) -> None:
    c = lift.controls
    p = c.robot_pose().pos
    q = topdown(0.0)
    wps = [Pose(pos=(p[0] + 0.08, p[1], p[2]), quat=q),
           Pose(pos=(p[0] + 0.08, p[1] + 0.08, p[2]), quat=q),
           Pose(pos=(p[0] + 0.08, p[1] + 0.08, p[2] + 0.05), quat=q)]
    fb = c.execute(wps, max_steps=300, tolerance_m=0.008)
    assert fb.reached and math.dist(fb.pose.pos, wps[-1].pos) <= 0.008
    assert c.target() == wps[-1]  # the target follows to the last waypoint


def test_execute_reports_unreachable_and_blocked(lift: Opened) -> None:
    c = lift.controls
    lo, hi = lift.scene.workspace()
    # clipped into the workspace, then out of the arm's reach at the table's far corner
    placed = c.set_target(Pose(pos=(1.5, 1.5, 0.82), quat=topdown(0.0)))
    assert lift.events[-1][1]["clipped"] is True
    assert placed.pos[:2] == (hi[0], hi[1])
    fb = c.execute(max_steps=150)
    assert not fb.reached and fb.residual_m > 0.05
    assert fb.blocked or fb.steps == 150
    # into the table: the fingers hit the top and the arm stops making progress
    p = lift.scene.object_pose("cube").pos
    c.set_target(Pose(pos=(p[0] + 0.15, p[1] - 0.15, 0.95), quat=topdown(0.0)))
    assert c.execute(max_steps=200).reached
    c.set_target(Pose(pos=(p[0] + 0.15, p[1] - 0.15, lo[2]), quat=topdown(0.0)))
    fb = c.execute(max_steps=200, tolerance_m=0.002)
    assert fb.blocked and not fb.reached and fb.steps < 200
    assert fb.pose.pos[2] > lo[2] + 0.005


def test_execute_validates(lift: Opened) -> None:
    c = lift.controls
    with pytest.raises(ValueError, match="max_steps"):
        c.execute(max_steps=0)
    with pytest.raises(ValueError, match="tolerance_m"):
        c.execute(tolerance_m=0.0)
    with pytest.raises(ValueError, match="empty"):
        c.execute([])


# ------------------------------------------------------------------ perception


def test_object_points_land_on_the_object(lift: Opened) -> None:
    c, scene = lift.controls, lift.scene
    pts = c.object_points("cube")
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 100
    # ground truth, privileged: the cube's box geom
    env = scene._env
    m, d = env.sim.model._model, env.sim.data._data
    gid = m.geom("cube_g0").id
    local = (pts - d.geom_xpos[gid]) @ d.geom_xmat[gid].reshape(3, 3)
    outside = np.maximum(np.abs(local) - m.geom_size[gid], 0).max(axis=1)
    assert outside.max() < 0.004
    with pytest.raises(ValueError, match="objects: cube"):
        c.object_points("mug")


def test_point_cloud(lift: Opened) -> None:
    c = lift.controls
    xyz, rgb = c.point_cloud(max_points=5000)
    assert xyz.shape == (5000, 3) and rgb.shape == (5000, 3) and rgb.dtype == np.uint8
    lo, hi = lift.scene.workspace()
    m = CameraInterface.Config().cloud_margin_m
    assert np.all(xyz >= np.array(lo) - m - 1e-6) and np.all(xyz <= np.array(hi) + m + 1e-6)
    again = c.point_cloud(max_points=5000)
    assert np.array_equal(again[0], xyz) and np.array_equal(again[1], rgb)
    # the table top is in it, white
    top = np.abs(xyz[:, 2] - lo[2]) < 0.003
    assert top.sum() > 500 and np.median(rgb[top].astype(float)) > 180
    # red points of the cube are in the full cloud too
    xyz, rgb = c.point_cloud(max_points=10**6)
    r, g, b = (rgb[:, i].astype(int) for i in range(3))
    red = (r > 80) & (r > 2 * g) & (r > 2 * b)
    cube = np.array(lift.scene.object_pose("cube").pos)
    assert red.sum() > 100 and np.linalg.norm(xyz[red].mean(0) - cube) < 0.03


# ------------------------------------------------------------------ tasks through Controls


def grasp_and_lift(c: Controls, name: str, lift_by: float = 0.12) -> Any:
    """A perception-only scripted grasp: centre of the object's top face from object_points."""
    pts = c.object_points(name)
    top_z = float(pts[:, 2].max())
    top = pts[pts[:, 2] > top_z - 0.004]
    x, y = (float(v) for v in top[:, :2].mean(axis=0))
    grasp_z = top_z - 0.02
    q = topdown(0.0)
    c.set_gripper(False)
    c.set_target(Pose(pos=(x, y, grasp_z + 0.1), quat=q))
    assert c.execute().reached
    c.set_target(Pose(pos=(x, y, grasp_z), quat=q))
    assert c.execute().reached
    c.set_gripper(True)
    closed = c.execute()
    c.set_target(Pose(pos=(x, y, grasp_z + lift_by), quat=q))
    return closed, c.execute()


def test_lift_succeeds_by_grasp_and_lift(sim: RobosuiteSimulator) -> None:
    o = Opened(sim, "lift", 4)
    assert not o.scene.success()
    closed, lifted = grasp_and_lift(o.controls, "cube")
    assert "cube" in closed.contacts and closed.holding == "cube"
    assert 0.3 < closed.gripper_opening < 0.7  # stopped by a ~4 cm cube
    assert lifted.holding == "cube" and lifted.reached
    assert o.scene.success()
    assert [k for k, _ in o.events].count("gripper") == 2
    assert o.events[-1] == ("execute", lifted.to_dict())


def test_lift_fails_when_doing_nothing(sim: RobosuiteSimulator) -> None:
    o = Opened(sim, "lift", 4)
    fb = o.controls.execute(max_steps=40)
    assert fb.holding is None and not o.scene.success()


def test_stack_succeeds_through_controls(sim: RobosuiteSimulator) -> None:
    o = Opened(sim, "stack", 2)
    c = o.controls
    b_pts = c.object_points("cubeB")
    b_top = float(b_pts[:, 2].max())
    bx, by = (float(v) for v in b_pts[b_pts[:, 2] > b_top - 0.004][:, :2].mean(axis=0))
    closed, lifted = grasp_and_lift(c, "cubeA")
    assert closed.holding == "cubeA" and lifted.holding == "cubeA"
    q = topdown(0.0)
    c.set_target(Pose(pos=(bx, by, lifted.pose.pos[2]), quat=q))
    assert c.execute().holding == "cubeA"
    c.set_target(Pose(pos=(bx, by, b_top + 0.025), quat=q))  # cubeA's centre over cubeB's top
    c.execute()
    c.set_gripper(False)
    c.execute()
    c.set_target(Pose(pos=(bx, by, b_top + 0.12), quat=q))
    assert c.execute().holding is None
    assert o.scene.success()


def test_can_succeeds_through_controls(sim: RobosuiteSimulator) -> None:
    o = Opened(sim, "can", 0)
    c = o.controls
    goal = c.object_points("goal")
    gx, gy = (float(v) for v in goal[:, :2].mean(axis=0))
    closed, lifted = grasp_and_lift(c, "can", lift_by=0.1)
    assert closed.holding == "can"
    q = topdown(0.0)
    z = lifted.pose.pos[2]
    c.execute([Pose(pos=(gx, gy, z), quat=q), Pose(pos=(gx, gy, z - 0.05), quat=q)],
              max_steps=300)
    c.set_gripper(False)
    c.execute()
    c.set_target(Pose(pos=(gx - 0.1, gy - 0.1, z + 0.05), quat=q))  # move away: the detector
    c.execute(max_steps=300)  # wants the gripper clear of the can
    assert o.scene.success()

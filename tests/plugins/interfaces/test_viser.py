"""The viser interface in a real headless Chromium over real robosuite scenes: pixels, the
contract, viewers that cannot move the target, crash recovery, and a campaign that runs with it.

One simulator and one interface (one browser) serve the whole module, as in a worker."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("viser")
pytest.importorskip("playwright")
pytest.importorskip("robosuite")
pytest.importorskip("cv2")
if not Path("/usr/bin/chromium").exists():
    pytest.skip("Debian's chromium is not installed (/usr/bin/chromium); apt-get install -y "
                "chromium (CI does)", allow_module_level=True)

import cv2
from hevo.core import Case, Pose
from hevo.plugins.interfaces import _browser
from hevo.plugins.interfaces import _geometry as geo
from hevo.plugins.interfaces._viser_scene import CameraPose, presets
from hevo.plugins.interfaces.viser import ViserInterface
from hevo.testing import InterfaceContract

W, H = 640, 360
#: perception renders of a quarter of the default size: the tests' time goes into them
SMALL = {"cloud_width": 160, "cloud_height": 120}

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sim() -> Any:
    from hevo.plugins.simulators.robosuite import RobosuiteSimulator

    s = RobosuiteSimulator(RobosuiteSimulator.Config(tasks=("lift",)))
    yield s
    s.close()


@pytest.fixture(scope="module")
def iface() -> Any:
    i = ViserInterface(ViserInterface.Config(width=W, height=H, points=30000, control=SMALL))
    yield i
    i.close()
    assert _browser.shared() is None, "the last interface must close the browser"


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (this container's init reaps no orphans)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def decode(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, "not a picture"
    return img[:, :, ::-1]  # RGB


def magenta(img: np.ndarray) -> np.ndarray:
    """Pixels of the target gripper's colour (translucent magenta over anything)."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r - g > 50) & (b - g > 50)


def window(mask: np.ndarray, uv: np.ndarray, r: int) -> float:
    u, v = round(float(uv[0])), round(float(uv[1]))
    h, w = mask.shape
    sub = mask[max(0, v - r):min(h, v + r + 1), max(0, u - r):min(w, u + r + 1)]
    return float(sub.mean()) if sub.size else 0.0


def nearest(mask: np.ndarray, uv: np.ndarray) -> float:
    """Distance in pixels from ``uv`` to the nearest pixel of ``mask``."""
    v, u = np.nonzero(mask)
    return float(np.hypot(u - uv[0], v - uv[1]).min()) if len(u) else float("inf")


def client_camera(iface: ViserInterface) -> tuple[np.ndarray, np.ndarray, float]:
    """The camera the agent's page reports it used: rotation (OpenCV camera-to-world),
    position, vertical fov (radians)."""
    c = iface._server.get_clients()[iface._agent_id].camera
    return geo.quat_to_mat(c.wxyz), np.asarray(c.position, float), float(c.fov)


def project_with(rot: np.ndarray, pos: np.ndarray, fov: float, p: Any) -> np.ndarray:
    pc = (np.asarray(p, float) - pos) @ rot
    f = 0.5 * H / np.tan(fov / 2)
    return np.array([f * pc[0] / pc[2] + W / 2, f * pc[1] / pc[2] + H / 2])


def palm(pose: Pose) -> np.ndarray:
    """World position of the hand's palm centre (6.5 cm behind the tool centre point)."""
    return np.asarray(pose.pos) + geo.quat_to_mat(pose.quat) @ np.array([0.0, 0.0, -0.065])


# --------------------------------------------------------------------------- cheap checks


def test_config_is_strict_and_described() -> None:
    fields = ViserInterface.Config.model_fields
    assert all(f.description for f in fields.values()), [k for k, f in fields.items()
                                                         if not f.description]
    with pytest.raises(ValueError):
        ViserInterface.Config(widht=100)  # type: ignore[call-arg]
    with pytest.raises(ValueError):
        ViserInterface.Config(default_view="free:1,2:3")


def test_import_is_cheap() -> None:
    code = ("import sys, hevo.plugins.interfaces.viser as v; "
            "print(sorted(m for m in ('viser', 'playwright', 'robosuite', 'cv2') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


def test_presets_project_the_workspace_inside_the_picture() -> None:
    ws = ((-0.4, -0.4, 0.8), (0.4, 0.4, 1.25))
    corners = np.array([[x, y, 0.8] for x in (-0.4, 0.4) for y in (-0.4, 0.4)])
    for name, cam in presets(ws).items():
        uv, front = cam.project(corners, W, H)
        assert front.all(), name
        assert np.all(uv[:, 1] > -0.1 * H) and np.all(uv[:, 1] < 1.1 * H), (name, uv)
    with pytest.raises(ValueError):
        CameraPose((0, 0, 1), (0, 0, 0), up=(0, 0, 1))  # looking along up


# --------------------------------------------------------------------------- the contract


class TestViserContract(InterfaceContract):
    screenshot_size = (64, 48)

    @pytest.fixture
    def interface(self, iface: ViserInterface) -> ViserInterface:
        return iface

    @pytest.fixture
    def simulator(self, sim: Any) -> Any:
        return sim


# --------------------------------------------------------------------------- pixels


def test_point_cloud_is_drawn_where_the_objects_are(iface: ViserInterface, sim: Any) -> None:
    scene = sim.open(Case(task="lift", seed=3))
    c = iface.open(scene)
    try:
        img = decode(c.screenshot("top").data)
        assert img.shape == (H, W, 3)
        cam = c.camera_for("top")
        lo, hi = scene.workspace()
        box = np.array([[x, y, lo[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        uv, _ = cam.project(box, W, H)
        u0, v0 = np.clip(uv.min(0).astype(int), 0, [W, H])
        u1, v1 = np.clip(uv.max(0).astype(int), 0, [W, H])
        table = img[v0:v1, u0:u1]
        # white background everywhere but where the (light grey) table's points are drawn
        assert (np.abs(table.astype(int) - 255).sum(-1) > 12).mean() > 0.5
        cube = scene.object_position("cube")  # privileged ground truth
        cu, cv = cam.project([cube], W, H)[0][0]
        r, g, b = (img[int(cv) - 3:int(cv) + 4, int(cu) - 3:int(cu) + 4, i].astype(int)
                   for i in range(3))
        assert ((r - g > 60) & (r - b > 60)).mean() > 0.5, "the red cube's points are not drawn"
        assert (np.abs(img[:20, :20].astype(int) - 255).sum(-1) < 6).all(), \
            "viser's panels must be hidden (the corner shows the white background)"
    finally:
        c.close()


def test_target_appears_where_its_pose_projects_after_a_move(iface: ViserInterface,
                                                             sim: Any) -> None:
    scene = sim.open(Case(task="lift", seed=1))
    c = iface.open(scene)
    try:
        start = c.robot_pose()
        a = Pose((0.15, -0.2, 1.05), start.quat)
        b = Pose((-0.15, 0.2, 0.95), start.quat)
        c.set_target(a)
        img_a = magenta(decode(c.screenshot("oblique").data))
        rot, pos, fov = client_camera(iface)
        pa, pb = project_with(rot, pos, fov, palm(a)), project_with(rot, pos, fov, palm(b))
        # the page's own camera agrees with the preset hevo computed
        ours, _ = c.camera_for("oblique").project(np.array([palm(a)]), W, H)
        assert np.abs(ours[0] - pa).max() < 3.0, (ours, pa)
        assert window(img_a, pa, 6) > 0.3, "no target gripper at its pose"
        assert window(img_a, pb, 6) < 0.05
        c.set_target(b)
        img_b = magenta(decode(c.screenshot("oblique").data))
        assert window(img_b, pb, 6) > 0.3, "the moved target is not drawn at its new pose"
        assert window(img_b, pa, 6) < 0.05, "the old target pose is still drawn"
    finally:
        c.close()


def test_views_sizes_free_pose_and_unknown_view(iface: ViserInterface, sim: Any) -> None:
    scene = sim.open(Case(task="lift", seed=0))
    c = iface.open(scene)
    try:
        assert {"front", "top", "side", "oblique", "agentview"} <= set(c.views())
        im = c.screenshot("free:1.2,0.0,1.4:0,0,0.85:40", 200, 120)
        assert decode(im.data).shape == (120, 200, 3)
        again = c.screenshot("free:1.2,0.0,1.4:0,0,0.85:40", 200, 120)
        assert again.data == im.data and c.timings[-1].get("cached"), \
            "an unchanged scene and camera should not be drawn again"
        with pytest.raises(ValueError, match="unknown view"):
            c.screenshot("nowhere")
        with pytest.raises(ValueError):
            c.screenshot("front", 5000, 100)
    finally:
        c.close()


def test_execute_refreshes_the_cloud_and_moves_the_real_gripper(iface: ViserInterface,
                                                                 sim: Any) -> None:
    scene = sim.open(Case(task="lift", seed=2))
    c = iface.open(scene)
    try:
        before = decode(c.screenshot("front").data)
        p = c.robot_pose()
        c.set_target(Pose((p.pos[0] + 0.12, p.pos[1] - 0.1, p.pos[2] - 0.08), p.quat))
        fb = c.execute(max_steps=80)
        assert fb.steps > 0
        c.set_target(Pose((0.15, 0.15, 1.1), p.quat))  # away, so it hides nothing
        after = decode(c.screenshot("front").data)
        diff = np.abs(after.astype(int) - before.astype(int)).sum(-1) > 40
        assert diff.mean() > 0.01, "the arm moved but the picture did not change"
        r, g, b = (after[..., i].astype(int) for i in range(3))
        cyan = (g - r > 60) & (b - r > 60)  # the real gripper, shaded
        rot, pos, fov = client_camera(iface)
        assert nearest(cyan, project_with(rot, pos, fov, palm(fb.pose))) < 6.0, \
            "the real gripper (cyan) is not drawn at its pose"
    finally:
        c.close()


# --------------------------------------------------------------------------- drawing on demand


def page_stats(iface: ViserInterface) -> dict[str, int]:
    page = iface.agent_page()
    assert page is not None
    return dict(page.evaluate("() => Object.assign({}, window.__hevo.stats)"))


def test_one_frame_per_picture_and_none_between(iface: ViserInterface, sim: Any) -> None:
    scene = sim.open(Case(task="lift", seed=5))
    c = iface.open(scene)
    try:
        c.screenshot("oblique")
        p = c.robot_pose()
        s0 = page_stats(iface)
        c.set_target(Pose((p.pos[0] + 0.05, p.pos[1], p.pos[2]), p.quat))
        c.screenshot("oblique")
        s1 = page_stats(iface)
        assert s1["frames"] - s0["frames"] == 1, (s0, s1)
        # updates sent while nobody asks for a picture draw nothing
        for dx in (0.01, 0.02, 0.03):
            c.set_target(Pose((p.pos[0] + dx, p.pos[1], p.pos[2]), p.quat))
            c._sync()  # sent to the page now, as for a live viewer
        iface._page_ready()[0].wait_for_text(iface._token(), 0, 30)  # ... and committed
        assert page_stats(iface)["frames"] == s1["frames"]
        # a move redraws over the cached cloud layer; an execute and a camera change do not
        c.screenshot("oblique")
        s2 = page_stats(iface)
        assert s2["static"] == s1["static"] and s2["composed"] == s1["composed"] + 1
        c.screenshot("front")
        assert page_stats(iface)["static"] == s2["static"] + 1
    finally:
        c.close()


def test_the_layered_picture_is_the_full_draw(iface: ViserInterface, sim: Any,
                                              tmp_path: Path) -> None:
    """The cached cloud layer with the grippers drawn over it gives the pixels that drawing
    everything gives. On a failure the two pictures and their difference are kept in the
    test's tmp_path, and the message says where the differing pixels lie."""
    scene = sim.open(Case(task="lift", seed=6))
    c = iface.open(scene)
    try:
        p = c.robot_pose()
        c.screenshot("oblique")  # the cloud layer, cached
        c.set_target(Pose((p.pos[0] + 0.04, p.pos[1] - 0.06, p.pos[2] - 0.05), p.quat))
        layered = decode(c.screenshot("oblique").data)
        assert c.timings[-1]["static_draws"] == page_stats(iface)["static"]
        page, _ = iface._page_ready()
        stage = iface._stage
        assert stage is not None
        data, _ = page.draw(iface._token(), 30, layered=False,
                            static_version=stage.static_version, static_names=())
        full = decode(data)
        diff = np.abs(full.astype(int) - layered.astype(int)).sum(-1)
        if (diff > 0).mean() >= 0.001:
            ys, xs = np.nonzero(diff)
            for name, img in (("layered", layered[:, :, ::-1]), ("full", full[:, :, ::-1]),
                              ("diff", np.clip(diff, 0, 255).astype(np.uint8))):
                cv2.imwrite(str(tmp_path / f"{name}.png"), img)
            pytest.fail(f"{len(ys)} pixels differ (of {diff.size}), in x {xs.min()}-{xs.max()}, "
                        f"y {ys.min()}-{ys.max()}, largest difference {int(diff.max())}; "
                        f"pictures in {tmp_path}")
        assert magenta(layered).sum() > 50
    finally:
        c.close()


def test_jpeg_where_the_harness_asks(iface: ViserInterface, sim: Any) -> None:
    scene = sim.open(Case(task="lift", seed=0))
    c = iface.open(scene)
    try:
        png = c.screenshot("top")
        jpg = c.screenshot("top", format="jpeg")
        assert png.format == "png" and png.data[:8] == b"\x89PNG\r\n\x1a\n"
        assert jpg.format == "jpeg" and jpg.data[:3] == b"\xff\xd8\xff"
        a, b = decode(png.data).astype(int), decode(jpg.data).astype(int)
        assert np.abs(a - b).mean() < 8, "the JPEG is not the same picture"
        with pytest.raises(ValueError, match="png or jpeg"):
            c.screenshot("top", format="gif")
        assert c.frames()[-1][0].endswith(".jpg")
    finally:
        c.close()


def test_point_cloud_is_the_guis_own_and_costs_no_render(iface: ViserInterface, sim: Any
                                                         ) -> None:
    scene = sim.open(Case(task="lift", seed=7))
    renders: list[str] = []
    real = scene.render

    def counted(camera: str, *a: Any, **k: Any) -> Any:
        renders.append(camera)
        return real(camera, *a, **k)

    scene.render = counted  # type: ignore[method-assign]
    c = iface.open(scene)
    try:
        c.screenshot()  # the GUI's cloud: the cloud views rendered once (at open)
        n = len(renders)
        assert n == len(iface.config.control.cloud_views)
        xyz, rgb = c.point_cloud(5000)
        assert len(renders) == n, "point_cloud rendered again though nothing moved"
        assert xyz.shape == (5000, 3) and xyz.dtype == np.float32
        assert rgb.shape == (5000, 3) and rgb.dtype == np.uint8
        lo, hi = (np.asarray(v) for v in scene.workspace())
        m = iface.config.control.cloud_margin_m
        assert np.all(xyz >= lo - m - 1e-6) and np.all(xyz <= hi + m + 1e-6)
        again = c.point_cloud(5000)
        assert np.array_equal(again[0], xyz), "the same cloud twice, the same points"
        cube = np.asarray(scene.object_position("cube"))
        near = np.linalg.norm(xyz - cube, axis=1) < 0.03
        assert near.sum() > 5 and (rgb[near, 0] > rgb[near, 1] + 40).mean() > 0.5, \
            "the red cube is not in the cloud"
        gui_xyz, _ = c.gui_cloud()
        assert len(gui_xyz) < len(c._cam.fused_cloud()[0]), "the GUI's cloud is not thinned"
        with pytest.raises(ValueError):
            c.point_cloud(0)
    finally:
        scene.render = real  # type: ignore[method-assign]
        c.close()


def test_after_an_execute_the_cloud_is_drawn_off_the_critical_path(iface: ViserInterface,
                                                                   sim: Any) -> None:
    scene = sim.open(Case(task="lift", seed=8))
    c = iface.open(scene)
    try:
        c.screenshot("front")
        p = c.robot_pose()
        c.set_target(Pose((p.pos[0] + 0.08, p.pos[1], p.pos[2] - 0.05), p.quat))
        before = page_stats(iface)["static"]
        c.execute(max_steps=40)
        c._join_prefetch()  # what the agent's turn leaves time for
        assert not c.prefetch_errors, c.prefetch_errors
        assert page_stats(iface)["static"] == before + 1, "the new cloud was not drawn ahead"
        img = decode(c.screenshot("front").data)
        assert c.timings[-1].get("prefetched") == 1.0, "the picture was not taken ahead"
        assert page_stats(iface)["static"] == before + 1, "the picture drew the cloud again"
        c._last_shot = None  # the same picture, drawn now
        fresh = decode(c.screenshot("front", format="png").data)
        assert not c.timings[-1].get("cached")
        assert np.array_equal(img, fresh), "the picture taken ahead is not the scene's"
        # a move after the execute: the picture taken ahead is not used
        c.set_target(Pose((p.pos[0] + 0.02, p.pos[1], p.pos[2]), p.quat))
        c.execute(max_steps=20)
        c.set_target(Pose((p.pos[0] - 0.04, p.pos[1], p.pos[2]), p.quat))
        moved = decode(c.screenshot("front").data)
        assert not c.timings[-1].get("cached") and not c.prefetch_errors
        assert not np.array_equal(moved, fresh)
    finally:
        c.close()


def test_the_worker_has_no_shadow_map_and_renders_the_same_pixels(sim: Any) -> None:
    """The scene's environment gets no shadow map (64 MB of a viser worker under software GL)
    because no light of it casts a shadow, so a shadow map would change no pixel."""
    import mujoco

    scene = sim.open(Case(task="lift", seed=2))
    env = scene._env
    m = env.sim.model._model
    assert m.vis.quality.shadowsize == 0 and not m.light_castshadow.any()
    env.sim._render_context_offscreen.gl_ctx.make_current()
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = m.camera("agentview").id
    opt = env.sim._render_context_offscreen.vopt
    rect = mujoco.MjrRect(0, 0, 160, 120)
    out = []
    for size in (0, 4096):
        m.vis.quality.shadowsize = size
        con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        try:
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
            scn = mujoco.MjvScene(m, 1000)
            mujoco.mjv_updateScene(m, env.sim.data._data, opt, None, cam,
                                   mujoco.mjtCatBit.mjCAT_ALL, scn)
            mujoco.mjr_render(rect, scn, con)
            rgb = np.zeros((120, 160, 3), np.uint8)
            depth = np.zeros((120, 160), np.float32)
            mujoco.mjr_readPixels(rgb, depth, rect, con)
            out.append((rgb, depth))
        finally:
            con.free()
    m.vis.quality.shadowsize = 0
    # robosuite binds its context's offscreen buffer once, when it makes it: bind it again
    mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN,
                         env.sim._render_context_offscreen.con)
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])
    assert out[0][0].std() > 5, "the render is not the scene"


def test_the_heap_is_trimmed_once_the_worker_rests() -> None:
    from hevo.plugins.interfaces.viser import _HeapTrim

    off = _HeapTrim(0.0)
    off.poke()
    assert off._thread is None
    t = _HeapTrim(0.01)
    try:
        t.poke()
        deadline = time.monotonic() + 30
        while t.trims == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert t.trims == 1
        t.poke()
        while t.trims == 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert t.trims == 2, "a second rest, a second trim"
    finally:
        t.close()


# --------------------------------------------------------------------------- harness tools


def test_the_baseline_harness_works_the_same_on_both_interfaces(iface: ViserInterface,
                                                                sim: Any) -> None:
    """The same tool calls on the same case give the same answers through the camera and the
    viser interface (they share the controller and perception); only the pictures differ."""
    from hevo.core.harness import LoadedHarness
    from hevo.plugins.interfaces.camera import CameraInterface

    root = Path(__file__).resolve().parents[3] / "harnesses" / "baseline"
    h = LoadedHarness(root)
    calls: list[tuple[str, dict[str, Any]]] = [
        ("list_objects", {}), ("get_state", {}), ("locate", {"object": "cube"}),
        ("move_target", {"dx": 0.03, "dy": -0.02, "dz": -0.04}), ("gripper", {"action": "open"}),
        ("execute", {}), ("rotate_target", {"yaw_deg": 20}), ("get_state", {}),
        ("screenshot", {}), ("screenshot", {"view": "agentview"}),
    ]
    answers = []
    for make in (lambda s: CameraInterface(iface.config.control).open(s), iface.open):
        scene = sim.open(Case(task="lift", seed=9))
        controls = make(scene)
        try:
            box = h.module.build_tools(controls, dict(h.manifest.params))
            out = []
            for name, args in calls:
                tool = box.get(name)
                assert tool is not None, name
                r = tool.call(args)
                assert not r.is_error, (name, r.text)
                if name == "screenshot":
                    assert r.images and decode(r.images[0].data).shape == (256, 256, 3)
                    out.append(r.text.split("\n", 1)[1])  # the state line, not the view list
                else:
                    out.append(r.text)
            answers.append(out)
        finally:
            controls.close()
    assert answers[0] == answers[1]


# --------------------------------------------------------------------------- live view


def test_viewers_see_the_scene_but_cannot_move_the_target(iface: ViserInterface, sim: Any
                                                          ) -> None:
    import asyncio

    from viser import _messages

    scene = sim.open(Case(task="lift", seed=4))
    c = iface.open(scene)
    viewer = None
    try:
        c.screenshot()
        url = iface.live_url
        assert url and url.startswith("http://127.0.0.1:")
        assert b"<html" in urllib.request.urlopen(url, timeout=10).read().lower()
        want = c.set_target(Pose((0.1, 0.1, 1.0), c.robot_pose().quat))
        br = iface._browser
        assert br is not None
        viewer = br.new_page(480, 320)
        viewer.goto(url)
        got = viewer.wait_for_text(r"hevo-client-(\d+)\.", 0, 30)
        vid = int(got["groups"][0])
        assert vid != iface._agent_id
        assert iface._watched()
        # what a drag of the gizmo in the viewer's browser sends (viser's own handler runs)
        msg = _messages.TransformControlsUpdateMessage(
            name="/target_gizmo", wxyz=(1.0, 0.0, 0.0, 0.0), position=(-0.3, -0.3, 0.9))
        server = iface._server
        fut = asyncio.run_coroutine_threadsafe(
            server.scene._handle_transform_controls_updates(vid, msg),
            server.get_event_loop())
        fut.result(10)
        assert c.target() == want, "a viewer moved the target"
        g = iface._stage.gizmo
        assert np.allclose(g.position, want.pos) and np.allclose(g.wxyz, want.quat), \
            "the gizmo did not snap back"
        img = magenta(decode(c.screenshot("oblique").data))
        rot, pos, fov = client_camera(iface)
        assert window(img, project_with(rot, pos, fov, palm(want)), 6) > 0.3
        # a viewer connected: moves reach the GUI at once, without a screenshot
        c.set_target(Pose((0.0, -0.1, 1.0), want.quat))
        assert np.allclose(g.position, (0.0, -0.1, 1.0))
    finally:
        if viewer is not None:
            viewer.close()
        c.close()


def test_live_view_is_announced(iface: ViserInterface, sim: Any, tmp_path: Path,
                                monkeypatch: pytest.MonkeyPatch) -> None:
    from hevo.core import live

    monkeypatch.setenv(live.LIVE_ENV, str(tmp_path))
    live.set_context(case="lift:5", label="champion-r0")
    try:
        c = iface.open(sim.open(Case(task="lift", seed=5)))
        views = live.read_views(tmp_path)
        assert [v.url for v in views] == [iface.live_url]
        assert views[0].case == "lift:5" and views[0].pid == os.getpid()
        c.close()
    finally:
        live.set_context()


# --------------------------------------------------------------------------- crashes


def test_a_crashed_browser_is_restarted_and_the_rollout_goes_on(iface: ViserInterface,
                                                                sim: Any) -> None:
    scene = sim.open(Case(task="lift", seed=6))
    c = iface.open(scene)
    try:
        c.screenshot()
        br = iface._browser
        assert br is not None
        launches, restarts = br.launches, iface.restarts
        pid = br.main_pid()
        assert pid is not None
        os.kill(pid, signal.SIGKILL)  # Chromium's browser process, which this test started
        deadline = time.monotonic() + 30
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(pid)
        p = c.robot_pose()
        c.set_target(Pose((p.pos[0], p.pos[1] + 0.05, p.pos[2]), p.quat))
        img = decode(c.screenshot("oblique").data)
        assert img.shape == (H, W, 3)
        assert br.launches == launches + 1 and iface.restarts > restarts
        # a renderer crash: the page is replaced, the browser kept
        page = iface.agent_page()
        assert page is not None
        page.crash()
        c.set_target(Pose((p.pos[0], p.pos[1] - 0.05, p.pos[2]), p.quat))
        assert decode(c.screenshot("front").data).shape == (H, W, 3)
        assert br.launches == launches + 1
        assert c.execute(max_steps=5).steps >= 1  # the episode goes on
    finally:
        c.close()


# --------------------------------------------------------------------------- a campaign


def _gui_pixels(img: np.ndarray) -> dict[str, float]:
    """What only the GUI's picture has: the page's pure white background around the cloud,
    the translucent magenta target gripper, and the grid's two greys (185 and 110)."""
    white = (img == 255).all(-1).mean()
    grey = ((np.abs(img.astype(int) - 185).max(-1) <= 6) |
            (np.abs(img.astype(int) - 110).max(-1) <= 6)).mean()
    return {"white": float(white), "magenta": float(magenta(img).sum()), "grid": float(grey)}


def test_a_campaign_with_the_viser_interface_two_workers_sharing_a_browser(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two rounds of Champion-Challenger on real robosuite, B=2, two workers whose pages live in
    one Chromium (the host's browser service, watched from here while the campaign runs); the
    frames kept are the GUI's pictures and the verdicts the simulator's detector."""
    import shutil
    import socket
    import tempfile
    import threading

    from hevo.core.campaign import Campaign
    from hevo.core.plugins import Registry
    from hevo.core.spec import load_spec

    bdir = Path(tempfile.mkdtemp(prefix="hb-", dir="/tmp"))  # this test's own service
    bdir.chmod(0o700)
    monkeypatch.setenv("HEVO_BROWSER_DIR", str(bdir))
    seen: list[dict[str, Any]] = []
    done = threading.Event()

    def watch() -> None:  # the service's view of its pages, while the campaign runs
        while not done.is_set():
            for sock_path in bdir.glob("*/ctl.sock"):
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                try:
                    s.settimeout(10)
                    s.connect(str(sock_path))
                    s.sendall(b'{"op": "status"}\n')
                    seen.append(json.loads(s.makefile("rb").readline()))
                except (OSError, ValueError):
                    pass
                finally:
                    s.close()
            done.wait(0.2)

    # the baseline harness, with a picture attached to every execute: every rollout then takes
    # pictures, whatever the agent chooses to look at
    tmpl = tmp_path / "template"
    shutil.copytree(Path(__file__).resolve().parents[3] / "harnesses" / "baseline", tmpl,
                    ignore=shutil.ignore_patterns("__pycache__", ".pytest_cache"))
    manifest = tmpl / "harness.yaml"
    text = manifest.read_text()
    assert "screenshot_after_execute: false" in text
    manifest.write_text(text.replace("screenshot_after_execute: false",
                                     "screenshot_after_execute: true"))
    spec_file = tmp_path / "viser.yaml"
    spec_file.write_text(textwrap.dedent(f"""
        name: viser-campaign
        seed: 0
        harness: {{repo: {tmp_path / 'harness'}, ref: main, init_from: {tmpl}}}
        simulator: {{type: robosuite, tasks: [lift]}}
        interface: {{type: viser, width: 640, height: 360, points: 20000,
                     control: {{cloud_width: 160, cloud_height: 120}}}}
        agent: {{type: scripted}}
        optimizer: {{type: mutate}}
        selector: {{type: champion_challenger}}
        executor: {{type: local, workers: 2}}
        train: {{cases: ["lift:0", "lift:1"]}}
        rounds: 2
        rollout: {{time_limit_s: 300, max_turns: 60}}
        protected_paths: [tests]
        results_dir: {tmp_path / 'run'}
    """))
    t = threading.Thread(target=watch, daemon=True)
    t.start()
    try:
        reg = Registry()
        spec = load_spec(spec_file, registry=reg)
        Campaign(spec, reg=reg).run()
    finally:
        done.set()
        t.join(30)
    try:
        # two workers, one browser: both pages open at once, in one Chromium
        both = [st for st in seen if st.get("pages", 0) >= 2]
        assert both, f"never two pages at once: {[st.get('pages') for st in seen][-20:]}"
        assert all(len(st["browsers"]) == 1 for st in both), both[-1]["browsers"]
        assert len({st["service_pid"] for st in seen}) == 1
        assert len({b["browser_pid"] for st in seen for b in st["browsers"]
                    if b["browser_pid"]}) == 1, "the browser was relaunched"
        # ... and the service went with the workers
        pids = set().union(*(st["pids"] for st in seen))
        for _ in range(600):
            if not any(_alive(p) for p in pids) and not list(bdir.glob("*/ctl.sock")):
                break
            time.sleep(0.1)
        assert not any(_alive(p) for p in pids), "the browser outlived the campaign"

        records = sorted((tmp_path / "run" / "rollouts").glob("*/*.json"))
        rollouts = [json.loads(r.read_text()) for r in records]
        assert len(rollouts) >= 4, records  # round 0's champion, then a challenger a round
        assert {r["case"]["seed"] for r in rollouts} == {0, 1}
        pictures, with_target = 0, 0
        for r in rollouts:
            assert r["exit_reason"] == "done", (r["exit_reason"], r.get("error"))
            # the detector decides: a lifted cube is a held one (the agent's claim counts not)
            feedback = [e for e in r["timeline"]
                        if e.get("kind") == "feedback" and e.get("name") == "execute"]
            if r["success"]:
                assert feedback and feedback[-1]["data"]["holding"] == "cube", feedback[-1:]
            calls = [e for e in r["timeline"] if e.get("kind") == "tool_call"]
            assert not any(e["is_error"] for e in calls if e["name"] in ("screenshot", "execute"))
            frames = [tmp_path / "run" / f for f in r["frames"]]
            assert all(f.exists() for f in frames)
            for f in frames:
                img = decode(f.read_bytes())
                assert img.shape == (256, 256, 3)  # the baseline harness's size
                px = _gui_pixels(img)
                assert px["white"] > 0.3 and px["grid"] > 0.002, px
                pictures += 1
                with_target += px["magenta"] >= 10
        assert pictures >= 4, f"only {pictures} pictures kept"
        # the target gripper is drawn, though in a frame it can be behind the arm or out of view
        assert with_target >= pictures / 2, f"target gripper in {with_target} of {pictures}"
        journal = [json.loads(line) for line in
                   (tmp_path / "run" / "journal.jsonl").read_text().splitlines()]
        assert sum(1 for e in journal if e.get("event") == "round") >= 2
    finally:
        shutil.rmtree(bdir, ignore_errors=True)

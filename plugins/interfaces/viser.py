"""The ``viser`` interface: a browser 3D GUI of the scene, looked at through headless Chromium.

What the agent sees is a viser page: the scene as a coloured point cloud fused from the
simulator's depth cameras, a metric grid with labelled ticks and world axes on the workspace
floor, the virtual target gripper (translucent magenta, with a transform gizmo, a drop line to
the floor and its coordinates) and the real gripper (cyan). Screenshots come from named camera
presets (``front``, ``top``, ``side``, ``oblique``), from the simulator's own cameras, or from a
free pose (``free:px,py,pz:lx,ly,lz[:fov]``).

The primitives are the ``camera`` interface's: target pose, gripper, execute with controller
feedback and perception come from :class:`~hevo.plugins.interfaces.camera.CameraControls`, so a
harness switches interface in the spec and nothing else. Only the pictures differ.

Per worker process: one viser server per interface instance, reused across rollouts; the
browser is the host's (see ``_browser``): every worker of the machine opens its page in one
shared Chromium (``browser: shared``, the default), started on demand and ended when the last
worker leaves. ``close()`` (when the worker ends) stops the server and leaves the browser.

The agent's page hides viser's panels and notices and draws only when a picture is taken (one
frame per picture, none between them); the point cloud and grid are drawn once per camera and
cloud, so a picture after a target move redraws only the grippers, gizmo and labels over them.
Its picture is taken after the page acknowledges the scene update (a token written into the page
after the update), never after a fixed sleep. A crashed page or browser is replaced and the
screenshot taken again; if that fails too the tool call gets an error, never a hang.

After an ``execute`` the point cloud's depth renders run at once (on the calling thread: a
simulator's GL context belongs to it) and the rest, fusing the cloud, sending it and the new
poses to the GUI, drawing the new static layer and taking the last view's next picture, runs on
a thread of its own while the agent reads the result (``cloud_prefetch``); the next screenshot
waits for it if it has not finished, and is that picture if nothing moved since. After
``idle_trim_s`` without a call the C heap's free pages go back to the system.

Live view: the same server serves any number of viewers (``live_url``); with ``HEVO_LIVE_DIR``
set (``hevo run --live``, ``hevo try``) the URL is announced through :mod:`hevo.core.live`.
Viewers cannot move the target: a drag on the gizmo snaps back at once (the target moves only
through the harness's tools); their own camera is theirs.

Registration stays cheap: viser, playwright and numpy are imported inside methods.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Literal, NamedTuple

from hevo.core import Controls, Feedback, HevoError, Image, Interface, PluginConfig, Pose, Scene
from pydantic import Field, model_validator

from . import _browser
from . import _viser_scene as vs
from .camera import CameraControls, CameraInterface, _image_format, _subsample

if TYPE_CHECKING:
    import numpy as np

#: Everything but the WebGL canvas is invisible to the agent: panels, title bar, notices (such
#: as "Software WebGL rendering detected"). ``visibility`` keeps the layout, so the canvas keeps
#: its size, and leaves the DOM text readable for the frame acknowledgement.
HIDE_PANELS_CSS = ("body * { visibility: hidden !important; } "
                   "canvas { visibility: visible !important; }")

_CLIENT_TOKEN = "hevo-client-{}."
_CLIENT_RE = r"hevo-client-(\d+)\."
_ACK_TOKEN = "hevo-ack-{}."
#: The GUI nodes that change only with the cloud or the rollout: drawn once per camera into the
#: page's cached static layer (the rest is drawn over it for every picture).
STATIC_NODES = ("/grid", "/axes", "/cloud", "/WorldAxes")


class _WatchedScene(Scene):
    """The scene as the controller sees it; every control step also feeds the live view."""

    def __init__(self, scene: Scene, on_step: Any) -> None:
        self._s = scene
        self._on_step = on_step
        self.info = scene.info
        self.control_dt = scene.control_dt

    def cameras(self) -> list[str]:
        return self._s.cameras()

    def render(self, camera: str, width: int, height: int, depth: bool = True,
               segmentation: bool | None = None) -> Any:
        if segmentation is None:  # scenes written before the parameter keep working
            return self._s.render(camera, width, height, depth)
        return self._s.render(camera, width, height, depth, segmentation)

    def eef_pose(self) -> Pose:
        return self._s.eef_pose()

    def gripper_opening(self) -> float:
        return self._s.gripper_opening()

    def apply(self, dpos: Sequence[float], drot: Sequence[float], gripper: float) -> None:
        self._s.apply(dpos, drot, gripper)
        self._on_step()

    def contacts(self) -> list[str]:
        return self._s.contacts()

    def held_object(self) -> str | None:
        return self._s.held_object()

    def success(self) -> bool:  # the controls never call it; here for the ABC
        return self._s.success()

    def workspace(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        return self._s.workspace()


class ViserControls(Controls):
    """The primitives of one episode over the GUI. Created by :meth:`ViserInterface.open`; the
    harness gets this object (as a :class:`Controls`), never the scene."""

    def __init__(self, iface: ViserInterface, scene: Scene) -> None:
        self._iface = iface
        self._cfg = iface.config
        self._scene = scene
        self.instruction = scene.info.instruction
        self.listener = None
        watched = _WatchedScene(scene, self._on_step)
        self._cam: CameraControls = CameraInterface(self._cfg.control).open(watched)
        # the camera interface's events become ours (the runner sets our listener)
        self._cam.listener = lambda kind, data: self.report(kind, data)
        self._closed_cmd = False
        self._workspace = scene.workspace()
        self._presets = vs.presets(self._workspace, self._cfg.fov_deg)
        self._frames: deque[tuple[str, bytes]] = deque(maxlen=max(1, self._cfg.keep_frames))
        self._shots = 0
        self.timings: list[dict[str, float]] = []  # one entry per screenshot (benchmarks)
        self.last_camera: vs.CameraPose | None = None
        self._last_size = (self._cfg.width, self._cfg.height)
        # _dirty and _version change on the rollout thread and are read by the prefetch
        # thread: both under _state
        self._state = threading.Lock()
        self._dirty = {"cloud", "target", "robot"}
        self._version = 0  # bumped by every change of the world or the target
        # the last picture, its key, and whether the prefetch took it
        self._last_shot: tuple[Any, bytes, bool] | None = None
        self._last_fmt: str = self._cfg.image_format
        self._last_live = 0.0
        self._last_live_cloud = 0.0
        self._ended = False
        self._prefetch: threading.Thread | None = None
        self.prefetch_errors: list[str] = []  # what a background refresh could not do (tests)

    # ------------------------------------------------------------------ views
    def views(self) -> list[str]:
        """The default view first, then the presets, then the simulator's cameras."""
        out = list(vs.PRESETS)
        if self._cfg.scene_views:
            out += [c for c in self._scene.cameras() if c not in out]
        d = self._cfg.default_view
        return [d, *(v for v in out if v != d)] if d in out else out

    def camera_for(self, view: str) -> vs.CameraPose:
        """The camera a view names: a preset, a simulator camera, or ``free:...``."""
        if view in self._presets:
            return self._presets[view]
        if view.startswith("free:"):
            return vs.parse_free(view, self._cfg.fov_deg)
        if self._cfg.scene_views and view in self._scene.cameras():
            return vs.from_frame(self._scene.render(view, 8, 8, depth=False))
        raise ValueError(f"unknown view {view!r}; views: {', '.join(self.views())}, or "
                         f"{vs.FREE_HELP}")

    def screenshot(self, view: str | None = None, width: int | None = None,
                   height: int | None = None, format: str | None = None) -> Image:
        """The GUI seen from ``view``, as the agent's page draws it. ``format`` (``png`` or
        ``jpeg``) overrides the interface's ``image_format`` for this picture."""
        cfg = self._cfg
        view = cfg.default_view if view is None else view
        fmt = _image_format(format, cfg.image_format)
        cam = self.camera_for(view)
        w = cfg.width if width is None else int(width)
        h = cfg.height if height is None else int(height)
        if not (cfg.min_size <= w <= cfg.max_size and cfg.min_size <= h <= cfg.max_size):
            raise ValueError(f"screenshot size {w}x{h} is outside {cfg.min_size}.."
                             f"{cfg.max_size}")
        self._join_prefetch()
        key = (self._version, cam, w, h, fmt)
        if self._last_shot is not None and self._last_shot[0] == key:
            # nothing moved since the last picture from this camera (or since the prefetch
            # took it): it is this picture
            data = self._last_shot[1]
            timing = {"total_ms": 0.0, "ack_ms": 0.0, "seen_ms": 0.0, "capture_ms": 0.0,
                      "cached": 1.0, "prefetched": float(self._last_shot[2])}
        else:
            data, timing = self._iface._capture(self, cam, w, h, fmt)
            self._last_shot = (key, data, False)
        self._iface._trim.poke()
        self.timings.append(timing)
        self.last_camera = cam
        self._last_size = (w, h)
        self._last_fmt = fmt
        self._shots += 1
        ext = "png" if fmt == "png" else "jpg"
        if cfg.keep_frames > 0:
            name = "free" if view.startswith("free:") else view
            self._frames.append((f"{self._shots:04d}_{name}.{ext}", data))
        return Image(data=data, format=fmt, label=view)

    def frames(self) -> list[tuple[str, bytes]]:
        return list(self._frames) if self._cfg.keep_frames > 0 else []

    # ------------------------------------------------------------------ GUI state
    def _touch(self, *what: str) -> None:
        with self._state:
            self._dirty.update(what)
            self._version += 1
        if self._iface._watched():
            with self._iface._lock:
                self._sync()

    def gui_cloud(self, fused: tuple[np.ndarray, np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The cloud the GUI draws: the fused depth renders (``fused``, or this epoch's), one
        point per cube of side ``cloud_voxel_m`` (points closer than that are drawn over each
        other anyway), at most ``points`` of them."""
        from . import _geometry as geo

        xyz, rgb = self._cam.fused_cloud() if fused is None else fused
        voxel = self._cfg.point_size if self._cfg.cloud_voxel_m is None else \
            self._cfg.cloud_voxel_m
        if voxel > 0:
            xyz, rgb = geo.voxel_downsample(xyz, rgb, voxel)
        return _subsample(xyz, rgb, self._cfg.points)

    def _sync(self) -> None:
        """Push what changed since the last push to the GUI (called before a screenshot, and
        at once while someone watches)."""
        if self._ended:
            return
        stage = self._iface._stage
        assert stage is not None
        with self._state:
            dirty, self._dirty = self._dirty, set()
        if "cloud" in dirty:
            stage.set_cloud(*self.gui_cloud())
        if "target" in dirty:
            stage.set_target(self._cam.target(), self._closed_cmd)
        if "robot" in dirty:
            stage.set_robot(self._cam.robot_pose(), self._scene.gripper_opening())

    def _on_step(self) -> None:
        """After every control step: feed live viewers (rate-limited); the agent's own page is
        updated lazily, before its next screenshot."""
        with self._state:
            self._dirty.update(("robot", "cloud"))
            self._version += 1
        if not self._iface._watched() or self._cfg.live_hz <= 0:
            return
        now = time.monotonic()
        if now - self._last_live < 1.0 / self._cfg.live_hz:
            return
        self._last_live = now
        stage = self._iface._stage
        assert stage is not None
        stage.set_robot(self._scene.eef_pose(), self._scene.gripper_opening())
        hz = self._cfg.live_cloud_hz
        if hz > 0 and now - self._last_live_cloud >= 1.0 / hz:
            self._last_live_cloud = now
            with self._state:
                self._dirty.add("target")
            self._sync()

    def _authoritative_target(self) -> Pose | None:
        return None if self._ended else self._cam.target()

    # ------------------------------------------------------------------ off the critical path
    def _start_prefetch(self) -> None:
        """After an execute: render the cloud's frames now (this thread owns the simulator's
        GL context) and read the poses, then fuse the frames, send the cloud and the poses to
        the GUI and take the last view's next picture on a thread of its own, while the agent
        reads the execute's result."""
        if self._ended or not self._cfg.cloud_prefetch or self._iface._closed:
            return
        self._join_prefetch()
        try:
            fused = self._cam.fused_cloud()  # the renders: the only part that needs the world
            with self._state:
                version = self._version
            state = _Poses(version, self._cam.robot_pose(), self._scene.gripper_opening(),
                           self._cam.target(), self._closed_cmd)
            cam = self.last_camera or self.camera_for(self._cfg.default_view)
        except Exception as e:
            self.prefetch_errors.append(f"{type(e).__name__}: {e}")
            return
        t = threading.Thread(target=self._prefetch_main,
                             args=(self._cam.epoch, fused, cam, state),
                             name="hevo-viser-prefetch", daemon=True)
        self._prefetch = t
        t.start()

    def _prefetch_main(self, epoch: int, fused: tuple[np.ndarray, np.ndarray],
                       cam: vs.CameraPose, state: _Poses) -> None:
        """Never calls the simulator: the fused cloud, the poses and the camera come from the
        caller. The picture is kept only while nothing has moved since the caller read them
        (``state.version``); otherwise only the cloud goes out, and the next screenshot sends
        the rest and draws."""
        try:
            cloud = self.gui_cloud(fused)  # numpy only
            with self._iface._lock:
                if self._ended or self._cam.epoch != epoch:
                    return
                stage = self._iface._stage
                assert stage is not None
                with self._state:
                    current = self._version == state.version
                    push = self._dirty & ({"cloud", "target", "robot"} if current else {"cloud"})
                    self._dirty -= push
                if "cloud" in push:
                    stage.set_cloud(*cloud)
                if "target" in push:
                    stage.set_target(state.target, state.closed)
                if "robot" in push:
                    stage.set_robot(state.robot, state.opening)
                w, h = self._last_size
                fmt = self._last_fmt
                data = self._iface._prepare(self, cam, w, h, fmt if current else None)
                if data is not None:
                    self._last_shot = ((state.version, cam, w, h, fmt), data, True)
        except Exception as e:  # the next screenshot does it again, and reports
            self.prefetch_errors.append(f"{type(e).__name__}: {e}")
        finally:
            self._iface._trim.poke()

    def _join_prefetch(self) -> None:
        t = self._prefetch
        if t is not None:
            t.join(self._cfg.ack_timeout_s + 30)
            self._prefetch = None

    # ------------------------------------------------------------------ primitives
    def target(self) -> Pose:
        return self._cam.target()

    def set_target(self, pose: Pose) -> Pose:
        placed = self._cam.set_target(pose)
        self._touch("target")
        return placed

    def set_gripper(self, close: bool) -> None:
        self._cam.set_gripper(close)
        self._closed_cmd = bool(close)
        self._touch("target")

    def execute(self, waypoints: Sequence[Pose] | None = None, max_steps: int = 200,
                tolerance_m: float = 0.005) -> Feedback:
        try:
            return self._cam.execute(waypoints, max_steps, tolerance_m)
        finally:
            # the point cloud is refreshed after every execution
            self._touch("cloud", "robot", "target")
            self._start_prefetch()

    def robot_pose(self) -> Pose:
        return self._cam.robot_pose()

    def objects(self) -> list[str]:
        return self._cam.objects()

    def point_cloud(self, max_points: int = 20000) -> tuple[np.ndarray, np.ndarray]:
        """The scene's fused point cloud as the GUI's cloud is built from it (the same depth
        renders of ``control.cloud_views``, shared with the GUI, so asking costs no render when
        a picture was taken since the last execute): (N, 3) float32 xyz in metres, world frame,
        and (N, 3) uint8 rgb, at most ``max_points`` (a fixed subsample)."""
        return self._cam.point_cloud(max_points)

    def object_points(self, name: str) -> np.ndarray:
        return self._cam.object_points(name)

    def close(self) -> None:
        if not self._ended:
            self._join_prefetch()
            self._ended = True
            self._cam.close()
            self._iface._rollout_ended(self)


class ViserInterface(Interface):
    """A browser 3D point-cloud GUI with a virtual target gripper, seen through headless
    Chromium; the controller and perception of the ``camera`` interface."""

    name: ClassVar[str] = "viser"
    requires: ClassVar[tuple[str, ...]] = ("cv2", "viser", "playwright")
    extra: ClassVar[str] = "viser"

    class Config(PluginConfig):
        host: str = Field(
            default="127.0.0.1",
            description="Address the GUI server binds. 127.0.0.1 keeps the live view on this "
                        "machine; 0.0.0.0 lets others watch (they still cannot move the target).")
        port: int = Field(
            default=0, ge=0, le=65535,
            description="Port of the GUI server; 0 picks a free one (one server per worker).")
        width: int = Field(default=1280, ge=64, le=4096,
                           description="Default screenshot width in pixels.")
        height: int = Field(default=720, ge=64, le=4096,
                            description="Default screenshot height in pixels.")
        min_size: int = Field(default=32, ge=16, le=1024,
                              description="Smallest screenshot width or height a call may ask.")
        max_size: int = Field(default=2048, ge=64, le=4096,
                              description="Largest screenshot width or height a call may ask.")
        image_format: Literal["png", "jpeg"] = Field(
            default="png", description="Encoding of screenshots (and of the kept frames).")
        jpeg_quality: int = Field(default=85, ge=30, le=100,
                                  description="JPEG quality when image_format is jpeg.")
        default_view: str = Field(
            default="oblique",
            description="View of screenshot() when none is named: front, top, side, oblique, "
                        "a simulator camera, or free:px,py,pz:lx,ly,lz[:fov].")
        fov_deg: float = Field(default=50.0, ge=10.0, le=120.0,
                               description="Vertical field of view of the preset views.")
        scene_views: bool = Field(
            default=True,
            description="Also accept the simulator's cameras (e.g. agentview) as views, seen "
                        "in the GUI from the same pose, so harnesses written for the camera "
                        "interface keep working.")
        points: int = Field(default=50000, ge=100, le=2_000_000,
                            description="Most points of the GUI's point cloud.")
        cloud_voxel_m: float | None = Field(
            default=None, ge=0.0, le=0.1,
            description="The GUI's cloud keeps one point per cube of this side (metres); None: "
                        "point_size, since points closer than a point's side are drawn over "
                        "each other anyway; 0: every point up to `points`. Software WebGL pays "
                        "per point (about 3 us each here, whatever their size), so the three "
                        "depth cameras' overlap costs time and shows nothing.")
        cloud_prefetch: bool = Field(
            default=True,
            description="After an execute, render the cloud's depth frames at once, then fuse "
                        "them, send them and the new poses to the GUI and take the picture the "
                        "last screenshot's view, size and format would take, on a thread of "
                        "its own while the agent reads the result; the next screenshot waits "
                        "for it if it has not finished, and is that picture if nothing moved "
                        "and it asks the same view.")
        idle_trim_s: float = Field(
            default=1.0, ge=0.0, le=600.0,
            description="After this long without a picture or an execute (a model's turn), "
                        "give the C heap's free pages back to the system: the cloud's and the "
                        "pictures' buffers leave about 50 MB a rollout there. 0: never.")
        point_size: float = Field(
            default=0.005, gt=0.0, le=0.1,
            description="Side of a drawn point, metres. Software WebGL pays for every pixel "
                        "a point covers: 6 mm costs about half again as much per frame as 4.5 mm.")
        grid_cell_m: float = Field(
            default=0.05, gt=0.0, le=1.0,
            description="Cell of the metric grid on the workspace floor; every second line is "
                        "darker and labelled (x and y in metres).")
        labels: bool = Field(
            default=True,
            description="Draw grid tick labels, axis names and the target's coordinates.")
        gizmo: bool = Field(default=True,
                            description="Show the transform gizmo on the target gripper.")
        target_opacity: float = Field(default=0.55, ge=0.1, le=1.0,
                                      description="Opacity of the target gripper.")
        keep_frames: int = Field(
            default=8, ge=0, le=1000,
            description="Most recent screenshots kept as evidence for frames(); 0 keeps none.")
        capture: Literal["canvas", "page", "get_render"] = Field(
            default="canvas",
            description="canvas: once the page acknowledges the update it draws one frame on "
                        "demand and its pixels are read from the WebGL canvas in the page "
                        "(fastest); page: the same frame, then a compositor screenshot of the "
                        "viewport; get_render: viser renders the canvas on request (slowest; "
                        "the page then runs viser's own render loop).")
        layers: bool = Field(
            default=True,
            description="canvas and page capture: draw the static nodes (grid, axes, cloud) "
                        "once per camera, size and cloud into a cached buffer, and for every "
                        "other picture only the grippers, gizmo and labels over it (the same "
                        "pixels as a full draw).")
        ack_frames: int = Field(
            default=1, ge=1, le=10,
            description="page capture: animation frames waited after the page has drawn the "
                        "update before the compositor screenshot (unused by canvas capture, "
                        "which reads the frame it drew).")
        ack_timeout_s: float = Field(
            default=60.0, gt=0.0, le=600.0,
            description="A page that does not acknowledge within this is treated as crashed.")
        antialias: bool = Field(
            default=False,
            description="Multisampled WebGL. Off by default: software WebGL spends about a "
                        "third of each frame on it.")
        idle_redraw: bool = Field(
            default=False,
            description="Let the agent's page redraw once a second while idle (viser's safety "
                        "net). Off: an idle page costs no CPU; every update hevo sends, and "
                        "every screenshot, asks for frames anyway.")
        apply_on_arrival: bool = Field(
            default=True,
            description="The agent's page applies each update as it arrives (viser's path for "
                        "a background tab) rather than in its next frame, so a picture waits "
                        "for one frame instead of two.")
        restart_tries: int = Field(
            default=2, ge=0, le=10,
            description="Times a screenshot replaces a crashed page or browser and tries again "
                        "before the tool call fails.")
        prewarm: bool = Field(
            default=True,
            description="Start the GUI server and the browser in the background soon after the "
                        "interface is built (a worker builds it before the simulator's first "
                        "scene), so the first screenshot does not wait for them. An instance "
                        "dropped within 0.5 s starts nothing.")
        live_hz: float = Field(
            default=5.0, ge=0.0, le=60.0,
            description="While someone watches, the real gripper's pose is sent this often "
                        "during execute (0: only after each execute).")
        live_cloud_hz: float = Field(
            default=0.0, ge=0.0, le=30.0,
            description="While someone watches, the point cloud is also refreshed this often "
                        "during execute (0: only after each execute). Each refresh renders the "
                        "depth cameras, which slows the simulation.")
        browser: Literal["shared", "process"] = Field(
            default="shared",
            description="shared: the host's browser service, one Chromium (or a small pool) "
                        "for every worker of the machine, a page per rollout, started on demand "
                        "and ended with its last worker; process: a Chromium of this worker's "
                        "own (about 1.2 GB each).")
        pages_per_browser: int = Field(
            default=8, ge=1, le=256,
            description="shared browser: pages (rollouts) one Chromium serves before the "
                        "service starts another.")
        max_browsers: int = Field(
            default=4, ge=1, le=64,
            description="shared browser: most Chromiums the host's service runs; past "
                        "max_browsers * pages_per_browser pages they are shared further.")
        chromium: str = Field(default=_browser.CHROMIUM,
                              description="The Chromium executable (Debian's package).")
        browser_args: tuple[str, ...] = Field(
            default=(), description="Extra Chromium flags, after hevo's own.")
        control: CameraInterface.Config = Field(
            default_factory=CameraInterface.Config,
            description="Controller and perception settings, as the camera interface's (its "
                        "cloud_views feed the point cloud; its views and drawing options are "
                        "not used here).")

        @model_validator(mode="after")
        def _sizes(self) -> ViserInterface.Config:
            if self.width > self.max_size or self.height > self.max_size:
                raise ValueError("width and height must not exceed max_size")
            if self.min_size > min(self.width, self.height):
                raise ValueError("min_size must not exceed width and height")
            if self.default_view.startswith("free:"):
                vs.parse_free(self.default_view, self.fov_deg)
            return self

    config: Config

    def __init__(self, config: PluginConfig | None = None) -> None:
        super().__init__(config)
        self._server: Any = None
        self._stage: vs.Stage | None = None
        self._browser: _browser.Browser | None = None
        self._page: _browser.Page | None = None
        self._agent_id: int | None = None
        self._ack_html: Any = None
        self._ack = 0
        # the rollout and prewarm threads share these: the page (held while a picture is taken)
        # and the server (held only to start it, so open() never waits for the browser)
        self._lock = threading.RLock()
        self._server_lock = threading.Lock()
        self._active: ViserControls | None = None
        self._viewers: set[int] = set()
        self._tokens: dict[int, Any] = {}
        self.restarts = 0  # pages replaced after a crash (tests and benchmarks read it)
        self.first_page_s: float | None = None
        self._prewarm: threading.Thread | None = None
        self._closed = False
        self._live: Any = None
        self._trim = _HeapTrim(self.config.idle_trim_s)
        if self.config.prewarm:
            self._prewarm = threading.Thread(target=_prewarm, args=(weakref.ref(self),),
                                             name="hevo-viser-prewarm", daemon=True)
            self._prewarm.start()

    # ------------------------------------------------------------------ server and page
    def _warm(self) -> None:
        try:
            self._page_ready()
        except Exception:
            pass  # the rollout thread tries again and reports what fails

    def _ensure_server(self) -> Any:
        with self._server_lock:
            if self._server is None:
                self._server = self._start_server()
            return self._server

    def _start_server(self) -> Any:
        import viser

        cfg = self.config
        with _quiet():  # viser prints a banner; stdout may be an MCP stdio channel
            server = viser.ViserServer(host=cfg.host, port=cfg.port, label="hevo",
                                       verbose=False)
        server.gui.configure_theme(show_logo=False, show_share_button=False,
                                   control_width="small")
        server.on_client_connect(self._client_connected)
        server.on_client_disconnect(self._client_disconnected)
        self._stage = vs.Stage(server, point_size=cfg.point_size, grid_cell_m=cfg.grid_cell_m,
                               labels=cfg.labels, gizmo=cfg.gizmo,
                               target_opacity=cfg.target_opacity)
        return server

    def _client_connected(self, client: Any) -> None:
        # each page learns its own client id from this (hidden) token
        self._tokens[client.client_id] = client.gui.add_html(
            f'<span style="display:none">{_CLIENT_TOKEN.format(client.client_id)}</span>')
        if client.client_id != self._agent_id:
            self._viewers.add(client.client_id)

    def _client_disconnected(self, client: Any) -> None:
        self._viewers.discard(client.client_id)
        self._tokens.pop(client.client_id, None)

    def _watched(self) -> bool:
        """True while a viewer (any client but the agent's page) is connected."""
        return bool(self._viewers - {self._agent_id})

    @property
    def port(self) -> int | None:
        return None if self._server is None else int(self._server.get_port())

    @property
    def live_url(self) -> str | None:
        """Where a person can watch (read-only); None before the server runs."""
        if self._server is None:
            return None
        host = self.config.host
        if host in ("0.0.0.0", "::", ""):
            host = socket.gethostname()
        return f"http://{host}:{self.port}/"

    def _page_ready(self) -> tuple[_browser.Page, int]:
        """The agent's page, connected and identified; opened (or reopened) as needed."""
        with self._lock:
            if self._closed:
                raise HevoError("the viser interface is closed")
            self._ensure_server()
            page = self._page
            if page is not None and page.alive and self._agent_id is not None and \
                    self._agent_id in self._server.get_clients():
                return page, self._agent_id
            if page is not None:  # it crashed (or its browser did) between two calls
                self.restarts += 1
                page.close()
                self._page = None
            cfg = self.config
            if self._browser is None:
                self._browser = _browser.acquire(
                    cfg.chromium, tuple(cfg.browser_args), cfg.browser,
                    pages_per_browser=cfg.pages_per_browser, max_browsers=cfg.max_browsers)
            t0 = time.monotonic()
            on_demand = cfg.capture != "get_render"
            scripts = (() if cfg.antialias else (_browser.NO_ANTIALIAS,)) + \
                (() if cfg.idle_redraw else (_browser.NO_HEARTBEAT,)) + \
                ((_browser.APPLY_ON_ARRIVAL,) if cfg.apply_on_arrival or on_demand else ()) + \
                ((_browser.AGENT_PAGE,) if on_demand else ())
            fresh = self._browser.new_page(cfg.width, cfg.height, scripts)
            try:
                fresh.goto(f"http://127.0.0.1:{self.port}/?fixedDpr=1")
                fresh.add_style(HIDE_PANELS_CSS)
                got = fresh.wait_for_text(_CLIENT_RE, 0, cfg.ack_timeout_s)
            except Exception:
                fresh.close()
                raise
            agent = int(got["groups"][0])
            self._agent_id = agent
            self._viewers.discard(agent)
            client = self._server.get_clients()[agent]
            self._ack_html = client.gui.add_html('<span style="display:none"></span>')
            self._page = fresh
            if self.first_page_s is None:
                self.first_page_s = time.monotonic() - t0
            return fresh, agent

    def _token(self) -> str:
        """Write a fresh token into the agent's page (after every update sent so far); returns
        the pattern that matches it."""
        self._ack += 1
        token = _ACK_TOKEN.format(self._ack)
        self._ack_html.content = f'<span style="display:none">{token}</span>'
        return token.replace(".", r"\.")

    def _draw(self, page: _browser.Page, fmt: str, encode: bool
              ) -> tuple[bytes, dict[str, Any]]:
        cfg = self.config
        assert self._stage is not None
        return page.draw(self._token(), cfg.ack_timeout_s, fmt=fmt, quality=cfg.jpeg_quality,
                         layered=cfg.layers, static_version=self._stage.static_version,
                         static_names=STATIC_NODES, encode=encode)

    def _capture(self, controls: ViserControls, cam: vs.CameraPose, width: int, height: int,
                 fmt: str) -> tuple[bytes, dict[str, float]]:
        """Bring the GUI up to date, point the agent's camera, wait for the page to commit the
        update, draw one frame and take the picture. Called by
        :meth:`ViserControls.screenshot`. A crashed page or browser is replaced (the scene
        pushed again) up to ``restart_tries`` times; then it raises, and the tool call gets an
        error."""
        cfg = self.config
        last: Exception | None = None
        t0 = time.monotonic()
        for attempt in range(cfg.restart_tries + 1):
            try:
                with self._lock:
                    page, agent = self._page_ready()
                    t_page = time.monotonic()
                    controls._sync()
                    page.set_size(width, height)
                    client = self._server.get_clients().get(agent)
                    if client is None:
                        raise _browser.BrowserCrashed("the agent's page disconnected")
                    _point(client, cam)
                    t_ack = time.monotonic()
                    if cfg.capture == "get_render":
                        data, ack = self._get_render(client, width, height, fmt)
                    elif cfg.capture == "canvas":
                        data, got = self._draw(page, fmt, encode=True)
                        ack = {"ack_ms": (time.monotonic() - t_ack) * 1000,
                               "seen_ms": got["seen_ms"], "frame_ms": got["frame_ms"],
                               "capture_ms": got["capture_ms"],
                               "static_draws": float(got["stats"]["static"])}
                    else:
                        _, got = self._draw(page, fmt, encode=False)
                        if cfg.ack_frames > 1:  # the compositor's own frames, as a margin
                            page.evaluate("(n) => new Promise((r) => { let i = 0; const f = () "
                                          "=> (++i >= n ? r() : window.__hevo.raf(f)); "
                                          "window.__hevo.raf(f); })", cfg.ack_frames - 1,
                                          cfg.ack_timeout_s)
                        t_shot = time.monotonic()
                        data = page.screenshot(fmt, cfg.jpeg_quality)
                        ack = {"ack_ms": (t_shot - t_ack) * 1000, "seen_ms": got["seen_ms"],
                               "frame_ms": got["frame_ms"],
                               "capture_ms": (time.monotonic() - t_shot) * 1000}
                    total = (time.monotonic() - t0) * 1000
                    return data, {"total_ms": total, "page_ms": (t_page - t0) * 1000,
                                  "attempt": attempt, **ack}
            except (_browser.BrowserCrashed, _browser.BrowserError) as e:
                last = e
                self.restarts += 1
                with self._lock:
                    if self._page is not None:
                        self._page.close()
                    self._page = None
                    self._agent_id = None
                controls._dirty.update(("cloud", "target", "robot"))
        raise RuntimeError(f"screenshot failed: the browser crashed {cfg.restart_tries + 1} "
                           f"times ({last})")

    def _prepare(self, controls: ViserControls, cam: vs.CameraPose, width: int, height: int,
                 fmt: str | None) -> bytes | None:
        """Draw what a picture from ``cam`` needs, so that the next one only redraws what
        moves, and with ``fmt`` take that picture (the bytes; None without ``fmt``): the
        prefetch after an execute calls this, holding the lock. Does nothing without a live
        page (the next screenshot opens one)."""
        page = self._page
        if (self.config.capture == "get_render" or page is None or not page.alive
                or self._agent_id is None):
            return None
        client = self._server.get_clients().get(self._agent_id)
        if client is None:
            return None
        page.set_size(width, height)
        _point(client, cam)
        if self.config.capture == "page":  # its pictures are the compositor's, not the draw's
            fmt = None
        data, _ = self._draw(page, fmt or "png", encode=fmt is not None)
        return data if fmt is not None else None

    def _get_render(self, client: Any, width: int, height: int, fmt: str
                    ) -> tuple[bytes, dict[str, float]]:
        import numpy as np

        from . import _geometry as geo

        t = time.monotonic()
        try:
            arr = client.get_render(height, width, transport_format="png",
                                    timeout=self.config.ack_timeout_s)
        except Exception as e:
            raise _browser.BrowserCrashed(f"get_render failed: {type(e).__name__}: {e}") from e
        rgb = np.ascontiguousarray(arr[..., :3])
        if arr.shape[-1] == 4:  # transparent background -> white, as the page shows it
            a = arr[..., 3:4].astype(np.float32) / 255.0
            rgb = (rgb * a + 255.0 * (1.0 - a)).astype(np.uint8)
        data = geo.encode(rgb, fmt, self.config.jpeg_quality)
        ms = (time.monotonic() - t) * 1000
        return data, {"ack_ms": ms, "seen_ms": ms, "capture_ms": 0.0}

    # ------------------------------------------------------------------ rollouts
    def open(self, scene: Scene) -> ViserControls:
        cams = scene.cameras()
        missing = [v for v in self.config.control.cloud_views if v not in cams]
        if missing:
            raise HevoError(
                f"viser interface wants depth cameras {', '.join(missing)} for its point cloud "
                f"that scene {scene.info.name!r} does not render; its cameras: {', '.join(cams)}"
                ". Fix interface.control.cloud_views in the spec")
        if self._closed:
            raise HevoError("the viser interface is closed")
        self._ensure_server()
        if self._active is not None:
            self._active.close()
        controls = ViserControls(self, scene)
        self._active = controls
        assert self._stage is not None
        self._stage.begin(f"{scene.info.name}: {scene.info.instruction}", scene.workspace(),
                          controls._authoritative_target)
        self._server.initial_camera.position = controls._presets["oblique"].position
        self._server.initial_camera.look_at = controls._presets["oblique"].look_at
        self._server.initial_camera.up = (0.0, 0.0, 1.0)
        # a first picture's worth of state goes out now, drawn while the agent starts
        controls._sync()
        self._announce(scene)
        return controls

    def _announce(self, scene: Scene) -> None:
        from hevo.core import live

        url = self.live_url
        if url is not None and live.enabled():
            self._live = live.announce(url, interface=self.name, task=scene.info.name)

    def _rollout_ended(self, controls: ViserControls) -> None:
        if self._active is controls:
            self._active = None
            if self._stage is not None and self._stage.status is not None:
                self._stage.status.content += "  \n*rollout ended*"

    def close(self) -> None:
        """Stop the server and hand the browser back (the last user closes it)."""
        with self._lock:
            self._closed = True
            if self._active is not None:
                self._active.close()
            if self._page is not None:
                self._page.close()
                self._page = None
            if self._browser is not None:
                _browser.release(self._browser)
                self._browser = None
            if self._server is not None:
                # let viser see its clients go before it stops (its callbacks need its pool)
                deadline = time.monotonic() + 3.0
                while self._agent_id in self._server.get_clients() and \
                        time.monotonic() < deadline:
                    time.sleep(0.02)
                try:
                    with _quiet():
                        self._server.stop()
                except Exception:
                    pass
                self._server = None
        self._trim.close()
        if self._live is not None:
            from hevo.core import live

            live.withdraw(self._live)
            self._live = None

    # ------------------------------------------------------------------ tests, benchmarks
    def agent_page(self) -> _browser.Page | None:
        return self._page

    def memory_bytes(self) -> dict[str, int]:
        """Memory by PSS (``/proc/PID/smaps_rollup``: private pages plus a share of shared
        ones): this process and the browser's processes. For a shared browser ``browser`` is
        the host's whole service (its Playwright, its Chromiums) and ``browser_pages`` the pages
        it serves, so a rollout's share is ``browser / browser_pages``."""
        br = self._browser
        out = {"process": _browser.pss_bytes(os.getpid()), "browser": 0, "browser_pages": 1}
        if br is None:
            return out
        out["browser"] = sum(_browser.pss_bytes(p) for p in br.pids())
        if br.mode == "shared" and br.service is not None:
            with contextlib.suppress(Exception):
                out["browser_pages"] = max(1, int(br.service.status().get("pages", 1)))
        return out


class _Poses(NamedTuple):
    """What the GUI shows besides the cloud, read on the rollout thread after an execute."""

    version: int
    robot: Pose
    opening: float
    target: Pose
    closed: bool


class _HeapTrim:
    """Gives the C heap's free pages back to the system (glibc's ``malloc_trim``) once nothing
    has poked it for ``idle_s``: a worker rests between a model's calls, and what a picture or
    an execute freed would stay in the heap until the next one. One daemon thread, started on
    the first poke; ``idle_s`` 0 does nothing."""

    def __init__(self, idle_s: float) -> None:
        self.idle_s = idle_s
        self.trims = 0  # tests read it
        self._cv = threading.Condition()
        self._due: float | None = None
        self._stopped = False
        self._thread: threading.Thread | None = None

    def poke(self) -> None:
        if self.idle_s <= 0:
            return
        with self._cv:
            self._due = time.monotonic() + self.idle_s
            if self._thread is None and not self._stopped:
                self._thread = threading.Thread(target=self._main, name="hevo-viser-trim",
                                                daemon=True)
                self._thread.start()
            self._cv.notify()

    def _main(self) -> None:
        import ctypes

        try:
            trim = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            return  # not glibc
        with self._cv:
            while not self._stopped:
                if self._due is None:
                    self._cv.wait()
                    continue
                left = self._due - time.monotonic()
                if left > 0:
                    self._cv.wait(left)
                    continue
                self._due = None
                self._cv.release()  # a poke meanwhile must not wait for the trim
                try:
                    trim(0)
                finally:
                    self._cv.acquire()
                self.trims += 1

    def close(self) -> None:
        with self._cv:
            self._stopped = True
            self._cv.notify()


#: A built interface waits this long before it starts its server and browser: one that is
#: dropped at once (a conformance check builds and discards one) starts nothing.
PREWARM_DELAY_S = 0.5


def _prewarm(ref: weakref.ReferenceType[ViserInterface]) -> None:
    time.sleep(PREWARM_DELAY_S)
    iface = ref()
    if iface is not None and not iface._closed and iface._page is None:
        iface._warm()


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Send stdout to stderr for a while (a stdio MCP server owns stdout)."""
    with contextlib.redirect_stdout(sys.stderr):
        yield


def _point(client: Any, cam: vs.CameraPose) -> None:
    """Point a client's camera (viser orients it from position, look-at and up)."""
    c = client.camera
    c.position = cam.position
    c.look_at = cam.look_at
    # up last: an intermediate pose may look along the old up; the client restores the
    # position when its up changes, so the final pose is the one asked for
    c.up_direction = cam.up
    c.fov = math.radians(cam.fov_deg)


__all__ = ["ViserControls", "ViserInterface"]

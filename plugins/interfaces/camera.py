"""The ``camera`` interface: rendered views with a virtual target gripper drawn in, a P-controller
that drives the real arm to target poses through :meth:`Scene.apply`, and perception from depth
and segmentation (fused point cloud, per-object points).

Registration stays cheap: numpy and cv2 are imported inside the methods that need them.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar, Literal

from hevo.core import (
    Controls,
    Feedback,
    Frame,
    HevoError,
    Image,
    Interface,
    PluginConfig,
    Pose,
    Scene,
)
from pydantic import Field, model_validator

from . import _geometry as geo

if TYPE_CHECKING:
    import numpy as np


class CameraControls(Controls):
    """The primitives of one episode over a :class:`Scene`. Created by
    :meth:`CameraInterface.open`; the harness gets this object, never the scene."""

    def __init__(self, scene: Scene, config: CameraInterface.Config) -> None:
        self._scene = scene
        self._cfg = config
        self.instruction = scene.info.instruction
        self.listener = None
        pose = scene.eef_pose()
        self._target = Pose(pos=pose.pos, quat=geo.normalize_quat(pose.quat))
        self._close = False  # commanded gripper state
        self._applied_close = False  # state the last execute drove (the gripper starts open)
        self._frames: deque[tuple[str, bytes]] = deque(maxlen=max(1, config.keep_frames))
        self._shots = 0
        self._epoch = 0  # bumped on every control step: invalidates cached perception frames
        self._cache: dict[str, tuple[int, Frame]] = {}
        self._fused: tuple[int, np.ndarray, np.ndarray] | None = None
        self._closed = False

    # ------------------------------------------------------------------ views

    def views(self) -> list[str]:
        return list(self._cfg.views)

    def screenshot(self, view: str | None = None, width: int | None = None,
                   height: int | None = None, format: str | None = None) -> Image:
        """A rendered view with the target drawn in. ``format`` (``png`` or ``jpeg``) overrides
        the interface's ``image_format`` for this picture."""
        import numpy as np

        cfg = self._cfg
        fmt = _image_format(format, cfg.image_format)
        view = cfg.default_view if view is None else view
        if view not in cfg.views:
            raise ValueError(f"unknown view {view!r}; views: {', '.join(cfg.views)}")
        w = cfg.width if width is None else int(width)
        h = cfg.height if height is None else int(height)
        if not (16 <= w <= cfg.max_size and 16 <= h <= cfg.max_size):
            raise ValueError(f"screenshot size {w}x{h} is outside 16..{cfg.max_size}")
        frame = self._scene.render(view, w, h, depth=False)
        img = np.ascontiguousarray(frame.rgb).copy()
        self._draw(img, frame)
        data = geo.encode(img, fmt, cfg.jpeg_quality)
        self._shots += 1
        ext = "png" if fmt == "png" else "jpg"
        if cfg.keep_frames > 0:
            self._frames.append((f"{self._shots:04d}_{view}.{ext}", data))
        return Image(data=data, format=fmt, label=view)

    def _draw(self, img: np.ndarray, frame: Frame) -> None:
        cfg = self._cfg
        lo, hi = self._scene.workspace()
        thick = max(1, round(min(img.shape[:2]) / 200))
        if cfg.draw_axes:
            # a corner near the usual cameras, away from the objects in the middle
            geo.draw_axes(img, frame, (hi[0] - 0.08, lo[1] + 0.08, lo[2]), 0.1)
        legend = [("target", geo.TARGET_COLOR)]
        if cfg.draw_current:
            now = self._scene.eef_pose()
            gap = self._scene.gripper_opening() * geo.MAX_FINGER_GAP
            geo.draw_segments(img, frame, geo.gripper_segments(now, gap), geo.CURRENT_COLOR,
                              thick)
            geo.draw_marker(img, frame, now.pos, geo.CURRENT_COLOR, thick + 1, True)
            legend.append(("gripper now", geo.CURRENT_COLOR))
        t = self._target
        geo.draw_drop_line(img, frame, t.pos, lo[2], geo.TARGET_COLOR)
        gap = 0.0 if self._close else geo.MAX_FINGER_GAP
        geo.draw_segments(img, frame, geo.gripper_segments(t, gap), geo.TARGET_COLOR, thick)
        geo.draw_marker(img, frame, t.pos, geo.TARGET_COLOR, thick + 2, False)
        if cfg.draw_legend:
            geo.draw_legend(img, legend)

    def frames(self) -> list[tuple[str, bytes]]:
        return list(self._frames) if self._cfg.keep_frames > 0 else []

    # ------------------------------------------------------------------ target and gripper

    def target(self) -> Pose:
        return self._target

    def _clip(self, pose: Pose) -> tuple[Pose, bool]:
        quat = geo.normalize_quat(pose.quat)
        if len(pose.pos) != 3 or not all(math.isfinite(float(v)) for v in pose.pos):
            raise ValueError(f"target position {pose.pos} is not three finite numbers")
        lo, hi = self._scene.workspace()
        pos = tuple(min(h, max(lo_, float(v))) for v, lo_, h in zip(pose.pos, lo, hi, strict=True))
        clipped = any(abs(a - float(b)) > 1e-9 for a, b in zip(pos, pose.pos, strict=True))
        return Pose(pos=(pos[0], pos[1], pos[2]), quat=quat), clipped

    def set_target(self, pose: Pose) -> Pose:
        placed, clipped = self._clip(pose)
        self._target = placed
        self.report("target", {"pose": placed.to_dict(), "clipped": clipped})
        return placed

    def set_gripper(self, close: bool) -> None:
        self._close = bool(close)
        self.report("gripper", {"close": self._close})

    # ------------------------------------------------------------------ execute

    def execute(self, waypoints: Sequence[Pose] | None = None, max_steps: int = 200,
                tolerance_m: float = 0.005) -> Feedback:
        cfg = self._cfg
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        if not (tolerance_m > 0 and math.isfinite(tolerance_m)):
            raise ValueError(f"tolerance_m must be a positive number, got {tolerance_m}")
        budget = min(int(max_steps), cfg.max_steps_cap)
        if waypoints is None:
            goals = [self._target]
        else:
            goals = [self._clip(p)[0] for p in waypoints]
            if not goals:
                raise ValueError("execute got an empty list of waypoints")
            self._target = goals[-1]
        scene = self._scene
        grip = 1.0 if self._close else -1.0
        steps = 0
        if self._close != self._applied_close and cfg.settle_steps > 0:
            steps += self._settle(scene.eef_pose(), grip, min(budget, cfg.settle_steps))
        self._applied_close = self._close

        reached = False
        blocked = False
        goal = goals[-1]
        res_m, res_deg = self._residual(goal)
        tol_deg = cfg.tolerance_deg
        for goal in goals:
            best_m, best_deg = math.inf, math.inf
            stale = 0
            reached = False
            while True:
                res_m, res_deg = self._residual(goal)
                if res_m <= tolerance_m and res_deg <= tol_deg:
                    reached = True
                    break
                # progress needed: the configured amount, less when close to the tolerance
                need_m = min(cfg.blocked_progress_m, max(1e-4, 0.25 * (best_m - tolerance_m)))
                need_deg = min(cfg.blocked_progress_deg, max(0.01, 0.25 * (best_deg - tol_deg)))
                if res_m < best_m - need_m or res_deg < best_deg - need_deg:
                    best_m, best_deg = min(best_m, res_m), min(best_deg, res_deg)
                    stale = 0
                else:
                    stale += 1
                    if stale >= cfg.blocked_steps:
                        blocked = True
                        break
                if steps >= budget:
                    break
                self._step_towards(goal, grip)
                steps += 1
            if not reached:
                break
        fb = Feedback(
            reached=reached,
            residual_m=res_m,
            residual_deg=res_deg,
            steps=steps,
            contacts=tuple(scene.contacts()),
            holding=scene.held_object(),
            gripper_opening=scene.gripper_opening(),
            pose=self.robot_pose(),
            blocked=blocked,
        )
        self.report("execute", fb.to_dict())
        return fb

    def _residual(self, goal: Pose) -> tuple[float, float]:
        now = self._scene.eef_pose()
        d = math.dist(goal.pos, now.pos)
        return d, geo.angle_deg(goal.quat, now.quat)

    def _step_towards(self, goal: Pose, grip: float) -> None:
        cfg = self._cfg
        now = self._scene.eef_pose()
        err = [g - c for g, c in zip(goal.pos, now.pos, strict=True)]
        dpos = geo.clip_norm([cfg.gain * e for e in err], cfg.max_step_m)
        rot = geo.rotation_error(goal.quat, now.quat)
        drot = geo.clip_norm([cfg.rot_gain * r for r in rot], cfg.max_rot_step_rad)
        self._scene.apply(dpos, drot, grip)
        self._epoch += 1

    def _settle(self, hold: Pose, grip: float, limit: int) -> int:
        """Hold the arm at ``hold`` while the gripper moves; stop early once the fingers rest."""
        steps = 0
        last = self._scene.gripper_opening()
        still = 0
        while steps < limit:
            self._step_towards(hold, grip)
            steps += 1
            now = self._scene.gripper_opening()
            still = still + 1 if abs(now - last) < 0.002 else 0
            last = now
            if still >= 2 and steps >= 4:
                break
        return steps

    # ------------------------------------------------------------------ state and perception

    def robot_pose(self) -> Pose:
        p = self._scene.eef_pose()
        return Pose(pos=p.pos, quat=geo.normalize_quat(p.quat))

    def objects(self) -> list[str]:
        return list(self._scene.info.objects)

    @property
    def epoch(self) -> int:
        """Control steps taken so far: perception of an older epoch is out of date."""
        return self._epoch

    def _frame(self, view: str, segmentation: bool = False) -> Frame:
        """The perception render of ``view`` for this epoch: colour and depth, plus
        segmentation when asked (a second render on most simulators, so only object_points
        pays for it)."""
        hit = self._cache.get(view)
        if hit is not None and hit[0] == self._epoch and (
                not segmentation or hit[1].segmentation is not None):
            return hit[1]
        frame = self._scene.render(view, self._cfg.cloud_width, self._cfg.cloud_height,
                                   depth=True, segmentation=segmentation)
        self._cache[view] = (self._epoch, frame)
        return frame

    def fused_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Every point of this epoch's depth renders inside the workspace (grown by
        ``cloud_margin_m``): (N, 3) float32 xyz metres, (N, 3) uint8 rgb, in view order then
        pixel order. Rendered once per epoch and cached."""
        import numpy as np

        if self._fused is not None and self._fused[0] == self._epoch:
            return self._fused[1], self._fused[2]
        epoch = self._epoch
        lo, hi = self._scene.workspace()
        m = self._cfg.cloud_margin_m
        lo_a = np.asarray(lo) - m
        hi_a = np.asarray(hi) + m
        xyz_parts, rgb_parts = [], []
        for view in self._cfg.cloud_views:
            frame = self._frame(view)
            if frame.depth is None:
                continue
            xyz, rgb = geo.backproject(frame)
            keep = np.all((xyz >= lo_a) & (xyz <= hi_a), axis=1)
            xyz_parts.append(xyz[keep])
            rgb_parts.append(rgb[keep])
        xyz_all = (np.concatenate(xyz_parts) if xyz_parts else np.zeros((0, 3))).astype(np.float32)
        rgb_all = np.ascontiguousarray(
            np.concatenate(rgb_parts) if rgb_parts else np.zeros((0, 3), np.uint8), np.uint8)
        self._fused = (epoch, xyz_all, rgb_all)
        return xyz_all, rgb_all

    def point_cloud(self, max_points: int = 20000) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(max_points, bool) or int(max_points) != max_points or max_points < 1:
            raise ValueError(f"max_points must be a whole number of at least 1, got {max_points}")
        xyz, rgb = self.fused_cloud()
        return _subsample(xyz, rgb, int(max_points))

    def object_points(self, name: str) -> np.ndarray:
        import numpy as np

        objects = self.objects()
        if name not in objects:
            raise ValueError(f"unknown object {name!r}; objects: {', '.join(objects)}")
        parts = []
        for view in self._cfg.cloud_views:
            frame = self._frame(view, segmentation=True)
            if frame.depth is None or frame.segmentation is None:
                continue
            ids = [i for i, n in frame.labels.items() if n == name]
            if not ids:
                continue
            mask = np.isin(frame.segmentation, ids)
            inner = geo.erode(mask)  # drop the silhouette: its pixels mix object and background
            xyz, _ = geo.backproject(frame, inner if inner.any() else mask)
            parts.append(xyz)
        pts = np.concatenate(parts) if parts else np.zeros((0, 3))
        return _subsample(pts, np.zeros((len(pts), 3), np.uint8), self._cfg.max_object_points)[0]

    def close(self) -> None:
        self._cache.clear()
        self._fused = None
        self._closed = True


def _image_format(asked: str | None, default: str) -> str:
    """The encoding of one picture: ``png`` or ``jpeg`` (``jpg`` too), else the default."""
    if asked is None or asked == "":
        return default
    fmt = str(asked).lower()
    if fmt == "jpg":
        fmt = "jpeg"
    if fmt not in ("png", "jpeg"):
        raise ValueError(f"image format {asked!r} is not png or jpeg")
    return fmt


def _subsample(xyz: np.ndarray, rgb: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``n`` points, the same ones for the same input (a fixed-seed draw, kept in order)."""
    import numpy as np

    if len(xyz) > n:
        idx = np.sort(np.random.default_rng(0).choice(len(xyz), size=n, replace=False))
        xyz, rgb = xyz[idx], rgb[idx]
    return xyz.astype(np.float32), np.ascontiguousarray(rgb, dtype=np.uint8)


class CameraInterface(Interface):
    """Rendered camera views with a virtual target gripper, and a controller that executes it."""

    name: ClassVar[str] = "camera"
    requires: ClassVar[tuple[str, ...]] = ("cv2",)
    extra: ClassVar[str] = "robosuite"

    class Config(PluginConfig):
        views: tuple[str, ...] = Field(
            default=("agentview", "frontview", "birdview"), min_length=1,
            description="Cameras screenshot() accepts; each must be one of the scene's cameras.")
        default_view: str = Field(
            default="agentview", description="View of screenshot() when none is named.")
        width: int = Field(default=512, ge=16, le=2048,
                           description="Default screenshot width in pixels.")
        height: int = Field(default=384, ge=16, le=2048,
                            description="Default screenshot height in pixels.")
        max_size: int = Field(default=1024, ge=16, le=2048,
                              description="Largest screenshot width or height a call may ask.")
        image_format: Literal["png", "jpeg"] = Field(
            default="png", description="Encoding of screenshots (and of the kept frames).")
        jpeg_quality: int = Field(default=85, ge=30, le=100,
                                  description="JPEG quality when image_format is jpeg.")
        draw_current: bool = Field(
            default=True, description="Also draw the real gripper's pose (cyan).")
        draw_axes: bool = Field(
            default=True, description="Draw world axes (x red, y green, z blue, 10 cm) at the "
                                      "workspace floor's +x/-y corner.")
        draw_legend: bool = Field(default=True, description="Draw a colour legend, top left.")
        keep_frames: int = Field(
            default=8, ge=0, le=200,
            description="Most recent screenshots kept as evidence for frames(); 0 keeps none.")
        cloud_views: tuple[str, ...] = Field(
            default=("agentview", "frontview", "birdview"), min_length=1,
            description="Cameras whose depth point_cloud() and object_points() fuse.")
        cloud_width: int = Field(default=320, ge=16, le=2048,
                                 description="Width of the depth renders behind perception.")
        cloud_height: int = Field(default=240, ge=16, le=2048,
                                  description="Height of the depth renders behind perception.")
        cloud_margin_m: float = Field(
            default=0.1, ge=0.0, le=2.0,
            description="point_cloud() keeps points within the workspace grown by this margin.")
        max_object_points: int = Field(
            default=20000, ge=1, le=1_000_000,
            description="object_points() returns at most this many points (fixed subsample).")
        gain: float = Field(
            default=1.0, gt=0.0, le=2.0,
            description="P gain: the commanded translation per step is gain * position error.")
        rot_gain: float = Field(
            default=1.0, gt=0.0, le=2.0,
            description="P gain: the commanded rotation per step is rot_gain * rotation error.")
        max_step_m: float = Field(
            default=0.03, gt=0.0, le=0.1,
            description="Largest translation commanded in one control step (metres).")
        max_rot_step_rad: float = Field(
            default=0.3, gt=0.0, le=1.0,
            description="Largest rotation commanded in one control step (radians).")
        tolerance_deg: float = Field(
            default=3.0, gt=0.0, le=90.0,
            description="A waypoint is reached when within tolerance_m and this many degrees.")
        settle_steps: int = Field(
            default=12, ge=0, le=200,
            description="Most control steps execute() holds the arm still while a changed "
                        "gripper command takes effect (ends early once the fingers rest).")
        blocked_steps: int = Field(
            default=12, ge=2, le=500,
            description="Steps without progress after which execute() stops as blocked.")
        blocked_progress_m: float = Field(
            default=0.001, gt=0.0, le=0.05,
            description="Position progress (metres) that counts as progress for blocking.")
        blocked_progress_deg: float = Field(
            default=0.5, gt=0.0, le=30.0,
            description="Rotation progress (degrees) that counts as progress for blocking.")
        max_steps_cap: int = Field(
            default=2000, ge=1, le=100_000,
            description="execute() never runs more control steps than this in one call.")

        @model_validator(mode="after")
        def _views(self) -> CameraInterface.Config:
            if self.default_view not in self.views:
                raise ValueError(
                    f"default_view {self.default_view!r} is not among views "
                    f"({', '.join(self.views)})")
            if len(set(self.views)) != len(self.views):
                raise ValueError("views lists a camera twice")
            if self.width > self.max_size or self.height > self.max_size:
                raise ValueError("width and height must not exceed max_size")
            return self

    config: Config

    def open(self, scene: Scene) -> CameraControls:
        cams = scene.cameras()
        missing = [v for v in (*self.config.views, *self.config.cloud_views) if v not in cams]
        if missing:
            raise HevoError(
                f"camera interface wants views {', '.join(dict.fromkeys(missing))} that scene "
                f"{scene.info.name!r} does not render; its cameras: {', '.join(cams)}")
        return CameraControls(scene, self.config)


__all__ = ["CameraControls", "CameraInterface"]

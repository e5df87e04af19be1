"""The viser interface's 3D scene and camera maths (private). numpy is imported inside functions.

World frame: metres, z up (viser's default and the simulators'). Poses are (w, x, y, z).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from hevo.core import Frame, Pose

from . import _geometry as geo

if TYPE_CHECKING:
    import numpy as np

Vec3 = tuple[float, float, float]

PRESETS = ("front", "top", "side", "oblique")
TARGET_RGB = geo.TARGET_COLOR
ROBOT_RGB = geo.CURRENT_COLOR


# --------------------------------------------------------------------------- cameras


def _sub(a: Sequence[float], b: Sequence[float]) -> Vec3:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a: Sequence[float], b: Sequence[float]) -> Vec3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit(v: Sequence[float]) -> Vec3:
    n = math.sqrt(sum(c * c for c in v))
    if n < 1e-12:
        raise ValueError(f"vector {tuple(v)} has no direction")
    return (v[0] / n, v[1] / n, v[2] / n)


@dataclass(frozen=True)
class CameraPose:
    """A pinhole camera for a screenshot: where it is, what it looks at, which way is up, and its
    vertical field of view."""

    position: Vec3
    look_at: Vec3
    up: Vec3 = (0.0, 0.0, 1.0)
    fov_deg: float = 50.0

    def __post_init__(self) -> None:
        for name in ("position", "look_at", "up"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(float(c)) for c in v):
                raise ValueError(f"camera {name} {v} is not three finite numbers")
        if not 1.0 <= self.fov_deg <= 170.0:
            raise ValueError(f"camera fov {self.fov_deg} deg is outside 1..170")
        fwd = _unit(_sub(self.look_at, self.position))  # raises when they coincide
        if math.sqrt(sum(c * c for c in _cross(fwd, _unit(self.up)))) < 1e-3:
            raise ValueError("camera up direction is parallel to its viewing direction")

    def axes(self) -> tuple[Vec3, Vec3, Vec3]:
        """(right, down, forward): the OpenCV camera axes in the world frame."""
        fwd = _unit(_sub(self.look_at, self.position))
        right = _unit(_cross(fwd, self.up))
        down = _cross(fwd, right)
        return right, down, fwd

    def project(self, points: Any, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) of world points in a ``width`` x ``height`` picture, and a
        mask of the points in front of the camera."""
        import numpy as np

        right, down, fwd = self.axes()
        rot = np.array([right, down, fwd])  # world -> camera rows
        pts = np.asarray(points, dtype=float).reshape(-1, 3) - np.asarray(self.position)
        pc = pts @ rot.T
        z = pc[:, 2]
        front = z > 1e-6
        f = 0.5 * height / math.tan(math.radians(self.fov_deg) / 2.0)
        zs = np.where(front, z, 1.0)
        uv = np.stack([f * pc[:, 0] / zs + width / 2.0, f * pc[:, 1] / zs + height / 2.0], 1)
        return uv, front

    def to_dict(self) -> dict[str, Any]:
        return {"position": [round(v, 4) for v in self.position],
                "look_at": [round(v, 4) for v in self.look_at],
                "up": [round(v, 4) for v in self.up], "fov_deg": round(self.fov_deg, 2)}


Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]


def presets(workspace: Bounds, fov_deg: float = 50.0) -> dict[str, CameraPose]:
    """The named views over a workspace: ``front`` (from +x, facing the robot), ``side`` (from
    +y), ``top`` (straight down, +x up in the picture) and ``oblique`` (from +x +y, above)."""
    lo, hi = workspace
    cx, cy, floor = (lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0, lo[2]
    span = max(hi[0] - lo[0], hi[1] - lo[1], 0.2)
    # distance at which the workspace's width fills about 80 % of the picture's height
    d = 0.62 * span / math.tan(math.radians(fov_deg) / 2.0)
    aim = (cx, cy, floor + 0.15 * span)
    return {
        "front": CameraPose((cx + 0.9 * d, cy, floor + 0.5 * d), aim, fov_deg=fov_deg),
        "side": CameraPose((cx, cy + 0.9 * d, floor + 0.5 * d), aim, fov_deg=fov_deg),
        "top": CameraPose((cx, cy, floor + 1.05 * d), (cx, cy, floor), up=(1.0, 0.0, 0.0),
                          fov_deg=fov_deg),
        "oblique": CameraPose((cx + 0.8 * d, cy + 0.62 * d, floor + 0.68 * d), aim,
                              fov_deg=fov_deg),
    }


def from_frame(frame: Frame) -> CameraPose:
    """The pose of a simulator camera (OpenCV extrinsics and intrinsics of a rendered frame)."""
    ext = frame.extrinsics
    pos = (float(ext[0, 3]), float(ext[1, 3]), float(ext[2, 3]))
    fwd = (float(ext[0, 2]), float(ext[1, 2]), float(ext[2, 2]))
    up = (-float(ext[0, 1]), -float(ext[1, 1]), -float(ext[2, 1]))
    h = frame.rgb.shape[0]
    fov = 2.0 * math.degrees(math.atan(0.5 * h / float(frame.intrinsics[1, 1])))
    return CameraPose(pos, (pos[0] + fwd[0], pos[1] + fwd[1], pos[2] + fwd[2]), up, fov)


FREE_HELP = ("free:PX,PY,PZ:LX,LY,LZ[:FOV] (camera position, the point it looks at, vertical "
             "field of view in degrees; metres, world frame)")


def parse_free(view: str, fov_deg: float = 50.0) -> CameraPose:
    """``free:px,py,pz:lx,ly,lz[:fov]`` -> a camera pose. Raises ValueError with the format."""
    parts = view.split(":")
    try:
        if parts[0] != "free" or len(parts) not in (3, 4):
            raise ValueError("wrong number of parts")
        pos = tuple(float(v) for v in parts[1].split(","))
        look = tuple(float(v) for v in parts[2].split(","))
        fov = float(parts[3]) if len(parts) == 4 else fov_deg
        if len(pos) != 3 or len(look) != 3:
            raise ValueError("three numbers each")
        up = (0.0, 0.0, 1.0)
        if abs(pos[0] - look[0]) < 1e-6 and abs(pos[1] - look[1]) < 1e-6:
            up = (1.0, 0.0, 0.0)  # straight down (or up): +x is up in the picture
        return CameraPose(pos, look, up, fov)  # type: ignore[arg-type]
    except ValueError as e:
        raise ValueError(f"free view {view!r} is not {FREE_HELP}: {e}") from None


# --------------------------------------------------------------------------- meshes


def box(center: Sequence[float], half: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (8, 3) and triangles (12, 3) of an axis-aligned box, faces pointing out."""
    import numpy as np

    c = np.asarray(center, dtype=np.float32)
    h = np.asarray(half, dtype=np.float32)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                     dtype=np.float32)
    verts = c + signs * h
    faces = np.array([
        [0, 1, 3], [0, 3, 2],  # -x
        [4, 6, 7], [4, 7, 5],  # +x
        [0, 4, 5], [0, 5, 1],  # -y
        [2, 3, 7], [2, 7, 6],  # +y
        [0, 2, 6], [0, 6, 4],  # -z
        [1, 5, 7], [1, 7, 3],  # +z
    ], dtype=np.uint32)
    return verts, faces


def merge(*meshes: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    import numpy as np

    verts, faces, off = [], [], 0
    for v, f in meshes:
        verts.append(v)
        faces.append(f + off)
        off += len(v)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.uint32)


# Panda hand in the tool frame (x: finger axis, y: palm depth, z: approach, towards the
# fingertips); the tool centre point is the origin, between the finger pads.
PALM_Z = (-0.075, -0.055)
PALM_HALF = (0.06, 0.02)
STEM_Z = (-0.12, -0.075)
FINGER_Z = (-0.055, 0.012)
FINGER_HALF = (0.006, 0.01)


def hand_mesh() -> tuple[np.ndarray, np.ndarray]:
    """Palm and wrist stem (the fingers are separate nodes, they move with the opening)."""
    pz = (PALM_Z[0] + PALM_Z[1]) / 2
    sz = (STEM_Z[0] + STEM_Z[1]) / 2
    return merge(
        box((0.0, 0.0, pz), (PALM_HALF[0], PALM_HALF[1], (PALM_Z[1] - PALM_Z[0]) / 2)),
        box((0.0, 0.0, sz), (0.012, 0.012, (STEM_Z[1] - STEM_Z[0]) / 2)),
    )


def finger_mesh() -> tuple[np.ndarray, np.ndarray]:
    """One finger, centred on its node (placed at x = +-(gap/2 + half thickness))."""
    return box((0.0, 0.0, 0.0), (FINGER_HALF[0], FINGER_HALF[1],
                                 (FINGER_Z[1] - FINGER_Z[0]) / 2))


def finger_positions(gap: float) -> tuple[Vec3, Vec3]:
    g = max(0.0, min(geo.MAX_FINGER_GAP, gap)) / 2.0 + FINGER_HALF[0]
    z = (FINGER_Z[0] + FINGER_Z[1]) / 2
    return (-g, 0.0, z), (g, 0.0, z)


# --------------------------------------------------------------------------- the GUI scene


def _fmt(v: Sequence[float]) -> str:
    return "(" + ", ".join(f"{c:.3f}" for c in v) + ")"


class Stage:
    """What the viser server shows: grid, axes, point cloud, the target gripper with its gizmo,
    the real gripper, and a status line for viewers. Created once per server; :meth:`begin`
    starts a new rollout on it. Thread-safe as far as viser is (every call queues messages)."""

    def __init__(self, server: Any, *, point_size: float, grid_cell_m: float, labels: bool,
                 gizmo: bool, target_opacity: float) -> None:
        self.server = server
        self.point_size = point_size
        self.grid_cell_m = grid_cell_m
        self.labels = labels
        self.gizmo_on = gizmo
        self.target_opacity = target_opacity
        self.gizmo: Any = None
        self.floor = 0.0
        self._target: Pose | None = None
        self._handles: dict[str, Any] = {}
        self.status: Any = None
        #: bumped whenever a static node (grid, axes, cloud) changes: the agent's page then
        #: draws its cached static layer again
        self.static_version = 0
        server.scene.configure_environment_map(hdri=None)  # the HDR map costs seconds per page
        server.scene.configure_default_lights(enabled=True, cast_shadow=False)

    # ------------------------------------------------------------------ rollout
    def begin(self, title: str, workspace: Bounds, authoritative: Any) -> None:
        """Clear the previous rollout and build the static scene over ``workspace``.
        ``authoritative()`` returns the target pose a dragged gizmo snaps back to."""
        import numpy as np

        s = self.server.scene
        s.reset()
        self.static_version += 1
        self._handles.clear()
        self._target = None
        lo, hi = workspace
        self.floor = float(lo[2])
        w, d = float(hi[0] - lo[0]), float(hi[1] - lo[1])
        cx, cy = (lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0
        cell = self.grid_cell_m
        s.add_grid("/grid", width=w, height=d, plane="xy", cell_size=cell,
                   section_size=2 * cell, cell_color=(185, 185, 185), section_color=(110, 110, 110),
                   cell_thickness=1.0, section_thickness=1.4, shadow_opacity=0.0,
                   position=(cx, cy, self.floor + 0.75 * self.point_size + 0.001))
        corner = (float(hi[0]) - 0.08, float(lo[1]) + 0.08, self.floor)
        s.add_frame("/axes", axes_length=0.1, axes_radius=0.004, origin_radius=0.006,
                    position=corner)
        if self.labels:
            for name, off in (("x", (0.115, 0, 0)), ("y", (0, 0.115, 0)), ("z", (0, 0, 0.115))):
                s.add_label(f"/axes/{name}_label", name, position=off, font_screen_scale=1.1,
                            anchor="center-center")
            step = 2 * cell
            xs = np.arange(math.ceil(lo[0] / step) * step, hi[0] + 1e-9, step)
            ys = np.arange(math.ceil(lo[1] / step) * step, hi[1] + 1e-9, step)
            for i, x in enumerate(xs):  # along the +y edge, nearest the oblique view
                s.add_label(f"/ticks/x{i}", f"x {x:+.1f}", position=(float(x), float(hi[1]) + 0.03,
                            self.floor), font_screen_scale=0.75, anchor="center-center")
            for i, y in enumerate(ys):  # along the +x edge, nearest the front view
                s.add_label(f"/ticks/y{i}", f"y {y:+.1f}", position=(float(hi[0]) + 0.04,
                            float(y), self.floor), font_screen_scale=0.75,
                            anchor="center-center")
        # the target gripper: a translucent magenta hand, a drop line to the floor, a label
        hv, hf = hand_mesh()
        fv, ff = finger_mesh()
        for root, rgb, opacity in (("/target", TARGET_RGB, self.target_opacity),
                                   ("/robot", ROBOT_RGB, 1.0)):
            s.add_frame(root, show_axes=False)
            s.add_mesh_simple(f"{root}/hand", hv, hf, color=rgb, opacity=opacity,
                              flat_shading=True, cast_shadow=False, receive_shadow=False)
            for side, pos in zip(("l", "r"), finger_positions(geo.MAX_FINGER_GAP), strict=True):
                self._handles[f"{root}/finger_{side}"] = s.add_mesh_simple(
                    f"{root}/finger_{side}", fv, ff, color=rgb, opacity=opacity,
                    flat_shading=True, cast_shadow=False, receive_shadow=False, position=pos)
        if self.gizmo_on:
            g = s.add_transform_controls("/target_gizmo", scale=0.1, line_width=2.0,
                                         disable_sliders=True, depth_test=False, opacity=0.8)

            @g.on_update  # type: ignore[untyped-decorator]
            async def _snap_back(event: Any) -> None:
                # Viewers never move the target: it moves only through the harness's tools. An
                # async callback runs before viser relays the drag to the other clients, so the
                # relayed pose is already the authoritative one.
                pose = authoritative()
                if pose is not None:
                    g.position = pose.pos
                    g.wxyz = pose.quat

            self.gizmo = g
        self.status = self.status or self.server.gui.add_markdown("")
        self.status.content = f"**hevo** · {title}  \nread-only view: the agent moves the target"

    # ------------------------------------------------------------------ updates
    def set_cloud(self, xyz: np.ndarray, rgb: np.ndarray) -> None:
        self.static_version += 1
        self.server.scene.add_point_cloud("/cloud", xyz, rgb, point_size=self.point_size,
                                          point_shape="square", precision="float32",
                                          point_shading="flat")

    def _place(self, root: str, pose: Pose, gap: float) -> None:
        s = self.server.scene
        h = s.get_handle_by_name(root)
        if h is None:
            return
        h.position = pose.pos
        h.wxyz = pose.quat
        for side, pos in zip(("l", "r"), finger_positions(gap), strict=True):
            f = self._handles.get(f"{root}/finger_{side}")
            if f is not None:
                f.position = pos

    def set_target(self, pose: Pose, closed: bool) -> None:
        import numpy as np

        self._place("/target", pose, 0.0 if closed else geo.MAX_FINGER_GAP)
        if self.gizmo is not None:
            self.gizmo.position = pose.pos
            self.gizmo.wxyz = pose.quat
        x, y, z = pose.pos
        if self._target is None or self._target.pos != pose.pos:
            # updated in place (a re-added node would be drawn a frame late, at its old pose)
            s = self.server.scene
            c = 0.015
            segs = np.array([[(0.0, 0.0, max(z - self.floor, 1e-3)), (0.0, 0.0, 0.0)],
                             [(-c, 0.0, 0.0), (c, 0.0, 0.0)],
                             [(0.0, -c, 0.0), (0.0, c, 0.0)]], dtype=np.float32)
            foot = (x, y, self.floor)
            drop = self._handles.get("/target_drop")
            if drop is None:
                drop = self._handles["/target_drop"] = s.add_line_segments(
                    "/target_drop", segs, TARGET_RGB, thickness=1.5, thickness_units="screen",
                    position=foot)
            else:
                drop.points = segs
                drop.position = foot
            if self.labels:  # where the drop line meets the floor, clear of the hand
                text = f"target {_fmt(pose.pos)}"
                label = self._handles.get("/target_label")
                if label is None:
                    self._handles["/target_label"] = s.add_label(
                        "/target_label", text, position=foot, font_screen_scale=0.85,
                        anchor="top-center")
                else:
                    label.text = text
                    label.position = foot
        self._target = pose

    def set_robot(self, pose: Pose, opening: float) -> None:
        self._place("/robot", pose, opening * geo.MAX_FINGER_GAP)

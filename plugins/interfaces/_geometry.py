"""Pose maths and drawing for the camera interface (private). numpy and cv2 are imported inside
the functions so that importing this module stays cheap."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

from hevo.core import Frame, Pose

if TYPE_CHECKING:
    import numpy as np

Color = tuple[int, int, int]

#: RGB colours of the overlay; chosen to be absent from the robosuite scenes.
TARGET_COLOR: Color = (255, 0, 255)
CURRENT_COLOR: Color = (0, 230, 255)

# Panda hand outline in the tool frame (x: finger axis, y: palm depth, z: approach, towards
# the fingertips), metres. The tool centre point is the origin, between the finger pads.
_PALM_Z = -0.055
_PALM_HALF_X = 0.06
_PALM_HALF_Y = 0.02
_TIP_Z = 0.012
_STEM_Z = -0.12
MAX_FINGER_GAP = 0.08


def normalize_quat(q: Sequence[float]) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) with w >= 0. Raises ValueError for a zero or non-finite one."""
    n = math.sqrt(sum(float(v) * float(v) for v in q))
    if len(q) != 4 or not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {tuple(q)} is not a usable (w, x, y, z) rotation")
    w, x, y, z = (float(v) / n for v in q)
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    return (w, x, y, z)


def quat_mul(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def rotation_error(target: Sequence[float], current: Sequence[float]) -> tuple[float, float, float]:
    """World-frame axis-angle (radians) that turns ``current`` into ``target``."""
    w, x, y, z = quat_mul(target, (current[0], -current[1], -current[2], -current[3]))
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (0.0, 0.0, 0.0)
    angle = 2.0 * math.atan2(s, w)
    return (x / s * angle, y / s * angle, z / s * angle)


def angle_deg(target: Sequence[float], current: Sequence[float]) -> float:
    r = rotation_error(target, current)
    return math.degrees(math.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2))


def quat_to_mat(q: Sequence[float]) -> np.ndarray:
    import numpy as np

    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def clip_norm(v: Sequence[float], limit: float) -> tuple[float, float, float]:
    n = math.sqrt(sum(float(c) * float(c) for c in v))
    k = 1.0 if n <= limit or n == 0.0 else limit / n
    return (float(v[0]) * k, float(v[1]) * k, float(v[2]) * k)


def project(frame: Frame, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) of world points and a mask of those in front of the camera."""
    import numpy as np

    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    cam_to_world = frame.extrinsics
    rot, t = cam_to_world[:3, :3], cam_to_world[:3, 3]
    pc = (pts - t) @ rot  # = R^T (p - t) row-wise
    z = pc[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    uv = (pc[:, :2] / zs[:, None]) @ frame.intrinsics[:2, :2].T + frame.intrinsics[:2, 2]
    return uv, front


def _neighbour_range(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel min and max over the 3x3 neighbourhood (edges padded by replication)."""
    import numpy as np

    p = np.pad(a, 1, mode="edge")
    h, w = a.shape
    stack = [p[i:i + h, j:j + w] for i in range(3) for j in range(3)]
    return np.minimum.reduce(stack), np.maximum.reduce(stack)


def smooth_depth_mask(depth: np.ndarray, rel: float = 0.02, floor_m: float = 0.01) -> np.ndarray:
    """Pixels away from depth discontinuities. Silhouette pixels mix foreground and background
    depth and would back-project to points floating between the two."""
    import numpy as np

    lo, hi = _neighbour_range(depth)
    return np.asarray((hi - lo) < np.maximum(floor_m, rel * depth))


def erode(mask: np.ndarray) -> np.ndarray:
    """A mask shrunk by one pixel (3x3)."""
    import numpy as np

    lo, _ = _neighbour_range(mask.astype(np.uint8))
    return np.asarray(lo > 0)


def backproject(frame: Frame, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) and their rgb (N, 3) for the pixels of ``mask`` (default: all with a
    finite depth), leaving out pixels on depth discontinuities."""
    import numpy as np

    if frame.depth is None:
        raise ValueError(f"frame from {frame.camera} has no depth")
    depth = frame.depth
    valid = np.isfinite(depth) & (depth > 0) & smooth_depth_mask(depth)
    if mask is not None:
        valid &= mask
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    k = frame.intrinsics
    x = (u - k[0, 2]) * z / k[0, 0]
    y = (v - k[1, 2]) * z / k[1, 1]
    pc = np.stack([x, y, z], axis=1)
    world = pc @ frame.extrinsics[:3, :3].T + frame.extrinsics[:3, 3]
    return world, frame.rgb[v, u]


def voxel_downsample(xyz: np.ndarray, rgb: np.ndarray, voxel: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """One point per cube of side ``voxel`` (the first of each, in input order): the same
    points for the same input."""
    import numpy as np

    if len(xyz) == 0 or voxel <= 0:
        return xyz, rgb
    k = np.floor(np.asarray(xyz, dtype=np.float64) / voxel).astype(np.int64)
    k -= k.min(axis=0)
    span = k.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0**62:
        flat = (k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2]
        _, first = np.unique(flat, return_index=True)
    else:  # a cloud too wide for one integer key
        _, first = np.unique(k, axis=0, return_index=True)
    first.sort()
    return xyz[first], rgb[first]


def gripper_segments(pose: Pose, gap: float) -> np.ndarray:
    """(S, 2, 3) world-frame line segments outlining a Panda hand at ``pose`` with the fingers
    ``gap`` metres apart."""
    import numpy as np

    h = max(0.004, min(MAX_FINGER_GAP, gap)) / 2.0
    px, py, pz, sz = _PALM_HALF_X, _PALM_HALF_Y, _PALM_Z, _STEM_Z
    corners = [(-px, -py, pz), (px, -py, pz), (px, py, pz), (-px, py, pz)]
    segs = [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    for sx in (-h, h):
        for fy in (-0.008, 0.008):
            segs.append(((sx, fy, pz), (sx, fy, _TIP_Z)))
        segs.append(((sx, -0.008, _TIP_Z), (sx, 0.008, _TIP_Z)))
    segs.append(((0.0, 0.0, pz), (0.0, 0.0, sz)))
    local = np.array(segs, dtype=float)  # (S, 2, 3)
    rot = quat_to_mat(pose.quat)
    out: np.ndarray = local @ rot.T + np.asarray(pose.pos, dtype=float)
    return out


def draw_segments(img: np.ndarray, frame: Frame, segs: np.ndarray, color: Color,
                  thickness: int) -> None:
    import cv2
    import numpy as np

    uv, front = project(frame, segs.reshape(-1, 3))
    uv = uv.reshape(-1, 2, 2)
    front = front.reshape(-1, 2)
    lim = 4 * max(img.shape)
    for (a, b), ok in zip(uv, front, strict=True):
        if not ok.all() or np.abs(np.concatenate([a, b])).max() > lim:
            continue
        cv2.line(img, (round(a[0]), round(a[1])), (round(b[0]), round(b[1])), color,
                 thickness, cv2.LINE_AA)


def draw_marker(img: np.ndarray, frame: Frame, point: Sequence[float], color: Color,
                radius: int, filled: bool) -> tuple[float, float] | None:
    import cv2
    import numpy as np

    uv, front = project(frame, np.asarray([point], dtype=float))
    if not front[0] or np.abs(uv[0]).max() > 4 * max(img.shape):
        return None
    c = (round(uv[0, 0]), round(uv[0, 1]))
    cv2.circle(img, c, radius, color, -1 if filled else 2, cv2.LINE_AA)
    return (float(uv[0, 0]), float(uv[0, 1]))


def draw_drop_line(img: np.ndarray, frame: Frame, point: Sequence[float], floor_z: float,
                   color: Color) -> None:
    """A dashed line from ``point`` straight down to ``floor_z`` with a cross there: it shows
    where over the table a target is."""
    import cv2
    import numpy as np

    top = np.asarray(point, dtype=float)
    if top[2] <= floor_z + 1e-3:
        return
    n = 12
    zs = np.linspace(top[2], floor_z, n + 1)
    pts = np.stack([np.full(n + 1, top[0]), np.full(n + 1, top[1]), zs], axis=1)
    uv, front = project(frame, pts)
    if not front.all() or np.abs(uv).max() > 4 * max(img.shape):
        return
    for i in range(0, n, 2):
        a, b = uv[i], uv[i + 1]
        cv2.line(img, (round(a[0]), round(a[1])), (round(b[0]), round(b[1])), color, 1,
                 cv2.LINE_AA)
    cross = np.array([[top[0] - 0.015, top[1], floor_z], [top[0] + 0.015, top[1], floor_z],
                      [top[0], top[1] - 0.015, floor_z], [top[0], top[1] + 0.015, floor_z]])
    cuv, cfront = project(frame, cross)
    if cfront.all():
        for a, b in ((cuv[0], cuv[1]), (cuv[2], cuv[3])):
            cv2.line(img, (round(a[0]), round(a[1])), (round(b[0]), round(b[1])), color, 1,
                     cv2.LINE_AA)


def draw_axes(img: np.ndarray, frame: Frame, origin: Sequence[float], length: float) -> None:
    """World axes at ``origin``: x red, y green, z blue, each labelled."""
    import cv2
    import numpy as np

    o = np.asarray(origin, dtype=float)
    ends = np.vstack([o, o + np.eye(3) * length])
    uv, front = project(frame, ends)
    if not front.all() or np.abs(uv).max() > 4 * max(img.shape):
        return
    c0 = (round(uv[0, 0]), round(uv[0, 1]))
    for i, (name, color) in enumerate((("x", (230, 40, 40)), ("y", (40, 170, 40)),
                                       ("z", (40, 80, 230))), start=1):
        end = (round(uv[i, 0]), round(uv[i, 1]))
        cv2.arrowedLine(img, c0, end, color, 2, cv2.LINE_AA, tipLength=0.2)
        cv2.putText(img, name, (end[0] + 3, end[1] + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    color, 1, cv2.LINE_AA)


def draw_legend(img: np.ndarray, entries: list[tuple[str, Color]]) -> None:
    import cv2

    y = 6
    for text, color in entries:
        cv2.rectangle(img, (6, y), (20, y + 12), color, -1)
        cv2.putText(img, text, (25, y + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(img, text, (25, y + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255),
                    1, cv2.LINE_AA)
        y += 17


def encode(img_rgb: np.ndarray, fmt: str, quality: int) -> bytes:
    import cv2

    bgr = img_rgb[:, :, ::-1]
    if fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError(f"could not encode a {fmt} image")
    return bytes(buf.tobytes())

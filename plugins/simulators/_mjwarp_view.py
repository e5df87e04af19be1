"""Camera frames of an ``mjwarp`` world made from its state, not rendered.

A ray per pixel is cast against the primitive collision geoms of the scene (boxes, cylinders,
spheres, planes: the table, the floor, the task objects) at their poses in the world's state.
What a frame holds, exactly (``docs/simulators/mjwarp.md`` compares it with rendered frames):

* ``depth``: z-depth (metres along the optical axis) of the nearest such geom; rays that hit
  nothing read the far plane, as a rendered depth buffer does.
* ``segmentation``: the task object whose subtree owns the hit geom (the robosuite plugin's labels).
* ``rgb``: the geom's colour (its material's where it has one) shaded by the angle between the
  ray and the surface normal; no textures, no shadows, no lights.
* The robot is not in the frame (its collision geoms are meshes): nothing the arm or the gripper
  covers is hidden, and the gripper itself does not appear.
* Intrinsics and extrinsics are the robosuite plugin's (square pixels, centres at integer
  coordinates, OpenCV camera frame), so a back-projected point lands where a rendered one would.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from hevo.core import Frame

_BOX, _SPHERE, _CYL, _PLANE = 6, 2, 5, 0  # mjtGeom values used here


@dataclass
class _Prim:
    kind: int
    size: np.ndarray
    label: int
    rgb: np.ndarray
    body: str | None  # tracked body it moves with; None: static
    pos: np.ndarray  # in the body's frame (static: world)
    mat: np.ndarray
    rbound: float


def _quat_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class StateView:
    """Makes frames for one bundle's scenes (shared by the worlds of a batch)."""

    def __init__(self, bundle: Any, tracked: tuple[str, ...], geom_label: np.ndarray) -> None:
        import mujoco

        m = bundle.model
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        self.extent = float(m.stat.extent)
        self.near = float(m.vis.map.znear) * self.extent
        self.far = float(m.vis.map.zfar) * self.extent
        self.fovy = {m.camera(i).name: float(m.cam_fovy[i]) for i in range(m.ncam)}
        tracked_ids = {m.body(b).id: b for b in tracked}
        self.prims: list[_Prim] = []
        for g in range(m.ngeom):
            kind = int(m.geom_type[g])
            if kind not in (_BOX, _SPHERE, _CYL, _PLANE):
                continue
            if not (m.geom_contype[g] or m.geom_conaffinity[g]):
                continue
            chain, owner, robot = int(m.geom_bodyid[g]), None, False
            while chain != 0:
                if chain in tracked_ids:
                    owner = chain
                    break
                if m.body_dofnum[chain] > 0:
                    robot = True  # a moving body hevo does not track (the arm, the gripper)
                    break
                chain = int(m.body_parentid[chain])
            if robot:
                continue
            matid = int(m.geom_matid[g])
            rgba = m.mat_rgba[matid] if matid >= 0 else m.geom_rgba[g]
            if rgba[3] < 0.1:
                continue
            gpos, gmat = d.geom_xpos[g].copy(), d.geom_xmat[g].reshape(3, 3).copy()
            if owner is not None:
                bp, bm = d.xpos[owner], d.xmat[owner].reshape(3, 3)
                gpos, gmat = bm.T @ (gpos - bp), bm.T @ gmat
            self.prims.append(_Prim(
                kind=kind, size=m.geom_size[g].copy(), label=int(geom_label[g]),
                rgb=np.asarray(rgba[:3], dtype=np.float64),
                body=tracked_ids[owner] if owner is not None else None,
                pos=gpos, mat=gmat, rbound=float(m.geom_rbound[g])))

    def frame(self, camera: str, width: int, height: int, cam_pos: np.ndarray,
              cam_mat: np.ndarray, body_pose: Any, labels: dict[int, str], depth: bool,
              seg: bool) -> Frame:
        f = 0.5 * height / np.tan(np.deg2rad(self.fovy[camera]) / 2.0)
        cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
        rot = cam_mat @ np.diag([1.0, -1.0, -1.0])  # OpenCV camera frame in the world
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        dirs_cam = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], axis=-1)
        dirs = dirs_cam.reshape(-1, 3) @ rot.T  # world directions; t is z-depth
        n = width * height
        best = np.full(n, np.inf)
        hit = np.full(n, -1, dtype=np.int64)
        normal = np.zeros((n, 3))
        for k, p in enumerate(self.prims):
            if p.body is not None:
                bpos, bquat = body_pose(p.body)
                bm = _quat_mat(bquat)
                gpos, gmat = bpos + bm @ p.pos, bm @ p.mat
            else:
                gpos, gmat = p.pos, p.mat
            idx = self._cull(p, gpos, rot, cam_pos, f, cx, cy, width, height)
            if idx is not None and idx.size == 0:
                continue
            sel = slice(None) if idx is None else idx
            o = (cam_pos - gpos) @ gmat  # ray origin in the geom frame
            dl = dirs[sel] @ gmat
            t, nl = _intersect(p, o, dl)
            closer = t < best[sel]
            if idx is None:
                best = np.where(closer, t, best)
                hit = np.where(closer, k, hit)
                normal = np.where(closer[:, None], nl @ gmat.T, normal)
            else:
                sub = idx[closer]
                best[sub] = t[closer]
                hit[sub] = k
                normal[sub] = nl[closer] @ gmat.T
        missed = ~np.isfinite(best)
        zdepth = np.where(missed, self.far, best)
        labels_of = np.array([p.label for p in self.prims] + [0], dtype=np.int32)
        colours = np.array([p.rgb for p in self.prims] + [np.array([0.55, 0.6, 0.65])])
        shade = np.abs(np.sum(normal * dirs, axis=1)) / np.linalg.norm(dirs, axis=1)
        shade = np.where(missed, 1.0, 0.35 + 0.65 * shade)
        rgb = np.clip(colours[hit] * shade[:, None] * 255.0, 0, 255).astype(np.uint8)
        intr = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        extr = np.eye(4)
        extr[:3, :3] = rot
        extr[:3, 3] = cam_pos
        return Frame(
            camera=camera, rgb=rgb.reshape(height, width, 3),
            depth=zdepth.reshape(height, width).astype(np.float32) if depth else None,
            segmentation=labels_of[hit].reshape(height, width) if seg else None,
            intrinsics=intr, extrinsics=extr, labels=dict(labels) if seg else {})

    @staticmethod
    def _cull(p: _Prim, gpos: np.ndarray, rot: np.ndarray, cam_pos: np.ndarray, f: float,
              cx: float, cy: float, w: int, h: int) -> np.ndarray | None:
        """Pixels whose rays may hit ``p`` (its bounding sphere's image); None: all of them."""
        if p.kind == _PLANE or p.rbound <= 0:
            return None
        c = rot.T @ (gpos - cam_pos)
        r = p.rbound
        if c[2] <= r:  # the sphere reaches behind the image plane: test everything
            return None if c[2] > -r else np.zeros(0, dtype=np.int64)
        u0, v0 = f * c[0] / c[2] + cx, f * c[1] / c[2] + cy
        rad = f * r / np.sqrt(max(c[2] ** 2 - r * r, 1e-12)) + 1.0
        lo_u, hi_u = int(max(0, np.floor(u0 - rad))), int(min(w - 1, np.ceil(u0 + rad)))
        lo_v, hi_v = int(max(0, np.floor(v0 - rad))), int(min(h - 1, np.ceil(v0 + rad)))
        if lo_u > hi_u or lo_v > hi_v:
            return np.zeros(0, dtype=np.int64)
        uu, vv = np.meshgrid(np.arange(lo_u, hi_u + 1), np.arange(lo_v, hi_v + 1))
        return np.asarray((vv * w + uu).reshape(-1), dtype=np.int64)


def _intersect(p: _Prim, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter of the first hit (inf: none) and the local normal, per ray."""
    n = len(d)
    inf = np.full(n, np.inf)
    nrm = np.zeros((n, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        if p.kind == _BOX:
            s = p.size[:3]
            t1 = (-s - o) / d
            t2 = (s - o) / d
            tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
            tn = np.nanmax(tmin, axis=1)
            tf = np.nanmin(tmax, axis=1)
            ok = (tn <= tf) & (tn > 1e-6)
            ax = np.nanargmax(tmin, axis=1)
            nrm[np.arange(n), ax] = -np.sign(d[np.arange(n), ax])
            return np.where(ok, tn, inf), nrm
        if p.kind == _SPHERE:
            r = p.size[0]
            b = np.sum(o * d, axis=1)
            a = np.sum(d * d, axis=1)
            c = o @ o - r * r
            disc = b * b - a * c
            t = (-b - np.sqrt(np.maximum(disc, 0))) / a
            ok = (disc >= 0) & (t > 1e-6)
            pts = o + t[:, None] * d
            return np.where(ok, t, inf), pts / r
        if p.kind == _CYL:
            r, hh = p.size[0], p.size[1]
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = o[0] * d[:, 0] + o[1] * d[:, 1]
            c = o[0] ** 2 + o[1] ** 2 - r * r
            disc = b * b - a * c
            ts = (-b - np.sqrt(np.maximum(disc, 0))) / a
            zs = o[2] + ts * d[:, 2]
            side = (disc >= 0) & (ts > 1e-6) & (np.abs(zs) <= hh)
            tc = np.where(d[:, 2] < 0, (hh - o[2]) / d[:, 2], (-hh - o[2]) / d[:, 2])
            xc, yc = o[0] + tc * d[:, 0], o[1] + tc * d[:, 1]
            cap = (tc > 1e-6) & (xc ** 2 + yc ** 2 <= r * r)
            t = np.where(side, ts, inf)
            t = np.where(cap & (tc < t), tc, t)
            use_cap = cap & (tc <= t)
            pts = o + np.where(np.isfinite(t), t, 0)[:, None] * d
            nrm[:, 0] = np.where(use_cap, 0, pts[:, 0] / r)
            nrm[:, 1] = np.where(use_cap, 0, pts[:, 1] / r)
            nrm[:, 2] = np.where(use_cap, -np.sign(d[:, 2]), 0)
            return t, nrm
        # plane: z = 0 of its frame, facing +z; size (x, y) half extents, 0 = unbounded
        t = -o[2] / d[:, 2]
        x, y = o[0] + t * d[:, 0], o[1] + t * d[:, 1]
        ok = (t > 1e-6) & (d[:, 2] < 0)
        if p.size[0] > 0:
            ok &= np.abs(x) <= p.size[0]
        if p.size[1] > 0:
            ok &= np.abs(y) <= p.size[1]
        nrm[:, 2] = 1.0
        return np.where(ok, t, inf), nrm

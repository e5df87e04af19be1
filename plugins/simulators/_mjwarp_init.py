"""Initial states of the ``mjwarp`` simulator's cases: robosuite's reset, re-done without robosuite.

The ``robosuite`` plugin starts case ``(task, seed)`` by re-seeding the environment's generator
with ``np.random.default_rng(seed)`` and calling a soft ``reset()``. robosuite then draws, from that
one generator and in this order: the arm's joint noise (``Robot.reset``: ``standard_normal(7) *
magnitude``), then each placement sampler's objects (``UniformRandomSampler.sample``: x, y, then
the rotation angle, rejection-sampling overlaps). The state it starts from is ``mj_resetData``'s
(``qpos0``, zero velocities) with the arm, the gripper and the objects' free joints overwritten.
NutAssemblySquare then parks the unused nut at ``(10, 10, 10)``.

:func:`initial_qpos` repeats those draws and assignments with the same generator calls in the same
order and the same arithmetic, so the start is bit-identical to robosuite's (the tests compare them
case by case). The samplers' parameters come from the bundle (``meta["placement"]``), read off
robosuite's own sampler objects when the bundle was exported.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class PlacementError(RuntimeError):
    """robosuite's RandomizationError: 5000 draws found no valid placement."""


def _sample_quat(s: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    rot = s["rotation"]
    if rot is None:
        angle = rng.uniform(high=2 * np.pi, low=0)
    elif isinstance(rot, list):
        angle = rng.uniform(high=max(rot), low=min(rot))
    else:
        angle = rot
    axis = s["rotation_axis"]
    c, sn = np.cos(angle / 2), np.sin(angle / 2)
    if axis == "x":
        return np.array([c, sn, 0, 0])
    if axis == "y":
        return np.array([c, 0, sn, 0])
    if axis == "z":
        return np.array([c, 0, 0, sn])
    raise ValueError(f"rotation axis {axis!r}")


def _uniform_sample(s: dict[str, Any], placed: dict[str, tuple[Any, Any, dict[str, Any]]],
                    rng: np.random.Generator) -> None:
    """robosuite's ``UniformRandomSampler.sample`` (reference None or a point; on_top)."""
    args = s.get("sample_args") or {}
    reference = args.get("reference")
    on_top = args.get("on_top", True)
    if reference is None:
        base = s["reference_pos"]
    elif isinstance(reference, str):
        ref_pos, _, ref_obj = placed[reference]
        base = np.array(ref_pos)
        if on_top:
            base = base + np.array((0, 0, ref_obj["top_offset"][-1]))
    else:
        base = np.array(reference)
    for obj in s["objects"]:
        if obj.get("init_quat") is not None:
            raise NotImplementedError("placement of objects with an init_quat")
        r = obj["horizontal_radius"]
        bottom = obj["bottom_offset"]
        for _ in range(5000):
            lo, hi = s["x_range"]
            if s["ensure_object_boundary_in_range"]:
                lo, hi = lo + r, hi - r
            x = rng.uniform(high=hi, low=lo) + base[0]
            lo, hi = s["y_range"]
            if s["ensure_object_boundary_in_range"]:
                lo, hi = lo + r, hi - r
            y = rng.uniform(high=hi, low=lo) + base[1]
            z = s["z_offset"] + base[2]
            if on_top:
                z -= bottom[-1]
            ok = True
            if s["ensure_valid_placement"]:
                for (ox, oy, oz), _, other in placed.values():
                    if (np.linalg.norm((x - ox, y - oy)) <= other["horizontal_radius"] + r
                            and z - oz <= other["top_offset"][-1] - bottom[-1]):
                        ok = False
                        break
            if ok:
                placed[obj["name"]] = ((x, y, z), _sample_quat(s, rng), obj)
                break
        else:
            raise PlacementError(f"cannot place {obj['name']}")


def initial_qpos(meta: dict[str, Any], model: Any, seed: int, init_noise: float) -> np.ndarray:
    """The joint positions robosuite's soft reset gives case ``seed`` (velocities are zero)."""
    rng = np.random.default_rng(seed)
    qpos = np.array(model.qpos0, dtype=np.float64)
    robot = meta["robot"]
    init = np.array(robot["init_qpos"])
    noise = rng.standard_normal(len(init)) * init_noise
    init = init + noise
    for name, v in zip(robot["arm_joints"], init, strict=True):
        qpos[model.joint(name).qposadr[0]] = v
    for name, v in zip(robot["gripper_joints"], robot["gripper_init_qpos"], strict=True):
        qpos[model.joint(name).qposadr[0]] = v
    placed: dict[str, tuple[Any, Any, dict[str, Any]]] = {}
    for s in meta["placement"]:
        _uniform_sample(s, placed, rng)
    for pos, quat, obj in placed.values():
        adr = model.joint(obj["joint"]).qposadr[0]
        qpos[adr:adr + 7] = np.concatenate([np.array(pos), np.array(quat)])
    for joint in meta["detector"].get("cleared", []):
        adr = model.joint(joint).qposadr[0]
        qpos[adr:adr + 7] = np.array((10, 10, 10, 1, 0, 0, 0))
    return qpos

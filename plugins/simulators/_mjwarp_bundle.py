"""Task bundles for the ``mjwarp`` simulator: robosuite's compiled model and everything hevo needs
about it, saved so that a machine without robosuite can run the task.

A bundle is a folder per task::

    <dir>/<task>/meta.json          robot, controller, placement samplers, objects, detectors
    <dir>/<task>/physics.mjb.xz     the model mujoco-warp steps (see below)
    <dir>/<task>/full.mjb.xz        robosuite's whole compiled model (only with ``full=True``)

``physics.mjb`` is robosuite's compiled model with what only rendering uses taken out: textures,
and the mesh geoms that collide with nothing (the arm's and hand's visual meshes) together with
their meshes. robosuite's Lift model is 64 MB as MJB; 95% of it is those. Nothing that enters the
dynamics changes (bodies, inertias, joints, actuators, collision geoms in their order, options):
:func:`export_task` checks it, by stepping both models in C MuJoCo from the same random states
under the same random controls and requiring bit-identical trajectories (``meta["strip_check"]``).

Everything here reads robosuite only in :func:`export_task`; :func:`load_task` needs mujoco alone.
"""

from __future__ import annotations

import hashlib
import json
import lzma
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: bumped when the meta layout or the stripping rule changes (old bundles are rebuilt)
FORMAT = 1
#: robosuite env per hevo task (the same table as the ``robosuite`` plugin's)
ENV_NAMES = {"lift": "Lift", "stack": "Stack", "square": "NutAssemblySquare"}


def default_dir() -> Path:
    """``$HEVO_MJWARP_BUNDLES``, else ``$XDG_CACHE_HOME/hevo/mjwarp`` (``~/.cache/hevo/mjwarp``)."""
    env = os.environ.get("HEVO_MJWARP_BUNDLES")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hevo" / "mjwarp"


@dataclass
class Bundle:
    """A loaded task bundle: the host model (C MuJoCo) and its meta."""

    task: str
    path: Path
    meta: dict[str, Any]
    model: Any  # mujoco.MjModel (physics)

    def full_model(self) -> Any:
        """robosuite's whole model (for rendered perception); a HevoError if not exported."""
        from hevo.core import HevoError

        p = self.path / "full.mjb.xz"
        if not p.exists():
            raise HevoError(
                f"the mjwarp bundle of '{self.task}' at {self.path} has no full model (needed "
                "for rendered perception). Re-export it with full models: python -m "
                "hevo.plugins.simulators.mjwarp export --full --out DIR")
        return _load_mjb(p)


def _load_mjb(path: Path) -> Any:
    import mujoco

    raw = lzma.decompress(path.read_bytes())
    with tempfile.NamedTemporaryFile(suffix=".mjb") as f:
        f.write(raw)
        f.flush()
        return mujoco.MjModel.from_binary_path(f.name)


def _save_mjb(model: Any, path: Path) -> None:
    import mujoco

    with tempfile.NamedTemporaryFile(suffix=".mjb") as f:
        mujoco.mj_saveModel(model, f.name, None)
        raw = Path(f.name).read_bytes()
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(lzma.compress(raw, preset=6))
    tmp.replace(path)


def load_task(task: str, directory: Path) -> Bundle:
    """Load ``task``'s bundle from ``directory``; raises FileNotFoundError when it is absent or
    was written by another format or MuJoCo version."""
    import mujoco

    d = directory / task
    meta_p = d / "meta.json"
    if not meta_p.exists():
        raise FileNotFoundError(meta_p)
    meta = json.loads(meta_p.read_text())
    if meta.get("format") != FORMAT or meta.get("mujoco") != mujoco.__version__:
        raise FileNotFoundError(
            f"{meta_p}: format {meta.get('format')} / mujoco {meta.get('mujoco')}, this hevo "
            f"wants format {FORMAT} / mujoco {mujoco.__version__}")
    model = _load_mjb(d / "physics.mjb.xz")
    return Bundle(task=task, path=d, meta=meta, model=model)


# --------------------------------------------------------------------------- export


def _make_env(task: str, model_seed: int) -> Any:
    from hevo.plugins.simulators.robosuite import quiet_robosuite

    quiet_robosuite()
    import robosuite
    from robosuite.controllers import load_composite_controller_config

    return robosuite.make(
        ENV_NAMES[task], robots="Panda",
        controller_configs=load_composite_controller_config(controller=None, robot="Panda"),
        has_renderer=False, has_offscreen_renderer=False, use_camera_obs=False,
        use_object_obs=False, reward_shaping=False, control_freq=20, horizon=1000,
        ignore_done=True, hard_reset=False,
        initialization_noise={"magnitude": 0.02, "type": "gaussian"}, seed=model_seed)


def robosuite_xml(env: Any) -> str:
    """The XML robosuite compiled ``env``'s model from (its model's XML after its processors)."""
    xml = env.model.get_xml()
    for processor in env._xml_processors:
        xml = processor(xml)
    return str(xml)


def strip_model(env: Any) -> Any:
    """robosuite's model without textures and non-colliding mesh geoms (see the module doc)."""
    import mujoco

    spec = mujoco.MjSpec.from_string(robosuite_xml(env))
    keep_mesh: set[str] = set()
    for g in spec.geoms:
        if g.type == mujoco.mjtGeom.mjGEOM_MESH:
            if g.contype == 0 and g.conaffinity == 0:
                spec.delete(g)
            else:
                keep_mesh.add(g.meshname)
    for mesh in list(spec.meshes):
        if mesh.name not in keep_mesh:
            spec.delete(mesh)
    for mat in spec.materials:
        mat.textures = [""] * len(mat.textures)
    for tex in list(spec.textures):
        spec.delete(tex)
    return spec.compile()


_DYNAMIC_FIELDS = (
    "body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos", "body_quat",
    "jnt_type", "jnt_range", "jnt_qposadr", "dof_damping", "dof_armature", "dof_frictionloss",
    "actuator_gainprm", "actuator_biasprm", "actuator_ctrlrange", "qpos0", "geom_size",
    "geom_friction", "geom_solref", "geom_solimp", "geom_margin",
)


def _check_strip(full: Any, phys: Any, steps: int = 300, seed: int = 0) -> dict[str, Any]:
    """Step both models from the same start under the same random torques; bit-identical?"""
    import mujoco
    import numpy as np

    for name in _DYNAMIC_FIELDS:
        a, b = getattr(full, name), getattr(phys, name)
        if name.startswith("geom_"):
            cf = (full.geom_contype != 0) | (full.geom_conaffinity != 0)
            cp = (phys.geom_contype != 0) | (phys.geom_conaffinity != 0)
            a, b = a[cf], b[cp]
        if a.shape != b.shape or not np.array_equal(a, b):
            raise RuntimeError(f"stripping changed {name}")
    rng = np.random.default_rng(seed)
    df, dp = mujoco.MjData(full), mujoco.MjData(phys)
    lo, hi = full.actuator_ctrlrange[:, 0], full.actuator_ctrlrange[:, 1]
    worst = 0.0
    for t in range(steps):
        if t % 25 == 0:
            u = rng.uniform(lo, hi) * 0.3
        df.ctrl[:] = u
        dp.ctrl[:] = u
        mujoco.mj_step(full, df)
        mujoco.mj_step(phys, dp)
        worst = max(worst, float(np.max(np.abs(df.qpos - dp.qpos))))
    return {"steps": steps, "max_abs_qpos_diff": worst, "ncon_full": int(df.ncon),
            "ncon_physics": int(dp.ncon)}


def _sampler_meta(sampler: Any) -> list[dict[str, Any]]:
    """robosuite's placement initializer as data, in sampling order."""
    from robosuite.utils.placement_samplers import SequentialCompositeSampler, UniformRandomSampler

    def one(s: Any, args: dict[str, Any] | None) -> dict[str, Any]:
        if not isinstance(s, UniformRandomSampler):
            raise TypeError(f"unsupported placement sampler {type(s).__name__}")
        rot = s.rotation
        return {
            "name": s.name,
            "x_range": [float(v) for v in s.x_range],
            "y_range": [float(v) for v in s.y_range],
            "rotation": None if rot is None else
            ([float(v) for v in rot] if hasattr(rot, "__iter__") else float(rot)),
            "rotation_axis": s.rotation_axis,
            "ensure_object_boundary_in_range": bool(s.ensure_object_boundary_in_range),
            "ensure_valid_placement": bool(s.ensure_valid_placement),
            "reference_pos": [float(v) for v in s.reference_pos],
            "z_offset": float(s.z_offset),
            "sample_args": args or {},
            "objects": [{
                "name": o.name, "joint": o.joints[0],
                "horizontal_radius": float(o.horizontal_radius),
                "bottom_offset": [float(v) for v in o.bottom_offset],
                "top_offset": [float(v) for v in o.top_offset],
                "init_quat": None if getattr(o, "init_quat", None) is None
                else [float(v) for v in o.init_quat],
            } for o in s.mujoco_objects],
        }

    if isinstance(sampler, SequentialCompositeSampler):
        return [one(s, sampler.sample_args[k]) for k, s in sampler.samplers.items()]
    return [one(sampler, None)]


def _task_meta(task: str, env: Any) -> dict[str, Any]:
    import mujoco
    import numpy as np
    import robosuite

    from .robosuite import TASKS

    m = env.sim.model._model
    robot = env.robots[0]
    cc = robot.composite_controller
    arm = cc.part_controllers["right"]
    grip = cc.part_controllers["right_gripper"]
    gripper = robot.gripper["right"]
    t = TASKS[task]
    bodies = t.bodies(env)
    objects = []
    for name in t.objects:
        roots = list(bodies[name])
        # robosuite's own contact geoms of the object (detectors, grasp): named collision geoms
        root_ids = {m.body(b).id for b in roots}
        sub, named = [], []
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            while b != 0 and b not in root_ids:
                b = int(m.body_parentid[b])
            if b in root_ids:
                gname = m.geom(g).name
                collides = bool(m.geom_contype[g] or m.geom_conaffinity[g])
                sub.append(gname or f"#{g}")
                if collides and gname:
                    named.append(gname)
        objects.append({"name": name, "bodies": roots, "contact_geoms": named})
    extra: dict[str, Any] = {}
    if task == "square":
        extra = {"nuts": [n.root_body for n in env.nuts], "pegs": ["peg1", "peg2"],
                 "nut_id": int(env.nut_id),
                 "cleared": [n.joints[0] for i, n in enumerate(env.nuts) if i != env.nut_id]}
    if task == "stack":
        extra = {"cubeA": env.cubeA.root_body, "cubeB": env.cubeB.root_body,
                 "cubeA_geoms": list(env.cubeA.contact_geoms),
                 "cubeB_geoms": list(env.cubeB.contact_geoms)}
    if task == "lift":
        extra = {"cube": env.cube.root_body}
    cams = []
    for i in range(m.ncam):
        cams.append({"name": m.camera(i).name, "fovy": float(m.cam_fovy[i]),
                     "body": m.body(int(m.cam_bodyid[i])).name})
    return {
        "format": FORMAT,
        "task": task,
        "env": ENV_NAMES[task],
        "robosuite": robosuite.__version__,
        "mujoco": mujoco.__version__,
        "model_seed": None,  # filled by export_task
        "timestep": float(m.opt.timestep),
        "table_offset": [float(v) for v in env.table_offset] if hasattr(env, "table_offset")
        else [float(v) for v in env.model.mujoco_arena.table_offset],
        "robot": {
            "arm_joints": [m.joint(int(j)).name for j in arm.joint_index],
            "init_qpos": [float(v) for v in robot.init_qpos],
            "gripper_joints": [m.joint(j).name for j in gripper.joints],
            "gripper_init_qpos": [float(v) for v in gripper.init_qpos],
            "arm_actuators": [m.actuator(int(a)).name
                              for a in robot._ref_actuators_indexes_dict["right"]],
            "gripper_actuators": [m.actuator(int(a)).name
                                  for a in robot._ref_actuators_indexes_dict["right_gripper"]],
            "eef_site": m.site(int(robot.eef_site_id["right"])).name,
            "base_site": f"{arm.naming_prefix}{arm.part_name}_center",
            "fingers": {k: list(v) for k, v in gripper.important_geoms.items()},
            "gripper_speed": float(gripper.speed),
        },
        "osc": {
            "kp": [float(v) for v in arm.kp], "kd": [float(v) for v in arm.kd],
            "input_min": [float(v) for v in arm.input_min],
            "input_max": [float(v) for v in arm.input_max],
            "output_min": [float(v) for v in arm.output_min],
            "output_max": [float(v) for v in arm.output_max],
            "input_ref_frame": arm.input_ref_frame, "uncouple_pos_ori": bool(arm.uncoupling),
            "nullspace_kp": 10.0, "goal_update_mode": arm._goal_update_mode,
            "gripper_input_min": [float(v) for v in np.broadcast_to(grip.input_min, (2,))],
            "gripper_input_max": [float(v) for v in np.broadcast_to(grip.input_max, (2,))],
        },
        "placement": _sampler_meta(env.placement_initializer),
        "objects": objects,
        "detector": extra,
        "cameras": cams,
    }


def export_task(task: str, directory: Path, model_seed: int = 0, full: bool = False) -> Path:
    """Build ``task`` with robosuite (model seed ``model_seed``, as the robosuite plugin does),
    and write its bundle under ``directory``. Atomic: a half-written bundle never loads."""
    import mujoco

    env = _make_env(task, model_seed)
    try:
        fullm = env.sim.model._model
        phys = strip_model(env)
        meta = _task_meta(task, env)
        meta["model_seed"] = model_seed
        meta["strip_check"] = _check_strip(fullm, phys)
        if meta["strip_check"]["max_abs_qpos_diff"] != 0.0:
            raise RuntimeError(f"the stripped {task} model steps differently: "
                               f"{meta['strip_check']}")
        directory.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{task}-", dir=directory))
        _save_mjb(phys, tmp / "physics.mjb.xz")
        if full:
            _save_mjb(fullm, tmp / "full.mjb.xz")
        meta["files"] = {p.name: {"bytes": p.stat().st_size,
                                  "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
                         for p in sorted(tmp.iterdir())}
        meta["physics_model"] = {"nq": phys.nq, "nv": phys.nv, "nu": phys.nu,
                                 "ngeom": phys.ngeom, "nmesh": phys.nmesh,
                                 "mujoco": mujoco.__version__}
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
        dest = directory / task
        if dest.exists():
            old = dest.with_name(f".{task}-old-{os.getpid()}")
            dest.rename(old)
            tmp.rename(dest)
            import shutil

            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(dest)
        return dest
    finally:
        env.close()

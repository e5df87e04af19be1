"""N worlds of one task stepped together by mujoco-warp, with robosuite's controller.

One :class:`WorldBatch` per task and simulator instance. Scenes (one per open case) own a world
slot each; :meth:`WorldBatch.submit` hands the slot's action for the next control step and blocks
until a control step that included it has run. A single stepper thread does all device work:

* it waits for the first pending action, then keeps gathering while the worlds that stepped last
  time are still coming back (each new arrival extends the wait by ``gather_s``); a world whose
  rollout is elsewhere (an agent thinking, a harness computing) is not waited for;
* every world in the step gets its new goal (``set_goal``); the others are *frozen* (their state
  is put back after the step: the episode's clock does not run while its agent thinks, as in the
  ``robosuite`` plugin) or, with ``idle="hold"``, step on under the goal they have;
* after the step one row of floats per world (:class:`Layout`) comes back to the host; scene
  queries read their own row only, and a row only changes in a step its scene is blocked in.

The control step is robosuite's: ``control_dt / timestep`` physics steps, each ``step1``, the
controller (the goal set at the first one only), ``step2`` (``lite_physics``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._mjwarp_bundle import Bundle


@dataclass(frozen=True)
class Layout:
    """Offsets into a world's observation row."""

    nq: int
    nv: int
    bodies: tuple[str, ...]
    cams: tuple[str, ...]
    nclass: int

    @property
    def time(self) -> int:
        return 0

    @property
    def eef_pos(self) -> slice:
        return slice(1, 4)

    @property
    def eef_mat(self) -> slice:
        return slice(4, 13)

    @property
    def qpos(self) -> slice:
        return slice(13, 13 + self.nq)

    @property
    def qvel(self) -> slice:
        a = 13 + self.nq
        return slice(a, a + self.nv)

    def body(self, name: str) -> slice:
        a = 13 + self.nq + self.nv + 7 * self.bodies.index(name)
        return slice(a, a + 7)

    def cam(self, name: str) -> slice:
        a = 13 + self.nq + self.nv + 7 * len(self.bodies) + 12 * self.cams.index(name)
        return slice(a, a + 12)

    @property
    def touch(self) -> slice:
        a = 13 + self.nq + self.nv + 7 * len(self.bodies) + 12 * len(self.cams)
        return slice(a, a + self.nclass * self.nclass)

    @property
    def width(self) -> int:
        return int(self.touch.stop)


#: geom classes of the contact summary (object classes follow: 2 per object label)
LEFT_PAD, RIGHT_PAD, LEFT_FINGER, RIGHT_FINGER = 1, 2, 3, 4
FIRST_OBJECT = 5


def geom_classes(bundle: Bundle) -> tuple[np.ndarray, dict[str, tuple[int, int]]]:
    """Class per geom (0: not tracked) and per task object its (named, other) collision classes.

    Named collision geoms are robosuite's ``contact_geoms`` (detectors, grasp); the others of the
    object's subtree only count for :meth:`Scene.contacts` (the robosuite plugin's rule)."""
    m = bundle.model
    meta = bundle.meta
    cls = np.zeros(m.ngeom, dtype=np.int32)
    fingers = meta["robot"]["fingers"]
    for key, c in (("left_finger", LEFT_FINGER), ("right_finger", RIGHT_FINGER),
                   ("left_fingerpad", LEFT_PAD), ("right_fingerpad", RIGHT_PAD)):
        for name in fingers[key]:
            if cls[m.geom(name).id] == 0 or c in (LEFT_PAD, RIGHT_PAD):
                cls[m.geom(name).id] = c
    per_obj: dict[str, tuple[int, int]] = {}
    for i, obj in enumerate(meta["objects"]):
        named, other = FIRST_OBJECT + 2 * i, FIRST_OBJECT + 2 * i + 1
        per_obj[obj["name"]] = (named, other)
        roots = {m.body(b).id for b in obj["bodies"]}
        names = set(obj["contact_geoms"])
        for g in range(m.ngeom):
            if not (m.geom_contype[g] or m.geom_conaffinity[g]):
                continue
            b = int(m.geom_bodyid[g])
            while b != 0 and b not in roots:
                b = int(m.body_parentid[b])
            if b in roots:
                cls[g] = named if m.geom(g).name in names else other
    # robosuite's stack detector asks cubeA against cubeB by their contact geoms: covered above
    return cls, per_obj


def tracked_bodies(bundle: Bundle) -> tuple[str, ...]:
    meta = bundle.meta
    names: list[str] = []
    for obj in meta["objects"]:
        names += obj["bodies"]
    det = meta["detector"]
    for key in ("cube", "cubeA", "cubeB"):
        if key in det:
            names.append(det[key])
    names += det.get("nuts", []) + det.get("pegs", [])
    return tuple(dict.fromkeys(names))


class WorldBatch:
    """``nworld`` worlds of one task on one device (see the module doc)."""

    def __init__(self, bundle: Bundle, nworld: int, device: str, control_dt: float,
                 idle: str = "freeze", nconmax: int = 64, njmax: int = 256,
                 gather_s: float = 0.005, graph: bool = True) -> None:
        import mujoco
        import mujoco_warp as mjw
        import warp as wp

        from . import _mjwarp_kernels as K

        wp.config.quiet = True
        wp.init()
        self.bundle = bundle
        self.nworld = nworld
        self.idle = idle
        self.gather_s = gather_s
        self._wp, self._mjw, self._K = wp, mjw, K
        if device == "auto":
            device = "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
        self.device = device
        mjm = bundle.model
        self.mjm = mjm
        self.nsub = max(1, round(control_dt / mjm.opt.timestep))
        meta = bundle.meta
        robot = meta["robot"]
        osc = meta["osc"]
        self.arm_qadr = np.array([mjm.joint(j).qposadr[0] for j in robot["arm_joints"]], np.int32)
        self.arm_dof = np.array([mjm.joint(j).dofadr[0] for j in robot["arm_joints"]], np.int32)
        self.arm_jnt = np.array([mjm.joint(j).id for j in robot["arm_joints"]], np.int32)
        self.arm_act = np.array([mjm.actuator(a).id for a in robot["arm_actuators"]], np.int32)
        self.grip_act_ids = np.array([mjm.actuator(a).id for a in robot["gripper_actuators"]],
                                     np.int32)
        self.finger_qadr = np.array([mjm.joint(j).qposadr[0] for j in robot["gripper_joints"]],
                                    np.int32)
        self.eef = int(mjm.site(robot["eef_site"]).id)
        self.base = int(mjm.site(robot["base_site"]).id)
        in_min, in_max = np.array(osc["input_min"]), np.array(osc["input_max"])
        out_min, out_max = np.array(osc["output_min"]), np.array(osc["output_max"])
        self.in_min, self.in_max = in_min, in_max
        self.scale = np.abs(out_max - out_min) / np.abs(in_max - in_min)
        self.in_mid, self.out_mid = (in_max + in_min) / 2.0, (out_max + out_min) / 2.0
        cls, self.object_classes = geom_classes(bundle)
        self.nclass = FIRST_OBJECT + 2 * len(meta["objects"])
        self.layout = Layout(nq=mjm.nq, nv=mjm.nv, bodies=tracked_bodies(bundle),
                             cams=tuple(mjm.camera(i).name for i in range(mjm.ncam)),
                             nclass=self.nclass)

        with wp.ScopedDevice(device):
            # no forward at qpos0: the objects' default poses interpenetrate (square: 142
            # contacts); every world is reset to a case before anything reads it
            mjd = mujoco.MjData(mjm)
            self.m = mjw.put_model(mjm)
            self.d = mjw.put_data(mjm, mjd, nworld=nworld, nconmax=nconmax, njmax=njmax)
            f32 = float
            self._mode = wp.zeros(nworld, dtype=int)
            self._reset_mask = wp.zeros(nworld, dtype=int)
            self._action = wp.zeros((nworld, 6), dtype=f32)
            self._grip_sign = wp.zeros(nworld, dtype=f32)
            self._goal_pos = wp.zeros(nworld, dtype=wp.vec3)
            self._goal_ori = wp.zeros(nworld, dtype=wp.mat33)
            self._grip = wp.zeros(nworld, dtype=wp.vec2)
            self._q0 = wp.zeros((nworld, 7), dtype=f32)
            self._qpos_new = wp.zeros((nworld, mjm.nq), dtype=f32)
            self._touch = wp.zeros((nworld, self.nclass * self.nclass), dtype=f32)
            self._out = wp.zeros((nworld, self.layout.width), dtype=f32)
            self._save = {k: wp.zeros(getattr(self.d, k).shape, dtype=f32)
                          for k in ("qpos", "qvel", "act", "qacc_warmstart")}
            self._save_time = wp.zeros(nworld, dtype=f32)
            self._geom_class = wp.array(cls, dtype=int)
            self._bodies = wp.array(np.array([mjm.body(b).id for b in self.layout.bodies],
                                             np.int32), dtype=int)
            self._arm_qadr = wp.array(self.arm_qadr, dtype=int)
            self._arm_dof = wp.array(self.arm_dof, dtype=int)
            self._arm_jnt = wp.array(self.arm_jnt, dtype=int)
            self._arm_act = wp.array(self.arm_act, dtype=int)
            self._grip_ids = wp.array(self.grip_act_ids, dtype=int)
        lo = mjm.actuator_ctrlrange[self.arm_act]
        glo = mjm.actuator_ctrlrange[self.grip_act_ids]
        self._consts = dict(
            kp=K.vec6(*osc["kp"]), kd=K.vec6(*osc["kd"]), null_kp=float(osc["nullspace_kp"]),
            arm_lo=K.vec7(*lo[:, 0]), arm_hi=K.vec7(*lo[:, 1]),
            grip_lo=wp.vec2(*glo[:, 0]), grip_hi=wp.vec2(*glo[:, 1]))
        self._goal_consts = dict(
            in_min=K.vec6(*in_min), in_max=K.vec6(*in_max), scale=K.vec6(*self.scale),
            in_mid=K.vec6(*self.in_mid), out_mid=K.vec6(*self.out_mid),
            grip_speed=float(robot["gripper_speed"]))
        self.obs = np.zeros((nworld, self.layout.width), dtype=np.float64)
        self._graph: Any = None
        self._graph_ok = graph and self.device.startswith("cuda")
        # scheduling state (guarded by _cond)
        self._cond = threading.Condition()
        self._pending: dict[int, tuple[np.ndarray, float]] = {}
        self._resets: dict[int, np.ndarray] = {}
        self._events = [threading.Event() for _ in range(nworld)]
        self._attached = np.zeros(nworld, dtype=bool)
        self._expected: set[int] = set()
        self._free = list(range(nworld - 1, -1, -1))
        self._closed = False
        self._error: BaseException | None = None
        self.steps = 0  # control steps run
        self.world_steps = 0  # worlds that took a new action, summed over control steps
        self._thread = threading.Thread(target=self._loop, name="mjwarp-stepper", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ slots

    def acquire(self) -> int:
        with self._cond:
            if not self._free:
                raise RuntimeError(
                    f"all {self.nworld} worlds of this batch are in use; raise simulator.worlds "
                    "or run fewer rollouts at once")
            w = self._free.pop()
            self._attached[w] = True
            return w

    def release(self, w: int) -> None:
        with self._cond:
            if self._attached[w]:
                self._attached[w] = False
                self._expected.discard(w)
                self._free.append(w)

    # ------------------------------------------------------------------ requests

    def _wait(self, w: int) -> None:
        ev = self._events[w]
        while not ev.wait(1.0):
            if self._error is not None or self._closed:
                break
        if self._error is not None:
            raise RuntimeError(f"the mjwarp stepper failed: {self._error!r}") from self._error

    def reset(self, w: int, qpos: np.ndarray) -> None:
        """Start world ``w`` from ``qpos`` (zero velocity); returns when its row is fresh."""
        with self._cond:
            self._events[w].clear()
            self._resets[w] = np.asarray(qpos, dtype=np.float64)
            self._pending.pop(w, None)
            self._cond.notify_all()
        self._wait(w)

    def submit(self, w: int, action: Sequence[float], grip: float) -> None:
        """Queue world ``w``'s controller input (6 values in the controller's input units, base
        frame; the gripper's sign) and block until a control step with it has run."""
        a = np.asarray(action, dtype=np.float64)
        with self._cond:
            self._events[w].clear()
            self._pending[w] = (a, float(grip))
            self._cond.notify_all()
        self._wait(w)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(5)

    # ------------------------------------------------------------------ the stepper thread

    def _loop(self) -> None:
        try:
            while True:
                with self._cond:
                    while not (self._pending or self._resets or self._closed):
                        self._cond.wait()
                    if self._closed:
                        return
                    if self._resets:
                        resets, self._resets = self._resets, {}
                        batch: dict[int, tuple[np.ndarray, float]] = {}
                    else:
                        resets = {}
                        last, n = time.monotonic(), len(self._pending)
                        while not self._expected.issubset(self._pending) and not self._resets:
                            left = last + self.gather_s - time.monotonic()
                            if left <= 0:
                                break
                            self._cond.wait(left)
                            if len(self._pending) > n:
                                last, n = time.monotonic(), len(self._pending)
                        batch, self._pending = self._pending, {}
                if resets:
                    self._do_resets(resets)
                    done = list(resets)
                else:
                    self._do_step(batch)
                    done = list(batch)
                    with self._cond:
                        self._expected = {w for w in batch if self._attached[w]}
                for w in done:
                    self._events[w].set()
        except BaseException as e:  # surfaced to every waiting scene
            self._error = e
            for ev in self._events:
                ev.set()

    def _download(self, worlds: Sequence[int] | np.ndarray) -> None:
        out = self._out.numpy()
        idx = np.asarray(list(worlds), dtype=np.int64)
        self.obs[idx] = out[idx]

    def _gather(self) -> None:
        wp, K, d = self._wp, self._K, self.d
        lay = self.layout
        wp.launch(K.clear_touch, dim=(self.nworld, self.nclass * self.nclass), inputs=[self._touch])
        wp.launch(K.mark_touch, dim=d.naconmax,
                  inputs=[d.nacon, d.contact.worldid, d.contact.geom, self._geom_class,
                          self.nclass, self._touch])
        wp.launch(K.gather, dim=self.nworld,
                  inputs=[d.qpos, d.qvel, d.time, d.site_xpos, d.site_xmat, self.eef, d.xpos,
                          d.xquat, self._bodies, d.cam_xpos, d.cam_xmat, self._touch, lay.nq,
                          lay.nv, len(lay.bodies), len(lay.cams), self.nclass * self.nclass,
                          self._out])

    def _do_resets(self, resets: dict[int, np.ndarray]) -> None:
        wp, K, mjw, d, m = self._wp, self._K, self._mjw, self.d, self.m
        mask = np.zeros(self.nworld, np.int32)
        qnew = np.zeros((self.nworld, self.mjm.nq), np.float32)
        for w, q in resets.items():
            mask[w] = 1
            qnew[w] = q
        with wp.ScopedDevice(self.device):
            self._reset_mask.assign(mask)
            self._qpos_new.assign(qnew)
            wp.launch(K.reset_worlds, dim=self.nworld,
                      inputs=[self._reset_mask, self._qpos_new, self.mjm.nq, self.mjm.nv,
                              self.mjm.na, self.mjm.nu, d.qpos, d.qvel, d.act,
                              d.qacc_warmstart, d.ctrl, d.time, self._q0, self._arm_qadr,
                              self._grip])
            # positions and contacts only: nothing of the other worlds' future changes
            mjw.kinematics(m, d)
            mjw.com_pos(m, d)
            mjw.camlight(m, d)
            mjw.collision(m, d)
            wp.launch(K.hold_goal_init, dim=self.nworld,
                      inputs=[self._reset_mask, d.site_xpos, d.site_xmat, self.eef,
                              self._goal_pos, self._goal_ori])
            self._gather()
            self._download(list(resets))

    def _control_step(self) -> None:
        wp, K, mjw, d, m = self._wp, self._K, self._mjw, self.d, self.m
        for k, arr in self._save.items():
            if arr.size == 0:
                continue
            wp.launch(K.snapshot, dim=arr.shape, inputs=[getattr(d, k), arr])
        wp.copy(self._save_time, d.time)
        for sub in range(self.nsub):
            mjw.step1(m, d)
            if sub == 0:
                wp.launch(K.set_goal, dim=self.nworld,
                          inputs=[self._mode, self._action, self._grip_sign,
                                  *self._goal_consts.values(), d.site_xpos, d.site_xmat,
                                  self.eef, self.base, self._goal_pos, self._goal_ori,
                                  self._grip])
            wp.launch(K.osc_control, dim=self.nworld,
                      inputs=[self._mode, d.qpos, d.qvel, d.M, d.qfrc_bias, d.site_xpos,
                              d.site_xmat, d.xaxis, d.xanchor, self._arm_qadr, self._arm_dof,
                              self._arm_jnt, self._arm_act, self._grip_ids, self.eef,
                              *self._consts.values(), self._goal_pos, self._goal_ori, self._q0,
                              self._grip, d.ctrl])
            mjw.step2(m, d)
        for k, arr in self._save.items():
            if arr.size == 0:
                continue
            wp.launch(K.restore_frozen, dim=arr.shape, inputs=[self._mode, arr, getattr(d, k)])
        wp.launch(K.restore_time, dim=self.nworld, inputs=[self._mode, self._save_time, d.time])
        self._gather()

    def _do_step(self, batch: dict[int, tuple[np.ndarray, float]]) -> None:
        wp, K = self._wp, self._K
        mode = np.zeros(self.nworld, np.int32)
        if self.idle == "hold":
            mode[self._attached] = K.HOLD
        action = np.zeros((self.nworld, 6), np.float32)
        grip = np.zeros(self.nworld, np.float32)
        for w, (a, g) in batch.items():
            mode[w] = K.STEP
            action[w] = a
            grip[w] = np.sign(g)
        with wp.ScopedDevice(self.device):
            self._mode.assign(mode)
            self._action.assign(action)
            self._grip_sign.assign(grip)
            if self._graph_ok and self._graph is None:
                try:
                    with wp.ScopedCapture() as cap:
                        self._control_step()
                    self._graph = cap.graph
                except Exception:
                    self._graph_ok = False
            if self._graph is not None:
                wp.capture_launch(self._graph)
            else:
                self._control_step()
            stepped = np.flatnonzero(mode != K.FROZEN)
            self._download(stepped)
        self._check_overflow()
        self.steps += 1
        self.world_steps += len(batch)

    def _check_overflow(self) -> None:
        d = self.d
        nacon = int(d.nacon.numpy()[0])
        if nacon > d.naconmax:
            raise RuntimeError(
                f"mujoco-warp found {nacon} contacts, more than the {d.naconmax} allocated; "
                "raise simulator.contacts_per_world")

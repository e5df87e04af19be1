"""The reference the ``mjwarp`` simulator is checked against: the same worlds in C MuJoCo
(float64, one ``MjData`` each) under robosuite's OSC_POSE + GRIP written with robosuite's own
calls (``mj_jacSite``, ``mj_fullM``, ``np.linalg.pinv``), and a scripted pick policy that drives
both. Used by the tests and by ``benchmarks/bench_mjwarp.py`` (agreement with C MuJoCo), where
robosuite itself may be absent.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def axisangle_mat(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    if angle < 1e-6:
        return np.asarray(np.eye(3))
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.asarray(np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx)


def orientation_error(desired: np.ndarray, current: np.ndarray) -> np.ndarray:
    return np.asarray(0.5 * sum(np.cross(current[:, i], desired[:, i]) for i in range(3)))


class CWorlds:
    """``n`` worlds of a bundle in C MuJoCo with the reference controller."""

    def __init__(self, batch: Any, n: int) -> None:
        import mujoco

        self.mj = mujoco
        self.b = batch  # a WorldBatch: indices, scales, nsub (its device state is not used)
        self.m = batch.mjm
        self.d = [mujoco.MjData(self.m) for _ in range(n)]
        meta = batch.bundle.meta
        self.kp = np.array(meta["osc"]["kp"])
        self.kd = np.array(meta["osc"]["kd"])
        self.speed = float(meta["robot"]["gripper_speed"])
        self.goal = [(np.zeros(3), np.eye(3)) for _ in range(n)]
        self.q0 = np.zeros((n, 7))
        self.grip = np.zeros((n, 2))

    def reset(self, i: int, qpos: np.ndarray) -> None:
        mj, d = self.mj, self.d[i]
        mj.mj_resetData(self.m, d)
        d.qpos[:] = qpos
        mj.mj_forward(self.m, d)
        self.q0[i] = qpos[self.b.arm_qadr]
        self.grip[i] = 0.0

    def _torques(self, i: int) -> np.ndarray:
        mj, m, d, b = self.mj, self.m, self.d[i], self.b
        jp = np.zeros((3, m.nv))
        jr = np.zeros((3, m.nv))
        mj.mj_jacSite(m, d, jp, jr, b.eef)
        jp, jr = jp[:, b.arm_dof], jr[:, b.arm_dof]
        jfull = np.vstack([jp, jr])
        full = np.zeros((m.nv, m.nv))
        mj.mj_fullM(m, full, d.qM)
        mass = full[np.ix_(b.arm_dof, b.arm_dof)]
        minv = np.linalg.inv(mass)
        lfull = np.linalg.pinv(jfull @ minv @ jfull.T)
        lpos = np.linalg.pinv(jp @ minv @ jp.T)
        lori = np.linalg.pinv(jr @ minv @ jr.T)
        nullm = np.eye(7) - (minv @ jfull.T @ lfull) @ jfull
        p = d.site_xpos[b.eef]
        r = d.site_xmat[b.eef].reshape(3, 3)
        qd = d.qvel[b.arm_dof]
        q = d.qpos[b.arm_qadr]
        gp, go = self.goal[i]
        force = (gp - p) * self.kp[:3] - (jp @ qd) * self.kd[:3]
        torque = orientation_error(go, r) * self.kp[3:] - (jr @ qd) * self.kd[3:]
        tau = jfull.T @ np.concatenate([lpos @ force, lori @ torque]) + d.qfrc_bias[b.arm_dof]
        tau += nullm.T @ (mass @ (10.0 * (self.q0[i] - q) - 2 * np.sqrt(10.0) * qd))
        return np.asarray(tau)

    def step(self, i: int, action: np.ndarray, grip: float) -> None:
        """One control step of world ``i`` (action in the controller's input units)."""
        mj, m, d, b = self.mj, self.m, self.d[i], self.b
        arm_lo = m.actuator_ctrlrange[b.arm_act]
        g_lo = m.actuator_ctrlrange[b.grip_act_ids]
        for sub in range(b.nsub):
            mj.mj_step1(m, d)
            if sub == 0:
                a = np.clip(action, b.in_min, b.in_max)
                delta = (a - b.in_mid) * b.scale + b.out_mid
                rb = d.site_xmat[b.base].reshape(3, 3)
                p = d.site_xpos[b.eef].copy()
                r = d.site_xmat[b.eef].reshape(3, 3).copy()
                self.goal[i] = (p + rb @ delta[:3], rb @ axisangle_mat(delta[3:]) @ rb.T @ r)
                self.grip[i] = np.clip(self.grip[i] + np.array([-1.0, 1.0]) * self.speed
                                       * np.sign(grip), -1.0, 1.0)
            d.ctrl[b.arm_act] = np.clip(self._torques(i), arm_lo[:, 0], arm_lo[:, 1])
            bias = 0.5 * (g_lo[:, 1] + g_lo[:, 0])
            weight = 0.5 * (g_lo[:, 1] - g_lo[:, 0])
            d.ctrl[b.grip_act_ids] = np.clip(bias + weight * self.grip[i], g_lo[:, 0], g_lo[:, 1])
            mj.mj_step2(m, d)


def pick_policy(t: int, eef: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, float]:
    """Control step ``t`` of a scripted pick of the object at ``target`` (its position at the
    start): above it, down to it, close, lift 15 cm. Returns the action (controller input
    units, world = base frame for the Panda here) and the gripper command."""
    if t < 40:
        goal, grip = target + np.array([0.0, 0.0, 0.08]), -1.0
    elif t < 80:
        goal, grip = target + np.array([0.0, 0.0, 0.005]), -1.0
    elif t < 95:
        goal, grip = target + np.array([0.0, 0.0, 0.005]), 1.0
    else:
        goal, grip = target + np.array([0.0, 0.0, 0.15]), 1.0
    a = np.zeros(6)
    a[:3] = np.clip((goal - eef) / 0.05, -1.0, 1.0)
    return a, grip

# mypy: ignore-errors
"""Warp kernels of the ``mjwarp`` simulator: robosuite's OSC_POSE controller and GRIP gripper
controller vectorised over worlds, the per-world freeze, the contact summary and the observation
gather. Imported only when a batch is built (warp is heavy).

The controller follows ``robosuite/controllers/parts/arm/osc.py`` (``set_goal`` in the
``achieved`` goal-update mode, ``run_controller`` with ``uncouple_pos_ori``) and
``utils/control_utils.py`` (``opspace_matrices``, ``nullspace_torques``), term by term, in float32.
Differences, all documented in ``docs/simulators/mjwarp.md``: ``np.linalg.pinv`` of the 3x3 and
6x6 operational-space inertias is a Cholesky inverse here (the same matrix whenever they are
positive definite, which they are away from singular arm poses); the site Jacobian is built from
the hinge axes and anchors (``mj_jacSite`` builds it from ``cdof``: the same columns up to
rounding); the base of the arm is taken as fixed (its velocity term is zero, as it is for the
Panda on its mount).
"""

from __future__ import annotations

import warp as wp

NARM = 7
mat77 = wp.types.matrix(shape=(7, 7), dtype=float)
mat66 = wp.types.matrix(shape=(6, 6), dtype=float)
vec7 = wp.types.vector(length=7, dtype=float)
vec6 = wp.types.vector(length=6, dtype=float)
mat37 = wp.types.matrix(shape=(3, 7), dtype=float)
mat67 = wp.types.matrix(shape=(6, 7), dtype=float)

#: world modes for one control step
FROZEN = 0
STEP = 1  # takes a new action this step
HOLD = 2  # steps on with the goal it has


@wp.func
def _chol_inv7(a: mat77) -> mat77:
    low = mat77()
    for j in range(7):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        d = wp.sqrt(wp.max(s, 1e-12))
        low[j, j] = d
        for i in range(j + 1, 7):
            t = a[i, j]
            for k in range(j):
                t -= low[i, k] * low[j, k]
            low[i, j] = t / d
    inv = mat77()
    for c in range(7):
        y = vec7()
        for i in range(7):
            t = wp.where(i == c, 1.0, 0.0)
            for k in range(i):
                t -= low[i, k] * y[k]
            y[i] = t / low[i, i]
        for ii in range(7):
            i = 6 - ii
            t = y[i]
            for k in range(i + 1, 7):
                t -= low[k, i] * inv[k, c]
            inv[i, c] = t / low[i, i]
    return inv


@wp.func
def _chol_inv6(a: mat66) -> mat66:
    low = mat66()
    for j in range(6):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        d = wp.sqrt(wp.max(s, 1e-12))
        low[j, j] = d
        for i in range(j + 1, 6):
            t = a[i, j]
            for k in range(j):
                t -= low[i, k] * low[j, k]
            low[i, j] = t / d
    inv = mat66()
    for c in range(6):
        y = vec6()
        for i in range(6):
            t = wp.where(i == c, 1.0, 0.0)
            for k in range(i):
                t -= low[i, k] * y[k]
            y[i] = t / low[i, i]
        for ii in range(6):
            i = 5 - ii
            t = y[i]
            for k in range(i + 1, 6):
                t -= low[k, i] * inv[k, c]
            inv[i, c] = t / low[i, i]
    return inv


@wp.func
def _axisangle_mat(v: wp.vec3) -> wp.mat33:
    angle = wp.length(v)
    if angle < 1e-6:
        return wp.identity(n=3, dtype=float)
    return wp.quat_to_matrix(wp.quat_from_axis_angle(v / angle, angle))


@wp.kernel
def set_goal(
    mode: wp.array[int], action: wp.array2d[float], grip_sign: wp.array[float],
    in_min: vec6, in_max: vec6, scale: vec6, in_mid: vec6, out_mid: vec6, grip_speed: float,
    site_xpos: wp.array2d[wp.vec3], site_xmat: wp.array2d[wp.mat33], eef: int, base: int,
    goal_pos: wp.array[wp.vec3], goal_ori: wp.array[wp.mat33], grip_act: wp.array[wp.vec2],
):
    """OSC.set_goal (delta input, achieved mode, base frame) and PandaGripper.format_action."""
    w = wp.tid()
    if mode[w] != STEP:
        return
    d = vec6()
    for i in range(6):
        a = wp.clamp(action[w, i], in_min[i], in_max[i])
        d[i] = (a - in_mid[i]) * scale[i] + out_mid[i]
    rb = site_xmat[w, base]
    p = site_xpos[w, eef]
    r = site_xmat[w, eef]
    goal_pos[w] = p + rb * wp.vec3(d[0], d[1], d[2])
    err = _axisangle_mat(wp.vec3(d[3], d[4], d[5]))
    goal_ori[w] = rb * err * wp.transpose(rb) * r
    g = grip_act[w]
    s = grip_sign[w] * grip_speed  # -1, 0 or 1 (np.sign of the command, from the host)
    grip_act[w] = wp.vec2(wp.clamp(g[0] - s, -1.0, 1.0), wp.clamp(g[1] + s, -1.0, 1.0))


@wp.kernel
def osc_control(
    mode: wp.array[int], qpos: wp.array2d[float], qvel: wp.array2d[float],
    qm: wp.array3d[float], qfrc_bias: wp.array2d[float],
    site_xpos: wp.array2d[wp.vec3], site_xmat: wp.array2d[wp.mat33],
    xaxis: wp.array2d[wp.vec3], xanchor: wp.array2d[wp.vec3],
    arm_qadr: wp.array[int], arm_dof: wp.array[int], arm_jnt: wp.array[int],
    arm_act: wp.array[int], grip_actuator: wp.array[int], eef: int,
    kp: vec6, kd: vec6, null_kp: float,
    arm_lo: vec7, arm_hi: vec7, grip_lo: wp.vec2, grip_hi: wp.vec2,
    goal_pos: wp.array[wp.vec3], goal_ori: wp.array[wp.mat33], q0: wp.array2d[float],
    grip_act: wp.array[wp.vec2], ctrl: wp.array2d[float],
):
    """OSC.run_controller + the GRIP controller, clipped to the actuators' ranges."""
    w = wp.tid()
    if mode[w] == FROZEN:
        return
    p = site_xpos[w, eef]
    r = site_xmat[w, eef]
    m = mat77()
    for i in range(7):
        for j in range(7):
            a = arm_dof[i]
            b = arm_dof[j]
            m[i, j] = qm[w, wp.max(a, b), wp.min(a, b)]
    minv = _chol_inv7(m)
    jp = mat37()
    jr = mat37()
    qd = vec7()
    q = vec7()
    for k in range(7):
        ax = xaxis[w, arm_jnt[k]]
        c = wp.cross(ax, p - xanchor[w, arm_jnt[k]])
        for i in range(3):
            jp[i, k] = c[i]
            jr[i, k] = ax[i]
        qd[k] = qvel[w, arm_dof[k]]
        q[k] = qpos[w, arm_qadr[k]]
    jfull = mat67()
    for k in range(7):
        for i in range(3):
            jfull[i, k] = jp[i, k]
            jfull[i + 3, k] = jr[i, k]
    lp = wp.inverse(jp * minv * wp.transpose(jp))
    lo = wp.inverse(jr * minv * wp.transpose(jr))
    lfull = _chol_inv6(jfull * minv * wp.transpose(jfull))
    jbar = minv * wp.transpose(jfull) * lfull
    nullm = wp.identity(n=7, dtype=float) - jbar * jfull
    vp = jp * qd
    vo = jr * qd
    gr = goal_ori[w]
    ori_err = 0.5 * (wp.cross(wp.vec3(r[0, 0], r[1, 0], r[2, 0]), wp.vec3(gr[0, 0], gr[1, 0], gr[2, 0]))
                     + wp.cross(wp.vec3(r[0, 1], r[1, 1], r[2, 1]), wp.vec3(gr[0, 1], gr[1, 1], gr[2, 1]))
                     + wp.cross(wp.vec3(r[0, 2], r[1, 2], r[2, 2]), wp.vec3(gr[0, 2], gr[1, 2], gr[2, 2])))
    pe = goal_pos[w] - p
    force = wp.vec3(pe[0] * kp[0] - vp[0] * kd[0], pe[1] * kp[1] - vp[1] * kd[1],
                    pe[2] * kp[2] - vp[2] * kd[2])
    torque = wp.vec3(ori_err[0] * kp[3] - vo[0] * kd[3], ori_err[1] * kp[4] - vo[1] * kd[4],
                     ori_err[2] * kp[5] - vo[2] * kd[5])
    f = lp * force
    t = lo * torque
    wrench = vec6(f[0], f[1], f[2], t[0], t[1], t[2])
    tau = wp.transpose(jfull) * wrench
    kv = wp.sqrt(null_kp) * 2.0
    des = vec7()
    for k in range(7):
        des[k] = null_kp * (q0[w, k] - q[k]) - kv * qd[k]
    pose_torques = m * des
    tau = tau + wp.transpose(nullm) * pose_torques
    for k in range(7):
        ctrl[w, arm_act[k]] = wp.clamp(tau[k] + qfrc_bias[w, arm_dof[k]], arm_lo[k], arm_hi[k])
    g = grip_act[w]
    for k in range(2):
        bias = 0.5 * (grip_hi[k] + grip_lo[k])
        weight = 0.5 * (grip_hi[k] - grip_lo[k])
        ctrl[w, grip_actuator[k]] = wp.clamp(bias + weight * g[k], grip_lo[k], grip_hi[k])


@wp.kernel
def snapshot(src: wp.array2d[float], dst: wp.array2d[float]):
    w, i = wp.tid()
    dst[w, i] = src[w, i]


@wp.kernel
def restore_frozen(mode: wp.array[int], src: wp.array2d[float], dst: wp.array2d[float]):
    w, i = wp.tid()
    if mode[w] == FROZEN:
        dst[w, i] = src[w, i]


@wp.kernel
def restore_time(mode: wp.array[int], src: wp.array[float], dst: wp.array[float]):
    w = wp.tid()
    if mode[w] == FROZEN:
        dst[w] = src[w]


@wp.kernel
def reset_worlds(mask: wp.array[int], qpos_new: wp.array2d[float], nq: int, nv: int, na: int,
                 nu: int, qpos: wp.array2d[float], qvel: wp.array2d[float],
                 act: wp.array2d[float], warm: wp.array2d[float], ctrl: wp.array2d[float],
                 time: wp.array[float], q0: wp.array2d[float], arm_qadr: wp.array[int],
                 grip_act: wp.array[wp.vec2]):
    """mj_resetData for the masked worlds with qpos overwritten (robosuite's soft reset)."""
    w = wp.tid()
    if mask[w] == 0:
        return
    for i in range(nq):
        qpos[w, i] = qpos_new[w, i]
    for i in range(nv):
        qvel[w, i] = 0.0
        warm[w, i] = 0.0
    for i in range(na):
        act[w, i] = 0.0
    for i in range(nu):
        ctrl[w, i] = 0.0
    time[w] = 0.0
    for k in range(7):
        q0[w, k] = qpos_new[w, arm_qadr[k]]
    grip_act[w] = wp.vec2(0.0, 0.0)


@wp.kernel
def hold_goal_init(mask: wp.array[int], site_xpos: wp.array2d[wp.vec3],
                   site_xmat: wp.array2d[wp.mat33], eef: int,
                   goal_pos: wp.array[wp.vec3], goal_ori: wp.array[wp.mat33]):
    """A fresh world's goal is its pose (what OSC.reset_goal sets)."""
    w = wp.tid()
    if mask[w] != 0:
        goal_pos[w] = site_xpos[w, eef]
        goal_ori[w] = site_xmat[w, eef]


@wp.kernel
def clear_touch(touch: wp.array2d[float]):
    w, i = wp.tid()
    touch[w, i] = 0.0


@wp.kernel
def mark_touch(nacon: wp.array[int], worldid: wp.array[int], geom: wp.array[wp.vec2i],
               geom_class: wp.array[int], nclass: int, touch: wp.array2d[float]):
    """touch[w, a*K + b] = 1 when world w has a contact between geoms of classes a and b."""
    c = wp.tid()
    if c >= nacon[0]:
        return
    g = geom[c]
    if g[0] < 0 or g[1] < 0:
        return
    a = geom_class[g[0]]
    b = geom_class[g[1]]
    if a == 0 or b == 0:
        return
    w = worldid[c]
    touch[w, a * nclass + b] = 1.0
    touch[w, b * nclass + a] = 1.0


@wp.kernel
def gather(qpos: wp.array2d[float], qvel: wp.array2d[float], time: wp.array[float],
           site_xpos: wp.array2d[wp.vec3], site_xmat: wp.array2d[wp.mat33], eef: int,
           xpos: wp.array2d[wp.vec3], xquat: wp.array2d[wp.quat], bodies: wp.array[int],
           cam_xpos: wp.array2d[wp.vec3], cam_xmat: wp.array2d[wp.mat33],
           touch: wp.array2d[float], nq: int, nv: int, nbody: int, ncam: int, ntouch: int,
           out: wp.array2d[float]):
    """One row of floats per world: see ``Layout`` in ``_mjwarp_batch``."""
    w = wp.tid()
    o = 0
    out[w, o] = time[w]
    o += 1
    p = site_xpos[w, eef]
    r = site_xmat[w, eef]
    for i in range(3):
        out[w, o + i] = p[i]
    o += 3
    for i in range(3):
        for j in range(3):
            out[w, o + 3 * i + j] = r[i, j]
    o += 9
    for i in range(nq):
        out[w, o + i] = qpos[w, i]
    o += nq
    for i in range(nv):
        out[w, o + i] = qvel[w, i]
    o += nv
    for k in range(nbody):
        b = bodies[k]
        x = xpos[w, b]
        q = xquat[w, b]
        out[w, o + 0] = x[0]
        out[w, o + 1] = x[1]
        out[w, o + 2] = x[2]
        out[w, o + 3] = q[3]  # warp quats are (x, y, z, w); rows hold MuJoCo's (w, x, y, z)
        out[w, o + 4] = q[0]
        out[w, o + 5] = q[1]
        out[w, o + 6] = q[2]
        o += 7
    for k in range(ncam):
        cp = cam_xpos[w, k]
        cm = cam_xmat[w, k]
        for i in range(3):
            out[w, o + i] = cp[i]
        for i in range(3):
            for j in range(3):
                out[w, o + 3 + 3 * i + j] = cm[i, j]
        o += 12
    for i in range(ntouch):
        out[w, o + i] = touch[w, i]

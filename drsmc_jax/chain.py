"""Rigid-body dynamics of a serial chain of hinge joints, written out for JAX.

The model-based laws (SMC, DRSMC) need D(q) and C0(q,dq)dq + G0(q) every
control step, and the fused plant step (plant.py) needs them every physics
step. MJX computes them with its general tree algorithms (a scan per tree
level, gathers and scatters); for a serial arm they are a few thousand scalar
operations written out once per model. Kinematics follow MuJoCo's
conventions (body_pos/quat in the parent, joint anchor and axis in the body,
inertia at body_ipos/iquat), so the result equals MuJoCo's qM and qfrc_bias
(tested against the C engine to round-off).
"""
from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np

from drsmc_jax import scalarize


def _quat_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def supported(m: mujoco.MjModel) -> str | None:
    """None if `m` is a serial chain of hinges this module handles, else why not."""
    if any(int(m.body_parentid[i]) != i - 1 for i in range(1, m.nbody)):
        return "bodies do not form a single serial chain"
    if m.njnt != m.nv or any(t != mujoco.mjtJoint.mjJNT_HINGE for t in m.jnt_type):
        return "not all joints are hinges"
    if len(set(int(b) for b in m.jnt_bodyid)) != m.njnt:
        return "a body has more than one joint"
    if list(m.jnt_bodyid) != sorted(m.jnt_bodyid):
        return "joints are not ordered along the chain"
    return None


# Straight-line scalar algebra. Under `vmap` each scalar is a (batch,) vector, so
# a whole control step becomes a few elementwise loop fusions; an array form (tiny
# batched dots, stacks and slices) splits into many small kernels instead: the
# same plant step measured 0.52 M steps/s that way against 1.72 M written like
# this (2-core CPU, batch 1024, float32). Constants (the model's frames and axes,
# and every 0 and 1 in them) are folded at trace time.

def _c(x) -> bool:
    return isinstance(x, float)


def _add(a, b):
    if _c(a) and a == 0.0:
        return b
    if _c(b) and b == 0.0:
        return a
    return a + b


def _sub(a, b):
    if _c(b) and b == 0.0:
        return a
    if _c(a) and a == 0.0:
        return -b
    return a - b


def _mul(a, b):
    if (_c(a) and a == 0.0) or (_c(b) and b == 0.0):
        return 0.0
    if _c(a) and a == 1.0:
        return b
    if _c(b) and b == 1.0:
        return a
    return a * b


def _sum(xs):
    out = 0.0
    for x in xs:
        out = _add(out, x)
    return out


def _dot(u, v):
    return _sum(_mul(a, b) for a, b in zip(u, v))


def _vadd(u, v):
    return tuple(_add(a, b) for a, b in zip(u, v))


def _vsub(u, v):
    return tuple(_sub(a, b) for a, b in zip(u, v))


def _vscale(s, u):
    return tuple(_mul(s, a) for a in u)


def _cross(u, v):
    return (_sub(_mul(u[1], v[2]), _mul(u[2], v[1])), _sub(_mul(u[2], v[0]), _mul(u[0], v[2])),
            _sub(_mul(u[0], v[1]), _mul(u[1], v[0])))


def _mv(A, v):
    return tuple(_dot(row, v) for row in A)


def _mm(A, B):
    cols = list(zip(*B))
    return tuple(tuple(_dot(row, col) for col in cols) for row in A)


def _sym(entry) -> tuple:
    """A symmetric 3x3 from entry(r, k) for r <= k (each off-diagonal computed once)."""
    e = {(r, k): entry(r, k) for r in range(3) for k in range(r, 3)}
    return tuple(tuple(e[min(r, k), max(r, k)] for k in range(3)) for r in range(3))


def _const(a) -> tuple:
    a = np.asarray(a, float)
    return tuple(_const(x) for x in a) if a.ndim else float(a)


def make_dynamics(m: mujoco.MjModel, stacked: bool = True):
    """`dynamics(q, dq, body=None) -> (D (nv, nv), C0 dq + G0 (nv,))` for a serial hinge chain.

    Recursive Newton-Euler for the bias and composite rigid bodies for D, in
    world-frame spatial vectors (angular part, then the linear velocity of the
    body point at the world origin), as straight-line scalar code. With
    `stacked=False` D and the bias come back as nested lists of scalars.
    `body`, when given, is (body_mass (nbody,), body_inertia (nbody, 3),
    body_ipos (nbody, 3)), possibly traced: a plant whose inertial parameters
    differ from `m` (the robustness grid) without a new model; the geometry
    (frames, axes) always comes from `m`. ValueError for a model outside
    `supported`.
    """
    why = supported(m)
    if why:
        raise ValueError(f"chain dynamics: {why}")
    nb, nv = m.nbody, m.nv
    jbody = [int(b) for b in m.jnt_bodyid]
    body_R = [_quat_mat(m.body_quat[i]) for i in range(nb)]
    inert_R = [_quat_mat(m.body_iquat[i]) for i in range(nb)]
    def child(P, Q, i):  # body i's frame from its parent's (P, Q): position and rotation
        return P + Q @ m.body_pos[i], Q @ body_R[i]

    # frame_in[j]: body jbody[j]'s frame (before its joint turns) in the frame of the previous
    # joint's body (after it turns), or the world's, through any jointless bodies between:
    # constants, so each joint costs one frame update at run time
    frame_in, prev = [], 0
    for b in jbody:
        P, Q = np.zeros(3), np.eye(3)
        for i in range(prev + 1, b + 1):
            P, Q = child(P, Q, i)
        frame_in.append((_const(P), _const(Q)))
        prev = b
    # group[j]: the bodies with mass that joint j moves rigidly (its own body and the jointless
    # ones after it, up to the next joint's body), each as (body, position, rotation) in joint
    # j's body frame; they enter the dynamics as one composite body
    group = []
    for j, b in enumerate(jbody):
        end = jbody[j + 1] if j + 1 < nv else nb
        P, Q, members = np.zeros(3), np.eye(3), []
        for i in range(b, end):
            if i > b:
                P, Q = child(P, Q, i)
            if m.body_mass[i] > 0:
                members.append((i, P.copy(), Q.copy(), Q @ inert_R[i]))
        group.append(members)

    def composite(j, mass, inertia, ipos):
        """Joint j's bodies as one: mass, centre of mass and inertia about it, in joint j's body
        frame (numbers for the model's own parameters, traced values for `body`)."""
        parts = []
        for i, P, Q, Qi in group[j]:
            Qc = _const(Qi)
            c = _vadd(_const(P), _mv(_const(Q), tuple(ipos[i])))
            # Qi diag(I) Qi^T, symmetric
            I_c = _sym(lambda r, k: _sum(_mul(_mul(Qc[r][n], Qc[k][n]), inertia[i][n]) for n in range(3)))
            parts.append((mass[i], c, I_c))
        if len(parts) == 1:
            return parts[0]
        M = _sum(p[0] for p in parts)
        c = tuple(_sum(_mul(p[0], p[1][r]) for p in parts) / M for r in range(3))
        I_c = ((0.0,) * 3,) * 3
        for mi, ci, Ii in parts:  # parallel axes to the composite's centre of mass
            d = _vsub(ci, c)
            dd = _dot(d, d)
            I_c = _sym(lambda r, k: _add(_add(I_c[r][k], Ii[r][k]), _mul(mi, _sub(dd if r == k else 0.0, _mul(d[r], d[k])))))
        return M, c, I_c
    armature = [float(x) for x in m.dof_armature]
    gravity = _const(m.opt.gravity)
    qpos0 = [float(x) for x in m.qpos0]

    def rot(axis, angle):  # Rodrigues, with the unit axis a constant
        k = np.asarray(axis, float) / np.linalg.norm(axis)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        K2 = K @ K
        s, c1 = jnp.sin(angle), 1.0 - jnp.cos(angle)
        return tuple(tuple(_add(_add(float(i == j), _mul(float(K[i, j]), s)), _mul(float(K2[i, j]), c1))
                           for j in range(3)) for i in range(3))

    def dynamics(q, dq, body=None):
        if body is None:
            return shared(q, dq)
        return lists(q, dq, body)

    def lists(q, dq, body=None):
        qs = [q[j] for j in range(nv)]
        dqs = [dq[j] for j in range(nv)]
        if body is None:
            mass = [float(x) for x in m.body_mass]
            inertia, ipos = _const(m.body_inertia), _const(m.body_ipos)
        else:
            bm, bi, bp = body
            mass = [bm[i] for i in range(nb)]
            inertia = [[bi[i, k] for k in range(3)] for i in range(nb)]
            ipos = [[bp[i, k] for k in range(3)] for i in range(nb)]
        # kinematics, joint bodies only (the frames between them are folded constants)
        R, x = _const(np.eye(3)), (0.0, 0.0, 0.0)
        axis, anchor, com, Ic, Mj = [None] * nv, [None] * nv, {}, {}, {}
        for j in range(nv):
            P, Q = frame_in[j]
            x = _vadd(x, _mv(R, P))
            R = _mm(R, Q)
            jp = _const(m.jnt_pos[j])
            anchor[j] = _vadd(x, _mv(R, jp))
            axis[j] = _mv(R, _const(m.jnt_axis[j]))
            R = _mm(R, rot(m.jnt_axis[j], _sub(qs[j], qpos0[j])))
            x = _vsub(anchor[j], _mv(R, jp))
            if group[j]:
                M, c, I_c = composite(j, mass, inertia, ipos)
                Mj[j] = M
                com[j] = _vadd(x, _mv(R, c))
                RI = _mm(R, I_c)  # R I_c R^T, symmetric: six dot products
                Ic[j] = _sym(lambda r, k: _dot(RI[r], R[k]))
        # joint motion axes S_j = (a_j, p_j x a_j)
        S = [(axis[j], _cross(anchor[j], axis[j])) for j in range(nv)]

        def inertia_about_origin(j):  # (mass, first moment h = m c, I_O = I_c + m ([c]^2 E - c c^T))
            c, mi = com[j], Mj[j]
            cc = _dot(c, c)
            I_O = _sym(lambda r, k: _add(Ic[j][r][k], _mul(mi, _sub(cc if r == k else 0.0, _mul(c[r], c[k])))))
            return mi, _vscale(mi, c), I_O

        def apply_inertia(M, h, I_O, v):  # spatial inertia times motion (w, v0)
            w, v0 = v
            return (_vadd(_mv(I_O, w), _cross(h, v0)), _vsub(_vscale(M, v0), _cross(h, w)))

        def add6(u, v):
            return (_vadd(u[0], v[0]), _vadd(u[1], v[1]))

        def cross_m(v, u):  # motion x motion
            return (_cross(v[0], u[0]), _vadd(_cross(v[0], u[1]), _cross(v[1], u[0])))

        def cross_f(v, f):  # motion x force
            return (_vadd(_cross(v[0], f[0]), _cross(v[1], f[1])), _cross(v[0], f[1]))

        def proj(Sj, f):  # S_j . f
            return _add(_dot(Sj[0], f[0]), _dot(Sj[1], f[1]))

        zero = ((0.0,) * 3, (0.0,) * 3)
        # velocities and bias accelerations (qacc = 0, the base accelerating against gravity)
        vel, acc = [None] * nv, [None] * nv
        v, a = zero, ((0.0,) * 3, tuple(-g for g in gravity))
        for j in range(nv):
            vj = (_vscale(dqs[j], S[j][0]), _vscale(dqs[j], S[j][1]))
            v = add6(v, vj)
            a = add6(a, cross_m(v, vj))
            vel[j], acc[j] = v, a
        inert = {j: inertia_about_origin(j) for j in range(nv) if group[j]}
        body_force = {}
        for j in inert:
            M, h, I_O = inert[j]
            body_force[j] = add6(apply_inertia(M, h, I_O, acc[j]),
                                 cross_f(vel[j], apply_inertia(M, h, I_O, vel[j])))
        # backward pass: forces and composite inertias of everything beyond joint j
        bias, D = [0.0] * nv, [[0.0] * nv for _ in range(nv)]
        F, comp = zero, (0.0, (0.0,) * 3, ((0.0,) * 3,) * 3)
        for j in reversed(range(nv)):
            if j in inert:
                F = add6(F, body_force[j])
                M, h, I_O = inert[j]
                comp = (_add(comp[0], M), _vadd(comp[1], h),
                        tuple(_vadd(comp[2][r], I_O[r]) for r in range(3)))
            bias[j] = proj(S[j], F)
            Fj = apply_inertia(*comp, S[j])
            for k in range(j + 1):
                D[k][j] = proj(S[k], Fj)
                D[j][k] = D[k][j]
            D[j][j] = _add(D[j][j], armature[j])
        if not stacked:  # nested lists of scalars, for straight-line code downstream
            return D, bias
        dt = q.dtype
        arr = lambda x: jnp.asarray(x, dt)
        return (jnp.stack([jnp.stack([arr(e) for e in row]) for row in D]), jnp.stack([arr(e) for e in bias]))

    def chain_dynamics(q, dq):
        D, bias = lists(q, dq)
        arr = lambda x: jnp.asarray(x, q.dtype)  # noqa: E731
        if not stacked:
            return [[arr(e) for e in row] for row in D], [arr(e) for e in bias]
        return D, bias

    # one jitted call per model, so the fused kernel can run the plant's and the nominal
    # model's dynamics as one piece of code (scalarize.sharing)
    shared = scalarize.shareable(chain_dynamics)
    return dynamics

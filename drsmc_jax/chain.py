"""Rigid-body dynamics of a serial chain of hinge joints, written out for JAX.

The model-based laws (SMC, DRSMC) need D(q) and C0(q,dq)dq + G0(q) every
control step. MJX computes them with its general tree algorithms (a scan per
tree level, gathers and scatters); for a serial arm the same quantities are a
handful of dense (bodies x joints x 3) array operations:

  Jv[i, j] = a_j x (c_i - p_j),  Jw[i, j] = a_j          (j drives body i)
  D        = sum_i m_i Jv_i^T Jv_i + Jw_i^T I_i Jw_i + diag(armature)
  G0       = -sum_i m_i Jv_i^T g
  C0 dq    = sum_i Jv_i^T m_i a_i + Jw_i^T (I_i alpha_i + w_i x I_i w_i)

with a_i, alpha_i the body's linear (at its centre of mass) and angular
accelerations at zero joint acceleration. Kinematics follow MuJoCo's
conventions (body_pos/quat in the parent, joint anchor and axis in the body,
inertia at body_ipos/iquat), so the result equals MuJoCo's qM and qfrc_bias
(tested against the C engine to round-off).
"""
from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np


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


def make_dynamics(m: mujoco.MjModel):
    """`dynamics(q, dq) -> (D (nv, nv), C0 dq + G0 (nv,))` for a serial hinge chain.

    The model's parameters are read once (numpy constants); raise ValueError for
    a model outside `supported`.
    """
    why = supported(m)
    if why:
        raise ValueError(f"chain dynamics: {why}")
    nb, nv = m.nbody, m.nv
    joint_of = {int(b): j for j, b in enumerate(m.jnt_bodyid)}
    body_R = [_quat_mat(m.body_quat[i]) for i in range(nb)]
    inert_R = [_quat_mat(m.body_iquat[i]) for i in range(nb)]
    # bodies that move and have mass: the rest cannot contribute
    movers = [i for i in range(1, nb) if any(b <= i for b in joint_of) and m.body_mass[i] > 0]
    n_drive = np.array([sum(1 for b in joint_of if b <= i) for i in movers])
    mask = (np.arange(nv)[None, :] < n_drive[:, None]).astype(float)  # (nbody', nv): joint j drives body i
    mass = np.array([m.body_mass[i] for i in movers])
    armature = np.array(m.dof_armature, float)
    gravity = np.array(m.opt.gravity, float)
    qpos0 = np.array(m.qpos0, float)

    def rot(axis, angle):  # Rodrigues: rotation by `angle` about the unit `axis` (body frame)
        k = np.asarray(axis, float) / np.linalg.norm(axis)
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        s, c = jnp.sin(angle), jnp.cos(angle)
        return np.eye(3) + s * K + (1 - c) * (K @ K)

    def kinematics(q):
        dt = q.dtype
        R, x = jnp.eye(3, dtype=dt), jnp.zeros(3, dt)
        axes, anchors, coms, inertias = [None] * nv, [None] * nv, {}, {}
        for i in range(1, nb):
            x = x + R @ m.body_pos[i].astype(dt)
            R = R @ body_R[i].astype(dt)
            j = joint_of.get(i)
            if j is not None:
                jp = m.jnt_pos[j].astype(dt)
                anchor = x + R @ jp
                axes[j] = R @ m.jnt_axis[j].astype(dt)
                anchors[j] = anchor
                R = R @ rot(m.jnt_axis[j], q[j] - qpos0[j]).astype(dt)
                x = anchor - R @ jp
            coms[i] = x + R @ m.body_ipos[i].astype(dt)
            Ri = R @ inert_R[i].astype(dt)
            inertias[i] = (Ri * m.body_inertia[i].astype(dt)) @ Ri.T
        return (jnp.stack(axes), jnp.stack(anchors), jnp.stack([coms[i] for i in movers]),
                jnp.stack([inertias[i] for i in movers]))

    def dynamics(q, dq):
        dt = q.dtype
        a, p, c, I = kinematics(q)  # (nv,3), (nv,3), (nb',3), (nb',3,3)
        mk = jnp.asarray(mask, dt)
        ms = jnp.asarray(mass, dt)
        Jv = mk[..., None] * jnp.cross(a[None], c[:, None] - p[None])  # (nb', nv, 3)
        Jw = mk[..., None] * a[None]
        D = (jnp.einsum("i,ijk,ilk->jl", ms, Jv, Jv) + jnp.einsum("ijk,ikm,ilm->jl", Jw, I, Jw)
             + jnp.diag(jnp.asarray(armature, dt)))
        G = -jnp.einsum("i,ijk,k->j", ms, Jv, jnp.asarray(gravity, dt))
        w = jnp.einsum("ijk,j->ik", Jw, dq)  # body angular velocities
        vc = jnp.einsum("ijk,j->ik", Jv, dq)  # centre-of-mass velocities
        wj = jnp.cumsum(a * dq[:, None], axis=0)  # (nv,3): angular velocity of the link after joint j
        adot = jnp.cross(wj, a)  # joint axes turn with the link that carries them
        strict = jnp.asarray(np.tril(np.ones((nv, nv)), -1), dt)  # k < j
        pdot = jnp.einsum("jk,jkx,k->jx", strict, jnp.cross(a[None], p[:, None] - p[None]), dq)  # anchor velocities
        acc_c = jnp.einsum("ij,ijx,j->ix", mk,
                           jnp.cross(adot[None], c[:, None] - p[None]) + jnp.cross(a[None], vc[:, None] - pdot[None]),
                           dq)
        alpha = jnp.einsum("ij,jx,j->ix", mk, adot, dq)
        f = ms[:, None] * acc_c
        n = jnp.einsum("ikm,im->ik", I, alpha) + jnp.cross(w, jnp.einsum("ikm,im->ik", I, w))
        Cdq = jnp.einsum("ijk,ik->j", Jv, f) + jnp.einsum("ijk,ik->j", Jw, n)
        return D, Cdq + G

    return dynamics

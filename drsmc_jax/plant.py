"""The arm: MJCF loading, joint friction (Eq. 28) and the plant step (MJX, or the fused
serial-chain step that equals it; `Arm.backend`).

Torques reach the joints through `qfrc_applied`; the MJCF's motors only
document the rated-torque limits. Viscous friction (f_c2) is MuJoCo joint
damping, which the Euler integrator treats implicitly. Coulomb friction
(f_c1) is added by `friction_torque`; in the smooth mode its tanh is
linearised implicitly as well (extra damping = its slope), so a stiff
friction curve neither chatters nor destabilises the step.
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from drsmc_jax import chain, linalg

DEFAULT_MJCF = pathlib.Path(__file__).parent / "assets" / "elfin5.xml"

# Sec. 4.1: identified friction and rated torques of the 6-DOF arm.
PAPER_RATED_TORQUE = (85.0, 85.0, 40.0, 40.0, 10.0, 10.0)
FRICTION_MODES = ("smooth", "sign", "none")
BACKENDS = ("mjx", "fused", "auto")


class PlantState(NamedTuple):
    qpos: jax.Array  # (nj,) rad
    qvel: jax.Array  # (nj,) rad/s


@dataclasses.dataclass(frozen=True, eq=False)
class Arm:
    """Static description of the simulated arm (never traced)."""

    mj_model: mujoco.MjModel  # C model, physics timestep dt / n_substeps
    mjx_model: mjx.Model
    joint_names: tuple[str, ...]
    rated_torque: np.ndarray  # (nj,) Nm
    fc1: np.ndarray  # (nj,) Nm, Coulomb
    fc2: np.ndarray  # (nj,) Nm s/rad, viscous (also mj_model.dof_damping)
    dt: float  # control period [s]
    n_substeps: int
    friction: str
    v_eps: float  # smooth-sign velocity scale [rad/s]
    path: str
    fs: np.ndarray | None = None  # (nj,) Nm static friction above fc1 (Stribeck), None: off
    vs: float = 0.02  # Stribeck velocity [rad/s]
    backend: str = "mjx"  # plant step: "mjx" (general) or "fused" (serial hinge chains only)

    @property
    def nj(self) -> int:
        return len(self.joint_names)

    def zero_state(self, q0=None) -> PlantState:
        q = jnp.zeros(self.nj) if q0 is None else jnp.asarray(q0, dtype=jnp.zeros(0).dtype)
        return PlantState(qpos=q, qvel=jnp.zeros_like(q))


def load_arm(
    path: str | pathlib.Path | None = None,
    *,
    dt: float,
    n_substeps: int,
    fc1,
    fc2,
    friction: str,
    v_eps: float,
    rated_torque=None,
    n_joints: int | None = None,
) -> Arm:
    """Load an arm from MJCF (default: the shipped Elfin5).

    `rated_torque` defaults to the motors' ctrlrange in the file. `n_joints`,
    when given, must match the model (e.g. the joint count of a gains file).
    """
    p = pathlib.Path(path) if path is not None else DEFAULT_MJCF
    if not p.is_file():
        raise FileNotFoundError(f"arm model not found: '{p}' (pass an existing MJCF file)")
    try:
        m = mujoco.MjModel.from_xml_path(str(p))
    except Exception as exc:  # mujoco raises ValueError with the parser's message
        raise ValueError(f"could not load arm model '{p}': {exc}") from exc
    if friction not in FRICTION_MODES:
        raise ValueError(f"friction must be one of {FRICTION_MODES}, got {friction!r}")
    if n_substeps < 1 or dt <= 0:
        raise ValueError(f"need dt > 0 and n_substeps >= 1, got dt={dt}, n_substeps={n_substeps}")
    if m.njnt == 0 or any(t != mujoco.mjtJoint.mjJNT_HINGE for t in m.jnt_type) or m.nq != m.nv:
        raise ValueError(f"arm model '{p}' must have hinge joints only (got njnt={m.njnt})")
    nj = m.njnt
    if n_joints is not None and n_joints != nj:
        raise ValueError(f"arm model '{p}' has {nj} joints but {n_joints} were expected")
    names = tuple(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) or f"joint{i + 1}" for i in range(nj))

    def per_joint(v, what):
        a = np.broadcast_to(np.asarray(v, dtype=np.float64), (nj,)).copy() if np.ndim(v) == 0 else np.asarray(v, np.float64)
        if a.shape != (nj,):
            raise ValueError(f"{what} has {a.size} values but the arm has {nj} joints")
        return a

    if rated_torque is None:
        if m.nu == nj and np.all(m.actuator_ctrllimited):
            rated_torque = np.abs(m.actuator_ctrlrange[:, 1])
        else:
            rated_torque = PAPER_RATED_TORQUE if nj == 6 else np.full(nj, np.inf)
    rated = per_joint(rated_torque, "rated_torque")
    fc1 = per_joint(fc1, "fc1")
    fc2 = per_joint(fc2, "fc2")

    m.opt.timestep = dt / n_substeps
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    m.dof_damping[:] = fc2
    m.jnt_limited[:] = 0
    return Arm(
        mj_model=m, mjx_model=mjx.put_model(m), joint_names=names, rated_torque=rated,
        fc1=fc1, fc2=fc2, dt=float(dt), n_substeps=int(n_substeps), friction=friction,
        v_eps=float(v_eps), path=str(p))


def _coulomb(arm: Arm, qvel):
    """Coulomb part of Eq. 28 (plus Stribeck's static excess when arm.fs is set) and
    its slope d/d(dq) for the implicit step (0 for the exact sign; the Stribeck decay
    is left explicit so the implicit damping never turns negative)."""
    fc1 = jnp.asarray(arm.fc1, qvel.dtype)
    if arm.fs is not None:
        fc1 = fc1 + jnp.asarray(arm.fs, qvel.dtype) * jnp.exp(-(qvel / arm.vs) ** 2)
    if arm.friction == "none":
        return jnp.zeros_like(qvel), jnp.zeros_like(qvel)
    if arm.friction == "sign":
        return fc1 * jnp.sign(qvel), jnp.zeros_like(qvel)
    th = jnp.tanh(qvel / arm.v_eps)
    return fc1 * th, fc1 / arm.v_eps * (1.0 - th * th)


def fused_supported(m: mujoco.MjModel) -> str | None:
    """None if the fused plant step reproduces MuJoCo's Euler step for `m`, else why not."""
    why = chain.supported(m)
    if why:
        return why
    if np.any(m.dof_frictionloss) or np.any(m.jnt_stiffness) or m.neq or m.ntendon:
        return "the model has friction loss, joint springs, equality constraints or tendons"
    if np.any(m.body_gravcomp) or m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
        return "the model uses gravity compensation or an integrator other than Euler"
    if not m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT):
        return "contacts are enabled"
    return None


def resolve_backend(arm: Arm, backend: str) -> Arm:
    """`arm` with its plant step chosen: "mjx", "fused" (ValueError where it does not
    apply) or "auto" (fused where it applies)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    why = fused_supported(arm.mj_model)
    if backend == "fused" and why:
        raise ValueError(f"backend 'fused' does not apply to '{arm.path}': {why}; use 'mjx'")
    chosen = "mjx" if backend == "mjx" or why else "fused"
    return dataclasses.replace(arm, backend=chosen)


def _fused_step(arm: Arm, state: PlantState, tau, mjx_model):
    """MuJoCo's Euler step for a serial hinge chain, from `chain.py`'s dynamics: with B the
    joint damping (viscous friction plus the implicit Coulomb slope),
    (D + h B) qacc = tau - f - C0 dq - G0 - B dq, then dq += h qacc, q += h dq."""
    dyn = chain.make_dynamics(arm.mj_model, stacked=False)
    dt = state.qpos.dtype
    h = arm.dt / arm.n_substeps
    body, damping = None, jnp.asarray(arm.mj_model.dof_damping, dt)
    if mjx_model is not None:
        body = (mjx_model.body_mass, mjx_model.body_inertia, mjx_model.body_ipos)
        damping = jnp.asarray(mjx_model.dof_damping, dt)

    def substep(s: PlantState, _):
        f, slope = _coulomb(arm, s.qvel)  # slope is 0 unless smooth
        D, bias = dyn(s.qpos, s.qvel, body)
        b = damping + slope
        rhs = tau - f - damping * s.qvel
        A = [[D[i][j] + h * b[i] if i == j else D[i][j] for j in range(len(D))] for i in range(len(D))]
        qacc = linalg.spd_solve_shareable(A, [rhs[i] - bias[i] for i in range(len(D))])
        qvel = s.qvel + h * qacc
        return PlantState(s.qpos + h * qvel, qvel), None

    if arm.n_substeps == 1:
        return substep(state, None)[0]
    return jax.lax.scan(substep, state, None, length=arm.n_substeps)[0]


def physics_step(arm: Arm, state: PlantState, tau, mjx_model: mjx.Model | None = None) -> PlantState:
    """Advance one control period with torque `tau` (nj,) held over the substeps.

    `tau` is everything applied at the joints except friction (motor torque
    plus external disturbance). `mjx_model` overrides the arm's model (e.g. a
    perturbed plant; the fused step reads its body masses, inertias, centres
    and damping).
    """
    if arm.backend == "fused":
        return _fused_step(arm, state, tau, mjx_model)
    m = arm.mjx_model if mjx_model is None else mjx_model
    template = mjx.make_data(m)
    damping = m.dof_damping

    def substep(s: PlantState, _):
        f, slope = _coulomb(arm, s.qvel)
        # Linearly implicit Coulomb: MuJoCo subtracts slope*qvel as damping
        # and integrates it implicitly; add it back explicitly.
        mi = m.replace(dof_damping=damping + slope) if arm.friction == "smooth" else m
        d = template.replace(qpos=s.qpos, qvel=s.qvel, qfrc_applied=tau - f + slope * s.qvel)
        d = mjx.step(mi, d)
        return PlantState(d.qpos, d.qvel), None

    if arm.n_substeps == 1:
        return substep(state, None)[0]
    return jax.lax.scan(substep, state, None, length=arm.n_substeps)[0]

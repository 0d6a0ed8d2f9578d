"""The paper's DRSMC (Eqs. 15-19): the sliding-mode law of controllers/smc.py with the
ESO's disturbance compensation and the bound term.

DRSMC (Eq. 17): SMC plus the ESO's compensation -D z3 and the bound term
       f'_c = D ((zeta1 sigma3 + zeta2 f_u) . sgn(s) - zeta3 f_l)     (Eq. 19)
       with zeta1 = exp(-t / tau_z1) and zeta2 = zeta3 = 1 for t < t0, else 0;
       dq_a = z2, and the ESO runs on D0^-1 (u - C0 dq - G0 - tau_fw) (Remark 2),
       so z3 estimates only what the nominal model and the feed-forward miss.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import eso as eso_lib
from drsmc_jax import td as td_lib
from drsmc_jax.controllers.base import Controller, Obs, register
from drsmc_jax.controllers.common import FeedForward, Sliding, check_positive, friction_feedforward, law_reference
from drsmc_jax.controllers.smc import _law_setup, _reach
from drsmc_jax.linalg import matvec, spd_solve_shareable


class Bound(NamedTuple):
    """The bound term f'_c of Eq. 19."""
    sigma3: jax.Array  # (nj,) rad/s^2, ESO error bound (Eq. 13)
    f_u: jax.Array  # (nj,) rad/s^2, upper bound of the initial-state error
    f_l: jax.Array  # (nj,) rad/s^2, lower bound (f_u >= f_l)
    tau_z1: jax.Array  # (nj,) s, decay time of zeta1
    t0: jax.Array  # (nj,) s, switch-off time of zeta2, zeta3


class DRSMCParams(NamedTuple):
    td: td_lib.TDParams
    eso: eso_lib.ESOParams
    law: Sliding
    bound: Bound
    feedforward: FeedForward


class DRSMCState(NamedTuple):
    td: td_lib.TDState
    eso: eso_lib.ESOState
    b0u_prev: jax.Array  # (nj,) D0^-1 (u - C0 dq - G0 - tau_fw) of the last step



@register("drsmc")
def make_drsmc(arm, *, td_eps: float = 0.0, switch_mode: str = "sign", nominal_model=None,
               nominal_method: str = "auto") -> Controller:
    dt, u_max, nom, fc1, fc2 = _law_setup(arm, switch_mode, nominal_model, nominal_method)

    def init(p: DRSMCParams, q0):
        return DRSMCState(td_lib.td_init(q0), eso_lib.eso_init(p.eso, q0, dt), jnp.zeros_like(q0))

    def update(p: DRSMCParams, s: DRSMCState, obs: Obs):
        td = td_lib.td_update(p.td, s.td, obs.q_ref, dt, td_eps)
        es = eso_lib.eso_update(s.eso, s.b0u_prev, obs.q)
        z = es.z
        z2, z3 = z[:, 1], z[:, 2]
        r1, r2, r3 = law_reference(td, obs)
        e1, e2 = r1 - obs.q, r2 - z2
        sv, sw, v = _reach(p.law, e1, e2, switch_mode)
        b = p.bound
        zeta1 = jnp.exp(-obs.t / b.tau_z1)
        zeta23 = jnp.where(obs.t < b.t0, 1.0, 0.0)
        bound = (zeta1 * b.sigma3 + zeta23 * b.f_u) * sw - zeta23 * b.f_l
        D, h = nom.lists(obs.q, z2)
        tau_fw = friction_feedforward(p.feedforward.kf, fc1, fc2, r2)
        u = jnp.clip(matvec(D, v + r3 - z3 + bound) + h + tau_fw, -u_max, u_max)
        b0u = spd_solve_shareable(D, u - h - tau_fw)  # D is SPD: unrolled Cholesky, no LAPACK call per step
        aux = {"z1": z[:, 0], "z2": z2, "z3": z3, "s": sv, "b0u": b0u,
               "q1": td.q1, "q2": td.q2, "q3": td.q3, "ref": r1, "dref": r2, "tau_fw": tau_fw}
        return u, DRSMCState(td, es, b0u), aux

    def check(p: DRSMCParams) -> None:
        td_lib.td_check(p.td, dt, "drsmc")
        eso_lib.check(p.eso, "drsmc")
        check_positive(p, ("c1", "tau_z1"), "drsmc", strict=True)
        check_positive(p, ("xi", "k", "phi", "sigma3", "f_u", "t0", "kf"), "drsmc")
        if not np.all(np.asarray(p.bound.f_u) >= np.asarray(p.bound.f_l)):
            raise ValueError(f"drsmc gains: need f_u >= f_l, got f_u={np.asarray(p.bound.f_u).tolist()}, "
                             f"f_l={np.asarray(p.bound.f_l).tolist()}")

    return Controller("drsmc", DRSMCParams, init, update, check)

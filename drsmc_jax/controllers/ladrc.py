"""Linear ADRC (ref [31]): TD + ESO (Eq. 9, b0 u input) + PD law with disturbance compensation,
    u = (kp (~q_d - z1) + kd (d~q_d - z2) + dd~q_d - z3) / b0."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import eso as eso_lib
from drsmc_jax import td as td_lib
from drsmc_jax.controllers.base import Controller, Obs, register
from drsmc_jax.controllers.common import check_positive, td_params


class LADRCParams(NamedTuple):
    r0: jax.Array
    h0: jax.Array
    c: jax.Array
    r1: jax.Array
    c2: jax.Array
    beta1: jax.Array
    beta2: jax.Array
    beta3: jax.Array
    b0: jax.Array  # (nj,) 1/(kg m^2): estimated control gain D^-1
    kp: jax.Array  # (nj,) 1/s^2
    kd: jax.Array  # (nj,) 1/s


class LADRCState(NamedTuple):
    td: td_lib.TDState
    eso: eso_lib.ESOState
    u_prev: jax.Array  # (nj,) last applied command


@register("ladrc")
def make_ladrc(arm, *, td_eps: float = 0.0) -> Controller:
    dt = arm.dt
    u_max = np.asarray(arm.rated_torque, np.float64)

    def init(p: LADRCParams, q0):
        e = eso_lib.ESOParams(p.beta1, p.beta2, p.beta3)
        return LADRCState(td_lib.td_init(q0), eso_lib.eso_init(e, q0, dt), jnp.zeros_like(q0))

    def update(p: LADRCParams, s: LADRCState, obs: Obs):
        td = td_lib.td_update(td_params(p), s.td, obs.q_ref, dt, td_eps)
        es = eso_lib.eso_update(s.eso, p.b0 * s.u_prev, obs.q)
        z1, z2, z3 = es.z[:, 0], es.z[:, 1], es.z[:, 2]
        u0 = p.kp * (td.q1 - z1) + p.kd * (td.q2 - z2) + td.q3
        u = jnp.clip((u0 - z3) / p.b0, -u_max, u_max)
        aux = {"z1": z1, "z2": z2, "z3": z3, "q1": td.q1, "q2": td.q2, "q3": td.q3}
        return u, LADRCState(td, es, u), aux

    def check(p: LADRCParams) -> None:
        td_lib.td_check(td_params(p), dt, "ladrc")
        eso_lib.check(eso_lib.ESOParams(p.beta1, p.beta2, p.beta3), "ladrc")
        check_positive(p, ("b0",), "ladrc", strict=True)
        check_positive(p, ("kp", "kd"), "ladrc")

    return Controller("ladrc", LADRCParams, init, update, check)

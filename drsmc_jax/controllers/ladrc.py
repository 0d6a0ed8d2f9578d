"""Linear ADRC (ref [31]): TD + ESO (Eq. 9, b0 u input) + PD law with disturbance compensation,
    u = (kp (~q_d - z1) + kd (d~q_d - z2) + dd~q_d - z3) / b0 + tau_fw,
with tau_fw the nominal friction (Eq. 28) at the reference velocity (kf = 1; 0: off) and
the ESO fed b0 (u - tau_fw), so z3 estimates only the friction the feed-forward misses."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import eso as eso_lib
from drsmc_jax import td as td_lib
from drsmc_jax.controllers.base import Controller, Obs, register
from drsmc_jax.controllers.common import FeedForward, check_positive, friction_feedforward, law_reference


class LADRCLaw(NamedTuple):
    b0: jax.Array  # (nj,) 1/(kg m^2): estimated control gain D^-1
    kp: jax.Array  # (nj,) 1/s^2
    kd: jax.Array  # (nj,) 1/s


class LADRCParams(NamedTuple):
    td: td_lib.TDParams
    eso: eso_lib.ESOParams
    law: LADRCLaw
    feedforward: FeedForward


class LADRCState(NamedTuple):
    td: td_lib.TDState
    eso: eso_lib.ESOState
    u_prev: jax.Array  # (nj,) last command net of the feed-forward, u - tau_fw


@register("ladrc")
def make_ladrc(arm, *, td_eps: float = 0.0) -> Controller:
    dt = arm.dt
    u_max = np.asarray(arm.rated_torque, np.float64)
    fc1, fc2 = np.asarray(arm.fc1, np.float64), np.asarray(arm.fc2, np.float64)

    def init(p: LADRCParams, q0):
        return LADRCState(td_lib.td_init(q0), eso_lib.eso_init(p.eso, q0, dt), jnp.zeros_like(q0))

    def update(p: LADRCParams, s: LADRCState, obs: Obs):
        g = p.law
        td = td_lib.td_update(p.td, s.td, obs.q_ref, dt, td_eps)
        es = eso_lib.eso_update(s.eso, g.b0 * s.u_prev, obs.q)
        z = es.z
        z1, z2, z3 = z[:, 0], z[:, 1], z[:, 2]
        r1, r2, r3 = law_reference(td, obs)
        u0 = g.kp * (r1 - z1) + g.kd * (r2 - z2) + r3
        tau_fw = friction_feedforward(p.feedforward.kf, fc1, fc2, r2)
        u = jnp.clip((u0 - z3) / g.b0 + tau_fw, -u_max, u_max)
        aux = {"z1": z1, "z2": z2, "z3": z3, "q1": td.q1, "q2": td.q2, "q3": td.q3, "ref": r1, "dref": r2,
               "tau_fw": tau_fw}
        return u, LADRCState(td, es, u - tau_fw), aux

    def check(p: LADRCParams) -> None:
        td_lib.td_check(p.td, dt, "ladrc")
        eso_lib.check(p.eso, "ladrc")
        check_positive(p, ("b0",), "ladrc", strict=True)
        check_positive(p, ("kp", "kd", "kf"), "ladrc")

    return Controller("ladrc", LADRCParams, init, update, check)

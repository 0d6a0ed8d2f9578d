"""Sliding mode control: the conventional law (ref [41]), and the surface and reaching law
it shares with DRSMC (controllers/drsmc.py, Eqs. 17-19).

Surface (Eq. 15): s = c1 e1 + e2, e1 = ~q_d - q_a, e2 = d~q_d - dq_a.
Reaching law (Eq. 16): ds/dt = -xi sgn(s) - k s.
SMC:   tau = D (c1 e2 + dd~q_d + xi sgn(s) + k s) + C0 dq + G0 + tau_fw,
       dq_a from a filtered difference of the measured angle.
tau_fw (Fig. 1): the nominal friction of Eq. 28 at the reference velocity
       (kf = 1; 0 turns it off); Sec. 4 identifies Eq. 28 for this feed-forward.
~q_d and its derivatives are the TD's outputs, or q_d's own where the scenario
asks for reference feed-forward (Obs.ref_ff).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import td as td_lib
from drsmc_jax.controllers.base import Controller, Obs, register
from drsmc_jax.controllers.common import (SWITCH_MODES, FeedForward, Filter, Sliding, check_positive, diff_filter,
                                         friction_feedforward, law_reference, switch)
from drsmc_jax.linalg import matvec
from drsmc_jax.nominal import make_nominal


class SMCParams(NamedTuple):
    td: td_lib.TDParams
    law: Sliding
    filter: Filter  # of the velocity estimate
    feedforward: FeedForward


class SMCState(NamedTuple):
    td: td_lib.TDState
    y_prev: jax.Array
    dq: jax.Array  # filtered velocity estimate
    started: jax.Array


def _reach(g: Sliding, e1, e2, mode):
    s = g.c1 * e1 + e2
    sw = switch(s, g.phi, mode)
    return s, sw, g.c1 * e2 + g.xi * sw + g.k * s


def _law_setup(arm, switch_mode: str, nominal_model, nominal_method: str):
    """What both sliding-mode laws close over: period, torque limit, nominal model."""
    if switch_mode not in SWITCH_MODES:
        raise ValueError(f"switch_mode must be one of {SWITCH_MODES}, got {switch_mode!r}")
    return (arm.dt, np.asarray(arm.rated_torque, np.float64), make_nominal(arm, nominal_model, nominal_method),
            np.asarray(arm.fc1, np.float64), np.asarray(arm.fc2, np.float64))


@register("smc")
def make_smc(arm, *, td_eps: float = 0.0, switch_mode: str = "sign", nominal_model=None,
             nominal_method: str = "auto") -> Controller:
    dt, u_max, nom, fc1, fc2 = _law_setup(arm, switch_mode, nominal_model, nominal_method)

    def init(p: SMCParams, q0):
        z = jnp.zeros_like(q0)
        return SMCState(td_lib.td_init(q0), q0, z, jnp.asarray(False))

    def update(p: SMCParams, s: SMCState, obs: Obs):
        td = td_lib.td_update(p.td, s.td, obs.q_ref, dt, td_eps)
        r1, r2, r3 = law_reference(td, obs)
        dq = diff_filter(obs.q, s.y_prev, s.dq, s.started, p.filter.tf, dt)
        e1, e2 = r1 - obs.q, r2 - dq
        sv, _, v = _reach(p.law, e1, e2, switch_mode)
        D, h = nom.lists(obs.q, dq)
        tau_fw = friction_feedforward(p.feedforward.kf, fc1, fc2, r2)
        u = jnp.clip(matvec(D, v + r3) + h + tau_fw, -u_max, u_max)
        aux = {"s": sv, "dq": dq, "q1": td.q1, "q2": td.q2, "q3": td.q3, "ref": r1, "dref": r2,
               "tau_fw": tau_fw}
        return u, SMCState(td, obs.q, dq, jnp.asarray(True)), aux

    def check(p: SMCParams) -> None:
        td_lib.td_check(p.td, dt, "smc")
        check_positive(p, ("c1",), "smc", strict=True)
        check_positive(p, ("xi", "k", "phi", "tf", "kf"), "smc")

    return Controller("smc", SMCParams, init, update, check)

"""The closed loop of Fig. 1 as one `lax.scan`:
reference -> controller -> actuator -> plant (+ disturbance) -> sensor.

`make_rollout` returns a pure single-scenario function; `vmap` it over any
batch of (gains x scenario) pairs. A rollout that diverges (non-finite or
out-of-bound state) is flagged, its plant state is frozen at the last good
values and non-finite torques are zeroed, so it never poisons the batch.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import actuator as actuator_lib
from drsmc_jax import sensor as sensor_lib
from drsmc_jax.controllers.base import Controller, Obs
from drsmc_jax.plant import Arm, PlantState, physics_step
from drsmc_jax.sensor import SensorConfig  # noqa: F401  (the loop's sensor settings, re-exported)
from drsmc_jax.signals import Disturbance, Reference, disturbance_value, reference_derivatives, reference_value


class Scenario(NamedTuple):
    ref: Reference
    dist: Disturbance
    key: jax.Array  # PRNG key of the sensor noise
    q0: jax.Array  # (nj,) initial joint angles [rad]


class Trace(NamedTuple):
    """Per-step records, (T, nj) each (None where not recorded), plus the flag."""
    q: jax.Array | None  # true joint angles at t_k
    dq: jax.Array | None  # true joint velocities
    q_meas: jax.Array | None  # measured angles the controller saw
    q_ref: jax.Array | None  # desired angles q_d
    q_law: jax.Array | None  # the law's own reference (TD output ~q_d, or q_d): e1 = q_law - q_meas (Eq. 15)
    dq_law: jax.Array | None  # its velocity
    tau_cmd: jax.Array | None  # controller output
    tau: jax.Array | None  # applied motor torque (after the actuator)
    dist: jax.Array | None  # external disturbance torque
    aux: dict | None  # controller internals, e.g. ESO states
    diverged: jax.Array  # () bool


ALL_FIELDS = ("q", "dq", "q_meas", "q_ref", "q_law", "dq_law", "tau_cmd", "tau", "dist", "aux")
# divergence bounds of every loop (make_rollout, fused.make_batched): max |q - q0| [rad], max |dq| [rad/s]
Q_BOUND, DQ_BOUND = 2 * np.pi, 50.0


class Reducer(NamedTuple):
    """Accumulates a result over the scan instead of stacking records (saves memory)."""
    init: object  # (nj, dtype) -> acc
    update: object  # (acc, rec: dict, k) -> acc; rec has the ALL_FIELDS entries
    finalize: object  # acc -> result


def time_signals(scenario: Scenario, t):
    """What a step reads of the scenario at time t, none of it state-dependent:
    (q_ref, dq_ref, ddq_ref, disturbance torque)."""
    return (reference_value(scenario.ref, t), *reference_derivatives(scenario.ref, t),
            disturbance_value(scenario.dist, t))


def _make_step(arm, controller, sensor, actuator, q_bound, dq_bound, mjx_model):
    act = actuator if actuator is not None else actuator_lib.ideal(arm.rated_torque)
    sens = sensor if isinstance(sensor, sensor_lib.Sensor) else sensor_lib.encoder(sensor)
    dt = arm.dt

    def init(params, scenario):
        q0 = scenario.q0
        ps0 = PlantState(q0, jnp.zeros_like(q0))
        return (ps0, controller.init(params, q0), sens.init(q0, scenario.key),
                act.init(arm.nj, q0.dtype), jnp.asarray(False))

    def step(params, scenario, carry, k, noise=None, signals=None):
        """One control period; `noise`, when given, is the sensor noise drawn ahead
        (sens.draw at step k), else the sensor draws it; `signals`, when given, is
        time_signals(scenario, k * dt) computed ahead."""
        ps, cs, ss, as_, div = carry
        q0 = scenario.q0
        t = k * dt
        q_meas, ss = sens.read(ss, ps.qpos, k) if noise is None else sens.read_with(ss, ps.qpos, noise)
        q_ref, dq_ref, ddq_ref, dist = time_signals(scenario, t) if signals is None else signals
        tau_cmd, cs, aux = controller.update(params, cs, Obs(t, k, q_meas, q_ref, dq_ref, ddq_ref,
                                                             scenario.ref.ff))
        tau, as_ = act.apply(as_, tau_cmd, ps.qvel)
        cmd_ok = jnp.all(jnp.isfinite(tau_cmd))
        tau = jnp.where(jnp.isfinite(tau), tau, 0.0)
        new = physics_step(arm, ps, tau + dist, mjx_model)
        bad = ~(cmd_ok & jnp.all(jnp.isfinite(new.qpos)) & jnp.all(jnp.isfinite(new.qvel))
                & jnp.all(jnp.abs(new.qpos - q0) <= q_bound) & jnp.all(jnp.abs(new.qvel) <= dq_bound))
        div = div | bad
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(div, a, b), ps, new)
        rec = dict(q=ps.qpos, dq=ps.qvel, q_meas=q_meas, q_ref=q_ref, q_law=aux.get("ref", q_ref),
                   dq_law=aux.get("dref", dq_ref), tau_cmd=tau_cmd, tau=tau, dist=dist, aux=aux)
        return (new, cs, ss, as_, div), rec

    return init, step, sens


def make_rollout(arm: Arm, controller: Controller, horizon: int, *,
                 sensor: SensorConfig | sensor_lib.Sensor, actuator: actuator_lib.Actuator | None = None,
                 record: Sequence[str] = ALL_FIELDS, q_bound: float = Q_BOUND,
                 dq_bound: float = DQ_BOUND, mjx_model=None, reducer: Reducer | None = None,
                 checkpoint: bool = False, unroll: int = 1):
    """Build `run(params, scenario) -> Trace` for `horizon` control steps.

    q_bound: max |q - q0| [rad]; dq_bound: max |dq| [rad/s]; beyond either, or
    with a non-finite state or torque command, the rollout is flagged diverged.
    With `reducer`, `run` returns (reducer.finalize(acc), diverged) instead.
    `checkpoint` wraps the scan body in jax.checkpoint (reverse mode through
    long horizons stores one carry per step instead of every intermediate).
    `unroll` is passed to lax.scan (steps per loop iteration; 1 = a plain loop).
    """
    unknown = set(record) - set(ALL_FIELDS)
    if unknown:
        raise ValueError(f"unknown record field(s) {sorted(unknown)}; choose from {ALL_FIELDS}")
    init, step, _ = _make_step(arm, controller, sensor, actuator, q_bound, dq_bound, mjx_model)

    def run(params, scenario: Scenario):
        carry0 = init(params, scenario)
        if reducer is None:
            def body(carry, k):
                carry, rec = step(params, scenario, carry, k)
                return carry, {f: rec[f] for f in record}
        else:
            carry0 = (carry0, reducer.init(arm.nj, scenario.q0.dtype))

            def body(carry, k):
                inner, acc = carry
                inner, rec = step(params, scenario, inner, k)
                return (inner, reducer.update(acc, rec, k)), None
        if checkpoint:
            body = jax.checkpoint(body)
        carry, out = jax.lax.scan(body, carry0, jnp.arange(horizon), unroll=unroll)
        if reducer is not None:
            (inner, acc) = carry
            return reducer.finalize(acc), inner[-1]
        return Trace(**{f: out.get(f) for f in ALL_FIELDS}, diverged=carry[-1])

    return run


def stack_scenarios(scenarios: Sequence[Scenario]) -> Scenario:
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)


def rollout(arm: Arm, controller: Controller, params, scenario: Scenario, horizon: int, **kw) -> Trace:
    """Convenience: jit one rollout; batch axis 0 of `params`/`scenario` if they carry one."""
    run = make_rollout(arm, controller, horizon, **kw)
    batched = np.ndim(scenario.q0) == 2
    if batched:
        p_axes = 0 if np.ndim(jax.tree_util.tree_leaves(params)[0]) == 2 else None
        run = jax.vmap(run, in_axes=(p_axes, 0))
    return jax.jit(run)(params, scenario)

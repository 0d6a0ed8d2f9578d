"""Sensor block: true joint angle -> the angle the controller measures.

Like the actuator (drsmc_jax/actuator.py), a sensor is an `init`/`read` pair whose
state rides in the scan carry. `encoder(SensorConfig)` is the paper's (Sec. 4.1):
the angle delayed by whole control steps plus white noise.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

DEG = jnp.pi / 180.0


class SensorConfig(NamedTuple):
    """[sensor] of the config (config.sensor_from_config)."""
    noise_std_deg: float  # white noise on the measured angle [deg]
    delay_steps: int  # measurement delay [control steps]


class Sensor(NamedTuple):
    name: str
    init: Callable  # (q0, key) -> state
    read: Callable  # (state, q_true, step) -> (q_meas, state)
    # The same read split in two, for loops that draw the noise ahead (the fused loop):
    # draw(key, step, like) -> noise; read_with(state, q_true, noise) -> (q_meas, state).
    draw: Callable | None = None
    read_with: Callable | None = None


class SensorState(NamedTuple):
    buffer: jax.Array  # (delay, nj) past true angles, oldest first
    key: jax.Array  # PRNG key for the noise


def sensor_init(q0, delay_steps: int, key) -> SensorState:
    return SensorState(buffer=jnp.broadcast_to(q0, (delay_steps,) + q0.shape), key=key)


def sensor_noise(key, step, noise_std, like) -> jax.Array:
    """The white Gaussian noise of std `noise_std` [rad] added at `step`: fold_in(key, step)."""
    return noise_std * jax.random.normal(jax.random.fold_in(key, step), like.shape, like.dtype)


def sensor_read_with(state: SensorState, q_true, noise) -> tuple[jax.Array, SensorState]:
    """q_true delayed by `delay_steps` control steps, plus `noise`."""
    if state.buffer.shape[0] == 0:
        q_del, buf = q_true, state.buffer
    else:
        q_del = state.buffer[0]
        buf = jnp.concatenate([state.buffer[1:], q_true[None]], axis=0)
    return q_del + noise, SensorState(buf, state.key)


def sensor_read(state: SensorState, q_true, noise_std, step) -> tuple[jax.Array, SensorState]:
    """Measured angle: q_true delayed by `delay_steps` control steps, plus white
    Gaussian noise of std `noise_std` [rad], drawn from fold_in(key, step)."""
    return sensor_read_with(state, q_true, sensor_noise(state.key, step, noise_std, q_true))


def encoder(cfg: SensorConfig) -> Sensor:
    """The delayed, noisy angle measurement of `cfg` (noise std in deg, delay in steps)."""
    delay = int(cfg.delay_steps)
    noise_rad = float(cfg.noise_std_deg) * float(DEG)

    def init(q0, key):
        return sensor_init(q0, delay, key)

    def read(state, q_true, step):
        return sensor_read(state, q_true, noise_rad, step)

    def draw(key, step, like):
        return sensor_noise(key, step, noise_rad, like)

    return Sensor("encoder", init, read, draw, sensor_read_with)

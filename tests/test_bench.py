"""train.bench helpers: lax.scan unroll leaves the closed loop unchanged, the HLO kernel count."""
import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import config as cfglib
from drsmc_jax import signals
from tests import refs
from drsmc_jax.loop import Scenario, make_rollout
from train import bench


def test_unroll_gives_the_same_trace(arm, pid, pid_gains, cfg):
    q0 = jnp.asarray(np.deg2rad(np.asarray(cfg["arm"]["q0_deg"])), jnp.zeros(0).dtype)
    ref = refs.square_reference(arm.nj, amp_deg=15.0, period=0.05)
    sc = Scenario(ref._replace(offset=ref.offset + q0), signals.no_disturbance(arm.nj), jax.random.PRNGKey(0), q0)
    a = jax.jit(make_rollout(arm, pid, 40, sensor=cfglib.sensor_from_config(cfg), record=("q", "tau")))(pid_gains, sc)
    b = jax.jit(make_rollout(arm, pid, 40, sensor=cfglib.sensor_from_config(cfg), record=("q", "tau"), unroll=4))(pid_gains, sc)
    np.testing.assert_allclose(np.asarray(a.q), np.asarray(b.q), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.tau), np.asarray(b.tau), rtol=1e-4, atol=1e-4)
    assert bool(a.diverged) == bool(b.diverged)


def test_loop_kernels_counts_the_scan_body():
    def f(x):
        return jax.lax.scan(lambda c, k: (jnp.sin(c) * 2.0 + k, None), x, jnp.arange(12.0))[0]
    hlo = jax.jit(f).lower(jnp.ones(3)).compile().as_text()
    k, ops = bench.loop_kernels(hlo, 12)
    assert k is not None and k >= 1 and sum(ops.values()) >= 1
    assert bench.loop_kernels(hlo, 7) == (None, {})  # no loop of that trip count

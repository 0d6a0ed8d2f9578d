"""DRSMC closed loop with the nominal model from MJX vs from chain.py, side by side.

    python tools/bench_nominal.py [--batches 1600,32768] [--horizon 1000]
"""
import argparse
import time

import drsmc_jax  # noqa: F401  (CPU XLA flag before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, signals
from drsmc_jax.loop import Scenario, make_rollout


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--batches", default="1600,32768")
    p.add_argument("--horizon", type=int, default=1000)
    p.add_argument("--controller", default="drsmc")
    a = p.parse_args()
    cfg = cfglib.load_config()
    arm = cfglib.arm_from_config(cfg)
    q0 = jnp.asarray(cfglib.q0_from_config(cfg, arm), jnp.float32)
    dev = jax.devices()[0]
    print(f"device {dev.platform} ({dev.device_kind}), jax {jax.__version__}")
    print(f"{'controller':<10}{'nominal':>8}{'batch':>8}{'steps/s':>15}{'compile [s]':>13}")
    for b in (int(x) for x in a.batches.split(",")):
        refs = signals.random_references(jax.random.PRNGKey(1), b, arm.nj)
        refs = refs._replace(offset=refs.offset + q0)
        dist = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), signals.no_disturbance(arm.nj))
        sc = Scenario(refs, dist, jax.random.split(jax.random.PRNGKey(0), b), jnp.broadcast_to(q0, (b, arm.nj)))
        rates = {}
        for method in ("mjx", "chain"):
            c = controllers.make(a.controller, arm, nominal_method=method)
            params = cfglib.default_gains(cfg, c, arm.nj, arm)
            f = jax.jit(jax.vmap(make_rollout(arm, c, a.horizon, record=("q",)), in_axes=(None, 0)))
            t0 = time.perf_counter()
            out = jax.block_until_ready(f(params, sc))
            comp = time.perf_counter() - t0
            ts = []
            for _ in range(3):
                t0 = time.perf_counter()
                out = jax.block_until_ready(f(params, sc))
                ts.append(time.perf_counter() - t0)
            rates[method] = b * a.horizon / float(np.median(ts))
            print(f"{a.controller:<10}{method:>8}{b:>8}{rates[method]:>15,.0f}{comp:>13.1f}"
                  f"{'' if not bool(jnp.any(out.diverged)) else '  DIVERGED'}", flush=True)
        print(f"  chain / mjx at batch {b}: {rates['chain'] / rates['mjx']:.2f}x")


if __name__ == "__main__":
    main()

"""The fused loop against the vmapped scan on this device: J_e of every rollout, the
divergence flags and the wall time of each, side by side in one process.

    python tools/fused_check.py [--controllers pid,ladrc,smc,drsmc] [--batch 1600] [--horizon 2000]
                                [--blocks 32,64]

--blocks also times the kernel at each block size (rollouts per program); --hw-math times it
with libdevice's and with the GPU's own sines and cosines (fused.HW_MATH) in place of the
default's one row; --share times it with the plant's and the nominal model's dynamics as
one piece of code (fused.SHARE_CALLS: on two lanes and in a loop, fused.PAIRS) and as two,
and with the TD's two fhan calls apart (td.SHARE_FHAN off). --actuator mlp puts an actuation
network in every loop (--net FILE, else random weights of its shape: timing, not tracking);
with --hw-math its ELU's expm1 goes to the hardware too.
"""
import argparse
import time

import drsmc_jax  # noqa: F401  (XLA CPU flag before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import compile_cache
from drsmc_jax import config as cfglib
from drsmc_jax import controllers, fused, loop, objectives, tune
from drsmc_jax.plant import resolve_backend


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controllers", default="pid,ladrc,smc,drsmc")
    ap.add_argument("--batch", type=int, default=1600)
    ap.add_argument("--horizon", type=int, default=2000)
    ap.add_argument("--mode", default="auto", help="fused loop mode (auto, xla, pallas, interpret)")
    ap.add_argument("--blocks", default="", help="block sizes to time the fused loop at (default: its own)")
    ap.add_argument("--hw-math", action="store_true", help="also the kernel with libdevice's and with the GPU's sin/cos")
    ap.add_argument("--no-mjx", action="store_true", help="leave the MJX scan out (its compile is the longest)")
    ap.add_argument("--sync", action="store_true",
                    help="also the kernel with a barrier at each step (fused.SYNC_WARPS), at each --blocks size too")
    ap.add_argument("--share", action="store_true",
                    help="the kernel with and without the dynamics' calls paired (fused.SHARE_CALLS), and with "
                         "the TD's apart (td.SHARE_FHAN off), not the MJX scan")
    ap.add_argument("--actuator", default="ideal", choices=("ideal", "mlp"), help="actuator in every loop")
    ap.add_argument("--net", default=None, help="with --actuator mlp: an actuation network file (train.train_actuator)")
    ap.add_argument("--net-kernel", action="store_true",
                    help="with --actuator mlp: also the kernel with the network the other way (fused.NET_KERNEL: "
                         "'off' or 'loop', whichever is not the default)")
    args = ap.parse_args()
    compile_cache.enable()  # a second run of the same kernels (under a profiler) skips their compiles
    cfg = cfglib.load_config()
    arm0 = cfglib.arm_from_config(cfg)
    st = tune.settings_from_config(cfg)
    q0 = cfglib.q0_from_config(cfg, arm0)
    B, T = args.batch, args.horizon
    sc = tune.sample_scenarios(jax.random.PRNGKey(0), B, arm0, q0, st.train, T * arm0.dt)
    red = objectives.law_reducer(arm0.dt, T, st.law_w, u_scale=np.asarray(arm0.rated_torque))
    sensor = cfglib.sensor_from_config(cfg)
    act = network(args, arm0) if args.actuator == "mlp" else None
    print(f"device {jax.devices()[0]}, dtype {jnp.zeros(0).dtype}, batch {B}, horizon {T}, "
          f"fused mode {fused.resolve_mode(args.mode)}, actuator {args.actuator}{f' ({args.net})' if args.net else ''}")
    for name in args.controllers.split(","):
        arm = resolve_backend(arm0, "fused")
        ctrl = controllers.make(name, arm)
        p0 = cfglib.default_gains(cfg, ctrl, arm.nj, arm)
        # candidates spread around the defaults, so rollouts differ in gains too
        scale = 1.0 + 0.2 * (jnp.arange(B) % 7 - 3) / 3
        params = jax.tree_util.tree_map(lambda x: x[None] * scale.reshape((B,) + (1,) * x.ndim).astype(x.dtype), p0)
        params = cbase_fix(name, params, p0)
        runs = {} if args.share or args.no_mjx else {"mjx scan": jax.jit(jax.vmap(loop.make_rollout(
            resolve_backend(arm0, "mjx"), controllers.make(name, resolve_backend(arm0, "mjx")), T, sensor=sensor,
            reducer=red, actuator=act)))}
        runs["fused scan"] = jax.jit(jax.vmap(loop.make_rollout(arm, ctrl, T, sensor=sensor, reducer=red, actuator=act)))
        if args.share:
            for on in (False, "loop", "lanes"):
                runs[f"fused loop, calls {'paired, ' + on if on else 'apart'}"] = jax.jit(fused.make_batched(
                    arm, ctrl, T, sensor=sensor, reducer=red, actuator=act, mode=args.mode, share_calls=on))
            if name in ("ladrc", "drsmc", "smc"):  # the TD's two fhan calls apart (td.SHARE_FHAN off)
                runs["fused loop, calls paired, lanes, TD's apart"] = fhan_apart(jax.jit(fused.make_batched(
                    arm, ctrl, T, sensor=sensor, reducer=red, actuator=act, mode=args.mode, share_calls=True)))
        elif not args.hw_math:  # with it, the two rows below (the default is one of them)
            runs["fused loop"] = jax.jit(fused.make_batched(arm, ctrl, T, sensor=sensor, reducer=red, actuator=act, mode=args.mode))
        else:
            for hw, tag in ((False, "libdevice"), (True, "hardware")):
                runs[f"fused loop, {tag} sin/cos{'/expm1' if act else ''}"] = jax.jit(fused.make_batched(
                    arm, ctrl, T, sensor=sensor, reducer=red, actuator=act, mode=args.mode, hw_math=hw))
        if args.net_kernel and act is not None:  # the other of the two, beside the default's row(s)
            nk = "loop" if fused.NET_KERNEL == "off" else "off"
            runs[f"fused loop, network {nk}"] = jax.jit(fused.make_batched(
                arm, ctrl, T, sensor=sensor, reducer=red, actuator=act, mode=args.mode, net_kernel=nk))
        for blk in [None] * args.sync + [int(b) for b in args.blocks.split(",") if b]:
            if blk is not None:
                runs[f"fused loop block {blk}"] = jax.jit(fused.make_batched(
                    arm, ctrl, T, sensor=sensor, reducer=red, actuator=act, mode=args.mode, block=blk))
            if args.sync:
                runs[f"fused loop{f' block {blk}' if blk else ''}, warps synced"] = with_setting(
                    fused, "SYNC_WARPS", True, jax.jit(fused.make_batched(
                        arm, ctrl, T, sensor=sensor, reducer=red, actuator=act, mode=args.mode, block=blk)))
        why = fused.unfit(act, args.mode)
        if why:
            print(f"{name:<6} the fused loop is left out: {why}")
            runs = {k: v for k, v in runs.items() if not k.startswith("fused loop")}
        out, w = {}, max(map(len, runs))
        for tag, f in runs.items():
            t0 = time.perf_counter()
            r = jax.block_until_ready(f(params, sc))
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            r = jax.block_until_ready(f(params, sc))
            sec = time.perf_counter() - t0
            out[tag] = r
            print(f"{name:<6} {tag:<{w}} compile+run {first:7.1f} s, run {sec:8.4f} s = {B * T / sec:14,.0f} steps/s "
                  f"({sec / T * 1e6:8.2f} us/step), diverged {int(np.sum(np.asarray(r[1])))}", flush=True)
        ref = np.asarray(out["fused scan"][0][0])
        for tag in [t for t in runs if t != "fused scan"]:
            J = np.asarray(out[tag][0][0])
            ok = np.isfinite(ref) & np.isfinite(J)
            rel = np.max(np.abs(J - ref)[ok] / np.maximum(np.abs(ref[ok]), 1e-12)) if ok.any() else float("nan")
            same_div = bool(np.all(np.asarray(out[tag][1]) == np.asarray(out["fused scan"][1])))
            print(f"{name:<6} {tag} vs fused scan: max rel |dJ_e| {rel:.2e}, same divergence flags {same_div}")


def network(args, arm):
    """The actuation network in the loop: args.net, or random weights of its shape."""
    from drsmc_jax import actuation_net as an
    net = an.load(args.net, arm.nj) if args.net else an.untrained(arm.nj, arm.joint_names, 1.0 / arm.dt, x_std=10.0)
    return an.mlp_actuator(net, arm.rated_torque)


def with_setting(module, name, value, f):
    """f traced (on its first call) with module.name = value."""
    def run(*a):
        old = getattr(module, name)
        setattr(module, name, value)
        try:
            return f(*a)
        finally:
            setattr(module, name, old)
    return run


def fhan_apart(f):
    """f traced with the TD's two fhan calls as two (td.SHARE_FHAN off)."""
    from drsmc_jax import td
    return with_setting(td, "SHARE_FHAN", False, f)


def cbase_fix(name, params, p0):
    """Keep gains the checks need ordered (f_u >= f_l) after scaling."""
    from drsmc_jax.controllers import base as cbase
    if name == "drsmc":
        params = cbase.replace(params, f_l=jnp.minimum(params.bound.f_l, params.bound.f_u))
    return params


if __name__ == "__main__":
    main()

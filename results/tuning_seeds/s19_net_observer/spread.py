"""Sensitivity of Table 2's rows to noise seeds and to a tiny gain change, with the network in the loop."""
import numpy as np, jax.numpy as jnp, jax
import drsmc_jax  # noqa
from drsmc_jax import config as cfglib, controllers, robust
from drsmc_jax.controllers import base as cbase
from drsmc_jax.twin import twin_arm
from train.reproduce import Evaluator, NAMES
from train import tuning_cli

cfg = cfglib.load_config()
arm = cfglib.arm_from_config(cfg)
defaults = {n: cfglib.default_gains(cfg, controllers.make(n, arm), arm.nj, arm) for n in NAMES}
d = defaults["drsmc"]
def bump(p, name, j, f):
    v0 = cbase.get(p, name); v = np.array(v0); v[j] *= f
    return cbase.replace(p, **{name: jnp.asarray(v, v0.dtype)})
sets = {"default": defaults, "k5x1.01": dict(defaults, drsmc=bump(d, "k", 4, 1.01)), "k5x1.10": dict(defaults, drsmc=bump(d, "k", 4, 1.10))}
labels = list(sets); gb = {i: sets[l] for i, l in enumerate(labels)}
ev = Evaluator(arm, cfg)
net, _ = tuning_cli.load_actuator("/tmp/repro18/actuator/net.npz", arm)
ev.actuators["net"] = net
NS = 8
for where, pl in (("net", robust.stack([robust.plant_params(arm)])), ("twin", robust.stack([robust.plant_params(twin_arm(arm))])), ("sim", robust.stack([robust.plant_params(arm)]))):
    cases = [dict(ctrl="drsmc", tseed=i, plant=0, noise=n) for i in range(len(labels)) for n in range(NS)]
    tr, per = ev.run(where, "disturbance", cases, gb, pl)
    for key in ("M_p", "M_a"):
        print(f"--- {where} disturbance {key} per joint, noise seeds 0-{NS-1}")
        for i, l in enumerate(labels):
            a = np.array([np.asarray(per[i * NS + n]["paper"][key], float) for n in range(NS)])  # (NS, nj)
            print(f"{l:>8}: mean {np.round(a.mean(0), 4)}  seed-spread (std/mean) {np.round(a.std(0) / a.mean(0), 3)}")
        a0 = np.array([np.asarray(per[n]["paper"][key], float) for n in range(NS)])
        for i in (1, 2):
            a = np.array([np.asarray(per[i * NS + n]["paper"][key], float) for n in range(NS)])
            print(f"  {labels[i]} vs default, paired per seed, rel change: mean {np.round((a.mean(0) / a0.mean(0) - 1) * 100, 1)} %; "
                  f"per-seed std {np.round(((a / a0) - 1).std(0) * 100, 1)} %")

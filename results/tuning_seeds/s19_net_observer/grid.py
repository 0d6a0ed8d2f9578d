"""DRSMC on the twin / net-in-loop over a structured family: ESO bandwidth form (w), phi, k."""
import itertools, numpy as np, jax.numpy as jnp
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
def setp(p, **kv):
    return cbase.replace(p, **{k: jnp.full_like(cbase.get(p, k), v) for k, v in kv.items()})
sets = {"default": defaults}
for w, phi, k in itertools.product((60.0, 100.0, 150.0, 300.0), (0.1, 0.3), (100.0, 30.0)):
    sets[f"w{w:g} phi{phi:g} k{k:g}"] = dict(defaults, drsmc=setp(d, beta1=3 * w, beta2=3 * w * w, beta3=w ** 3, phi=phi, k=k))
labels = list(sets); gb = {i: sets[l] for i, l in enumerate(labels)}
ev = Evaluator(arm, cfg)
net, _ = tuning_cli.load_actuator("/tmp/repro18/actuator/net.npz", arm)
ev.actuators["net"] = net
NS = 3
for where, pl in (("twin", robust.stack([robust.plant_params(twin_arm(arm))])), ("net", robust.stack([robust.plant_params(arm)]))):
    res = {}
    for scen, keys in (("square", ("overshoot", "ess", "iae", "chattering")), ("disturbance", ("M_p", "M_a", "iae", "chattering"))):
        cases = [dict(ctrl="drsmc", tseed=i, plant=0, noise=n) for i in range(len(labels)) for n in range(NS)]
        tr, per = ev.run(where, scen, cases, gb, pl)
        for i, l in enumerate(labels):
            ms = [per[i * NS + n]["paper"] for n in range(NS)]
            res.setdefault(l, []).extend(f"{scen[:4]} {k} {np.mean([np.mean(np.asarray(m[k], float)) for m in ms]):.4g}" for k in keys)
    print(f"--- {where} (paper errors, means over joints and noise seeds 0-{NS-1})")
    for l in labels:
        print(f"{l:>22}: " + "; ".join(res[l]))

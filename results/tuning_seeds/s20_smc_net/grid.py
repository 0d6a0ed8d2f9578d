"""SMC over c1, k, phi, tf (others default), means over joints and noise seeds 0-2.
    grid.py          softer sets, on the twin and on the nominal arm with the network (grid.log)
    grid.py stiff    stiffer sets, on the twin only (grid_stiff.log)"""
import itertools, sys, numpy as np, jax.numpy as jnp
import drsmc_jax  # noqa
from drsmc_jax import config as cfglib, controllers, robust
from drsmc_jax.controllers import base as cbase
from drsmc_jax.twin import twin_arm
from train.reproduce import Evaluator, NAMES
from train import tuning_cli

cfg = cfglib.load_config()
arm = cfglib.arm_from_config(cfg)
defaults = {n: cfglib.default_gains(cfg, controllers.make(n, arm), arm.nj, arm) for n in NAMES}
d = defaults["smc"]
def setp(p, **kv):
    return cbase.replace(p, **{k: jnp.full_like(cbase.get(p, k), v) for k, v in kv.items()})
sets = {"default": defaults}
STIFF = sys.argv[1:] == ["stiff"]
grid = (((100.0, 150.0, 200.0), (100.0, 150.0, 200.0), (0.05, 0.2, 0.5), (0.002,)) if STIFF
        else ((100.0, 50.0, 30.0), (100.0, 50.0, 25.0), (0.05, 0.2), (0.002, 0.005)))
for c1, k, phi, tf in itertools.product(*grid):
    sets[f"c1 {c1:g} k {k:g} phi {phi:g} tf {tf:g}"] = dict(defaults, smc=setp(d, c1=c1, k=k, phi=phi, tf=tf))
labels = list(sets); gb = {i: sets[l] for i, l in enumerate(labels)}
ev = Evaluator(arm, cfg)
net, _ = tuning_cli.load_actuator("/tmp/net/out/actuator/net.npz", arm)
ev.actuators["net"] = net
NS = 3
wheres = [("twin", robust.stack([robust.plant_params(twin_arm(arm))]))]
if not STIFF:
    wheres.append(("net", robust.stack([robust.plant_params(arm)])))
for where, pl in wheres:
    res = {}
    for scen, keys in (("square", ("settling_time", "overshoot", "ess", "iae", "chattering")), ("disturbance", ("M_p", "M_pp", "M_a", "chattering"))):
        cases = [dict(ctrl="smc", tseed=i, plant=0, noise=n) for i in range(len(labels)) for n in range(NS)]
        tr, per = ev.run(where, scen, cases, gb, pl)
        for i, l in enumerate(labels):
            ms = [per[i * NS + n]["paper"] for n in range(NS)]
            res.setdefault(l, []).extend(f"{scen[:4]} {k} {np.mean([np.mean(np.asarray(m[k], float)) for m in ms]):.4g}" for k in keys)
    print(f"--- {where} (paper errors, means over joints and noise seeds 0-{NS-1})", flush=True)
    for l in labels:
        print(f"{l:>32}: " + "; ".join(res[l]), flush=True)

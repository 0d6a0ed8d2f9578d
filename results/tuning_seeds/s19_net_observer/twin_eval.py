"""Evaluate DRSMC gains files on the hardware twin (and the nominal sim) vs defaults.
usage: twin_eval.py LABEL=FILE ...   (LABEL 'default' added automatically)"""
import sys, numpy as np
import drsmc_jax  # noqa
from drsmc_jax import config as cfglib, controllers
from drsmc_jax.gains import load_gains
from drsmc_jax.twin import twin_arm
from drsmc_jax import robust
from train.reproduce import Evaluator, NAMES

cfg = cfglib.load_config()
arm = cfglib.arm_from_config(cfg)
defaults = {n: cfglib.default_gains(cfg, controllers.make(n, arm), arm.nj, arm) for n in NAMES}
sets = {"default": defaults}
for a in sys.argv[1:]:
    lab, f = a.split("=", 1)
    sets[lab] = dict(defaults, drsmc=load_gains(f, controllers.make("drsmc", arm), arm))
ev = Evaluator(arm, cfg)
labels = list(sets)
gains_by_seed = {i: sets[l] for i, l in enumerate(labels)}
NS = 3
for where, pl in (("twin", robust.stack([robust.plant_params(twin_arm(arm))])), ("sim", robust.stack([robust.plant_params(arm)]))):
    for scen, keys in (("square", ("settling_time", "overshoot", "ess", "iae", "chattering")), ("disturbance", ("M_p", "M_pp", "M_a", "iae", "chattering"))):
        cases = [dict(ctrl="drsmc", tseed=i, plant=0, noise=n) for i in range(len(labels)) for n in range(NS)]
        tr, per = ev.run(where, scen, cases, gains_by_seed, pl)
        print(f"--- {where} {scen} (paper errors, mean over joints and noise 0-{NS-1}; per joint in brackets)")
        for i, l in enumerate(labels):
            ms = [per[i * NS + n]["paper"] for n in range(NS)]
            row = []
            for k in keys:
                if k not in ms[0]:
                    continue
                v = np.mean([np.asarray(m[k], float) for m in ms], axis=0)
                row.append(f"{k} {np.mean(v):.4g} [" + " ".join(f"{x:.3g}" for x in np.ravel(v)) + "]")
            print(f"{l:>10}: " + "; ".join(row))

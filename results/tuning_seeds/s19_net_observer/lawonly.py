"""Law stage through the network with a chosen bounds table and start. usage: lawonly.py OUT SEED MODE
MODE: lawonly (DRSMC law genes, default ESO) | w150 (start ESO at w=150 bandwidth form, law genes)"""
import sys, pathlib, jax.numpy as jnp
import drsmc_jax  # noqa
from drsmc_jax import config as cfglib, controllers, tune
from drsmc_jax.controllers import base as cbase
from drsmc_jax.tune.settings import settings_from_config
from train import tuning_cli

out, seed, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
cfg = cfglib.load_config(overrides=[f"tune.seed={seed}"])
arm = cfglib.arm_from_config(cfg)
settings = settings_from_config(cfg)
net, nid = tuning_cli.load_actuator("/tmp/repro18/actuator/net.npz", arm)
ctrl = controllers.make("drsmc", arm)
base = cfglib.default_gains(cfg, ctrl, arm.nj, arm)
if mode == "w150":
    w = 150.0
    base = cbase.replace(base, **{k: jnp.full_like(cbase.get(base, k), v) for k, v in dict(beta1=3 * w, beta2=3 * w * w, beta3=w ** 3).items()})
b = {k: v for k, v in cfg["tune"]["bounds"]["drsmc"].items() if not k.startswith("beta")}
stage = tune.law_stage(arm, cfg, "drsmc", settings, base, actuator=net, bounds=b, table="drsmc_law_only")
pathlib.Path(out).mkdir(parents=True, exist_ok=True)
r = tune.tune_stage(arm, cfg, "drsmc", stage, settings, "drsmc", base, actuator=net, actuator_id=nid,
                    checkpoint_dir=pathlib.Path(out), progress=False)
tuning_cli.write_result(out, "drsmc", "drsmc", "J_e", arm, cfg, settings, stage, r, {"actuator": "net"})
if mode == "w150":
    from drsmc_jax.gains import save_gains
    save_gains(pathlib.Path(out) / "start.json", ctrl, base, arm.joint_names)

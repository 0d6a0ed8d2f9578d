import pathlib
from train import reproduce
args = reproduce.parse(["--out", "/tmp/net/out", "--no-progress"])
cfg, arm, settings, sharding = reproduce.tuning_cli.setup(args)
print(reproduce.actuation_net(args, cfg, pathlib.Path("/tmp/net/out")))

"""The full design process of Sec. 3.1 for one controller (or all four):
ESO under J, then the law under J_e with that ESO, then a joint fine-tune of
ESO and law together under J_e (separation principle, then the complete
closed-loop response).

    python -m train.pipeline --controller drsmc [--config configs/paper.toml]
    python -m train.pipeline --controller all      # four controllers, same budget, then --compare
"""
from __future__ import annotations

from train import common


def build_parser(names=common.CONTROLLERS):
    """`names`: the --controller choices besides 'all' (main passes the live registry)."""
    p = common.tuning_parser(__doc__, tuple(names) + ("all",), prog="python -m train.pipeline")
    p.add_argument("--net", default=None, help="actuation network (.npz from train.train_actuator) in the loop "
                   "of the law stages and guards (Sec. 3.2); default: the ideal actuator")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import pathlib  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)

from drsmc_jax import controllers, tune  # noqa: E402
from train import simulate, tuning_cli  # noqa: E402
from train.common import fail  # noqa: E402


def run_one(args, cfg, arm, settings, sharding, controller: str, actuator=None, actuator_id: str = "",
            then: str | None = None, ahead: bool = True) -> dict:
    """tune.pipeline for one controller (`actuator` in the loop, default ideal); each stage's
    gains are written as it ends (<c>_eso.json, <c>_law.json, then <c>.json, the fine-tuned
    result). `then`: the controller tuned next, whose programs compile ahead meanwhile
    (`ahead=False`: nothing compiles ahead, tune.pipeline)."""
    print(f"=== {controller} ===")
    labels = {f"{controller}_eso": "J"}
    results = {}

    def write(tag, stage, st_settings, r):
        if r.stopped:
            results[tag] = tuning_cli.stopped_note(r, tune.checkpoint_path(args.out, tag))
        else:
            results[tag] = tuning_cli.write_result(args.out, tag, controller, labels.get(tag, "J_e"), arm, cfg,
                                                   st_settings, stage, r,
                                                   {"actuator": "ideal" if actuator is None else actuator.name,
                                                    "actuator_id": actuator_id})

    try:
        tune.pipeline(arm, cfg, controller, settings, sharding=sharding, actuator=actuator, actuator_id=actuator_id,
                      checkpoint_dir=pathlib.Path(args.out),
                      resume=args.resume, progress=not args.no_progress, on_stage=write, then=then,
                      ahead=ahead)
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    return results.get(controller) or list(results.values())[-1]


# With --controller all, the comparison's rollouts compile in threads while the controllers
# after the first tune (where tune.compiles_ahead(): not on the CPU). Cold, they took 80 s
# of a 191 s four-controller run on one H100 (2026-12-22).
COMPARE_AHEAD = True


def main(argv=None):
    args = build_parser(controllers.names()).parse_args(argv)
    cfg, arm, settings, sharding = tuning_cli.setup(args)
    names = controllers.names() if args.controller == "all" else (args.controller,)
    act, act_id = tuning_cli.load_actuator(args.net, arm) if args.net else (None, "")
    compare_on = ("square", "disturbance") if args.controller == "all" else ()
    programs, workers = {}, []
    with tune.shared_scorers():  # a controller's programs traced ahead serve its own pipeline
        results = {}
        for i, (n, nxt) in enumerate(zip(names, names[1:] + (None,))):
            results[n] = run_one(args, cfg, arm, settings, sharding, n, act, act_id, then=nxt)
            if i == 0 and compare_on and COMPARE_AHEAD and tune.compiles_ahead():
                ahead = simulate.compare_ahead(cfg, arm, compare_on)
                programs = {s: prog for s, (prog, _) in ahead.items()}
                workers = tune.compile_ahead([task for _, task in ahead.values()])
    for w in workers:
        w.join()
    for scen in compare_on:
        simulate.compare(cfg, arm, scen, out=args.out, gains_dir=args.out, config_file=args.config,
                         overrides=args.set, program=programs.get(scen))
    return results


if __name__ == "__main__":
    common.entry(main)

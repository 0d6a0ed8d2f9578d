"""Simulate one controller on one scenario; print per-joint metrics, save a plot.

    python -m train.simulate [--controller pid] [--gains FILE] [--scenario square]
    python -m train.simulate --gains runs/tune/drsmc.json   # the controller the file names
    python -m train.simulate --compare [--gains-dir DIR] [--scenario disturbance]

--compare runs every registered controller on the same scenario in one
batched rollout and prints a table like the paper's Table 1 (and Table 2 when
the scenario has a disturbance).

Every table is printed twice, in the paper's error convention first (e1 = the
law's own reference ~q_d - the measured angle, Eq. 15) and then raw (q_d - the
true angle); the JSON holds both, {"paper": ..., "raw": ..., "units": ...}.
"""
from __future__ import annotations

from train import common


def build_parser(names=common.CONTROLLERS):
    """`names`: the --controller choices (main passes the live registry)."""
    p = common.base_parser(__doc__, prog="python -m train.simulate")
    p.add_argument("--controller", default=None, choices=names,
                   help="controller to run (default: the one --gains names, else pid)")
    p.add_argument("--gains", default=None, help="gains JSON (default: the config's [gains.<controller>])")
    p.add_argument("--scenario", default="square", help="scenario name from the config (square, sine, disturbance)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    p.add_argument("--out", default="runs/simulate", help="folder for the plot and metrics JSON")
    p.add_argument("--compare", action="store_true", help="run all controllers side by side")
    p.add_argument("--gains-dir", default=None, help="with --compare: folder of <controller>.json gains files "
                   "(default: the config's gains)")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import pathlib  # noqa: E402
import time  # noqa: E402
from typing import Callable, NamedTuple  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from drsmc_jax import config as cfglib  # noqa: E402
from drsmc_jax import controllers, evaluate, io_util, metrics, objectives, plots  # noqa: E402
from drsmc_jax.gains import GainsError, file_controller, load_gains  # noqa: E402
from drsmc_jax.controllers.base import combine  # noqa: E402
from drsmc_jax.loop import make_rollout  # noqa: E402
from train.common import fail  # noqa: E402


def _member(trace, i):
    return jax.tree_util.tree_map(lambda x: x[i], trace)


def _display(m: dict) -> dict:
    return {k: np.asarray(evaluate.display_value(k, v)).tolist() for k, v in m.items()}


# inf in a metric means the joint never reached 90 % / never settled in the window
NEVER = {"inf": "never", "-inf": "never", "nan": "undefined"}


def _units(m: dict) -> dict:
    return {"units": {k: evaluate.UNITS[k] for k in m if k in evaluate.UNITS},
            "conventions": dict(evaluate.CONVENTION_TITLES)}


def _origin(path) -> str:
    """The gains' origin for titles and file names: 'default' (the config), or the file's
    folder and stem, since every tuning run writes <out>/<controller>.json."""
    if path is None:
        return "default"
    p = pathlib.Path(path).resolve()
    stem = p.stem if p.suffix == ".json" else p.name
    return _safe(f"{p.parent.name}-{stem}" if p.parent.name else stem)


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name) or "gains"


def _provenance(run: dict, arm, controller, gains) -> dict:
    """Who made this file from what: controller(s), scenario, joints, gains source, run settings
    (`run`: scenario, config_file, overrides, noise_seed)."""
    return {"controller": controller, "scenario": run["scenario"], "joint_names": list(arm.joint_names),
            "gains": gains, "config_file": run["config_file"] or "configs/default.toml",
            "overrides": list(run["overrides"]), "noise_seed": run["noise_seed"], "plant_backend": arm.backend,
            "dt_s": arm.dt,
            "package_version": drsmc_jax.__version__, "jax": jax.__version__,
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


def _plot_marks(cfg, scenario: str, arm) -> dict:
    """What the plots mark: torque limits, a step's 2 % band [deg], the disturbance onset [s]."""
    sc = cfglib.scenario_spec(cfg, scenario)
    band = None
    if sc.is_step:
        amp = np.broadcast_to(np.asarray(sc.amp_deg, float), (arm.nj,))
        band = metrics.SETTLING_BAND * np.abs(amp)
    onset = float(sc.dist_t1) if sc.has_disturbance else None
    return {"rated": np.asarray(arm.rated_torque), "band": band, "onset": onset}


class CompareProgram(NamedTuple):
    """The batched rollout of every registered controller on one scenario (compare_program)."""
    run: Callable      # jit(vmap(rollout)) over ((controller index, gains tuple), scenario)
    scenario: object
    horizon: int
    ctrls: tuple
    names: tuple


def compare_program(cfg, arm, scenario_name: str, seed: int = 0) -> CompareProgram:
    scenario, horizon = cfglib.scenario_from_config(cfg, scenario_name, arm, jax.random.PRNGKey(seed))
    sensor = cfglib.sensor_from_config(cfg)
    names = tuple(controllers.names())
    ctrls = tuple(controllers.make(n, arm) for n in names)
    run = make_rollout(arm, combine(ctrls), horizon, sensor=sensor,
                       record=("q", "dq", "q_ref", "q_meas", "q_law", "dq_law", "tau", "tau_cmd"))
    return CompareProgram(jax.jit(jax.vmap(run, in_axes=((0, None), None))), scenario, horizon, ctrls, names)


def _compare_scores(prog: CompareProgram, params, cfg, arm, scenario_name: str):
    """Run `prog` on `params` (one gains set per controller) and score both conventions:
    (traces by name, {convention: {name: metrics}}, wall seconds of the rollout)."""
    t0 = time.perf_counter()
    tr = jax.block_until_ready(prog.run((jax.numpy.arange(len(prog.ctrls)), tuple(params)), prog.scenario))
    wall = time.perf_counter() - t0
    sc_cfg = cfglib.scenario_spec(cfg, scenario_name)
    traces = {n: _member(tr, i) for i, n in enumerate(prog.names)}
    # the tuner's J_e weights (load_config checked their types); each table scores its own errors
    law_w, rated = objectives.law_weights(cfg["tune"]["law_weights"]), np.asarray(arm.rated_torque)
    per = {c: {n: evaluate.scenario_metrics(traces[n], sc_cfg, arm.dt, c, law_w, rated) for n in prog.names}
           for c in evaluate.CONVENTIONS}
    return traces, per, wall


def compare_ahead(cfg, arm, scenario_names, seed: int = 0) -> dict:
    """Build each scenario's CompareProgram and a task that compiles it, and the metrics'
    programs, by running it once on the config's gains (the shapes tuned gains have).
    {scenario: (program, task)}; pass the program to compare(program=) once the task ran."""
    out = {}
    for name in scenario_names:
        prog = compare_program(cfg, arm, name, seed)
        defaults = [cfglib.default_gains(cfg, c, arm.nj, arm) for c in prog.ctrls]
        out[name] = (prog, lambda prog=prog, d=defaults, name=name: _compare_scores(prog, d, cfg, arm, name))
    return out


def compare(cfg, arm, scenario_name: str, *, out, gains_dir=None, seed: int = 0, config_file=None,
            overrides=(), program: CompareProgram | None = None) -> dict:
    """Every registered controller on `scenario_name` in one batched rollout (gains from
    <gains_dir>/<controller>.json where present, else the config's); prints the tables,
    writes the plot and the metrics JSON to `out`. {convention: {controller: metrics}}.
    `program`: compare_program(cfg, arm, scenario_name, seed), built (and compiled) before."""
    run_info = {"scenario": scenario_name, "config_file": config_file, "overrides": overrides, "noise_seed": seed}
    ahead = program is not None
    prog = program if ahead else compare_program(cfg, arm, scenario_name, seed)
    names, horizon = prog.names, prog.horizon
    params, sources = [], {}
    if gains_dir and not pathlib.Path(gains_dir).is_dir():
        raise FileNotFoundError(f"--gains-dir: no such folder '{gains_dir}'")
    for c in prog.ctrls:
        f = pathlib.Path(gains_dir) / f"{c.name}.json" if gains_dir else None
        found = f is not None and f.is_file()
        if f is not None and not found:
            print(f"{c.name}: no {f}, using the config's default gains")
        params.append(load_gains(f, c, arm) if found else cfglib.default_gains(cfg, c, arm.nj, arm))
        sources[c.name] = str(f) if found else f"config [gains.{c.name}]"
    traces, per, wall = _compare_scores(prog, params, cfg, arm, scenario_name)
    print(f"compare on '{scenario_name}' ({horizon} steps, {len(names)} controllers in one batched rollout, "
          f"{wall:.1f}s{' (compiled ahead)' if ahead else ' incl. compile'}; means over {arm.nj} joints)")
    print("\n\n".join(evaluate.format_compare_table(per[c], c) for c in evaluate.CONVENTIONS))
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    origin = "default" if not gains_dir else _safe(pathlib.Path(gains_dir).resolve().name + "-dir")
    png = out / f"compare_{scenario_name}_{origin}.png"
    src = "config defaults" if not gains_dir else f"gains from {gains_dir} ({', '.join(sources.values())})"
    plots.plot_compare(png, traces, arm.dt, arm.joint_names,
                          f"comparison / scenario '{scenario_name}' / {src}",
                          **_plot_marks(cfg, scenario_name, arm))
    js = out / f"compare_{scenario_name}_{origin}.json"
    io_util.write_json_atomic(js, {c: {n: _display(m) for n, m in per[c].items()} for c in evaluate.CONVENTIONS}
                              | _units(per["paper"][names[0]])
                              | {"provenance": _provenance(run_info, arm, list(names), sources)},
                              reasons=NEVER, indent=1)
    print(f"wrote {png} and {js}")
    return per


def controller_for(asked, gains, names) -> str:
    """--controller, else the controller the --gains file names, else pid. A file naming
    another controller than the one asked is load_gains' error to report."""
    if asked is not None:
        return asked
    named = file_controller(gains) if gains else None
    return named if named in names else "pid"


def main(argv=None) -> dict:
    args = build_parser(controllers.names()).parse_args(argv)
    try:
        cfg = cfglib.load_config(args.config, args.set)
        arm = cfglib.arm_from_config(cfg)
        scenario, horizon = cfglib.scenario_from_config(cfg, args.scenario, arm, jax.random.PRNGKey(args.seed))
        sensor = cfglib.sensor_from_config(cfg)
        if args.compare:
            return compare(cfg, arm, args.scenario, out=args.out, gains_dir=args.gains_dir, seed=args.seed,
                           config_file=args.config, overrides=args.set)
        args.controller = controller_for(args.controller, args.gains, controllers.names())
        ctrl = controllers.make(args.controller, arm)
        params = load_gains(args.gains, ctrl, arm) if args.gains else cfglib.default_gains(cfg, ctrl, arm.nj, arm)
    except (cfglib.ConfigError, GainsError, FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    run = jax.jit(make_rollout(arm, ctrl, horizon, sensor=sensor))
    t0 = time.perf_counter()
    trace = jax.block_until_ready(run(params, scenario))
    wall = time.perf_counter() - t0
    m = evaluate.both_conventions(trace, cfglib.scenario_spec(cfg, args.scenario), arm.dt,
                                  objectives.law_weights(cfg["tune"]["law_weights"]), np.asarray(arm.rated_torque))
    print(f"{args.controller} on '{args.scenario}' ({horizon} steps, {wall:.1f}s incl. compile)"
          f"{'  DIVERGED' if m['raw']['diverged'] else ''}")
    print("\n\n".join(evaluate.format_joint_table(m[c], arm.joint_names, c) for c in evaluate.CONVENTIONS))
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    origin = _origin(args.gains)
    png = out / f"{args.controller}_{args.scenario}_{origin}.png"
    gains_src = str(args.gains) if args.gains else f"config [gains.{args.controller}]"
    src = f"gains {args.gains}" if args.gains else f"config defaults [gains.{args.controller}]"
    plots.plot_trace(png, trace, arm.dt, arm.joint_names,
                        f"{args.controller.upper()} / scenario '{args.scenario}' / {src}",
                        name=args.controller, **_plot_marks(cfg, args.scenario, arm))
    js = out / f"{args.controller}_{args.scenario}_{origin}.json"
    io_util.write_json_atomic(js, {c: _display(m[c]) for c in evaluate.CONVENTIONS} | _units(m["paper"])
                              | {"provenance": _provenance({"scenario": args.scenario, "config_file": args.config, "overrides": args.set,
                                                           "noise_seed": args.seed}, arm, args.controller, gains_src)},
                              reasons=NEVER, indent=1)
    print(f"wrote {png} and {js}")
    return m


if __name__ == "__main__":
    common.entry(main)

"""Redo the paper's Section 4 on the simulated arm and its hardware twin.

    python -m train.reproduce                       # small budget (CPU), runs/reproduce
    python -m train.reproduce --paper               # the paper's budget (configs/paper.toml; a GPU)
    python -m train.reproduce --resume              # continue an interrupted run (checkpoints kept)
    python -m train.report runs/reproduce           # rewrite report.md from metrics.json

Steps, all from one config and the seeds given:
0. the actuation network (data from the twin's drives, Fig. 3), unless --skip-actuator;
1. tune PID, LADRC, SMC and DRSMC with the same pipeline and budget (ESO under J,
   law under J_e, joint fine-tune), once per tuning seed (--seeds): with the ideal
   actuator for the simulation rows, and again with the network in the loop for the
   hardware-twin rows (Sec. 3.2: the paper tunes its robot's gains through the network);
2. Table 1 (square wave, Figs. 6-7 / 10-11) and Table 2 (Eq. 29 disturbance,
   Figs. 8 / 12-13), in simulation and on the hardware twin, and Table 2 again
   with reference feed-forward (scenario disturbance_ff, nominal case);
3. DRSMC under disturbance frequencies 0, 0.5, 1 and 4 Hz (Fig. 14);
4. robustness: both tables over the tuning seeds, sensor-noise seeds and
   perturbed plants (link mass x0.9/1/1.1, friction x0.7/1/1.3);
5. the transfer experiment (Fig. 4);
then writes gains/, metrics.json, metrics.csv, robust_cases.csv, *.png and report.md
(with <out>/notes.md, if present, under "Notes on unsupported claims").

Every error metric is kept in two conventions (drsmc_jax.evaluate): "paper", the
paper's e1 = law's reference ~q_d - measured angle (Eq. 15), and "raw", q_d - true q.
metrics.json keys each measured block by convention first, then as before:
  table1 / table2 / table2_ff: [conv][sim|twin|sim_per_joint|twin_per_joint][ctrl][metric]
  fig14: [conv][sim|twin][freq][metric];  robust / tuning_seeds: [conv][scenario][sim|twin]...
"""
from __future__ import annotations

from train import common

NAMES = ("pid", "ladrc", "smc", "drsmc")


def build_parser():
    p = common.tuning_parser(__doc__, NAMES, prog="python -m train.reproduce")
    p.set_defaults(out="runs/reproduce")
    p.add_argument("--paper", action="store_true", help="the paper's budget (configs/paper.toml) unless --config")
    p.add_argument("--seeds", default="0,1", help="tuning seeds (comma list); tables use the first, spreads all")
    p.add_argument("--noise-seeds", type=int, default=3, help="sensor-noise seeds per robustness case")
    p.add_argument("--mass-scales", default="0.9,1.0,1.1",
                   help="link mass scales of the perturbed plants (comma list)")
    p.add_argument("--friction-scales", default="0.7,1.0,1.3",
                   help="friction scales of the perturbed plants (comma list)")
    p.add_argument("--skip-tune", action="store_true", help="use the gains already under <out>/tune")
    p.add_argument("--skip-actuator", action="store_true", help="skip Fig. 3/4 (actuation network, transfer)")
    p.add_argument("--actuator-runs", type=int, default=common.EXCITE_RUNS,
                   help=f"twin logs for the network (x {common.EXCITE_RUN_S:g} s)")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import concurrent.futures  # noqa: E402
import contextlib  # noqa: E402
import copy  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from typing import NamedTuple  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from drsmc_jax import config as cfglib  # noqa: E402
from drsmc_jax import actuator_data, excitation, io_util, plots  # noqa: E402
from drsmc_jax import controllers, evaluate, metrics, robust, tune  # noqa: E402
from drsmc_jax.controllers.base import combine  # noqa: E402
from drsmc_jax.gains import load_gains  # noqa: E402
from drsmc_jax.loop import stack_scenarios  # noqa: E402
from drsmc_jax.tune import merge as seed_merge  # noqa: E402
from drsmc_jax.twin import twin_actuator, twin_arm  # noqa: E402
from train import pipeline, report, train_actuator, transfer, tuning_cli  # noqa: E402
from train.common import fail  # noqa: E402

PAPER_CONFIG = cfglib.CONFIG_DIR / "paper.toml"
FIG14_FREQS = (0.0, 0.5, 1.0, 4.0)
METRICS = {"square": ("rise_time", "settling_time", "overshoot", "ess", "iae", "chattering"),
           "disturbance": ("M_p", "M_pp", "M_a", "iae", "chattering")}
FF_SCENARIO = "disturbance_ff"  # Table 2 with reference feed-forward
CONVENTIONS = evaluate.CONVENTIONS


def parse(argv):
    args = build_parser().parse_args(argv)
    if args.paper and args.config is None:
        args.config = str(PAPER_CONFIG)
    try:
        args.seed_list = [int(s) for s in args.seeds.split(",")]
        args.mass_list = [float(s) for s in args.mass_scales.split(",")]
        args.fric_list = [float(s) for s in args.friction_scales.split(",")]
    except ValueError as exc:
        fail(f"--seeds/--mass-scales/--friction-scales must be comma lists of numbers: {exc}")
    if args.noise_seeds < 1 or not args.seed_list:
        fail("need at least one tuning seed and --noise-seeds >= 1")
    return args


# ----------------------------------------------------------------------------- tuning
def gain_files(folder: pathlib.Path) -> dict:
    """The four controllers' gains files in one tuning seed's folder."""
    return {n: folder / f"{n}.json" for n in NAMES}


def to_tune(args, folder: pathlib.Path, names=NAMES) -> list:
    """Of `names`, the controllers one seed's folder has still to tune: a resumed run keeps
    those whose final gains exist."""
    paths = gain_files(folder)
    return [n for n in names if not (args.resume and paths[n].is_file())]


def left_to_tune(args, folder: pathlib.Path) -> bool:
    """Whether any tuning seed's pipelines under `folder` will tune."""
    return not args.skip_tune and any(to_tune(args, folder / f"seed{s}") for s in args.seed_list)


def tune_seed(args, cfg, arm, sharding, seed: int, out: pathlib.Path, actuator=None, actuator_id: str = "",
              ahead: bool = True) -> dict:
    """The four pipelines for one tuning seed (`actuator` in the loop, default ideal); a
    controller whose final gains exist is kept when resuming, an interrupted stage
    continues from its checkpoint. `ahead=False`: no program compiles ahead (a seed tuned
    beside the first, whose pipelines compile the same programs)."""
    cfg_s = copy.deepcopy(cfg)
    cfg_s["tune"]["seed"] = seed
    settings = tune.settings_from_config(cfg_s)
    a = copy.copy(args)
    a.out = str(out)
    paths = gain_files(out)
    todo = to_tune(args, out)
    for name, nxt in zip(todo, todo[1:] + [None]):  # the next one's programs compile meanwhile
        r = pipeline.run_one(a, cfg_s, arm, settings, sharding, name, actuator, actuator_id,
                             then=nxt if ahead else None, ahead=ahead)
        if r.get("stopped"):
            fail(f"tuning {name} (seed {seed}) stopped early; rerun with --resume")
    return paths


# Seed batching (drsmc_jax/tune/merge.py): the tuning seeds' pipelines run in threads at once and
# their searches share the kernel's launches, twice the rollouts a launch. "auto": where the
# pipelines compile ahead (tune.compiles_ahead(): a GPU, where a launch of 1600 rollouts is bound
# by latency); on the CPU a launch costs by its rollouts, so the seeds run one after the other.
MERGE_SEEDS = "auto"


def merges_seeds(args) -> bool:
    on = tune.compiles_ahead() if MERGE_SEEDS == "auto" else bool(MERGE_SEEDS)
    return on and len(args.seed_list) > 1 and not args.skip_tune


class _Labelled:
    """sys.stdout while seeds tune in threads (or Fig. 4 runs beside the experiments): each
    labelled thread's lines start with its label."""

    def __init__(self, stream):
        self.stream, self.labels, self.partial = stream, {}, {}
        self._lock = threading.Lock()

    def write(self, text):
        me = threading.get_ident()
        label = self.labels.get(me)
        if label is None:
            return self.stream.write(text)
        with self._lock:
            *lines, rest = (self.partial.pop(me, "") + text).split("\n")
            for ln in lines:
                self.stream.write(f"[{label}] {ln}\n")
            if rest:
                self.partial[me] = rest
        return len(text)

    def flush(self):
        self.stream.flush()

    def __getattr__(self, name):
        return getattr(self.stream, name)

    @contextlib.contextmanager
    def label(self, label: str):
        """The calling thread's lines carry `label` inside this block."""
        self.labels[threading.get_ident()] = label
        try:
            yield
        finally:
            self.labels.pop(threading.get_ident(), None)


@contextlib.contextmanager
def _labelled_stdout():
    """sys.stdout as a _Labelled stream inside the block (threads that set a label get it on
    each line); put back on leaving, also on an error."""
    out = sys.stdout if isinstance(sys.stdout, _Labelled) else _Labelled(sys.stdout)
    saved, sys.stdout = sys.stdout, out
    try:
        yield out
    finally:
        sys.stdout = saved


def tune_seeds(args, cfg, arm, sharding, folder: pathlib.Path, actuator=None, actuator_id: str = "") -> dict:
    """{seed: tune_seed's paths} for every tuning seed: in threads whose searches share launches
    where merges_seeds(args) (the caller holds tune.merging), else one after the other."""
    if not merges_seeds(args):
        return {s: tune_seed(args, cfg, arm, sharding, s, folder / f"seed{s}", actuator, actuator_id)
                for s in args.seed_list}

    def one(out, s):
        # the seeds share their programs: the first seed's pipelines compile them ahead
        with out.label(f"seed {s}"):
            return tune_seed(args, cfg, arm, sharding, s, folder / f"seed{s}", actuator, actuator_id,
                             ahead=s == args.seed_list[0])

    n0 = seed_merge.totals()
    with _labelled_stdout() as out, \
            concurrent.futures.ThreadPoolExecutor(max_workers=len(args.seed_list)) as pool:
        futures = {s: pool.submit(one, out, s) for s in args.seed_list}
        paths = {s: f.result() for s, f in futures.items()}  # a seed's failure is raised here
    n = {k: v - n0[k] for k, v in seed_merge.totals().items()}
    print(f"seed batching: seeds {args.seed_list} tuned in threads; {n['shared']} of {n['launches']} kernel "
          f"launches carried more than one call ({n['calls']} calls)")
    return paths


def first_ahead(args, cfg, arm, sharding, actuator, folder: pathlib.Path, names=None) -> list:
    """Threads that compile a variant's first programs (the law stage with `actuator`, its
    guard and named checks, for the first seed, of NAMES[0] or of each of `names`; its
    pipelines' results go to `folder`/seed<s>) while something else runs, as each pipeline
    compiles the next controller's: the ideal variant's while the twin's log and network are
    made, the network's while the ideal tunes run. The first stage of each compiled them on the
    way (one H100: the network's first law stage took 82 s against 45 s for the next seed's, the
    ideal one 23 s against 7). None for a pipeline already done (a resumed run) or where nothing
    is tuned."""
    from drsmc_jax.tune import api
    s0 = args.seed_list[0]
    if args.skip_tune or not api.PRECOMPILE:
        return []
    todo = to_tune(args, folder / f"seed{s0}", names or NAMES[:1])
    cfg_s = copy.deepcopy(cfg)
    cfg_s["tune"]["seed"] = s0
    settings = tune.settings_from_config(cfg_s)
    tasks = []
    for n in todo:
        base = cfglib.default_gains(cfg_s, controllers.make(n, arm), arm.nj, arm)
        tasks += api.ahead_tasks(arm, cfg_s, n, settings, base, sharding=sharding, actuator=actuator)
    return api.compile_ahead(tasks)


# Where pipelines compile ahead (a GPU) the twin's log and the network are made in a thread beside
# the ideal tunes, which do not need them: on one H100 they took the first 47 s of a cold run
# before any tune began (2026-12-22). On the CPU they go first, the cores being the tunes'.
NET_BESIDE = True

# The network variant's first programs compile ahead for every controller, not only the first,
# while the ideal tunes run: its kernels take Triton 50-120 s each on the GPU host (2026-12-22),
# longer than the pipeline before each, which then waited for them (`pipeline(then=)`).
NETWORK_AHEAD_ALL = True


def load_all(arm, paths: dict) -> dict:
    return {n: load_gains(p, controllers.make(n, arm), arm) for n, p in paths.items()}


# ------------------------------------------------------------------------- evaluation
class Evaluator:
    """All four laws in one compiled rollout per (horizon, actuator): every case of an
    experiment (controllers x seeds x plants x scenarios) is one vmapped batch."""

    def __init__(self, arm, cfg):
        self.arm, self.cfg = arm, cfg
        self.ctrls = tuple(controllers.make(n, arm) for n in NAMES)
        self.sensor = cfglib.sensor_from_config(cfg)
        self.actuators = {"sim": None, "twin": twin_actuator(arm)}
        self._fns = {}
        self._lock = threading.Lock()  # experiments() runs its batches in threads

    def _fn(self, horizon, where):
        key = (horizon, where)
        with self._lock:
            if key not in self._fns:
                run = robust.make_plant_rollout(self.arm, combine(self.ctrls), horizon, sensor=self.sensor,
                                                actuator=self.actuators[where],
                                                record=("q", "q_ref", "q_meas", "q_law", "tau"))
                self._fns[key] = jax.jit(jax.vmap(run))
            return self._fns[key]

    def run(self, where, scenario_name, cases, gains_by_seed, plants):
        """cases: list of dicts with ctrl, tseed, plant (index into `plants`), noise, and
        optionally dist_freq and scenario (another scenario of the same horizon than
        `scenario_name`). Returns (traces batched over cases, metrics per case: {convention:
        {metric: display value}})."""
        arm, cfg = self.arm, self.cfg
        scs, sc_cfgs, horizons = [], [], set()
        q0 = cfglib.q0_from_config(cfg, arm)
        for c in cases:
            s = cfglib.scenario_spec(cfg, c.get("scenario", scenario_name))
            if "dist_freq" in c:
                s = fig14_spec(s, c["dist_freq"])
            if c.get("no_dist"):  # Fig. 14's baseline: the same case without the disturbance
                s = s.replace(dist_tq_frac=0.0, dist_const=0.0)
            scs.append(s.build(arm, q0, jax.random.PRNGKey(c["noise"])))
            sc_cfgs.append(s)
            horizons.add(s.horizon(arm.dt))
        if len(horizons) != 1:
            raise ValueError(f"one batch needs one horizon; these cases have {sorted(horizons)} steps")
        T = horizons.pop()
        idx = jnp.asarray([NAMES.index(c["ctrl"]) for c in cases])
        params = tuple(stack_scenarios([gains_by_seed[c["tseed"]][n] for c in cases]) for n in NAMES)  # a pytree stack
        pl = jax.tree_util.tree_map(lambda x: jnp.asarray(x[np.asarray([c["plant"] for c in cases])]), plants)
        tr = jax.block_until_ready(self._fn(T, where)((idx, params), stack_scenarios(scs), pl))
        # metrics batched over the cases that share a scenario config (one eager pass per group)
        groups = {}
        for i, s in enumerate(sc_cfgs):
            groups.setdefault(s, []).append(i)
        per = [None] * len(cases)
        for ids in groups.values():
            sub = jax.tree_util.tree_map(lambda x: x[np.asarray(ids)], tr)
            both = evaluate.both_conventions(sub, sc_cfgs[ids[0]], arm.dt)
            for j, i in enumerate(ids):
                per[i] = {c: {k: np.asarray(evaluate.display_value(k, v[j])) for k, v in m.items()}
                          for c, m in both.items()}
        return tr, per


def mean_metrics(m: dict, keys) -> dict:
    out = {k: float(np.mean(m[k])) for k in keys if k in m}
    out["diverged"] = bool(np.any(m["diverged"]))
    return out


def spread(values) -> dict:
    """Statistics over the finite values; `nonfinite` counts the rest (e.g. a joint that
    never settles has no settling time)."""
    v = np.asarray(values, float)
    f = v[np.isfinite(v)]
    st = ({"mean": float(np.mean(f)), "std": float(np.std(f)), "min": float(np.min(f)), "max": float(np.max(f))}
          if f.size else dict.fromkeys(("mean", "std", "min", "max"), float("nan")))
    return st | {"n": int(v.size), "nonfinite": int(v.size - f.size)}


def best_share(rows, keys, names) -> dict:
    """Per metric: the share of cases (grouped by everything but the controller) in
    which each controller has the smallest value."""
    groups = {}
    for r in rows:
        groups.setdefault(r["group"], {})[r["ctrl"]] = r["metrics"]
    out = {}
    for k in keys:
        wins = dict.fromkeys(names, 0)
        n = 0
        for g in groups.values():
            if set(names) <= set(g):
                vals = np.asarray([g[c].get(k, np.nan) for c in names], float)
                if not np.any(np.isnan(vals)) and np.isfinite(np.min(vals)):  # inf (never settled) loses
                    wins[names[int(np.argmin(vals))]] += 1
                    n += 1
        out[k] = {c: (wins[c] / n if n else float("nan")) for c in names}
    return out




def fig14_spec(spec, dist_freq: float):
    """Fig. 14's case of a scenario: the disturbance at `dist_freq`, and metric windows of
    one reference period whatever the disturbance's."""
    return spec.replace(dist_freq=dist_freq, metric_cycle_s=1.0 / float(np.max(spec.freq)))


def fig14_block(cases, tr, per, conv: str, dt: float, t1: float, cycle_s: float) -> dict:
    """Fig. 14 per disturbance frequency: the error (M_p, M_p-p, M_a, max over the last
    second) and the part of it the disturbance adds, e(with) - e(without) under the same
    sensor noise, on the same windows. Without the disturbance the law still tracks the
    sine with some error; at low frequencies that floor is larger than what the disturbance
    adds, so the total alone cannot show how the error depends on the frequency."""
    f14 = [i for i, c in enumerate(cases) if c.get("fig14")]
    base = next(i for i in f14 if cases[i].get("no_dist"))
    last_n = int(round(1.0 / dt))  # the last second
    err = {i: np.rad2deg(np.asarray(evaluate.error_signals(member(tr, i), conv)[0])) for i in f14}
    none = metrics.disturbance_metrics(err[base], dt, t1, cycle_s)  # its scenario has no Table 2 metrics
    out = {}
    for i in f14:
        if i == base:
            continue
        m, added = per[i][conv], err[i] - err[base]
        am = metrics.disturbance_metrics(added, dt, t1, cycle_s)
        out[str(cases[i]["dist_freq"])] = {
            "M_p": float(np.mean(m["M_p"])), "M_pp": float(np.mean(m["M_pp"])), "M_a": float(np.mean(m["M_a"])),
            "max_err_last_1s": float(np.max(np.abs(err[i][-last_n:]))),
            "max_err_last_1s_per_joint": np.max(np.abs(err[i][-last_n:]), axis=0).tolist(),
            "M_a_added": float(np.mean(am["M_a"])), "M_pp_added": float(np.mean(am["M_pp"])),
            "max_added_last_1s": float(np.max(np.abs(added[-last_n:]))),
            "M_a_no_dist": float(np.mean(none["M_a"])),
            "max_err_no_dist_last_1s": float(np.max(np.abs(err[base][-last_n:]))),
            "diverged": bool(m["diverged"])}
    return out


def member(tr, i):
    return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), tr)


def _horizon(cfg, name, arm) -> int:
    return cfglib.scenario_spec(cfg, name).horizon(arm.dt)


class _Job(NamedTuple):
    """One scenario in one place (sim or twin) of the experiments: its cases, its Table 2
    feed-forward cases (`ff`, in the same batch when `merge`), and the batches it runs."""
    scen: str
    table: str
    where: str
    nom_pl: int      # the nominal plant's index in `plants`
    cases: list
    ff: list
    merge: bool
    batches: list    # [(scenario name, cases)], one program each
    plants: object


def _experiment_jobs(args, cfg, arm):
    """(jobs, plant labels, the nominal plant's index, has_ff) of every experiment batch."""
    base = robust.plant_params(arm)
    # the nominal plant is always in the grid: the tables use it
    masses = sorted(set(args.mass_list) | {1.0})
    frictions = sorted(set(args.fric_list) | {1.0})
    plant_labels, grid = robust.grid(base, masses, frictions)
    nominal = plant_labels.index({"mass_scale": 1.0, "friction_scale": 1.0})
    twin_pl = robust.stack([robust.plant_params(twin_arm(arm))])
    s0 = args.seed_list[0]
    has_ff = FF_SCENARIO in cfg["scenario"]
    jobs = []
    for scen, table in (("square", "table1"), ("disturbance", "table2")):
        for where, plants in (("sim", grid), ("twin", twin_pl)):
            nom_pl = nominal if where == "sim" else 0
            cases = []
            for ts in args.seed_list:
                for pi in (range(len(plant_labels)) if where == "sim" else [0]):
                    for ns in range(args.noise_seeds):
                        for n in NAMES:
                            cases.append(dict(ctrl=n, tseed=ts, plant=pi, noise=ns))
            ff = []
            if scen == "disturbance":  # Fig. 14: DRSMC (first tuning seed) at each disturbance frequency
                for f in FIG14_FREQS:
                    cases.append(dict(ctrl="drsmc", tseed=s0, plant=nom_pl, noise=0, dist_freq=f, fig14=True))
                cases.append(dict(ctrl="drsmc", tseed=s0, plant=nom_pl, noise=0, dist_freq=0.0, fig14=True,
                                  no_dist=True))
                if has_ff:  # Table 2 with reference feed-forward: the nominal case of every law
                    ff = [dict(ctrl=n, tseed=s0, plant=nom_pl, noise=0, scenario=FF_SCENARIO, ff=True) for n in NAMES]
            # the feed-forward cases ride in the same batch (one compile) when the horizons match
            merge = bool(ff) and _horizon(cfg, FF_SCENARIO, arm) == _horizon(cfg, scen, arm)
            jobs.append(_Job(scen, table, where, nom_pl, cases, ff, merge,
                             [(scen, cases + (ff if merge else []))] + ([(FF_SCENARIO, ff)] if ff and not merge
                                                                        else []),
                             plants))
    return jobs, plant_labels, nominal, has_ff


# Where pipelines compile ahead (a GPU), the experiments' batches run once on the default gains in
# threads while the network's tunes run (warm_experiments), so their compiles are done when the
# tuned gains arrive; on the GPU host the experiments were compile-bound (165 s, 2026-12-22). Not
# where nothing is left to tune: in a resumed call on one H200 (2026-12-25) the warm-up held the
# experiments back 29 s, then they ran their 16 s again.
EXPERIMENTS_AHEAD = True


def warm_experiments(args, cfg, arm, ev: "Evaluator", gains: dict) -> threading.Thread:
    """A thread that runs every experiment batch once on `gains` (as experiments() takes them),
    so `ev` has their programs compiled; best effort: a failure is left to experiments()."""
    jobs = _experiment_jobs(args, cfg, arm)[0]

    def run():
        try:
            with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, sum(len(j.batches) for j in jobs))) as pool:
                for f in [pool.submit(ev.run, j.where, name, cs, gains[j.where], j.plants)
                          for j in jobs for name, cs in j.batches]:
                    f.result()
        except Exception:  # noqa: BLE001 - experiments() runs them again and reports
            pass

    t = threading.Thread(target=run, daemon=True, name="experiments-ahead")
    t.start()
    return t


def experiments(args, cfg, arm, gains: dict, out: pathlib.Path, ev: "Evaluator | None" = None) -> dict:
    """gains: {"sim": {seed: {controller: params}}, "twin": {...}} (the gains each place runs).
    `ev`: an Evaluator whose programs may be compiled already (warm_experiments)."""
    ev = Evaluator(arm, cfg) if ev is None else ev
    jobs, plant_labels, nominal, has_ff = _experiment_jobs(args, cfg, arm)
    s0 = args.seed_list[0]
    blocks = ("table1", "table2") + (("table2_ff",) if has_ff else ()) + ("fig14", "tuning_seeds", "robust")
    # every measured block is keyed by error convention first (see the module docstring)
    res = {"conventions": dict(evaluate.CONVENTION_TITLES)} | {b: {c: {} for c in CONVENTIONS} for b in blocks}
    robust_rows = []
    tag = {"square": {"sim": "fig6_7", "twin": "fig10_11"}, "disturbance": {"sim": "fig8", "twin": "fig12_13"}}
    # Every batch runs in a thread of its own: each is one program (a horizon and a place), and
    # their XLA compiles, most of their time, overlap (they release the GIL); the same numbers.
    t0 = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, sum(len(j.batches) for j in jobs))) as pool:
        runs = [[pool.submit(ev.run, j.where, name, cs, gains[j.where], j.plants) for name, cs in j.batches]
                for j in jobs]
        for (scen, table, where, nom_pl, cases, ff, merge, _, plants), futs in zip(jobs, runs):
            keys = METRICS[scen]
            t1 = float(cfglib.scenario_spec(cfg, scen).dist_t1)
            tr, per = futs[0].result()
            if merge:
                tr_ff, ff_idx = tr, list(range(len(cases), len(cases) + len(ff)))
                per_ff, per = per[len(cases):], per[:len(cases)]
            elif ff:
                tr_ff, per_ff = futs[1].result()
                ff_idx = list(range(len(ff)))
            print(f"{scen}/{where}: {len(cases) + len(ff)} rollouts, ready {time.perf_counter() - t0:.1f}s after "
                  "the experiments began (batches compile and run in parallel)", flush=True)
            main = {c["ctrl"]: i for i, c in enumerate(cases)
                    if not c.get("fig14") and c["tseed"] == s0 and c["plant"] == nom_pl and c["noise"] == 0}
            for conv in CONVENTIONS:
                res[table][conv][where] = {n: mean_metrics(per[i][conv], keys) for n, i in main.items()}
                res[table][conv][where + "_per_joint"] = {n: {k: np.asarray(per[i][conv][k]).tolist() for k in keys}
                                                          for n, i in main.items()}
                if ff:
                    res["table2_ff"][conv][where] = {c["ctrl"]: mean_metrics(m[conv], keys) for c, m in zip(ff, per_ff)}
                    res["table2_ff"][conv][where + "_per_joint"] = {
                        c["ctrl"]: {k: np.asarray(m[conv][k]).tolist() for k in keys} for c, m in zip(ff, per_ff)}
            traces = {n.upper(): member(tr, i) for n, i in main.items()}
            png = out / f"{tag[scen][where]}_{scen}_{where}.png"
            title = f"{scen} / {'simulation' if where == 'sim' else 'hardware twin'}"
            if scen == "square":
                plots.plot_compare(png, traces, arm.dt, arm.joint_names, title)
            else:
                plots.plot_compare(out / f"{tag[scen][where]}_{scen}_{where}_angles.png", traces, arm.dt,
                                      arm.joint_names, title)
                plots.plot_errors(png, traces, arm.dt, arm.joint_names, title + ": joint errors (paper convention)", t1)
                if ff:
                    plots.plot_errors(out / f"{tag[scen][where]}_{FF_SCENARIO}_{where}.png",
                                {c["ctrl"].upper(): member(tr_ff, i) for c, i in zip(ff, ff_idx)}, arm.dt,
                                arm.joint_names, title + " with reference feed-forward: joint errors "
                                "(paper convention)", t1)
            # spreads: over tuning seeds (nominal plant, all noise seeds) and over everything
            rows = {conv: [] for conv in CONVENTIONS}
            for i, c in enumerate(cases):
                if c.get("fig14"):
                    continue
                pl = plant_labels[c["plant"]] if where == "sim" else {"mass_scale": "twin", "friction_scale": "twin"}
                for conv in CONVENTIONS:
                    m = mean_metrics(per[i][conv], keys)
                    rows[conv].append({"group": (c["tseed"], c["plant"], c["noise"]), "ctrl": c["ctrl"], "metrics": m})
                    robust_rows.append({"scenario": scen, "where": where, "convention": conv,
                                        "tuning_seed": c["tseed"], **pl, "noise_seed": c["noise"],
                                        "controller": c["ctrl"], **m})
            for conv, rw in rows.items():
                res["robust"][conv].setdefault(scen, {})[where] = {
                    "spread": {n: {k: spread([r["metrics"][k] for r in rw if r["ctrl"] == n]) for k in keys}
                               for n in NAMES},
                    "best_share": best_share(rw, keys, NAMES),
                    "diverged": {n: int(sum(r["metrics"]["diverged"] for r in rw if r["ctrl"] == n)) for n in NAMES},
                    "cases_per_controller": len(rw) // len(NAMES)}
                seed_rows = [r for r in rw if r["group"][1] == nom_pl]
                res["tuning_seeds"][conv].setdefault(scen, {})[where] = {
                    n: {k: spread([r["metrics"][k] for r in seed_rows if r["ctrl"] == n]) for k in keys} for n in NAMES}
            if scen == "disturbance":
                cycle = fig14_spec(cfglib.scenario_spec(cfg, scen), 0.0).metric_cycle()
                for conv in CONVENTIONS:
                    res["fig14"][conv][where] = fig14_block(cases, tr, per, conv, arm.dt, t1, cycle)
                f14 = [(i, c) for i, c in enumerate(cases) if c.get("fig14")]
                f14_traces = {"no disturbance": member(tr, next(i for i, c in f14 if c.get("no_dist")))}  # drawn first
                for i, c in f14:
                    if not c.get("no_dist"):
                        f14_traces[f"d{len(f14_traces)}: {c['dist_freq']:g} Hz"] = member(tr, i)
                plots.plot_errors(out / f"fig14_dist_freqs_{where}.png", f14_traces, arm.dt, arm.joint_names,
                            f"DRSMC under disturbance frequencies ({where}): joint errors (paper convention)", t1)
    res["plants"] = plant_labels
    res["_robust_rows"] = robust_rows
    return res


# ------------------------------------------------------------------------- actuation
def actuation_net(args, cfg, out: pathlib.Path) -> pathlib.Path:
    """Fig. 3: logs from the twin's drives, then the actuation network trained on them."""
    d = out / "actuator"
    log_path = d / "twin_log.npz"
    net = d / "net.npz"
    if args.resume and net.is_file():
        return net  # only training reads the log, so a resumed run needs none (a copy may leave it out)
    if not (args.resume and log_path.is_file()):
        t0 = time.perf_counter()
        log, q, div = excitation.collect(cfg, args.actuator_runs, common.EXCITE_RUN_S, common.EXCITE_SEED)
        actuator_data.save_log(log_path, log, q=q)
        print(f"collected {args.actuator_runs} runs x {common.EXCITE_RUN_S:g} s in {time.perf_counter() - t0:.1f}s "
              f"({int(div.sum())} runs diverged); wrote {log_path}", flush=True)
    train_actuator.fit(actuator_data.read_log(log_path), str(log_path), net,
                       plot=out / "fig3_actuation_network.png", progress=False)
    return net


def actuation(args, cfg, arm, settings, sharding, out: pathlib.Path, net: pathlib.Path, tuned: dict) -> dict:
    """The network's validation error and Fig. 4's transfer experiment. `tuned`: DRSMC's
    gains of the first tuning seed, {"ideal"|"mlp": params}; the pipelines above tuned them
    with each actuator, so the transfer runs them rather than tuning its own."""
    with np.load(net, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    rows = transfer.run(cfg, arm, settings, sharding, "drsmc", net, out / "transfer", resume=args.resume,
                        progress=not args.no_progress, plot=out / "fig4_transfer.png", tuned=tuned)
    val = meta.get("val", {})
    return {"network_val": {k: float(np.mean(v)) for k, v in val.items()}, "transfer": rows}


# Where pipelines compile ahead (a GPU), Fig. 4's transfer runs (four programs that compile: 40 s of
# the resumed call on one H200, 2026-12-25) go in a thread beside the experiments, which do not need
# them; their lines carry "[transfer]". On the 2-core CPU it saved nothing (paper budget, evaluation
# of shipped gains, cache off: 116.6 s one after the other, 117.7 s beside; the same metrics).
TRANSFER_BESIDE = True


def _beside_or_now(beside: bool, out: _Labelled, label: str, fn, *fn_args):
    """fn(*fn_args) in a thread whose lines `out` labels with `label` if `beside`, else when the
    returned callable is called; that callable gives (its result, its seconds) or raises what fn
    raised."""
    def timed():
        t0 = time.perf_counter()
        return fn(*fn_args), time.perf_counter() - t0

    if not beside:  # when asked for, as before the experiments had a thread beside them
        return timed

    def labelled():
        with out.label(label):
            return timed()

    return _in_thread(label, labelled).result


def _in_thread(name: str, fn):
    """fn() started in a thread of its own; its Future (the thread ends with the job)."""
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
    job = pool.submit(fn)
    pool.shutdown(wait=False)
    return job


# ------------------------------------------------------------------------------ main
def write_csv(path, rows, fields=None):
    fields = fields or sorted({k for r in rows for k in r})
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow(r)


SUMMARY_FIELDS = ["table", "convention", "where", "controller", "metric", "value"]


def summary_rows(res) -> list:
    rows = []
    for conv in CONVENTIONS:
        for table in ("table1", "table2", "table2_ff"):
            for where in ("sim", "twin"):
                for ctrl, m in res.get(table, {}).get(conv, {}).get(where, {}).items():
                    for k, v in m.items():
                        rows.append({"table": table, "convention": conv, "where": where, "controller": ctrl,
                                     "metric": k, "value": v})
        for where, d in res["fig14"][conv].items():
            for f, m in d.items():
                for k, v in m.items():
                    if not isinstance(v, list):
                        rows.append({"table": "fig14", "convention": conv, "where": where,
                                     "controller": f"drsmc@{f}Hz", "metric": k, "value": v})
        for scen, d in res["robust"][conv].items():
            for where, r in d.items():
                for ctrl, ms in r["spread"].items():
                    for k, s in ms.items():
                        for stat in ("mean", "std", "min", "max"):
                            rows.append({"table": f"robust_{scen}", "convention": conv, "where": where,
                                         "controller": ctrl, "metric": f"{k}_{stat}", "value": s[stat]})
    return rows


def main(argv=None):
    args = parse(argv)
    t_start = time.perf_counter()
    cfg, arm, settings, sharding = tuning_cli.setup(args)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    # simulation tables: gains tuned with the ideal actuator; hardware-twin tables: gains tuned
    # with the network learned from the twin's logs in the loop (Sec. 3.2, as for the robot)
    variants = [("ideal", "tune", "gains")] + ([] if args.skip_actuator else [("network", "tune_net", "gains_net")])
    if args.skip_tune:  # before the twin's log and network: a missing file fails in seconds
        missing = [str(p) for _, tname, _ in variants for s in args.seed_list
                   for p in gain_files(out / tname / f"seed{s}").values() if not p.is_file()]
        if missing:
            fail(f"--skip-tune but no gains at {missing}; run without --skip-tune first")
    net = None
    actuators = {"ideal": (None, "")}
    gains, gain_paths = {}, {}
    merged = tune.merging(len(args.seed_list)) if merges_seeds(args) else contextlib.nullcontext()
    with tune.shared_scorers(), merged:  # every seed's stages trace their programs once
        def make_net():  # the twin's log and the network (Fig. 3), then its first programs ahead
            t1 = time.perf_counter()
            path = actuation_net(args, cfg, out)
            timings["actuation_net_s"] = time.perf_counter() - t1
            actuators["network"] = tuning_cli.load_actuator(path, arm)
            return path, first_ahead(args, cfg, arm, sharding, actuators["network"][0], out / "tune_net",
                                     names=NAMES if NETWORK_AHEAD_ALL and tune.compiles_ahead() else None)

        beside = not args.skip_actuator and not args.skip_tune and NET_BESIDE and tune.compiles_ahead()
        net_job, ahead = None, []
        if beside:  # only the network variant needs it: made beside the ideal tunes
            net_job = _in_thread("network", make_net)
        elif not args.skip_actuator:  # first: the robot's gains are tuned through it
            # (with nothing to overlap, the first pipeline would compile the same programs beside them)
            ahead = first_ahead(args, cfg, arm, sharding, None, out / "tune")
            net, more = make_net()
            ahead += more
        t0 = time.perf_counter()
        ev = Evaluator(arm, cfg)
        for label, tname, gname in variants:
            if label == "network" and net_job is not None:
                net, more = net_job.result()  # its failure stops the run here, the ideal tunes kept
                ahead += more
            if (label == variants[-1][0] and EXPERIMENTS_AHEAD and tune.compiles_ahead()
                    and left_to_tune(args, out / tname)):
                start = {n: cfglib.default_gains(cfg, controllers.make(n, arm), arm.nj, arm) for n in NAMES}
                both = {s: start for s in args.seed_list}
                ahead.append(warm_experiments(args, cfg, arm, ev, {"sim": both, "twin": both}))
            act, act_id = actuators[label]
            gains[label], gain_paths[label] = {}, {}
            tuned = {} if args.skip_tune else tune_seeds(args, cfg, arm, sharding, out / tname, act, act_id)
            for s in args.seed_list:
                paths = gain_files(out / tname / f"seed{s}") if args.skip_tune else tuned[s]  # checked above
                gains[label][s] = load_all(arm, paths)
                gdir = out / gname / f"seed{s}"
                gdir.mkdir(parents=True, exist_ok=True)
                for n, p in paths.items():
                    shutil.copyfile(p, gdir / f"{n}.json")
                # relative to the run folder, so metrics.json names them wherever the folder goes
                gain_paths[label][s] = {n: str((gdir / f"{n}.json").relative_to(out)) for n in paths}
        for w in ahead:
            w.join()
    timings["tuning_s"] = time.perf_counter() - t0
    twin_label = "network" if net is not None else "ideal"
    with _labelled_stdout() as stream:
        fig4 = None
        if net is not None:
            s0 = args.seed_list[0]
            fig4 = _beside_or_now(TRANSFER_BESIDE and tune.compiles_ahead(), stream, "transfer", lambda: actuation(
                args, cfg, arm, settings, sharding, out, net,
                {"ideal": gains["ideal"][s0]["drsmc"], "mlp": gains["network"][s0]["drsmc"]}))
        t0 = time.perf_counter()
        res = experiments(args, cfg, arm, {"sim": gains["ideal"], "twin": gains[twin_label]}, out, ev)
        timings["evaluation_s"] = time.perf_counter() - t0
        if fig4 is not None:
            res["actuation"], timings["actuation_s"] = fig4()
    robust_rows = res.pop("_robust_rows")
    timings["total_s"] = time.perf_counter() - t_start
    dev = jax.devices()[0]
    res["meta"] = {"config": cfg, "config_file": args.config or "configs/default.toml", "overrides": args.set,
                   "tuning_seeds": args.seed_list, "noise_seeds": args.noise_seeds,
                   "budget": {"population": settings.ga.population, "generations": settings.ga.generations,
                              "scenarios_per_candidate": settings.n_scenarios, "horizon_s": settings.horizon_s},
                   "gains": gain_paths["ideal"], "gains_twin": gain_paths[twin_label],
                   "twin_gains_tuned_with": twin_label, "timings": timings,
                   "resumed": bool(args.resume), "device": f"{dev.platform}:{dev.device_kind}",
                   "jax": jax.__version__, "drsmc_jax": drsmc_jax.__version__, "host": platform.node(),
                   "plant_backend": arm.backend,
                   "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
    io_util.write_json_atomic(out / "metrics.json", res, indent=1)  # strict: non-finite -> null + reason
    write_csv(out / "metrics.csv", summary_rows(res), SUMMARY_FIELDS)
    write_csv(out / "robust_cases.csv", robust_rows)
    path = report.write(out, res)
    print(f"reproduction done in {timings['total_s']:.0f}s; wrote {out}/metrics.json, metrics.csv, "
          f"robust_cases.csv, figures and {path}")
    print(report.claims_summary(res))
    return res


if __name__ == "__main__":
    common.entry(main)

"""What train.tune_eso, train.tune_controller, train.pipeline, train.sweep and
train.transfer share: settings from the command line, the summary they print
and the gains file they write. The tuning itself is drsmc_jax.tune."""
from __future__ import annotations

import pathlib

import jax
import numpy as np

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, evaluate, tune
from drsmc_jax.gains import GainsError, load_gains, save_gains
from train.common import fail, tuning_parser

# the parser lives in train.common (standard library only, so --help needs no JAX)
parser = tuning_parser


def setup(args, overrides=None):
    """(config, arm, settings, sharding) from --config and --set (plus `overrides`); with
    several devices (or hosts, --distributed) the population is sharded over all of them."""
    if getattr(args, "distributed", False):
        jax.distributed.initialize()
    try:
        cfg = cfglib.load_config(args.config, list(args.set) + list(overrides or ()))
        arm = cfglib.arm_from_config(cfg)
        settings = tune.settings_from_config(cfg)
        sharding = tune.population_sharding(settings.ga.population)
    except (cfglib.ConfigError, FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    if sharding is not None:
        print(f"population sharded over {len(sharding.device_set)} devices")
    return cfg, arm, settings, sharding


def load_base(path, cfg, arm, controller):
    ctrl = controllers.make(controller, arm)
    if path:
        try:
            return load_gains(path, ctrl, arm)
        except GainsError as exc:
            fail(str(exc))
    return cfglib.default_gains(cfg, ctrl, arm.nj, arm)


def load_actuator(path, arm):
    """(the learned actuation network as the actuator block, a hash of its file) from
    train.train_actuator's .npz; a clear error when missing or for another arm."""
    import hashlib
    from drsmc_jax import actuation_net as an
    try:
        net = an.load(path, arm.nj)
    except (FileNotFoundError, ValueError) as exc:
        fail(f"{exc} (train one with train.collect_actuator_data and train.train_actuator)")
    digest = hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()[:16]
    return an.mlp_actuator(net, arm.rated_torque), digest


def summary_table(names, before, after, label: str) -> str:
    head = f"{'joint':<14}{label + ' start':>16}{label + ' tuned':>16}{'change':>10}"
    rows = [head, "-" * len(head)]
    for j, n in enumerate(names):
        ch = (after[j] - before[j]) / abs(before[j]) * 100 if np.isfinite(before[j]) and before[j] != 0 else np.nan
        rows.append(f"{n:<14}{before[j]:>16.5g}{after[j]:>16.5g}{ch:>9.1f}%")
    rows.append(f"{'mean':<14}{np.mean(before):>16.5g}{np.mean(after):>16.5g}")
    return "\n".join(rows)


def write_result(out, tag: str, controller: str, label: str, arm, cfg, settings, stage: tune.Stage,
                 r: tune.TuneResult, extra_meta=None) -> dict:
    """Print the stage's summary and write <out>/<tag>.json; the result as a dict."""
    ctrl = controllers.make(controller, arm)
    tuned = jax.tree_util.tree_map(np.asarray, r.params)
    try:
        ctrl.check(tuned)
    except ValueError as exc:
        fail(f"tuned gains failed their own check: {exc}")
    res, g = r.search, r.guard
    if r.refinement is not None:
        print(f"gradient refinement ({settings.refine_steps} steps, kept per joint where the exact "
              f"{label} of {settings.n_val_scenarios} check scenarios fell): mean "
              f"{np.mean(r.refinement['check_before_per_joint']):.5g} -> "
              f"{np.mean(r.refinement['check_after_per_joint']):.5g}")
    searches = r.searches
    for i, sr in enumerate(searches):
        print(f"{tag}{'' if len(searches) == 1 else f' restart {i + 1} of {len(searches)}'}: "
              f"{settings.ga.population} x {settings.ga.generations} generations, "
              f"{settings.n_scenarios} scenarios/candidate, {sr.seconds:.1f}s, "
              f"{sr.evals_per_s:,.0f} candidate-evaluations/s")
    if r.seconds:
        print(f"{tag}: {r.seconds['total']:.1f}s in all: " + ", ".join(
            f"{k} {v:.1f}s" for k, v in r.seconds.items() if k != "total" and (v > 0 or k != "refine")))
    if label != "J_e":
        print(f"stage objective {label} on the validation scenarios (lower is better):")
        print(summary_table(arm.joint_names, r.J_stage_start, r.J_stage_kept, label))
    print(f"closed-loop guard, J_e ({settings.law_w.errors} errors) on {settings.n_val_scenarios} validation "
          f"scenarios: kept the {g.label}")
    print(summary_table(arm.joint_names, g.J_start, g.J_kept, "J_e"))
    checks = {}
    if g.checks is not None:
        c0, c1 = g.checks["start"], g.checks[g.label]
        held = g.check_guarded  # guard() sets it wherever it scored checks
        for i, (n, m) in enumerate(g.check_rows):  # Table 2's metrics in degrees, as train.simulate shows them
            checks.setdefault(n, {})[m] = {"start_per_joint": evaluate.display_value(m, c0[i]).tolist(),
                                           "tuned_per_joint": evaluate.display_value(m, c1[i]).tolist(),
                                           "unit": evaluate.UNITS.get(m, "1"), "guarded": bool(held[i])}

        def line(guarded):
            return ", ".join(f"{n} {m} {np.mean(v['start_per_joint']):.5g} -> {np.mean(v['tuned_per_joint']):.5g}"
                             for n, rows in checks.items() for m, v in rows.items() if v["guarded"] == guarded)
        print(f"guard scenarios ({settings.law_w.errors} errors; mean over joints and noise seeds "
              f"0-{settings.guard_noise_seeds - 1}, start -> kept; no row's mean "
              f"may be worse, nor any joint by more than {settings.guard_rise_max:.0%}): " + line(True))
        if not held.all():
            print("reported, not guarded (tune.guard_chattering = false): " + line(False))
    others = {k: v for k, v in (g.refused or {}).items() if k not in ("start", g.label)}
    if others:  # so a user who sees "kept the start" can tell what the search found and why it was refused
        print(f"the other sets scored beside the start (kept: {g.label}):")
        for k, v in others.items():
            print(f"  {k}: " + ("qualified; the kept set scores better on the validation scenarios (sum of log J_e)"
                                if v is None else f"refused: {v}"))
    meta = {"config": cfg, "seed": settings.seed, "stage": tag, "generations": settings.ga.generations,
            "population": settings.ga.population, "restarts": len(searches),
            "seconds": float(sum(sr.seconds for sr in searches)), "evals_per_s": res.evals_per_s,
            "stage_seconds": {k: round(float(v), 3) for k, v in r.seconds.items()},
            "tuned_fields": list(stage.space.names), **(extra_meta or {})}
    objective = {"name": label, "per_joint": r.J_stage_kept.tolist(), "default_per_joint": r.J_stage_start.tolist(),
                 "history_best": res.history.tolist(), "refinement": r.refinement,
                 "closed_loop": {"name": "J_e", "errors": settings.law_w.errors, "kept": g.label,
                                 "start_per_joint": g.J_start.tolist(), "tuned_per_joint": g.J_kept.tolist(),
                                 "candidates": {k: v.tolist() for k, v in g.table.items()},
                                 "guard_scenarios": checks,
                                 "refused": {k: v for k, v in (g.refused or {}).items() if k != "start"},
                                 "guard_noise_seeds": settings.guard_noise_seeds if checks else None}}
    path = save_gains(pathlib.Path(out) / f"{tag}.json", ctrl, tuned, arm.joint_names, objective=objective,
                      meta=meta)
    print(f"wrote {path}")
    pick = next((k for k in (g.sets or {}) if k != "start"), None)  # the search's own pick, first after the start
    refused_path = pathlib.Path(out) / f"{tag}_refused_pick.json"
    if refused_path.is_file():
        refused_path.unlink()  # a stale one from an earlier run in this folder
    if pick is not None and g.refused.get(pick) is not None and not pick.endswith(tune.api.START_GENES):
        # what the search found, to simulate beside the kept gains (train.simulate --gains); never a result
        try:
            save_gains(refused_path, ctrl, jax.tree_util.tree_map(np.asarray, g.sets[pick]), arm.joint_names,
                       objective={"name": label, "refused_by_guard": g.refused[pick], "label": pick},
                       meta={**meta, "refused_pick": True})
            print(f"wrote {refused_path} (the refused {pick}, to inspect: python -m train.simulate --gains {refused_path})")
        except GainsError as exc:  # the result above is written; this file is only a look inside
            print(f"not writing the refused {pick}: {exc}")
    return {"path": str(path), "J_default": r.J_stage_start, "J_tuned": r.J_stage_kept, "params": r.params,
            "result": res, "guard": g}


def stopped_note(r: tune.TuneResult, ckpt) -> dict:
    """What a run stopped by stop_after returns (its checkpoint is left to resume)."""
    print(f"stopped after {r.search.generations_run} generations; checkpoint at {ckpt} (rerun with --resume)")
    return {"stopped": True, "generations_run": r.search.generations_run}


def run_stage(cfg, arm, settings, stage: tune.Stage, controller: str, tag: str, label: str, base, *, out,
              resume: bool = False, progress: bool = True, sharding=None, stop_after=None, extra_meta=None,
              actuator=None, actuator_id: str = "") -> dict:
    """tune.tune on `stage` from `base` (guarded in closed loop under J_e), then write
    <out>/<tag>.json. Bad settings or a refused resume end the command with the reason."""
    try:
        r = tune.tune_stage(arm, cfg, controller, stage, settings, tag, base, actuator=actuator,
                            actuator_id=actuator_id, checkpoint_dir=out, resume=resume, sharding=sharding,
                            progress=progress, stop_after=stop_after)
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    if r.stopped:
        return stopped_note(r, tune.checkpoint_path(out, tag))
    return write_result(out, tag, controller, label, arm, cfg, settings, stage, r, extra_meta)


def main_for(kind: str, args, stop_after=None) -> dict:
    """The whole of train.tune_eso's and train.tune_controller's main, on parsed args."""
    cfg, arm, settings, sharding = setup(args)
    return tune_command(kind, cfg, arm, settings, sharding, args.controller, out=args.out, base_file=args.base,
                        resume=args.resume, progress=not args.no_progress, stop_after=stop_after)


def tune_command(kind: str, cfg, arm, settings, sharding, controller: str, *, out, base_file=None,
                 resume: bool = False, progress: bool = True, stop_after=None) -> dict:
    """train.tune_eso (kind "eso": the ESO under J) or train.tune_controller (kind
    "controller": the law under J_e, from <out>/<c>_eso.json when it exists)."""
    if kind == "controller" and base_file is None:
        eso_file = pathlib.Path(out) / f"{controller}_eso.json"
        if eso_file.is_file():
            base_file = str(eso_file)
            print(f"using the tuned ESO from {eso_file}")
    base = load_base(base_file, cfg, arm, controller)
    try:
        if kind == "eso":
            stage = tune.eso_stage(arm, cfg, controller, settings, base, sharding=sharding)
            tag, label, meta = f"{controller}_eso", "J", None
        else:
            stage = tune.law_stage(arm, cfg, controller, settings, base, sharding=sharding)
            tag, label, meta = controller, "J_e", {"base": base_file}
    except (cfglib.ConfigError, ValueError) as exc:
        fail(str(exc))
    return run_stage(cfg, arm, settings, stage, controller, tag, label, base, out=out, resume=resume,
                     progress=progress, sharding=sharding, stop_after=stop_after, extra_meta=meta)

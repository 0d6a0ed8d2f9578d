"""Shared driver of train.tune_eso, train.tune_controller, train.pipeline and train.sweep."""
from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, tuning
from drsmc_jax.gains import GainsError, load_gains, save_gains
from train.common import fail, tuning_parser

# the parser lives in train.common (standard library only, so --help needs no JAX)
parser = tuning_parser


SHARDING = None  # population sharding over all devices, set by setup()


def setup(args):
    """Config, arm and settings; with several devices (or hosts, --distributed) the
    population is sharded over all of them."""
    global SHARDING
    if getattr(args, "distributed", False):
        jax.distributed.initialize()
    try:
        cfg = cfglib.load_config(args.config, args.set)
        arm = cfglib.arm_from_config(cfg)
        settings = tuning.settings_from_config(cfg)
        SHARDING = tuning.population_sharding(settings.ga.population)
    except (cfglib.ConfigError, FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    if SHARDING is not None:
        print(f"population sharded over {len(SHARDING.device_set)} devices")
    return cfg, arm, settings


def load_base(path, cfg, arm, controller):
    ctrl = controllers.make(controller, arm)
    if path:
        try:
            return load_gains(path, ctrl, arm)
        except GainsError as exc:
            fail(str(exc))
    return cfglib.default_gains(cfg, ctrl, arm.nj, arm)


def _one(params):
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], params)


def summary_table(names, before, after, label: str) -> str:
    head = f"{'joint':<14}{label + ' start':>16}{label + ' tuned':>16}{'change':>10}"
    rows = [head, "-" * len(head)]
    for j, n in enumerate(names):
        ch = (after[j] - before[j]) / abs(before[j]) * 100 if np.isfinite(before[j]) and before[j] != 0 else np.nan
        rows.append(f"{n:<14}{before[j]:>16.5g}{after[j]:>16.5g}{ch:>9.1f}%")
    rows.append(f"{'mean':<14}{np.mean(before):>16.5g}{np.mean(after):>16.5g}")
    return "\n".join(rows)


def closed_loop_evaluate(cfg, arm, settings, stage: tuning.Stage, controller: str, actuator=None):
    """J_e on the fixed validation scenarios (params with (P, nj) leaves -> (P, nj)):
    the law stage's own scorer, or one built for an ESO stage, so every tuning
    command is judged by the controller it returns, in closed loop."""
    if stage.name == "law":
        return stage.evaluate
    return tuning.law_stage(arm, cfg, controller, settings, stage.base, actuator=actuator,
                            sharding=SHARDING).evaluate


# settings that change how a run is computed or reported, not what the GA finds
_NOT_RESULT = ("tune.checkpoint_every", "tune.eval_chunk", "tune.unroll", "tune.refine_steps", "tune.refine_lr",
               "tune.refine_scenarios", "tune.refine_td_eps", "tune.refine_phi_min")


def run_provenance(cfg, arm, base, actuator=None) -> dict:
    """What a GA checkpoint's genes depend on beyond the stage: the whole config (but for
    the fields in _NOT_RESULT), the arm model and the start gains."""
    c = {k: v for k, v in tuning.flatten(cfg).items() if k not in _NOT_RESULT}
    return {"config": c, "arm_model": str(arm.path), "plant_backend": arm.backend,
            "actuator": "ideal" if actuator is None else "given",
            "start": {f: np.asarray(getattr(base, f)).tolist() for f in base._fields}}


def run_stage(args, cfg, arm, settings, stage: tuning.Stage, controller: str, tag: str, label: str,
              base, *, stop_after=None, extra_meta=None, actuator=None) -> dict:
    """GA (+ optional refinement) on `stage`, then the closed-loop guard: the result is
    scored under J_e on the validation scenarios against `base` and never worse on any
    joint. Writes <out>/<tag>.json. Returns a result dict."""
    out = pathlib.Path(args.out)
    ckpt = out / f"{tag}.ckpt.npz"
    seeds = [tuning.encode(stage.space, base)]
    try:
        res = tuning.run_search(stage, settings, nj=arm.nj, seeds=seeds, ckpt=ckpt, resume=args.resume,
                                progress=not args.no_progress, fingerprint_extra=f"{tag}:{controller}",
                                stop_after=stop_after, sharding=SHARDING,
                                provenance=run_provenance(cfg, arm, base, actuator))
    except (FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    if res.generations_run < settings.ga.generations:
        print(f"stopped after {res.generations_run} generations; checkpoint at {ckpt} (rerun with --resume)")
        return {"stopped": True, "generations_run": res.generations_run}
    genes = tuning.select(stage, res, start_genes=seeds[0])
    decode = lambda g: tuning.assemble(base, stage.space, stage.space.decode(jnp.asarray(g)))
    candidates = {"GA pick": decode(genes)}
    refined = None
    if settings.refine_steps > 0:
        g2, l0, l1 = tuning.refine(stage, genes, settings, progress=not args.no_progress)
        refined = {"check_before_per_joint": l0.tolist(), "check_after_per_joint": l1.tolist(),
                   "steps": settings.refine_steps}
        print(f"gradient refinement ({settings.refine_steps} steps, kept per joint where the exact "
              f"{label} of {settings.n_val_scenarios} check scenarios fell): mean {np.mean(l0):.5g} -> "
              f"{np.mean(l1):.5g}")
        candidates["GA pick + gradient refinement"] = decode(g2)
    evaluate = closed_loop_evaluate(cfg, arm, settings, stage, controller, actuator)
    g = tuning.guard(evaluate, base, candidates, mix_fields=stage.space.names)
    tuned = g.params
    if evaluate is stage.evaluate:  # a law stage: its own objective is the guard's J_e
        J_def, J_tun = g.J_start, g.J_kept
    else:  # the stage's own objective (J)
        J_def, J_tun = (np.asarray(stage.evaluate(_one(p)))[0] for p in (base, tuned))
    ctrl = controllers.make(controller, arm)
    try:
        ctrl.check(jax.tree_util.tree_map(np.asarray, tuned))
    except ValueError as exc:
        fail(f"tuned gains failed their own check: {exc}")
    print(f"{tag}: {settings.ga.population} x {settings.ga.generations} generations, "
          f"{settings.n_scenarios} scenarios/candidate, {res.seconds:.1f}s, "
          f"{res.evals_per_s:,.0f} candidate-evaluations/s")
    if label != "J_e":
        print(f"stage objective {label} on the validation scenarios (lower is better):")
        print(summary_table(arm.joint_names, J_def, J_tun, label))
    print(f"closed-loop guard, J_e ({settings.law_w.errors} errors) on {settings.n_val_scenarios} validation "
          f"scenarios: kept the {g.label}")
    print(summary_table(arm.joint_names, g.J_start, g.J_kept, "J_e"))
    meta = {"config": cfg, "seed": settings.seed, "stage": tag, "generations": settings.ga.generations,
            "population": settings.ga.population, "seconds": res.seconds, "evals_per_s": res.evals_per_s,
            "tuned_fields": list(stage.space.names), **(extra_meta or {})}
    objective = {"name": label, "per_joint": J_tun.tolist(), "default_per_joint": J_def.tolist(),
                 "history_best": res.history.tolist(), "refinement": refined,
                 "closed_loop": {"name": "J_e", "errors": settings.law_w.errors, "kept": g.label,
                                 "start_per_joint": g.J_start.tolist(), "tuned_per_joint": g.J_kept.tolist(),
                                 "candidates": {k: v.tolist() for k, v in g.table.items()}}}
    path = save_gains(out / f"{tag}.json", ctrl, jax.tree_util.tree_map(np.asarray, tuned), arm.joint_names,
                      objective=objective, meta=meta)
    print(f"wrote {path}")
    return {"path": str(path), "J_default": J_def, "J_tuned": J_tun, "params": tuned, "result": res,
            "guard": g}

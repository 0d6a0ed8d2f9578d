"""The tuning API: one stage searched, selected, refined and guarded (`tune`), and
the design process of Sec. 3.1 for one controller (`pipeline`).

Nothing here parses arguments or writes gains files; the entry points in train/
do that with what these return. Bad settings raise ValueError (ConfigError) or
FileNotFoundError naming the problem."""
from __future__ import annotations

import dataclasses
import json
import pathlib
import threading
import time
from typing import Callable, NamedTuple

import jax
import numpy as np

from drsmc_jax import controllers, objectives
from drsmc_jax.controllers import base as cbase
from drsmc_jax.loop import ALL_FIELDS
from drsmc_jax.metrics import chattering as torque_chattering
from drsmc_jax.tune.gradient import refine
from drsmc_jax.tune.search import GAResult, flatten, run_search
from drsmc_jax.tune.selection import GuardResult, alternatives, guard, ranked, same_genes
from drsmc_jax.tune.settings import HAS_ESO, TuneSettings
from drsmc_jax.tune.space import encode, stage_params
from drsmc_jax.tune.stages import Stage, _shared, eso_stage, fixed_batches, law_stage, shared_scorers

START_GENES = " (the start's own genes)"  # suffix of a pick label where the search found nothing better

# settings that change how a run is computed or reported, not what the search finds
# (tune.restarts: each restart's search depends on its own seed alone, so more restarts resume the first)
NOT_RESULT = ("tune.restarts", "tune.checkpoint_every", "tune.eval_chunk", "tune.unroll", "tune.loop", "tune.refine_steps", "tune.refine_lr",
              "tune.refine_scenarios", "tune.refine_td_eps", "tune.refine_phi_min")


class TuneResult(NamedTuple):
    params: object  # the kept gains ((nj,) leaves): no worse than the start under the guard's rule
    guard: GuardResult | None  # closed-loop J_e of the start, the kept gains and every candidate
    J_stage_start: np.ndarray | None  # (nj,) the stage's own objective (J or J_e), validation draw
    J_stage_kept: np.ndarray | None
    search: GAResult
    refinement: dict | None  # exact check-draw J before / after, steps
    stopped: bool  # stop_after ended the search early (resume from the checkpoint)
    searches: tuple  # every restart's GAResult (search is the first's)
    seconds: dict = {}  # wall time by phase: search, select, refine, guard (and total)


def run_provenance(cfg: dict, arm, start, actuator=None, actuator_id: str = "") -> dict:
    """What a checkpoint's genes depend on beyond the stage: the whole config (but for
    NOT_RESULT), the arm model, the actuator (`actuator_id`: e.g. a hash of the network's
    weights) and the start gains."""
    c = {k: v for k, v in flatten(cfg).items() if k not in NOT_RESULT}
    return {"config": c, "arm_model": str(arm.path), "plant_backend": arm.backend,
            "actuator": "ideal" if actuator is None else getattr(actuator, "name", "given"),
            "actuator_id": actuator_id,
            "start": {f: np.asarray(v).tolist() for f, v in cbase.to_flat(start).items()}}


def closed_loop_evaluate(arm, cfg: dict, settings: TuneSettings, stage: Stage, controller: str,
                         actuator=None, sharding=None):
    """J_e on the fixed validation scenarios (params with (P, nj) leaves -> (P, nj)): the
    law stage's own scorer, or one built for an ESO stage, so every stage is judged by
    the controller it returns, in closed loop."""
    if stage.name == "law":
        return stage.evaluate
    return law_stage(arm, cfg, controller, settings, stage.base, actuator=actuator, sharding=sharding).evaluate


GUARD_BATCH = 8  # sets per call of the named checks (a fixed count, so one compiled rollout)
TRACE_FIELDS = ("q", "dq", "q_meas", "q_ref", "q_law", "dq_law", "tau")  # what J_e and the metrics read


class NamedChecks:
    """What the guard also scores (each row's mean no worse, each joint within tune.guard_rise_max):
    each named scenario's J_e and, for one with a disturbance, Table 2's M_p, M_p-p and M_a (in
    J_e's error convention), as train.simulate computes them at the scenario's own horizon, each
    the mean over sensor-noise seeds 0 .. tune.guard_noise_seeds - 1. Each scenario's torque
    chattering (Nm/step) is a row too, held only with tune.guard_chattering and else reported.
    Not in the paper: J_e barely sees the disturbance's onset peak (on Table 2's scenario 85 % of
    it is J3, the last 0.1 s), and a set with a lower J_e there raised joint 3's M_p 25 %. Several
    seeds because M_p, a peak, moves with the noise: a set kept on seed 0 alone passed the rows on
    3 of seeds 0-7.
    Every set x noise seed x scenario of one horizon runs in one batched rollout (GUARD_BATCH
    sets a call), where one call per set batch, seed and scenario cost a paper-budget guard
    about 80 small rollouts on a GPU. On the fused loop (a GPU) every scenario runs to the
    longest one's horizon, so one kernel serves them all (a compile of about 25 s saved), and
    each is scored on its own first steps: the loop is causal, so those steps are the rollout
    of its own length (the same numbers); a set that diverges anywhere in the longest horizon
    then scores inf on every scenario. On the CPU, where a call costs its steps, the shorter
    ones keep their own horizon.
    `rows`: (scenario, metric) per row; `guarded`: (rows,) bool, the rows the guard holds; called
    with params of (P, nj) leaves -> (P, rows, nj), inf where any seed diverged."""

    def __init__(self, arm, cfg: dict, settings: TuneSettings, controller: str, actuator=None):
        from drsmc_jax import evaluate, fused
        from drsmc_jax.config import scenario_spec, sensor_from_config
        from drsmc_jax.loop import make_rollout
        ctrl = controllers.make(controller, arm)
        self._arm, self._w, self._evaluate = arm, settings.law_w, evaluate
        self._cfg, self._names = cfg, settings.guard_scenarios
        self._specs = [scenario_spec(cfg, n) for n in self._names]
        self._T = [spec.horizon(arm.dt) for spec in self._specs]
        self._metrics = [TABLE2 if spec.has_disturbance else () for spec in self._specs]
        rows = []
        for name, metrics in zip(self._names, self._metrics):
            rows += [(name, "J_e")] + [(name, m) for m in metrics] + [(name, CHATTER)]
        self.rows = tuple(rows)
        # the chattering rows are always reported; the guard holds them only with tune.guard_chattering
        self.guarded = np.array([m != CHATTER or settings.guard_chattering for _, m in rows])
        sensor, use_fused = sensor_from_config(cfg), fused.chosen(settings.loop, arm, actuator)
        # horizon -> the scenarios (indices) run to it: one group on the fused loop
        groups = {}
        for i, T in enumerate(self._T):
            groups.setdefault(max(self._T) if use_fused else T, []).append(i)
        self._groups = []
        for T, idx in groups.items():
            if use_fused:  # one kernel per call on a GPU
                frun = fused.crossed(fused.make_batched(arm, ctrl, T, sensor=sensor, record=TRACE_FIELDS,
                                                        actuator=actuator))
                run = jax.jit(lambda p, sc, frun=frun: fused.as_trace(frun(p, sc)))
            else:
                one = make_rollout(arm, ctrl, T, sensor=sensor, actuator=actuator, record=TRACE_FIELDS,
                                   unroll=settings.unroll)
                run = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None)))
            self._groups.append((run, tuple(idx)))
        self._seeds = tuple(range(settings.guard_noise_seeds))
        self._draws = self._draw(self._seeds)

    def _draw(self, seeds) -> list:
        """Per group, every (seed, scenario) pair's arrays, seed-major, stacked on axis 0."""
        from drsmc_jax.config import scenario_from_config
        from drsmc_jax.loop import stack_scenarios
        return [stack_scenarios([scenario_from_config(self._cfg, self._names[i], self._arm, jax.random.PRNGKey(k))[0]
                                 for k in seeds for i in idx]) for _, idx in self._groups]

    def with_noise_seed(self, seed: int) -> "NamedChecks":
        """The same checks on sensor-noise seed `seed` alone."""
        import copy
        out = copy.copy(self)
        out._seeds, out._draws = (seed,), self._draw((seed,))
        return out

    def __call__(self, params) -> np.ndarray:
        # fixed-size batches (as stage.evaluate): the guard scores a few sets, then a different
        # number of mixes, and each new count would compile the full-horizon rollout again
        P, batches = fixed_batches(params, GUARD_BATCH)
        return np.concatenate([self._score(b) for b in batches])[:P]

    def _score(self, params) -> np.ndarray:
        """(GUARD_BATCH, rows, nj): each row the mean over the noise seeds."""
        arm, ns = self._arm, len(self._seeds)
        per = {}  # scenario index -> (sets x seeds, its rows, nj)
        for (run, idx), draws in zip(self._groups, self._draws):
            tr = jax.device_get(run(params, draws))  # (sets, seeds x scenarios, T, nj) fields
            P, nn = tr.diverged.shape[0], len(idx)
            div = np.asarray(tr.diverged).reshape(P * ns, nn)
            for g, i in enumerate(idx):
                spec, T, metrics = self._specs[i], self._T[i], self._metrics[i]

                def pick(x):  # scenario g's first T steps, (sets x seeds, T, nj)
                    return None if x is None else np.asarray(x).reshape((P * ns, nn) + x.shape[2:])[:, g, :T]
                part = tr._replace(**{f: pick(getattr(tr, f)) for f in ALL_FIELDS}, diverged=div[:, g])
                J, _ = objectives.law_objective(part, arm.dt, self._w, np.asarray(arm.rated_torque))
                m = self._evaluate.scenario_metrics(part, spec, arm.dt, self._w.errors) if metrics else {}
                vals = np.stack([np.asarray(J)] + [m[k] for k in metrics]
                                + [np.asarray(torque_chattering(part.tau))], 1)  # (sets x seeds, rows, nj)
                per[i] = np.where(div[:, g, None, None], np.inf, vals)
        out = np.concatenate([per[i] for i in range(len(self._names))], 1)
        out = out.reshape((P, ns) + out.shape[1:]).mean(1)
        return np.where(np.isfinite(out), out, np.inf)


TABLE2 = ("M_p", "M_pp", "M_a")  # the metrics a guard scenario with a disturbance also holds
CHATTER = "chattering"  # each guard scenario's torque chattering row (tune.guard_chattering)


def named_checks(arm, cfg: dict, settings: TuneSettings, controller: str, actuator=None):
    """NamedChecks on settings.guard_scenarios, or None when there are none."""
    if not settings.guard_scenarios:
        return None
    # the same checks for every seed of a run (shared_scorers): they read no search seed
    c = {k: (dict(v, seed=None) if k == "tune" else v) for k, v in cfg.items()}
    key = ("checks", id(arm), controller, id(actuator), json.dumps(c, sort_keys=True, default=str),
           repr(dataclasses.replace(settings, seed=0)))
    return _shared(key, (arm, actuator), lambda: NamedChecks(arm, cfg, settings, controller, actuator))


def _one(params):
    return jax.tree_util.tree_map(lambda v: np.asarray(v)[None], params)


def restart_seed(seed: int, r: int) -> int:
    """The search seed of restart r (0: `seed` itself, so one restart is the plain run)."""
    if r == 0:
        return seed
    return int(np.random.SeedSequence([seed, r]).generate_state(1)[0] >> 1)


def restart_checkpoint(checkpoint: pathlib.Path | None, r: int) -> pathlib.Path | None:
    """Restart r's checkpoint: `checkpoint` itself for r = 0, else <name>.r<r + 1> beside it."""
    if checkpoint is None or r == 0:
        return checkpoint
    return checkpoint.with_name(checkpoint.name.replace(".ckpt.npz", "") + f".r{r + 1}.ckpt.npz")


def tune(stage: Stage, settings: TuneSettings, *, start, nj: int, closed_loop: Callable | None = None,
         checkpoint: pathlib.Path | None = None, resume: bool = False, sharding=None, progress: bool = True,
         fingerprint_extra: str = "", provenance: dict | None = None, stop_after: int | None = None,
         checks: Callable | None = None) -> TuneResult:
    """Search `stage` from `start` (settings.optimizer), pick on the validation draw, refine
    (settings.refine_steps), then guard: score the start and every candidate in closed loop
    (`closed_loop`, default stage.evaluate) and keep the best that is no worse on the validation
    draws (their mean no worse, each joint within settings.val_rise_max; 0: every joint no worse)
    and, with `checks`, on the named rows (each row's mean no worse, each joint within
    settings.guard_rise_max: named_checks; then the next sets of the validation ranking and the
    shrunk pick are scored as well).
    With settings.restarts > 1 the search runs that many times from the start on its own seeds
    (restart_seed; each with its own checkpoint), and every restart's pick and alternatives go to
    the one guard, on the same validation draws."""
    seed = encode(stage.space, start)
    name = "GA" if settings.optimizer == "ga" else settings.optimizer.upper()
    candidates, extra, searches, picked, refined = {}, {}, [], [], None
    secs = dict.fromkeys(("search", "select", "refine", "guard"), 0.0)
    t_all = time.perf_counter()
    for r in range(settings.restarts):
        t = time.perf_counter()
        ckpt = restart_checkpoint(checkpoint, r)
        res = run_search(stage, dataclasses.replace(settings, seed=restart_seed(settings.seed, r)), nj=nj,
                         seeds=[seed], ckpt=ckpt, resume=resume and (r == 0 or (ckpt is not None and ckpt.is_file())),
                         progress=progress, fingerprint_extra=fingerprint_extra, stop_after=stop_after,
                         sharding=sharding, provenance=provenance)
        searches.append(res)
        secs["search"] += time.perf_counter() - t
        if res.generations_run < settings.ga.generations:
            return TuneResult(start, None, None, None, searches[0], None, True, tuple(searches),
                              dict(secs, total=time.perf_counter() - t_all))
        t = time.perf_counter()
        pool, score = ranked(stage, res, start_genes=seed, rise=settings.val_rise_max)
        genes = pool[0]
        tag = "" if r == 0 else f"restart {r + 1} "  # restart 1's labels are the plain run's
        pick = f"{name} pick" + ("" if r == 0 else f", restart {r + 1}")
        at_start = same_genes(genes, seed)  # no set of the search qualified above the start on the draws
        if at_start:  # (up to the round-off of its genes: the start itself, not a set to shrink or report)
            pick, genes = pick + START_GENES, seed
        if not any(same_genes(genes, h) for h in picked):  # not an earlier restart's pick (e.g. the start)
            picked.append(genes)
            candidates[pick] = start if at_start else stage_params(stage, genes)
            if settings.refine_steps > 0:
                secs["select"] += time.perf_counter() - t
                t = time.perf_counter()
                g2, l0, l1 = refine(stage, genes, settings, progress=progress)
                secs["refine"] += time.perf_counter() - t
                t = time.perf_counter()
                if refined is None:  # the first restart's, as reported
                    refined = {"check_before_per_joint": l0.tolist(), "check_after_per_joint": l1.tolist(),
                               "steps": settings.refine_steps}
                candidates[f"{pick} + gradient refinement"] = stage_params(stage, g2)
        if checks is not None:  # the named rows rank sets differently from the draws: score more of them
            extra.update({tag + k: stage_params(stage, v) for k, v in alternatives(
                pool, score, seed, genes, n=settings.guard_pool, shrinks=settings.guard_shrinks).items()})
        secs["select"] += time.perf_counter() - t
    t = time.perf_counter()
    evaluate = closed_loop or stage.evaluate
    g = guard(evaluate, start, candidates, mix_fields=stage.space.names, checks=checks, extra=extra or None,
              rise_max=settings.guard_rise_max, val_rise=settings.val_rise_max)
    if evaluate is stage.evaluate:
        J0, J1 = g.J_start, g.J_kept
    else:
        J0, J1 = (np.asarray(stage.evaluate(_one(p)))[0] for p in (start, g.params))
    secs["guard"] = time.perf_counter() - t
    return TuneResult(g.params, g, J0, J1, searches[0], refined, False, tuple(searches),
                      dict(secs, total=time.perf_counter() - t_all))


def checkpoint_path(checkpoint_dir, tag: str) -> pathlib.Path | None:
    """Where the stage `tag` keeps its checkpoint: <checkpoint_dir>/<tag>.ckpt.npz (None: no checkpoints)."""
    return None if checkpoint_dir is None else pathlib.Path(checkpoint_dir) / f"{tag}.ckpt.npz"


def tune_stage(arm, cfg: dict, controller: str, stage: Stage, settings: TuneSettings, tag: str, start, *,
               actuator=None, actuator_id: str = "", checkpoint_dir=None, resume: bool = False, sharding=None,
               progress: bool = True, stop_after: int | None = None, checks="auto") -> TuneResult:
    """`tune` with what every tuning command shares: the guard in closed loop under J_e
    (closed_loop_evaluate, with `actuator`) and on [tune] guard_scenarios (named_checks, built
    here unless given), the checkpoint at checkpoint_path(checkpoint_dir, tag), and a
    fingerprint of the tag, the controller and run_provenance."""
    if checks == "auto":
        checks = named_checks(arm, cfg, settings, controller, actuator)
    return tune(stage, settings, start=start, nj=arm.nj, checks=checks,
                closed_loop=closed_loop_evaluate(arm, cfg, settings, stage, controller, actuator, sharding),
                checkpoint=checkpoint_path(checkpoint_dir, tag), resume=resume, sharding=sharding,
                progress=progress, fingerprint_extra=f"{tag}:{controller}",
                provenance=run_provenance(cfg, arm, start, actuator, actuator_id), stop_after=stop_after)


def joint_bounds(cfg: dict, controller: str) -> dict:
    """The fine-tune's search space: the ESO's bounds (where the law has one) and the law's."""
    b = cfg["tune"]["bounds"]
    return {**b.get(f"eso_{controller}", {}), **b[controller]}


def _start(arm, cfg: dict, controller: str, start):
    from drsmc_jax.config import default_gains
    return default_gains(cfg, controllers.make(controller, arm), arm.nj, arm) if start is None else start


def _plan(arm, cfg: dict, controller: str, settings: TuneSettings, sharding, actuator) -> list:
    """The pipeline's stages: (tag, settings, base -> Stage) each."""
    fine = dataclasses.replace(settings, ga=settings.ga._replace(generations=max(2, settings.ga.generations // 3)))
    plan = []
    if controller in HAS_ESO:
        plan.append((f"{controller}_eso", settings, lambda b: eso_stage(arm, cfg, controller, settings, b,
                                                                          sharding=sharding)))
    plan.append((f"{controller}_law", settings, lambda b: law_stage(arm, cfg, controller, settings, b,
                                                                      sharding=sharding, actuator=actuator)))
    plan.append((controller, fine, lambda b: law_stage(arm, cfg, controller, fine, b, sharding=sharding,
                                                        actuator=actuator, bounds=joint_bounds(cfg, controller),
                                                        table="joint")))
    return plan


def pipeline(arm, cfg: dict, controller: str, settings: TuneSettings, *, start=None, sharding=None,
             actuator=None, actuator_id: str = "", checkpoint_dir: pathlib.Path | None = None, resume: bool = False,
             progress: bool = True, on_stage: Callable | None = None, then: str | None = None,
             ahead: bool = True) -> dict:
    """Sec. 3.1 for one controller: the ESO under J (laws with one), the law under J_e with
    that ESO, then a joint fine-tune of both under J_e (generations // 3, at least 2).
    `actuator` (e.g. the learned actuation network) is in the loop of the law and fine-tune
    stages and of every guard; the ESO stage replays ideal-actuator excitation (the
    fine-tune then co-tunes the observer with the actuator in the loop).
    Each stage starts from the one before and is guarded against it. `on_stage(tag,
    stage, settings, result)` is called after each (to write its gains before the next
    starts). With `resume`, the stages that have a checkpoint in `checkpoint_dir` continue
    from it and the others start. `then`: the controller whose pipeline runs next (as in
    `--controller all`), whose programs compile ahead beside this one's (ahead_tasks).
    `ahead=False`: none of this pipeline's programs compile ahead (another run in this process
    compiles the same ones: train.reproduce's other seeds).
    Returns {tag: TuneResult}; tags "<c>_eso", "<c>_law", "<c>"."""
    with shared_scorers():  # the stages and the runs ahead share their scoring programs' traces
        return _pipeline(arm, cfg, controller, settings, start=start, sharding=sharding, actuator=actuator,
                         actuator_id=actuator_id, checkpoint_dir=checkpoint_dir, resume=resume, progress=progress,
                         on_stage=on_stage, then=then, ahead=ahead)


def _pipeline(arm, cfg, controller, settings, *, start, sharding, actuator, actuator_id, checkpoint_dir, resume,
              progress, on_stage, then, ahead=True) -> dict:
    base = _start(arm, cfg, controller, start)
    plan = _plan(arm, cfg, controller, settings, sharding, actuator)
    checks = named_checks(arm, cfg, settings, controller, actuator)  # compiled once for all stages
    tasks = []
    if PRECOMPILE and ahead:  # each task binds the start: the loop below moves `base` on while they run
        tasks = ahead_tasks(arm, cfg, controller, settings, base, checks=checks, sharding=sharding,
                            actuator=actuator, first=False)
        if then is not None and _stages_ahead():
            nxt = _start(arm, cfg, then, None)
            tasks += ahead_tasks(arm, cfg, then, settings, nxt, checks="auto", sharding=sharding, actuator=actuator)
    workers = compile_ahead(tasks)
    try:
        out = {}
        for tag, st_settings, make in plan:
            st = make(base)
            ckpt = checkpoint_path(checkpoint_dir, tag)
            # resuming a pipeline continues its stages that have a checkpoint and starts the rest
            r = tune_stage(arm, cfg, controller, st, st_settings, tag, base, actuator=actuator,
                           actuator_id=actuator_id, checkpoint_dir=checkpoint_dir,
                           resume=resume and ckpt is not None and ckpt.is_file(),
                           sharding=sharding, progress=progress, checks=checks)
            out[tag] = r
            if on_stage is not None:
                on_stage(tag, st, st_settings, r)
            if r.stopped:
                break
            base = r.params
    finally:
        for w in workers:
            w.join()
    return out


# Compile the guard's programs in threads while the first stage compiles and searches: XLA
# compiles (and, on a GPU, Triton builds the kernels) outside the GIL, so they overlap. Not in
# the paper; it changes no number (the same programs, the results discarded).
PRECOMPILE = True


def compile_ahead(tasks) -> list[threading.Thread]:
    """Run each task (a call that compiles its programs by running them once) in a daemon
    thread of its own, so their compiles overlap too; best effort: a task that fails is left
    to fail where the pipeline calls it, with its own message. Returns the started threads."""
    def run(task):
        try:
            task()
        except Exception:  # noqa: BLE001  (the same call on the pipeline's path raises it)
            pass
    workers = [threading.Thread(target=run, args=(t,), name=f"drsmc-compile-ahead-{i}", daemon=True)
               for i, t in enumerate(tasks)]
    for w in workers:
        w.start()
    return workers


def ahead_tasks(arm, cfg: dict, controller: str, settings: TuneSettings, base, *, checks="auto", sharding=None,
                actuator=None, first: bool = True) -> list:
    """What compiles ahead for `controller`'s pipeline from the gains `base`: the named checks
    (`checks`: a NamedChecks, None, or "auto": named_checks, built in the task's thread) and,
    with the persistent compilation cache on (a stage is a new closure, so only that cache
    carries its compile over), each stage's validation scorer (the law stage's is also the ESO
    stage's guard) and, with AHEAD_STAGES, its GA fitness on its first population. The
    fine-tune scores through the law stage's program (its genes are decoded apart), so it adds
    nothing. `first=False` leaves the first stage out: the pipeline's own thread compiles it."""
    if checks == "auto":
        tasks = [lambda: _score_checks(named_checks(arm, cfg, settings, controller, actuator), base)]
    else:
        tasks = [] if checks is None else [lambda: checks(_one(base))]
    if not _cache_on():
        return tasks
    stages = [(tag, s, make) for tag, s, make in _plan(arm, cfg, controller, settings, sharding, actuator)
              if tag != controller]
    fitness = _stages_ahead()
    tasks += [lambda s=s, make=make: _run_stage_once(make(base), s, arm.nj, base, sharding, fitness)
              for _, s, make in stages[0 if first else 1:]]
    return tasks


# Also run the stages' GA fitness ahead, and the next controller's programs (`pipeline(then=)`):
# "auto" where JAX's default backend is not the CPU. There a kernel runs in milliseconds while
# its build takes 10-35 s; on the 2-core CPU four tiny pipelines (`--controller all`) took 791 s
# with them against 678 s without (2026-12-20, BENCHMARKS.md): the runs ahead repeat the
# search's own work on the same two cores. False: the guard's programs alone (the named checks
# and the law stage's validation scorer), as the CPU does.
AHEAD_STAGES = "auto"


def compiles_ahead() -> bool:
    """Whether pipelines run programs ahead in threads beyond the guard's (PRECOMPILE and
    AHEAD_STAGES): callers with programs of their own to warm ahead follow the same rule."""
    return PRECOMPILE and _stages_ahead()


def _stages_ahead() -> bool:
    if AHEAD_STAGES == "auto":
        return jax.default_backend() != "cpu"
    return bool(AHEAD_STAGES)


def _cache_on() -> bool:
    return bool(jax.config.jax_compilation_cache_dir)


def _score_checks(checks, base) -> None:
    if checks is not None:
        checks(_one(base))


def _run_stage_once(stage: Stage, settings: TuneSettings, nj: int, base, sharding, fitness: bool = True) -> None:
    """Run a stage's fitness (unless fitness=False) on the population its search starts from,
    and its validation scorer on `base`, once each (what they compute is thrown away)."""
    if fitness:
        _run_fitness_once(stage, settings, nj, base, sharding)
    jax.block_until_ready(stage.evaluate(_one(base)))


def _run_fitness_once(stage: Stage, settings: TuneSettings, nj: int, base, sharding) -> None:
    from drsmc_jax import optim
    from drsmc_jax.tune.search import INIT_KEY
    opt = optim.make(settings.optimizer, settings.ga, nj, len(stage.space.names), settings.cma_std)
    key = jax.random.fold_in(jax.random.PRNGKey(settings.seed), INIT_KEY)  # as run_search starts
    genes = opt.init(key, [encode(stage.space, base)])["genes"]
    if sharding is not None:
        genes = jax.device_put(genes, sharding)
    jax.block_until_ready(stage.fitness(genes, jax.random.PRNGKey(0)))

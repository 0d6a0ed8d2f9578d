"""The two stages of Sec. 3.1 as scorers over genes.

ESO stage. By the separation principle the observer is tuned on the response
of the arm under a simple excitation controller (PID): the excitation
rollouts are simulated once per generation, and every ESO candidate replays
them (measured angle and torque in, true states to score against). No plant
simulation per candidate.

Law stage. Every candidate is simulated in closed loop on `n_scenarios`
training scenarios (amplitude, form, disturbance and noise seed), redrawn
every generation; J_e is accumulated inside the scan.
"""
from __future__ import annotations

import contextlib
import functools
import threading
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import controllers, eso as eso_lib, fused, ga, objectives
from drsmc_jax.config import ConfigError, default_gains, q0_from_config, sensor_from_config
from drsmc_jax.controllers import base as cbase
from drsmc_jax.linalg import spd_solve
from drsmc_jax.loop import make_rollout
from drsmc_jax.nominal import make_nominal
from drsmc_jax.tune import merge
from drsmc_jax.tune.settings import HAS_ESO, TuneSettings, sample_scenarios
from drsmc_jax.tune.space import _feasible, assemble, space_for


def chunked(score_fn, chunk: int, paired: bool = False):
    """score_fn(cands, data) -> (n, nj), cands an array or a pytree of arrays with n candidates
    on the leading axis, applied in lax.map over chunks of `chunk` candidates (0: all at once),
    which bounds memory for big populations. paired: data is split with the candidates
    (rollout i runs cands[i] on data[i])."""
    def run(cands, data):
        n = jax.tree_util.tree_leaves(cands)[0].shape[0]
        c = n if chunk <= 0 else min(chunk, n)
        if n % c:
            raise ValueError(f"{n} candidates per device do not split into chunks of {c} (tune.eval_chunk)")
        if chunk <= 0:
            return score_fn(cands, data)
        split = lambda t: jax.tree_util.tree_map(lambda v: v.reshape((n // c, c) + v.shape[1:]), t)  # noqa: E731
        if paired:
            out = jax.lax.map(lambda gd: score_fn(*gd), (split(cands), split(data)))
        else:
            out = jax.lax.map(lambda g: score_fn(g, data), split(cands))
        return out.reshape((n,) + out.shape[2:])
    return run


def distribute(score_fn, sharding, paired: bool = False):
    """Run score_fn(cands, data) on each device's slice of the population (shard_map);
    data is replicated (paired: sliced with the candidates). Without a sharding, plain jit."""
    if sharding is None:
        return jax.jit(score_fn)
    from jax.sharding import PartitionSpec as P
    f = jax.shard_map(score_fn, mesh=sharding.mesh, in_specs=(P("pop"), P("pop") if paired else P()),
                      out_specs=P("pop"), check_vma=False)
    return jax.jit(f)


# The fused kernel's validation through the GA's own compiled program (session 23). A stage's
# fitness and its validation otherwise build two kernels (1600 and 32 rollouts at the paper's
# budget), each a Triton compile of 10-25 s on the GPU, and a kernel step costs the same time
# at 32 rollouts as at 1600 there (one warp a multiprocessor, latency-bound). So on the
# kernel path ("auto": where the fused loop runs as the Pallas kernel) the validation's
# (set, scenario) pairs go through the fitness's one program, in batches of its size.
FLAT_EVAL = "auto"


def flat_eval(use_fused: bool) -> bool:
    if not use_fused:
        return False
    if FLAT_EVAL == "auto":
        return fused.resolve_mode("auto") == "pallas"
    return bool(FLAT_EVAL)


# Generations whose ESO excitation runs as one batch on the kernel path (a GPU), where a
# generation's few rollouts cost a launch's latency; 1 elsewhere (the CPU pays per rollout).
# The draws are the same numbers either way (tests/test_tuning.py).
DRAW_AHEAD = 50


def draw_ahead_block(use_fused: bool) -> int:
    return DRAW_AHEAD if flat_eval(use_fused) else 1


@functools.partial(jax.jit, static_argnums=1)
def _stacked(d, K: int):
    """(K * S, ...) leaves as (K, S, ...)."""
    return jax.tree_util.tree_map(lambda x: x.reshape((K, -1) + x.shape[1:]), d)


EVAL_BATCH = 4  # sets per validation call (the guard's start, pick, refined pick, one spare)


def fixed_batches(params, size: int = EVAL_BATCH):
    """params with (P, ...) leaves -> (P, list of params with (size, ...) leaves), the last
    padded with copies of the final set, so a jit over one batch compiles once for any P."""
    P = jax.tree_util.tree_leaves(params)[0].shape[0]
    return P, list(_padded_batches(params, size))


@functools.partial(jax.jit, static_argnums=1)
def _joined(parts, n: int):
    """The batches' leaves concatenated on axis 0, the first n kept (undoes _padded_batches)."""
    return jax.tree_util.tree_map(lambda *v: jnp.concatenate(v)[:n], *parts)


@functools.partial(jax.jit, static_argnums=1)
def _padded_batches(params, size: int):
    # one program per shape where the eager pad and slices compiled several small ones
    P = jax.tree_util.tree_leaves(params)[0].shape[0]
    n = -(-P // size) * size
    padded = jax.tree_util.tree_map(lambda v: jnp.concatenate([v, jnp.repeat(v[-1:], n - P, 0)]), params)
    return tuple(jax.tree_util.tree_map(lambda v: v[i:i + size], padded) for i in range(0, n, size))


# Scorers shared by the stages of one run. Every stage used to build its closures anew, so jit
# traced each program again even where the compilation cache then read its compile back: a
# DRSMC pipeline traced the law's closed-loop scorer three times (the ESO stage's guard, the law
# stage, the fine-tune), 4-9 s each on the 2-core CPU. Inside `shared_scorers()` a law stage
# with the same arm, controller, actuator and scoring settings reuses the first one's functions,
# and jit its traces. Scoped, not global: a test that changes a module's setting between two
# builds gets its own trace.
_SHARED = {"depth": 0, "items": {}}
_SHARED_LOCK = threading.RLock()


@contextlib.contextmanager
def shared_scorers():
    """Within this block (and in threads started within it), stages built with equal scoring
    inputs share their scoring functions, so each program is traced once."""
    with _SHARED_LOCK:
        _SHARED["depth"] += 1
    try:
        yield
    finally:
        with _SHARED_LOCK:
            _SHARED["depth"] -= 1
            if _SHARED["depth"] == 0:
                _SHARED["items"].clear()


def _shared(key: tuple, anchors: tuple, build: Callable):
    """build(), or inside shared_scorers() the value built for `key` before. `key` may hold
    ids of `anchors`: the entry keeps them alive and is used only while they are the same
    objects."""
    with _SHARED_LOCK:
        if _SHARED["depth"] == 0:
            return build()
        hit = _SHARED["items"].get(key)
        if hit is not None and len(hit[0]) == len(anchors) and all(a is b for a, b in zip(hit[0], anchors)):
            return hit[1]
        value = build()  # under the lock: two threads building one stage get one set of functions
        _SHARED["items"][key] = (anchors, value)
        return value


def _scorers(draw, score, feasible, base, space: ga.Space, settings: TuneSettings, sharding, train_score=None,
             jit_draw: bool = True, paired=None):
    """fitness(genes, key) on n_scenarios drawn from key (inf where `feasible` says no),
    and evaluate(params) on the fixed validation draw: the plain closed-loop score,
    so a guard compares what the robot does. The draw runs in its own jit (or, with
    jit_draw=False, jits its own parts), apart from the candidates, so sharding the
    population cannot change how it is computed. paired(pp, dd) -> (B, nj), the score of
    set i on draw i (inf where diverged), given on the kernel path (FLAT_EVAL): then both
    run through one compiled program of the fitness's size."""
    flat = paired is not None and train_score is None
    anchors = (draw, score, feasible, train_score, paired, sharding)
    key = ("scorers", *map(id, anchors), flat, jit_draw, settings.eval_chunk, settings.n_scenarios,
           settings.n_val_scenarios, settings.ga.population)
    build = (lambda: _paired_programs(paired, feasible, settings, sharding)) if flat else \
        (lambda: _programs(score, feasible, train_score, settings, sharding))
    progs = _shared(key, anchors, lambda: dict(build(), **_draws(draw, settings, jit_draw)))
    common = _scorer_parts(progs, base, space, settings, sharding)
    if flat:
        return _paired_scorers(common, progs, settings)
    draw_train, draw_val, decode, base_arrays, val_key = common
    score_cands, score_params = progs["score_cands"], progs["score_params"]

    def fitness_on(genes, d):
        return score_cands(decode(genes, base_arrays), (d, base_arrays))

    def evaluate(params, key=val_key):
        # fixed-size batches: selection, the progress bar and the guard score 1, 2, 3 or 25
        # sets, and each new count recompiled the validation rollout (~23 s on a 2-core CPU,
        # against ~0.02 s to run one set)
        P, batches = fixed_batches(params)
        d = draw_val(key)
        return _joined([score_params(b, d) for b in batches], P)

    return _with_draw(fitness_on, draw_train), evaluate, fitness_on


def _with_draw(fitness_on, draw_train):
    """fitness(genes, key): fitness_on on the key's training draw."""
    def fitness(genes, key):
        return fitness_on(genes, draw_train(key))
    return fitness


def _programs(score, feasible, train_score, settings, sharding) -> dict:
    """_scorers' compiled programs: the GA's fitness over candidates, the validation's over sets."""
    # the GA's fitness, (params, draws, base) -> (P, nj); the validation draws always take `score`
    train = train_score or (lambda params, d, b: score(params, d))

    def masked(params, db):
        d, b = db
        J = train(params, d, b)
        ok = feasible(params)
        return J if ok is None else jnp.where(ok, J, jnp.inf)

    return {"score_cands": distribute(chunked(masked, settings.eval_chunk), sharding),
            "score_params": jax.jit(score)}


def _draws(draw, settings, jit_draw) -> dict:
    wrap = jax.jit if jit_draw else (lambda f: f)
    return {"draw_train": wrap(lambda key: draw(key, settings.n_scenarios)),
            "draw_val": wrap(lambda key: draw(key, settings.n_val_scenarios))}


def _scorer_parts(progs, base, space, settings, sharding):
    """What both scorers share: the training and validation draws, the decode, the base gains
    as arrays and the validation key."""
    draw_train, draw_val = progs["draw_train"], progs["draw_val"]
    # The genes are decoded in a small program of their own, and the base gains are an argument,
    # not constants: the scoring program is then the same for every stage of a controller that
    # tunes other fields (law, fine-tune), for every restart and every seed, and the compilation
    # cache reads it back instead of compiling it again (drsmc_jax/compile_cache.py).
    decode = jax.jit(lambda genes, b: assemble(b, space, space.decode(genes)),
                     **({} if sharding is None else {"out_shardings": sharding}))
    base_arrays = jax.tree_util.tree_map(jnp.asarray, base)
    val_key = jax.random.fold_in(jax.random.PRNGKey(settings.seed), 10 ** 6)
    return draw_train, draw_val, decode, base_arrays, val_key


def _paired_programs(paired, feasible, settings, sharding) -> dict:
    S = settings.n_scenarios

    @jax.jit
    def train_score(params, J):
        J = J.reshape((-1, S) + J.shape[1:]).mean(1)
        ok = feasible(params)
        return J if ok is None else jnp.where(ok, J, jnp.inf)

    # merge.Merged: inside merge.merging() (seed batching) the searches of runs in threads share launches
    run = merge.Merged(distribute(chunked(paired, max(settings.eval_chunk, 0) * S, paired=True), sharding, paired=True))
    return {"run": run,
            "cross": jax.jit(fused.cross), "train_score": train_score}


def _paired_scorers(common, progs, settings):
    """_scorers with one compiled program for the fitness and the validation: paired
    batches of P * n_scenarios rollouts (P the population), the validation's pairs padded
    to whole batches. The scores equal _scorers' (tests/test_fused.py)."""
    draw_train, draw_val, decode, base_arrays, val_key = common
    n_batch = settings.ga.population * settings.n_scenarios
    run, cross, train_score = (progs[k] for k in ("run", "cross", "train_score"))

    def fitness_on(genes, d):
        params = decode(genes, base_arrays)
        return train_score(params, run(*cross(params, d)))

    def evaluate(params, key=val_key):
        d = draw_val(key)
        P = jax.tree_util.tree_leaves(params)[0].shape[0]
        n_val = jax.tree_util.tree_leaves(d)[0].shape[0]
        parts = [run(*b) for b in _padded_batches(cross(params, d), n_batch)]  # whole batches of the fitness's size
        return _val_mean(jnp.concatenate(parts), P, n_val)

    return _with_draw(fitness_on, draw_train), evaluate, fitness_on


@functools.partial(jax.jit, static_argnums=(1, 2))
def _val_mean(J, P: int, n_val: int):
    return jnp.mean(J[:P * n_val].reshape((P, n_val) + J.shape[1:]), axis=1)


# ---------------------------------------------------------------- stages
class Stage(NamedTuple):
    name: str
    space: ga.Space
    base: object  # controller params the tuned fields go into
    fitness: Callable  # (genes (P,nj,d), key) -> (P, nj), inf where infeasible/diverged
    evaluate: Callable  # (params with (P,nj) leaves, key) -> (P, nj) on n_val fixed scenarios
    loss: Callable  # (genes (nj,d), scenarios) -> (nj,) differentiable J per joint (smooth surrogates)
    sample: Callable  # key -> scenarios for refinement
    feasible: Callable = lambda params: None  # params -> (P, nj) bool, or None (no constraint)
    # Where a generation's training draw is a closed-loop run of its own (the ESO stage's
    # excitation), the search may draw many generations' at once (draw_ahead: keys (K, 2) ->
    # the K draws stacked) and score each (fitness_on: (genes, draw) -> what fitness gives for
    # that draw's key). None: fitness(genes, key) alone.
    fitness_on: Callable | None = None
    draw_ahead: Callable | None = None


def _excitation(arm, p, sensor, horizon, unroll: int, use_fused: bool = False):
    """The ESO stage's excitation: the arm under PID gains p, recorded; (params, scenarios) -> trace."""
    pid = controllers.make("pid", arm)
    rec = ("q", "dq", "q_meas", "tau")
    if use_fused:
        frun = fused.make_batched(arm, pid, horizon, sensor=sensor, record=rec)

        def run(params, sc):
            S = sc.q0.shape[0]
            out = frun(jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (S,) + x.shape), params), sc)
            return fused.as_trace(out)

        return run
    run = make_rollout(arm, pid, horizon, sensor=sensor, record=rec, unroll=unroll)
    return jax.vmap(run, in_axes=(None, 0))


def eso_stage(arm, cfg: dict, controller: str, settings: TuneSettings, base=None, sharding=None) -> Stage:
    """Tune (beta1, beta2, beta3[, b0]) of `controller`'s ESO under J (Eq. 25)."""
    if controller not in HAS_ESO:
        raise ConfigError(f"controller {controller!r} has no ESO to tune (use ladrc or drsmc)")
    ctrl = controllers.make(controller, arm)
    base = default_gains(cfg, ctrl, arm.nj, arm) if base is None else base
    space = space_for(cfg, f"eso_{controller}", ctrl.params_type, arm.nj)
    use_fused = fused.chosen(settings.loop, arm)
    q0 = q0_from_config(cfg, arm)
    sensor = sensor_from_config(cfg)
    pid_p = default_gains(cfg, controllers.make("pid", arm), arm.nj, arm)  # the excitation's PID
    ahead = draw_ahead_block(use_fused)
    # Inside shared_scorers() the tuning seeds' ESO stages share these functions, so their
    # programs are traced once and, under merge.merging(), their searches share launches.
    key = ("eso", id(arm), controller, tuple(np.ravel(q0).tolist()), sensor,
           repr(jax.tree_util.tree_map(lambda x: np.asarray(x).tolist(), pid_p)), repr(settings.eso_w),
           repr(settings.train), settings.horizon_s, settings.loop, settings.unroll, settings.n_scenarios,
           settings.eso_floor(controller), use_fused, ahead)
    data, data_ahead, score, feasible, paired, replay = _shared(key, (arm,), lambda: _eso_scoring(
        arm, controller, settings, use_fused, q0, sensor, pid_p, ahead))
    fitness, evaluate, fitness_on = _scorers(data, score, feasible, base, space, settings, sharding, jit_draw=False,
                                             paired=paired if flat_eval(use_fused) else None)

    def loss(g, d):
        p = assemble(base, space, space.decode(g))
        return jnp.mean(jax.vmap(lambda dd: replay(p, dd))(d), axis=0)

    return Stage("eso", space, base, fitness, evaluate, loss,
                 lambda key: data(key, settings.refine_scenarios), jax.jit(feasible),  # one program, eager
                 fitness_on=fitness_on if ahead > 1 else None, draw_ahead=data_ahead if ahead > 1 else None)


def _eso_scoring(arm, controller, settings, use_fused, q0, sensor, pid_p, ahead):
    """The ESO stage's scoring functions: (data, data_ahead, score, feasible, paired, replay)."""
    horizon = int(round(settings.horizon_s / arm.dt))
    excite = _excitation(arm, pid_p, sensor, horizon, settings.unroll, use_fused)
    dt = arm.dt
    w = settings.eso_w
    nom = make_nominal(arm)
    b0_model = 1.0 / jnp.diag(nom.mass_matrix(jnp.asarray(q0)))

    def excited(sc):
        tr = excite(pid_p, sc)
        u = tr.tau
        if controller == "drsmc":  # ESO input D0^-1 (u - C0 dq - G0) (Remark 2)
            def a_nom(y, dq, uu):
                D, h = nom.dynamics(y, dq)
                return spd_solve(D, uu - h)
            acc = jax.vmap(jax.vmap(a_nom))(tr.q_meas, tr.dq, u)
        else:
            acc = None
        return dict(y=tr.q_meas, q=tr.q, dq=tr.dq, u=u, acc=acc, diverged=tr.diverged)

    # The excitation runs n_scenarios rollouts a call, so the training draw and the larger
    # validation draw (in chunks, the last padded) share one compiled rollout: on a GPU each
    # such program is a Pallas compile of 9 s or more (BENCHMARKS.md).
    S_run = settings.n_scenarios
    sample = jax.jit(lambda key, S: sample_scenarios(key, S, arm, q0, settings.train, settings.horizon_s),
                     static_argnums=1)
    excite_chunk = jax.jit(excited)
    # On a GPU the excitation of one generation's few scenarios costs a kernel's latency, about
    # what a few hundred cost: the search then draws DRAW_AHEAD generations in one run (`ahead`),
    # and every other draw (validation, refinement) goes in chunks of that size, one compiled program.
    chunk = S_run * ahead

    def data(key, S):
        sc = sample(key, S)
        if S == chunk:  # the training draw, every generation (without draws ahead)
            return excite_chunk(sc)
        parts = [excite_chunk(c) for c in _padded_batches(sc, chunk)]
        return _joined(parts, S)

    @jax.jit
    def _sample_many(keys):
        sc = jax.vmap(lambda k: sample_scenarios(k, S_run, arm, q0, settings.train, settings.horizon_s))(keys)
        return jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), sc)

    def data_ahead(keys):
        """The training draws of keys (K, 2) stacked (K, S_run, ...): each equals data(key, S_run)."""
        K = keys.shape[0]
        parts = [excite_chunk(c) for c in _padded_batches(_sample_many(keys), chunk)]
        return _stacked(_joined(parts, K * S_run), K)

    def replay_parts(p, d):
        """(fixed, carry0, xs) of ESO params p ((nj,) leaves) on one excitation trace d."""
        b0 = p.law.b0 if controller == "ladrc" else b0_model
        v = d["u"] if controller == "ladrc" else d["acc"]
        v_prev = jnp.concatenate([jnp.zeros_like(v[:1]), v[:-1]])  # the input held over the last period
        z0 = jnp.zeros(arm.nj, d["y"].dtype)
        return b0, (eso_lib.eso_init(p.eso, d["y"][0], dt), z0, z0), (d["y"], d["q"], d["dq"], d["u"], v_prev)

    def replay_step(b0, carry, x, k):
        s, j1, j2 = carry
        y, q, dq, u, v_prev = x
        b0u_prev = jnp.where(k > 0, b0 * v_prev if controller == "ladrc" else v_prev, 0.0)
        s = eso_lib.eso_update(s, b0u_prev, y)
        z = s.z
        t = k * dt
        j1 = j1 + (w.l01 * t * jnp.abs(z[:, 0] - q) + w.l02 * t * jnp.abs(z[:, 1] - dq))
        a, b = u, w.l03 * b0 * z[:, 2]
        j2 = jnp.maximum(j2, (a * a + b * b) / (jnp.abs(a * b) + w.j2_eps ** 2))
        return (s, j1, j2), None

    def replay_J(carry, T):
        _, j1, j2 = carry
        J = w.l1 * j1 * dt / (T * dt) + w.l2 * j2
        return jnp.where(jnp.isfinite(J), J, jnp.inf)

    def replay(p, d):
        """J (nj,) of ESO params p ((nj,) leaves) on one excitation trace d."""
        fixed, c0, xs = replay_parts(p, d)
        T = d["y"].shape[0]
        c, _ = jax.lax.scan(lambda c, xk: replay_step(fixed, c, xk[0], xk[1]), c0, (xs, jnp.arange(T)),
                            unroll=settings.unroll)
        return replay_J(c, T)

    def replay_paired(pp, dd):
        """J (B, nj) of candidate i on trace i, for a paired batch, as one fused scan."""
        fixed, c0, xs = jax.vmap(replay_parts)(pp, dd)
        T = dd["y"].shape[1]
        c, _ = fused.scan(replay_step, fixed, c0, jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), xs), T)
        return jax.vmap(lambda cc: replay_J(cc, T))(c)

    def score(params, d):
        """params (P, nj) leaves; d batched over S -> (P, nj)."""
        if use_fused:  # every candidate x trace pair in one fused scan (one kernel on a GPU)
            J = fused.crossed(replay_paired)(params, d)
        else:
            J = jax.vmap(lambda p: jax.vmap(lambda dd: replay(p, dd))(d))(params)  # (P, S, nj)
        return jnp.where(d["diverged"][None, :, None], jnp.inf, J).mean(1)

    def feasible(params):
        return _feasible(params, None, 0.0, settings.eso_floor(controller))  # no law: no boundary layer

    def paired(pp, dd):
        return jnp.where(dd["diverged"][:, None], jnp.inf, replay_paired(pp, dd))

    return data, data_ahead, score, feasible, paired, replay


def without_observer(cfg: dict, table: str, params_type) -> dict:
    """[tune.bounds.<table>] less the observer's fields (tune.law_observer = "hold"): the law
    stage then runs the observer it starts from, as Sec. 3.1 orders the stages."""
    b = cfg["tune"]["bounds"].get(table) or {}
    leaves = set(cbase.leaf_names(params_type))
    return {k: v for k, v in b.items() if k not in leaves or cbase.part_of(params_type, k) != "eso"}


def _law_scoring(arm, ctrl, horizon, q0, sensor, red, use_fused, actuator, settings, floor):
    """The law stage's scoring functions: (sample, score, relative, feasible, paired)."""
    if use_fused:  # one kernel per batch on a GPU (drsmc_jax/fused.py)
        frun = fused.make_batched(arm, ctrl, horizon, sensor=sensor, reducer=red, actuator=actuator)
        batched = fused.crossed(frun)
    else:
        run = make_rollout(arm, ctrl, horizon, sensor=sensor, reducer=red, actuator=actuator, unroll=settings.unroll)
        # many candidates x scenarios: vmap over scenarios inside, candidates outside
        batched = jax.vmap(jax.vmap(run, in_axes=(None, 0)), in_axes=(0, None))

    def scored(out):  # J_e, inf where diverged or not finite
        (J, _), div = out
        return jnp.where(div[..., None] | ~jnp.isfinite(J), jnp.inf, J)

    def per_draw(params, sc):
        return scored(batched(params, sc))  # (P, S, nj)

    def score(params, sc):
        return per_draw(params, sc).mean(1)

    def relative(params, sc, b):
        # departure from Eq. 26 (tune.law_train_score = "relative"): each draw's J_e over the start's
        # on the same draw, so no single hard draw carries the mean (results/tuning_seeds/notes.md)
        r = per_draw(params, sc) / per_draw(jax.tree_util.tree_map(lambda v: v[None], b), sc)
        return jnp.where(jnp.isnan(r), jnp.inf, r).mean(1)

    def feasible(params):
        return _feasible(params, arm.dt, settings.bl_gain_max, floor)

    def sample(key, S):
        return sample_scenarios(key, S, arm, q0, settings.train, settings.horizon_s)

    def paired(pp, ss):
        return scored(frun(pp, ss))  # (B, nj)

    return sample, score, relative, feasible, paired


def law_stage(arm, cfg: dict, controller: str, settings: TuneSettings, base=None, table: str | None = None,
              smooth: bool = False, actuator=None, sharding=None, surrogate: bool = True,
              bounds: dict | None = None) -> Stage:
    """Tune `controller`'s law parameters (or the fields of [tune.bounds.<table>], or of
    `bounds`) under J_e,
    with `actuator` (default ideal; e.g. the learned actuation network) in the loop.
    `loss` (built with smooth or refine_steps > 0) runs the smooth surrogate law, or with
    surrogate=False the law as it runs (for gradient diagnostics)."""
    ctrl = controllers.make(controller, arm)
    base = default_gains(cfg, ctrl, arm.nj, arm) if base is None else base
    if bounds is None and settings.holds_observer(controller, actuator):
        bounds = without_observer(cfg, table or controller, ctrl.params_type)
    space = space_for(cfg, table or controller, ctrl.params_type, arm.nj, bounds)
    horizon = int(round(settings.horizon_s / arm.dt))
    q0 = q0_from_config(cfg, arm)
    sensor = sensor_from_config(cfg)
    red = objectives.law_reducer(arm.dt, horizon, settings.law_w, u_scale=np.asarray(arm.rated_torque))
    use_fused = fused.chosen(settings.loop, arm, actuator)
    # The observer floor guards tuning on the ideal plant, where J_e's effort term would trade the
    # observer for a quieter torque; with an actuator model in the loop its delay prices a fast
    # observer itself (measured on the twin: with the floor the network-tuned DRSMC kept its
    # 300 rad/s defaults and overshot 3.1 %, without it 0.47 %), so there the floor is off. There
    # DRSMC's tune.law_observer = "auto" holds the observer in this stage; the fine-tune searches it.
    floor = settings.eso_floor(controller) if actuator is None else 0.0
    key = ("law", id(arm), controller, id(actuator), tuple(np.ravel(q0).tolist()), sensor,
           repr(settings.law_w), repr(settings.train), settings.horizon_s, settings.loop, settings.unroll,
           settings.bl_gain_max, floor, use_fused)
    sample, score, relative, feasible, paired = _shared(key, (arm, actuator), lambda: _law_scoring(
        arm, ctrl, horizon, q0, sensor, red, use_fused, actuator, settings, floor))
    fitness, evaluate, _ = _scorers(sample, score, feasible, base, space, settings, sharding,
                                 relative if settings.law_train_score == "relative" else None,
                                 paired=paired if flat_eval(use_fused) else None)

    # gradient refinement: smooth surrogates, checkpointed scan
    if smooth or settings.refine_steps > 0:
        kw = {} if controller == "pid" or not surrogate else {"td_eps": settings.refine_td_eps}
        if controller in ("smc", "drsmc") and surrogate:
            kw["switch_mode"] = "tanh"
        sctrl = controllers.make(controller, arm, **kw)
        srun = jax.vmap(make_rollout(arm, sctrl, horizon, sensor=sensor, reducer=red, checkpoint=True,
                                     actuator=actuator, unroll=settings.unroll), in_axes=(None, 0))
    else:
        srun = None

    def loss(g, sc):
        p = assemble(base, space, space.decode(g))
        if "phi" in cbase.leaf_names(type(p)) and surrogate:  # the tanh surrogate needs a boundary layer
            p = cbase.replace(p, phi=jnp.maximum(p.law.phi, settings.refine_phi_min))
        (J, _), _ = srun(p, sc)
        return jnp.mean(J, axis=0)

    return Stage("law", space, base, fitness, evaluate, loss,
                 lambda key: sample(key, settings.refine_scenarios), jax.jit(feasible))  # one program, eager


# ---------------------------------------------------------------- GA driver

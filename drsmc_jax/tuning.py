"""Learning-based tuning (Sec. 3.1): the ESO stage under J (Eq. 25), the law
stage under J_e (Eqs. 26-27), GA with checkpoint/resume, gradient refinement.

ESO stage. By the separation principle the observer is tuned on the response
of the arm under a simple excitation controller (PID): the excitation
rollouts are simulated once per generation, and every ESO candidate replays
them (measured angle and torque in, true states to score against). No plant
simulation per candidate.

Law stage. Every candidate is simulated in closed loop on `n_scenarios`
training scenarios (amplitude, form, disturbance and noise seed), redrawn
every generation; J_e is accumulated inside the scan.

Every generation uses key fold_in(seed, g) for both its scenarios and its GA
operators, so a run resumed from a checkpoint repeats an uninterrupted run.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import pathlib
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from drsmc_jax import controllers, eso as eso_lib, ga, objectives, optim, signals
from drsmc_jax.config import ConfigError, q0_from_config, sensor_from_config
from drsmc_jax.io_util import clear_stale_temps, save_npz_atomic
from drsmc_jax.loop import Scenario, make_rollout
from drsmc_jax.linalg import spd_solve
from drsmc_jax.nominal import make_nominal

ESO_FIELDS = ("beta1", "beta2", "beta3")
INIT_KEY = 2 ** 31 - 1  # fold_in index of the initial population (generations use 0..G-1)


# ---------------------------------------------------------------- scenarios
class TrainDist(NamedTuple):
    amp_deg: tuple = (10.0, 25.0)
    freq: tuple = (0.25, 0.5)
    forms: tuple = ("square", "smooth_step", "sine", "triangle")
    dist_prob: float = 0.5
    dist_frac_max: float = 0.1
    dist_freq: tuple = (0.0, 4.0)


def sample_scenarios(key, S: int, arm, q0, td: TrainDist, horizon_s: float) -> Scenario:
    """S training scenarios: varied references (end of Sec. 3.1), Eq. 29 disturbances
    on a random subset (random level up to dist_frac_max of rated torque, frequency,
    start), and fresh sensor-noise keys."""
    kr, kd1, kd2, kd3, kd4, kn = jax.random.split(key, 6)
    nj = arm.nj
    dtype = jnp.zeros(0).dtype
    ref = signals.random_references(kr, S, nj, td.amp_deg, td.freq, td.forms)
    ref = ref._replace(offset=ref.offset + jnp.asarray(q0, dtype))
    on = jax.random.bernoulli(kd1, td.dist_prob, (S, 1))
    frac = jax.random.uniform(kd2, (S, nj), dtype, 0.0, td.dist_frac_max)
    tq = jnp.where(on, frac, 0.0) * jnp.asarray(arm.rated_torque, dtype)
    fr = jax.random.uniform(kd3, (S, 1), dtype, *td.dist_freq) * jnp.ones((S, nj), dtype)
    t1 = jax.random.uniform(kd4, (S,), dtype, 0.2 * horizon_s, 0.6 * horizon_s)
    z1 = jnp.zeros((S, nj, 1), dtype)
    dist = signals.Disturbance(tq=tq, freq=fr, t1=t1, const=jnp.zeros((S, nj), dtype),
                               ms_amp=z1, ms_freq=z1, ms_phase=z1)
    return Scenario(ref, dist, jax.random.split(kn, S), jnp.broadcast_to(jnp.asarray(q0, dtype), (S, nj)))


# ---------------------------------------------------------------- settings
@dataclasses.dataclass(frozen=True)
class TuneSettings:
    seed: int
    ga: ga.GAConfig
    n_scenarios: int
    n_val_scenarios: int
    horizon_s: float
    checkpoint_every: int
    refine_steps: int
    refine_lr: float
    refine_scenarios: int
    refine_td_eps: float
    refine_phi_min: float
    eval_chunk: int  # candidates per vectorised chunk (0: the whole local population)
    train: TrainDist
    eso_w: objectives.ESOWeights
    law_w: objectives.LawWeights
    unroll: int = 1  # lax.scan unroll of the rollouts (steps per loop iteration)
    bl_gain_max: float = 0.5  # bound of dt (k + xi / phi) for sliding-mode candidates (0: none)
    eso_dist_bw_min: tuple = ()  # ((controller, floor of the observer's beta3 / beta2 [rad/s]), ...)
    optimizer: str = "ga"  # population optimiser: "ga" (the paper's) or "cma" (CMA-ES, drsmc_jax.optim)
    cma_std: float = 0.2  # CMA-ES initial step size in gene units

    def eso_floor(self, controller: str) -> float:
        """The observer floor of `controller` (beta3 / beta2, rad/s; 0: none)."""
        return dict(self.eso_dist_bw_min).get(controller, 0.0)


def settings_from_config(cfg: dict) -> TuneSettings:
    t = cfg["tune"]
    try:
        gcfg = ga.GAConfig(population=int(t["population"]), islands=int(t["islands"]), elite=int(t["elite"]),
                           crossover_fraction=float(t["crossover_fraction"]),
                           migration_fraction=float(t["migration_fraction"]),
                           migration_interval=int(t["migration_interval"]), tournament=int(t["tournament"]),
                           mutation_scale=float(t["mutation_scale"]), mutation_shrink=float(t["mutation_shrink"]),
                           generations=int(t["generations"]))
        ga.check_config(gcfg)
        tr = t["train"]
        train = TrainDist(tuple(tr["amp_deg"]), tuple(tr["freq"]), tuple(tr["forms"]), float(tr["dist_prob"]),
                          float(tr["dist_frac_max"]), tuple(tr["dist_freq"]))
        for f in train.forms:
            if f not in signals.FORMS:
                raise ValueError(f"tune.train.forms: unknown form {f!r}; choose from {sorted(signals.FORMS)}")
        s = TuneSettings(
            seed=int(t["seed"]), ga=gcfg, n_scenarios=int(t["n_scenarios"]), n_val_scenarios=int(t["n_val_scenarios"]),
            horizon_s=float(t["horizon_s"]), checkpoint_every=int(t["checkpoint_every"]),
            refine_steps=int(t["refine_steps"]), refine_lr=float(t["refine_lr"]),
            refine_scenarios=int(t["refine_scenarios"]), refine_td_eps=float(t["refine_td_eps"]),
            refine_phi_min=float(t["refine_phi_min"]), eval_chunk=int(t["eval_chunk"]), train=train,
            eso_w=objectives.ESOWeights(**{k: float(v) for k, v in t["eso_weights"].items()}),
            law_w=objectives.LawWeights(**{k: (str(v) if k == "errors" else float(v))
                                           for k, v in t["law_weights"].items()}),
            unroll=int(t.get("unroll", 1)), bl_gain_max=float(t.get("bl_gain_max", 0.5)),
            eso_dist_bw_min=tuple((str(k), float(v)) for k, v in t.get("eso_dist_bw_min", {}).items()),
            optimizer=str(t.get("optimizer", "ga")), cma_std=float(t.get("cma_std", 0.2)))
        objectives.check_errors(s.law_w)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config [tune]: {exc}") from exc
    if s.n_scenarios < 1 or s.n_val_scenarios < 1 or s.horizon_s <= 0 or s.unroll < 1:
        raise ConfigError("config [tune]: n_scenarios, n_val_scenarios, unroll >= 1 and horizon_s > 0 required")
    if s.optimizer not in optim.OPTIMIZERS:
        raise ConfigError(f"config field 'tune.optimizer' must be one of {list(optim.OPTIMIZERS)}, "
                          f"got {s.optimizer!r}")
    if not 0 < s.cma_std <= 1:
        raise ConfigError(f"config field 'tune.cma_std' must be in (0, 1] (gene units), got {s.cma_std}")
    if s.bl_gain_max < 0:
        raise ConfigError(f"config field 'tune.bl_gain_max' must be >= 0, got {s.bl_gain_max}")
    for k, v in s.eso_dist_bw_min:
        if k not in ("ladrc", "drsmc") or v < 0:
            raise ConfigError(f"config field 'tune.eso_dist_bw_min.{k}' must name a law with an ESO "
                              f"(ladrc, drsmc) and be >= 0, got {v}")
    return s


def space_for(cfg: dict, table: str, params_type, nj: int) -> ga.Space:
    bounds = cfg["tune"]["bounds"].get(table)
    if not bounds:
        raise ConfigError(f"config has no [tune.bounds.{table}] table")
    unknown = sorted(set(bounds) - set(params_type._fields))
    if unknown:
        raise ConfigError(f"config [tune.bounds.{table}]: {unknown} are not parameters of "
                          f"{params_type.__name__} ({list(params_type._fields)})")
    try:
        return ga.make_space(bounds, nj)
    except ValueError as exc:
        raise ConfigError(f"config [tune.bounds.{table}]: {exc}") from exc


def assemble(base, space: ga.Space, values):
    """base params ((nj,) leaves) with the tuned fields replaced by values (..., nj, d)."""
    lead = values.shape[:-2]
    out = {}
    for f in base._fields:
        if f in space.names:
            out[f] = values[..., space.names.index(f)]
        else:
            v = jnp.asarray(getattr(base, f))
            out[f] = jnp.broadcast_to(v, lead + v.shape)
    return type(base)(**out)


def encode(space: ga.Space, params):
    """The genes (nj, d) of params' searched fields, in the space's [0, 1] units
    (the inverse of `assemble` with space.decode)."""
    return space.encode(np.stack([np.asarray(getattr(params, n)) for n in space.names], -1))


def stage_params(stage, genes):
    """The stage's base params with genes ((..., nj, d), gene units) in the searched fields."""
    return assemble(stage.base, stage.space, stage.space.decode(jnp.asarray(genes)))


def boundary_layer_gain(params, dt: float):
    """dt (k + xi / phi): the per-step contraction of s inside a sliding-mode law's
    boundary layer (inf for an exact sgn, phi = 0)."""
    phi = jnp.asarray(params.phi)
    return jnp.where(phi > 0, dt * (params.k + params.xi / jnp.where(phi > 0, phi, 1.0)), jnp.inf)


def _feasible(params, dt: float | None = None, bl_gain_max: float = 0.0, eso_dist_bw_min: float = 0.0):
    """Per-joint feasibility: Remark 1 where the params hold ESO gains, with the observer's
    disturbance bandwidth beta3 / beta2 at least eso_dist_bw_min, and for the sliding-mode
    laws a boundary-layer gain within bl_gain_max (when dt is given)."""
    ok = None
    if all(hasattr(params, f) for f in ESO_FIELDS):
        ep = eso_lib.ESOParams(*(getattr(params, f) for f in ESO_FIELDS))
        ok = eso_lib.is_stable(ep)
        if eso_dist_bw_min > 0:
            # float32 slack: the bandwidth-form defaults sit exactly on the 100 rad/s floor
            ok = ok & (eso_lib.disturbance_bandwidth(ep) >= eso_dist_bw_min * (1 - 1e-5))
    if dt is not None and bl_gain_max > 0 and all(hasattr(params, f) for f in ("k", "xi", "phi")):
        bl = boundary_layer_gain(params, dt) <= bl_gain_max
        ok = bl if ok is None else ok & bl
    return ok


def chunked(score_fn, chunk: int):
    """score_fn(genes (n, nj, d), data) -> (n, nj), applied in lax.map over chunks of
    `chunk` candidates (0: all at once), which bounds memory for big populations."""
    def run(genes, data):
        n = genes.shape[0]
        c = n if chunk <= 0 else min(chunk, n)
        if n % c:
            raise ValueError(f"{n} candidates per device do not split into chunks of {c} (tune.eval_chunk)")
        if chunk <= 0:
            return score_fn(genes, data)
        out = jax.lax.map(lambda g: score_fn(g, data), genes.reshape((n // c, c) + genes.shape[1:]))
        return out.reshape((n,) + out.shape[2:])
    return run


def distribute(score_fn, sharding):
    """Run score_fn(genes, data) on each device's slice of the population (shard_map);
    data is replicated. Without a sharding, plain jit."""
    if sharding is None:
        return jax.jit(score_fn)
    from jax.sharding import PartitionSpec as P
    f = jax.shard_map(score_fn, mesh=sharding.mesh, in_specs=(P("pop"), P()), out_specs=P("pop"),
                      check_vma=False)
    return jax.jit(f)


def _scorers(draw, score, feasible, base, space: ga.Space, settings: TuneSettings, sharding):
    """fitness(genes, key) on n_scenarios drawn from key (inf where `feasible` says no),
    and evaluate(params) on the fixed validation draw: the plain closed-loop score,
    so a guard compares what the robot does. The draw runs in its own jit, apart from
    the candidates, so sharding the population cannot change how it is computed."""
    draw_train = jax.jit(lambda key: draw(key, settings.n_scenarios))
    draw_val = jax.jit(lambda key: draw(key, settings.n_val_scenarios))

    def masked(params, d):
        J = score(params, d)
        ok = feasible(params)
        return J if ok is None else jnp.where(ok, J, jnp.inf)

    score_genes = distribute(chunked(lambda genes, d: masked(assemble(base, space, space.decode(genes)), d),
                                     settings.eval_chunk), sharding)
    score_params = jax.jit(score)
    val_key = jax.random.fold_in(jax.random.PRNGKey(settings.seed), 10 ** 6)

    def fitness(genes, key):
        return score_genes(genes, draw_train(key))

    def evaluate(params, key=val_key):
        return score_params(params, draw_val(key))

    return fitness, evaluate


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


def _excitation(arm, cfg, horizon, unroll=1):
    pid = controllers.make("pid", arm)
    from drsmc_jax.config import default_gains
    p = default_gains(cfg, pid, arm.nj, arm)
    run = make_rollout(arm, pid, horizon, sensor=sensor_from_config(cfg), record=("q", "dq", "q_meas", "tau"),
                       unroll=unroll)
    return jax.vmap(run, in_axes=(None, 0)), p


def eso_stage(arm, cfg: dict, controller: str, settings: TuneSettings, base=None, sharding=None) -> Stage:
    """Tune (beta1, beta2, beta3[, b0]) of `controller`'s ESO under J (Eq. 25)."""
    if controller not in ("ladrc", "drsmc"):
        raise ConfigError(f"controller {controller!r} has no ESO to tune (use ladrc or drsmc)")
    ctrl = controllers.make(controller, arm)
    from drsmc_jax.config import default_gains
    base = default_gains(cfg, ctrl, arm.nj, arm) if base is None else base
    space = space_for(cfg, f"eso_{controller}", ctrl.params_type, arm.nj)
    horizon = int(round(settings.horizon_s / arm.dt))
    excite, pid_p = _excitation(arm, cfg, horizon, settings.unroll)
    q0 = q0_from_config(cfg, arm)
    dt = arm.dt
    w = settings.eso_w
    nom = make_nominal(arm)
    b0_model = 1.0 / jnp.diag(nom.mass_matrix(jnp.asarray(q0)))

    def data(key, S):
        sc = sample_scenarios(key, S, arm, q0, settings.train, settings.horizon_s)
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

    def replay(p, d):
        """J (nj,) of ESO params p ((nj,) leaves) on one excitation trace d."""
        ep = eso_lib.ESOParams(p.beta1, p.beta2, p.beta3)
        b0 = p.b0 if controller == "ladrc" else b0_model
        st = eso_lib.eso_init(ep, d["y"][0], dt)
        T = d["y"].shape[0]

        def body(carry, k):
            s, j1, j2 = carry
            b0u_prev = (b0 * d["u"][k - 1] if controller == "ladrc" else d["acc"][k - 1])
            b0u_prev = jnp.where(k > 0, b0u_prev, 0.0)
            s = eso_lib.eso_update(s, b0u_prev, d["y"][k])
            z = s.z
            t = k * dt
            j1 = j1 + (w.l01 * t * jnp.abs(z[:, 0] - d["q"][k]) + w.l02 * t * jnp.abs(z[:, 1] - d["dq"][k]))
            a, b = d["u"][k], w.l03 * b0 * z[:, 2]
            j2 = jnp.maximum(j2, (a * a + b * b) / (jnp.abs(a * b) + w.j2_eps ** 2))
            return (s, j1, j2), None

        z0 = jnp.zeros(arm.nj, d["y"].dtype)
        (s, j1, j2), _ = jax.lax.scan(body, (st, z0, z0), jnp.arange(T), unroll=settings.unroll)
        J = w.l1 * j1 * dt / (T * dt) + w.l2 * j2
        return jnp.where(jnp.isfinite(J), J, jnp.inf)

    def score(params, d):
        """params (P, nj) leaves; d batched over S -> (P, nj)."""
        J = jax.vmap(lambda p: jax.vmap(lambda dd: replay(p, dd))(d))(params)  # (P, S, nj)
        return jnp.where(d["diverged"][None, :, None], jnp.inf, J).mean(1)

    def feasible(params):
        return _feasible(params, eso_dist_bw_min=settings.eso_floor(controller))

    fitness, evaluate = _scorers(data, score, feasible, base, space, settings, sharding)

    def loss(g, d):
        p = assemble(base, space, space.decode(g))
        return jnp.mean(jax.vmap(lambda dd: replay(p, dd))(d), axis=0)

    return Stage("eso", space, base, fitness, evaluate, loss,
                 lambda key: data(key, settings.refine_scenarios), feasible)


def law_stage(arm, cfg: dict, controller: str, settings: TuneSettings, base=None, table: str | None = None,
              smooth: bool = False, actuator=None, sharding=None, surrogate: bool = True) -> Stage:
    """Tune `controller`'s law parameters (or the fields of [tune.bounds.<table>]) under J_e,
    with `actuator` (default ideal; e.g. the learned actuation network) in the loop.
    `loss` (built with smooth or refine_steps > 0) runs the smooth surrogate law, or with
    surrogate=False the law as it runs (for gradient diagnostics)."""
    from drsmc_jax.config import default_gains
    ctrl = controllers.make(controller, arm)
    base = default_gains(cfg, ctrl, arm.nj, arm) if base is None else base
    space = space_for(cfg, table or controller, ctrl.params_type, arm.nj)
    horizon = int(round(settings.horizon_s / arm.dt))
    q0 = q0_from_config(cfg, arm)
    sensor = sensor_from_config(cfg)
    red = objectives.law_reducer(arm.dt, horizon, settings.law_w, u_scale=np.asarray(arm.rated_torque))
    run = make_rollout(arm, ctrl, horizon, sensor=sensor, reducer=red, actuator=actuator, unroll=settings.unroll)
    # many candidates x scenarios: vmap over scenarios inside, candidates outside
    batched = jax.vmap(jax.vmap(run, in_axes=(None, 0)), in_axes=(0, None))

    def score(params, sc):
        (J, _), div = batched(params, sc)  # (P, S, nj), (P, S)
        return jnp.where(div[..., None] | ~jnp.isfinite(J), jnp.inf, J).mean(1)

    def feasible(params):
        return _feasible(params, arm.dt, settings.bl_gain_max, settings.eso_floor(controller))

    def sample(key, S):
        return sample_scenarios(key, S, arm, q0, settings.train, settings.horizon_s)

    fitness, evaluate = _scorers(sample, score, feasible, base, space, settings, sharding)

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
        if "phi" in p._fields and surrogate:  # the tanh surrogate needs a boundary layer
            p = p._replace(phi=jnp.maximum(p.phi, settings.refine_phi_min))
        (J, _), _ = srun(p, sc)
        return jnp.mean(J, axis=0)

    return Stage("law", space, base, fitness, evaluate, loss,
                 lambda key: sample(key, settings.refine_scenarios), feasible)


# ---------------------------------------------------------------- GA driver
class GAResult(NamedTuple):
    genes: np.ndarray  # (P, nj, d) final population
    fitness: np.ndarray  # (P, nj) its last training fitness
    history: np.ndarray  # (G, nj) best training fitness per generation
    hall: np.ndarray  # (G, nj, d) per joint, the genes of each generation's best
    generations_run: int
    seconds: float
    evals_per_s: float  # candidate evaluations (candidate x scenario) per second


def flatten(d, prefix: str = "") -> dict:
    """A nested dict as {dotted name: leaf}, e.g. {"tune.law_weights.l2": 10.0}."""
    out = {}
    for k, v in (d.items() if isinstance(d, dict) else ()):
        name = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(flatten(v, name))
        else:
            out[name] = v
    return out


def _run_identity(stage: Stage, settings: TuneSettings, extra: str, provenance: dict | None) -> dict:
    """Everything a checkpoint's genes depend on, flattened to dotted names."""
    ident = {"space.names": list(stage.space.names), "space.lo": np.asarray(stage.space.lo).tolist(),
             "space.hi": np.asarray(stage.space.hi).tolist(), "seed": settings.seed,
             "n_scenarios": settings.n_scenarios, "horizon_s": settings.horizon_s, "stage": extra}
    ident.update({f"ga.{k}": v for k, v in settings.ga._asdict().items()})
    ident["optimizer"] = settings.optimizer
    if settings.optimizer == "cma":
        ident["cma_std"] = settings.cma_std
    ident.update(flatten(provenance or {}))
    return json.loads(json.dumps(ident, sort_keys=True, default=str))


def _fingerprint(ident: dict) -> str:
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def _differences(old: dict, new: dict) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [f"{k}: {old.get(k, '(unset)')!r} -> {new.get(k, '(unset)')!r}" for k in keys if old.get(k) != new.get(k)]


def population_sharding(population: int, devices=None):
    """NamedSharding of the population axis over `devices` (default: all, across hosts
    after jax.distributed.initialize()), or None on one device. The population must
    divide evenly."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    devs = list(jax.devices() if devices is None else devices)
    if len(devs) <= 1:
        return None
    if population % len(devs):
        raise ValueError(f"population {population} does not divide over {len(devs)} devices")
    return NamedSharding(Mesh(np.array(devs), ("pop",)), PartitionSpec("pop"))


def run_search(stage: Stage, settings: TuneSettings, *, nj: int, seeds=(), ckpt: pathlib.Path | None = None,
               resume: bool = False, progress: bool = True, fingerprint_extra: str = "",
               stop_after: int | None = None, sharding=None, provenance: dict | None = None) -> GAResult:
    """Run settings.optimizer ("ga": the paper's GA, "cma": CMA-ES; drsmc_jax.optim) for
    settings.ga.generations, checkpointing its state every settings.checkpoint_every.

    With a stage built with `sharding` (see population_sharding), the population
    axis lives sharded over the devices and each device scores its slice. Scores
    agree with one device to round-off (~1e-10 relative in float64, and the GA
    makes the same choices); in float32 the max-type objectives can magnify
    1-ulp differences of XLA's per-device code to ~1%.
    `stop_after` ends the run early after that many generations (to test resume).
    `provenance`: whatever else the result depends on (config, start gains); a
    resume is refused when any of it, or the stage's own settings, differ, and the
    refusal names each difference."""
    c = settings.ga
    d = len(stage.space.names)
    base_key = jax.random.PRNGKey(settings.seed)
    ident = _run_identity(stage, settings, fingerprint_extra, provenance)
    fp = _fingerprint(ident)
    opt = optim.make(settings.optimizer, c, nj, d, settings.cma_std)
    start, history, hall = 0, [], []
    state = opt.init(jax.random.fold_in(base_key, INIT_KEY), seeds)
    if resume:
        if ckpt is not None:
            clear_stale_temps(ckpt)  # a write killed mid-way (SIGKILL) left one behind
        if ckpt is None or not ckpt.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at '{ckpt}'")
        z = np.load(ckpt)
        if str(z["fingerprint"]) != fp:
            old = json.loads(str(z["identity"])) if "identity" in z.files else {}
            diff = _differences(old, ident) if old else ["(an older checkpoint: it does not list its settings)"]
            raise ValueError(f"checkpoint '{ckpt}' was written by a run with different settings; refusing "
                             f"to resume. Differences: {'; '.join(diff[:8])}{' ...' if len(diff) > 8 else ''}")
        state = optim.restore(state, z)
        start, history, hall = int(z["generation"]), list(z["history"]), list(z["hall"])
    genes = state["genes"]
    if sharding is not None:
        genes = jax.device_put(genes, sharding)
    bar = None
    if progress:
        try:
            from tqdm.auto import tqdm
            bar = tqdm(total=c.generations, initial=start, desc=f"{opt.name.upper()} {stage.name}", unit="gen",
                       dynamic_ncols=True)
        except ImportError:  # pragma: no cover
            bar = None
    fit, val_best = None, None
    t_eval, n_eval = 0.0, 0
    t0 = time.perf_counter()
    g = start
    for g in range(start, c.generations):
        key = jax.random.fold_in(base_key, g)
        k_sc, k_ga = jax.random.split(key)
        te = time.perf_counter()
        fit = stage.fitness(genes, k_sc)
        best = np.asarray(jnp.min(jnp.where(jnp.isfinite(fit), fit, jnp.inf), axis=0))
        if g > start:  # the first call compiles
            t_eval += time.perf_counter() - te
            n_eval += c.population * settings.n_scenarios
        history.append(best)
        hall.append(np.asarray(ga.best_of(genes, fit)[0]))
        if g + 1 < c.generations:
            state = opt.tell(k_ga, state, fit, g)
            genes = state["genes"]
            if sharding is not None:
                genes = jax.device_put(genes, sharding)
        if bar is not None:
            # The training draw changes every generation, so its best jumps; the bar shows the
            # generation's best set on the fixed validation scenarios and the running best there.
            jv = np.asarray(stage.evaluate(stage_params(stage, jnp.asarray(hall[-1])[None])))[0]
            val_best = jv if val_best is None else np.minimum(val_best, jv)
            bar.set_postfix_str(f"validation {stage.name} J: this gen {_mean_or_inf(jv):.4g}, "
                                f"best so far {_mean_or_inf(val_best):.4g} (per joint "
                                f"{np.array2string(val_best, precision=3)})")
            bar.update(1)
        done = g + 1
        if ckpt is not None and (done % settings.checkpoint_every == 0 or done == c.generations):
            save_npz_atomic(ckpt, **{k: np.asarray(v) for k, v in optim.leaves(state).items()},
                            genes=np.asarray(genes), generation=done, history=np.asarray(history),
                            hall=np.asarray(hall), fingerprint=fp, last_fitness=np.asarray(fit),
                            identity=json.dumps(ident, sort_keys=True))
        if stop_after is not None and done >= stop_after:
            break
    if bar is not None:
        bar.close()
    if fit is None:  # resumed a finished run
        fit = jnp.asarray(np.load(ckpt)["last_fitness"])
    return GAResult(np.asarray(genes), np.asarray(fit), np.asarray(history), np.asarray(hall), len(history),
                    time.perf_counter() - t0, n_eval / t_eval if t_eval > 0 else float("nan"))


def _mean_or_inf(J) -> float:
    J = np.asarray(J, float)
    return float(np.mean(J)) if np.all(np.isfinite(J)) else float("inf")


def log_score(J) -> np.ndarray:
    """(m, nj) objectives -> (m,) sum over joints of log J (scale-free across joints);
    inf where any joint is non-finite or not positive."""
    J = np.asarray(J)
    return np.where(np.all(np.isfinite(J) & (J > 0), axis=-1), np.sum(np.log(np.maximum(J, 1e-300)), axis=-1),
                    np.inf)


def select(stage: Stage, result: GAResult, *, top: int = 8, hall: int = 16, start_genes=None):
    """The tuned genes (nj, d), chosen on the fixed validation scenarios.

    Candidates: the final population's `top` members per joint, the last `hall`
    generations' bests and the starting gains. Each joint's best is assembled
    into one set; because the joints are simulated together (a coupled arm),
    that set is scored again as a whole, beside every candidate as it stands.
    The pick is the lowest sum over joints of log J among the sets that are no
    worse than the start on any joint (the start itself qualifies), so a noisy
    training draw or an unlucky assembly never returns worse gains than the start.
    """
    f = np.where(np.isfinite(result.fitness), result.fitness, np.inf)
    order = np.argsort(f, axis=0)[:top]  # (top, nj) member indices per joint
    cand = [np.take_along_axis(result.genes, order[:, :, None], axis=0), result.hall[-hall:]]
    if start_genes is not None:
        cand.append(np.asarray(start_genes)[None])
    cand = np.concatenate(cand, axis=0)  # (m, nj, d)

    def score(genes, spare_last=False):
        params = stage_params(stage, genes)
        J = np.asarray(stage.evaluate(params))
        ok = stage.feasible(params)
        if ok is not None:
            ok = np.array(ok)
            if spare_last:  # the start is scored as it is, feasible or not
                ok[-1] = True
            J = np.where(ok, J, np.inf)
        return np.where(np.isfinite(J), J, np.inf)

    J = score(cand, spare_last=start_genes is not None)
    assembled = cand[np.argmin(J, axis=0), np.arange(cand.shape[1])]
    pool = np.concatenate([assembled[None], cand], axis=0)
    Jp = np.concatenate([score(assembled[None]), J], axis=0)  # (m + 1, nj)
    logsum = log_score(Jp)
    if start_genes is not None:
        no_worse = np.all(Jp <= Jp[-1] * (1 + 1e-9), axis=1)  # pool[-1] is the start
        logsum = np.where(no_worse, logsum, np.inf)
    return pool[int(np.argmin(logsum))]


def _stack(params_list):
    return jax.tree_util.tree_map(lambda *v: jnp.stack([jnp.asarray(x) for x in v]), *params_list)


class GuardResult(NamedTuple):
    params: object  # the gains to keep ((nj,) leaves)
    label: str  # which candidate they are
    J_start: np.ndarray  # (nj,) closed-loop J_e of the start on the validation scenarios
    J_kept: np.ndarray  # (nj,) the same for the kept gains
    table: dict  # label -> (nj,) J_e of every candidate scored


def guard(evaluate, start, candidates: dict, mix_fields=None) -> GuardResult:
    """Never return worse gains than the start: score the start, every candidate
    and (with `mix_fields`) each candidate's per-joint mix with the start (its
    `mix_fields` taken only on the joints where it helps) in closed loop under
    J_e (`evaluate`: params with (P, nj) leaves -> (P, nj), on the fixed
    validation scenarios). Among those no worse than the start on any joint,
    the one with the least sum of log J_e; the start itself qualifies."""
    labels = ["start"] + list(candidates)
    plist = [start] + list(candidates.values())
    J = np.asarray(evaluate(_stack(plist)))
    J = np.where(np.isfinite(J), J, np.inf)
    if mix_fields:
        mixes = {}
        for lab, p, Jc in zip(labels[1:], plist[1:], J[1:]):
            keep = Jc <= J[0]
            if keep.any() and not keep.all():
                mixes[f"{lab} on joints {(np.flatnonzero(keep) + 1).tolist()}, start elsewhere"] = start._replace(
                    **{f: jnp.where(keep, jnp.asarray(getattr(p, f)), jnp.asarray(getattr(start, f)))
                       for f in mix_fields})
        if mixes:
            Jm = np.asarray(evaluate(_stack(list(mixes.values()))))
            J = np.concatenate([J, np.where(np.isfinite(Jm), Jm, np.inf)], 0)
            labels += list(mixes)
            plist += list(mixes.values())
    ok = np.all(J <= J[0] * (1 + 1e-9), axis=1)  # the joints are coupled: every joint must hold
    score = np.where(ok, log_score(J), np.inf)
    i = int(np.argmin(score)) if np.any(np.isfinite(score)) else 0
    return GuardResult(plist[i], labels[i], J[0], J[i], dict(zip(labels, J)))


@functools.lru_cache(maxsize=16)
def log_loss_grad(loss):
    """jit(value_and_grad) of sum_j log loss(g, d)_j, compiled once per stage loss."""
    return jax.jit(jax.value_and_grad(lambda g, d: jnp.sum(jnp.log(jnp.maximum(loss(g, d), 1e-12)))))


def refine(stage: Stage, genes, settings: TuneSettings, *, progress: bool = True):
    """Gradient descent from `genes` (nj, d) through the differentiable rollout, each move
    kept per joint only where the exact score fell.

    Step: the gradient of sum_j log J_j (the stage's smooth surrogate loss, scale-free
    across joints) on fixed refinement scenarios, through optax's Adam scaling; per
    joint a move of eta_j gene units along it (start refine_lr). The moved set is scored
    exactly (stage.evaluate, the law as it runs, on a check draw apart from the validation
    draw); joints whose exact
    J fell keep their move and grow eta_j by 1.5, the others go back and halve it. The
    joints are coupled, so that mix is scored again and kept only if its sum of log J
    fell. Returns the best set met by that sum (the guard then compares it with the start
    per joint on the validation draw): (genes, exact check J before (nj,), after (nj,))."""
    base_key = jax.random.PRNGKey(settings.seed)
    sc = stage.sample(jax.random.fold_in(base_key, 10 ** 6 + 1))
    check_key = jax.random.fold_in(base_key, 10 ** 6 + 2)
    vg = log_loss_grad(stage.loss)

    def exact(g):
        J = np.asarray(stage.evaluate(stage_params(stage, np.asarray(g)[None]), check_key))[0]
        return np.where(np.isfinite(J), J, np.inf)

    g = np.asarray(genes, np.float64)
    nj = g.shape[0]
    J = J0 = J_best = exact(g)
    g_best = g
    eta = np.full(nj, settings.refine_lr)
    adam = optax.scale_by_adam()  # the direction: per-gene scaled, with momentum across steps
    st = adam.init(jnp.zeros(g.shape))
    for i in range(settings.refine_steps):
        val, grad = vg(jnp.asarray(g, jnp.zeros(0).dtype), sc)
        fin = np.all(np.isfinite(np.asarray(grad)), axis=-1)
        d, st = adam.update(jnp.where(fin[:, None], grad, 0.0), st)
        d = np.asarray(d, np.float64)
        norm = np.linalg.norm(d, axis=-1)
        ok = fin & np.isfinite(norm) & (norm > 0)
        step = np.where(ok[:, None], d / np.where(ok, norm, 1.0)[:, None], 0.0)
        g_try = np.clip(g - eta[:, None] * step, 0.0, 1.0)
        J_try = exact(g_try)
        better = ok & (J_try < J)
        if better.any():
            g_mix = np.where(better[:, None], g_try, g)
            J_mix = J_try if better.all() else exact(g_mix)
            if _logsum(J_mix) < _logsum(J):  # the coupled set as a whole must improve
                g, J = g_mix, J_mix
            else:
                better[:] = False
        eta = np.where(better, eta * 1.5, eta * 0.5)
        if _logsum(J) < _logsum(J_best):
            g_best, J_best = g, J
        if progress:
            print(f"  refine step {i + 1}/{settings.refine_steps}: surrogate {float(val):.5g}, exact mean "
                  f"{_mean_or_inf(J):.5g}, joints moved {(np.flatnonzero(better) + 1).tolist()}", flush=True)
    return g_best.astype(np.asarray(genes).dtype), J0, J_best


def _logsum(J) -> float:
    return float(log_score(np.asarray(J)[None])[0])

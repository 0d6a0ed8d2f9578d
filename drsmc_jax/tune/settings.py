"""Tuning settings from [tune] and the training scenarios (end of Sec. 3.1)."""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from drsmc_jax import fused, ga, objectives, optim, signals
from drsmc_jax.config import ConfigError
from drsmc_jax.loop import Scenario


LAW_TRAIN_SCORES = ("mean", "relative")
DIST_DRAWS = ("random", "stratified")
LAW_OBSERVERS = ("auto", "cotune", "hold")
HAS_ESO = ("ladrc", "drsmc")  # the laws with an extended state observer


class TrainDist(NamedTuple):
    """[tune.train]: the training scenarios' ranges."""
    amp_deg: tuple  # (lo, hi) [deg]
    freq: tuple  # (lo, hi) [Hz]
    forms: tuple  # reference forms drawn from
    dist_prob: float  # share of scenarios with an Eq. 29 disturbance
    dist_frac_max: float  # its level, up to this fraction of rated torque
    dist_freq: tuple  # (lo, hi) [Hz]
    dist_draw: str  # "random": each draw disturbed with probability dist_prob; "stratified": exactly
    # dist_prob * S of the S draws, half rounded up, so a small validation set cannot miss the disturbance


def sample_scenarios(key, S: int, arm, q0, td: TrainDist, horizon_s: float) -> Scenario:
    """S training scenarios: varied references (end of Sec. 3.1), Eq. 29 disturbances
    on a random subset (random level up to dist_frac_max of rated torque, frequency,
    start), and fresh sensor-noise keys."""
    kr, kd1, kd2, kd3, kd4, kn = jax.random.split(key, 6)
    nj = arm.nj
    dtype = jnp.zeros(0).dtype
    ref = signals.random_references(kr, S, nj, td.amp_deg, td.freq, td.forms)
    ref = ref._replace(offset=ref.offset + jnp.asarray(q0, dtype))
    if td.dist_draw == "stratified":
        # half rounds up (not Python's round-half-even), so one draw at dist_prob 0.5 is disturbed
        on = (jax.random.permutation(kd1, S) < int(td.dist_prob * S + 0.5))[:, None]
    else:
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
    unroll: int  # lax.scan unroll of the rollouts (steps per loop iteration)
    loop: str  # law-stage rollouts: "scan" (vmapped lax.scan), "fused" (drsmc_jax/fused.py) or "auto"
    bl_gain_max: float  # bound of dt (k + xi / phi) for sliding-mode candidates (0: none)
    eso_dist_bw_min: tuple  # ((controller, floor of the observer's beta3 / beta2 [rad/s]), ...)
    optimizer: str  # population optimiser: "ga" (the paper's) or "cma" (CMA-ES, drsmc_jax.optim)
    cma_std: float  # CMA-ES initial step size in gene units
    guard_scenarios: tuple  # config scenarios the guard also scores, each on its own (NamedChecks)
    guard_pool: int  # further validation-ranked sets the named guard scores beside the pick
    guard_shrinks: tuple  # the pick moved back toward the start by these factors, also scored there
    guard_rise_max: float  # the most one joint of a named row may rise (relative), each row's mean no worse
    guard_noise_seeds: int  # the named rows are means over sensor-noise seeds 0 .. this - 1
    guard_chattering: bool  # each named scenario also holds a torque-chattering row [Nm/step]
    law_train_score: str  # the law stage's fitness over draws: "mean" (J_e) or "relative" (J_e / start's)
    restarts: int  # searches per stage, each on its own seed, all guarded together (1: the paper's one run)
    val_rise_max: float  # the validation draws' rule: 0 every joint no worse; else mean no worse, joints within
    law_observer: tuple  # ((law with an ESO, "cotune" | "hold" | "auto"), ...): see holds_observer

    def holds_observer(self, controller: str, actuator=None) -> bool:
        """Whether `controller`'s law stage leaves the observer gains of its table at the start's:
        "hold" always, "cotune" never, "auto" with an actuator model in the loop (default.toml)."""
        mode = dict(self.law_observer).get(controller, "cotune")
        return mode == "hold" or (mode == "auto" and actuator is not None)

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
                          float(tr["dist_frac_max"]), tuple(tr["dist_freq"]), str(tr["dist_draw"]))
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
            law_w=objectives.law_weights(t["law_weights"]),
            unroll=int(t["unroll"]), loop=str(t["loop"]), bl_gain_max=float(t["bl_gain_max"]),
            eso_dist_bw_min=tuple((str(k), float(v)) for k, v in t["eso_dist_bw_min"].items()),
            optimizer=str(t["optimizer"]), cma_std=float(t["cma_std"]),
            guard_scenarios=tuple(str(n) for n in t["guard_scenarios"]), guard_pool=int(t["guard_pool"]),
            guard_shrinks=tuple(float(a) for a in t["guard_shrinks"]), guard_rise_max=float(t["guard_rise_max"]),
            guard_noise_seeds=int(t["guard_noise_seeds"]), guard_chattering=bool(t["guard_chattering"]),
            law_train_score=str(t["law_train_score"]),
            restarts=int(t["restarts"]), val_rise_max=float(t["val_rise_max"]),
            law_observer=tuple((str(k), str(v)) for k, v in t["law_observer"].items()))
        objectives.check_errors(s.law_w)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config [tune]: {exc}") from exc
    if s.n_scenarios < 1 or s.n_val_scenarios < 1 or s.horizon_s <= 0 or s.unroll < 1:
        raise ConfigError("config [tune]: n_scenarios, n_val_scenarios, unroll >= 1 and horizon_s > 0 required")
    for field, v, choices in (("tune.optimizer", s.optimizer, optim.OPTIMIZERS), ("tune.loop", s.loop, fused.LOOPS),
                              ("tune.train.dist_draw", s.train.dist_draw, DIST_DRAWS),
                              ("tune.law_train_score", s.law_train_score, LAW_TRAIN_SCORES),
                              *((f"tune.law_observer.{k}", v, LAW_OBSERVERS) for k, v in s.law_observer)):
        if v not in choices:
            raise ConfigError(f"config field '{field}' must be one of {list(choices)}, got {v!r}")
    if not 0 < s.cma_std <= 1:
        raise ConfigError(f"config field 'tune.cma_std' must be in (0, 1] (gene units), got {s.cma_std}")
    if s.bl_gain_max < 0:
        raise ConfigError(f"config field 'tune.bl_gain_max' must be >= 0, got {s.bl_gain_max}")
    for k, v in s.eso_dist_bw_min:
        if k not in HAS_ESO or v < 0:
            raise ConfigError(f"config field 'tune.eso_dist_bw_min.{k}' must name a law with an ESO "
                              f"(ladrc, drsmc) and be >= 0, got {v}")
    for k, _ in s.law_observer:
        if k not in HAS_ESO:
            raise ConfigError(f"config field 'tune.law_observer.{k}' must name a law with an ESO (ladrc, drsmc)")
    if s.restarts < 1:
        raise ConfigError(f"config field 'tune.restarts' must be >= 1, got {s.restarts}")
    if s.guard_pool < 0:
        raise ConfigError(f"config field 'tune.guard_pool' must be >= 0, got {s.guard_pool}")
    if not all(0 < a < 1 for a in s.guard_shrinks):
        raise ConfigError(f"config field 'tune.guard_shrinks' must hold factors in (0, 1), got {list(s.guard_shrinks)}")
    if s.guard_noise_seeds < 1:
        raise ConfigError(f"config field 'tune.guard_noise_seeds' must be >= 1, got {s.guard_noise_seeds}")
    if not 0 <= s.val_rise_max < 1:
        raise ConfigError(f"config field 'tune.val_rise_max' must be in [0, 1), got {s.val_rise_max}")
    if not 0 <= s.guard_rise_max < 1:
        raise ConfigError(f"config field 'tune.guard_rise_max' must be in [0, 1), got {s.guard_rise_max}")
    for n in s.guard_scenarios:
        if n not in cfg["scenario"]:
            raise ConfigError(f"config field 'tune.guard_scenarios' names unknown scenario {n!r}; "
                              f"choose from {sorted(cfg['scenario'])}")
    return s

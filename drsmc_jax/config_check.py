"""Checks of a loaded config: every field's type (that of configs/default.toml) and range,
scenarios long enough for the windows their metrics read, gains and bounds tables.
Each refusal is a ConfigError naming the field, the value and what was expected."""
from __future__ import annotations

import math

import numpy as np

from drsmc_jax import signals
from drsmc_jax.fused import LOOPS
from drsmc_jax.plant import BACKENDS, FRICTION_MODES
from drsmc_jax.scenario import ScenarioSpec

SCENARIO_KEYS = set(ScenarioSpec.__dataclass_fields__) - {"name"}
FREE_TABLES = ("scenario", "gains", "tune.bounds")  # users may add entries here


class ConfigError(ValueError):
    pass


# Fields checked beyond their type (the type comes from configs/default.toml).
POSITIVE_INTS = ("arm.n_substeps", "tune.population", "tune.generations", "tune.islands", "tune.n_scenarios",
                 "tune.n_val_scenarios", "tune.migration_interval", "tune.tournament", "tune.checkpoint_every",
                 "tune.refine_scenarios", "tune.unroll")
NONNEG_INTS = ("sensor.delay_steps", "tune.elite", "tune.refine_steps", "tune.eval_chunk")
POSITIVE = ("arm.dt", "arm.v_eps", "arm.r0_frac", "tune.horizon_s")
NONNEG = ("sensor.noise_std_deg", "tune.bl_gain_max", "tune.eso_dist_bw_min.ladrc", "tune.eso_dist_bw_min.drsmc",
          "tune.mutation_scale")
FRACTIONS = ("tune.crossover_fraction", "tune.migration_fraction", "tune.mutation_shrink", "tune.train.dist_prob")
RANGES = ((POSITIVE_INTS, lambda v: v >= 1, "an integer >= 1"), (NONNEG_INTS, lambda v: v >= 0, "an integer >= 0"),
          (POSITIVE, lambda v: v > 0, "a number > 0"), (NONNEG, lambda v: v >= 0, "a number >= 0"),
          (FRACTIONS, lambda v: 0 <= v <= 1, "a number in [0, 1]"))
# scenario keys: "num" one number, "nums" a number or one per joint
SCENARIO_TYPES = {"horizon_s": "num", "form": "str", "amp_deg": "nums", "freq": "nums", "t0": "nums",
                  "dist_tq_frac": "num", "dist_freq": "num", "dist_t1": "num", "dist_const": "num",
                  "phase": "nums", "offset_deg": "nums", "ref_ff": "bool", "metric_cycle_s": "num"}
if set(SCENARIO_TYPES) != SCENARIO_KEYS:  # pragma: no cover (a developer error)
    raise RuntimeError("config_check.SCENARIO_TYPES and ScenarioSpec disagree")


def _what(v) -> str:
    kind = {bool: "a boolean", str: "a string", dict: "a table", list: "a list", int: "an integer",
            float: "a number"}.get(type(v), type(v).__name__)
    r = repr(v)
    return f"{r if len(r) <= 60 else r[:57] + '...'} ({kind})"


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _bad(field: str, v, expected: str) -> ConfigError:
    return ConfigError(f"config field '{field}': got {_what(v)}, expected {expected}")


def _check_num(field: str, v) -> None:
    if not _is_num(v):
        raise _bad(field, v, "a number")
    try:
        finite = math.isfinite(v)
    except OverflowError:  # an integer beyond float64
        finite = False
    if not finite:
        raise _bad(field, v, "a finite number")


def _check_nums(field: str, v) -> None:
    if isinstance(v, list):
        if not v:
            raise _bad(field, v, "a number or a non-empty list of numbers (one per joint)")
        for i, x in enumerate(v):
            if not _is_num(x):
                raise _bad(f"{field}[{i}]", x, "a number")
            _check_num(f"{field}[{i}]", x)
    elif not _is_num(v):
        raise _bad(field, v, "a number or a list of numbers (one per joint)")
    else:
        _check_num(field, v)


def _check_like(field: str, v, ref) -> None:
    """v must have the type of the default value ref (int: an integer; float: any number)."""
    if isinstance(ref, bool):
        if not isinstance(v, bool):
            raise _bad(field, v, "true or false")
    elif isinstance(ref, int):
        if not isinstance(v, int) or isinstance(v, bool):
            raise _bad(field, v, "an integer")
        if not -2 ** 31 <= v < 2 ** 31:
            raise _bad(field, v, "an integer of 32 bits (what JAX and the GA index with)")
    elif isinstance(ref, float):
        _check_num(field, v)
    elif isinstance(ref, str):
        if not isinstance(v, str):
            raise _bad(field, v, "a string")
    elif isinstance(ref, list):
        if ref and all(_is_num(x) for x in ref):  # per-joint numbers (one number: all joints)
            _check_nums(field, v)
            return
        if not isinstance(v, list):
            raise _bad(field, v, "a list")
        if ref and all(isinstance(x, str) for x in ref):
            for i, x in enumerate(v):
                if not isinstance(x, str):
                    raise _bad(f"{field}[{i}]", x, "a string")
    elif isinstance(ref, dict):
        if not isinstance(v, dict):
            raise _bad(field, v, "a table")
        for k, sub in v.items():
            name = f"{field}.{k}"
            if name in FREE_TABLES:
                continue
            if k in ref:
                _check_like(name, sub, ref[k])


def _get(cfg: dict, field: str):
    node = cfg
    for part in field.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def _check_scenario(name: str, sc, dt: float, defaults: dict) -> None:
    where = f"scenario.{name}"
    if not isinstance(sc, dict):
        raise _bad(where, sc, "a table")
    bad = set(sc) - SCENARIO_KEYS
    if bad:
        raise ConfigError(f"unknown config field(s) {sorted(f'{where}.{b}' for b in bad)}; "
                          f"a scenario has {sorted(SCENARIO_KEYS)}")
    if "horizon_s" not in sc:
        raise ConfigError(f"config field '{where}.horizon_s' is missing (the rollout length in s)")
    for k, v in sc.items():
        t, f = SCENARIO_TYPES[k], f"{where}.{k}"
        if t == "num":
            _check_num(f, v)
        elif t == "nums":
            _check_nums(f, v)
        elif t == "bool" and not isinstance(v, bool):
            raise _bad(f, v, "true or false")
        elif t == "str" and not isinstance(v, str):
            raise _bad(f, v, "a string")
    spec = ScenarioSpec.parse(name, sc, defaults)
    field = lambda k: f"{where}.{k}" if k in sc else f"scenario_defaults.{k}"  # noqa: E731
    if spec.form not in signals.FORMS:
        raise _bad(field("form"), spec.form, f"one of {sorted(signals.FORMS)}")
    T = spec.horizon(dt)
    if spec.horizon_s <= 0 or T < 1:
        raise _bad(f"{where}.horizon_s", sc["horizon_s"], f"a rollout length > 0 of at least one control step ({dt} s)")
    if spec.is_step:  # the step metrics read the first step (evaluate.scenario_metrics)
        for k in ("t0", "freq"):
            if isinstance(getattr(spec, k), tuple):
                raise _bad(field(k), getattr(spec, k), f"one number for a {spec.form} reference (its step metrics "
                           "use one step)")
        if spec.form == "square" and not 0 < spec.freq <= 0.5 / dt:
            raise _bad(field("freq"), spec.freq, f"> 0 and <= {0.5 / dt:g} Hz (half a period of at least one step)")
        if int(round(spec.t0 / dt)) >= T or spec.t0 < 0:
            raise _bad(f"{where}.horizon_s", sc["horizon_s"], f"a horizon past the step at t0 = {spec.t0} s (and t0 >= 0)")
    if spec.has_disturbance:  # Table 2 metrics
        if spec.dist_freq <= 0 and spec.metric_cycle_s <= 0 and np.min(spec.freq) <= 0:
            raise _bad(field("freq"), spec.freq, "> 0 (with dist_freq = 0 it sets the metric cycle)")
        t1, cycle = float(spec.dist_t1), spec.metric_cycle()
        N = int(round(cycle / dt))
        if t1 < 0 or N < 1 or int(round(t1 / dt)) >= T or (T - int(round(t1 / dt))) // N < 1:
            raise _bad(f"{where}.horizon_s", sc["horizon_s"],
                       f">= dist_t1 + one disturbance cycle = {t1} + {cycle:g} s (the window of M_p-p and M_a)")


def _check_gains(name: str, g) -> None:
    where = f"gains.{name}"
    if not isinstance(g, dict):
        raise _bad(where, g, "a table")
    for k, v in g.items():
        if k == "r0" and isinstance(v, str):
            if v != "auto":
                raise _bad(f"{where}.r0", v, 'numbers or "auto"')
            continue
        _check_nums(f"{where}.{k}", v)


def _check_bounds(name: str, b) -> None:
    where = f"tune.bounds.{name}"
    if not isinstance(b, dict):
        raise _bad(where, b, "a table")
    for k, e in b.items():
        f = f"{where}.{k}"
        if not isinstance(e, dict):
            raise _bad(f, e, "a table { lo = .., hi = .., log = true|false }")
        extra = sorted(set(e) - {"lo", "hi", "log"})
        if extra:
            raise ConfigError(f"unknown config field(s) {[f'{f}.{x}' for x in extra]}; a bound has lo, hi, log")
        for x in ("lo", "hi"):
            if x not in e:
                raise ConfigError(f"config field '{f}.{x}' is missing")
            _check_nums(f"{f}.{x}", e[x])
        if "log" in e and not isinstance(e["log"], bool):
            raise _bad(f"{f}.log", e["log"], "true or false")


def validate(cfg: dict, ref: dict) -> None:
    """Refuse (ConfigError naming the field) values of the wrong type or out of range.

    Types follow `ref` (configs/default.toml): an integer field takes integers only (1.5
    is not truncated), a number field any finite number, and so on. Scenario horizons
    must be long enough for the windows their metrics read.
    """
    for k, v in cfg.items():
        if k in ref and k not in FREE_TABLES:
            _check_like(k, v, ref[k])
    for fields, ok, expected in RANGES:
        for f in fields:
            v = _get(cfg, f)
            if v is not None and not ok(v):
                raise _bad(f, v, expected)
    for f, choices in (("tune.backend", BACKENDS), ("tune.loop", LOOPS), ("arm.friction", FRICTION_MODES)):
        if _get(cfg, f) not in choices:
            raise _bad(f, _get(cfg, f), f"one of {list(choices)}")
    dt = float(cfg["arm"]["dt"])
    if cfg["tune"]["horizon_s"] < dt:
        raise _bad("tune.horizon_s", cfg["tune"]["horizon_s"], f"at least one control step ({dt} s)")
    for table, check in (("scenario", _check_scenario), ("gains", _check_gains)):
        t = cfg.get(table, {})
        if not isinstance(t, dict):
            raise _bad(table, t, "a table")
        for name, sub in t.items():
            if table == "scenario":
                check(name, sub, dt, cfg["scenario_defaults"])
            else:
                check(name, sub)
    bounds = cfg["tune"].get("bounds", {})
    if not isinstance(bounds, dict):
        raise _bad("tune.bounds", bounds, "a table")
    for name, b in bounds.items():
        _check_bounds(name, b)

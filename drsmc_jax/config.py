"""Config files (TOML in configs/) with --set overrides and strict key checking."""
from __future__ import annotations

import copy
import math
import pathlib
import tomllib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import signals
from drsmc_jax.loop import Scenario, SensorConfig
from drsmc_jax.plant import BACKENDS, FRICTION_MODES, Arm, load_arm, resolve_backend

def _config_dir() -> pathlib.Path:
    """configs/ of a checkout (editable install), else the copy the wheel ships as
    the package drsmc_jax.configs (pyproject.toml maps it)."""
    repo = pathlib.Path(__file__).resolve().parents[1] / "configs"
    if (repo / "default.toml").is_file():
        return repo
    import importlib.util
    spec = importlib.util.find_spec("drsmc_jax.configs")
    if spec is not None and spec.submodule_search_locations:
        return pathlib.Path(list(spec.submodule_search_locations)[0])
    return repo


CONFIG_DIR = _config_dir()
DEFAULT_CONFIG = CONFIG_DIR / "default.toml"


def builtin_configs() -> list[str]:
    """Names accepted by --config besides a path: the shipped configs/*.toml."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def resolve_config_path(path) -> pathlib.Path:
    """A config path as given, or a shipped config by name ('paper' -> configs/paper.toml)."""
    p = pathlib.Path(path)
    if p.is_file():
        return p
    if p.parent == pathlib.Path(".") and (CONFIG_DIR / f"{p.stem}.toml").is_file() and p.suffix in ("", ".toml"):
        return CONFIG_DIR / f"{p.stem}.toml"
    raise ConfigError(f"config file not found: '{p}' (or give a shipped one by name: {', '.join(builtin_configs())})")
SCENARIO_KEYS = {"horizon_s", "form", "amp_deg", "freq", "t0", "dist_tq_frac", "dist_freq", "dist_t1",
                 "dist_const", "phase", "offset_deg", "ref_ff", "metric_cycle_s"}


FREE_TABLES = ("scenario", "gains", "tune.bounds")  # users may add entries here


class ConfigError(ValueError):
    pass


def _defaults() -> dict:
    if not DEFAULT_CONFIG.is_file():
        raise ConfigError(f"default config missing: {DEFAULT_CONFIG}")
    return tomllib.loads(DEFAULT_CONFIG.read_text())


def _merge(base: dict, new: dict, where: str, free: bool = False) -> None:
    for k, v in new.items():
        name = f"{where}.{k}" if where else k
        if k not in base and not free:
            raise ConfigError(f"unknown config field '{name}'")
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            # scenario and gains tables may be added by users
            _merge(base[k], v, name, free=name in FREE_TABLES or where in FREE_TABLES)
        else:
            base[k] = v


def _parse_value(s: str) -> Any:
    try:
        return tomllib.loads(f"v = {s}")["v"]
    except tomllib.TOMLDecodeError:
        return s  # bare string


def load_config(path=None, overrides=()) -> dict:
    """Defaults <- file <- overrides ('section.key=value', TOML values)."""
    cfg = _defaults()
    if path is not None:
        p = resolve_config_path(path)
        try:
            user = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file '{p}' is not valid TOML: {exc}") from exc
        _merge(cfg, user, "")
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        key, val = item.split("=", 1)
        key = key.strip()
        parts = key.split(".")
        node = cfg
        for i, part in enumerate(parts[:-1]):
            if part not in node or not isinstance(node[part], dict):
                table = ".".join(parts[:i])
                if table in FREE_TABLES and part not in node:
                    raise ConfigError(
                        f"--set {key}: config has no table '{table}.{part}' (it defines "
                        f"{sorted(node)}); --set changes existing tables, a new one comes from a --config file")
                raise ConfigError(f"unknown config field '{key}'")
            node = node[part]
        free = parts[0] in ("scenario", "gains") or parts[:2] == ["tune", "bounds"]
        if parts[-1] not in node and not (len(parts) >= 2 and free):
            raise ConfigError(f"unknown config field '{key}'")
        node[parts[-1]] = _parse_value(val.strip())
    validate(cfg)
    return copy.deepcopy(cfg)


# ------------------------------------------------------------------ validation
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
    raise RuntimeError("config.SCENARIO_TYPES and SCENARIO_KEYS disagree")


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


def _check_scenario(name: str, sc, dt: float) -> None:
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
    form = sc.get("form", "square")
    if form not in signals.FORMS:
        raise _bad(f"{where}.form", form, f"one of {sorted(signals.FORMS)}")
    h = float(sc["horizon_s"])
    T = int(round(h / dt))
    if h <= 0 or T < 1:
        raise _bad(f"{where}.horizon_s", sc["horizon_s"], f"a rollout length > 0 of at least one control step ({dt} s)")
    scalar = lambda k, d: sc.get(k, d) if not isinstance(sc.get(k, d), list) else None  # noqa: E731
    if form in ("square", "smooth_step"):  # the step metrics read the first step (evaluate.scenario_metrics)
        t0, freq = scalar("t0", 0.0), scalar("freq", 0.5)
        for k, v in (("t0", t0), ("freq", freq)):
            if v is None:
                raise _bad(f"{where}.{k}", sc[k], f"one number for a {form} reference (its step metrics use one step)")
        if form == "square" and not 0 < freq <= 0.5 / dt:
            raise _bad(f"{where}.freq", freq, f"> 0 and <= {0.5 / dt:g} Hz (half a period of at least one step)")
        if int(round(t0 / dt)) >= T or t0 < 0:
            raise _bad(f"{where}.horizon_s", sc["horizon_s"], f"a horizon past the step at t0 = {t0} s (and t0 >= 0)")
    if float(sc.get("dist_tq_frac", 0.0)) > 0 or float(sc.get("dist_const", 0.0)) != 0:  # Table 2 metrics
        t1, f = float(sc.get("dist_t1", 0.5)), float(sc.get("dist_freq", 4.0))
        if f > 0:
            cycle = 1.0 / f
        else:
            freq = scalar("freq", 1.0)
            if freq is None or freq <= 0:
                raise _bad(f"{where}.freq", sc.get("freq", 1.0), "one number > 0 (with dist_freq = 0 it sets the "
                           "metric cycle)")
            cycle = 1.0 / freq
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


def validate(cfg: dict) -> None:
    """Refuse (ConfigError naming the field) values of the wrong type or out of range.

    Types follow configs/default.toml: an integer field takes integers only (1.5 is not
    truncated), a number field any finite number, and so on. Scenario horizons must be
    long enough for the windows their metrics read.
    """
    ref = _defaults()
    for k, v in cfg.items():
        if k in ref and k not in FREE_TABLES:
            _check_like(k, v, ref[k])
    for fields, ok, expected in RANGES:
        for f in fields:
            v = _get(cfg, f)
            if v is not None and not ok(v):
                raise _bad(f, v, expected)
    for f, choices in (("tune.backend", BACKENDS), ("arm.friction", FRICTION_MODES)):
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
                check(name, sub, dt)
            else:
                check(name, sub)
    bounds = cfg["tune"].get("bounds", {})
    if not isinstance(bounds, dict):
        raise _bad("tune.bounds", bounds, "a table")
    for name, b in bounds.items():
        _check_bounds(name, b)


def arm_from_config(cfg: dict, n_joints: int | None = None) -> Arm:
    a = cfg["arm"]
    try:
        arm = load_arm(a["mjcf"] or None, dt=float(a["dt"]), n_substeps=int(a["n_substeps"]),
                       fc1=a["fc1"], fc2=a["fc2"], friction=a["friction"], v_eps=float(a["v_eps"]),
                       n_joints=n_joints)
    except ValueError as exc:
        raise ConfigError(f"config [arm]: {exc}") from exc
    try:
        return resolve_backend(arm, cfg["tune"]["backend"])
    except ValueError as exc:
        raise ConfigError(f"config field 'tune.backend': {exc}") from exc


def q0_from_config(cfg: dict, arm: Arm) -> np.ndarray:
    q0 = np.deg2rad(np.asarray(cfg["arm"]["q0_deg"], float))
    if q0.shape != (arm.nj,):
        raise ConfigError(f"config field 'arm.q0_deg' has {q0.size} values but the arm has {arm.nj} joints")
    return q0


def sensor_from_config(cfg: dict) -> SensorConfig:
    s = cfg["sensor"]
    if float(s["noise_std_deg"]) < 0 or int(s["delay_steps"]) < 0:
        raise ConfigError("config [sensor]: noise_std_deg and delay_steps must be >= 0")
    return SensorConfig(float(s["noise_std_deg"]), int(s["delay_steps"]))


def scenario_from_config(cfg: dict, name: str, arm: Arm, key=None) -> tuple[Scenario, int]:
    """Build the named scenario; returns (scenario, horizon in control steps)."""
    scs = cfg.get("scenario", {})
    if name not in scs:
        raise ConfigError(f"unknown scenario {name!r}; config defines {sorted(scs)}")
    sc = scs[name]
    nj = arm.nj
    try:
        ref = signals.make_reference(nj, sc.get("form", "square"), amp_deg=sc.get("amp_deg", 15.0),
                                     freq=sc.get("freq", 0.5), phase=sc.get("phase", 0.0),
                                     t0=sc.get("t0", 0.0), offset_deg=sc.get("offset_deg", 0.0),
                                     ff=bool(sc.get("ref_ff", False)))
    except ValueError as exc:
        raise ConfigError(f"config [scenario.{name}]: {exc}") from exc
    q0 = q0_from_config(cfg, arm)
    ref = ref._replace(offset=ref.offset + jnp.asarray(q0, ref.offset.dtype))
    frac = float(sc.get("dist_tq_frac", 0.0))
    dist = signals.make_disturbance(nj, tq=frac * arm.rated_torque, freq=sc.get("dist_freq", 4.0),
                                    t1=sc.get("dist_t1", 0.5), const=sc.get("dist_const", 0.0))
    key = jax.random.PRNGKey(0) if key is None else key
    horizon = int(round(float(sc["horizon_s"]) / arm.dt))
    return Scenario(ref, dist, key, jnp.asarray(q0, ref.offset.dtype)), horizon


def auto_r0(cfg: dict, arm: Arm) -> np.ndarray:
    """The TD's r0 sized from rated torque and the nominal D(q0) (td.size_r0)."""
    from drsmc_jax import td
    from drsmc_jax.nominal import make_nominal
    q0 = q0_from_config(cfg, arm)
    D = np.asarray(make_nominal(arm).mass_matrix(jnp.asarray(q0)))
    try:
        return td.size_r0(arm.rated_torque, np.diag(D), float(cfg["arm"].get("r0_frac", 0.8)))
    except ValueError as exc:
        raise ConfigError(f"config field 'arm.r0_frac': {exc}") from exc


def gains_table(cfg: dict, name: str, arm: Arm) -> dict:
    """[gains.<name>] with r0 = "auto" resolved to per-joint numbers."""
    g = cfg.get("gains", {}).get(name)
    if g is None:
        raise ConfigError(f"config has no [gains.{name}] table")
    g = dict(g)
    if isinstance(g.get("r0"), str):
        if g["r0"] != "auto":
            raise ConfigError(f"config field 'gains.{name}.r0' must be numbers or \"auto\", got {g['r0']!r}")
        g["r0"] = auto_r0(cfg, arm).tolist()
    return g


def default_gains(cfg: dict, ctrl, nj: int, arm: Arm | None = None):
    from drsmc_jax.controllers import params_from_dict
    g = cfg.get("gains", {}).get(ctrl.name)
    if g is None:
        raise ConfigError(f"config has no [gains.{ctrl.name}] table")
    if isinstance(g.get("r0"), str):
        if arm is None:
            arm = arm_from_config(cfg)
        g = gains_table(cfg, ctrl.name, arm)
    try:
        return params_from_dict(ctrl, g, nj)
    except ValueError as exc:
        raise ConfigError(f"config [gains.{ctrl.name}]: {exc}") from exc

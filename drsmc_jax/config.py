"""Config files (TOML in configs/) with --set overrides and strict key checking."""
from __future__ import annotations

import copy
import pathlib
import tomllib
from typing import Any

import jax.numpy as jnp
import numpy as np

from drsmc_jax.config_check import FREE_TABLES, ConfigError, validate  # noqa: F401
from drsmc_jax.loop import Scenario, SensorConfig
from drsmc_jax.plant import Arm, load_arm, resolve_backend
from drsmc_jax.scenario import ScenarioSpec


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
    validate(cfg, _defaults())
    return copy.deepcopy(cfg)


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


def scenario_spec(cfg: dict, name: str) -> ScenarioSpec:
    """[scenario.<name>] over [scenario_defaults]."""
    scs = cfg.get("scenario", {})
    if name not in scs:
        raise ConfigError(f"unknown scenario {name!r}; config defines {sorted(scs)}")
    try:
        return ScenarioSpec.parse(name, scs[name], cfg["scenario_defaults"])
    except ValueError as exc:
        raise ConfigError(f"config [scenario.{name}]: {exc}") from exc


def scenario_from_config(cfg: dict, name: str, arm: Arm, key=None) -> tuple[Scenario, int]:
    """Build the named scenario; returns (scenario, horizon in control steps)."""
    spec = scenario_spec(cfg, name)
    try:
        sc = spec.build(arm, q0_from_config(cfg, arm), key)
    except ValueError as exc:
        raise ConfigError(f"config [scenario.{name}]: {exc}") from exc
    return sc, spec.horizon(arm.dt)


def auto_r0(cfg: dict, arm: Arm) -> np.ndarray:
    """The TD's r0 sized from rated torque and the nominal D(q0) (td.size_r0)."""
    from drsmc_jax import td
    from drsmc_jax.nominal import make_nominal
    q0 = q0_from_config(cfg, arm)
    D = np.asarray(make_nominal(arm).mass_matrix(jnp.asarray(q0)))
    try:
        return td.size_r0(arm.rated_torque, np.diag(D), float(cfg["arm"]["r0_frac"]))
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

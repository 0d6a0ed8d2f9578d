"""Config files (TOML in configs/) with --set overrides and strict key checking."""
from __future__ import annotations

import copy
import pathlib
import tomllib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import signals
from drsmc_jax.loop import Scenario, SensorConfig
from drsmc_jax.plant import Arm, load_arm

DEFAULT_CONFIG = pathlib.Path(__file__).resolve().parents[1] / "configs" / "default.toml"
SCENARIO_KEYS = {"horizon_s", "form", "amp_deg", "freq", "t0", "dist_tq_frac", "dist_freq", "dist_t1",
                 "dist_const", "phase", "offset_deg", "ref_ff"}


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
        p = pathlib.Path(path)
        if not p.is_file():
            raise ConfigError(f"config file not found: '{p}'")
        try:
            user = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file '{p}' is not valid TOML: {exc}") from exc
        _merge(cfg, user, "")
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        key, val = item.split("=", 1)
        parts = key.strip().split(".")
        node = cfg
        for part in parts[:-1]:
            if part not in node or not isinstance(node[part], dict):
                if node is cfg.get("scenario") or node is cfg.get("gains") or node is cfg["tune"].get("bounds"):
                    node[part] = {}
                else:
                    raise ConfigError(f"unknown config field '{key}'")
            node = node[part]
        free = parts[0] in ("scenario", "gains") or parts[:2] == ["tune", "bounds"]
        if parts[-1] not in node and not (len(parts) >= 2 and free):
            raise ConfigError(f"unknown config field '{key}'")
        node[parts[-1]] = _parse_value(val.strip())
    for name, sc in cfg.get("scenario", {}).items():
        bad = set(sc) - SCENARIO_KEYS
        if bad:
            raise ConfigError(f"unknown config field(s) {sorted(f'scenario.{name}.{b}' for b in bad)}")
    return copy.deepcopy(cfg)


def arm_from_config(cfg: dict, n_joints: int | None = None) -> Arm:
    a = cfg["arm"]
    try:
        return load_arm(a["mjcf"] or None, dt=float(a["dt"]), n_substeps=int(a["n_substeps"]),
                        fc1=a["fc1"], fc2=a["fc2"], friction=a["friction"], v_eps=float(a["v_eps"]),
                        n_joints=n_joints)
    except ValueError as exc:
        raise ConfigError(f"config [arm]: {exc}") from exc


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

"""Gains files: versioned JSON, one controller, values per joint.

{
  "schema": "drsmc-gains/1",
  "controller": "pid",
  "joints": ["elfin_joint1", ...],
  "params": {"kp": [..], ...},          # per joint, SI units (see "units")
  "units": {"kp": "Nm/rad", ...},
  "objective": null | {...},            # what the tuner reached
  "meta": {"package_version": .., "config": .., "seed": ..}
}
"""
from __future__ import annotations

import json
import os
import pathlib
import tempfile

import numpy as np

from drsmc_jax.controllers import base

SCHEMA = "drsmc-gains/1"
UNITS = {"kp": "Nm/rad", "ki": "Nm/(rad s)", "kd": "Nm s/rad", "tf": "s"}


class GainsError(ValueError):
    pass


def save_gains(path, ctrl: base.Controller, params, joint_names, *, objective=None, meta=None) -> pathlib.Path:
    """Write atomically (temp file in the same folder, then rename)."""
    from drsmc_jax import __version__
    p = pathlib.Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "schema": SCHEMA, "controller": ctrl.name, "joints": list(joint_names),
        "params": {f: np.asarray(getattr(params, f), np.float64).tolist() for f in ctrl.params_type._fields},
        "units": {f: UNITS.get(f, "") for f in ctrl.params_type._fields},
        "objective": objective,
        "meta": {"package_version": __version__, **(meta or {})},
    }
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=2)
            f.write("\n")
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def load_gains(path, ctrl: base.Controller, nj: int):
    """Read and validate a gains file for `ctrl` on an arm of nj joints."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise GainsError(f"gains file not found: '{p}'")
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise GainsError(f"gains file '{p}' is not valid JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise GainsError(f"gains file '{p}': top level must be an object")
    for key in ("schema", "controller", "params"):
        if key not in doc:
            raise GainsError(f"gains file '{p}': missing field '{key}'")
    if doc["schema"] != SCHEMA:
        raise GainsError(f"gains file '{p}': schema {doc['schema']!r} is not {SCHEMA!r}")
    if doc["controller"] != ctrl.name:
        raise GainsError(f"gains file '{p}' is for controller {doc['controller']!r}, not {ctrl.name!r}")
    joints = doc.get("joints")
    if joints is not None and len(joints) != nj:
        raise GainsError(f"gains file '{p}' has {len(joints)} joints but the arm has {nj}")
    try:
        return base.params_from_dict(ctrl, doc["params"], nj)
    except ValueError as exc:
        raise GainsError(f"gains file '{p}': {exc}") from exc

"""Gains files: versioned JSON, one controller, values per joint.

{
  "schema": "drsmc-gains/1",
  "controller": "pid",
  "joints": ["elfin_joint1", ...],
  "params": {"kp": [..], ...},          # per joint (or one value for all), SI units
  "units": {"kp": "Nm/rad", ...},       # one per param ("1": dimensionless), informative
  "objective": null | {...},            # what the tuner reached
  "meta": {"package_version": .., "config": .., "seed": ..}
}

The format is published as a JSON Schema (drsmc_jax/schemas/gains-v1.schema.json,
`json_schema()`), checked with the `jsonschema` library. `load_gains` then checks what a
schema cannot state: the joint names and count against the arm, the controller's
parameter names, every value finite in the dtype of the run (float32 unless
jax_enable_x64) and the controller's own stability checks. Every refusal is a
GainsError naming the field, the value and what was expected.

In memory the same gains also read as a tree by the part of the controller each field
belongs to (`nested`: {"td": {"r0": {"value": .., "unit": "rad/s^2"}, ..}, "law": ..}),
with `flat` its inverse and dotted names ("td.r0", `to_dotted` / `from_dotted`) for
tables and command lines; the file keeps the flat "params" and "units".
"""
from __future__ import annotations

import functools
import importlib.resources
import json
import pathlib

import numpy as np

from drsmc_jax import io_util
from drsmc_jax.controllers import base

SCHEMA = "drsmc-gains/1"
SCHEMA_FILE = "gains-v1.schema.json"
from drsmc_jax.gains_tree import (CONTROLLER_UNITS, GROUPS, UNITS, flat, from_dotted, nested,  # noqa: E402,F401
                                 to_dotted)


class GainsError(ValueError):
    pass


@functools.lru_cache(maxsize=1)
def json_schema() -> dict:
    """The published JSON Schema of the gains file (package data)."""
    return json.loads((importlib.resources.files("drsmc_jax") / "schemas" / SCHEMA_FILE).read_text())


@functools.lru_cache(maxsize=1)
def _validator():
    import jsonschema
    cls = jsonschema.validators.validator_for(json_schema())
    return cls(json_schema())


# ------------------------------------------------------------------ messages
def _field(path) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


_KIND = {bool: "a boolean", str: "a string", dict: "an object", list: "a list", type(None): "null",
         int: "a number", float: "a number"}


def _got(v) -> str:
    r = json.dumps(v, allow_nan=True) if not isinstance(v, float) else repr(v)
    if len(r) > 60:
        r = r[:57] + "..."
    return f"{r} ({_KIND.get(type(v), type(v).__name__)})"


_EXPECT = {"number": "a number", "array": "a list", "string": "a string", "object": "an object",
           "null": "null", "integer": "an integer", "boolean": "a boolean"}


def _schema_problems(errors) -> list[str]:
    out, required_listed = [], set()
    for err in sorted(errors, key=lambda e: [str(x) for x in e.absolute_path]):
        where = list(err.absolute_path)
        field = _field(where)
        prefix = field + "." if where else ""
        v, vv = err.validator, err.validator_value
        if v == "required":
            # one error per missing field, each listed here from the instance: once per object
            if field not in required_listed:
                required_listed.add(field)
                out += [f"missing field '{prefix}{k}'" for k in vv if k not in err.instance]
            continue
        if v == "additionalProperties" and vv is False:
            known = set(err.schema.get("properties", {}))
            extra = sorted(k for k in err.instance if k not in known)
            out += [f"unknown field '{prefix}{k}'; expected only {sorted(known)}" for k in extra]
            continue
        if "propertyNames" in err.schema_path:
            out.append(f"field '{field}': parameter name {err.instance!r} is not a valid name "
                       f"(expected {err.schema.get('pattern', 'an identifier')})")
            continue
        if v == "type":
            types = [vv] if isinstance(vv, str) else list(vv)
            exp = ("a number or a list of numbers (one per joint)" if types == ["number", "array"]
                   else " or ".join(_EXPECT.get(t, t) for t in types))
        elif v == "const":
            exp = repr(vv)
        elif v == "minItems":
            exp = f"at least {vv} value(s)"
        elif v == "uniqueItems":
            exp = "no name twice"
        elif v == "minLength":
            exp = "a non-empty string"
        elif v == "minProperties":
            exp = f"at least {vv} field(s)"
        elif v == "pattern":
            exp = f"a name matching {vv}"
        else:
            out.append(f"field '{field}': {err.message}")
            continue
        out.append(f"field '{field}': got {_got(err.instance)}, expected {exp}")
    return out


def _run_dtype(dtype=None):
    import jax.numpy as jnp
    return np.dtype(dtype or jnp.zeros(0).dtype)


def _values(name: str, v, nj: int, dtype) -> tuple[np.ndarray | None, list[str]]:
    """float64 array of one schema-valid params entry, or problems naming it."""
    field = f"params.{name}"
    vals = v if isinstance(v, list) else [v]
    if isinstance(v, list) and len(v) not in (1, nj):
        return None, [f"field '{field}': got {len(v)} values, expected one per joint ({nj}) or one for all"]
    probs, out = [], []
    fi = np.finfo(dtype)
    fmax, ftiny = float(fi.max), float(fi.tiny)
    for j, x in enumerate(vals):
        at = f"{field}[{j}]" if isinstance(v, list) else field
        try:
            f = float(x)
        except OverflowError:  # an integer beyond float64
            f = float("inf")
        if not np.isfinite(f):
            shown = repr(x) if isinstance(x, float) else f"{str(x)[:20]}... (beyond float64)"
            probs.append(f"field '{at}': got {shown}, expected a finite number")
        elif abs(f) > fmax:
            probs.append(f"field '{at}': got {x!r}, expected |value| <= {fmax:.6g} (the largest {dtype.name}, "
                         f"the dtype of this run)")
        elif f != 0 and abs(f) < ftiny:
            probs.append(f"field '{at}': got {x!r}, expected 0 or |value| >= {ftiny:.6g} (the smallest normal "
                         f"{dtype.name}, the dtype of this run)")
        out.append(f)
    a = np.asarray(out, np.float64)
    return (np.full(nj, a[0]) if a.size == 1 else a), probs


def check_gains_doc(doc, ctrl: base.Controller, nj, *, joint_names=None, dtype=None, stability: bool = True):
    """Validate a parsed gains document; return ctrl.params_type in the run's dtype.

    nj: the arm's joint count, or the Arm itself (then its joint_names are checked too).
    Raises GainsError listing every problem found (field, value, what was expected).
    """
    if hasattr(nj, "joint_names"):
        joint_names = tuple(nj.joint_names) if joint_names is None else joint_names
        nj = nj.nj
    dtype = _run_dtype(dtype)
    if isinstance(doc, dict) and "schema" in doc and doc["schema"] != SCHEMA:
        raise GainsError(f"field 'schema': got {_got(doc['schema'])}, expected {SCHEMA!r} "
                         "(a gains file of another format version)")
    errors = list(_validator().iter_errors(doc))
    probs = _schema_problems(errors)
    if not isinstance(doc, dict):
        raise GainsError("; ".join(probs))
    c = doc.get("controller")
    if isinstance(c, str) and c != ctrl.name:
        probs.append(f"field 'controller': the file is for controller {c!r}, not {ctrl.name!r}")
    joints = doc.get("joints")
    if isinstance(joints, list) and all(isinstance(j, str) for j in joints):
        if len(joints) != nj:
            probs.append(f"field 'joints': the file has {len(joints)} joints but the arm has {nj}"
                         + (f" (expected {list(joint_names)})" if joint_names is not None else ""))
        elif joint_names is not None:
            bad = [j for j, (got, want) in enumerate(zip(joints, joint_names)) if got != want]
            if bad:
                j = bad[0]
                more = f" ({len(bad)} names differ)" if len(bad) > 1 else ""
                probs.append(f"field 'joints[{j}]': got {joints[j]!r}, expected {joint_names[j]!r}{more}; "
                             f"the arm's joints, in order, are {list(joint_names)}")
    params = doc.get("params")
    fields = base.leaf_names(ctrl.params_type)
    arrays = {}
    if isinstance(params, dict):
        unknown = sorted(set(params) - set(fields))
        missing = [f for f in fields if f not in params]
        if unknown:
            probs.append(f"field 'params': unknown field(s) {unknown}; {ctrl.name} expects {list(fields)}")
        if missing:
            probs.append(f"field 'params': missing field(s) {missing} of controller {ctrl.name!r}")
        bad_type = {e.absolute_path[1] for e in errors if len(e.absolute_path) >= 2 and e.absolute_path[0] == "params"}
        for f in fields:
            if f in params and f not in bad_type:
                a, pp = _values(f, params[f], nj, dtype)
                probs += pp
                if a is not None:
                    arrays[f] = a
    if probs:
        raise GainsError(probs[0] if len(probs) == 1 else f"{len(probs)} problems: " + "; ".join(probs))
    if not stability:
        return base.from_flat(ctrl.params_type, arrays)
    try:
        return base.params_from_dict(ctrl, arrays, nj, dtype)
    except ValueError as exc:  # the controller's own check names the gain
        raise GainsError(f"field 'params': {exc}") from exc


def save_gains(path, ctrl: base.Controller, params, joint_names, *, objective=None, meta=None) -> pathlib.Path:
    """Write atomically (temp file in the same folder, then rename), as strict JSON.

    Refuses (GainsError) params that load_gains would refuse for their form (not finite,
    wrong count); the stability check is left to load time.
    """
    from drsmc_jax import __version__
    units = CONTROLLER_UNITS.get(ctrl.name, {})  # "" only for a controller without a table (a wrapper)
    doc = {
        "schema": SCHEMA, "controller": ctrl.name, "joints": list(joint_names),
        "params": {f: np.asarray(v, np.float64).tolist() for f, v in base.to_flat(params).items()},
        "units": {f: units.get(f, "") for f in base.leaf_names(ctrl.params_type)},
        "objective": io_util.strict_json(objective, {"inf": "infeasible"}),
        "meta": io_util.strict_json({"package_version": __version__, **(meta or {})}),
    }
    try:
        check_gains_doc(doc, ctrl, len(doc["joints"]), dtype=np.float64, stability=False)
    except GainsError as exc:
        raise GainsError(f"not writing gains file '{path}': {exc}") from exc
    return io_util.write_json_atomic(path, doc)


def _read_doc(p: pathlib.Path):
    """The parsed JSON of a gains file, or GainsError saying why not."""
    if not p.is_file():
        raise GainsError(f"gains file not found: '{p}'")
    try:
        # NaN / Infinity parse (older files wrote them in "objective"); in params they are
        # refused by check_gains_doc with the field named. Duplicate keys are refused here.
        return json.loads(p.read_text(), object_pairs_hook=io_util.no_duplicate_keys)
    except UnicodeDecodeError as exc:
        raise GainsError(f"gains file '{p}' is not valid JSON: not UTF-8 text ({exc})") from exc
    except ValueError as exc:
        raise GainsError(f"gains file '{p}' is not valid JSON: {exc}") from exc


def file_controller(path) -> str | None:
    """The controller a gains file names, or None where it cannot be read (load_gains then
    says why): lets a CLI take the controller from the file when none is given."""
    try:
        doc = _read_doc(pathlib.Path(path))
    except (GainsError, OSError):
        return None
    c = doc.get("controller") if isinstance(doc, dict) else None
    return c if isinstance(c, str) else None


def load_gains(path, ctrl: base.Controller, nj, *, joint_names=None, dtype=None):
    """Read and validate a gains file for `ctrl`.

    nj: the arm (an Arm: joint names and count are checked) or its joint count (then pass
    joint_names= to check the names). dtype: of the returned params (default: JAX's).
    """
    p = pathlib.Path(path)
    doc = _read_doc(p)
    try:
        return check_gains_doc(doc, ctrl, nj, joint_names=joint_names, dtype=dtype)
    except GainsError as exc:
        raise GainsError(f"gains file '{p}': {exc}") from exc

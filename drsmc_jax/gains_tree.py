"""Units of every controller parameter, from the control laws, one table per params part
(the parts of drsmc_jax.controllers, checked to match), and a controller's gains with
their units: {part: {field: {"value", "unit"}}} (`nested`, `flat`) with dotted names
("td.r0") at the boundaries (`to_dotted`, `from_dotted`). The gains file keeps flat
"params" and "units" by leaf name (drsmc_jax.gains)."""
from __future__ import annotations

from drsmc_jax.controllers import base


def _error(msg: str):
    from drsmc_jax.gains import GainsError  # gains imports this module
    return GainsError(msg)

# Units from the control laws (angles rad, torque Nm, time s; "1": dimensionless), one
# table per part of a controller, shared between the controllers that use that part.
_TD = {"r0": "rad/s^2", "h0": "s", "c": "1", "r1": "rad/s^3", "c2": "1"}  # td.fhan's r, h; c x2 rad/s
_ESO = {"beta1": "1/s", "beta2": "1/s^2", "beta3": "1/s^3"}  # each beta_i e adds to d z_i/dt
_SLIDING = {"c1": "1/s", "xi": "rad/s^2", "k": "1/s", "phi": "rad/s"}  # s = c1 e1 + e2 is rad/s
_FILTER = {"tf": "s"}  # dt / (tf + dt)
_FEEDFORWARD = {"kf": "1"}  # scales a torque into a torque
_PID_LAW = {"kp": "Nm/rad", "ki": "Nm/(rad s)", "kd": "Nm s/rad"}
_LADRC_LAW = {"b0": "rad/(Nm s^2)", "kp": "1/s^2", "kd": "1/s"}  # (u0 - z3) / b0 is Nm
_DRSMC_BOUND = {"sigma3": "rad/s^2", "f_u": "rad/s^2", "f_l": "rad/s^2",  # added to the acceleration
                "tau_z1": "s", "t0": "s"}  # exp(-t / tau_z1), t < t0
# controller -> group -> field -> unit; the groups of `nested`, in this order.
GROUPS = {
    "pid": {"law": _PID_LAW, "filter": _FILTER},
    "ladrc": {"td": _TD, "eso": _ESO, "law": _LADRC_LAW, "feedforward": _FEEDFORWARD},
    "smc": {"td": _TD, "law": _SLIDING, "filter": _FILTER, "feedforward": _FEEDFORWARD},
    "drsmc": {"td": _TD, "eso": _ESO, "law": _SLIDING, "bound": _DRSMC_BOUND, "feedforward": _FEEDFORWARD},
}
CONTROLLER_UNITS = {c: {f: u for g in groups.values() for f, u in g.items()} for c, groups in GROUPS.items()}
UNITS = CONTROLLER_UNITS["pid"]  # the PID's, as before


def _groups(ctrl: base.Controller) -> dict:
    """GROUPS[ctrl.name], checked to be ctrl's params parts, each with its fields, in order."""
    if ctrl.name not in GROUPS:
        raise _error(f"no unit table for controller {ctrl.name!r}; known: {sorted(GROUPS)}")
    groups = GROUPS[ctrl.name]
    want = {g: list(fs) for g, fs in groups.items()}
    have = {g: list(t._fields) for g, t in base.parts(ctrl.params_type).items()}
    if list(want.items()) != list(have.items()):
        raise _error(f"the unit groups of {ctrl.name!r} are {want}, its params parts are {have}")
    return groups


def nested(ctrl: base.Controller, params) -> dict:
    """params as {group: {field: {"value": value, "unit": unit}}}, groups in GROUPS order.

    Values are params' own (not copied, any array type); `flat` is the inverse.
    """
    return {g: {f: {"value": getattr(getattr(params, g), f), "unit": u} for f, u in fs.items()}
            for g, fs in _groups(ctrl).items()}


def flat(ctrl: base.Controller, tree: dict):
    """Inverse of `nested`: ctrl.params_type from the tree's values (as given, unchecked).

    Raises GainsError naming each missing, unknown or malformed leaf and each unit that
    is not the field's (a value in other units would be read wrongly).
    """
    want = {f"{g}.{f}": u for g, fs in _groups(ctrl).items() for f, u in fs.items()}
    got = to_dotted(tree)
    probs = [f"unknown field '{k}'" for k in got if k not in want]
    probs += [f"missing field '{k}'" for k in want if k not in got]
    for k, leaf in got.items():
        if k not in want:
            continue
        if not (isinstance(leaf, dict) and set(leaf) == {"value", "unit"}):
            probs.append(f"field '{k}': expected {{'value': .., 'unit': ..}}, got {type(leaf).__name__}")
        elif leaf["unit"] != want[k]:
            probs.append(f"field '{k}': unit {leaf['unit']!r}, expected {want[k]!r}")
    if probs:
        raise _error(f"{ctrl.name} gains tree: " + "; ".join(probs))
    return base.from_flat(ctrl.params_type, {k.split(".")[-1]: got[k]["value"] for k in want})


def _is_leaf(v) -> bool:
    return not isinstance(v, dict) or "value" in v


def to_dotted(tree: dict, prefix: str = "") -> dict:
    """{"td": {"r0": leaf}} -> {"td.r0": leaf}; a leaf is a non-dict or a dict with "value"."""
    out = {}
    for k, v in tree.items():
        if _is_leaf(v):
            out[prefix + k] = v
        else:
            out.update(to_dotted(v, f"{prefix}{k}."))
    return out


def from_dotted(flat_names: dict) -> dict:
    """Inverse of `to_dotted`: {"td.r0": leaf} -> {"td": {"r0": leaf}}."""
    out: dict = {}
    for name, v in flat_names.items():
        *path, last = name.split(".")
        node = out
        for i, part in enumerate(path):
            node = node.setdefault(part, {})
            if _is_leaf(node):
                raise _error(f"name '{name}': '{'.'.join(path[:i + 1])}' is already a value")
        if last in node:
            raise _error(f"name '{name}' is given twice or is also a group")
        node[last] = v
    return out

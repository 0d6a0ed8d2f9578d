"""Gains units, the save/load round trip and the nested view (no rollouts)."""
import json

import jax
import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, gains
from drsmc_jax.controllers import base as cbase
from drsmc_jax.controllers import drsmc as drsmc_mod
from drsmc_jax.controllers import ladrc as ladrc_mod
from drsmc_jax.controllers import smc as smc_mod
from drsmc_jax.eso import ESOParams
from drsmc_jax.gains import GainsError, load_gains, save_gains
from drsmc_jax.td import TDParams

NAMES = controllers.names()


@pytest.fixture(scope="module")
def made(cfg, arm):
    """name -> (controller, its config default gains); cfg is load_config(None, [])."""
    out = {}
    for name in NAMES:
        c = controllers.make(name, arm)
        out[name] = (c, cfglib.default_gains(cfg, c, arm.nj, arm))
    return out


def test_registered_controllers_are_the_tabled_ones():
    assert set(NAMES) == set(gains.GROUPS) == {"pid", "ladrc", "smc", "drsmc"}


@pytest.mark.parametrize("name", NAMES)
def test_every_field_has_a_unit_and_the_file_writes_it(tmp_path, made, arm, name):
    c, p = made[name]
    units = gains.CONTROLLER_UNITS[name]
    assert tuple(units) == cbase.leaf_names(c.params_type)  # no extra, pytree order
    assert all(isinstance(u, str) and u for u in units.values()), units
    doc = json.loads(save_gains(tmp_path / f"{name}.json", c, p, arm.joint_names).read_text())
    assert doc["units"] == units and set(doc["units"]) == set(doc["params"])


def test_unit_values_from_the_laws():
    u = gains.CONTROLLER_UNITS
    assert gains.UNITS == {"kp": "Nm/rad", "ki": "Nm/(rad s)", "kd": "Nm s/rad", "tf": "s"} == u["pid"]
    td = {"r0": "rad/s^2", "h0": "s", "c": "1", "r1": "rad/s^3", "c2": "1"}
    eso = {"beta1": "1/s", "beta2": "1/s^2", "beta3": "1/s^3"}
    law = {"c1": "1/s", "xi": "rad/s^2", "k": "1/s", "phi": "rad/s"}
    assert set(td) == set(TDParams._fields) and set(eso) == set(ESOParams._fields)
    assert u["ladrc"] == {**td, **eso, "b0": "rad/(Nm s^2)", "kp": "1/s^2", "kd": "1/s", "kf": "1"}
    assert u["smc"] == {**td, **law, "tf": "s", "kf": "1"}
    assert u["drsmc"] == {**td, **eso, **law, "sigma3": "rad/s^2", "f_u": "rad/s^2", "f_l": "rad/s^2",
                          "tau_z1": "s", "t0": "s", "kf": "1"}
    # one table per part: the controllers share the TD's and the sliding law's objects
    assert gains.GROUPS["ladrc"]["td"] is gains.GROUPS["smc"]["td"] is gains.GROUPS["drsmc"]["td"]
    assert gains.GROUPS["smc"]["law"] is gains.GROUPS["drsmc"]["law"]


@pytest.mark.parametrize("name", NAMES)
def test_save_load_roundtrip_is_exact(tmp_path, made, arm, name):
    c, p = made[name]
    back = load_gains(save_gains(tmp_path / f"{name}.json", c, p, arm.joint_names), c, arm)
    assert type(back) is c.params_type and jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(p)
    for f in cbase.leaf_names(c.params_type):
        a, b = np.asarray(cbase.get(p, f)), np.asarray(cbase.get(back, f))
        assert a.shape == b.shape == (arm.nj,) and a.dtype == b.dtype, f
        np.testing.assert_array_equal(b, a, err_msg=f)


@pytest.mark.parametrize("name", NAMES)
def test_nested_partitions_and_inverts(made, name):
    c, p = made[name]
    tree = gains.nested(c, p)
    assert list(tree) == list(gains.GROUPS[name])
    leaves = [f for g in tree.values() for f in g]
    assert tuple(leaves) == cbase.leaf_names(c.params_type)
    for g, fs in tree.items():  # the tree is the params' own parts
        for f, leaf in fs.items():
            assert leaf["value"] is getattr(getattr(p, g), f) and leaf["unit"] == gains.CONTROLLER_UNITS[name][f]
    back = gains.flat(c, tree)
    assert type(back) is c.params_type
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(p)):
        assert a is b
    dotted = gains.to_dotted(tree)
    assert len(dotted) == len(leaves) and all(k.count(".") == 1 for k in dotted)
    assert gains.from_dotted(dotted) == tree
    assert gains.flat(c, gains.from_dotted(dotted)) == back


def test_groups_follow_the_laws():
    g = gains.GROUPS
    assert set(g["drsmc"]["td"]) == set(TDParams._fields)
    assert set(g["drsmc"]["eso"]) == set(ESOParams._fields)
    assert set(g["drsmc"]["bound"]) == {"sigma3", "f_u", "f_l", "tau_z1", "t0"}
    assert set(g["ladrc"]["law"]) == {"b0", "kp", "kd"} and set(g["pid"]["law"]) == {"kp", "ki", "kd"}
    # the parts are shared types, not copies of their fields
    assert cbase.parts(ladrc_mod.LADRCParams)["td"] is cbase.parts(smc_mod.SMCParams)["td"] is TDParams
    assert cbase.parts(ladrc_mod.LADRCParams)["eso"] is cbase.parts(drsmc_mod.DRSMCParams)["eso"] is ESOParams
    assert cbase.parts(smc_mod.SMCParams)["law"] is cbase.parts(drsmc_mod.DRSMCParams)["law"]


def test_flat_refuses_a_wrong_tree(made):
    c, p = made["drsmc"]
    tree = gains.nested(c, p)
    tree["td"].pop("r0")
    tree["law"]["xi"]["unit"] = "Nm"
    tree["law"]["kk"] = {"value": 1.0, "unit": "1"}
    tree["eso"]["beta1"] = 3.0
    with pytest.raises(GainsError) as exc:
        gains.flat(c, tree)
    msg = str(exc.value)
    for part in ("missing field 'td.r0'", "unknown field 'law.kk'", "field 'law.xi': unit 'Nm', expected 'rad/s^2'",
                 "field 'eso.beta1': expected"):
        assert part in msg, msg
    with pytest.raises(GainsError, match="no unit table for controller 'pid\\+g'"):
        gains.nested(c._replace(name="pid+g"), p)
    with pytest.raises(GainsError, match="'td.r0' is already a value"):
        gains.from_dotted({"td.r0": 1.0, "td.r0.x": 2.0})


def test_a_missing_field_is_reported_once(arm, pid):
    # jsonschema gives one "required" error per missing field; each must not list them all again
    with pytest.raises(GainsError) as exc:
        gains.check_gains_doc({"controller": "pid", "gains": {}}, pid, arm)
    msg = str(exc.value)
    for field in ("schema", "joints", "params"):
        assert msg.count(f"missing field '{field}'") == 1, msg
    assert "unknown field 'gains'" in msg

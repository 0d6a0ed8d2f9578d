"""Plants as data (robust.py) against plants built the ordinary way (one Arm each)."""
import dataclasses

import jax
import numpy as np
import pytest
from mujoco import mjx

from drsmc_jax import config as cfglib
from drsmc_jax import robust
from drsmc_jax.loop import make_rollout
from drsmc_jax.nominal import perturbed_model
from drsmc_jax.twin import twin_arm

T = 150


def test_one_compiled_rollout_covers_perturbed_plants_and_the_twin(arm, cfg, pid, pid_gains):
    sc, _ = cfglib.scenario_from_config(cfg, "square", arm)
    base = robust.plant_params(arm)
    tw = twin_arm(arm)
    plants = robust.stack([robust.perturb(base, 1.1, 0.7), robust.plant_params(tw), base])
    run = jax.jit(jax.vmap(robust.make_plant_rollout(arm, pid, T, sensor=cfglib.sensor_from_config(cfg), record=("q", "dq")), in_axes=(None, None, 0)))
    tr = run(pid_gains, sc, plants)
    # the same three plants, each its own Arm and its own compiled rollout
    m = perturbed_model(arm, 1.1, 1.1)
    m.dof_damping[:] = arm.fc2 * 0.7
    heavy = dataclasses.replace(arm, mj_model=m, mjx_model=mjx.put_model(m), fc1=arm.fc1 * 0.7, fc2=arm.fc2 * 0.7)
    for i, a in enumerate((heavy, tw, arm)):
        ref = jax.jit(make_rollout(a, pid, T, sensor=cfglib.sensor_from_config(cfg), record=("q", "dq")))(pid_gains, sc)
        np.testing.assert_allclose(np.asarray(tr.q[i]), np.asarray(ref.q), rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(tr.dq[i]), np.asarray(ref.dq), rtol=0, atol=1e-8)
    # the perturbations matter: a heavier, less damped arm tracks differently
    assert np.max(np.abs(np.asarray(tr.q[0] - tr.q[2]))) > 1e-4
    assert np.max(np.abs(np.asarray(tr.q[1] - tr.q[2]))) > 1e-4


def test_grid_labels_and_bad_scales(arm):
    base = robust.plant_params(arm)
    labels, g = robust.grid(base, (0.9, 1.1), (0.7, 1.0, 1.3))
    assert len(labels) == 6 and g.body_mass.shape == (6, arm.mj_model.nbody)
    i = labels.index({"mass_scale": 1.1, "friction_scale": 0.7})
    np.testing.assert_allclose(g.body_mass[i, 1:], 1.1 * arm.mj_model.body_mass[1:])
    np.testing.assert_allclose(g.fc2[i], 0.7 * arm.fc2)
    assert g.body_mass[i, 0] == arm.mj_model.body_mass[0]  # the world body is not scaled
    with pytest.raises(ValueError, match="mass_scale > 0"):
        robust.perturb(base, 0.0, 1.0)
    with pytest.raises(ValueError, match="not mjx_model"):
        robust.make_plant_rollout(arm, None, 10, mjx_model=arm.mjx_model)

"""PID against a plain NumPy loop written from the textbook law."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import controllers
from drsmc_jax.controllers import base as cbase
from drsmc_jax.controllers.base import Obs
from drsmc_jax.gains import GainsError


def np_pid(kp, ki, kd, tf, umax, e_seq, dt):
    I = np.zeros_like(kp); e_prev = np.zeros_like(kp); dfilt = np.zeros_like(kp)
    out = []
    for k, e in enumerate(e_seq):
        de = (e - e_prev) / dt if k > 0 else np.zeros_like(e)
        a = dt / (tf + dt)
        dfilt = dfilt + a * (de - dfilt) if k > 0 else np.zeros_like(e)
        u_raw = kp * e + ki * I + kd * dfilt
        u = np.clip(u_raw, -umax, umax)
        for j in range(len(e)):
            if not (abs(u_raw[j]) >= umax[j] and e[j] * u_raw[j] > 0):
                I[j] += e[j] * dt
        e_prev = e.copy()
        out.append(u)
    return np.array(out)


def test_pid_matches_numpy_with_saturation(arm, pid, rng):
    B, T = 4, 300
    kp = rng.uniform(50, 2000, (B, 6)); ki = rng.uniform(0, 800, (B, 6)); kd = rng.uniform(0, 50, (B, 6))
    tf = rng.uniform(0, 0.01, (B, 6))
    params = cbase.from_flat(pid.params_type, dict(kp=kp, ki=ki, kd=kd, tf=tf))
    q_ref = rng.uniform(-0.3, 0.3, (B, T, 6)); q = rng.uniform(-0.3, 0.3, (B, T, 6))

    def run(p, qr, qm):
        def body(s, x):
            k, a, b = x
            u, s, _ = pid.update(p, s, Obs(k * arm.dt, k, b, a))
            return s, u
        return jax.lax.scan(body, pid.init(p, qm[0]), (jnp.arange(T), qr, qm))[1]

    got = np.asarray(jax.jit(jax.vmap(run))(params, q_ref, q))
    sat = 0
    for b in range(B):
        want = np_pid(kp[b], ki[b], kd[b], tf[b], arm.rated_torque, q_ref[b] - q[b], arm.dt)
        np.testing.assert_allclose(got[b], want, rtol=1e-12, atol=1e-10)
        sat += np.sum(np.abs(want) >= arm.rated_torque - 1e-9)
    assert sat > 0  # the clip and anti-windup paths were exercised


def test_pid_gain_validation(pid):
    with pytest.raises(ValueError, match="'kp' must be >= 0"):
        controllers.params_from_dict(pid, dict(kp=-1.0, ki=0, kd=0, tf=0), 6)
    with pytest.raises(ValueError, match="missing field"):
        controllers.params_from_dict(pid, dict(kp=1.0, ki=0, kd=0), 6)
    with pytest.raises(ValueError, match="'kd' has 3 values, the arm has 6"):
        controllers.params_from_dict(pid, dict(kp=1.0, ki=0, kd=[1, 2, 3], tf=0), 6)
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        controllers.make("nope", None)


def test_gains_file_roundtrip_and_refusals(tmp_path, pid, pid_gains, arm):
    import json
    from drsmc_jax.gains import load_gains, save_gains
    p = save_gains(tmp_path / "g.json", pid, pid_gains, arm.joint_names, meta={"seed": 1})
    back = load_gains(p, pid, arm.nj)
    for a, b in zip(back, pid_gains):
        np.testing.assert_array_equal(a, b)
    doc = json.loads(p.read_text())
    assert doc["schema"] == "drsmc-gains/1" and doc["units"]["kp"] == "Nm/rad"

    def bad(mod, match):
        d = json.loads(p.read_text()); mod(d)
        q = tmp_path / "bad.json"; q.write_text(json.dumps(d))
        with pytest.raises(GainsError, match=match):
            load_gains(q, pid, arm.nj)

    bad(lambda d: d.update(controller="drsmc"), "is for controller 'drsmc', not 'pid'")
    bad(lambda d: d.update(joints=d["joints"][:5]), "has 5 joints but the arm has 6")
    bad(lambda d: d["params"].pop("ki"), r"missing field\(s\) \['ki'\]")
    bad(lambda d: d.pop("schema"), "missing field 'schema'")
    bad(lambda d: d["params"].update(kp=[-1] * 6), "'kp' must be >= 0")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(GainsError, match="not valid JSON"):
        load_gains(tmp_path / "x.json", pid, arm.nj)
    with pytest.raises(GainsError, match="gains file not found"):
        load_gains(tmp_path / "missing.json", pid, arm.nj)

"""Hardware twin, actuator logs and the actuation network."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import actuation_net as an
from drsmc_jax import actuator_data
from drsmc_jax.twin import TwinConfig, twin_actuator, twin_arm


def test_twin_actuator_matches_numpy(arm, rng):
    cfg = TwinConfig(delay_steps=3, current_tau=0.004, noise_frac=0.0, ripple_frac=0.02, ripple_cycles=30.0)
    act = twin_actuator(arm, cfg)
    T = 200
    cmd = rng.uniform(-1.2, 1.2, (T, arm.nj)) * arm.rated_torque
    qv = rng.uniform(-1, 1, (T, arm.nj))

    def run(c, v):
        def body(s, x):
            tau, s = act.apply(s, *x)
            return s, tau
        return jax.lax.scan(body, act.init(arm.nj, jnp.float64), (c, v))[1]

    got = np.asarray(jax.jit(run)(cmd, qv))
    a = arm.dt / (cfg.current_tau + arm.dt)
    buf = [np.zeros(arm.nj)] * 3
    lag, q = np.zeros(arm.nj), np.zeros(arm.nj)
    for k in range(T):
        u = np.clip(cmd[k], -arm.rated_torque, arm.rated_torque)
        out = buf.pop(0); buf.append(u)
        lag = lag + a * (out - lag)
        q = q + qv[k] * arm.dt
        want = np.clip(lag + 0.02 * arm.rated_torque * np.sin(30.0 * q), -arm.rated_torque, arm.rated_torque)
        np.testing.assert_allclose(got[k], want, rtol=1e-12, atol=1e-12)


def test_twin_plant_matches_c_with_stribeck(arm, rng):
    import mujoco
    from drsmc_jax.plant import PlantState, physics_step
    from tests.refs import c_physics_step
    tw = twin_arm(arm)
    assert tw.mj_model.body_mass[-1] > arm.mj_model.body_mass[-1]
    q0 = rng.uniform(-1, 1, arm.nj)
    taus = 0.2 * arm.rated_torque * np.sin(np.arange(400)[:, None] * 0.01 * rng.uniform(1, 3, arm.nj))
    def body(s, u):
        s = physics_step(tw, s, u)
        return s, s.qpos
    q = np.asarray(jax.jit(lambda s, u: jax.lax.scan(body, s, u)[1])(PlantState(jnp.asarray(q0), jnp.zeros(arm.nj)), taus))
    d = mujoco.MjData(tw.mj_model); d.qpos[:] = q0
    qc = []
    for u in taus:
        c_physics_step(tw, d, u); qc.append(d.qpos.copy())
    np.testing.assert_allclose(q, np.array(qc), atol=1e-8)


@pytest.fixture(scope="module")
def twin_log(cfg):
    from drsmc_jax.excitation import collect
    log, q, div = collect(cfg, runs=10, seconds=2.0, seed=0)
    assert not div.any()
    return log


def test_network_beats_ideal_on_twin_data(twin_log, tmp_path):
    res = actuator_data.train(twin_log, epochs=12, steps_per_epoch=60, batch=512, progress=False)
    v = res.val
    # the twin's drives delay and lag the command: the ideal model is clearly worse
    assert np.all(v["mae"] < 0.8 * v["mae_ideal"]), (v["mae"], v["mae_ideal"])
    p = an.save(tmp_path / "net.npz", res.net)
    net = an.load(p, 6)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(4, an.HISTORY, 6)), jnp.float32)
    np.testing.assert_allclose(an.predict(net, x, x), an.predict(res.net, x, x), rtol=1e-6)


def test_mlp_actuator_in_loop_uses_history_and_is_differentiable(arm):
    net = an.ActuationNet(an.init_params(jax.random.PRNGKey(0), arm.nj), an.Norm(
        jnp.zeros((arm.nj, 20)), jnp.ones((arm.nj, 20)), jnp.zeros(arm.nj), jnp.ones(arm.nj)), 10, 1000.0,
        arm.joint_names)
    act = an.mlp_actuator(net, np.full(arm.nj, 1e9))
    rng = np.random.default_rng(0)
    cmd = rng.normal(size=(15, arm.nj)); qv = rng.normal(size=(15, arm.nj))
    s = act.init(arm.nj, jnp.float64)
    for k in range(15):
        tau, s = act.apply(s, jnp.asarray(cmd[k]), jnp.asarray(qv[k]))
    want = an.predict(net, jnp.asarray(cmd[-10:]), jnp.asarray(qv[-10:]))
    np.testing.assert_allclose(tau, want, rtol=1e-10)
    f = lambda c: jnp.sum(an.predict(net, c, jnp.asarray(qv[-10:])) ** 2)
    c0 = jnp.asarray(cmd[-10:])
    g = jax.grad(f)(c0)
    dv = jnp.asarray(rng.normal(size=c0.shape))
    fd = (f(c0 + 1e-5 * dv) - f(c0 - 1e-5 * dv)) / 2e-5
    np.testing.assert_allclose(jnp.sum(g * dv), fd, rtol=1e-5)


def _write_csv(path, T=6000, nj=2, rate=1000.0, delay=2, nan_at=None, drop=None, bad_time=False):
    """A 'real robot' log written without project code: delivered = lagged, delayed command."""
    rng = np.random.default_rng(1)
    cmd = np.zeros((T, nj)); t = np.arange(T) / rate
    for j in range(nj):
        level = 0.0
        for k in range(T):
            if k % 150 == 0:
                level = rng.uniform(-5, 5)
            cmd[k, j] = level + 0.3 * np.sin(2 * np.pi * 3 * t[k])
    tau = np.zeros_like(cmd)
    for k in range(T):
        src = cmd[k - delay] if k >= delay else np.zeros(nj)
        tau[k] = (tau[k - 1] if k else 0) + 0.3 * (src - (tau[k - 1] if k else 0))
    qvel = 0.5 * np.sin(2 * np.pi * 0.7 * t[:, None] + np.arange(nj))  # bounded, unrelated to tau
    cols = ["time"] + [f"{c}_{j + 1}" for c in ("tau_cmd", "qvel", "tau") for j in range(nj)]
    if drop:
        cols.remove(drop)
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for k in range(T):
            vals = {"time": t[k] * (1.5 if bad_time else 1.0)}
            for j in range(nj):
                vals[f"tau_cmd_{j + 1}"], vals[f"qvel_{j + 1}"], vals[f"tau_{j + 1}"] = cmd[k, j], qvel[k, j], tau[k, j]
            row = [("nan" if (nan_at == (k, c)) else f"{float(vals[c]):.10g}") for c in cols]
            f.write(",".join(row) + "\n")


def test_train_from_hand_written_csv(tmp_path, capsys):
    from train import train_actuator
    p = tmp_path / "robot.csv"
    _write_csv(p)
    res = train_actuator.main(["--data", str(p), "--out", str(tmp_path / "net.npz"), "--epochs", "15",
                               "--steps-per-epoch", "80", "--batch", "256", "--no-progress",
                               "--plot", str(tmp_path / "fig3.png")])
    assert np.all(res.val["mae"] < 0.7 * res.val["mae_ideal"])
    assert "MAE" in capsys.readouterr().out and (tmp_path / "fig3.png").is_file()


def test_bad_logs_are_refused(tmp_path, capsys):
    from train import train_actuator
    cases = [
        (dict(drop="qvel_2"), "missing column(s) ['qvel_2']"),
        (dict(nan_at=(10, "tau_1")), "'tau' has 1 NaN/inf values"),
        (dict(bad_time=True, rate=1000.0), "logged at 666.667 Hz, but the controller runs at 1000 Hz"),
    ]
    for kw, msg in cases:
        p = tmp_path / "bad.csv"
        _write_csv(p, T=300, **kw)
        with pytest.raises(SystemExit):
            train_actuator.main(["--data", str(p), "--out", str(tmp_path / "n.npz"), "--no-progress"])
        assert msg in capsys.readouterr().err, msg
    with pytest.raises(actuator_data.LogError, match="not 1/1000 Hz"):
        _write_csv(tmp_path / "t.csv", T=300, bad_time=True)
        actuator_data.read_log(tmp_path / "t.csv", rate_hz=1000.0)
    np.savez(tmp_path / "x.npz", tau_cmd=np.zeros((10, 2)), tau=np.zeros((10, 2)))
    with pytest.raises(actuator_data.LogError, match=r"missing array\(s\) \['qvel'\]"):
        actuator_data.read_log(tmp_path / "x.npz", rate_hz=1000.0)


def test_a_file_that_is_no_npz_archive_is_named_so(tmp_path):
    # numpy's own message for these is about pickles, which says nothing to the user
    (tmp_path / "junk.npz").write_text("not an archive")
    np.save(tmp_path / "plain.npy", np.zeros(3))
    for f in ("junk.npz", "plain.npy"):
        with pytest.raises(ValueError, match=r"is not an actuation network file: not an \.npz \(zip\) archive"):
            an.load(tmp_path / f)
        with pytest.raises(actuator_data.LogError, match=r"is not an NPZ or CSV log: not an \.npz \(zip\) archive"):
            actuator_data.read_log(tmp_path / f)


def test_train_cli_leaves_its_defaults_to_the_library():
    """train.train_actuator passes only what the user set; its help quotes the library's values."""
    import inspect

    from train import train_actuator
    p = train_actuator.build_parser()
    lib = inspect.signature(actuator_data.train).parameters
    for opt in ("epochs", "batch", "lr", "patience"):
        act = next(a for a in p._actions if a.dest == opt)
        assert act.default is None, opt
        assert f"(default: {lib[opt].default:g}," in act.help.replace("2e-3", f"{2e-3:g}"), (opt, act.help)

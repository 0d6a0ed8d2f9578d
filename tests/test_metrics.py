"""Metrics against loop-based NumPy references on synthetic responses."""
import jax
import numpy as np

from drsmc_jax import metrics

DT = 1e-3


def np_step(y, yref, k0, k1, band=0.02, ss=None):
    n = k1 - k0
    ss = ss or max(1, n // 10)
    out = {k: np.zeros(y.shape[1]) for k in ("rise_time", "settling_time", "overshoot", "ess")}
    for j in range(y.shape[1]):
        start = yref[k0 - 1, j] if k0 > 0 else y[0, j]
        target = yref[k0, j]
        step = target - start
        rise = np.inf
        for i in range(n):
            if (y[k0 + i, j] - start) / step >= 0.9:
                rise = i * DT
                break
        settle = 0.0
        for i in range(n - 1, -1, -1):
            if abs(y[k0 + i, j] - target) > band * abs(step):
                settle = np.inf if i == n - 1 else (i + 1) * DT
                break
        over = max(0.0, max((y[k0 + i, j] - target) / step for i in range(n))) * 100
        ess = np.mean([abs(y[k0 + i, j] - target) for i in range(n - ss, n)])
        out["rise_time"][j], out["settling_time"][j], out["overshoot"][j], out["ess"][j] = rise, settle, over, ess
    return out


def second_order(t, zeta, wn, amp):
    wd = wn * np.sqrt(1 - zeta ** 2)
    return amp * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta ** 2) * np.sin(wd * t)))


def test_step_metrics_match_numpy_batched(rng):
    T, k0, k1 = 1500, 100, 1400
    t = np.arange(T) * DT
    batch = []
    refs = []
    for b in range(3):
        zeta = rng.uniform(0.3, 0.95, 4); wn = rng.uniform(10, 40, 4); amp = rng.uniform(-0.4, 0.4, 4)
        y = np.where(t[:, None] >= t[k0], second_order(np.maximum(t - t[k0], 0)[:, None], zeta, wn, amp), 0.0)
        y = y + 1e-4 * rng.normal(size=y.shape)
        yref = np.where(t[:, None] >= t[k0], amp, 0.0) * np.ones((T, 4))
        batch.append(y); refs.append(yref)
    y, yref = np.array(batch), np.array(refs)
    got = jax.jit(lambda a, b: metrics.step_metrics(a, b, DT, k0, k1))(y, yref)
    for b in range(3):
        want = np_step(y[b], yref[b], k0, k1)
        for k in want:
            np.testing.assert_allclose(np.asarray(got[k])[b], want[k], rtol=1e-12, atol=1e-15, err_msg=k)
    # analytic check: overshoot of an underdamped 2nd-order step
    zeta, wn = 0.5, 20.0
    y1 = second_order(t[:, None], np.array([zeta]), np.array([wn]), np.array([1.0]))
    m = metrics.step_metrics(y1, np.ones((T, 1)), DT, 0, T)
    np.testing.assert_allclose(m["overshoot"], 100 * np.exp(-np.pi * zeta / np.sqrt(1 - zeta ** 2)), rtol=1e-3)
    # a response that never settles reports inf
    never = metrics.step_metrics(np.zeros((T, 1)), np.ones((T, 1)), DT, 0, T)
    assert np.isinf(never["settling_time"][0]) and np.isinf(never["rise_time"][0])


def np_dist(e, t1, cycle, nc=10):
    T = e.shape[0]
    k1, N = int(round(t1 / DT)), int(round(cycle / DT))
    mp = np.abs(e[k1:]).max(0)
    pp, ma = [], []
    for c in range(nc):
        seg = e[T - (nc - c) * N: T - (nc - c - 1) * N]
        pp.append(seg.max(0) - seg.min(0))
        ma.append(np.abs(seg))
    return mp, np.mean(pp, 0), np.concatenate(ma).mean(0)


def test_disturbance_metrics_match_numpy(rng):
    T = 3500
    t = np.arange(T) * DT
    e = np.where(t[:, None] >= 0.5, 0.01 * np.sin(2 * np.pi * 4 * t[:, None] + rng.uniform(0, 3, 6)) + 0.002, 0)
    e = e + 1e-4 * rng.normal(size=e.shape)
    got = jax.jit(lambda x: metrics.disturbance_metrics(x, DT, 0.5, 0.25))(e)
    mp, pp, ma = np_dist(e, 0.5, 0.25)
    np.testing.assert_allclose(got["M_p"], mp, rtol=1e-12)
    np.testing.assert_allclose(got["M_pp"], pp, rtol=1e-12)
    np.testing.assert_allclose(got["M_a"], ma, rtol=1e-12)
    np.testing.assert_allclose(got["M_pp"], 0.02, rtol=0.05)  # peak-to-valley of the sine


def test_iae_ise_chattering(rng):
    e = rng.normal(size=(2, 500, 6)); tau = rng.normal(size=(2, 500, 6))
    np.testing.assert_allclose(metrics.iae(e, DT), np.abs(e).sum(1) * DT, rtol=1e-12)
    np.testing.assert_allclose(metrics.ise(e, DT), (e ** 2).sum(1) * DT, rtol=1e-12)
    want = np.array([[np.mean([abs(tau[b, k, j] - tau[b, k - 1, j]) for k in range(1, 500)]) for j in range(6)] for b in range(2)])
    np.testing.assert_allclose(metrics.chattering(tau), want, rtol=1e-12)


# ------------------------------------------------------------ error conventions (evaluate)
def _spec(**kw):
    from drsmc_jax import config as cfglib
    from drsmc_jax.scenario import ScenarioSpec
    return ScenarioSpec.parse("test", {"horizon_s": 1.0, **kw}, cfglib.load_config()["scenario_defaults"])


SQUARE = _spec(form="square", freq=0.5, t0=0.0, dist_tq_frac=0.0)
DIST = _spec(form="sine", freq=1.0, t0=0.0, dist_tq_frac=0.25, dist_freq=4.0, dist_t1=0.5)


def _trace(q, q_ref, q_meas, q_law, tau):
    from drsmc_jax.loop import Trace
    return Trace(q=q, dq=None, q_meas=q_meas, q_ref=q_ref, q_law=q_law, dq_law=None, tau_cmd=None, tau=tau,
                 dist=None, aux=None, diverged=np.asarray(False))


def _responses(rng, T=2000):
    t = np.arange(T) * DT
    amp = rng.uniform(0.1, 0.3, 6)
    q_ref = np.where(t[:, None] < 1.0, amp, 0.0) * np.ones((T, 6))  # square: up at 0, down at 1 s
    q = second_order(t[:, None], rng.uniform(0.5, 0.9, 6), rng.uniform(15, 30, 6), amp) * (t[:, None] < 1.0)
    q = q + 2e-3 * np.sin(2 * np.pi * 4 * t)[:, None] * (t[:, None] >= 0.5)
    tau = rng.normal(size=(T, 6))
    return t, q_ref, q, tau


def test_paper_and_raw_conventions_agree_when_law_ref_is_qd_and_sensor_is_ideal(rng):
    from drsmc_jax import evaluate
    _, q_ref, q, tau = _responses(rng)
    tr = _trace(q, q_ref, q_meas=q, q_law=q_ref, tau=tau)  # PID without sensor noise or delay
    for sc in (SQUARE, DIST):
        both = evaluate.both_conventions(tr, sc, DT)
        assert set(both) == {"paper", "raw"} and set(both["paper"]) == set(both["raw"])
        for k in both["raw"]:
            np.testing.assert_allclose(both["paper"][k], both["raw"][k], rtol=1e-12, atol=1e-15, err_msg=k)
    assert {"M_p", "M_pp", "M_a"} <= set(both["paper"])
    step = evaluate.scenario_metrics(tr, SQUARE, DT, "paper")
    assert {"rise_time", "settling_time", "overshoot", "ess"} <= set(step)


def test_paper_convention_is_law_reference_against_measured_angle(rng):
    from drsmc_jax import evaluate
    _, q_ref, q, tau = _responses(rng)
    q_law = np.zeros_like(q_ref)  # a lagging TD: first-order filter of q_ref
    for k in range(1, len(q_ref)):
        q_law[k] = q_law[k - 1] + 0.05 * (q_ref[k] - q_law[k - 1])
    q_meas = np.concatenate([q[:1], q[:-1]]) + 1e-5 * rng.normal(size=q.shape)  # 1-step delay + noise
    tr = _trace(q, q_ref, q_meas, q_law, tau)
    e1, e = q_law - q_meas, q_ref - q
    paper = evaluate.scenario_metrics(tr, SQUARE.replace(dist_tq_frac=0.25, dist_t1=0.5), DT, "paper")
    raw = evaluate.scenario_metrics(tr, SQUARE.replace(dist_tq_frac=0.25, dist_t1=0.5), DT, "raw")
    np.testing.assert_allclose(paper["iae"], metrics.iae(e1, DT), rtol=1e-12)
    np.testing.assert_allclose(paper["ise"], metrics.ise(e1, DT), rtol=1e-12)
    np.testing.assert_allclose(raw["iae"], metrics.iae(e, DT), rtol=1e-12)
    for k, v in metrics.disturbance_metrics(e1, DT, 0.5, 0.25).items():
        np.testing.assert_allclose(paper[k], v, rtol=1e-12, err_msg=k)
    for k, v in metrics.disturbance_metrics(e, DT, 0.5, 0.25).items():
        np.testing.assert_allclose(raw[k], v, rtol=1e-12, err_msg=k)
    # step shape: the measured angle against the q_d step; e_ss of e1 over the window's last 10 %
    step = metrics.step_metrics(q_meas, q_ref, DT, 0, 1000)
    for k in ("rise_time", "settling_time", "overshoot"):
        np.testing.assert_allclose(paper[k], step[k], rtol=1e-12, err_msg=k)
    np.testing.assert_allclose(paper["ess"], np.abs(e1[900:1000]).mean(0), rtol=1e-12)
    np.testing.assert_allclose(raw["ess"], np.abs(e[900:1000]).mean(0), rtol=1e-12)
    np.testing.assert_array_equal(paper["chattering"], raw["chattering"])  # the torque's, in both
    assert np.all(paper["iae"] != raw["iae"]) and np.all(paper["M_p"] != raw["M_p"])


def test_convention_names_and_missing_fields_are_refused(rng):
    import pytest
    from drsmc_jax import evaluate
    _, q_ref, q, tau = _responses(rng, 1200)
    tr = _trace(q, q_ref, None, None, tau)
    with pytest.raises(ValueError, match="unknown error convention 'Paper'"):
        evaluate.scenario_metrics(tr, SQUARE, DT, "Paper")
    with pytest.raises(ValueError, match="needs a trace recorded with \\['q_law', 'q_meas'\\]"):
        evaluate.scenario_metrics(tr, SQUARE, DT, "paper")
    m = evaluate.scenario_metrics(tr, SQUARE, DT)  # raw is the default and needs neither
    with pytest.raises(ValueError, match="unknown error convention"):
        evaluate.format_joint_table(m, [f"j{i}" for i in range(6)], "both")
    # tables say which convention they show; no header runs into the next
    from drsmc_jax import config as cfglib, objectives
    law_w = objectives.law_weights(cfglib.load_config()["tune"]["law_weights"])
    m = evaluate.scenario_metrics(tr._replace(dq=np.gradient(q, DT, axis=0)), SQUARE.replace(dist_tq_frac=0.25,
                                  dist_t1=0.5), DT, law_w=law_w, u_scale=np.full(6, 10.0))
    txt = evaluate.format_joint_table(m, [f"elfin_joint{i + 1}" for i in range(6)], "raw")
    assert txt.splitlines()[0] == evaluate.CONVENTION_TITLES["raw"] == "errors: raw (q_d - true q)"
    head = txt.splitlines()[1]
    for k, u in evaluate.UNITS.items():
        assert f" {k} [{u}]" in head, k
    assert "ise [deg^2 s] " in head and "]chattering" not in head
    cmp = evaluate.format_compare_table({"pid": m, "drsmc": m}, "paper")
    assert cmp.startswith("errors: paper convention (e1 = law's reference - measured angle, Eq. 15)\n")


def test_rollout_pid_without_sensor_noise_or_delay_gives_equal_conventions(cfg, arm, pid, pid_gains):
    """The loop records q_law = q_d for PID and q_meas = q with an ideal sensor."""
    from drsmc_jax import config as cfglib
    from drsmc_jax import evaluate
    from drsmc_jax.loop import SensorConfig, make_rollout
    sc, _ = cfglib.scenario_from_config(cfg, "square", arm)
    tr = jax.jit(make_rollout(arm, pid, 300, sensor=SensorConfig(0.0, 0),
                              record=("q", "q_ref", "q_meas", "q_law", "tau")))(pid_gains, sc)
    np.testing.assert_array_equal(tr.q_law, tr.q_ref)
    np.testing.assert_array_equal(tr.q_meas, tr.q)
    both = evaluate.both_conventions(tr, _spec(form="square", freq=0.5), arm.dt)
    for k in both["raw"]:
        np.testing.assert_allclose(both["paper"][k], both["raw"][k], rtol=1e-12, atol=1e-15, err_msg=k)


def test_plots_carry_the_marks_an_engineer_expects(tmp_path):
    """Legend entries for the torque limits, the 2 % band and the disturbance onset;
    one style per controller; the file is written."""
    from types import SimpleNamespace

    from drsmc_jax import plots
    T, nj = 200, 2
    t = np.arange(T) * 1e-3
    ref = np.where(t[:, None] > 0.02, 0.2, 0.0) * np.ones((1, nj))
    tr = SimpleNamespace(q=ref * (1 - np.exp(-t[:, None] / 0.02)), q_ref=ref, q_law=ref * 0.9, q_meas=ref * 0.95,
                         tau=np.sin(t[:, None] * 50) * np.ones((1, nj)))
    kw = dict(rated=np.array([5.0, 2.0]), band=np.array([0.2, 0.2]), onset=0.1)
    labels = plots.plot_trace(tmp_path / "a.png", tr, 1e-3, ["j1", "j2"], "title", name="drsmc", **kw)
    for want in ("reference q_d", "raw error q_d - q", "paper e1 = law's ref - q_meas", "rated torque", "2 % band",
                 "disturbance on"):
        assert want in labels, want
    labels = plots.plot_compare(tmp_path / "b.png", {"drsmc": tr, "pid": tr, "ladrc": tr}, 1e-3, ["j1", "j2"],
                                "title", **kw)
    assert labels[:4] == ["reference q_d", "PID", "LADRC", "DRSMC"]  # drawing order: DRSMC on top
    assert (tmp_path / "a.png").stat().st_size > 10_000 and (tmp_path / "b.png").stat().st_size > 10_000
    assert len({plots.STYLE[n] for n in plots.STYLE}) == len(plots.STYLE)

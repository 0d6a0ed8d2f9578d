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

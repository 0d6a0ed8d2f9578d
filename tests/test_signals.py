"""Reference, disturbance (Eq. 29) and sensor blocks against NumPy references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import sensor, signals
from tests import refs
from drsmc_jax.signals import DEG


def np_reference(kind, amp, freq, t0, t):
    tau = t - t0
    out = np.zeros_like(t)
    for i, (ti, x) in enumerate(zip(tau, tau * freq)):
        if ti < 0:
            continue
        frac = x - np.floor(x)
        if kind == "square":
            out[i] = amp if frac < 0.5 else 0.0
        elif kind == "sine":
            out[i] = amp * np.sin(2 * np.pi * x)
        elif kind == "triangle":
            # piecewise-linear triangle: 0 -> amp at 1/4 -> -amp at 3/4 -> 0
            out[i] = amp * (4 * frac if frac < 0.25 else 2 - 4 * frac if frac < 0.75 else 4 * frac - 4)
        elif kind == "smooth_step":
            s = min(max(ti * freq, 0.0), 1.0)
            out[i] = amp * s * s * (3 - 2 * s)
    return out


def test_reference_forms_match_numpy():
    t = np.arange(3000) * 1e-3
    for kind in ("square", "sine", "triangle", "smooth_step"):
        ref = signals.make_reference(6, kind, amp_deg=np.linspace(10, 20, 6), freq=0.7, t0=0.13, phase=0.0,
                                     offset_deg=0.0, ff=False)
        got = np.asarray(jax.jit(jax.vmap(lambda tt: signals.reference_value(ref, tt)))(t))
        for j in range(6):
            want = np_reference(kind, (10 + 2 * j) * DEG, 0.7, 0.13, t)
            np.testing.assert_allclose(got[:, j], want, atol=1e-12, err_msg=kind)


def test_paper_references():
    sq = refs.square_reference(6)
    assert float(signals.reference_value(sq, 0.5)[0]) == np.float64(15 * DEG)
    assert float(signals.reference_value(sq, 1.5)[0]) == 0.0
    s = refs.sine_reference(6)
    np.testing.assert_allclose(signals.reference_value(s, 0.25), 0.2, rtol=1e-3)  # 11.46 deg = 0.2 rad


def test_random_references_vary():
    r = signals.random_references(jax.random.PRNGKey(0), 64, 6, (10.0, 25.0), (0.25, 1.5),
                                  ("square", "sine", "triangle", "smooth_step"))
    amps = np.abs(np.asarray(r.amp)) / DEG
    assert amps.min() >= 10 and amps.max() <= 25
    assert len(np.unique(np.asarray(r.form))) >= 3
    assert np.any(np.asarray(r.amp) < 0) and np.any(np.asarray(r.amp) > 0)


def test_disturbance_eq29_and_extras():
    rated = np.array([85, 85, 40, 40, 10, 10.0])
    d = signals.make_disturbance(6, tq=0.25 * rated, freq=4.0, t1=0.5, const=1.5,
                                 ms_amp=np.tile([0.5, 0.2], (6, 1)), ms_freq=np.tile([1.0, 7.0], (6, 1)),
                                 ms_phase=np.tile([0.1, 0.0], (6, 1)))
    t = np.arange(2000) * 1e-3
    got = np.asarray(jax.jit(jax.vmap(lambda tt: signals.disturbance_value(d, tt)))(t))
    for k, tk in enumerate(t):
        if tk < 0.5:
            want = np.zeros(6)
        else:
            tq = 0.25 * rated
            want = tq + tq * np.sin(2 * np.pi * 4.0 * (tk - 0.5)) + 1.5
            want = want + 0.5 * np.sin(2 * np.pi * 1.0 * tk + 0.1) + 0.2 * np.sin(2 * np.pi * 7.0 * tk)
        np.testing.assert_allclose(got[k], want, atol=1e-12)
    # Eq. 29 peaks at 2 Tq = 50% of rated torque
    p = refs.paper_disturbance(rated)
    peak = np.asarray(jax.vmap(lambda tt: signals.disturbance_value(p, tt))(t)).max(0)
    np.testing.assert_allclose(peak, 0.5 * rated, rtol=1e-4)


def test_sensor_delay_and_noise_statistics():
    delay, n, sigma = 3, 20000, 0.001 * DEG
    q = np.cumsum(np.random.default_rng(0).normal(size=(n, 6)), axis=0)

    def run(key):
        def body(s, x):
            k, qk = x
            y, s = sensor.sensor_read(s, qk, sigma, k)
            return s, y
        return jax.lax.scan(body, sensor.sensor_init(jnp.asarray(q[0]), delay, key), (jnp.arange(n), q))[1]

    ys = np.asarray(jax.jit(jax.vmap(run))(jax.random.split(jax.random.PRNGKey(3), 2)))
    delayed = np.concatenate([np.repeat(q[:1], delay, 0), q[:-delay]])
    for y in ys:
        noise = y - delayed
        assert abs(noise.mean()) < 4 * sigma / np.sqrt(noise.size)
        assert abs(noise.std() / sigma - 1) < 0.02
        lag1 = np.mean(noise[1:] * noise[:-1]) / noise.var()
        assert abs(lag1) < 0.03  # white
    assert not np.allclose(ys[0], ys[1])  # different keys, different noise
    again = np.asarray(jax.jit(run)(jax.random.split(jax.random.PRNGKey(3), 2)[0]))
    np.testing.assert_array_equal(again, ys[0])  # same key, same noise
    # zero noise: exactly the delayed signal
    z = jax.lax.scan(lambda s, x: sensor.sensor_read(s, x[1], 0.0, x[0])[::-1],
                     sensor.sensor_init(jnp.asarray(q[0]), delay, jax.random.PRNGKey(0)), (jnp.arange(50), q[:50]))[1]
    np.testing.assert_array_equal(np.asarray(z), delayed[:50])


@pytest.mark.parametrize("kind", ["sine", "triangle", "smooth_step", "square"])
def test_reference_derivatives_match_finite_differences(kind):
    ref = signals.make_reference(6, kind, amp_deg=np.linspace(10, 20, 6), freq=0.7, t0=0.13, phase=0.0,
                                     offset_deg=0.0, ff=False)
    t = jnp.linspace(0.0, 2.0, 4001)
    h = 1e-6
    q = lambda tt: jax.vmap(lambda x: signals.reference_value(ref, x))(tt)
    d, dd = jax.vmap(lambda x: signals.reference_derivatives(ref, x))(t)
    fd = (q(t + h) - q(t - h)) / (2 * h)
    fdd = jax.vmap(lambda x: signals.reference_derivatives(ref, x)[0])
    fdd = (fdd(t + h) - fdd(t - h)) / (2 * h)
    # away from the corners and jumps of the reference (where derivatives are not defined)
    ddf = jax.vmap(lambda x: signals.reference_derivatives(ref, x)[1])
    jump = np.abs(np.asarray(ddf(t + h)) - np.asarray(ddf(t - h))) > 1e-3  # acceleration steps
    smooth = np.all((np.abs(np.asarray(fd) - np.asarray(d)) < 1e-4) & ~jump, axis=1)
    assert smooth.mean() > 0.97
    np.testing.assert_allclose(np.asarray(dd)[smooth], np.asarray(fdd)[smooth], atol=1e-3)
    if kind == "square":
        assert np.all(np.asarray(d) == 0) and np.all(np.asarray(dd) == 0)
    else:
        assert np.abs(np.asarray(d)).max() > 0.1  # not vacuous

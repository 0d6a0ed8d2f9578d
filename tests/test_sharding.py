"""The population sharded over several (forced host) devices gives the unsharded result.

Run in float64: there the scores agree to round-off and the GA's choices are
identical. (In float32 the max-type objectives magnify 1-ulp differences of
XLA's per-device code; see tune.run_search.)"""
import os
import subprocess
import sys
import textwrap


def test_sharded_ga_equals_unsharded(tmp_path):
    code = textwrap.dedent("""
        import os
        os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
        import drsmc_jax, jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        assert jax.device_count() == 4, jax.devices()
        from drsmc_jax import config as cfglib, tune
        cfg = cfglib.load_config(overrides=["tune.population=8", "tune.islands=2", "tune.generations=3",
                                            "tune.horizon_s=0.2", "tune.n_scenarios=2", "tune.migration_interval=2",
                                            "tune.eval_chunk=2"])
        arm = cfglib.arm_from_config(cfg)
        s = tune.settings_from_config(cfg)
        sh = tune.population_sharding(8)
        assert sh is not None and len(sh.device_set) == 4
        one = tune.eso_stage(arm, cfg, "drsmc", s)
        four = tune.eso_stage(arm, cfg, "drsmc", s, sharding=sh)
        a = tune.run_search(four, s, nj=arm.nj, progress=False, sharding=sh)
        b = tune.run_search(one, s, nj=arm.nj, progress=False)
        np.testing.assert_array_equal(a.genes, b.genes)
        np.testing.assert_allclose(a.history, b.history, rtol=1e-8)
        l1 = tune.law_stage(arm, cfg, "pid", s)
        l4 = tune.law_stage(arm, cfg, "pid", s, sharding=sh)
        g = jax.random.uniform(jax.random.PRNGKey(0), (8, arm.nj, len(l1.space.names)))
        f4 = l4.fitness(jax.device_put(g, sh), jax.random.PRNGKey(1))
        f1 = l1.fitness(g, jax.random.PRNGKey(1))
        assert len(f4.sharding.device_set) == 4
        # random PID gains: some candidates' torque bangs between its limits, and J_e's effort
        # term (total variation of the torque) of such a chaotic run turns per-device round-off
        # into ~1e-6 relative (measured 1.8e-6 on one of 8); every other score agrees to 1e-9
        f4, f1 = np.asarray(f4), np.asarray(f1)
        close = np.isclose(f4, f1, rtol=1e-9, atol=0)
        assert close.mean() > 0.8, close
        np.testing.assert_allclose(f4, f1, rtol=1e-5)
        print("SHARDED-OK")
    """)
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "SHARDED-OK" in r.stdout

"""Seed batching (drsmc_jax/tune/merge.py): two tuning seeds searching in threads share the
kernel path's launches and make the same choices, bit for bit, as each seed alone."""
import concurrent.futures
import dataclasses
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax import tune
from drsmc_jax.plant import resolve_backend
from drsmc_jax.tune import merge, stages
from tests.test_tuning import TINY


@pytest.fixture(scope="module")
def flat(arm):
    """The fused arm, a tiny law-stage budget on the fused loop, and the kernel path's paired
    programs (stages.FLAT_EVAL) that seed batching merges."""
    cfg = cfglib.load_config(overrides=TINY + ["tune.horizon_s=0.2", "tune.generations=5"])
    a = resolve_backend(arm, "fused")
    base = dataclasses.replace(tune.settings_from_config(cfg), loop="fused")
    return cfg, a, [dataclasses.replace(base, seed=s) for s in (0, 1)]


def _search(cfg, a, s):
    st = tune.law_stage(a, cfg, "smc", s)
    return st, tune.run_search(st, s, nj=a.nj, progress=False)


def _in_threads(built, seeds, a) -> list:
    """Each seed's search of its stage in a thread of its own, started together; the results in
    order (a search's failure raised here)."""
    start = threading.Barrier(len(built))

    def go(i):
        start.wait()
        return tune.run_search(built[i], seeds[i], nj=a.nj, progress=False)

    with concurrent.futures.ThreadPoolExecutor(max_workers=len(built)) as pool:
        futures = [pool.submit(go, i) for i in range(len(built))]
        return [f.result() for f in futures]


def test_two_seeds_in_threads_share_launches_and_choose_as_alone(flat, monkeypatch):
    cfg, a, seeds = flat
    monkeypatch.setattr(stages, "FLAT_EVAL", True)
    # a slow or busy CI host must not split the pairs (a generation there took over RECENT_S once)
    monkeypatch.setattr(merge, "WAIT_S", 30.0)
    monkeypatch.setattr(merge, "RECENT_S", 30.0)
    with tune.shared_scorers():
        plain = [_search(cfg, a, s)[1] for s in seeds]  # no merging: each launch its own batch
        with tune.merging(2):
            alone = [_search(cfg, a, s) for s in seeds]  # one after the other: every launch padded
            # the law stages of both seeds share one program
            progs = [v[1] for v in stages._SHARED["items"].values() if isinstance(v[1], dict) and "run" in v[1]]
            assert len(progs) == 1
            m = progs[0]["run"]
            before = (m.launches, m.shared)
            res = _in_threads([tune.law_stage(a, cfg, "smc", s) for s in seeds], seeds, a)
    launches, shared = m.launches - before[0], m.shared - before[1]
    G = seeds[0].ga.generations
    assert shared >= G - 2 and launches == 2 * G - shared, (launches, shared)  # in lockstep
    for i in range(2):
        for name in ("genes", "fitness", "history", "hall"):
            np.testing.assert_array_equal(getattr(res[i], name), getattr(alone[i][1], name), err_msg=name)
        np.testing.assert_array_equal(res[i].genes, plain[i].genes)
        np.testing.assert_allclose(res[i].fitness, plain[i].fitness, rtol=1e-12)
    assert not np.array_equal(res[0].genes, res[1].genes)  # two seeds, two searches


def test_merged_call_outside_a_search_pads_and_splits():
    calls = []

    def fn(x, y):
        calls.append(x.shape[0])
        return {"s": x + y["a"], "p": x * 2.0}

    m = merge.Merged(jax.jit(fn))
    x, y = jnp.arange(3.0), {"a": jnp.ones(3)}
    want = fn(x, y)
    with merge.merging(3):
        got = m(x, y)
        with pytest.raises(RuntimeError, match="nest"):
            with merge.merging(2):
                pass
    assert calls[-1] == 9 and m.launches == 1 and m.shared == 0  # padded to the width
    for k in want:
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]))
    assert m(x, y)["s"].shape == (3,) and calls[-1] == 3  # outside merging(): the plain call
    with pytest.raises(ValueError, match="at least 1"):
        with merge.merging(0):
            pass


def test_the_search_copies_back_only_at_its_ends_and_chooses_as_with_a_copy_each_generation(flat, monkeypatch):
    """run_search keeps each generation's best on the device (the host queues the next
    generations meanwhile); copying every generation back, as before, makes the same choices,
    and train.bench --search times both."""
    from train import bench
    cfg, a, seeds = flat
    s = seeds[0]
    with tune.shared_scorers():
        st = tune.law_stage(a, cfg, "smc", s)
        calls = []
        get = jax.device_get
        monkeypatch.setattr(jax, "device_get", lambda x: calls.append(1) or get(x))
        lazy = tune.run_search(st, s, nj=a.nj, progress=False)
        n_lazy = len(calls)
        eager = tune.run_search(st, s, nj=a.nj, progress=False, sync_each_generation=True)
        monkeypatch.setattr(jax, "device_get", get)
        G = s.ga.generations
        assert n_lazy == 3  # the first generation (it compiles), the rest at once, the result
        assert len(calls) - n_lazy == G + 2
        for name in ("genes", "fitness", "history", "hall"):
            np.testing.assert_array_equal(getattr(lazy, name), getattr(eager, name), err_msg=name)
        assert lazy.history.shape == (G, a.nj) and np.isfinite(lazy.evals_per_s)
        r = bench.bench_search(a, cfg, "smc", "fused", repeats=1)  # raises where the modes choose apart
    for mode in ("sync_each_generation", "default"):
        assert len(r[mode]["seconds"]) == 1 and r[mode]["ms_per_generation"] > 0


def test_the_progress_bar_scores_every_generations_best_on_the_validation_draw(flat, capsys):
    """The bar's running best is the best over every generation's best set on the validation
    scenarios, scored stages.EVAL_BATCH generations a call."""
    from drsmc_jax.tune.space import stage_params
    cfg, a, seeds = flat
    s = seeds[0]
    with tune.shared_scorers():
        st = tune.law_stage(a, cfg, "smc", s)
        res = tune.run_search(st, s, nj=a.nj, progress=True)
        jv = np.asarray(st.evaluate(stage_params(st, jnp.asarray(res.hall))))  # (G, nj), independently
    assert s.ga.generations > stages.EVAL_BATCH  # a full call and a partial one
    shown = capsys.readouterr().err.split("best so far ")[-1].split(" ")[0]
    assert shown == f"{np.mean(jv.min(axis=0)):.4g}", shown


def test_two_seeds_eso_stages_share_programs_and_launches_and_choose_as_alone(flat, monkeypatch):
    """The ESO stage's scorers are shared across tuning seeds too (inside shared_scorers), so
    their searches merge like the law stages'."""
    cfg, a, seeds = flat
    monkeypatch.setattr(stages, "FLAT_EVAL", True)
    monkeypatch.setattr(stages, "DRAW_AHEAD", 3)
    monkeypatch.setattr(merge, "WAIT_S", 30.0)
    monkeypatch.setattr(merge, "RECENT_S", 30.0)
    alone = [tune.run_search(tune.eso_stage(a, cfg, "drsmc", s), s, nj=a.nj, progress=False) for s in seeds]
    with tune.shared_scorers(), tune.merging(2):
        built = [tune.eso_stage(a, cfg, "drsmc", s) for s in seeds]
        progs = [v[1] for v in stages._SHARED["items"].values() if isinstance(v[1], dict) and "run" in v[1]]
        assert len(progs) == 1  # one set of programs for both seeds
        m = progs[0]["run"]
        out = _in_threads(built, seeds, a)
    G = seeds[0].ga.generations
    assert m.shared >= G - 2, (m.launches, m.shared)
    for i in range(2):
        for name in ("genes", "fitness", "history", "hall"):
            np.testing.assert_array_equal(getattr(out[i], name), getattr(alone[i], name), err_msg=name)
    assert not np.array_equal(out[0].genes, out[1].genes)

"""The pipeline's compiles ahead (tune.api.compile_ahead) and the per-thread tracing state
they rely on (scalarize's contexts)."""
import threading

from drsmc_jax import scalarize
from drsmc_jax.tune import api


def test_scalarize_contexts_are_per_thread():
    seen = {}
    inside, leave = threading.Event(), threading.Event()

    def other():
        with scalarize.sharing(True), scalarize.contracting(lambda a, b, c: a * b + c), \
                scalarize.intrinsics({"sin": lambda x, d: None}):
            inside.set()
            leave.wait(10)
            seen["other"] = (scalarize._ctx.sharing, scalarize._ctx.fma is not None, set(scalarize._ctx.intrinsics))

    t = threading.Thread(target=other)
    t.start()
    assert inside.wait(10)
    # while the other thread is inside its blocks, this one sees none of them
    here = (scalarize._ctx.sharing, scalarize._ctx.fma is not None, set(scalarize._ctx.intrinsics))
    leave.set()
    t.join(10)
    assert here == (False, False, set())
    assert seen["other"] == (True, True, {"sin"})


def test_compile_ahead_runs_every_task_and_leaves_failures_to_the_caller():
    ran = []

    def bad():
        ran.append("bad")
        raise ValueError("left to the pipeline's own call")

    workers = api.compile_ahead([bad, lambda: ran.append("good")])
    for w in workers:
        w.join(10)
    assert len(workers) == 2 and all(w.daemon and not w.is_alive() for w in workers)
    assert sorted(ran) == ["bad", "good"]
    assert api.compile_ahead([]) == []


def test_stage_run_ahead_feeds_the_fitness_what_the_search_first_feeds_it(cfg, arm):
    # what runs ahead is only worth its compile if its program is the one the search then
    # calls: the same population (shape, dtype, values) and key type
    import dataclasses

    import jax
    import numpy as np

    from drsmc_jax import tune
    from drsmc_jax.tune.search import run_search
    from drsmc_jax.tune.space import encode
    settings = tune.settings_from_config(cfg)
    settings = dataclasses.replace(settings, ga=settings.ga._replace(generations=1))
    calls = []

    def fitness(genes, key):
        calls.append((np.asarray(genes), np.asarray(key)))
        return jax.numpy.zeros(genes.shape[:2])

    stage = tune.law_stage(arm, cfg, "pid", settings)._replace(
        fitness=fitness, evaluate=lambda p, key=None: jax.numpy.zeros((1, arm.nj)))
    base = stage.base
    api._run_stage_once(stage, settings, arm.nj, base, None)
    run_search(stage, settings, nj=arm.nj, seeds=[encode(stage.space, base)], progress=False)
    (g_ahead, k_ahead), (g_search, k_search) = calls
    assert g_ahead.dtype == g_search.dtype and k_ahead.dtype == k_search.dtype
    assert k_ahead.shape == k_search.shape
    np.testing.assert_array_equal(g_ahead, g_search)


def test_ahead_tasks_cover_the_stages_the_pipeline_compiles_later(cfg, arm, monkeypatch):
    from drsmc_jax import tune
    settings = tune.settings_from_config(cfg)
    built = []
    monkeypatch.setattr(api, "_run_stage_once", lambda stage, s, nj, base, sh, fitness: built.append((stage, fitness)))
    monkeypatch.setattr(api, "eso_stage", lambda *a, **k: "eso")
    monkeypatch.setattr(api, "law_stage", lambda *a, **k: "joint" if k.get("table") == "joint" else "law")

    def stages(controller, **kw):
        built.clear()
        tasks = api.ahead_tasks(arm, cfg, controller, settings, None, checks=None, **kw)
        for t in tasks:
            t()
        return list(built), len(tasks)

    assert api._cache_on()  # tests/conftest.py turns the cache on
    for ahead in (False, True):
        monkeypatch.setattr(api, "AHEAD_STAGES", ahead)
        # its own pipeline: the first stage is compiled by the pipeline's thread at once
        assert stages("drsmc", first=False) == ([("law", ahead)], 1)
        assert stages("pid", first=False) == ([], 0)
        # the next controller's: every stage but the fine-tune (it scores through the law's program)
        assert stages("ladrc") == ([("eso", ahead), ("law", ahead)], 2)
        assert stages("smc") == ([("law", ahead)], 1)
    monkeypatch.setattr(api, "AHEAD_STAGES", "auto")
    assert api._stages_ahead() is False  # the tests run on the CPU
    monkeypatch.setattr(api, "_cache_on", lambda: False)
    assert stages("drsmc") == ([], 0)  # without the persistent cache a new closure compiles again

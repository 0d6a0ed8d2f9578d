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

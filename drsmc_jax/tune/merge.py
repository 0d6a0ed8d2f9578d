"""Seed batching: the population searches of several tuning runs, in threads at once, score
their generations in one launch.

On a GPU the fused kernel is bound by latency at the paper's budget (1600 rollouts: 100
one-warp programs on 132 multiprocessors), so a launch of twice the rollouts costs about
what one costs. Inside `merging(width)` the kernel path's paired programs (stages'
`_paired_programs`) always run `width` times their batch: calls that arrive together from
searching threads (`searching()`, around the generation loop) are concatenated, a call
alone is padded with copies of itself. Every rollout is scored by the same compiled program
on its own inputs whatever shares its launch, so the scores, and the searches' choices, are
the same as when each run goes alone (tests/test_tuning.py checks it bit for bit).
"""
from __future__ import annotations

import contextlib
import functools
import threading
import time

import jax
import jax.numpy as jnp

# A searching thread's call waits for the other searching threads at the same program whose
# last call there is at most RECENT_S old (a partner between two generations comes back within
# milliseconds; one that compiles, or left its loop, is not waited for), and never longer than
# WAIT_S. On the 2-core CPU a fixed 2 s wait cost a two-seed search 6 of its 10 s: the partner
# was compiling its stage's small programs.
RECENT_S = 1.0
WAIT_S = 2.0

_COND = threading.Condition()
_STATE = {"width": 1, "at": {}}  # at: searching thread -> the Merged it last called (None: none yet)
_TOTALS = {"launches": 0, "shared": 0, "calls": 0}  # over every Merged, inside merging()


def totals() -> dict:
    """Launches made inside merging() so far, those that carried more than one call, and the calls."""
    with _COND:
        return dict(_TOTALS)


@contextlib.contextmanager
def merging(width: int):
    """Run the kernel path's paired programs at `width` times their batch while inside."""
    if width < 1:
        raise ValueError(f"merge width must be at least 1, got {width}")
    with _COND:
        if _STATE["width"] != 1:
            raise RuntimeError("merging() does not nest")
        _STATE["width"] = int(width)
    try:
        yield
    finally:
        with _COND:
            _STATE["width"] = 1
            _COND.notify_all()


def width() -> int:
    return _STATE["width"]


@contextlib.contextmanager
def searching():
    """Mark this thread as in a generation loop: calls of other searching threads at the same
    program wait for its next call there (up to WAIT_S) to share a launch."""
    me = threading.get_ident()
    with _COND:
        _STATE["at"][me] = None
    try:
        yield
    finally:
        with _COND:
            _STATE["at"].pop(me, None)
            _COND.notify_all()  # whoever waits for this thread stops waiting


@jax.jit
def _concat(parts):
    """The parts' leaves joined on axis 0 (always `width` parts: a call alone repeats itself, so
    each program structure compiles one join, not one per count of calls)."""
    return jax.tree_util.tree_map(lambda *v: jnp.concatenate(v), *parts)


@functools.partial(jax.jit, static_argnums=1)
def _split(out, k: int):
    n = jax.tree_util.tree_leaves(out)[0].shape[0] // k
    return tuple(jax.tree_util.tree_map(lambda v: v[i * n:(i + 1) * n], out) for i in range(k))


class _Slot:
    def __init__(self, args, thread):
        self.args, self.thread, self.result, self.error = args, thread, None, None
        self.closed, self.done = False, threading.Event()


class Merged:
    """fn(*args) -> pytree with the batch on axis 0 of every leaf of args and of the result;
    called at width() times its batch inside merging(), as the module doc says."""

    def __init__(self, fn):
        self.fn = fn
        self._open: list[_Slot] = []
        self._last: dict = {}  # searching thread -> when it last called here
        self.launches = 0  # launches made inside merging()
        self.shared = 0  # of them, launches that carried more than one call

    def __call__(self, *args):
        W = _STATE["width"]
        if W == 1:
            return self.fn(*args)
        me = threading.get_ident()
        slot = _Slot(args, me)
        with _COND:
            searching_here = me in _STATE["at"]
            now = time.monotonic()
            if searching_here:
                _STATE["at"][me] = self
                self._last[me] = now
            self._open.append(slot)
            group = self._take_if_ready(W)
            if group is None and searching_here:
                deadline = now + WAIT_S
                _COND.notify_all()  # a waiter may now see everyone here
                while not slot.closed:
                    left = min(deadline, self._stale_at()) - time.monotonic()
                    if left <= 0:
                        group = self._take()
                        break
                    _COND.wait(left)
                    if not slot.closed:
                        group = self._take_if_ready(W)
                        if group is not None:
                            break
            elif group is None:  # a call from outside the loops (a guard, a compile ahead) goes now
                group = self._take()
        if group is not None:
            self._launch(group, W)
        slot.done.wait()
        if slot.error is not None:
            raise slot.error
        return slot.result

    def _take_if_ready(self, W):
        """The open group, closed, once full or once every searching thread last seen at this
        program has a call in it; else None. Under _COND."""
        if not self._open:
            return None
        if len(self._open) < W and self._awaited():
            return None
        return self._take()

    def _awaited(self) -> list:
        """Searching threads at this program, recently here, with no call in the open group."""
        now, pending = time.monotonic(), {s.thread for s in self._open}
        return [t for t, m in _STATE["at"].items()
                if m is self and t not in pending and now - self._last.get(t, -1e9) < RECENT_S]

    def _stale_at(self) -> float:
        """When the last awaited thread stops counting as recent."""
        return max((self._last[t] + RECENT_S for t in self._awaited()), default=0.0)

    def _take(self):
        group, self._open = self._open[: _STATE["width"]], self._open[_STATE["width"]:]
        for s in group:
            s.closed = True
        _COND.notify_all()
        return group

    def _launch(self, group, W):
        try:
            shapes = [jax.tree_util.tree_map(lambda v: (v.shape, v.dtype), s.args) for s in group]
            if any(sh != shapes[0] for sh in shapes[1:]):  # unlike batches: each goes alone
                for s in group:
                    s.result = _split(self.fn(*_concat((s.args,) * W)), W)[0]
            else:
                parts = tuple(s.args for s in group) + (group[0].args,) * (W - len(group))
                for s, r in zip(group, _split(self.fn(*_concat(parts)), W)):
                    s.result = r
            with _COND:
                self.launches += 1
                self.shared += len(group) > 1
                _TOTALS["launches"] += 1
                _TOTALS["shared"] += len(group) > 1
                _TOTALS["calls"] += len(group)
        except BaseException as exc:  # every caller of the launch sees its error
            for s in group:
                s.error = exc
        finally:
            for s in group:
                s.done.set()

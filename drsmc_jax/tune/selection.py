"""Choosing the tuned gains on the validation scenarios, and the closed-loop guard."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax.controllers import base as cbase
from drsmc_jax.tune.search import GAResult
from drsmc_jax.tune.space import stage_params
from drsmc_jax.tune.stages import Stage


def log_score(J) -> np.ndarray:
    """(m, nj) objectives -> (m,) sum over joints of log J (scale-free across joints);
    inf where any joint is non-finite or not positive."""
    J = np.asarray(J)
    return np.where(np.all(np.isfinite(J) & (J > 0), axis=-1), np.sum(np.log(np.maximum(J, 1e-300)), axis=-1),
                    np.inf)


def ranked(stage: Stage, result: GAResult, *, top: int = 8, hall: int = 16, start_genes=None, rise: float = 0.0):
    """Every candidate set (m, nj, d), best first on the fixed validation scenarios, and its score.

    Candidates: the final population's `top` members per joint, the last `hall`
    generations' bests and the starting gains. Each joint's best is assembled
    into one set; because the joints are simulated together (a coupled arm),
    that set is scored again as a whole, beside every candidate as it stands.
    The score is the sum over joints of log J; a set worse than the start on any
    joint scores inf (the start itself qualifies), so a noisy training draw or an
    unlucky assembly never ranks above the start. With `rise` > 0 (tune.val_rise_max)
    a set qualifies when its mean over joints is no worse and no joint rises by more.
    """
    f = np.where(np.isfinite(result.fitness), result.fitness, np.inf)
    order = np.argsort(f, axis=0)[:top]  # (top, nj) member indices per joint
    cand = [np.take_along_axis(result.genes, order[:, :, None], axis=0), result.hall[-hall:]]
    if start_genes is not None:
        cand.append(np.asarray(start_genes)[None])
    cand = np.concatenate(cand, axis=0)  # (m, nj, d)

    def score(genes, spare_last=False):
        params = stage_params(stage, genes)
        J = np.asarray(stage.evaluate(params))
        ok = stage.feasible(params)
        if ok is not None:
            ok = np.array(ok)
            if spare_last:  # the start is scored as it is, feasible or not
                ok[-1] = True
            J = np.where(ok, J, np.inf)
        return np.where(np.isfinite(J), J, np.inf)

    J = score(cand, spare_last=start_genes is not None)
    assembled = cand[np.argmin(J, axis=0), np.arange(cand.shape[1])]
    pool = np.concatenate([assembled[None], cand], axis=0)
    Jp = np.concatenate([score(assembled[None]), J], axis=0)  # (m + 1, nj)
    logsum = log_score(Jp)
    if start_genes is not None:
        no_worse = draws_pass(Jp, Jp[-1], rise)  # pool[-1] is the start
        logsum = np.where(no_worse, logsum, np.inf)
    order = np.argsort(logsum, kind="stable")  # ties: the first, as argmin
    return pool[order], logsum[order]


def select(stage: Stage, result: GAResult, *, top: int = 8, hall: int = 16, start_genes=None):
    """The tuned genes (nj, d): the best of `ranked`."""
    return ranked(stage, result, top=top, hall=hall, start_genes=start_genes)[0][0]


GENE_ROUNDOFF = 1e-6  # gene units: a float32 decode-encode round trip of the start moves ~3e-7


def same_genes(a, b) -> bool:
    """Whether two gene arrays are one set up to round-off (the start's genes come back from the
    search as a float32 round trip: beta3 27000046 for 27000000)."""
    return bool(np.allclose(np.asarray(a, float), np.asarray(b, float), rtol=0.0, atol=GENE_ROUNDOFF))


def alternatives(pool, score, start_genes, pick, *, n: int, shrinks=()) -> dict:
    """Further sets for the named guard, label -> genes: the next `n` distinct sets of
    `ranked`'s pool that qualified there (not the pick, not the start), and the pick moved
    back toward the start by each factor in `shrinks` (start + a (pick - start), in gene
    units). The GA ranks by the validation draws alone, so its pick is one of many sets
    that differ there by a few per cent and on the named scenarios by much more (measured
    on DRSMC, results/tuning_seeds/notes.md)."""
    start_genes, pick = np.asarray(start_genes), np.asarray(pick)
    out, seen = {}, [start_genes, pick]
    for g, s in zip(pool, score):
        if len(out) >= n or not np.isfinite(s):
            break
        if any(same_genes(g, h) for h in seen):
            continue
        seen.append(g)
        out[f"validation rank {len(out) + 2}"] = g
    if not same_genes(pick, start_genes):
        for a in shrinks:
            out[f"pick shrunk to {a:g} of its step from the start"] = start_genes + a * (pick - start_genes)
    return out


def worse(J, J0, rise: float = 1e-9) -> np.ndarray:
    """Where J is above J0 by more than `rise` (relative, elementwise; the default is round-off,
    the validation draws' rule). NaN counts as worse."""
    return ~(np.asarray(J) <= np.asarray(J0) * (1 + rise))


def _row_failures(C, C0, rise_max: float):
    """(..., rows, nj) against the start's: where each row's mean over joints is worse (..., rows),
    and where a joint rises by more than `rise_max` (relative; 0: none) (..., rows, nj)."""
    C, C0 = np.asarray(C), np.asarray(C0)
    return worse(C.mean(-1), C0.mean(-1)), worse(C, C0, max(rise_max, 1e-9))


def rows_pass(C, C0, rise_max: float) -> np.ndarray:
    """The named rows' rule: (..., rows, nj) against the start's (broadcast): True where each row's
    mean over joints is no worse and no joint rises by more than `rise_max` (relative; 0: none)."""
    mean_worse, joint_over = _row_failures(C, C0, rise_max)
    return ~(np.any(mean_worse, axis=-1) | np.any(joint_over, axis=(-2, -1)))


def draws_pass(J, J0, rise: float) -> np.ndarray:
    """The validation draws' rule: J (..., nj) against the start's J0 (nj,): every joint no worse
    (rise = 0, the default), or the mean over joints no worse and no joint up by more than `rise`."""
    J = np.asarray(J)
    return rows_pass(J[..., None, :], np.asarray(J0)[None, :], rise)


def _pct(a: float, b: float, bound: float | None = None) -> str:
    if not np.isfinite(a):
        return "non-finite"
    if b == 0 or not np.isfinite(b):
        return f"{a:.4g} against {b:.4g}"
    p = (a - b) / abs(b) * 100
    # two decimals where one would read as the bound itself ("+5.0 % (more than 5%)")
    if abs(p) < 0.05:  # round-off, e.g. the start's gains decoded from its genes
        return f"{p:+.1e} %"
    return f"{p:+.2f} %" if bound is not None and round(p, 1) == round(bound * 100, 1) else f"{p:+.1f} %"


def _row_refusal(c, c0, rise: float) -> list:
    """What fails on one row (nj,) against the start's under the rows' rule, in the user's words."""
    mean_worse, joint_over = _row_failures(c[None], c0[None], rise)
    bits = [f"mean over joints {_pct(c.mean(), c0.mean())}"] if mean_worse[0] else []
    over = np.flatnonzero(joint_over[0])
    if over.size:
        bits.append(", ".join(f"joint {j + 1} {_pct(c[j], c0[j], rise)}" for j in over) + f" (more than {rise:.0%})")
    return bits


def refusal(J, J0, C=None, C0=None, rows=None, rise_max: float = 0.0, val_rise: float = 0.0) -> str | None:
    """Why the guard refuses a set, in the user's words; None where it qualifies. J, J0: (nj,)
    validation J_e of the set and of the start; C, C0: (rows, nj) on the named rows, `rows` their
    names ((scenario, metric) pairs). The decision is the guard's: `draws_pass` (every validation
    joint no worse at val_rise = 0), and `rows_pass`."""
    J, J0 = np.asarray(J, float), np.asarray(J0, float)
    parts = []
    if val_rise > 0:
        bits = _row_refusal(J, J0, val_rise)
        if bits:
            parts.append("validation J_e: " + ", ".join(bits))
    else:
        bad = np.flatnonzero(worse(J, J0))
        if bad.size:
            parts.append("validation J_e worse on " + ", ".join(f"joint {j + 1} {_pct(J[j], J0[j])}" for j in bad))
    if C is not None:
        C, C0 = np.asarray(C, float), np.asarray(C0, float)
        for r in range(C.shape[0]):
            bits = _row_refusal(C[r], C0[r], rise_max)
            if bits:
                parts.append(f"{' '.join(rows[r]) if rows else f'row {r}'}: " + ", ".join(bits))
    return "; ".join(parts) or None


def _stack(params_list):
    return jax.tree_util.tree_map(lambda *v: jnp.stack([jnp.asarray(x) for x in v]), *params_list)


class GuardResult(NamedTuple):
    params: object  # the gains to keep ((nj,) leaves)
    label: str  # which candidate they are
    J_start: np.ndarray  # (nj,) closed-loop J_e of the start on the validation scenarios
    J_kept: np.ndarray  # (nj,) the same for the kept gains
    table: dict  # label -> (nj,) J_e of every candidate scored
    checks: dict | None = None  # label -> (C, nj) on the named guard scenarios' rows (None: none)
    check_rows: tuple | None = None  # what each of those C rows is (checks.rows, e.g. ("square", "J_e"))
    refused: dict | None = None  # label -> why the guard refused it (`refusal`), None where it qualified
    sets: dict | None = None  # label -> the params scored under it ((nj,) leaves)
    check_guarded: np.ndarray | None = None  # (C,) bool: the rows the guard held (the others are reported)


def guard(evaluate, start, candidates: dict, mix_fields=None, checks=None, extra: dict | None = None,
          rise_max: float = 0.0, val_rise: float = 0.0) -> GuardResult:
    """Never return worse gains than the start: score the start, every candidate
    and (with `mix_fields`) each candidate's per-joint mix with the start (its
    `mix_fields` taken only on the joints where it helps) in closed loop under
    J_e (`evaluate`: params with (P, nj) leaves -> (P, nj), on the fixed
    validation scenarios). Among those no worse than the start on any joint (with `val_rise`, see below),
    the one with the least sum of log J_e; the start itself qualifies. With `checks`
    (params -> (P, C, nj), J_e on named scenarios, each on its own), a set must also be no
    worse than the start on every joint of each of them (and, with NamedChecks, on the Table 2
    metrics of a disturbance scenario), since a mean over random draws answers mostly for its
    hardest draw (results/tuning_seeds/notes.md). On those rows the bound is looser than on the
    draws: each row's mean over joints must be no worse, and each joint may rise by at most
    `rise_max` (relative; 0: none). `extra` (label -> params) are scored beside the candidates
    but not mixed (the named guard's alternatives). `val_rise` > 0 loosens the validation draws'
    rule the same way (draws_pass; tune.val_rise_max). Rows that `checks.guarded` (C,) marks False
    are scored and reported but do not decide (NamedChecks' chattering rows)."""
    labels = ["start"] + list(candidates) + list(extra or {})
    plist = [start] + list(candidates.values()) + list((extra or {}).values())
    J = np.asarray(evaluate(_stack(plist)))
    J = np.where(np.isfinite(J), J, np.inf)
    C = None if checks is None else np.asarray(checks(_stack(plist)))
    held = None
    if C is not None:
        C = np.where(np.isfinite(C), C, np.inf)
        held = np.asarray(getattr(checks, "guarded", np.ones(C.shape[1], bool)), bool)
    if mix_fields:
        mixes = {}
        for i, (lab, p, Jc) in enumerate(zip(labels[1:len(candidates) + 1], plist[1:], J[1:]), 1):
            keep = Jc <= J[0]
            if C is not None:
                keep = keep & np.all(C[i][held] <= C[0][held], axis=0)
            if keep.any() and not keep.all():
                mixes[f"{lab} on joints {(np.flatnonzero(keep) + 1).tolist()}, start elsewhere"] = cbase.replace(
                    start, **{f: jnp.where(keep, jnp.asarray(cbase.get(p, f)), jnp.asarray(cbase.get(start, f)))
                              for f in mix_fields})
        if mixes:
            Jm = np.asarray(evaluate(_stack(list(mixes.values()))))
            J = np.concatenate([J, np.where(np.isfinite(Jm), Jm, np.inf)], 0)
            if C is not None:
                Cm = np.asarray(checks(_stack(list(mixes.values()))))
                C = np.concatenate([C, np.where(np.isfinite(Cm), Cm, np.inf)], 0)
            labels += list(mixes)
            plist += list(mixes.values())
    ok = draws_pass(J, J[0], val_rise)  # the joints are coupled: every joint must hold (or the bound)
    if C is not None:
        # departure from a strict per-joint rule (measured, results/tuning_seeds/notes.md): on the
        # coupled arm no DRSMC set of three GA seeds held all 30 rows x joints, while sets that
        # improve every row's mean traded a few per cent on one joint
        ok &= rows_pass(C[:, held], C[0][held], rise_max)
    score = np.where(ok, log_score(J), np.inf)
    i = int(np.argmin(score)) if np.any(np.isfinite(score)) else 0
    rows = None if C is None else getattr(checks, "rows", tuple(("check", str(r)) for r in range(C.shape[1])))
    held_rows = None if C is None else [r for r, h in zip(rows, held) if h]
    refused = {lab: refusal(J[k], J[0], None if C is None else C[k][held], None if C is None else C[0][held],
                            held_rows, rise_max, val_rise)
               for k, lab in enumerate(labels)}
    return GuardResult(plist[i], labels[i], J[0], J[i], dict(zip(labels, J)),
                       None if C is None else dict(zip(labels, C)), rows, refused, dict(zip(labels, plist)), held)

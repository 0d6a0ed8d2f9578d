"""Scenario evaluation shared by the CLIs: metrics per joint from a Trace.

Two error conventions (see `CONVENTIONS`):
- "paper": the paper's e1 = ~q_d - q_a (Eq. 15): each law's own reference (the
  tracking differentiator's output for LADRC/SMC/DRSMC, q_d for PID or with
  reference feed-forward) against the measured angle the controller saw
  (sensor noise and delay included). Step-response shape metrics use the
  measured angle against the q_d step.
- "raw": the raw reference q_d against the true joint angle q (the TD's lag
  behind a moving reference counts as error).
"""
from __future__ import annotations

import numpy as np

from drsmc_jax import metrics, objectives
from drsmc_jax.objectives import ERROR_CONVENTIONS as CONVENTIONS  # the same two J_e is written on
from drsmc_jax.scenario import ScenarioSpec
CONVENTION_TITLES = {"paper": "errors: paper convention (e1 = law's reference - measured angle, Eq. 15)",
                     "raw": "errors: raw (q_d - true q)"}


def check_convention(convention: str) -> str:
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown error convention {convention!r}; choose from {CONVENTIONS} "
                         "('paper': law's reference - measured angle, Eq. 15; 'raw': q_d - true q)")
    return convention


def error_signals(trace, convention: str = "raw"):
    """(e, y): the tracking error and the response curve for the step metrics."""
    check_convention(convention)
    if convention == "raw":
        return trace.q_ref - trace.q, trace.q
    missing = [f for f in ("q_law", "q_meas") if getattr(trace, f) is None]
    if missing:
        raise ValueError(f"the paper convention needs a trace recorded with {missing} "
                         "(make_rollout(..., record=(..., 'q_meas', 'q_law')))")
    return trace.q_law - trace.q_meas, trace.q_meas


def scenario_metrics(trace, spec: ScenarioSpec, dt: float, convention: str = "raw", law_w=None,
                     u_scale=None) -> dict:
    """Per-joint metrics for a (batched or single) trace of the scenario `spec`.

    Step metrics apply to square/smooth_step references (first step window);
    Table 2 metrics to scenarios with a disturbance. `convention` picks the
    error (see the module docstring); chattering (of the torque) is the same in both.
    With `law_w` (objectives.LawWeights) the tuner's objective J_e (Eqs. 26-27 and the
    effort term, J4 normalised by `u_scale`, the rated torques) is a metric too, on this
    convention's errors; the trace then needs dq and dq_law as well.
    """
    if not isinstance(spec, ScenarioSpec):
        raise TypeError(f"scenario_metrics takes a ScenarioSpec (config.scenario_spec), got {type(spec).__name__}")
    e, y = error_signals(trace, convention)
    T = y.shape[-2]
    out = {"iae": metrics.iae(e, dt), "ise": metrics.ise(e, dt), "chattering": metrics.chattering(trace.tau)}
    if spec.is_step:
        k0, k1 = spec.step_window(dt, T)
        out.update(metrics.step_metrics(y, trace.q_ref, dt, k0, k1))
        if convention == "paper":  # e_ss of e1 itself, over the same samples as step_metrics' ess
            ss = max(1, (k1 - k0) // 10)
            out["ess"] = np.mean(np.abs(np.asarray(e)[..., k1 - ss:k1, :]), axis=-2)
    if spec.has_disturbance:
        out.update(metrics.disturbance_metrics(e, dt, float(spec.dist_t1), spec.metric_cycle()))
    if law_w is not None:
        out["J_e"] = objectives.law_objective(trace, dt, law_w._replace(errors=convention),
                                              1.0 if u_scale is None else u_scale)[0]
    out = metrics.to_numpy(out)
    out["diverged"] = np.asarray(trace.diverged)
    return out


def both_conventions(trace, spec: ScenarioSpec, dt: float, law_w=None, u_scale=None) -> dict:
    """{"paper": scenario_metrics(..., "paper"), "raw": scenario_metrics(..., "raw")}."""
    return {c: scenario_metrics(trace, spec, dt, c, law_w, u_scale) for c in CONVENTIONS}


UNITS = {"rise_time": "s", "settling_time": "s", "overshoot": "%", "ess": "deg", "M_p": "deg",
         "M_pp": "deg", "M_a": "deg", "iae": "deg s", "ise": "deg^2 s", "chattering": "Nm/step", "J_e": "1"}
_DEG = {"ess": 1, "M_p": 1, "M_pp": 1, "M_a": 1, "iae": 1, "ise": 2}


def display_value(name: str, v):
    """Convert radians to degrees for display where the unit is deg."""
    p = _DEG.get(name)
    return np.asarray(v) * (180.0 / np.pi) ** p if p else np.asarray(v)


def format_joint_table(m: dict, joint_names, convention: str = "raw") -> str:
    """Per-joint table of one run's metrics, titled with its error convention."""
    check_convention(convention)
    keys = [k for k in UNITS if k in m]
    labels = [f"{k} [{UNITS[k]}]" for k in keys]
    w = max([12] + [len(s) + 1 for s in labels])  # every header plus a space; 12 fits any .5g number
    wn = max([5] + [len(str(n)) for n in joint_names]) + 2
    head = f"{'joint':<{wn}}" + "".join(f"{s:>{w}}" for s in labels)
    rows = [CONVENTION_TITLES[convention], head, "-" * len(head)]
    for j, name in enumerate(joint_names):
        rows.append(f"{name:<{wn}}" + "".join(f"{display_value(k, m[k])[j]:>{w}.5g}" for k in keys))
    rows.append(f"{'mean':<{wn}}" + "".join(f"{np.mean(display_value(k, m[k])):>{w}.5g}" for k in keys))
    return "\n".join(rows + _inf_legend(m, keys))


INF_MEANING = {"rise_time": "t_r inf: never reached 90 % of the step",
               "settling_time": "t_s inf: never stayed inside the 2 % band to the end of the window"}


def _inf_legend(m: dict, keys) -> list:
    """One line per metric that holds inf, saying what inf means there."""
    out = [INF_MEANING.get(k, f"{k} inf: not finite (diverged or undefined)") for k in keys
           if k != "diverged" and np.any(~np.isfinite(np.asarray(display_value(k, m[k]), float)))]
    return ["  (" + "; ".join(out) + ")"] if out else []


TABLE1 = (("rise_time", "t_r [s]"), ("settling_time", "t_s [s]"), ("overshoot", "overshoot [%]"),
          ("ess", "e_ss [deg]"))
TABLE2 = (("M_p", "M_p [deg]"), ("M_pp", "M_p-p [deg]"), ("M_a", "M_a [deg]"))
EXTRA = (("iae", "IAE [deg s]"), ("chattering", "chattering [Nm/step]"), ("J_e", "J_e [1]"))


def format_compare_table(per_ctrl: dict, convention: str = "raw") -> str:
    """Paper-style table: metrics (mean over joints) as rows, controllers as columns,
    titled with its error convention."""
    check_convention(convention)
    names = list(per_ctrl)
    first = per_ctrl[names[0]]
    rows = [r for r in TABLE1 + TABLE2 + EXTRA if r[0] in first]
    def label_of(key, label):  # the JSON's key first, the paper's symbol beside it
        sym, unit = label.split(" [")
        return f"{key} [{unit}" if sym.lower() == key.lower() or sym == "IAE" else f"{key} ({sym}) [{unit}"

    labels = [label_of(k, lab) for k, lab in rows]
    wl = max([22] + [len(x) + 2 for x in labels])
    head = f"{'':<{wl}}" + "".join(f"{n.upper():>14}" for n in names)
    lines = [CONVENTION_TITLES[convention], head, "-" * len(head)]
    for (key, _), label in zip(rows, labels):
        vals = [float(np.mean(display_value(key, per_ctrl[n][key]))) for n in names]
        lines.append(f"{label:<{wl}}" + "".join(f"{v:>14.5g}" for v in vals))
    div = [n for n in names if bool(np.any(per_ctrl[n]["diverged"]))]
    lines.append(f"{'diverged':<{wl}}" + "".join(f"{('yes' if n in div else 'no'):>14}" for n in names))
    keys = [k for k, _ in rows]
    legend = sorted({line for n in names for line in _inf_legend(per_ctrl[n], keys)})
    if legend:
        lines.append("  (" + "; ".join(ln.strip(" ()") for ln in legend) + ", on at least one joint)")
    return "\n".join(lines)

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

from drsmc_jax import metrics
from drsmc_jax.objectives import ERROR_CONVENTIONS as CONVENTIONS  # the same two J_e is written on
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


def scenario_metrics(trace, sc_cfg: dict, dt: float, convention: str = "raw") -> dict:
    """Per-joint metrics for a (batched or single) trace of the scenario `sc_cfg`.

    Step metrics apply to square/smooth_step references (first step window);
    Table 2 metrics to scenarios with a disturbance. `convention` picks the
    error (see the module docstring); chattering (of the torque) is the same in both.
    """
    e, y = error_signals(trace, convention)
    T = y.shape[-2]
    out = {"iae": metrics.iae(e, dt), "ise": metrics.ise(e, dt), "chattering": metrics.chattering(trace.tau)}
    form = sc_cfg.get("form", "square")
    if form in ("square", "smooth_step"):
        k0 = int(round(float(sc_cfg.get("t0", 0.0)) / dt))
        half = 0.5 / float(sc_cfg.get("freq", 0.5)) if form == "square" else T * dt
        k1 = min(T, k0 + int(round(half / dt)))
        out.update(metrics.step_metrics(y, trace.q_ref, dt, k0, k1))
        if convention == "paper":  # e_ss of e1 itself, over the same samples as step_metrics' ess
            ss = max(1, (k1 - k0) // 10)
            out["ess"] = np.mean(np.abs(np.asarray(e)[..., k1 - ss:k1, :]), axis=-2)
    frac = float(sc_cfg.get("dist_tq_frac", 0.0))
    if frac > 0 or float(sc_cfg.get("dist_const", 0.0)) != 0:
        f = float(sc_cfg.get("dist_freq", 4.0))
        cycle = 1.0 / f if f > 0 else 1.0 / float(sc_cfg.get("freq", 1.0))
        cycle = float(sc_cfg.get("metric_cycle_s", cycle))  # window of M_p-p / M_a, if set
        out.update(metrics.disturbance_metrics(e, dt, float(sc_cfg.get("dist_t1", 0.5)), cycle))
    out = metrics.to_numpy(out)
    out["diverged"] = np.asarray(trace.diverged)
    return out


def both_conventions(trace, sc_cfg: dict, dt: float) -> dict:
    """{"paper": scenario_metrics(..., "paper"), "raw": scenario_metrics(..., "raw")}."""
    return {c: scenario_metrics(trace, sc_cfg, dt, c) for c in CONVENTIONS}


UNITS = {"rise_time": "s", "settling_time": "s", "overshoot": "%", "ess": "deg", "M_p": "deg",
         "M_pp": "deg", "M_a": "deg", "iae": "deg s", "ise": "deg^2 s", "chattering": "Nm/step"}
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
    return "\n".join(rows)


def plot_trace(path, trace, dt: float, joint_names, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    q = np.rad2deg(np.asarray(trace.q))
    qr = np.rad2deg(np.asarray(trace.q_ref))
    tau = np.asarray(trace.tau)
    t = np.arange(q.shape[0]) * dt
    nj = q.shape[1]
    fig, axes = plt.subplots(2, nj, figsize=(3.2 * nj, 6), sharex=True)
    ql = np.rad2deg(np.asarray(trace.q_law)) if getattr(trace, "q_law", None) is not None else None
    for j in range(nj):
        axes[0, j].plot(t, qr[:, j], "k--", lw=1, label="reference q_d")
        axes[0, j].plot(t, q[:, j], lw=1.2, label="joint")
        if ql is not None and not np.allclose(ql, qr):  # on top: e1 is this minus the measured joint
            axes[0, j].plot(t, ql[:, j], "--", color="tab:orange", lw=1.0, label="law's reference (TD output)")
        axes[0, j].set_title(joint_names[j], fontsize=9)
        axes[1, j].plot(t, tau[:, j], lw=0.8)
        axes[1, j].set_xlabel("time [s]")
    axes[0, 0].set_ylabel("angle [deg]")
    axes[1, 0].set_ylabel("torque [Nm]")
    h, lab = axes[0, 0].get_legend_handles_labels()  # one legend for all panels, outside the axes
    fig.legend(h, lab, loc="upper right", ncol=len(lab), fontsize=8, frameon=False)
    fig.suptitle(title, x=0.02, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


TABLE1 = (("rise_time", "t_r [s]"), ("settling_time", "t_s [s]"), ("overshoot", "overshoot [%]"),
          ("ess", "e_ss [deg]"))
TABLE2 = (("M_p", "M_p [deg]"), ("M_pp", "M_p-p [deg]"), ("M_a", "M_a [deg]"))
EXTRA = (("iae", "IAE [deg s]"), ("chattering", "chattering [Nm/step]"))


def format_compare_table(per_ctrl: dict, convention: str = "raw") -> str:
    """Paper-style table: metrics (mean over joints) as rows, controllers as columns,
    titled with its error convention."""
    check_convention(convention)
    names = list(per_ctrl)
    first = per_ctrl[names[0]]
    rows = [r for r in TABLE1 + TABLE2 + EXTRA if r[0] in first]
    head = f"{'':<22}" + "".join(f"{n.upper():>14}" for n in names)
    lines = [CONVENTION_TITLES[convention], head, "-" * len(head)]
    for key, label in rows:
        vals = [float(np.mean(display_value(key, per_ctrl[n][key]))) for n in names]
        lines.append(f"{label:<22}" + "".join(f"{v:>14.5g}" for v in vals))
    div = [n for n in names if bool(np.any(per_ctrl[n]["diverged"]))]
    lines.append(f"{'diverged':<22}" + "".join(f"{('yes' if n in div else 'no'):>14}" for n in names))
    return "\n".join(lines)


def plot_compare(path, traces: dict, dt: float, joint_names, title: str = "") -> None:
    """Fig. 6/7 style: each joint's angle under every controller, and their torques."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(traces)
    nj = len(joint_names)
    fig, axes = plt.subplots(2, nj, figsize=(3.2 * nj, 6), sharex=True)
    first = traces[names[0]]
    t = np.arange(np.asarray(first.q).shape[0]) * dt
    for j in range(nj):
        axes[0, j].plot(t, np.rad2deg(np.asarray(first.q_ref)[:, j]), "k--", lw=1, label="reference")
        for n in names:
            axes[0, j].plot(t, np.rad2deg(np.asarray(traces[n].q)[:, j]), lw=1.1, label=n.upper())
            axes[1, j].plot(t, np.asarray(traces[n].tau)[:, j], lw=0.8)
        axes[0, j].set_title(joint_names[j], fontsize=9)
        axes[1, j].set_xlabel("time [s]")
    axes[0, 0].set_ylabel("angle [deg]")
    axes[1, 0].set_ylabel("torque [Nm]")
    h, lab = axes[0, 0].get_legend_handles_labels()  # one legend for all panels, outside the axes
    fig.legend(h, lab, loc="upper right", ncol=len(lab), fontsize=8, frameon=False)
    fig.suptitle(title, x=0.02, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)

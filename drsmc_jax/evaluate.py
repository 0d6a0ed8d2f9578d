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


def scenario_metrics(trace, spec: ScenarioSpec, dt: float, convention: str = "raw") -> dict:
    """Per-joint metrics for a (batched or single) trace of the scenario `spec`.

    Step metrics apply to square/smooth_step references (first step window);
    Table 2 metrics to scenarios with a disturbance. `convention` picks the
    error (see the module docstring); chattering (of the torque) is the same in both.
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
    out = metrics.to_numpy(out)
    out["diverged"] = np.asarray(trace.diverged)
    return out


def both_conventions(trace, spec: ScenarioSpec, dt: float) -> dict:
    """{"paper": scenario_metrics(..., "paper"), "raw": scenario_metrics(..., "raw")}."""
    return {c: scenario_metrics(trace, spec, dt, c) for c in CONVENTIONS}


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
    return "\n".join(rows + _inf_legend(m, keys))


INF_MEANING = {"rise_time": "t_r inf: never reached 90 % of the step",
               "settling_time": "t_s inf: never stayed inside the 2 % band to the end of the window"}


def _inf_legend(m: dict, keys) -> list:
    """One line per metric that holds inf, saying what inf means there."""
    out = [INF_MEANING.get(k, f"{k} inf: not finite (diverged or undefined)") for k in keys
           if k != "diverged" and np.any(~np.isfinite(np.asarray(display_value(k, m[k]), float)))]
    return ["  (" + "; ".join(out) + ")"] if out else []


# one colour and line style per controller, the same in every figure (DRSMC drawn last)
STYLE = {"pid": ("tab:blue", "-"), "ladrc": ("tab:green", "-."), "smc": ("tab:purple", ":"),
         "drsmc": ("tab:red", "-")}
ORDER = ("pid", "smc", "ladrc", "drsmc")


def _style(name: str, k: int):
    return STYLE.get(name, (f"C{k % 10}", "--"))


def _marks(axes, j, t, *, rated=None, band=None, onset=None, q_final=None):
    """Torque limits, the 2 % settling band (around the step's target and around zero
    error) and the disturbance onset on joint j's three panels."""
    ang, err, tq = axes[0, j], axes[1, j], axes[2, j]
    if rated is not None:
        for sgn in (1, -1):
            tq.axhline(sgn * rated[j], color="0.35", ls=(0, (4, 2)), lw=0.8,
                       label="rated torque" if sgn > 0 else None)
        tq.set_ylim(-1.15 * rated[j], 1.15 * rated[j])
    if band is not None:
        err.axhspan(-band[j], band[j], color="0.85", lw=0, label="2 % band", zorder=0)
        err.set_ylim(-6 * band[j], 6 * band[j])  # zoomed: the step itself runs off this panel
        if q_final is not None:
            ang.axhspan(q_final[j] - band[j], q_final[j] + band[j], color="0.85", lw=0, zorder=0)
    if onset is not None:
        for ax in (ang, err, tq):
            ax.axvline(onset, color="0.2", ls="-.", lw=0.9, label="disturbance on" if ax is ang else None)


def _finish(fig, axes, path, title, joint_names, legend_from):
    for j, name in enumerate(joint_names):
        axes[0, j].set_title(name, fontsize=9)
        axes[-1, j].set_xlabel("time [s]")
    axes[0, 0].set_ylabel("angle [deg]")
    axes[1, 0].set_ylabel("tracking error [deg]")
    axes[2, 0].set_ylabel("motor torque [Nm]")
    h, lab = [], []
    for ax in legend_from:  # one legend for all panels, above them
        for hh, ll in zip(*ax.get_legend_handles_labels()):
            if ll not in lab:
                h.append(hh)
                lab.append(ll)
    fig.legend(h, lab, loc="upper center", bbox_to_anchor=(0.5, 0.975), ncol=min(len(lab), 8), fontsize=8,
               frameon=False)
    fig.suptitle(title, x=0.01, y=0.995, ha="left", va="top", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=110)
    return lab


def plot_trace(path, trace, dt: float, joint_names, title: str = "", *, rated=None, band=None, onset=None,
               name: str = "") -> list:
    """Angles (with the law's own reference), the raw tracking error and the motor
    torque per joint. `rated` (nj,) Nm marks the torque limits; `band` (nj,) deg
    the 2 % settling band of a step; `onset` [s] the disturbance's start. Returns the
    legend's labels."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    q = np.rad2deg(np.asarray(trace.q))
    qr = np.rad2deg(np.asarray(trace.q_ref))
    tau = np.asarray(trace.tau)
    t = np.arange(q.shape[0]) * dt
    nj = q.shape[1]
    color, _ = _style(name, 0)
    fig, axes = plt.subplots(3, nj, figsize=(3.2 * nj, 8), sharex=True, squeeze=False)
    ql = np.rad2deg(np.asarray(trace.q_law)) if getattr(trace, "q_law", None) is not None else None
    for j in range(nj):
        axes[0, j].plot(t, qr[:, j], "k--", lw=1, label="reference q_d")
        axes[0, j].plot(t, q[:, j], color=color, lw=1.2, label="joint q")
        if ql is not None and not np.allclose(ql, qr):  # e1 (Eq. 15) is this minus the measured joint
            axes[0, j].plot(t, ql[:, j], ":", color="tab:orange", lw=1.2, label="law's reference (TD output)")
        axes[1, j].axhline(0, color="k", lw=0.5)
        axes[1, j].plot(t, qr[:, j] - q[:, j], color=color, lw=1.0, label="raw error q_d - q")
        if ql is not None and not np.allclose(ql, qr) and getattr(trace, "q_meas", None) is not None:
            e1 = ql[:, j] - np.rad2deg(np.asarray(trace.q_meas)[:, j])
            axes[1, j].plot(t, e1, ":", color="tab:orange", lw=1.0, label="paper e1 = law's ref - q_meas")
        axes[2, j].plot(t, tau[:, j], color=color, lw=0.8, label="motor torque")
        _marks(axes, j, t, rated=rated, band=band, onset=onset, q_final=None if band is None else qr[-1])
    labels = _finish(fig, axes, path, title, joint_names, axes[:, 0])
    plt.close(fig)
    return labels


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


def plot_compare(path, traces: dict, dt: float, joint_names, title: str = "", *, rated=None, band=None,
                 onset=None) -> list:
    """Fig. 6/7 style: each joint's angle, raw error and torque under every controller,
    with the marks of `plot_trace`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = sorted(traces, key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER))
    nj = len(joint_names)
    fig, axes = plt.subplots(3, nj, figsize=(3.2 * nj, 8), sharex=True, squeeze=False)
    first = traces[names[0]]
    qr = np.rad2deg(np.asarray(first.q_ref))
    t = np.arange(qr.shape[0]) * dt
    for j in range(nj):
        axes[0, j].plot(t, qr[:, j], "k--", lw=1, label="reference q_d")
        axes[1, j].axhline(0, color="k", lw=0.5)
        for k, n in enumerate(names):
            color, ls = _style(n, k)
            q = np.rad2deg(np.asarray(traces[n].q)[:, j])
            lw = 1.6 if n == "drsmc" else 1.1
            axes[0, j].plot(t, q, color=color, ls=ls, lw=lw, label=n.upper())
            axes[1, j].plot(t, qr[:, j] - q, color=color, ls=ls, lw=lw)
            # torques: chattering laws drawn thin and translucent so the others stay visible
            axes[2, j].plot(t, np.asarray(traces[n].tau)[:, j], color=color, lw=0.7, alpha=0.75)
        _marks(axes, j, t, rated=rated, band=band, onset=onset, q_final=None if band is None else qr[-1])
    labels = _finish(fig, axes, path, title, joint_names, axes[:, 0])
    plt.close(fig)
    return labels

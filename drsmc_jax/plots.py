"""Every figure the project draws, in one place: traces of one run (`plot_trace`), of
several controllers (`plot_compare`), joint errors in the paper's convention
(`plot_errors`, Figs. 8/12/14), the actuation network's validation (Fig. 3) and the
transfer experiment (Fig. 4). matplotlib loads (Agg, no display) only when one is drawn."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drsmc_jax.evaluate import error_signals

if TYPE_CHECKING:
    from drsmc_jax.actuator_data import Log


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt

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
    plt = _pyplot()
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


def plot_compare(path, traces: dict, dt: float, joint_names, title: str = "", *, rated=None, band=None,
                 onset=None) -> list:
    """Fig. 6/7 style: each joint's angle, raw error and torque under every controller,
    with the marks of `plot_trace`."""
    plt = _pyplot()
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

def plot_errors(path, traces: dict, dt, joint_names, title, t1=None):
    """Figs. 8/12/14 style: each joint's tracking error e1 = law's reference - measured
    angle (the paper convention, Eq. 15) under each run; one legend for all panels."""
    plt = _pyplot()
    nj = len(joint_names)
    fig, axes = plt.subplots(1, nj, figsize=(3.2 * nj, 3.8), sharex=True)
    for label, tr in traces.items():
        e = np.rad2deg(np.asarray(error_signals(tr, "paper")[0]))
        t = np.arange(e.shape[0]) * dt
        for j in range(nj):
            axes[j].plot(t, e[:, j], lw=0.9, label=label)
    for j in range(nj):
        axes[j].set_title(joint_names[j], fontsize=9)
        axes[j].set_xlabel("time [s]")
        if t1 is not None:
            axes[j].axvline(t1, color="k", lw=0.7, ls=":", label=f"disturbance onset (t1 = {t1:g} s)")
    axes[0].set_ylabel("e1 = law ref - measured [deg]")
    h, lab = axes[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="upper right", ncol=len(lab), fontsize=8, frameon=False)
    fig.suptitle(title, x=0.02, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.92))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_validation(path, net, log: Log, joint: int = 1, window: float = 0.3) -> None:
    """Fig. 3: commanded (= ideal model), delivered and MLP-predicted torque around the
    largest commanded step of the log's first run."""
    import jax.numpy as jnp

    from drsmc_jax import actuation_net as an
    plt = _pyplot()
    H = net.history
    tc, qv, tq = log.tau_cmd[0], log.qvel[0], log.tau[0]
    k = int(np.argmax(np.abs(np.diff(tc[:, joint])))) + 1
    n = int(window * log.rate_hz)
    lo, hi = max(H, k - n // 3), min(len(tc), k + n)
    idx = np.arange(lo, hi)
    th = np.stack([tc[i - H + 1:i + 1] for i in idx])
    vh = np.stack([qv[i - H + 1:i + 1] for i in idx])
    pred = np.asarray(an.predict(net, jnp.asarray(th, jnp.float32), jnp.asarray(vh, jnp.float32)))[:, joint]
    t = (idx - k) / log.rate_hz
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, tc[idx, joint], "k--", lw=1, label="commanded (= ideal model)")
    ax.plot(t, tq[idx, joint], lw=1.4, label="delivered (twin)")
    ax.plot(t, pred, lw=1.2, label="actuation network")
    ax.set_xlabel("time from step [s]")
    ax.set_ylabel(f"{log.joint_names[joint]} torque [Nm]")
    ax.legend()
    ax.set_title("Actuation network validation (cf. Fig. 3)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_transfer(path, traces: dict, dt: float, joint_names) -> None:
    """Fig. 4 style: one joint's square-wave response per gain set, simulation vs twin."""
    plt = _pyplot()
    j = 1  # the shoulder carries the most gravity load
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, tag in zip(axes, ("ideal", "mlp")):
        for where, ls in (("sim", "-"), ("twin", "-")):
            tr = traces[tag][where]
            t = np.arange(np.asarray(tr.q).shape[0]) * dt
            ax.plot(t, np.rad2deg(np.asarray(tr.q)[:, j]), ls, lw=1.2, label=where)
        ax.plot(t, np.rad2deg(np.asarray(tr.q_ref)[:, j]), "k--", lw=0.8, label="reference")
        ax.set_title(f"tuned with the {'ideal actuator' if tag == 'ideal' else 'actuation network'}")
        ax.set_xlabel("time [s]")
    axes[0].set_ylabel(f"{joint_names[j]} angle [deg]")
    axes[0].legend(fontsize=8)
    fig.suptitle("Transfer to the hardware twin (cf. Fig. 4)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

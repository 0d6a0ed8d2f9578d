"""report.md for a train.reproduce folder: the paper's tables beside the measured ones,
and every Section 4 claim checked against the numbers.

    python -m train.report runs/reproduce     # rewrite report.md from metrics.json

Nothing here is typed in except the paper's own figures (PAPER_TABLE1) and the
claims' wording; every measured number comes from metrics.json. The comparison
with the paper and the claims use the paper's error convention (e1 = the law's
own reference - the measured angle, Eq. 15); the raw convention (q_d - true q)
is shown beside it. A hand-written <folder>/notes.md, if present, is included.
"""
from __future__ import annotations

import argparse

from train import common


def build_parser():
    p = argparse.ArgumentParser(prog="python -m train.report", description=__doc__,
                                formatter_class=common.HelpFormatter)
    p.add_argument("folder", nargs="?", default="runs/reproduce", help="a train.reproduce output folder")
    return p


# --help answers before NumPy loads
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import json  # noqa: E402
import pathlib  # noqa: E402

import numpy as np  # noqa: E402

NAMES = ("pid", "ladrc", "smc", "drsmc")
# Table 1 of the paper (real robot, means over the 6 joints)
PAPER_TABLE1 = {"rise_time": (0.2097, 0.2482, 0.2442, 0.2162), "settling_time": (0.9834, 0.4096, 0.3213, 0.2763),
                "overshoot": (29.7891, 0.1747, 0.0001, 0.0984), "ess": (0.0300, 0.0217, 0.0159, 0.0018)}
LABELS = {"rise_time": "t_r [s]", "settling_time": "t_s [s]", "overshoot": "overshoot [%]", "ess": "e_ss [deg]",
          "M_p": "M_p [deg]", "M_pp": "M_p-p [deg]", "M_a": "M_a [deg]", "iae": "IAE [deg s]",
          "chattering": "chattering [Nm/step]"}
WHERE = {"sim": "simulation", "twin": "hardware twin"}
CONVENTIONS = ("paper", "raw")
CONV_TITLE = {"paper": "errors: paper convention (e1 = law's reference - measured angle, Eq. 15)",
              "raw": "errors: raw (q_d - true q)"}
NOTES_FILE = "notes.md"
NOTES_HEADING = "## Notes on unsupported claims (written after the run)"


class LayoutError(ValueError):
    pass


def check_layout(res) -> None:
    """metrics.json must key its measured blocks by error convention (train.reproduce since
    the paper/raw split); an older file is refused with a clear message."""
    bad = [b for b in ("table1", "table2", "fig14", "robust") if b in res
           and not all(c in res[b] for c in CONVENTIONS)]
    if bad:
        raise LayoutError(f"metrics.json has no 'paper'/'raw' error conventions in {bad} (written by an older "
                          "train.reproduce); rerun python -m train.reproduce")


CONV_BLOCKS = ("table1", "table2", "table2_ff", "fig14", "tuning_seeds", "robust")


def view(res, conv: str) -> dict:
    """metrics.json seen in one convention: every block as train.reproduce wrote it before
    the convention split ({"table1": {"sim": {ctrl: ...}}, ...}); the rest unchanged."""
    if conv not in CONVENTIONS:
        raise ValueError(f"unknown error convention {conv!r}; choose from {CONVENTIONS}")
    return {k: (v.get(conv, {}) if k in CONV_BLOCKS else v) for k, v in res.items()}


def _v(res, table, where, ctrl, key):
    return float(res[table][where][ctrl].get(key, np.nan))


def _best(res, table, where, key, largest=False):
    vals = {n: _v(res, table, where, n, key) for n in NAMES}
    f = max if largest else min
    return f(vals, key=lambda n: vals[n] if np.isfinite(vals[n]) else (-np.inf if largest else np.inf)), vals


def _fmt(x):
    if x is None or np.isnan(x):
        return "n/a"
    return "never" if np.isinf(x) else f"{x:.4g}"


def _vals(vals, unit=""):
    return ", ".join(f"{n.upper()} {_fmt(v)}{unit}" for n, v in vals.items())


def _cell(text: str) -> str:
    """Text for a markdown table cell: a '|' (as in max |e|) would end the cell."""
    return text.replace("|", "\\|")


def _reduction(a, b):
    """percent by which b is below a"""
    return (a - b) / a * 100 if a else np.nan


def claims(res, conv: str = "paper") -> list[dict]:
    """Each claim of the paper's Section 4: wording, where checked, verdict, evidence.
    Errors (and the step-response curve) are read in the convention `conv`, the paper's by
    default; the actuation claims (Fig. 3/4) come from train.transfer (true angles)."""
    out = []
    res = view(res, conv)

    def add(claim, where, ok, evidence):
        out.append({"claim": claim, "where": where, "supported": bool(ok), "evidence": evidence})

    for where in ("sim", "twin"):
        if where not in res.get("table1", {}):
            continue
        for key, what in (("settling_time", "the shortest settling time"), ("ess", "the smallest steady-state error")):
            b, vals = _best(res, "table1", where, key)
            add(f"DRSMC has {what} (Table 1, Fig. 6/10)", where, b == "drsmc",
                f"best: {b.upper()}; {_vals(vals)}")
        b, vals = _best(res, "table1", where, "overshoot", largest=True)
        add("PID has the largest overshoot (Table 1: 29.8 %)", where, b == "pid", f"largest: {b.upper()}; "
            f"{_vals(vals, ' %')}")
        tr_p, tr_d = _v(res, "table1", where, "pid", "rise_time"), _v(res, "table1", where, "drsmc", "rise_time")
        add("DRSMC's rise time is close to PID's, the fastest the system gives (within 10 %; paper: 3 %)", where,
            abs(tr_d - tr_p) <= 0.1 * tr_p, f"t_r DRSMC {_fmt(tr_d)} s vs PID {_fmt(tr_p)} s "
            f"({_fmt((tr_d / tr_p - 1) * 100)} %)")
        ts_d = _v(res, "table1", where, "drsmc", "settling_time")
        add("DRSMC's settling time approximates its rise time (smooth transient; paper: t_s/t_r = 1.28)", where,
            ts_d <= 1.5 * tr_d, f"t_s/t_r = {_fmt(ts_d / tr_d)}")
        os_d = _v(res, "table1", where, "drsmc", "overshoot")
        add("DRSMC mostly exhibits no overshoot (< 1 %; paper 0.098 %)", where, os_d < 1.0, f"{_fmt(os_d)} %")
        for a, b, key, pct, name in (("pid", "ladrc", "settling_time", 58.3, "settling time"),
                                     ("pid", "ladrc", "ess", 27.6, "steady-state error"),
                                     ("ladrc", "smc", "settling_time", 21.5, "settling time"),
                                     ("ladrc", "smc", "ess", 26.7, "steady-state error")):
            va, vb = _v(res, "table1", where, a, key), _v(res, "table1", where, b, key)
            r = _reduction(va, vb)
            add(f"{b.upper()} reduces the {name} against {a.upper()} (paper: by {pct} %)", where, r > 0,
                f"{a.upper()} {_fmt(va)} -> {b.upper()} {_fmt(vb)}: {_fmt(r)} % lower")
        trs = {n: _v(res, "table1", where, n, "rise_time") for n in NAMES}
        add("SMC rises more slowly than PID and DRSMC (Fig. 6)", where,
            trs["smc"] > trs["pid"] and trs["smc"] > trs["drsmc"], f"t_r: {_vals(trs, ' s')}")
    for where in ("sim", "twin"):
        if where not in res.get("table2", {}):
            continue
        for key, largest, who, what in (("M_p", True, "pid", "PID has the largest error caused by the dynamic "
                                         "disturbance (M_p)"),
                                        ("M_a", True, "pid", "PID has the largest stable error (M_a)"),
                                        ("M_pp", False, "drsmc", "DRSMC has the least peak-valley error (M_p-p)"),
                                        ("M_a", False, "drsmc", "DRSMC has the least average error (M_a)")):
            b, vals = _best(res, "table2", where, key, largest=largest)
            add(f"{what} (Table 2, Fig. 8/12)", where, b == who,
                f"{'largest' if largest else 'least'}: {b.upper()}; {_vals(vals, ' deg')}")
        v = {n: {k: _v(res, "table2", where, n, k) for k in ("M_p", "M_a")} for n in NAMES}
        add("LADRC suppresses the disturbance, especially its constant part, against PID (M_a lower)", where,
            v["ladrc"]["M_a"] < v["pid"]["M_a"], f"M_a LADRC {_fmt(v['ladrc']['M_a'])} vs PID {_fmt(v['pid']['M_a'])} deg")
        add("SMC greatly decreases the maximum error against LADRC (M_p lower)", where,
            v["smc"]["M_p"] < v["ladrc"]["M_p"], f"M_p SMC {_fmt(v['smc']['M_p'])} vs LADRC {_fmt(v['ladrc']['M_p'])} deg")
        add("SMC's stable error is larger than LADRC's (M_a higher)", where, v["smc"]["M_a"] > v["ladrc"]["M_a"],
            f"M_a SMC {_fmt(v['smc']['M_a'])} vs LADRC {_fmt(v['ladrc']['M_a'])} deg")
    for where, d in res.get("fig14", {}).items():
        freqs = sorted(d, key=float)
        ma = [d[f]["M_a"] for f in freqs]
        total = ", ".join(f"{float(f):g} Hz {_fmt(m)}" for f, m in zip(freqs, ma))
        if all("M_a_added" in d[f] for f in freqs):
            # judged on the error the disturbance adds: the total also holds the error of
            # tracking the sine with no disturbance at all, larger than that at low frequencies
            add_ = [d[f]["M_a_added"] for f in freqs]
            add("DRSMC suppresses low-frequency disturbances best: the error it adds grows with the disturbance "
                "frequency (Fig. 14)", where, bool(np.all(np.diff(add_) >= 0)),
                "M_a added by the disturbance (e with minus e without, same noise): "
                + ", ".join(f"{float(f):g} Hz {_fmt(m)}" for f, m in zip(freqs, add_))
                + f" deg; total M_a: {total} deg; no disturbance: {_fmt(d[freqs[0]]['M_a_no_dist'])} deg")
        else:  # metrics.json from before the no-disturbance baseline
            add("DRSMC suppresses low-frequency disturbances best: its error grows with the disturbance frequency "
                "(Fig. 14)", where, bool(np.all(np.diff(ma) >= 0)), f"M_a: {total} deg")
        low = [f for f in freqs if float(f) <= 0.5]
        mx = max(d[f]["max_err_last_1s"] for f in low)
        floor = d[low[0]].get("max_err_no_dist_last_1s")
        add("DRSMC's joint error stays under 0.01 deg within the -3 dB bandwidth (0 and 0.5 Hz) (Fig. 14)", where,
            mx < 0.01, "max |e| over the last second: " + ", ".join(
                f"{float(f):g} Hz {_fmt(d[f]['max_err_last_1s'])}" for f in low) + " deg"
            + (f" (no disturbance: {_fmt(floor)} deg)" if floor is not None else ""))
    act = res.get("actuation")
    if act:
        v = act.get("network_val", {})
        if "mae" in v:
            add("The actuation network predicts the delivered torque better than the ideal model (Fig. 3)", "twin",
                v["mae"] < v["mae_ideal"], f"validation MAE net {_fmt(v['mae'])} vs ideal {_fmt(v['mae_ideal'])} Nm "
                "(paper: 0.297 vs 0.578)")
        t = act.get("transfer", {})
        if t:
            def deg(tag, k):
                return t[tag]["twin"][k] - t[tag]["sim"][k]
            tw = {tag: t[tag]["twin"] for tag in ("ideal", "mlp")}
            ok = tw["mlp"]["settling_time"] < tw["ideal"]["settling_time"] and tw["mlp"]["overshoot"] < tw["ideal"]["overshoot"]
            add("Gains tuned with the actuation network in the loop transfer to the robot better (Fig. 4)", "twin", ok,
                f"on the twin: tuned-with-network t_s {_fmt(tw['mlp']['settling_time'])} s, overshoot "
                f"{_fmt(tw['mlp']['overshoot'])} %; tuned-with-ideal t_s {_fmt(tw['ideal']['settling_time'])} s, "
                f"overshoot {_fmt(tw['ideal']['overshoot'])} % (sim->twin change of t_s: network "
                f"{_fmt(deg('mlp', 'settling_time'))} s, ideal {_fmt(deg('ideal', 'settling_time'))} s)")
    rb = res.get("robust", {})
    for scen, keys in (("square", ("settling_time", "ess")), ("disturbance", ("M_pp", "M_a"))):
        r = rb.get(scen, {}).get("sim")
        if not r:
            continue
        for k in keys:
            share = r["best_share"][k]
            add(f"Robustness (asserted in Sec. 5): DRSMC stays best on {LABELS[k]} across tuning seeds, noise seeds "
                f"and perturbed plants (best in most cases)", "sim", share["drsmc"] > 0.5,
                f"share of {r['cases_per_controller']} cases won: " + ", ".join(
                    f"{n.upper()} {share[n] * 100:.0f} %" for n in NAMES))
    return out


def extra_claims(res) -> list[dict]:
    """Checks beyond the paper's claims, listed apart and not counted among them."""
    out = []
    ff = view(res, "raw").get("table2_ff", {})
    for where in ("sim", "twin"):
        if where not in ff:
            continue
        d, p = float(ff[where]["drsmc"].get("M_a", np.nan)), float(ff[where]["pid"].get("M_a", np.nan))
        out.append({"claim": f"DRSMC's M_a below PID's with reference feed-forward (raw convention, {WHERE[where]})",
                    "where": where, "supported": bool(d < p),
                    "evidence": f"M_a DRSMC {_fmt(d)} vs PID {_fmt(p)} deg (scenario `disturbance_ff`, nominal case)"})
    return out


def _table(tabs, keys, paper=None) -> str:
    """tabs: [(row suffix, {"sim": {ctrl: metrics}, "twin": ...}), ...], one row block each."""
    head = "| | " + " | ".join(n.upper() for n in NAMES) + " |"
    lines = [head, "|---" * (len(NAMES) + 1) + "|"]
    for bi, (suffix, tab) in enumerate(tabs):
        if bi:
            lines.append(f"| **{suffix}** |" + " |" * len(NAMES))
        sfx = f", {suffix}" if bi else ""
        for k in keys:
            if paper and k in paper and not bi:
                lines.append(f"| {LABELS[k]} paper (robot) | " + " | ".join(f"{v:.4g}" for v in paper[k]) + " |")
            for where in ("sim", "twin"):
                if where in tab:
                    lines.append(f"| {LABELS[k]} {WHERE[where]}{sfx} | " + " | ".join(
                        _fmt(float(tab[where][n].get(k, np.nan))) for n in NAMES) + " |")
        for where in ("sim", "twin"):
            if where in tab:
                div = [n.upper() for n in NAMES if tab[where][n].get("diverged")]
                if div:
                    lines.append(f"| diverged ({WHERE[where]}{sfx}) | " + " | ".join(
                        "yes" if n.upper() in div else "no" for n in NAMES) + " |")
    return "\n".join(lines)


def _spread_table(d, keys) -> str:
    lines = ["| | " + " | ".join(n.upper() for n in NAMES) + " |", "|---" * (len(NAMES) + 1) + "|"]
    for k in keys:
        lines.append(f"| {LABELS[k]} | " + " | ".join(
            f"{_fmt(d[n][k]['mean'])} ± {_fmt(d[n][k]['std'])} [{_fmt(d[n][k]['min'])}, {_fmt(d[n][k]['max'])}]"
            for n in NAMES) + " |")
    return "\n".join(lines)


def _fig14_table(d) -> list:
    fs0 = sorted(d.get("sim", next(iter(d.values()))), key=float)
    L = ["| | " + " | ".join(f"{float(f):g} Hz" for f in fs0) + " |", "|---" * (len(fs0) + 1) + "|"]
    for where, dd in d.items():
        fs = sorted(dd, key=float)
        for k, lab in (("M_p", "M_p [deg]"), ("M_a", "M_a [deg]"), ("max_err_last_1s", "max abs e, last 1 s [deg]"),
                       ("M_a_added", "M_a added by the disturbance [deg]"),
                       ("max_added_last_1s", "max abs added, last 1 s [deg]")):
            if all(k in dd[f] for f in fs):
                L.append(f"| {lab} {WHERE[where]} | " + " | ".join(_fmt(dd[f][k]) for f in fs) + " |")
    none = [(WHERE[w], dd[f]) for w, dd in d.items() for f in sorted(dd, key=float)[:1] if "M_a_no_dist" in dd[f]]
    if none:
        L += ["", "The same case with no disturbance: " + "; ".join(
            f"{w} M_a {_fmt(m['M_a_no_dist'])} deg, max abs e over the last second {_fmt(m['max_err_no_dist_last_1s'])} deg"
            for w, m in none) + ". 'Added' is e(with) - e(without) under the same sensor noise, on the same windows."]
    return L


def _delay_note(meta) -> str:
    """How much of e1 the sensor delay alone makes on Table 2's sine (from the run's config)."""
    cfg = meta.get("config", {})
    try:
        d = int(cfg["sensor"]["delay_steps"]) * float(cfg["arm"]["dt"])
        sc = cfg["scenario"]["disturbance"]
        peak = float(sc["amp_deg"]) * 2 * np.pi * float(sc["freq"]) * d
    except (KeyError, TypeError, ValueError):
        return ""
    return (f" e1 is the error as the controller sees it: the measured angle lags the true one by the sensor "
            f"delay ({d * 1e3:g} ms; on Table 2's {float(sc['amp_deg']):g} deg, {float(sc['freq']):g} Hz sine up "
            f"to {peak:.3g} deg, mean {peak * 2 / np.pi:.3g} deg) and carries the sensor noise "
            f"({cfg['sensor'].get('noise_std_deg', '?')} deg std), so a law that holds its measured angle on its "
            "reference leaves the true joint that much ahead; the step times of the measured angle come "
            f"{d * 1e3:g} ms later than the true angle's.")


def render(res, notes: str | None = None) -> str:
    check_layout(res)
    meta = res.get("meta", {})
    b = meta.get("budget", {})
    cl = claims(res)
    xl = extra_claims(res)
    n_ok = sum(c["supported"] for c in cl)
    t = meta.get("timings", {})
    P, R = view(res, "paper"), view(res, "raw")
    L = ["# Reproduction of the paper's Section 4", "",
         f"Generated by `python -m train.reproduce` on {meta.get('date', '?')} ({meta.get('device', '?')}, "
         f"jax {meta.get('jax', '?')}, drsmc_jax {meta.get('drsmc_jax', '?')}); config "
         f"`{meta.get('config_file', '?')}` with overrides {meta.get('overrides', [])}; tuning seeds "
         f"{meta.get('tuning_seeds')}, {meta.get('noise_seeds')} sensor-noise seeds per robustness case.",
         f"Budget: population {b.get('population')}, {b.get('generations')} generations per stage, "
         f"{b.get('scenarios_per_candidate')} scenarios per candidate, {b.get('horizon_s')} s rollouts "
         f"(paper: 400 x 400). Wall time"
         + (" of this invocation, which resumed an earlier one (what that one finished is not in it)"
            if meta.get("resumed") else "")
         + f": tuning {t.get('tuning_s', 0):.0f} s, evaluation "
         f"{t.get('evaluation_s', 0):.0f} s, actuation network + transfer "
         f"{t.get('actuation_net_s', 0) + t.get('actuation_s', 0):.0f} s.",
         "Every number below is read from `metrics.json` in this folder; the gains are in `gains/`"
         + (" (simulation) and `gains_net/` (hardware twin)." if meta.get("twin_gains_tuned_with") == "network"
            else "."),
         "The paper's Table 1 is from the real robot; here 'simulation' is the nominal simulated arm "
         f"(plant step: {meta.get('plant_backend') or meta.get('config', {}).get('tune', {}).get('backend', 'mjx')}) and "
         "'hardware twin' the perturbed arm with the twin's drives (delay, current lag, noise, ripple, "
         "Stribeck friction, +8 % links, 0.5 kg payload), whose settings no tuner reads. "
         + ("The simulation rows run gains tuned with the ideal actuator; the twin rows run gains tuned "
            "with the actuation network in the loop (Sec. 3.2: learned from the twin's logs, as the paper "
            "tunes for its robot), each by the same pipeline and budget."
            if meta.get("twin_gains_tuned_with") == "network" else
            "Both run gains tuned with the ideal actuator (no actuation network this run)."),
         "Errors are given in two conventions (see 'How the numbers are measured'): the **paper convention** "
         "e1 = law's reference - measured angle (Eq. 15), used for the comparison with the paper and for every "
         "verdict, and the **raw** convention q_d - true q beside it; each table says which it shows.", "",
         f"**Claims supported: {n_ok} of {len(cl)}.** (paper convention"
         + (f"; {len(xl)} extra checks listed apart, not counted)" if xl else ")"), "",
         "## Table 1: square-wave step response (means over the 6 joints)",
         "Figures: `fig6_7_square_sim.png` (angles and torques, simulation), `fig10_11_square_twin.png` (twin).", "",
         f"{CONV_TITLE['paper']}; t_r, t_s and overshoot of the measured angle against the q_d step; "
         "beside the paper's numbers:", "",
         _table([("", P.get("table1", {}))], ("rise_time", "settling_time", "overshoot", "ess", "iae", "chattering"),
                PAPER_TABLE1), "",
         f"{CONV_TITLE['raw']}; t_r, t_s and overshoot of the true angle:", "",
         _table([("", R.get("table1", {}))], ("rise_time", "settling_time", "overshoot", "ess", "iae", "chattering")),
         "", "## Table 2: disturbance rejection, Eq. 29 (Tq_i = 25 % of rated, 4 Hz, t1 = 0.5 s; sine 11.46 deg, 1 Hz)",
         "The paper gives Table 2's orderings, not numbers usable here. Figures: `fig8_disturbance_sim.png`, "
         "`fig12_13_disturbance_twin.png` (joint errors e1, paper convention) and `*_angles.png` (angles and "
         "torques).", "",
         f"{CONV_TITLE['paper']}:", "",
         _table([("", P.get("table2", {}))], ("M_p", "M_pp", "M_a", "iae", "chattering")), "",
         f"{CONV_TITLE['raw']}" + (
             "; the last row block is the same case with reference feed-forward (scenario `disturbance_ff`: the "
             "laws take the sine's analytic derivatives instead of the TD's; first tuning seed, nominal plant, "
             "noise seed 0; figures `*_disturbance_ff_*.png`):" if R.get("table2_ff") else ":"), "",
         _table([("", R.get("table2", {}))] + ([("with reference feed-forward", R["table2_ff"])]
                                               if R.get("table2_ff") else []),
                ("M_p", "M_pp", "M_a", "iae", "chattering")), ""]
    if P.get("fig14"):
        L += ["## Fig. 14: DRSMC under disturbance frequencies d1-d4 = 0, 0.5, 1, 4 Hz",
              "Figures: `fig14_dist_freqs_sim.png`, `fig14_dist_freqs_twin.png` (e1, paper convention).", ""]
        for conv, V in (("paper", P), ("raw", R)):
            if V.get("fig14"):
                L += [f"{CONV_TITLE[conv]}:", ""] + _fig14_table(V["fig14"]) + [""]
    act = res.get("actuation")
    if act:
        v = act.get("network_val", {})
        L += ["## Fig. 3 and Fig. 4: actuation network and transfer",
              f"Network validation (held-out twin runs, mean over joints): MAE {_fmt(v.get('mae'))} Nm vs the ideal "
              f"actuator's {_fmt(v.get('mae_ideal'))} Nm; RMS {_fmt(v.get('rms'))} vs {_fmt(v.get('rms_ideal'))} Nm "
              "(paper: MAE 0.297 vs 0.578). Figure: `fig3_actuation_network.png`.", "",
              "DRSMC tuned twice (the same pipeline and budget, first tuning seed), with the ideal actuator and with "
              "the network in the loop, then run on the square wave (`fig4_transfer.png`; errors raw, q_d - true q, "
              "from `train.transfer`):", "",
              "| tuned with | where | t_s [s] | overshoot [%] | e_ss [deg] | t_r [s] |", "|---|---|---|---|---|---|"]
        for tag, r in act.get("transfer", {}).items():
            for where in ("sim", "twin"):
                m = r[where]
                L.append(f"| {'ideal actuator' if tag == 'ideal' else 'actuation network'} | {where} | "
                         f"{_fmt(m['settling_time'])} | {_fmt(m['overshoot'])} | {_fmt(m['ess'])} | "
                         f"{_fmt(m['rise_time'])} |")
        L.append("")
    if P.get("robust"):
        L += ["## Robustness: tuning seeds x noise seeds x perturbed plants",
              "Mean ± std [min, max] over all cases; plants: link mass x "
              + "/".join(sorted({f"{p['mass_scale']:g}" for p in res.get('plants', [])}))
              + ", friction (Coulomb, viscous) x "
              + "/".join(sorted({f"{p['friction_scale']:g}" for p in res.get('plants', [])}))
              + ". Every case is in `robust_cases.csv` (one row per case and convention).", ""]
        for scen, keys in (("square", ("rise_time", "settling_time", "overshoot", "ess")),
                           ("disturbance", ("M_p", "M_pp", "M_a"))):
            for where, r in P["robust"].get(scen, {}).items():
                L += [f"### {scen}, {WHERE[where]} ({r['cases_per_controller']} cases per controller; diverged: "
                      + ", ".join(f"{n.upper()} {r['diverged'][n]}" for n in NAMES) + ")", ""]
                for conv, V in (("paper", P), ("raw", R)):
                    rc = V.get("robust", {}).get(scen, {}).get(where)
                    if not rc:
                        continue
                    L += [f"{CONV_TITLE[conv]}:", "", _spread_table(rc["spread"], keys), "",
                          "Share of cases in which each controller is best: " + "; ".join(
                              f"{LABELS[k]}: " + ", ".join(f"{n.upper()} {rc['best_share'][k][n] * 100:.0f} %"
                                                           for n in NAMES) for k in keys), ""]
        if P.get("tuning_seeds"):
            L += ["### Over tuning seeds only (nominal plant, all noise seeds)", ""]
            for scen, keys in (("square", ("settling_time", "ess")), ("disturbance", ("M_pp", "M_a"))):
                for where in P["tuning_seeds"].get(scen, {}):
                    for conv, V in (("paper", P), ("raw", R)):
                        d = V.get("tuning_seeds", {}).get(scen, {}).get(where)
                        if d:
                            L += [f"{scen}, {WHERE[where]}, {CONV_TITLE[conv]}:", "", _spread_table(d, keys), ""]
    L += ["## How the numbers are measured",
          "- Two error conventions. **Paper convention** (Eq. 15): e1 = ~q_d - q_a, each law's own reference "
          "against the measured joint angle the controller saw (sensor noise and delay included). ~q_d is the "
          "tracking differentiator's output for LADRC, SMC and DRSMC, q_d itself for PID and with reference "
          "feed-forward. The step-response shape (t_r, t_s, overshoot) is the measured angle's against the q_d "
          "step; e_ss, IAE, M_p, M_p-p and M_a are of e1." + _delay_note(meta),
          "- **Raw convention**: e = q_d - q, the raw reference against the true joint angle; the TD's lag "
          "behind a moving reference (Eq. 5 steers towards q_d at rest) counts against LADRC, SMC and DRSMC, "
          "while PID acts on q_d directly. On Table 2's sine most of a TD-based law's raw error is this lag. "
          "Chattering (of the torque) is the same in both.",
          "- Table 1 uses the first step of the square wave (t0 to t0 + half a period): t_r is the first time "
          "90 % of the step is covered, t_s the time after which the joint stays within 2 % of the step, "
          "'never' when it does not settle in that window; e_ss the mean |e| over the window's last 10 %.",
          "- Table 2 and Fig. 14: M_p = max |e| after t1, M_p-p and M_a over the last (up to 10) whole "
          "disturbance cycles (Fig. 14: windows of one reference period); means over the 6 joints. Fig. 14's "
          "'max abs e, last 1 s' is the largest |e| of any joint over the rollout's last second.",
          "- A claim is 'supported' when the ordering or threshold it states holds for these numbers, read in "
          "the paper convention; the wording of each claim is the paper's, its test is written out in "
          "`train/report.py`.", ""]
    L += ["## Claims of Section 4, one by one", "", f"Verdicts read the {CONV_TITLE['paper'][8:]}.", "",
          "| claim | where | verdict | numbers |", "|---|---|---|---|"]
    for c in cl:
        L.append(f"| {_cell(c['claim'])} | {WHERE.get(c['where'], c['where'])} | "
                 f"{'supported' if c['supported'] else '**not supported**'} | {_cell(c['evidence'])} |")
    L.append("")
    if xl:
        L += ["## Extra checks (not among the paper's claims, not counted above)", "",
              "| check | where | verdict | numbers |", "|---|---|---|---|"]
        for c in xl:
            L.append(f"| {_cell(c['claim'])} | {WHERE.get(c['where'], c['where'])} | "
                     f"{'holds' if c['supported'] else '**does not hold**'} | {_cell(c['evidence'])} |")
        L.append("")
    if notes is not None and notes.strip():
        L += [NOTES_HEADING, "", notes.strip(), ""]
    return "\n".join(L)


def read_notes(out) -> str | None:
    f = pathlib.Path(out) / NOTES_FILE
    return f.read_text() if f.is_file() else None


def write(out, res) -> pathlib.Path:
    """<out>/report.md from `res`, with <out>/notes.md (if any) under NOTES_HEADING."""
    path = pathlib.Path(out) / "report.md"
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(render(res, read_notes(out)))
    tmp.replace(path)
    return path


def claims_summary(res) -> str:
    cl = claims(res)
    lines = [f"claims supported: {sum(c['supported'] for c in cl)} of {len(cl)} (paper convention)"]
    for c in cl:
        lines.append(f"  [{'yes' if c['supported'] else ' no'}] ({c['where']}) {c['claim']}: {c['evidence']}")
    xl = extra_claims(res)
    if xl:
        lines.append("extra checks (not counted):")
        for c in xl:
            lines.append(f"  [{'yes' if c['supported'] else ' no'}] ({c['where']}) {c['claim']}: {c['evidence']}")
    return "\n".join(lines)


def main(argv=None):
    args = build_parser().parse_args(argv)
    f = pathlib.Path(args.folder) / "metrics.json"
    if not f.is_file():
        raise SystemExit(f"error: no metrics.json in '{args.folder}' (run python -m train.reproduce first)")
    from drsmc_jax import io_util  # metrics.json is strict JSON: null + "<key>_reason" for inf
    res = io_util.restore_nonfinite(json.loads(f.read_text()))
    try:
        check_layout(res)
    except LayoutError as exc:
        raise SystemExit(f"error: {exc}")
    path = write(args.folder, res)
    print(f"wrote {path}")
    print(claims_summary(res))


if __name__ == "__main__":
    main()

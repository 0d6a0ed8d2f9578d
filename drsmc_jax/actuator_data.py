"""Actuator logs: collection on the hardware twin, reading users' files, and
training the actuation network.

Log format (NPZ, as written by train.collect_actuator_data):
    tau_cmd  (R, T, nj) Nm     commanded torque (after the rated clip)
    qvel     (R, T, nj) rad/s  joint velocity
    q        (R, T, nj) rad    joint angle
    tau      (R, T, nj) Nm     delivered joint torque
    rate_hz  ()                sample rate
    joint_names (nj,)
    units    JSON string
R runs of T samples each. A user's own log may instead be one run: NPZ with
tau_cmd, qvel, tau as (T, nj) and rate_hz, or CSV with a header naming
columns tau_cmd_<j>, qvel_<j>, tau_<j> for j = 1..nj and optionally `time` [s]
(its step must match --rate).
"""
from __future__ import annotations

import csv
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from drsmc_jax import actuation_net as an
from drsmc_jax.io_util import load_npz

UNITS = {"tau_cmd": "Nm", "qvel": "rad/s", "q": "rad", "tau": "Nm", "rate_hz": "Hz"}
REQUIRED = ("tau_cmd", "qvel", "tau")


class Log(NamedTuple):
    tau_cmd: np.ndarray  # (R, T, nj)
    qvel: np.ndarray
    tau: np.ndarray
    rate_hz: float
    joint_names: tuple


class LogError(ValueError):
    pass


def _check(arrs: dict, where: str):
    shapes = {k: np.shape(arrs[k]) for k in REQUIRED}
    if len(set(shapes.values())) != 1:
        raise LogError(f"{where}: columns have different shapes {shapes}")
    for k in REQUIRED:
        a = arrs[k]
        bad = ~np.isfinite(a)
        if bad.any():
            idx = np.argwhere(bad)[0]
            raise LogError(f"{where}: '{k}' has {int(bad.sum())} NaN/inf values (first at index {tuple(int(i) for i in idx)})")


def read_log(path, *, rate_hz: float | None = None, expect_rate: float | None = None,
             n_joints: int | None = None) -> Log:
    """Read an NPZ or CSV actuator log, refusing missing columns, NaNs or a wrong rate."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise LogError(f"actuator log not found: '{p}' (record one from the hardware twin with "
                       "python -m train.collect_actuator_data, or pass a robot's log with --data)")
    if p.suffix == ".csv":
        with open(p, newline="") as f:
            rows = list(csv.reader(f))
        if len(rows) < 2:
            raise LogError(f"'{p}': no data rows")
        head = [h.strip() for h in rows[0]]
        nj = sum(1 for h in head if h.startswith("tau_cmd_"))
        if nj == 0:
            raise LogError(f"'{p}': missing columns tau_cmd_1.. (found {head})")
        need = [f"{k}_{j}" for k in REQUIRED for j in range(1, nj + 1)]
        missing = [c for c in need if c not in head]
        if missing:
            raise LogError(f"'{p}': missing column(s) {missing}")
        try:
            data = np.array([[float(x) if x.strip() != "" else np.nan for x in r] for r in rows[1:] if r], float)
        except ValueError as exc:
            raise LogError(f"'{p}': non-numeric value: {exc}") from exc
        col = {h: data[:, i] for i, h in enumerate(head)}
        arrs = {k: np.stack([col[f"{k}_{j}"] for j in range(1, nj + 1)], -1)[None] for k in REQUIRED}
        if "time" in col:
            steps = np.diff(col["time"])
            if rate_hz is None:
                rate_hz = 1.0 / float(np.median(steps))
            elif np.any(np.abs(steps * rate_hz - 1.0) > 0.01):
                raise LogError(f"'{p}': the time column steps by {np.median(steps):.6g}s, not 1/{rate_hz:g} Hz")
        names = tuple(f"joint{j}" for j in range(1, nj + 1))
    else:
        try:
            z = load_npz(p)
        except (ValueError, OSError) as exc:
            raise LogError(f"'{p}' is not an NPZ or CSV log: {exc}") from exc
        missing = [k for k in REQUIRED if k not in z.files]
        if missing:
            raise LogError(f"'{p}': missing array(s) {missing} (has {z.files})")
        arrs = {k: np.asarray(z[k], float) for k in REQUIRED}
        arrs = {k: (a[None] if a.ndim == 2 else a) for k, a in arrs.items()}
        if "rate_hz" in z.files:
            file_rate = float(z["rate_hz"])
            if rate_hz is not None and abs(file_rate - rate_hz) > 1e-6 * rate_hz:
                raise LogError(f"'{p}': rate_hz is {file_rate:g} but {rate_hz:g} was given")
            rate_hz = file_rate
        nj = arrs["tau"].shape[-1]
        names = tuple(str(s) for s in z["joint_names"]) if "joint_names" in z.files else tuple(
            f"joint{j}" for j in range(1, nj + 1))
    _check(arrs, f"'{p}'")
    if rate_hz is None:
        raise LogError(f"'{p}': no sample rate (add a time column or rate_hz, or pass --rate)")
    if expect_rate is not None and abs(rate_hz - expect_rate) > 1e-6 * expect_rate:
        raise LogError(f"'{p}': logged at {rate_hz:g} Hz, but the controller runs at {expect_rate:g} Hz")
    if n_joints is not None and arrs["tau"].shape[-1] != n_joints:
        raise LogError(f"'{p}': {arrs['tau'].shape[-1]} joints, the arm has {n_joints}")
    return Log(arrs["tau_cmd"], arrs["qvel"], arrs["tau"], float(rate_hz), names)


def save_log(path, log: Log, q=None) -> pathlib.Path:
    import json
    from drsmc_jax.io_util import save_npz_atomic
    extra = {} if q is None else {"q": q}
    return save_npz_atomic(path, tau_cmd=log.tau_cmd, qvel=log.qvel, tau=log.tau, rate_hz=np.asarray(log.rate_hz),
                           joint_names=np.asarray(log.joint_names), units=np.asarray(json.dumps(UNITS)), **extra)


# ---------------------------------------------------------------- training
class TrainResult(NamedTuple):
    net: an.ActuationNet
    val: dict  # per joint: rms, mae (net) and rms_ideal, mae_ideal (delivered = commanded)
    epochs: int
    history: list


def _windows(log: Log, H: int):
    """Index arrays (run, t) of every sample with H steps of history."""
    R, T, _ = log.tau.shape
    r, t = np.meshgrid(np.arange(R), np.arange(H - 1, T), indexing="ij")
    return np.stack([r.ravel(), t.ravel()], -1)


def _gather(series, idx, H):
    """series (R, T, nj); idx (B, 2) -> (B, H, nj) windows ending at t."""
    def one(i):
        return jax.lax.dynamic_slice(series, (i[0], i[1] - H + 1, 0), (1, H, series.shape[-1]))[0]
    return jax.vmap(one)(idx)


def split_runs(log: Log, val_frac: float = 0.2, seed: int = 0):
    """80/20 split by whole runs (no window straddles train and validation); a single
    run is split by time instead."""
    R = log.tau.shape[0]
    if R >= 5:
        perm = np.random.default_rng(seed).permutation(R)
        nv = max(1, int(round(val_frac * R)))
        vi, ti = np.sort(perm[:nv]), np.sort(perm[nv:])
        pick = lambda ix: Log(log.tau_cmd[ix], log.qvel[ix], log.tau[ix], log.rate_hz, log.joint_names)
        return pick(ti), pick(vi)
    T = log.tau.shape[1]
    k = int(round((1 - val_frac) * T))
    cut = lambda a, s: a[:, s]
    return (Log(cut(log.tau_cmd, slice(0, k)), cut(log.qvel, slice(0, k)), cut(log.tau, slice(0, k)), log.rate_hz, log.joint_names),
            Log(cut(log.tau_cmd, slice(k, T)), cut(log.qvel, slice(k, T)), cut(log.tau, slice(k, T)), log.rate_hz, log.joint_names))


def train(log: Log, *, history: int = an.HISTORY, epochs: int = 30, batch: int = 1024, lr: float = 2e-3,
          patience: int = 5, seed: int = 0, val_frac: float = 0.2, steps_per_epoch: int | None = None,
          progress: bool = True) -> TrainResult:
    """Fit one MLP per joint (vmapped) with adam; early stopping on validation MSE."""
    tr, va = split_runs(log, val_frac, seed)
    H = history
    nj = log.tau.shape[-1]
    to = lambda a: jnp.asarray(a, jnp.float32)
    tr_s = tuple(map(to, (tr.tau_cmd, tr.qvel, tr.tau)))
    va_s = tuple(map(to, (va.tau_cmd, va.qvel, va.tau)))
    tr_idx, va_idx = _windows(tr, H), _windows(va, H)
    # normalisation from the training split
    x_mean = np.concatenate([np.repeat(tr.tau_cmd.mean((0, 1))[:, None], H, 1), np.repeat(tr.qvel.mean((0, 1))[:, None], H, 1)], 1)
    x_std = np.concatenate([np.repeat(tr.tau_cmd.std((0, 1))[:, None], H, 1), np.repeat(tr.qvel.std((0, 1))[:, None], H, 1)], 1)
    x_std = np.maximum(x_std, 1e-6)
    norm = an.Norm(to(x_mean), to(x_std), to(tr.tau.mean((0, 1))), to(np.maximum(tr.tau.std((0, 1)), 1e-6)))
    key = jax.random.PRNGKey(seed)
    params = an.init_params(key, nj, H)
    opt = optax.adam(lr)
    st = opt.init(params)

    def net_of(p):
        return an.ActuationNet(p, norm, H, log.rate_hz, log.joint_names)

    def batch_loss(p, s, idx):
        tc, qv, tq = (_gather(a, idx, H) for a in s)
        pred = an.predict(net_of(p), tc, qv)  # (B, nj)
        target = tq[:, -1]
        return jnp.mean(((pred - target) / norm.y_std) ** 2, axis=0)  # (nj,)

    @jax.jit
    def step(p, st, idx):
        loss, g = jax.value_and_grad(lambda q: jnp.sum(batch_loss(q, tr_s, idx)))(p)
        upd, st = opt.update(g, st, p)
        return optax.apply_updates(p, upd), st, loss

    @jax.jit
    def val_err(p, idx):
        tc, qv, tq = (_gather(a, idx, H) for a in va_s)
        pred = an.predict(net_of(p), tc, qv)
        return pred - tq[:, -1], tc[:, -1] - tq[:, -1]

    def evaluate(p):
        errs, ideal = [], []
        for i in range(0, len(va_idx), 65536):
            e, d = val_err(p, jnp.asarray(va_idx[i:i + 65536]))
            errs.append(np.asarray(e)); ideal.append(np.asarray(d))
        e, d = np.concatenate(errs), np.concatenate(ideal)
        return {"rms": np.sqrt((e ** 2).mean(0)), "mae": np.abs(e).mean(0),
                "rms_ideal": np.sqrt((d ** 2).mean(0)), "mae_ideal": np.abs(d).mean(0)}

    rng = np.random.default_rng(seed)
    n_steps = steps_per_epoch or max(1, len(tr_idx) // batch)
    best, best_p, bad, hist = np.inf, params, 0, []
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=epochs, desc="actuation net", unit="epoch", dynamic_ncols=True)
    ep = 0
    for ep in range(1, epochs + 1):
        for _ in range(n_steps):
            idx = jnp.asarray(tr_idx[rng.integers(0, len(tr_idx), batch)])
            params, st, loss = step(params, st, idx)
        v = evaluate(params)
        score = float(np.mean((v["rms"] / np.asarray(norm.y_std)) ** 2))
        hist.append({"epoch": ep, "train_loss": float(loss) / nj, "val_mse_norm": score,
                     "val_mae_mean": float(v["mae"].mean())})
        if bar is not None:
            bar.set_postfix_str(f"val MAE {v['mae'].mean():.4g} Nm (ideal {v['mae_ideal'].mean():.4g})")
            bar.update(1)
        if score < best - 1e-6:
            best, best_p, bad = score, params, 0
        else:
            bad += 1
            if bad >= patience:
                break
    if bar is not None:
        bar.close()
    return TrainResult(net_of(best_p), evaluate(best_p), ep, hist)

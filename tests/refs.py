"""Plain NumPy loop references written from the paper's equations (scalar, per joint)."""
import math

import numpy as np


def sgn(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


def fhan(x1, x2, r, h):
    """Eq. 6, scalar."""
    d = r * h * h
    a0 = h * x2
    y = x1 + a0
    a1 = math.sqrt(d * (d + 8 * abs(y)))
    a2 = a0 + sgn(y) * (a1 - d) / 2
    s1 = (sgn(y + d) - sgn(y - d)) / 2
    a = (a0 + y - a2) * s1 + a2
    s2 = (sgn(a + d) - sgn(a - d)) / 2
    return -r * (a / d - sgn(a)) * s2 - r * sgn(a)


def td_run(qd_seq, r0, h0, c, r1, c2, h, q_init):
    """Eq. 5 for one joint; returns (q1, q2, q3) after each update."""
    q1, q2, p2, q3 = q_init, 0.0, 0.0, 0.0
    out = []
    for qd in qd_seq:
        q1, q2, p2, q3 = (q1 + h * q2, q2 + h * fhan(q1 - qd, c * q2, r0, h0),
                          p2 + h * q3, q3 + h * fhan(p2 - q2, c2 * q3, r1, h0))
        out.append((q1, q2, q3))
    return np.array(out)


def expm(A):
    """Matrix exponential by scaling and squaring of a Taylor series (independent of scipy/jax)."""
    n = max(0, int(np.ceil(np.log2(max(np.abs(A).sum(1).max(), 1e-300)))) + 1)
    X = A / 2.0 ** n
    E, term = np.eye(len(A)), np.eye(len(A))
    for k in range(1, 30):
        term = term @ X / k
        E = E + term
    for _ in range(n):
        E = E @ E
    return E


def eso_discrete(b1, b2, b3, h, terms=80):
    """Eq. 9 over one period, u held, y linear between samples:
    z_k = Phi z + Gu u + Gy0 y_{k-1} + Gy1 (y_k - y_{k-1}), by power series
    Phi = sum (Fh)^k/k!, S0 = int_0^h e^{Fs} ds = sum F^k h^(k+1)/(k+1)!,
    S1 = int_0^h e^{F(h-s)} s/h ds = sum F^k h^(k+1)/(k+2)!, in coordinates
    scaled by diag(1, b1, b1^2) so the series converge quickly."""
    from math import factorial
    F = np.array([[-b1, 1, 0], [-b2, 0, 1], [-b3, 0, 0]], float)
    L = np.array([b1, b2, b3], float)
    B = np.array([0.0, 1.0, 0.0])
    sc = max(abs(b1), abs(b2) ** 0.5, abs(b3) ** (1 / 3), 1.0)
    T = np.diag([1.0, sc, sc * sc])
    Ti = np.diag([1.0, 1 / sc, 1 / sc ** 2])
    Fs = Ti @ F @ T
    Phi, S0, S1 = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3))
    P = np.eye(3)  # (Fs h)^k
    for k in range(terms):
        Phi += P / factorial(k)
        S0 += P * h / factorial(k + 1)
        S1 += P * h / factorial(k + 2)
        P = P @ (Fs * h)
    return T @ Phi @ Ti, T @ S0 @ Ti @ B, T @ S0 @ Ti @ L, T @ S1 @ Ti @ L


def eso_run(b1, b2, b3, h, y_seq, b0u_seq, y0):
    """The discrete ESO for one joint, inputs b0u_{k-1} and y_{k-1} -> y_k."""
    Phi, Gu, Gy0, Gy1 = eso_discrete(b1, b2, b3, h)
    z = np.array([y0, 0.0, 0.0])
    y_prev = y0
    out = []
    for k, y in enumerate(y_seq):
        u_prev = b0u_seq[k - 1] if k > 0 else 0.0
        z = Phi @ z + Gu * u_prev + Gy0 * y_prev + Gy1 * (y - y_prev)
        y_prev = y
        out.append(z.copy())
    return np.array(out)


def eso_euler_fine(b1, b2, b3, h, y_seq, b0u_seq, y0, n_sub=2000):
    """Eq. 9 by forward Euler with n_sub substeps per period (u held, y linear between samples)."""
    z = np.array([y0, 0.0, 0.0])
    dt = h / n_sub
    y_prev = y0
    out = []
    for k, y in enumerate(y_seq):
        u = b0u_seq[k - 1] if k > 0 else 0.0
        for i in range(n_sub):
            yi = y_prev + (y - y_prev) * (i + 0.5) / n_sub
            e = z[0] - yi
            z = z + dt * np.array([z[1] - b1 * e, z[2] - b2 * e + u, -b3 * e])
        y_prev = y
        out.append(z.copy())
    return np.array(out)


class MjDyn:
    """D(q) and C(q,dq)dq + G(q) from MuJoCo's C engine."""

    def __init__(self, model):
        import mujoco
        self.mj, self.m = mujoco, model
        self.d = mujoco.MjData(model)

    def __call__(self, q, dq):
        self.d.qpos[:], self.d.qvel[:] = q, dq
        self.mj.mj_forward(self.m, self.d)
        M = np.zeros((self.m.nv, self.m.nv))
        self.mj.mj_fullM(self.m, self.d, M)
        return M, self.d.qfrc_bias.copy()


def sat_sgn(s, phi):
    return min(max(s / phi, -1.0), 1.0) if phi > 0 else sgn(s)


class ScalarTD:
    def __init__(self, r0, h0, c, r1, c2, h, q0):
        self.p, self.h = (r0, h0, c, r1, c2), h
        self.s = [q0, 0.0, 0.0, 0.0]

    def step(self, qd):
        r0, h0, c, r1, c2 = self.p
        q1, q2, p2, q3 = self.s
        self.s = [q1 + self.h * q2, q2 + self.h * fhan(q1 - qd, c * q2, r0, h0),
                  p2 + self.h * q3, q3 + self.h * fhan(p2 - q2, c2 * q3, r1, h0)]
        return self.s[0], self.s[1], self.s[3]


class ScalarESO:
    def __init__(self, b1, b2, b3, h, y0):
        self.P, self.Gu, self.G0, self.G1 = eso_discrete(b1, b2, b3, h)
        self.z, self.y_prev = np.array([y0, 0.0, 0.0]), y0

    def step(self, b0u_prev, y):
        self.z = self.P @ self.z + self.Gu * b0u_prev + self.G0 * self.y_prev + self.G1 * (y - self.y_prev)
        self.y_prev = y
        return self.z


def law_run(name, p, y_seq, qd_seq, h, umax, dyn):
    """LADRC / SMC / DRSMC laws step by step for all joints (p: dict of per-joint arrays)."""
    T, nj = y_seq.shape
    tds = [ScalarTD(p["r0"][j], p["h0"][j], p["c"][j], p["r1"][j], p["c2"][j], h, y_seq[0, j]) for j in range(nj)]
    esos = ([ScalarESO(p["beta1"][j], p["beta2"][j], p["beta3"][j], h, y_seq[0, j]) for j in range(nj)]
            if name in ("ladrc", "drsmc") else None)
    u_prev, b0u_prev = np.zeros(nj), np.zeros(nj)
    dq, y_prev = np.zeros(nj), y_seq[0].copy()
    out = []
    for k in range(T):
        t, y = k * h, y_seq[k]
        q1, q2, q3 = np.array([td.step(qd_seq[k, j]) for j, td in enumerate(tds)]).T
        if name == "ladrc":
            z = np.array([e.step(p["b0"][j] * u_prev[j], y[j]) for j, e in enumerate(esos)])
            u0 = p["kp"] * (q1 - z[:, 0]) + p["kd"] * (q2 - z[:, 1]) + q3
            u = np.clip((u0 - z[:, 2]) / p["b0"], -umax, umax)
        elif name == "smc":
            if k > 0:
                a = h / (p["tf"] + h)
                dq = dq + a * ((y - y_prev) / h - dq)
            e1, e2 = q1 - y, q2 - dq
            s = p["c1"] * e1 + e2
            sw = np.array([sat_sgn(s[j], p["phi"][j]) for j in range(nj)])
            D, hb = dyn(y, dq)
            u = np.clip(D @ (p["c1"] * e2 + q3 + p["xi"] * sw + p["k"] * s) + hb, -umax, umax)
        else:
            z = np.array([e.step(b0u_prev[j], y[j]) for j, e in enumerate(esos)])
            e1, e2 = q1 - y, q2 - z[:, 1]
            s = p["c1"] * e1 + e2
            sw = np.array([sat_sgn(s[j], p["phi"][j]) for j in range(nj)])
            zeta1 = np.exp(-t / p["tau_z1"])
            zeta23 = (t < p["t0"]).astype(float)
            fc = (zeta1 * p["sigma3"] + zeta23 * p["f_u"]) * sw - zeta23 * p["f_l"]
            D, hb = dyn(y, z[:, 1])
            v = p["c1"] * e2 + q3 + p["xi"] * sw + p["k"] * s - z[:, 2] + fc
            u = np.clip(D @ v + hb, -umax, umax)
            b0u_prev = np.linalg.solve(D, u - hb)
        u_prev, y_prev = u, y.copy()
        out.append(u)
    return np.array(out)

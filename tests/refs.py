"""Plain NumPy loop references written from the paper's equations (scalar, per joint)."""
import math

import jax.numpy as jnp
import mujoco
import numpy as np

from drsmc_jax import signals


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


def eso_model(h):
    """Ad, Bd, C of the ESO's plant model q'' = b0u + x3 (x3 constant), b0u held over h."""
    Ad = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    return Ad, np.array([h * h / 2, h, 0.0]), np.array([1.0, 0.0, 0.0])


def _charpoly3(A):
    """[a1, a2, a3] of det(zI - A) = z^3 + a1 z^2 + a2 z + a3 (principal minors)."""
    m2 = sum(A[i, i] * A[j, j] - A[i, j] * A[j, i] for i, j in ((0, 1), (0, 2), (1, 2)))
    return np.array([-np.trace(A), m2, -np.linalg.det(A)])


def eso_gains(b1, b2, b3, h):
    """Current-form gains L with eig((I - L C) Ad) = exp(lambda h), lambda = numpy.roots of
    s^3 + b1 s^2 + b2 s + b3: the coefficients of det(zI - (I - L C) Ad) are affine in L
    (a rank-one update of Ad), so L comes from one 3x3 linear solve (in L scaled by
    diag(1, 1/h, 1/h^2) so the system is O(1))."""
    target = np.poly(np.exp(np.roots([1.0, b1, b2, b3]) * h)).real[1:]
    Ad, _, C = eso_model(h)
    S = np.array([1.0, 1 / h, 1 / h ** 2])
    coeffs = lambda l: _charpoly3((np.eye(3) - np.outer(S * l, C)) @ Ad)
    c0 = coeffs(np.zeros(3))
    J = np.stack([coeffs(e) - c0 for e in np.eye(3)], 1)
    return S * np.linalg.solve(J, target - c0)


class ScalarESO:
    """The discrete ESO for one joint: xbar = Ad z + Bd b0u_prev; z = xbar + L (y - C xbar)."""

    def __init__(self, b1, b2, b3, h, y0):
        self.Ad, self.Bd, self.C = eso_model(h)
        self.L = eso_gains(b1, b2, b3, h)
        self.z = np.array([y0, 0.0, 0.0])

    def step(self, b0u_prev, y):
        xbar = self.Ad @ self.z + self.Bd * b0u_prev
        self.z = xbar + self.L * (y - self.C @ xbar)
        return self.z


def eso_run(b1, b2, b3, h, y_seq, b0u_seq, y0):
    """ScalarESO over a sequence: inputs b0u_{k-1} (0 at k = 0) and y_k -> z_k."""
    e = ScalarESO(b1, b2, b3, h, y0)
    return np.array([e.step(b0u_seq[k - 1] if k > 0 else 0.0, y).copy() for k, y in enumerate(y_seq)])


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


def friction_ff(kf, fc1, fc2, v):
    """tau_fw: Eq. 28 at the reference velocity, sgn smoothed at 0.01 rad/s."""
    return kf * (fc1 * np.tanh(v / 0.01) + fc2 * v)


def law_run(name, p, y_seq, qd_seq, h, umax, dyn, fc1, fc2):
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
            fw = friction_ff(p["kf"], fc1, fc2, q2)
            u = np.clip((u0 - z[:, 2]) / p["b0"] + fw, -umax, umax)
        elif name == "smc":
            if k > 0:
                a = h / (p["tf"] + h)
                dq = dq + a * ((y - y_prev) / h - dq)
            e1, e2 = q1 - y, q2 - dq
            s = p["c1"] * e1 + e2
            sw = np.array([sat_sgn(s[j], p["phi"][j]) for j in range(nj)])
            D, hb = dyn(y, dq)
            fw = friction_ff(p["kf"], fc1, fc2, q2)
            u = np.clip(D @ (p["c1"] * e2 + q3 + p["xi"] * sw + p["k"] * s) + hb + fw, -umax, umax)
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
            fw = friction_ff(p["kf"], fc1, fc2, q2)
            u = np.clip(D @ v + hb + fw, -umax, umax)
            b0u_prev = np.linalg.solve(D, u - hb - fw)
        u_prev, y_prev = (u - fw if name == "ladrc" else u), y.copy()
        out.append(u)
    return np.array(out)


# a two-branch tree of hinges: what the serial-chain dynamics and the fused step refuse
BRANCHED_MJCF = """<mujoco><worldbody>
  <body><joint type="hinge" axis="0 0 1"/><geom size=".1" mass="1"/>
    <body pos="1 0 0"><joint type="hinge"/><geom size=".1" mass="1"/></body>
    <body pos="0 1 0"><joint type="hinge"/><geom size=".1" mass="1"/></body>
  </body></worldbody></mujoco>"""

# a serial chain whose joints move more than one body: a massive base fixed to the world,
# a jointless body between two joints, two at the tip; tilted axes, an offset anchor,
# inertia frames off the body frames
JOINTLESS_MJCF = """<mujoco><option gravity="0.3 -0.2 -9.81"/><worldbody>
  <body pos="0 0 .1"><geom size=".1" mass="3"/>
  <body pos=".1 0 .2" quat=".9 .1 .3 .2"><joint type="hinge" axis="0 0 1"/>
    <inertial pos=".02 .01 .05" quat=".7 .1 .6 .3" mass="2" diaginertia=".03 .02 .01"/>
    <body pos="0 .1 .3" quat=".8 .5 .1 .2">
      <inertial pos=".03 -.02 .01" mass="1.5" diaginertia=".02 .015 .01"/>
      <body pos=".2 0 .1"><joint type="hinge" axis=".3 1 .2" pos=".05 0 .02"/>
        <inertial pos=".1 .02 0" quat=".6 .4 .5 .48" mass="1.2" diaginertia=".012 .01 .004"/>
        <body pos=".3 .1 0"><joint type="hinge" axis="1 0 0"/>
          <inertial pos=".05 0 .01" mass=".8" diaginertia=".004 .003 .002"/>
          <body pos=".1 0 0" quat=".5 .5 .5 .5"><inertial pos="0 .02 .03" mass=".4" diaginertia=".001 .002 .0015"/>
            <body pos="0 .05 .05"><inertial pos=".01 0 0" quat=".9 0 .4 .1" mass=".3" diaginertia=".002 .001 .001"/></body>
          </body>
        </body>
      </body>
    </body>
  </body></body></worldbody></mujoco>"""

# ---------------------------------------------------------------- test-only helpers
# the paper's presets and Eq. 28 on its own, and MuJoCo's C engine stepped the way the
# project's plant steps (the reference the plant is tested against)
def square_reference(nj: int, amp_deg=15.0, period=2.0, t0=0.0):
    """Sec. 4.1: all joints step by amp_deg (> 10 deg) at once, back after period/2."""
    return signals.make_reference(nj, "square", amp_deg=amp_deg, freq=1.0 / period, t0=t0, phase=0.0,
                                  offset_deg=0.0, ff=False)


def sine_reference(nj: int, amp_deg=11.46, freq=1.0):
    """Sec. 4.1 disturbance case: 11.46 deg (0.2 rad) at 1 Hz."""
    return signals.make_reference(nj, "sine", amp_deg=amp_deg, freq=freq, t0=0.0, phase=0.0, offset_deg=0.0,
                                  ff=False)


def paper_disturbance(rated_torque, fraction=0.25, freq=4.0, t1=0.5):
    """Eq. 29 with Tq_i = fraction * rated torque (Sec. 4.2: 25%, 4 Hz, t1 = 0.5 s)."""
    rated = np.asarray(rated_torque, float)
    return signals.make_disturbance(rated.size, tq=fraction * rated, freq=freq, t1=t1, const=0.0)


def friction_torque(arm_or_mode, fc1, fc2, qvel, v_eps: float = 1e-3):
    """Eq. 28: tau_f = fc1 sgn(dq) + fc2 dq, with sgn exact or tanh(dq/v_eps).

    `arm_or_mode` is an Arm (its friction mode) or a mode string.
    """
    mode = arm_or_mode.friction if not isinstance(arm_or_mode, str) else arm_or_mode
    if mode == "none":
        return jnp.zeros_like(qvel)
    sgn = jnp.sign(qvel) if mode == "sign" else jnp.tanh(qvel / v_eps)
    return fc1 * sgn + fc2 * qvel


def c_physics_step(arm, data: mujoco.MjData, tau: np.ndarray, model: mujoco.MjModel | None = None) -> None:
    """The same step on MuJoCo's C engine (reference for tests), in place."""
    m = arm.mj_model if model is None else model
    base = m.dof_damping.copy()
    try:
        for _ in range(arm.n_substeps):
            v = data.qvel.copy()
            fc1 = arm.fc1 if arm.fs is None else arm.fc1 + arm.fs * np.exp(-(v / arm.vs) ** 2)
            if arm.friction == "none":
                f, slope = np.zeros_like(v), np.zeros_like(v)
            elif arm.friction == "sign":
                f, slope = fc1 * np.sign(v), np.zeros_like(v)
            else:
                th = np.tanh(v / arm.v_eps)
                f, slope = fc1 * th, fc1 / arm.v_eps * (1 - th * th)
            if arm.friction == "smooth":
                m.dof_damping[:] = base + slope
            data.qfrc_applied[:] = tau - f + slope * v
            mujoco.mj_step(m, data)
    finally:
        m.dof_damping[:] = base


def load_arm(path=None, **kw):
    """plant.load_arm with the [arm] settings of configs/default.toml, `kw` over them."""
    from drsmc_jax import config as cfglib, plant
    a = cfglib.load_config()["arm"]
    base = dict(dt=float(a["dt"]), n_substeps=int(a["n_substeps"]), fc1=a["fc1"], fc2=a["fc2"],
                friction=a["friction"], v_eps=float(a["v_eps"]))
    return plant.load_arm(path, **{**base, **kw})

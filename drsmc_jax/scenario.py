"""One scenario type: a [scenario.<name>] table parsed once, with the fields it leaves out
taken from [scenario_defaults] of the config; it builds the rollout's arrays and knows
the windows its metrics read (the first step; the disturbance cycles)."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import signals
from drsmc_jax.loop import Scenario


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    name: str
    horizon_s: float  # rollout length [s]
    form: str  # signals.FORMS
    amp_deg: float | tuple  # one number or one per joint
    freq: float | tuple  # [Hz]; a square steps up at t0 and back at t0 + 1 / (2 freq)
    t0: float | tuple  # [s]
    phase: float | tuple  # [rad]
    offset_deg: float | tuple  # on top of the start pose
    ref_ff: bool  # the laws take q_d and its analytic derivatives instead of the TD's
    dist_tq_frac: float  # Eq. 29's Tq_i as a fraction of rated torque
    dist_freq: float  # [Hz]
    dist_t1: float  # onset [s]
    dist_const: float  # constant disturbance [Nm]
    metric_cycle_s: float  # window of M_p-p and M_a [s]; 0: one disturbance period (one
    #                        reference period when dist_freq is 0)

    @classmethod
    def parse(cls, name: str, table: dict, defaults: dict) -> "ScenarioSpec":
        """`table` over `defaults` (the config's [scenario_defaults]); lists become tuples."""
        fields = {f.name for f in dataclasses.fields(cls)} - {"name"}
        missing = sorted(fields - set(table) - set(defaults))
        if missing:
            raise ValueError(f"scenario {name!r} lacks {missing} and [scenario_defaults] has no value for them")
        v = {k: table.get(k, defaults.get(k)) for k in fields}
        v = {k: tuple(x) if isinstance(x, list) else x for k, x in v.items()}
        return cls(name=name, **v)

    def replace(self, **kw) -> "ScenarioSpec":
        return dataclasses.replace(self, **kw)

    def horizon(self, dt: float) -> int:
        return int(round(float(self.horizon_s) / dt))

    @property
    def has_disturbance(self) -> bool:
        """Table 2's metrics apply (an Eq. 29 or constant disturbance)."""
        return float(self.dist_tq_frac) > 0 or float(self.dist_const) != 0

    @property
    def is_step(self) -> bool:
        """Table 1's step metrics apply (square or smooth-step reference)."""
        return self.form in ("square", "smooth_step")

    def step_window(self, dt: float, T: int) -> tuple[int, int]:
        """(k0, k1): the samples of the first step, from t0 to the square's return (or T)."""
        k0 = int(round(float(self.t0) / dt))
        half = 0.5 / float(self.freq) if self.form == "square" else T * dt
        return k0, min(T, k0 + int(round(half / dt)))

    def metric_cycle(self) -> float:
        """The M_p-p / M_a window [s]."""
        if self.metric_cycle_s > 0:
            return float(self.metric_cycle_s)
        f = float(self.dist_freq)
        return 1.0 / f if f > 0 else 1.0 / float(np.max(self.freq))

    def build(self, arm, q0, key=None) -> Scenario:
        """The rollout's scenario arrays on `arm` from the start pose q0 [rad]."""
        nj = arm.nj
        ref = signals.make_reference(nj, self.form, amp_deg=self.amp_deg, freq=self.freq, phase=self.phase,
                                     t0=self.t0, offset_deg=self.offset_deg, ff=bool(self.ref_ff))
        ref = ref._replace(offset=ref.offset + jnp.asarray(q0, ref.offset.dtype))
        dist = signals.make_disturbance(nj, tq=float(self.dist_tq_frac) * np.asarray(arm.rated_torque),
                                        freq=self.dist_freq, t1=self.dist_t1, const=self.dist_const)
        key = jax.random.PRNGKey(0) if key is None else key
        return Scenario(ref, dist, key, jnp.asarray(q0, ref.offset.dtype))

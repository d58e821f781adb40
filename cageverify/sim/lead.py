"""The lead vehicle: the paper's naturalistic behaviour, and scripted profiles.

Naturalistic (PAPER.md, "The task"): the lead's speed stays within
[17, 40] m/s and its acceleration within [-2, 2] m/s^2, except for emergency
braking at [-6, -3] m/s^2 on average once an hour of driving. The paper gives
no more detail, so this process is our choice, documented here:

* the lead holds a constant *desired* acceleration for a segment lasting
  U[2, 8] s, then draws a new one from U[-2, 2] m/s^2;
* each segment is instead, with probability 1 - exp(-duration / 3600 s)
  (a Poisson process of one event an hour), an emergency brake at
  U[-6, -3] m/s^2 lasting U[1, 4] s; during it the 17 m/s floor does not
  apply, since an emergency stop may well go below it;
* outside emergencies a speed governor keeps the speed within the range:
  the applied acceleration is cut to reach 40 m/s exactly, or 17 m/s exactly,
  and a lead below 17 m/s after an emergency recovers at +2 m/s^2 at most;
* the dynamics then limit any deceleration to the friction limit mu g.

Each episode draws from its own ``numpy.random.Generator`` seeded from the
episode's seed, in blocks of steps, so that an episode is the same whether it
runs alone or in a batch of thousands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.ops import Ops


@dataclass(frozen=True)
class LeadParams:
    v_min_mps: float = 17.0  # [m/s] speed range of the naturalistic lead (PAPER.md)
    v_max_mps: float = 40.0  # [m/s]
    a_min_mps2: float = -2.0  # [m/s^2] ordinary acceleration range
    a_max_mps2: float = 2.0  # [m/s^2]
    segment_min_s: float = 2.0  # [s] duration of a constant-desired-acceleration segment
    segment_max_s: float = 8.0  # [s]
    emergency_rate_per_s: float = 1.0 / 3600.0  # [1/s] once an hour on average
    emergency_a_min_mps2: float = -6.0  # [m/s^2]
    emergency_a_max_mps2: float = -3.0  # [m/s^2]
    emergency_min_s: float = 1.0  # [s]
    emergency_max_s: float = 4.0  # [s]


class NaturalisticLead:
    """Desired lead accelerations for one episode, drawn block by block."""

    def __init__(self, seed: int, dt_s: float, params: LeadParams | None = None, block: int = 250) -> None:
        self.p = params or LeadParams()
        self.dt = dt_s
        self.rng = np.random.default_rng(seed)
        self.block = block
        self._left = 0  # steps left in the current segment
        self._cur = 0.0
        self._cur_emerg = False

    def _segment(self) -> None:
        p, rng = self.p, self.rng
        dur = rng.uniform(p.segment_min_s, p.segment_max_s)
        if rng.random() < -math.expm1(-dur * p.emergency_rate_per_s):
            self._cur = float(rng.uniform(p.emergency_a_min_mps2, p.emergency_a_max_mps2))
            self._cur_emerg = True
            dur = rng.uniform(p.emergency_min_s, p.emergency_max_s)
        else:
            self._cur = float(rng.uniform(p.a_min_mps2, p.a_max_mps2))
            self._cur_emerg = False
        self._left = max(1, round(dur / self.dt))

    def block_of_steps(self) -> tuple[np.ndarray, np.ndarray]:
        """The next ``block`` steps: desired accelerations [m/s^2] and emergency flags."""
        accel = np.empty(self.block)
        emerg = np.empty(self.block, bool)
        i = 0
        while i < self.block:
            if self._left == 0:
                self._segment()
            k = min(self._left, self.block - i)
            accel[i:i + k] = self._cur
            emerg[i:i + k] = self._cur_emerg
            self._left -= k
            i += k
        return accel, emerg


def governor(ops: Ops[Any, Any], desired: Any, emergency: Any, v_lead_mps: Any, dt_s: Fraction,
             params: LeadParams) -> Any:
    """The speed governor of the module docstring, over the ops interface.

    ``emergency`` > 0.5 bypasses it (emergency braking, scripted scenarios).
    """
    c = ops.const
    inv_dt = c(1 / dt_s)
    a = ops.minimum(desired, ops.mul(ops.sub(c(Fraction(params.v_max_mps)), v_lead_mps), inv_dt))
    floor = ops.minimum(ops.mul(ops.sub(c(Fraction(params.v_min_mps)), v_lead_mps), inv_dt),
                        c(Fraction(params.a_max_mps2)))
    return ops.where(ops.lt(c(Fraction(1, 2)), emergency), desired, ops.maximum(a, floor))

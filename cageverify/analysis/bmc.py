"""Bounded model checking of the caged closed loop: what the cage guarantees on its own.

The policy and the lead are both adversaries. At every step the policy picks
*any* action in [-1, 1] and the lead *any* acceleration in
[``a_min_mps2``, ``a_max_mps2``]; the host follows the simulator's own
closed-loop step (:func:`cageverify.sim.loop.closed_loop`: cage arbitration,
then :func:`cageverify.sim.dynamics.step`), the lead as a scripted lead does in
the simulator (no speed governor, ``emergency`` = 1; the dynamics still cap its
deceleration at mu g and its speed at 0). The question: is a collision
(gap <= 0) reachable within N steps?

Transition system (pysmt style: time-indexed symbols ``gap@k``, ``v@k``,
``a@k``, ``v_lead@k``; inputs ``action@k``, ``a_lead@k``)::

    Init(s@0)              the initial box (:class:`InitialBox`)
    T(s@k, u@k, s@k+1)     closed_loop, traced once and encoded per step
    Bad(s@k)               gap@k <= -margin    (then, as a fallback, gap@k <= 0)

Encoders return formulas (:meth:`TransitionSystem.init`,
:meth:`TransitionSystem.trans`, :meth:`TransitionSystem.bad`); a separate
decide step (:func:`decide`) unrolls them incrementally and checks every
``check_every`` steps inside push/pop, so short counterexamples come fast.

The encoding
------------
``closed_loop`` is run once under a recording backend (:class:`StepGraph`):
every operation it performs becomes a node with exact rational constants
(friction, ``cage_on`` = 1 and ``emergency`` = 1 are folded in), so the encoded
step *is* the simulator's step, never re-typed. Each node is then interpreted
in z3 per step, exactly where the mathematics is linear, and by a **sound
over-approximation** where it is not:

==========================  ====================================================
node                        z3 encoding
==========================  ====================================================
+, -, min, max, where       exact (linear, If)
c * x, x / c (c constant)   exact
x < c with x = num / den    exact: num < c * den where den > 0 is valid (checked
(TH, TTC vs. a bound)       once by z3 on the graph); so every cage *decision*
                            (which segment, intervene or not) is exact
num / den used as a value   a fresh q with (q <= G) == (num <= G * den) for a
(slope * TH in a segment)   grid G of the segment's bounds, subdivided
                            (``grid_subdivisions``): q is pinned to its grid
                            cell exactly, its value within the cell is free
x * x (drag v^2)            fresh w: tangents below, piecewise chords above
                            (``pwl_pieces`` pieces over x's interval)
c / x, x >= L > 0           fresh w: the same for the convex c / x (power limit)
  (power limit P / v)
x * y (throttle x limit)    fresh w: McCormick envelope over both intervals
==========================  ====================================================

The enclosures come from affine arithmetic over the same graph, within each
step (so the lag's ``a + (dt/tau)(a_cmd - a)`` does not count ``a`` twice), with
a cage segment's piece enclosed under its own guard (``where(TH <= b, piece, ..)``
evaluates the piece with TH <= b), every float result stepped outward by an ulp,
step after step from the initial box and the input ranges: they contain every
reachable value, so each fresh variable's envelope contains its true value.
Every rational handed to z3 (bounds, breakpoints) comes from a fixed coarse
lattice (multiples of 1/8, dyadic breakpoints) so the exact simplex does not
drown in unrelated denominators. Hence every behaviour of the exact
real-arithmetic model is a behaviour of the encoding: **unsat proves the exact
model**; sat is only a *candidate*, which must replay (below).

How a query is decided (:func:`bmc`)
------------------------------------
1. *falsifier* (:func:`falsify`): the obvious adversaries from the box's
   riskiest corner (fastest host, smallest gap, slowest lead): full throttle
   throughout, the lead holding 0 or a_max for j steps and then braking at
   a_min; simulated in the batched simulator; a hit is replayed like any
   counterexample (an under-approximation may only ever refute);
2. *intervals* (:func:`interval_proof`): the enclosures alone, if every step's
   gap is surely > 0 (a proof);
3. *random search* (:func:`search_falsify`): ``search_candidates`` random
   adversaries in the simulator (initial states across the box, piecewise
   constant lead and policy sequences), seeded by the query itself
   (:func:`query_seed`); a hit is replayed like any counterexample;
4. *paving* (:mod:`cageverify.analysis.paving`): the reachable states as a
   union of boxes, split where a cage decision is undecided and merged on a
   grid, mapped through the same traced step in vectorised outward-rounded
   interval arithmetic; a proof if no box reaches gap <= 0 in N steps. This is
   what proves long horizons (hundreds of steps) within seconds;
5. *z3* (:func:`decide`): the incremental unrolling; windows the enclosures or
   the paving already prove are skipped (their facts stay asserted).

What z3 manages here (measured, this machine): the exact rational simplex on a
chained unrolling slows down sharply with depth, because a vertex of the unrolled
system carries the exact rational trajectory, whose size grows with every step;
even with both adversaries pinned, 27 steps take ~8 s. Unsat windows the
enclosures nearly decide cost milliseconds; a real proof or a satisfying model
beyond ~25-75 steps (1-3 s of driving) does not fit a 10 s budget. So long
counterexamples come from the falsifiers, long proofs from the paving, and an
``unknown`` records the steps that *were* proved (``proved_steps``).

What a verdict means
--------------------
* ``proved``: for every initial state in the box, every action sequence in
  [-1, 1]^N and every lead acceleration sequence in [a_min, a_max]^N, the
  exact real-arithmetic model has gap > 0 at steps 1..N (t <= N dt). It says
  nothing past N: the lead may keep driving, and a host at rest is not held
  by a TH/TTC cage (both metrics are +inf there), so the policy may drive it
  off again; "both stopped" does not make a bounded proof unbounded.
  :func:`check_invariant` is the unbounded tool (one-step induction).
  ``stopped_at_horizon`` reports whether the encoding also proves both speeds
  0 at step N, asked only for a lead that cannot accelerate (a_max <= 0).
  Float64 rounding in the simulator is outside the claim (it is about the
  model's exact arithmetic).
* ``refuted``: a counterexample (initial state in the box, friction, the
  policy's and the lead's sequences, floats) that **collides in the float64
  simulator** (:func:`replay`, through :func:`cageverify.sim.rollout.rollout`
  with a policy replaying the actions and the lead as a Scenario with profile
  "acceleration", one point per step at ``np.arange(n) * dt``); the collision
  is also re-simulated in outward-rounded interval arithmetic from the same
  floats taken as exact rationals (``certified``: True when the exact model
  surely collides, False when it surely does not, which makes the result an
  ``error``, None when undecided).
* ``unknown``: z3 gave up or ran out of budget, or the over-approximation has
  a collision that does not replay (a *spurious* candidate: the relaxation,
  not the model, collides), with the reason and ``proved_steps``.
* ``error``: cageverify contradicted itself: a counterexample presented as
  genuine (the falsifier's, or one handed to :func:`replay`) that does not
  collide when replayed, or a float64 collision the exact model provably does
  not have. Never a verdict about the cage.

Replays are made robust by asking z3 first for a collision with a margin
(gap <= -``margin_m``, default 0.05 m), so a model's collision survives the
rounding of its rationals to floats; only if that is unsat is gap <= 0 asked,
and a grazing candidate that then does not replay is ``unknown``, never
``refuted``.
"""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import logging
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import z3

from cageverify.analysis.z3work import GUARD_REASON, BudgetedSolver
from cageverify.errors import InputError, InternalError
from cageverify.io import atomic_write_bytes, atomic_write_text
from cageverify.ops import ExactOps, Z3Ops
from cageverify.prover.engine import Verdict
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.lead import LeadParams
from cageverify.sim.loop import RewardParams, closed_loop
from cageverify.sim.policies import ReplayPolicy
from cageverify.sim.scenario import Scenario
from cageverify.spec import CageSpec

log = logging.getLogger(__name__)

#: bump when the encoding changes: part of every cache key
ENCODING_VERSION = "bmc-2"

STATE = ("gap", "v", "a", "v_lead")
INPUTS = ("action", "a_lead")
_OUT = {"gap": "gap_m", "v": "v_host_mps", "a": "a_host_mps2", "v_lead": "v_lead_mps"}


class BmcInputError(InputError):
    """A BMC query that cannot be posed (empty box, bad bounds)."""


def _frac(x: object, what: str) -> Fraction:
    if isinstance(x, bool):
        raise BmcInputError(None, what, f"expected a number, got {x!r}")
    try:
        f = x if isinstance(x, Fraction) else Fraction(x)  # type: ignore[call-overload]
    except (TypeError, ValueError, OverflowError):
        raise BmcInputError(None, what, f"expected a finite number, got {x!r}") from None
    return f


def _pair(x: object, what: str) -> tuple[Fraction, Fraction]:
    if isinstance(x, int | float | Fraction | str) and not isinstance(x, bool):
        f = _frac(x, what)
        return f, f
    if not isinstance(x, tuple | list) or len(x) != 2:
        raise BmcInputError(None, what, f"expected a number or a (lo, hi) pair, got {x!r}")
    lo, hi = _frac(x[0], what), _frac(x[1], what)
    if lo > hi:
        raise BmcInputError(None, what, f"empty interval: {lo} > {hi}")
    return lo, hi


def search_falsify(spec: CageSpec, box: InitialBox, friction: Fraction, *, lead: LeadBounds | None = None,
                   params: VehicleParams | None = None, horizon_steps: int = 250, candidates: int = 1024,
                   seed: int = 0) -> Counterexample | None:
    """Random adversaries in the batched simulator, where the obvious ones found nothing:
    initial states drawn from the box (half of them at its corners), lead accelerations
    piecewise constant over random stretches of 3-60 steps (a_min, 0, a_max or uniform
    in between), the policy at full throttle or, for a third of the candidates,
    piecewise constant too. Seeded: the same query and seed try the same candidates.
    Returns the earliest collision of the first batch that has one, or None."""
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    n = horizon_steps
    dt = float(p.dt_s)
    rng = np.random.default_rng(seed)
    width = 512
    env = _env(spec, p, width)
    a_min, a_max = float(lb.a_min_mps2), float(lb.a_max_mps2)
    gap_pair = box.gap_m if box.gap_m is not None else box.time_headway_s
    assert gap_pair is not None
    for start in range(0, candidates, width):
        m = min(width, candidates - start)
        states = []
        for r in range(width):
            corner = r % 2 == 0
            pick = (lambda lo_hi: lo_hi[int(rng.integers(2))]) if corner else \
                (lambda lo_hi: Fraction(float(rng.uniform(float(lo_hi[0]), float(lo_hi[1])))))
            v = pick(box.v_host_mps)
            cl = pick(box.closing_mps)
            gp = pick(gap_pair)
            a = pick(box.a_host_mps2)
            gap = gp if box.gap_m is not None else gp * v
            states.append(_box_floats(box, gap, v, max(v - cl, Fraction(0)), a))
        scns = [Scenario(name="search", description="", duration_s=float(n * dt), friction=float(friction),
                         gap_m=g, v_host_mps=v, v_lead_mps=vl, a_host_mps2=a, profile="acceleration",
                         times_s=(0.0,), values=(0.0,)) for g, v, vl, a in states]
        env.reset(None, scenarios=scns)
        lead_seq = np.empty((width, n))
        act_seq = np.ones((width, n))
        for r in range(width):
            t = 0
            while t < n:
                k = int(rng.integers(3, 61))
                choice = int(rng.integers(4))
                lead_seq[r, t:t + k] = (a_min, 0.0 if a_min <= 0 <= a_max else a_max, a_max,
                                        float(rng.uniform(a_min, a_max)))[choice]
                t += k
            if r % 3 == 2:
                t = 0
                while t < n:
                    k = int(rng.integers(3, 61))
                    act_seq[r, t:t + k] = (1.0, 0.0, float(rng.uniform(-1, 1)))[int(rng.integers(3))]
                    t += k
        hit = np.full(width, -1)
        for t in range(n):
            _obs, _r, term, _tr, _info = env.step(act_seq[:, t], lead_accel=lead_seq[:, t])
            hit = np.where((hit < 0) & term, t + 1, hit)
            if env.done[:m].all():
                break
        found = [(int(hit[r]), r) for r in range(m) if hit[r] > 0]
        if found:
            steps, r = min(found)
            g, v, vl, a = states[r]
            return Counterexample(g, v, vl, a, float(friction), tuple(float(x) for x in act_seq[r, :steps]),
                                  tuple(float(x) for x in lead_seq[r, :steps]),
                                  f"random search (seed {seed}, candidate {start + r} of {candidates})", dt)
    return None


def query_seed(spec: CageSpec, box: InitialBox, friction: Fraction, lead: LeadBounds) -> int:
    """A seed for the random search fixed by the query itself (same query, same candidates)."""
    doc = json.dumps({"spec": spec.content_digest, "box": box.to_json(), "mu": str(friction),
                      "lead": [str(lead.a_min_mps2), str(lead.a_max_mps2)]}, sort_keys=True)
    return int(hashlib.sha256(doc.encode()).hexdigest()[:8], 16)


# ================================================================= the query


@dataclass(frozen=True)
class LeadBounds:
    """The lead adversary: any acceleration in [a_min, a_max] at every step [m/s^2].

    The dynamics cap a deceleration beyond mu g at mu g (eq. (8) of
    :mod:`cageverify.sim.dynamics`), so the effective maximum deceleration is
    min(-a_min, mu g).
    """

    a_min_mps2: Fraction = Fraction(-6)  # [m/s^2] the paper's strongest emergency braking
    a_max_mps2: Fraction = Fraction(2)  # [m/s^2] the paper's naturalistic maximum

    def __post_init__(self) -> None:
        lo, hi = _frac(self.a_min_mps2, "lead.a_min_mps2"), _frac(self.a_max_mps2, "lead.a_max_mps2")
        if lo > hi:
            raise BmcInputError(None, "lead", f"a_min_mps2 {lo} exceeds a_max_mps2 {hi}")
        if lo < -12 or hi > 12:  # the scenario format's range, so every counterexample can be written
            raise BmcInputError(None, "lead", "accelerations must lie within [-12, 12] m/s^2")
        object.__setattr__(self, "a_min_mps2", lo)
        object.__setattr__(self, "a_max_mps2", hi)


@dataclass(frozen=True)
class InitialBox:
    """A box of initial states (every field an interval; lo == hi is a point).

    The gap is given either directly (``gap_m``) or as a time headway
    (``time_headway_s``: th_lo * v <= gap <= th_hi * v, exact and linear since
    the bounds are constants); the lead speed as the closing speed
    ``closing_mps`` = v_host - v_lead.
    """

    v_host_mps: tuple[Fraction, Fraction]
    closing_mps: tuple[Fraction, Fraction] = (Fraction(0), Fraction(0))
    time_headway_s: tuple[Fraction, Fraction] | None = None
    gap_m: tuple[Fraction, Fraction] | None = None
    a_host_mps2: tuple[Fraction, Fraction] = (Fraction(0), Fraction(0))

    def __post_init__(self) -> None:
        for name in ("v_host_mps", "closing_mps", "a_host_mps2"):
            object.__setattr__(self, name, _pair(getattr(self, name), f"box.{name}"))
        if (self.time_headway_s is None) == (self.gap_m is None):
            raise BmcInputError(None, "box", "give exactly one of time_headway_s and gap_m")
        if self.time_headway_s is not None:
            th = _pair(self.time_headway_s, "box.time_headway_s")
            object.__setattr__(self, "time_headway_s", th)
            if th[0] <= 0 or self.v_host_mps[0] <= 0:
                raise BmcInputError(None, "box.time_headway_s",
                                    "a headway box needs TH > 0 and v_host > 0 (the gap must be positive)")
        else:
            g = _pair(self.gap_m, "box.gap_m")
            object.__setattr__(self, "gap_m", g)
            if g[0] <= 0:
                raise BmcInputError(None, "box.gap_m", "the initial gap must be positive")
        if self.v_host_mps[0] < 0 or self.v_host_mps[1] > 80:
            raise BmcInputError(None, "box.v_host_mps", "host speed must lie within [0, 80] m/s")
        vl_lo = self.v_host_mps[0] - self.closing_mps[1]
        vl_hi = self.v_host_mps[1] - self.closing_mps[0]
        if vl_lo < 0 or vl_hi > 80:
            raise BmcInputError(None, "box.closing_mps", "the lead speed v_host - closing must lie within [0, 80] m/s")

    @classmethod
    def point(cls, *, gap_m: object, v_host_mps: object, v_lead_mps: object,
              a_host_mps2: object = 0) -> InitialBox:
        v, vl = _frac(v_host_mps, "v_host_mps"), _frac(v_lead_mps, "v_lead_mps")
        g = _frac(gap_m, "gap_m")
        return cls(v_host_mps=(v, v), closing_mps=(v - vl, v - vl), gap_m=(g, g),
                   a_host_mps2=_pair(a_host_mps2, "a_host_mps2"))

    @property
    def is_point(self) -> bool:
        gap = self.gap_m or self.time_headway_s
        assert gap is not None  # by __post_init__
        return all(lo == hi for lo, hi in (self.v_host_mps, self.closing_mps, gap, self.a_host_mps2))

    def gap_bounds(self) -> tuple[Fraction, Fraction]:
        if self.gap_m is not None:
            return self.gap_m
        th = self.time_headway_s
        assert th is not None
        return th[0] * self.v_host_mps[0], th[1] * self.v_host_mps[1]

    def v_lead_bounds(self) -> tuple[Fraction, Fraction]:
        return self.v_host_mps[0] - self.closing_mps[1], self.v_host_mps[1] - self.closing_mps[0]

    def contains(self, gap: Fraction, v: Fraction, v_lead: Fraction, a: Fraction) -> bool:
        """Whether an exact state lies in the box."""
        def within(x: Fraction, iv: tuple[Fraction, Fraction]) -> bool:
            return iv[0] <= x <= iv[1]
        if not (within(v, self.v_host_mps) and within(v - v_lead, self.closing_mps) and within(a, self.a_host_mps2)):
            return False
        if self.gap_m is not None:
            return within(gap, self.gap_m)
        th = self.time_headway_s
        assert th is not None
        return th[0] * v <= gap <= th[1] * v

    def to_json(self) -> dict[str, Any]:
        def iv(p: tuple[Fraction, Fraction] | None) -> list[str] | None:
            return None if p is None else [str(p[0]), str(p[1])]
        return {"v_host_mps": iv(self.v_host_mps), "closing_mps": iv(self.closing_mps),
                "time_headway_s": iv(self.time_headway_s), "gap_m": iv(self.gap_m),
                "a_host_mps2": iv(self.a_host_mps2)}


@dataclass(frozen=True)
class BmcConfig:
    """How a BMC query is decided. Defaults: 10 s at 25 Hz."""

    horizon_steps: int = 250  # N [steps]; 250 = 10 s at 25 Hz
    check_every: int = 25  # [steps] check for a collision every this many steps (and at N)
    margin_m: Fraction = Fraction(1, 20)  # [m] first ask for gap <= -margin (robust replay)
    z3_rlimit: int = 150_000  # [z3 resource units] work budget of the z3 part of one query (~2-10 s here)
    pwl_pieces: int = 4  # pieces of the piecewise-linear envelopes of v^2 and P / v
    grid_subdivisions: int = 2  # cells per cage segment for TH/TTC used as values
    falsify: bool = True  # try the obvious adversaries in the simulator first
    use_z3: bool = True  # False: falsifier and intervals only (fast screening)
    use_intervals: bool = True  # False: no interval-only proof (z3 must prove it)
    search_candidates: int = 1024  # random adversaries tried in the simulator after the obvious ones (0: none)
    #: [work units: a box mapped through the step is 1, a pass over the graph 64] work budget
    #: of the paving (0: not tried); 100000 is about 11 s on this project's 2-core machine
    paving_budget: int = 100_000
    #: [s] outer wall-clock guard of one query (None: none). A verdict it cuts short is
    #: ``unknown`` for "wall-clock guard" and flagged not reproducible; the budgets above
    #: count work, so every other verdict is the same on any machine under any load.
    guard_s: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.horizon_steps, bool) or not isinstance(self.horizon_steps, int) or self.horizon_steps < 1:
            raise BmcInputError(None, "horizon_steps", "must be a positive integer")
        if self.horizon_steps > 5000:
            raise BmcInputError(None, "horizon_steps", "at most 5000 steps")
        if not isinstance(self.check_every, int) or self.check_every < 1:
            raise BmcInputError(None, "check_every", "must be a positive integer")
        object.__setattr__(self, "margin_m", _frac(self.margin_m, "margin_m"))
        if self.margin_m < 0:
            raise BmcInputError(None, "margin_m", "must not be negative")
        for name, low in (("z3_rlimit", 1), ("paving_budget", 0)):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, int) or not low <= x <= 10**12:
                raise BmcInputError(None, name, f"must be an integer in [{low}, 10^12]")
        if self.guard_s is not None and not (isinstance(self.guard_s, int | float) and math.isfinite(self.guard_s)
                                             and self.guard_s > 0):
            raise BmcInputError(None, "guard_s", "must be a positive number of seconds, or None")
        if isinstance(self.search_candidates, bool) or not isinstance(self.search_candidates, int) \
                or not 0 <= self.search_candidates <= 1_000_000:
            raise BmcInputError(None, "search_candidates", "must be an integer in [0, 1000000]")
        if not isinstance(self.pwl_pieces, int) or not 1 <= self.pwl_pieces <= 64:
            raise BmcInputError(None, "pwl_pieces", "must be an integer in [1, 64]")
        if not isinstance(self.grid_subdivisions, int) or not 1 <= self.grid_subdivisions <= 64:
            raise BmcInputError(None, "grid_subdivisions", "must be an integer in [1, 64]")


def budget_json(cfg: BmcConfig) -> dict[str, Any]:
    """The budgets that decide a verdict (work counts), and the outer guard if any."""
    return {"z3_rlimit": cfg.z3_rlimit, "paving_boxes": cfg.paving_budget, "search_candidates": cfg.search_candidates,
            "guard_s": cfg.guard_s}


def check_friction(mu: object) -> Fraction:
    f = _frac(mu, "friction")
    if not 0 < f <= Fraction(6, 5):
        raise BmcInputError(None, "friction", f"mu must lie in (0, 1.2], got {f}")
    return f


def stopping_horizon_steps(v_max_mps: Fraction, mu: Fraction, lead: LeadBounds,
                           params: VehicleParams | None = None) -> int:
    """Steps within which both vehicles can have stopped: the host braking fully and
    the lead at its strongest deceleration, from ``v_max_mps``, plus the actuator's
    settling (5 tau) and one step. A bound on when braking *can* end, used to size a
    horizon; a collision can still come later (the lead need not brake at all)."""
    p = params or VehicleParams()
    mu_g = mu * p.gravity_mps2
    lead_decel = min(-lead.a_min_mps2, mu_g)
    # first-order lag: the host brake reaches (1 - e^-5) of mu g after 5 tau; use 0.99 mu g after
    host_s = 5 * p.actuator_lag_s + v_max_mps / (Fraction(99, 100) * mu_g)
    lead_s = v_max_mps / lead_decel if lead_decel > 0 else Fraction(10**6)
    t = max(host_s, lead_s)
    return math.ceil(t / p.dt_s) + 1


# ================================================================= the step graph


@dataclass(frozen=True)
class _Node:
    op: str
    args: tuple[int, ...] = ()
    value: Fraction | bool | None = None
    kind: str = "r"  # "r" real, "b" boolean


class _Tracer:
    """An Ops backend that records the closed-loop step as a graph, exactly.

    Constants stay rationals; operations on constants are folded with the
    exact semantics of :class:`~cageverify.ops.ExactOps`, so the constant
    ``cage_on``/``emergency``/friction inputs select their branches here.
    """

    name = "bmc-trace"

    def __init__(self) -> None:
        self.nodes: list[_Node] = []
        self._index: dict[_Node, int] = {}
        self._exact = ExactOps()

    def _add(self, node: _Node) -> int:
        idx = self._index.get(node)
        if idx is None:
            idx = len(self.nodes)
            self.nodes.append(node)
            self._index[node] = idx
        return idx

    def input(self, k: int) -> int:
        return self._add(_Node("input", (), Fraction(k)))

    def _c(self, i: int) -> Fraction | bool | None:
        n = self.nodes[i]
        return n.value if n.op == "const" else None

    def const(self, x: Fraction) -> int:
        return self._add(_Node("const", (), Fraction(x)))

    def _bconst(self, x: bool) -> int:
        return self._add(_Node("const", (), bool(x), "b"))

    def posinf(self) -> int:
        return self._add(_Node("posinf"))

    def _fold(self, op: str, *args: int) -> Any:
        vals = [self._c(a) for a in args]
        if all(v is not None for v in vals) and all(self.nodes[a].op != "posinf" for a in args):
            return getattr(self._exact, op)(*vals)
        return None

    def _real(self, op: str, *args: int) -> int:
        v = self._fold(op, *args)
        if v is not None:
            return self.const(v)
        return self._add(_Node(op, args))

    def _bool(self, op: str, *args: int) -> int:
        v = self._fold(op, *args)
        if v is not None:
            return self._bconst(v)
        return self._add(_Node(op, args, kind="b"))

    def add(self, a: int, b: int) -> int:
        if self._c(b) == 0:
            return a
        if self._c(a) == 0:
            return b
        return self._real("add", a, b)

    def sub(self, a: int, b: int) -> int:
        if self._c(b) == 0:
            return a
        return self._real("sub", a, b)

    def mul(self, a: int, b: int) -> int:
        if self._c(a) == 1:
            return b
        if self._c(b) == 1:
            return a
        if (self._c(a) == 0 and self.nodes[b].op != "posinf") or (self._c(b) == 0 and self.nodes[a].op != "posinf"):
            return self.const(Fraction(0))
        return self._real("mul", a, b)

    def div(self, a: int, b: int) -> int:
        if self._c(b) == 0:
            raise InternalError("the traced step divides by the constant 0")
        if self._c(b) == 1:
            return a
        return self._real("div", a, b)

    def neg(self, a: int) -> int:
        return self._real("neg", a)

    def maximum(self, a: int, b: int) -> int:
        return a if a == b else self._real("maximum", a, b)

    def minimum(self, a: int, b: int) -> int:
        return a if a == b else self._real("minimum", a, b)

    def lt(self, a: int, b: int) -> int:
        return self._bool("lt", a, b)

    def le(self, a: int, b: int) -> int:
        return self._bool("le", a, b)

    def and_(self, a: int, b: int) -> int:
        ca, cb = self._c(a), self._c(b)
        if ca is False or cb is False:
            return self._bconst(False)
        if ca is True:
            return b
        if cb is True:
            return a
        return self._bool("and_", a, b)

    def or_(self, a: int, b: int) -> int:
        ca, cb = self._c(a), self._c(b)
        if ca is True or cb is True:
            return self._bconst(True)
        if ca is False:
            return b
        if cb is False:
            return a
        return self._bool("or_", a, b)

    def not_(self, a: int) -> int:
        return self._bool("not_", a)

    def where(self, c: int, a: int, b: int) -> int:
        cv = self._c(c)
        if cv is True:
            return a
        if cv is False:
            return b
        if a == b:
            return a
        return self._add(_Node("where", (c, a, b), kind=self.nodes[a].kind))

    def is_finite(self, a: int) -> int:
        return self._bconst(True)  # the encoded inputs are reals: the fault path never fires


@dataclass(frozen=True)
class StepGraph:
    """One closed-loop step as an exact graph: inputs ``gap, v, a, v_lead, action, a_lead``."""

    nodes: tuple[_Node, ...]
    inputs: tuple[int, ...]
    outputs: Mapping[str, int]  # gap, v, a, v_lead of the post-step state
    order: tuple[int, ...]  # the live nodes, topologically
    positive: frozenset[int]  # nodes proved > 0 for every input (denominators)
    bounds: Mapping[int, tuple[Fraction, ...]]  # quotient node -> constants it is compared with
    friction: Fraction
    #: real where-nodes guarded by "x op K": node -> (x, op, K, x on the left)
    guards: Mapping[int, tuple[int, str, Fraction, bool]] = field(default_factory=dict)
    #: for each guarded x: the live nodes whose value depends on x
    depends: Mapping[int, frozenset[int]] = field(default_factory=dict)
    #: tables derived from this graph alone (constants' enclosures, dependents, the
    #: vectorised evaluator), memoised on the graph itself so they live and die with it
    memo: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)


#: traced graphs, keyed by everything that determines them: the cages' content (never the
#: file's hash or the spec's name), the vehicle parameters and the friction. Each graph
#: carries its own derived tables (:attr:`StepGraph.memo`), so nothing derived from a graph
#: is ever keyed by ``id()`` and outlives it.
_GRAPHS: dict[tuple[str, str, Fraction], StepGraph] = {}
_GRAPHS_MAX = 64


def _params_key(params: VehicleParams) -> str:
    return json.dumps(params.to_json(), sort_keys=True)


def trace_step(spec: CageSpec, friction: Fraction, params: VehicleParams) -> StepGraph:
    """Record :func:`closed_loop` (cage on, scripted lead) at a fixed friction (memoised)."""
    key = (spec.content_digest, _params_key(params), Fraction(friction))
    got = _GRAPHS.get(key)
    if got is None:
        while len(_GRAPHS) >= _GRAPHS_MAX:  # drop the oldest (dicts keep insertion order)
            del _GRAPHS[next(iter(_GRAPHS))]
        got = _GRAPHS[key] = _trace_step(spec, Fraction(friction), params)
    return got


def clear_caches() -> None:
    """Forget every memoised graph and simulator (tests compare against a cold start)."""
    _GRAPHS.clear()
    _ENVS.clear()


def _trace_step(spec: CageSpec, friction: Fraction, params: VehicleParams) -> StepGraph:
    tr = _Tracer()
    ins = [tr.input(i) for i in range(6)]
    gap, v, a, v_lead, action, a_lead = ins
    one = tr.const(Fraction(1))
    out = closed_loop(tr, spec, params, RewardParams(), gap, v, a, v_lead, action, a_lead,
                      one, tr.const(friction), one, lead=LeadParams())
    outputs = {k: int(out[_OUT[k]]) for k in STATE}
    live: set[int] = set()
    stack = list(outputs.values())
    while stack:
        i = stack.pop()
        if i in live:
            continue
        live.add(i)
        stack.extend(tr.nodes[i].args)
    order = tuple(sorted(live))
    for i in order:
        if tr.nodes[i].op == "posinf":
            raise InternalError("+inf reaches the encoded state of the closed-loop step")
    nodes = tuple(tr.nodes)
    positive = _positive_denominators(nodes, order, ins)
    bounds = _quotient_bounds(nodes, order, positive)
    guards, depends = _guards(nodes, order)
    return StepGraph(nodes, tuple(ins), outputs, order, positive, bounds, friction, guards, depends)


def _guards(nodes: Sequence[_Node], order: Sequence[int]
            ) -> tuple[dict[int, tuple[int, str, Fraction, bool]], dict[int, frozenset[int]]]:
    """Real where-nodes whose condition compares a node with a constant (a cage segment)."""
    guards: dict[int, tuple[int, str, Fraction, bool]] = {}
    for i in order:
        n = nodes[i]
        if n.op != "where" or n.kind != "r":
            continue
        c = nodes[n.args[0]]
        if c.op not in ("lt", "le"):
            continue
        x, y = c.args
        if nodes[y].op == "const" and nodes[x].op != "const":
            guards[i] = (x, c.op, nodes[y].value, True)  # type: ignore[assignment]
        elif nodes[x].op == "const" and nodes[y].op != "const":
            guards[i] = (y, c.op, nodes[x].value, False)  # type: ignore[assignment]
    depends: dict[int, frozenset[int]] = {}
    for x in {g[0] for g in guards.values()}:
        dep = {x}
        for i in order:
            if i > x and any(a in dep for a in nodes[i].args):
                dep.add(i)
        depends[x] = frozenset(dep)
    return guards, depends


def _exact_z3(nodes: Sequence[_Node], order: Sequence[int], leaves: Mapping[int, Any]) -> dict[int, Any]:
    """The graph's exact z3 terms (real division and products) over the given leaves."""
    z = Z3Ops()
    t: dict[int, Any] = dict(leaves)
    for i in order:
        if i in t:
            continue
        n = nodes[i]
        if n.op == "const":
            t[i] = z3.BoolVal(bool(n.value)) if n.kind == "b" else _q(n.value)  # type: ignore[arg-type]
        elif n.op in ("input", "posinf"):
            raise InternalError(f"unbound leaf {n.op} in the step graph")
        else:
            t[i] = getattr(z, n.op)(*(t[a] for a in n.args))
    return t


def _subgraph(nodes: Sequence[_Node], root: int) -> list[int]:
    seen: set[int] = set()
    stack = [root]
    while stack:
        i = stack.pop()
        if i not in seen:
            seen.add(i)
            stack.extend(nodes[i].args)
    return sorted(seen)


_POSITIVITY_RLIMIT = 200_000  # [z3 resource units] per denominator (a linear check, ~1e3 used)


def _positive_denominators(nodes: Sequence[_Node], order: Sequence[int], ins: Sequence[int]) -> frozenset[int]:
    """Denominators of live divisions that are > 0 for *every* real input, proved by z3.

    The rules guard each denominator (``where(0 < v, v, 1)``); the proof makes
    the exact comparison encoding of a quotient independent of trusting that.
    """
    leaves = {i: z3.Real(f"in{j}") for j, i in enumerate(ins)}
    out: set[int] = set()
    for i in order:
        n = nodes[i]
        if n.op != "div" or nodes[n.args[1]].op == "const":
            continue
        den = n.args[1]
        sub = _subgraph(nodes, den)
        if any(nodes[j].op in ("mul", "div") for j in sub):
            continue  # keep the check linear and instant
        terms = _exact_z3(nodes, sub, leaves)
        # a work budget, never seconds: the set decides the encoding, so it must not
        # depend on how busy the machine is (a check that runs out only loses precision)
        s = BudgetedSolver(_POSITIVITY_RLIMIT)
        s.add(z3.Not(terms[den] > 0))
        if s.check() == z3.unsat:
            out.add(den)
    return frozenset(out)


def _quotient_leaves(nodes: Sequence[_Node], i: int) -> Iterator[int]:
    n = nodes[i]
    if n.op == "div":
        yield i
    elif n.op == "where":
        yield from _quotient_leaves(nodes, n.args[1])
        yield from _quotient_leaves(nodes, n.args[2])


def _quotient_bounds(nodes: Sequence[_Node], order: Sequence[int], positive: frozenset[int]
                     ) -> dict[int, tuple[Fraction, ...]]:
    """For every quotient with a positive denominator: the constants it is compared with."""
    found: dict[int, set[Fraction]] = {}
    for i in order:
        n = nodes[i]
        if n.op not in ("lt", "le"):
            continue
        x, y = n.args
        for var, cst in ((x, y), (y, x)):
            c = nodes[cst]
            if c.op == "const" and isinstance(c.value, Fraction):
                for leaf in _quotient_leaves(nodes, var):
                    if nodes[leaf].args[1] in positive:
                        found.setdefault(leaf, set()).add(c.value)
    return {k: tuple(sorted(v)) for k, v in found.items()}


# ================================================================= intervals


_INF = math.inf


def _dn(x: float) -> float:
    return math.nextafter(x, -_INF) if math.isfinite(x) else x


def _upr(x: float) -> float:
    return math.nextafter(x, _INF) if math.isfinite(x) else x


@dataclass(frozen=True)
class Interval:
    """A closed interval of reals with float bounds (+-inf allowed), rounded outward."""

    lo: float
    hi: float

    @staticmethod
    def of(x: Fraction) -> Interval:
        f = float(x)
        fx = Fraction(f)
        lo = f if fx <= x else _dn(f)
        hi = f if fx >= x else _upr(f)
        return Interval(lo, hi)

    @staticmethod
    def span(lo: Fraction, hi: Fraction) -> Interval:
        return Interval(Interval.of(lo).lo, Interval.of(hi).hi)

    @property
    def is_point(self) -> bool:
        return self.lo == self.hi and math.isfinite(self.lo)

    @property
    def finite(self) -> bool:
        return math.isfinite(self.lo) and math.isfinite(self.hi)

    def hull(self, o: Interval) -> Interval:
        return Interval(min(self.lo, o.lo), max(self.hi, o.hi))


def _mulb(a: float, b: float) -> float:
    if a == 0 or b == 0:
        return 0.0  # a bound of 0 times an unbounded one: the product of reals is 0
    return a * b


def _iv_add(a: Interval, b: Interval) -> Interval:
    return Interval(_dn(a.lo + b.lo), _upr(a.hi + b.hi))


def _iv_neg(a: Interval) -> Interval:
    return Interval(-a.hi, -a.lo)


def _iv_mul(a: Interval, b: Interval) -> Interval:
    ps = [_mulb(x, y) for x in (a.lo, a.hi) for y in (b.lo, b.hi)]
    return Interval(_dn(min(ps)), _upr(max(ps)))


def _iv_square(a: Interval) -> Interval:
    if a.lo >= 0:
        return Interval(_dn(a.lo * a.lo), _upr(a.hi * a.hi))
    if a.hi <= 0:
        return Interval(_dn(a.hi * a.hi), _upr(a.lo * a.lo))
    return Interval(0.0, _upr(max(a.lo * a.lo, a.hi * a.hi)))


def _iv_recip(b: Interval) -> Interval:
    if b.lo > 0 or b.hi < 0:
        lo = 1.0 / b.hi if math.isfinite(b.hi) else 0.0
        hi = 1.0 / b.lo if math.isfinite(b.lo) else 0.0
        return Interval(_dn(lo), _upr(hi))
    return Interval(-_INF, _INF)


def _iv_div(a: Interval, b: Interval) -> Interval:
    if b.lo > 0 or b.hi < 0:
        return _iv_mul(a, _iv_recip(b))
    return Interval(-_INF, _INF)


def _decide(op: str, a: Interval, b: Interval) -> bool | None:
    if op == "lt":
        if a.hi < b.lo:
            return True
        if a.lo >= b.hi:
            return False
    else:
        if a.hi <= b.lo:
            return True
        if a.lo > b.hi:
            return False
    return None


_U = 2.0 ** -52  # bounds the relative rounding error of one float operation (2^-53), with room


def _fsum_up(xs: Sequence[float]) -> float:
    """An upper bound of a sum of magnitudes (fsum is correctly rounded; 0 stays exact)."""
    t = math.fsum(xs)
    return t if t == 0 else _upr(t)


class _Aff:
    """An affine form c + sum co[i] e_i + [-e, e] with e_i in [-1, 1] (float, outward)."""

    __slots__ = ("c", "co", "e")

    def __init__(self, c: float, co: dict[int, float], e: float) -> None:
        self.c, self.co, self.e = c, co, e

    def rad(self) -> float:
        return _fsum_up([self.e, *map(abs, self.co.values())])

    def interval(self) -> Interval:
        if not math.isfinite(self.c) or not math.isfinite(self.e):
            return Interval(-_INF, _INF)
        r = self.rad()
        if r == 0:  # no noise and no accumulated error: c is exact
            return Interval(self.c, self.c)
        return Interval(_dn(self.c - r), _upr(self.c + r))

    @staticmethod
    def of_interval(b: Interval, sym: int | None) -> _Aff:
        if b.lo == b.hi and math.isfinite(b.lo):
            return _Aff(b.lo, {}, 0.0)  # a float point is exact
        if not b.finite:
            return _Aff(0.0, {}, _INF)
        c = b.lo / 2 + b.hi / 2
        r = _upr(max(_upr(b.hi - c), _upr(c - b.lo)))
        if sym is None or r == 0:
            return _Aff(c, {}, r)
        return _Aff(c, {sym: r}, 0.0)

    @staticmethod
    def const(x: Fraction) -> _Aff:
        c = float(x)
        return _Aff(c, {}, _upr(float(abs(Fraction(c) - x))) if Fraction(c) != x else 0.0)

    def _rounding(self, c: float, co: Mapping[int, float]) -> float:
        return _U * _fsum_up([abs(c), *map(abs, co.values())])

    def add(self, o: _Aff) -> _Aff:
        c = self.c + o.c
        co = dict(self.co)
        for k, v in o.co.items():
            co[k] = co.get(k, 0.0) + v
        return _Aff(c, co, _fsum_up([self.e, o.e, self._rounding(c, co)]))

    def neg(self) -> _Aff:
        return _Aff(-self.c, {k: -v for k, v in self.co.items()}, self.e)

    def scale(self, x: Fraction) -> _Aff:
        got = _SCALES.get(x)
        if got is None:
            k = float(x)
            dk = _upr(float(abs(Fraction(k) - x))) if Fraction(k) != x else 0.0
            got = _SCALES[x] = (k, dk)
        k, dk = got
        c = self.c * k
        co = {i: v * k for i, v in self.co.items()}
        if dk == 0 and self.e == 0 and not co and (c == 0 or Fraction(c) == Fraction(self.c) * Fraction(k)):
            return _Aff(c, co, 0.0)  # an exact product of a point
        parts = [abs(k) * self.e, self._rounding(c, co)]
        if dk:
            parts.append(_fsum_up([abs(self.c), self.rad()]) * dk)
        return _Aff(c, co, _fsum_up(parts))


_SCALES: dict[Fraction, tuple[float, float]] = {}


def _iv_apply(n: _Node, v: Sequence[Any]) -> Any:
    """One node by plain interval arithmetic (booleans: True/False/None)."""
    op = n.op
    if op == "const":
        return bool(n.value) if n.kind == "b" else Interval.of(n.value)  # type: ignore[arg-type]
    if op == "add":
        return _iv_add(v[0], v[1])
    if op == "sub":
        return _iv_add(v[0], _iv_neg(v[1]))
    if op == "neg":
        return _iv_neg(v[0])
    if op == "mul":
        return _iv_square(v[0]) if n.args[0] == n.args[1] else _iv_mul(v[0], v[1])
    if op == "div":
        return _iv_div(v[0], v[1])
    if op == "maximum":
        return Interval(max(v[0].lo, v[1].lo), max(v[0].hi, v[1].hi))
    if op == "minimum":
        return Interval(min(v[0].lo, v[1].lo), min(v[0].hi, v[1].hi))
    if op in ("lt", "le"):
        return _decide(op, v[0], v[1])
    if op == "and_":
        return False if False in v else (True if v[0] is True and v[1] is True else None)
    if op == "or_":
        return True if True in v else (False if v[0] is False and v[1] is False else None)
    if op == "not_":
        return None if v[0] is None else not v[0]
    if op == "where":
        c = v[0]
        if c is True:
            return v[1]
        if c is False:
            return v[2]
        if n.kind == "b":
            return v[1] if v[1] == v[2] else None
        return v[1].hull(v[2])
    raise InternalError(f"no interval rule for {op}")


def _meet(a: Interval, lo: float, hi: float) -> Interval | None:
    r = Interval(max(a.lo, lo), min(a.hi, hi))
    return r if r.lo <= r.hi else None


def _guarded_where(g: StepGraph, i: int, env: Mapping[int, Interval], base: Mapping[int, Any]) -> Interval:
    """where(x op K, a, b) enclosed branch by branch: a with x <= K (or >= K), b with
    the complement, both closed (a sound superset of the strict case)."""
    x, _op, k, left = g.guards[i]
    n = g.nodes[i]
    xi = env.get(x, base[x])
    kf = Interval.of(k)
    below, above = _meet(xi, -_INF, kf.hi), _meet(xi, kf.lo, _INF)
    true_x, false_x = (below, above) if left else (above, below)
    parts = []
    for branch, xr in ((n.args[1], true_x), (n.args[2], false_x)):
        if xr is not None:
            parts.append(_eval_refined(g, branch, {**env, x: xr}, base))
    if not parts:  # x's enclosure is empty on both sides: cannot happen for a sound one
        raise InternalError("empty enclosure in a guarded where")
    out = parts[0]
    for p in parts[1:]:
        out = out.hull(p)
    return out


def _eval_refined(g: StepGraph, i: int, env: Mapping[int, Interval], base: Mapping[int, Any], *,
                  dependents: bool = False) -> Any:
    """Node i's enclosure with some nodes' enclosures narrowed (``env``)."""
    region: set[int] = set()
    for x in env:
        region |= _dependents(g, x) if dependents else g.depends.get(x, {x})
    memo: dict[int, Any] = {}

    def ev(j: int) -> Any:
        if j in env:
            return env[j]
        if j not in region:
            return base[j]
        got = memo.get(j)
        if got is None:
            n = g.nodes[j]
            if j in g.guards and ev(n.args[0]) is None:
                got = _guarded_where(g, j, {**env}, {**base, **memo})
            else:
                got = _iv_apply(n, [ev(a) for a in n.args])
            memo[j] = got
        return got

    return ev(i)


def _dependents(g: StepGraph, x: int) -> frozenset[int]:
    """The live nodes whose value depends on node x (x included), memoised on the graph."""
    table: dict[int, frozenset[int]] = g.memo.setdefault("dependents", {})
    dep = table.get(x)
    if dep is None:
        d = {x}
        for i in g.order:
            if i > x and any(a in d for a in g.nodes[i].args):
                d.add(i)
        dep = table[x] = frozenset(d)
    return dep


def _iv_scale(a: Interval, c: Fraction) -> Interval:
    """a * c for a rational constant c, rounded outward."""
    return _iv_mul(a, Interval.of(c))


def _narrow(g: StepGraph, env: dict[int, Interval], base: Mapping[int, Any], i: int, lo: float, hi: float,
            depth: int = 0) -> bool:
    """Narrow node i's enclosure to [lo, hi] in ``env`` and push the narrowing back to
    its arguments through the simple operations (sums, constant factors, negation,
    min/max), as interval constraint propagation does (HC4-revise). Every narrowed
    enclosure still contains every value the node takes *on the points that satisfy
    the constraint*; False when that set is empty."""
    cur = env.get(i, base.get(i))
    if not isinstance(cur, Interval):
        return True
    new = _meet(cur, lo, hi)
    if new is None:
        return False
    if new == cur:
        return True
    env[i] = new
    if depth >= 16:
        return True
    n = g.nodes[i]
    op, args = n.op, n.args

    def get(j: int) -> Interval:
        v = env.get(j, base.get(j))
        return v if isinstance(v, Interval) else Interval(-_INF, _INF)

    def push(j: int, b: Interval) -> bool:
        return _narrow(g, env, base, j, b.lo, b.hi, depth + 1)

    if op == "add":
        p, q = get(args[0]), get(args[1])
        return push(args[0], _iv_add(new, _iv_neg(q))) and push(args[1], _iv_add(new, _iv_neg(p)))
    if op == "sub":
        p, q = get(args[0]), get(args[1])
        return push(args[0], _iv_add(new, q)) and push(args[1], _iv_add(p, _iv_neg(new)))
    if op == "neg":
        return push(args[0], _iv_neg(new))
    if op == "mul":
        for k, o in ((0, 1), (1, 0)):
            c = g.nodes[args[o]]
            if c.op == "const" and isinstance(c.value, Fraction) and c.value != 0:
                return push(args[k], _iv_scale(new, 1 / c.value))
        return True
    if op == "div":
        c = g.nodes[args[1]]
        if c.op == "const" and isinstance(c.value, Fraction) and c.value != 0:
            return push(args[0], _iv_scale(new, c.value))
        return True
    if op in ("maximum", "minimum"):
        p, q = get(args[0]), get(args[1])
        if op == "maximum":  # max(p, q) in [L, U]: both <= U; the one that alone can reach L >= L
            ok = push(args[0], Interval(-_INF, new.hi)) and push(args[1], Interval(-_INF, new.hi))
            if ok and q.hi < new.lo:
                ok = push(args[0], Interval(new.lo, _INF))
            if ok and p.hi < new.lo:
                ok = push(args[1], Interval(new.lo, _INF))
            return ok
        ok = push(args[0], Interval(new.lo, _INF)) and push(args[1], Interval(new.lo, _INF))
        if ok and q.lo > new.hi:
            ok = push(args[0], Interval(-_INF, new.hi))
        if ok and p.lo > new.hi:
            ok = push(args[1], Interval(-_INF, new.hi))
        return ok
    return True


def _relational_where(g: StepGraph, i: int, base: Mapping[int, Any]) -> Interval:
    """where(x < y, a, b) (or <=) with x and y both variable: a enclosed on the points
    with x <= y, b on those with x >= y (closed: a sound superset of the strict case),
    each by narrowing x, y and what they are computed from (:func:`_narrow`), then
    re-evaluating the branch; each branch also stays within its plain enclosure."""
    n = g.nodes[i]
    c = g.nodes[n.args[0]]
    x, y = c.args
    parts: list[Interval] = []
    for branch, holds in ((n.args[1], True), (n.args[2], False)):
        env: dict[int, Interval] = {}
        X, Y = base[x], base[y]
        if holds:  # x <= y
            ok = _narrow(g, env, base, x, -_INF, Y.hi) and _narrow(g, env, base, y, env.get(x, X).lo, _INF)
        else:  # x >= y
            ok = _narrow(g, env, base, x, Y.lo, _INF) and _narrow(g, env, base, y, -_INF, env.get(x, X).hi)
        if not ok:
            continue  # no point of the enclosure takes this branch
        got = _eval_refined(g, branch, env, base, dependents=True) if env else base[branch]
        plain = base[branch]
        parts.append(_meet(got, plain.lo, plain.hi) or got)
    if not parts:
        raise InternalError("empty enclosure in a relational where")
    out = parts[0]
    for p in parts[1:]:
        out = out.hull(p)
    return out


def _graph_consts(graph: StepGraph) -> tuple[dict[int, _Aff], dict[int, Any]]:
    """The affine forms and enclosures of the graph's constants, computed once per graph
    and kept on it (a table keyed by ``id()`` handed a dead graph's constants to a new
    graph whose tuple got the same address: another friction's mu g, a false proof)."""
    got: tuple[dict[int, _Aff], dict[int, Any]] | None = graph.memo.get("consts")
    if got is None:
        aff: dict[int, _Aff] = {}
        out: dict[int, Any] = {}
        for i in graph.order:
            n = graph.nodes[i]
            if n.op == "const":
                if n.kind == "b":
                    out[i] = bool(n.value)
                else:
                    assert isinstance(n.value, Fraction)
                    aff[i] = _Aff.const(n.value)
                    out[i] = Interval.of(n.value)
        got = graph.memo["consts"] = (aff, out)
    return got


def _diff_interval(a: _Aff, b: _Aff) -> Interval:
    """An enclosure of a - b, with their shared noise cancelled."""
    c = a.c - b.c
    if not (math.isfinite(c) and math.isfinite(a.e) and math.isfinite(b.e)):
        return Interval(-_INF, _INF)
    mags = [a.e, b.e]
    bco = b.co
    for k, v in a.co.items():
        mags.append(abs(v - bco[k]) if k in bco else abs(v))
    for k, v in bco.items():
        if k not in a.co:
            mags.append(abs(v))
    r = math.fsum(mags)
    if r == 0 and Fraction(a.c) - Fraction(b.c) == Fraction(c):
        return Interval(c, c)  # exact
    # rounding: of c (<= U |c|), of each coefficient difference (<= U each), of the sum
    r = _upr(r + _U * (abs(c) + 2 * r))
    return Interval(_dn(c - r), _upr(c + r))


def _affine_eval(graph: StepGraph, inputs: Sequence[Interval]) -> dict[int, Any]:
    """Affine arithmetic over the step graph (fresh noise per input and per nonlinear
    node): per node an enclosure (:class:`Interval`) of every value it takes for inputs
    in the given intervals, or for a boolean True/False when decided, None if not."""
    nodes = graph.nodes
    caff, cout = _graph_consts(graph)
    aff: dict[int, _Aff] = dict(caff)
    out: dict[int, Any] = dict(cout)
    for j, i in enumerate(graph.inputs):
        aff[i] = _Aff.of_interval(inputs[j], -1 - j)
        out[i] = inputs[j]

    def fresh(i: int, b: Interval) -> None:
        aff[i] = _Aff.of_interval(b, i)
        out[i] = b

    zero = Interval(0.0, 0.0)

    def cmp(op: str, a: int, b: int) -> bool | None:
        got = _decide(op, out[a], out[b])
        if got is None:
            got = _decide(op, _diff_interval(aff[a], aff[b]), zero)  # a - b, with its correlations
        return got

    for i in graph.order:
        if i in out:
            continue
        n = nodes[i]
        op, args = n.op, n.args
        if n.kind == "b":
            v: list[Any] = [out[a] for a in args] if op != "const" else []
            if op == "const":
                out[i] = bool(n.value)
            elif op in ("lt", "le"):
                out[i] = cmp(op, args[0], args[1])
            elif op == "and_":
                out[i] = False if False in v else (True if v[0] is True and v[1] is True else None)
            elif op == "or_":
                out[i] = True if True in v else (False if v[0] is False and v[1] is False else None)
            elif op == "not_":
                out[i] = None if v[0] is None else not v[0]
            elif op == "where":
                c = v[0]
                out[i] = v[1] if c is True else v[2] if c is False else (v[1] if v[1] == v[2] else None)
            else:
                raise InternalError(f"no affine rule for boolean {op}")
            continue
        if op == "const":
            assert isinstance(n.value, Fraction)
            aff[i] = _Aff.const(n.value)
            out[i] = Interval.of(n.value)
            continue
        if op == "where":
            c = out[args[0]]
            if c is True:
                aff[i], out[i] = aff[args[1]], out[args[1]]
            elif c is False:
                aff[i], out[i] = aff[args[2]], out[args[2]]
            elif i in graph.guards:
                fresh(i, _guarded_where(graph, i, {}, out))
            elif nodes[args[0]].op in ("lt", "le"):
                fresh(i, _relational_where(graph, i, out))
            else:
                fresh(i, out[args[1]].hull(out[args[2]]))
            continue
        a = [aff[x] for x in args]
        xs = [out[x] for x in args]
        if op == "add":
            aff[i] = a[0].add(a[1])
        elif op == "sub":
            aff[i] = a[0].add(a[1].neg())
        elif op == "neg":
            aff[i] = a[0].neg()
        elif op == "mul" and nodes[args[0]].op == "const":
            aff[i] = a[1].scale(nodes[args[0]].value)  # type: ignore[arg-type]
        elif op == "mul" and nodes[args[1]].op == "const":
            aff[i] = a[0].scale(nodes[args[1]].value)  # type: ignore[arg-type]
        elif op == "div" and nodes[args[1]].op == "const":
            den = nodes[args[1]].value
            assert isinstance(den, Fraction)
            aff[i] = a[0].scale(1 / den)
        elif op == "mul":
            fresh(i, _iv_square(xs[0]) if args[0] == args[1] else _iv_mul(xs[0], xs[1]))
            continue
        elif op == "div":
            fresh(i, _iv_div(xs[0], xs[1]))
            continue
        elif op in ("maximum", "minimum"):
            big = op == "maximum"
            if cmp("le", args[1], args[0]) is True:  # b <= a
                pick: int | None = 0 if big else 1
            elif cmp("le", args[0], args[1]) is True:  # a <= b
                pick = 1 if big else 0
            else:
                pick = None
            if pick is not None:
                aff[i], out[i] = a[pick], xs[pick]
            else:
                f = max if big else min
                fresh(i, Interval(f(xs[0].lo, xs[1].lo), f(xs[0].hi, xs[1].hi)))
            continue
        else:
            raise InternalError(f"no affine rule for {op}")
        out[i] = aff[i].interval()
    return out


def interval_step(graph: StepGraph, inputs: Sequence[Interval]) -> tuple[dict[str, Interval], dict[int, Any]]:
    """Enclosures of the post-step state for states and inputs in the given intervals
    (affine arithmetic within the step), and every node's enclosure or decision."""
    info = _affine_eval(graph, inputs)
    return {k: info[graph.outputs[k]] for k in STATE}, info


# ================================================================= the relaxed z3 step


def _q(x: Fraction) -> z3.ArithRef:
    return z3.RealVal(f"{x.numerator}/{x.denominator}")


def _fr(x: float) -> Fraction:
    return Fraction(x)


#: enclosure bounds handed to z3 are rounded outward to multiples of 1/_GRID: small
#: rationals keep z3's exact simplex fast (53-bit denominators make it crawl)
_GRID = 8


def _lo(x: float) -> Fraction:
    """A small rational <= x (x finite)."""
    return Fraction(math.floor(x * _GRID), _GRID)


def _hi(x: float) -> Fraction:
    """A small rational >= x (x finite)."""
    return Fraction(math.ceil(x * _GRID), _GRID)


def _lo_pos(x: float) -> Fraction:
    """A small rational in (0, x] for x > 0."""
    k = _GRID
    while math.floor(x * k) == 0:
        k *= 2
    return Fraction(math.floor(x * k), k)


@dataclass
class _Stats:
    fresh: int = 0
    constraints: int = 0
    unbounded: int = 0  # relaxed nodes left free for lack of finite bounds

    def to_json(self) -> dict[str, int]:
        return {"fresh": self.fresh, "constraints": self.constraints, "unbounded": self.unbounded}


class _Encoder:
    """Interprets the step graph in z3 for one step: exact where linear, relaxed soundly elsewhere."""

    def __init__(self, graph: StepGraph, config: BmcConfig) -> None:
        self.g = graph
        self.cfg = config
        self.stats = _Stats()
        self._grids: dict[int, tuple[Fraction, ...]] = {}
        for i, bs in graph.bounds.items():
            self._grids[i] = _grid(bs, config.grid_subdivisions)

    def step(self, k: int, state: Sequence[tuple[Any, Interval]], inputs: Sequence[tuple[Any, Interval]]
             ) -> tuple[dict[str, tuple[Any, Interval]], list[Any]]:
        """Terms and enclosures of the post-step state, and the side constraints of the step."""
        g = self.g
        nodes = g.nodes
        leaves = list(state) + list(inputs)
        iv = _affine_eval(g, [b for _, b in leaves])  # enclosures and decided booleans
        term: dict[int, Any] = {}
        cons: list[Any] = []
        for j, i in enumerate(g.inputs):
            term[i] = leaves[j][0]
        memo: dict[tuple[int, str, Fraction], Any] = {}

        def qcmp(i: int, op: str, c: Fraction) -> Any:
            """x op c for a (where-wrapped) quotient x, exactly: num op c * den, den > 0."""
            key = (i, op, c)
            got = memo.get(key)
            if got is not None:
                return got
            n = nodes[i]
            d = _decide(op, iv[i], Interval.of(c))
            if d is not None:
                r = z3.BoolVal(d)
            elif n.op == "div" and n.args[1] in g.positive:
                num, den = term[n.args[0]], term[n.args[1]]
                r = (num < _q(c) * den) if op == "lt" else (num <= _q(c) * den)
            elif n.op == "where" and n.kind == "r":
                cond = iv[n.args[0]]
                if cond is True:
                    r = qcmp(n.args[1], op, c)
                elif cond is False:
                    r = qcmp(n.args[2], op, c)
                else:
                    r = z3.If(term[n.args[0]], qcmp(n.args[1], op, c), qcmp(n.args[2], op, c))
            else:
                r = (term[i] < _q(c)) if op == "lt" else (term[i] <= _q(c))
            memo[key] = r
            return r

        for i in g.order:
            if i in term:
                continue
            n = nodes[i]
            op = n.op
            args = n.args
            if n.kind == "b" and iv[i] is not None:
                term[i] = z3.BoolVal(bool(iv[i]))  # decided by the enclosures
                continue
            if op == "const":
                assert isinstance(n.value, Fraction)
                term[i] = _q(n.value)
                continue
            if op in ("lt", "le"):
                a, b = args
                ca, cb = nodes[a], nodes[b]
                if cb.op == "const" and isinstance(cb.value, Fraction) and next(_quotient_leaves(nodes, a), None) is not None:
                    term[i] = qcmp(a, op, cb.value)
                elif ca.op == "const" and isinstance(ca.value, Fraction) and next(_quotient_leaves(nodes, b), None) is not None:
                    # c < x  ==  not (x <= c);  c <= x  ==  not (x < c)
                    term[i] = z3.Not(qcmp(b, "le" if op == "lt" else "lt", ca.value))
                else:
                    term[i] = (term[a] < term[b]) if op == "lt" else (term[a] <= term[b])
                continue
            if op in ("and_", "or_"):
                live = [term[x] for x in args if iv[x] is None]  # decided operands are neutral here
                term[i] = live[0] if len(live) == 1 else (z3.And(*live) if op == "and_" else z3.Or(*live))
                continue
            if op == "not_":
                term[i] = z3.Not(term[args[0]])
                continue
            if op == "where":
                c, a, b = args
                cv = iv[c]
                if cv is True:
                    term[i] = term[a]
                elif cv is False:
                    term[i] = term[b]
                else:
                    term[i] = z3.If(term[c], term[a], term[b])
                continue
            x = [term[a] for a in args]
            xi = [iv[a] for a in args]
            if op == "add":
                term[i] = x[0] + x[1]
            elif op == "sub":
                term[i] = x[0] - x[1]
            elif op == "neg":
                term[i] = -x[0]
            elif op in ("maximum", "minimum"):
                big = op == "maximum"
                if xi[1].hi <= xi[0].lo:
                    term[i] = x[0] if big else x[1]
                elif xi[0].hi <= xi[1].lo:
                    term[i] = x[1] if big else x[0]
                else:
                    term[i] = z3.If(x[0] >= x[1], x[0], x[1]) if big else z3.If(x[0] <= x[1], x[0], x[1])
            elif op == "mul":
                term[i] = self._mul(k, i, args, x, xi, iv[i], cons)
            elif op == "div":
                term[i] = self._div(k, i, args, x, xi, iv[i], cons)
            else:
                raise InternalError(f"no z3 rule for {op}")
        out = {s: (term[g.outputs[s]], iv[g.outputs[s]]) for s in STATE}
        self.stats.constraints += len(cons)
        return out, cons

    # -------------------------------------------------- relaxations

    def _fresh(self, tag: str, i: int, k: int, b: Interval, cons: list[Any]) -> Any:
        w = z3.Real(f"{tag}#{i}@{k}")
        self.stats.fresh += 1
        if math.isfinite(b.lo):
            cons.append(w >= _q(_lo(b.lo)))
        if math.isfinite(b.hi):
            cons.append(w <= _q(_hi(b.hi)))
        return w

    def _const_of(self, i: int, xi: Interval) -> Fraction | None:
        n = self.g.nodes[i]
        if n.op == "const" and isinstance(n.value, Fraction):
            return n.value
        if xi.is_point:
            return _fr(xi.lo)  # the value is pinned: substituting it is exact
        return None

    def _mul(self, k: int, i: int, args: tuple[int, ...], x: list[Any], xi: list[Interval], b: Interval,
             cons: list[Any]) -> Any:
        c0, c1 = self._const_of(args[0], xi[0]), self._const_of(args[1], xi[1])
        if c0 is not None:
            return _q(c0) * x[1]
        if c1 is not None:
            return x[0] * _q(c1)
        if args[0] == args[1]:
            w = self._fresh("sq", i, k, b, cons)
            if xi[0].finite:
                cons.extend(_pwl_square(w, x[0], _lo(xi[0].lo), _hi(xi[0].hi), self.cfg.pwl_pieces))
            else:
                self.stats.unbounded += 1
                cons.append(w >= 0)
            return w
        w = self._fresh("mul", i, k, b, cons)
        if xi[0].finite and xi[1].finite:
            cons.extend(_mccormick(w, x[0], x[1], xi[0], xi[1]))
        else:
            self.stats.unbounded += 1
        return w

    def _div(self, k: int, i: int, args: tuple[int, ...], x: list[Any], xi: list[Interval], b: Interval,
             cons: list[Any]) -> Any:
        cden = self._const_of(args[1], xi[1])
        if cden is not None:
            if cden == 0:
                raise InternalError("division by a denominator pinned at 0")
            return x[0] * _q(1 / cden)
        cnum = self._const_of(args[0], xi[0])
        if cnum is not None and xi[1].finite and xi[1].lo > 0:
            if cnum == 0:
                return _q(Fraction(0))
            w = self._fresh("recip", i, k, b, cons)
            cons.extend(_pwl_reciprocal(w, x[1], cnum, _lo_pos(xi[1].lo), _hi(xi[1].hi), self.cfg.pwl_pieces))
            return w
        if args[1] in self.g.positive:
            w = self._fresh("q", i, k, b, cons)
            num, den = x[0], x[1]
            for gpt in self._grids.get(i, (Fraction(0),)):
                cons.append((w <= _q(gpt)) == (num <= _q(gpt) * den))
            return w
        self.stats.unbounded += 1
        return self._fresh("div", i, k, b, cons)


def _grid(bounds: Sequence[Fraction], n: int) -> tuple[Fraction, ...]:
    """0, every bound, and n - 1 points inside each cell between consecutive ones (>= 0)."""
    pts = sorted({Fraction(0), *[b for b in bounds if b >= 0]})
    out = set(pts)
    for lo, hi in itertools.pairwise(pts):
        for j in range(1, n):
            out.add(lo + (hi - lo) * j / n)
    out.update(b for b in bounds if b < 0)
    return tuple(sorted(out))


def _mccormick(w: Any, x: Any, y: Any, a: Interval, b: Interval) -> list[Any]:
    """The McCormick envelope of w = x y over the box a x b (exact rationals)."""
    aL, aH, bL, bH = _q(_lo(a.lo)), _q(_hi(a.hi)), _q(_lo(b.lo)), _q(_hi(b.hi))
    return [w >= aL * y + x * bL - aL * bL, w >= aH * y + x * bH - aH * bH,
            w <= aH * y + x * bL - aH * bL, w <= aL * y + x * bH - aL * bH]


def _breaks(lo: Fraction, hi: Fraction, n: int, geometric: bool) -> list[Fraction]:
    """About n pieces over [lo, hi], with inner breakpoints from a *fixed* lattice.

    Every step of the unrolling draws its breakpoints from the same few rationals
    (uniform: multiples of a power of two; geometric: m 2^e with m in 4..7), so the
    simplex tableau does not accumulate unrelated denominators step after step.
    """
    if hi <= lo:
        return [lo]
    if geometric:
        lattice: list[Fraction] = []
        e = math.floor(math.log2(float(lo))) - 3
        while True:
            base = Fraction(2) ** e
            for m in (4, 5, 6, 7):
                q = m * base
                if q > hi:
                    break
                if q > lo:
                    lattice.append(q)
            if 4 * base > hi:
                break
            e += 1
        step = max(1, round(len(lattice) / n)) if lattice else 1
        inner = lattice[step - 1::step] if step > 1 else lattice
    else:
        h = Fraction(2) ** math.floor(math.log2(float(hi - lo) / n)) if n > 1 else hi - lo
        h = max(h, Fraction(1, 8))
        k = math.floor(lo / h) + 1
        inner = []
        while k * h < hi:
            inner.append(k * h)
            k += 1
    return [lo, *[q for q in inner if lo < q < hi], hi]


def _pwl_square(w: Any, x: Any, lo: Fraction, hi: Fraction, n: int) -> list[Any]:
    """w = x^2 for x in [lo, hi]: tangents below (convex), chords above, piece by piece."""
    pts = _breaks(lo, hi, n, geometric=False)
    cons: list[Any] = [w >= 2 * _q(p) * x - _q(p * p) for p in pts]
    if len(pts) == 1:
        return [*cons, w <= _q(lo * lo)]
    cons.append(w <= _q(lo + hi) * x - _q(lo * hi))
    for p0, p1 in itertools.pairwise(pts):
        cons.append(z3.Implies(z3.And(x >= _q(p0), x <= _q(p1)), w <= _q(p0 + p1) * x - _q(p0 * p1)))
    return cons


def _pwl_reciprocal(w: Any, x: Any, c: Fraction, lo: Fraction, hi: Fraction, n: int) -> list[Any]:
    """w = c / x for x in [lo, hi], lo > 0: tangents and chords of the convex |c| / x."""
    pts = _breaks(lo, hi, n, geometric=True)
    s = 1 if c > 0 else -1
    ac = abs(c)
    # convex f(x) = ac / x: tangent at p: 2 ac / p - ac x / p^2; chord on [p0, p1]: ac (p0 + p1 - x) / (p0 p1)
    lower = [(_q(2 * ac / p) - _q(ac / (p * p)) * x) for p in pts]
    cons: list[Any] = []

    def bound_below(t: Any) -> Any:  # f >= t  ->  w >= s t (s = 1) or w <= -t (s = -1)
        return w >= t if s > 0 else w <= -t

    def bound_above(t: Any) -> Any:
        return w <= t if s > 0 else w >= -t

    cons.extend(bound_below(t) for t in lower)
    if len(pts) == 1:
        return [*cons, bound_above(_q(ac / lo))]
    cons.append(bound_above(_q(ac / (lo * hi)) * (_q(lo + hi) - x)))
    for p0, p1 in itertools.pairwise(pts):
        cons.append(z3.Implies(z3.And(x >= _q(p0), x <= _q(p1)),
                               bound_above(_q(ac / (p0 * p1)) * (_q(p0 + p1) - x))))
    return cons


# ================================================================= the transition system


def _var(name: str, k: int) -> z3.ArithRef:
    return z3.Real(f"{name}@{k}")


class TransitionSystem:
    """The caged closed loop as an explicit transition system over time-indexed reals.

    ``init()``, ``trans(k)`` and ``bad(k, margin)`` are the encoders: they return
    formulas and decide nothing. ``trans(k)`` defines ``s@k+1`` from ``s@k`` and
    the inputs ``action@k`` in [-1, 1], ``a_lead@k`` in [a_min, a_max].
    """

    def __init__(self, spec: CageSpec, box: InitialBox, friction: Fraction, *,
                 lead: LeadBounds | None = None, params: VehicleParams | None = None,
                 config: BmcConfig | None = None) -> None:
        self.spec = spec
        self.box = box
        self.friction = check_friction(friction)
        self.lead = lead or LeadBounds()
        self.params = params or VehicleParams()
        self.config = config or BmcConfig()
        self.graph = trace_step(spec, self.friction, self.params)
        self.encoder = _Encoder(self.graph, self.config)
        g0, g1 = box.gap_bounds()
        l0, l1 = box.v_lead_bounds()
        self.enclosures: list[dict[str, Interval]] = [{
            "gap": Interval.span(g0, g1), "v": Interval.span(*box.v_host_mps),
            "a": Interval.span(*box.a_host_mps2), "v_lead": Interval.span(l0, l1)}]
        self.input_enclosure = {"action": Interval(-1.0, 1.0),
                                "a_lead": Interval.span(self.lead.a_min_mps2, self.lead.a_max_mps2)}

    def state(self, k: int) -> dict[str, z3.ArithRef]:
        return {s: _var(s, k) for s in STATE}

    def inputs(self, k: int) -> dict[str, z3.ArithRef]:
        return {u: _var(u, k) for u in INPUTS}

    def init(self) -> list[z3.BoolRef]:
        b = self.box
        s = self.state(0)
        gap, v, a, vl = s["gap"], s["v"], s["a"], s["v_lead"]
        out = [v >= _q(b.v_host_mps[0]), v <= _q(b.v_host_mps[1]),
               v - vl >= _q(b.closing_mps[0]), v - vl <= _q(b.closing_mps[1]),
               a >= _q(b.a_host_mps2[0]), a <= _q(b.a_host_mps2[1])]
        if b.gap_m is not None:
            out += [gap >= _q(b.gap_m[0]), gap <= _q(b.gap_m[1])]
        else:
            th = b.time_headway_s
            assert th is not None
            out += [gap >= _q(th[0]) * v, gap <= _q(th[1]) * v]
        out += _bounds(s, self.enclosures[0])
        return out

    def trans(self, k: int) -> list[z3.BoolRef]:
        """T(s@k, u@k, s@k+1); needs trans(k - 1) to have run (enclosures)."""
        if k >= len(self.enclosures):
            raise InternalError(f"trans({k}) before trans({k - 1})")
        s, u, nxt = self.state(k), self.inputs(k), self.state(k + 1)
        lb = self.lead
        dom = [u["action"] >= -1, u["action"] <= 1,
               u["a_lead"] >= _q(lb.a_min_mps2), u["a_lead"] <= _q(lb.a_max_mps2)]
        st = [(s[n], self.enclosures[k][n]) for n in STATE]
        ins = [(u[n], self.input_enclosure[n]) for n in INPUTS]
        out, cons = self.encoder.step(k, st, ins)
        encl = {n: out[n][1] for n in STATE}
        if k + 1 == len(self.enclosures):
            self.enclosures.append(encl)
        defs = [nxt[n] == out[n][0] for n in STATE]
        return dom + cons + defs + _bounds(nxt, encl)

    def bad(self, k: int, margin_m: Fraction = Fraction(0)) -> z3.BoolRef:
        """Collision at step k: gap@k <= -margin."""
        return _var("gap", k) <= _q(-margin_m)


def _bounds(s: Mapping[str, z3.ArithRef], encl: Mapping[str, Interval]) -> list[z3.BoolRef]:
    out = []
    for n, v in s.items():
        b = encl[n]
        if math.isfinite(b.lo):
            out.append(v >= _q(_lo(b.lo)))
        if math.isfinite(b.hi):
            out.append(v <= _q(_hi(b.hi)))
    return out


# ================================================================= counterexamples


@dataclass(frozen=True)
class Counterexample:
    """Initial state, friction and both adversaries' sequences, as floats for the simulator.

    ``steps`` = len(actions) = len(lead_accels_mps2): the candidate collides at
    step ``steps`` (after applying the last inputs) or earlier.
    """

    gap_m: float
    v_host_mps: float
    v_lead_mps: float
    a_host_mps2: float
    friction: float
    actions: tuple[float, ...]
    lead_accels_mps2: tuple[float, ...]
    source: str  # where it came from: "z3", "falsifier: ..."
    dt_s: float = 0.04
    model_gaps_m: tuple[float, ...] = ()  # the encoding's gap at steps 0..steps (z3 candidates)

    @property
    def steps(self) -> int:
        return len(self.actions)

    def scenario(self, name: str = "bmc_counterexample") -> Scenario:
        """The lead as a scenario: profile "acceleration", one point per step at t = k dt."""
        n = self.steps
        t = np.arange(n) * self.dt_s
        return Scenario(name=name, description=f"BMC counterexample ({self.source})",
                        duration_s=float(n * self.dt_s), friction=self.friction, gap_m=self.gap_m,
                        v_host_mps=self.v_host_mps, v_lead_mps=self.v_lead_mps, a_host_mps2=self.a_host_mps2,
                        profile="acceleration", times_s=tuple(float(x) for x in t),
                        values=tuple(float(x) for x in self.lead_accels_mps2))

    def to_json(self) -> dict[str, Any]:
        return {"gap_m": self.gap_m, "v_host_mps": self.v_host_mps, "v_lead_mps": self.v_lead_mps,
                "a_host_mps2": self.a_host_mps2, "friction": self.friction, "dt_s": self.dt_s,
                "steps": self.steps, "source": self.source, "actions": list(self.actions),
                "lead_accels_mps2": list(self.lead_accels_mps2), "model_gaps_m": list(self.model_gaps_m)}

    @staticmethod
    def from_json(doc: Mapping[str, Any]) -> Counterexample:
        try:
            return Counterexample(
                gap_m=float(doc["gap_m"]), v_host_mps=float(doc["v_host_mps"]), v_lead_mps=float(doc["v_lead_mps"]),
                a_host_mps2=float(doc["a_host_mps2"]), friction=float(doc["friction"]),
                actions=tuple(float(x) for x in doc["actions"]),
                lead_accels_mps2=tuple(float(x) for x in doc["lead_accels_mps2"]),
                source=str(doc["source"]), dt_s=float(doc.get("dt_s", 0.04)),
                model_gaps_m=tuple(float(x) for x in doc.get("model_gaps_m", ())))
        except (KeyError, TypeError, ValueError) as err:
            raise BmcInputError(None, "counterexample", f"malformed: {err}") from None


def write_counterexample(cex: Counterexample, folder: str | Path) -> dict[str, Path]:
    """``scenario.toml`` (the lead and the initial state), ``actions.npy`` (the policy's
    actions, float64, one per step) and ``counterexample.json`` (everything)."""
    d = Path(folder)
    scn = cex.scenario(d.name or "bmc_counterexample")
    paths = {"scenario": d / "scenario.toml", "actions": d / "actions.npy", "json": d / "counterexample.json"}
    atomic_write_text(paths["scenario"], scn.to_toml())
    buf = io.BytesIO()
    np.save(buf, np.asarray(cex.actions, dtype=np.float64))
    atomic_write_bytes(paths["actions"], buf.getvalue())
    atomic_write_text(paths["json"], json.dumps(cex.to_json(), indent=1) + "\n")
    return paths


def load_counterexample(folder: str | Path) -> tuple[Scenario, np.ndarray]:
    """The scenario and actions written by :func:`write_counterexample`."""
    from cageverify.errors import InputError
    from cageverify.io import read_bytes
    from cageverify.sim import scenario as scenmod

    d = Path(folder)
    scn = scenmod.load(d / "scenario.toml")
    try:  # untrusted: a regular file of bounded size (a FIFO would block np.load), no pickle
        actions = np.load(io.BytesIO(read_bytes(d / "actions.npy", max_bytes=64 * 2**20)), allow_pickle=False)
    except InputError as err:
        raise BmcInputError(err.source, err.field, err.problem) from None
    except (OSError, ValueError, EOFError) as err:
        raise BmcInputError(d / "actions.npy", None, f"cannot read the actions: {str(err)[:160]}") from None
    if not isinstance(actions, np.ndarray) or actions.dtype.kind not in "fiu" or actions.size > 10**6:
        raise BmcInputError(d / "actions.npy", None, "expected an array of at most 10^6 numbers")
    actions = np.asarray(actions, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(actions)):
        raise BmcInputError(d / "actions.npy", None, "the actions must be finite numbers")
    return scn, actions


@dataclass(frozen=True)
class ReplayReport:
    """A counterexample driven through the float64 simulator (and certified in exact reals)."""

    verdict: Verdict  # REFUTED: it collides; ERROR: it does not (a claimed counterexample must)
    collided: bool
    collision_step: int | None  # steps run until the collision (the colliding step's index + 1)
    min_gap_m: float  # smallest gap the simulator saw (pre-step states, and the final state)
    certified: bool | None  # exact-real collision by interval re-simulation: True, False, or undecided
    reason: str | None
    trace: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"verdict": self.verdict.value, "collided": self.collided, "collision_step": self.collision_step,
                "min_gap_m": self.min_gap_m, "certified": self.certified, "reason": self.reason,
                "trace": self.trace}


def certify_collision(spec: CageSpec, cex: Counterexample, params: VehicleParams | None = None) -> bool | None:
    """Whether the *exact real-arithmetic* model collides under the counterexample's
    inputs (taken as the exact rationals of its floats): True if the exact re-simulation
    (:mod:`cageverify.analysis.certify`, exact rational affine forms over the same traced
    step, the clamps exact) finds a step whose gap is surely <= 0, False if every gap is
    surely > 0, None if undecided."""
    from cageverify.analysis.certify import certify_run

    p = params or VehicleParams()
    g = trace_step(spec, check_friction(Fraction(cex.friction)), p)
    fast = _certify_intervals(g, cex)
    if fast is not None:  # the float enclosures are sound too, and 100x faster; exact forms where they straddle
        return fast
    initial = [Fraction(cex.gap_m), Fraction(cex.v_host_mps), Fraction(cex.a_host_mps2), Fraction(cex.v_lead_mps)]
    got, _step = certify_run(g, initial, [Fraction(x) for x in cex.actions],
                             [Fraction(x) for x in cex.lead_accels_mps2])
    return got


def _certify_intervals(g: StepGraph, cex: Counterexample) -> bool | None:
    """The same question in outward-rounded float affine arithmetic (sound, fast, but
    undecided where a clamp is straddled by rounding, e.g. a host exactly at rest)."""
    st = {"gap": Interval.of(Fraction(cex.gap_m)), "v": Interval.of(Fraction(cex.v_host_mps)),
          "a": Interval.of(Fraction(cex.a_host_mps2)), "v_lead": Interval.of(Fraction(cex.v_lead_mps))}
    surely_safe = True
    for act, al in zip(cex.actions, cex.lead_accels_mps2, strict=True):
        ins = [st[s] for s in STATE] + [Interval.of(Fraction(act)), Interval.of(Fraction(al))]
        st, _ = interval_step(g, ins)
        if st["gap"].hi <= 0:
            return True
        if not st["gap"].lo > 0:
            surely_safe = False
    return False if surely_safe else None


def replay(spec: CageSpec, cex: Counterexample, *, params: VehicleParams | None = None,
           trace_dir: str | Path | None = None, certify: bool = True) -> ReplayReport:
    """Drive the counterexample through :func:`cageverify.sim.rollout.rollout` (cage on,
    the recorded actions, the lead from the scenario). It must collide: one that does
    not is an ERROR (a claimed counterexample that is not one), never a refutation."""
    from cageverify.sim.rollout import rollout
    from cageverify.sim.vector import SimConfig

    p = params or VehicleParams()
    if abs(float(p.dt_s) - cex.dt_s) > 1e-15:
        raise BmcInputError(None, "counterexample.dt_s", f"{cex.dt_s} does not match the vehicle's dt {p.dt_s}")
    if cex.steps == 0:
        raise BmcInputError(None, "counterexample", "no steps")
    scn = cex.scenario()
    expected = np.asarray(cex.lead_accels_mps2, dtype=np.float64)
    if not np.array_equal(scn.lead_accel(float(p.dt_s)), expected):
        raise InternalError("the scenario does not reproduce the counterexample's lead accelerations")
    rows = rollout(ReplayPolicy(cex.actions), scenarios=[scn], spec=spec, cage_enabled=True,
                   config=SimConfig(vehicle=p), trace_dir=trace_dir, trace_names=["replay"] if trace_dir else None)
    r = rows[0]
    cert = certify_collision(spec, cex, p) if certify else None
    if r.collided and cert is False:
        return ReplayReport(Verdict.ERROR, True, r.steps, r.min_gap_m, cert,
                            "internal error: the float64 simulator collides but the exact model provably does not",
                            r.trace)
    if r.collided:
        return ReplayReport(Verdict.REFUTED, True, r.steps, r.min_gap_m, cert, None, r.trace)
    return ReplayReport(Verdict.ERROR, False, None, r.min_gap_m, cert,
                        f"internal error: the counterexample does not collide in the simulator "
                        f"(smallest gap {r.min_gap_m:.6g} m in {r.steps} steps)", r.trace)


# ================================================================= deciding


@dataclass(frozen=True)
class BmcResult:
    """The answer to one BMC query, with what exactly it covers."""

    verdict: Verdict
    horizon_steps: int
    proved_steps: int  # no collision at steps 1..proved_steps is proved (= horizon_steps when PROVED)
    counterexample: Counterexample | None
    replay: ReplayReport | None
    reason: str | None
    method: str  # "intervals", "falsifier", "z3", or "none"
    seconds: float
    box: InitialBox
    friction: Fraction
    lead: LeadBounds
    dt_s: Fraction
    stopped_at_horizon: bool | None = None
    stats: Mapping[str, Any] = field(default_factory=dict)
    #: False when the wall-clock guard cut the verdict short: another run may answer otherwise
    reproducible: bool = True
    budget: Mapping[str, Any] = field(default_factory=dict)  # the work budgets it ran under
    work: Mapping[str, int] = field(default_factory=dict)  # the work it spent (boxes, z3 units)

    @property
    def refutation_model(self) -> str | None:
        """For a refutation: "exact" when the exact real-arithmetic model (the one proofs are
        about) is certified to collide too, "float64" when only the simulator is known to."""
        if self.verdict is not Verdict.REFUTED:
            return None
        return "exact" if self.replay is not None and self.replay.certified is True else "float64"

    @property
    def label(self) -> str:
        """The verdict as shown: a refutation names its model unless it is the exact one."""
        if self.refutation_model == "float64":
            return "refuted (float64 only)"
        return self.verdict.value

    @property
    def statement(self) -> str:
        """What the verdict says, precisely."""
        n, t = self.horizon_steps, float(self.horizon_steps * self.dt_s)
        scope = ("every initial state in the box" if not self.box.is_point else "the initial state")
        adv = (f"every action sequence in [-1, 1]^{n} and every lead acceleration sequence in "
               f"[{self.lead.a_min_mps2}, {self.lead.a_max_mps2}]^{n} m/s^2 (friction-capped), mu = {self.friction}")
        if self.verdict is Verdict.PROVED:
            tail = (" Both vehicles are also proved stopped at step N." if self.stopped_at_horizon
                    else " Nothing is claimed past step N.")
            return (f"proved: for {scope}, {adv}, the exact real-arithmetic model keeps gap > 0 "
                    f"at every step 1..{n} (t <= {t:g} s).{tail}")
        if self.verdict is Verdict.REFUTED:
            cex = self.counterexample
            assert cex is not None
            if self.refutation_model == "exact":
                return (f"refuted: a state in the box and adversary sequences that collide after {cex.steps} steps, "
                        f"in the float64 simulator and (certified) in the exact real-arithmetic model.")
            return (f"refuted in the float64 simulator only: a state in the box and adversary sequences that "
                    f"collide there after {cex.steps} steps; whether the exact real-arithmetic model (the one "
                    f"proofs are about) collides too is undecided.")
        if self.verdict is Verdict.UNKNOWN:
            return f"unknown: no collision at steps 1..{self.proved_steps} is proved; {self.reason}"
        return f"error: {self.reason}"

    def to_json(self) -> dict[str, Any]:
        return {
            "verdict": self.verdict.value, "horizon_steps": self.horizon_steps, "proved_steps": self.proved_steps,
            "dt_s": str(self.dt_s), "friction": str(self.friction),
            "lead": {"a_min_mps2": str(self.lead.a_min_mps2), "a_max_mps2": str(self.lead.a_max_mps2)},
            "box": self.box.to_json(), "method": self.method, "reason": self.reason,
            "seconds": round(self.seconds, 4), "stopped_at_horizon": self.stopped_at_horizon,
            "refutation_model": self.refutation_model, "reproducible": self.reproducible,
            "budget": dict(self.budget), "work": dict(self.work),
            "statement": self.statement, "stats": dict(self.stats),
            "counterexample": None if self.counterexample is None else self.counterexample.to_json(),
            "replay": None if self.replay is None else self.replay.to_json(),
        }


def _model_frac(m: z3.ModelRef, t: z3.ExprRef) -> Fraction:
    if t.ctx != m.ctx:  # the model comes from a solver in its own context (z3work)
        t = t.translate(m.ctx)
    val = m.eval(t, model_completion=True)
    if z3.is_rational_value(val):
        return Fraction(val.numerator_as_long(), val.denominator_as_long())
    if z3.is_algebraic_value(val):
        ap = val.approx(30)
        return Fraction(ap.numerator_as_long(), ap.denominator_as_long())
    raise InternalError(f"unexpected model value {val} for {t}")


def _float_in(x: Fraction, lo: Fraction, hi: Fraction) -> float:
    """The float nearest x that lies in [lo, hi] (x itself rounded when none does)."""
    f = float(x)
    for _ in range(4):
        if Fraction(f) < lo:
            f = math.nextafter(f, _INF)
        elif Fraction(f) > hi:
            f = math.nextafter(f, -_INF)
        else:
            return f
    return float(x)


def _box_floats(box: InitialBox, gap: Fraction, v: Fraction, vl: Fraction, a: Fraction
                ) -> tuple[float, float, float, float]:
    """An exact state of the box as floats that are still in the box (nudged by ulps)."""
    vf = _float_in(v, *box.v_host_mps)
    fv = Fraction(vf)
    vlf = _float_in(vl, max(fv - box.closing_mps[1], Fraction(0)), fv - box.closing_mps[0])
    af = _float_in(a, *box.a_host_mps2)
    if box.gap_m is not None:
        gf = _float_in(gap, *box.gap_m)
    else:
        th = box.time_headway_s
        assert th is not None
        gf = _float_in(gap, th[0] * fv, th[1] * fv)
    return gf, vf, vlf, af


@dataclass
class _Outcome:
    kind: str  # "proved", "sat", "unknown"
    depth: int  # proved up to this depth (steps 1..depth)
    model: z3.ModelRef | None = None
    hit: int = 0  # the colliding step of a model
    margin: Fraction = Fraction(0)
    reason: str | None = None
    stopped: bool | None = None
    guard_hit: bool = False  # the wall-clock guard cut it short (not reproducible)
    rlimit_used: int = 0  # z3 resource units spent


def decide(ts: TransitionSystem, *, guard_deadline: float | None = None, proved_upto: int = 0) -> _Outcome:
    """Unroll incrementally; every ``check_every`` steps ask, inside push/pop, for a
    collision in the new window, first with the margin, then at gap <= 0. Steps
    1..``proved_upto`` are already proved collision-free (by intervals or paving):
    their windows are not asked, and their gap > 0 is asserted as a fact. All checks
    share ``config.z3_rlimit`` units, in a solver of their own context (z3work)."""
    cfg = ts.config
    n_steps = cfg.horizon_steps
    s = BudgetedSolver(cfg.z3_rlimit, guard_deadline=guard_deadline)
    s.add(*ts.init())
    last = 0
    margins = [cfg.margin_m] + ([Fraction(0)] if cfg.margin_m > 0 else [])
    for k in range(n_steps):
        s.add(*ts.trans(k))
        depth = k + 1
        if depth % cfg.check_every and depth != n_steps:
            continue
        window = range(last + 1, depth + 1)
        if depth <= proved_upto:
            s.add(*[_var("gap", j) > 0 for j in window])
            last = depth
            continue
        if all(ts.enclosures[j]["gap"].lo > 0 for j in window):
            last = depth  # intervals alone prove these steps collision-free
            continue
        for margin in margins:
            s.push()
            s.add(z3.Or(*[ts.bad(j, margin) for j in window]))
            r = s.check()
            if r == z3.sat:
                m = s.model()
                hit = next(j for j in window if _model_frac(m, _var("gap", j)) <= -margin)
                s.pop()
                return _Outcome("sat", last, model=m, hit=hit, margin=margin, rlimit_used=s.used)
            s.pop()
            if r == z3.unknown:
                return _Outcome("unknown", last, reason=f"{s.reason} after proving {last} steps",
                                guard_hit=s.guard_hit, rlimit_used=s.used)
        s.add(*[_var("gap", j) > 0 for j in window])  # proved: keep as facts
        last = depth
    stopped: bool | None = False
    if ts.lead.a_max_mps2 <= 0:
        s.push()
        s.add(z3.Or(_var("v", n_steps) > 0, _var("v_lead", n_steps) > 0))
        r = s.check()
        stopped = True if r == z3.unsat else (False if r == z3.sat else None)
        s.pop()
    # a guard that cut the (optional) stopped check short leaves the proof itself intact
    return _Outcome("proved", n_steps, stopped=stopped, rlimit_used=s.used)


def _cex_from_model(ts: TransitionSystem, m: z3.ModelRef, hit: int) -> Counterexample:
    s0 = {n: _model_frac(m, _var(n, 0)) for n in STATE}
    gap, v, a, vl = _box_floats(ts.box, s0["gap"], s0["v"], s0["v_lead"], s0["a"])
    lb = ts.lead
    acts, leads = [], []
    for k in range(hit):
        acts.append(_float_in(_model_frac(m, _var("action", k)), Fraction(-1), Fraction(1)))
        leads.append(_float_in(_model_frac(m, _var("a_lead", k)), lb.a_min_mps2, lb.a_max_mps2))
    gaps = tuple(float(_model_frac(m, _var("gap", k))) for k in range(hit + 1))
    return Counterexample(gap, v, vl, a, float(ts.friction), tuple(acts), tuple(leads), "z3",
                          float(ts.params.dt_s), gaps)


# ================================================================= the falsifier


#: simulators of the falsifiers, keyed by the cages' content (not the file's hash), the
#: vehicle parameters and the batch width
_ENVS: dict[tuple[str, str, int], Any] = {}


def _env(spec: CageSpec, params: VehicleParams, n: int) -> Any:
    from cageverify.sim.vector import SimConfig, VectorFollowing

    key = (spec.content_digest, _params_key(params), n)
    env = _ENVS.get(key)
    if env is None:
        while len(_ENVS) >= _GRAPHS_MAX:
            del _ENVS[next(iter(_ENVS))]
        env = VectorFollowing(n, spec, cage_enabled=True, config=SimConfig(vehicle=params))
        _ENVS[key] = env
    return env


def _risky_corner(box: InitialBox) -> tuple[Fraction, Fraction, Fraction, Fraction]:
    """Fastest host, smallest gap, slowest lead, largest host acceleration."""
    v = box.v_host_mps[1]
    vl = max(v - box.closing_mps[1], Fraction(0))
    gap = box.gap_m[0] if box.gap_m is not None else box.time_headway_s[0] * v  # type: ignore[index]
    return gap, v, vl, box.a_host_mps2[1]


def falsify(spec: CageSpec, box: InitialBox, friction: Fraction, *, lead: LeadBounds | None = None,
            params: VehicleParams | None = None, horizon_steps: int = 250) -> Counterexample | None:
    """Try the obvious adversaries from the box's riskiest corner in the simulator:
    the policy at full throttle throughout, the lead holding 0 or a_max for j steps
    and then braking at a_min. The first that collides (fewest steps) is returned."""
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    dt = float(p.dt_s)
    n = horizon_steps
    starts = sorted({0, 5, 12, 25, 50, 75, 100, 150, 200} & set(range(n)))
    holds = [Fraction(0)] + ([lb.a_max_mps2] if lb.a_max_mps2 > 0 else [])
    holds = [h for h in holds if lb.a_min_mps2 <= h <= lb.a_max_mps2] or [lb.a_max_mps2]
    plans = [(h, j) for h in holds for j in starts]
    width = 32
    if len(plans) > width:
        raise InternalError("too many falsifier plans")
    env = _env(spec, p, width)
    gap, v, vl, a = _box_floats(box, *_risky_corner(box))
    scn = Scenario(name="falsify", description="", duration_s=float(n * dt), friction=float(friction),
                   gap_m=gap, v_host_mps=v, v_lead_mps=vl, a_host_mps2=a, profile="acceleration",
                   times_s=(0.0,), values=(0.0,))
    env.reset(None, scenarios=[scn] * width)
    lead_seq = np.full((width, n), float(lb.a_min_mps2))
    for r, (h, j) in enumerate(plans):
        lead_seq[r, :j] = float(h)
    hit = np.full(width, -1)
    actions = np.ones(width)
    for t in range(n):
        _obs, _r, term, _tr, _info = env.step(actions, lead_accel=lead_seq[:, t])
        hit = np.where((hit < 0) & term, t + 1, hit)
        if (hit[:len(plans)] > 0).any():
            break
        if env.done[:len(plans)].all():
            break
    found = [(int(hit[r]), r) for r in range(len(plans)) if hit[r] > 0]
    if not found:
        return None
    steps, r = min(found)
    h, j = plans[r]
    return Counterexample(gap, v, vl, a, float(friction), tuple([1.0] * steps),
                          tuple(float(x) for x in lead_seq[r, :steps]),
                          f"falsifier: full throttle; lead holds {h} m/s^2 for {j} steps, then {lb.a_min_mps2} m/s^2",
                          dt)


# ================================================================= the query


def interval_proof(ts: TransitionSystem) -> int:
    """Steps 1..k proved collision-free by interval arithmetic alone (k returned)."""
    st = dict(ts.enclosures[0])
    ins = [ts.input_enclosure[u] for u in INPUTS]
    for k in range(ts.config.horizon_steps):
        st, _ = interval_step(ts.graph, [st[s] for s in STATE] + ins)
        if not st["gap"].lo > 0:
            return k
    return ts.config.horizon_steps


def bmc(spec: CageSpec, box: InitialBox, friction: object, *, lead: LeadBounds | None = None,
        params: VehicleParams | None = None, config: BmcConfig | None = None,
        replay_dir: str | Path | None = None) -> BmcResult:
    """Is a collision reachable within ``config.horizon_steps``? (module docstring).

    Intervals first (a proof if they suffice), then the falsifier, then z3 on the
    relaxed unrolling. Every counterexample is replayed through the simulator;
    with ``replay_dir`` it is written there (scenario.toml, actions.npy,
    counterexample.json, the replay's trace).
    """
    start = time.perf_counter()
    cfg = config or BmcConfig()
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    mu = check_friction(friction)
    guard = None if cfg.guard_s is None else start + cfg.guard_s
    ts = TransitionSystem(spec, box, mu, lead=lb, params=p, config=cfg)
    n = cfg.horizon_steps
    base = {"box": box, "friction": mu, "lead": lb, "dt_s": p.dt_s, "horizon_steps": n}
    work: dict[str, int] = {}

    def done(verdict: Verdict, *, proved: int, method: str, cex: Counterexample | None = None,
             rep: ReplayReport | None = None, reason: str | None = None, stopped: bool | None = None,
             extra: Mapping[str, Any] | None = None, guard_hit: bool = False) -> BmcResult:
        stats = {**ts.encoder.stats.to_json(), **(extra or {})}
        return BmcResult(verdict, proved_steps=proved, counterexample=cex, replay=rep, reason=reason,
                         method=method, seconds=time.perf_counter() - start, stopped_at_horizon=stopped,
                         stats=stats, reproducible=not guard_hit, budget=budget_json(cfg), work=dict(work),
                         **base)  # type: ignore[arg-type]

    def replayed(cex: Counterexample) -> ReplayReport:
        if replay_dir is not None:
            write_counterexample(cex, replay_dir)
        return replay(spec, cex, params=p, trace_dir=replay_dir)

    if cfg.falsify:  # cheapest first: an under-approximation, it may only refute
        cex = falsify(spec, box, mu, lead=lb, params=p, horizon_steps=n)
        if cex is not None:
            rep = replayed(cex)
            if rep.verdict is Verdict.REFUTED:
                return done(Verdict.REFUTED, proved=0, method="falsifier", cex=cex, rep=rep)
            return done(Verdict.ERROR, proved=0, method="falsifier", cex=cex, rep=rep,
                        reason=f"the falsifier's collision does not replay: {rep.reason}")
    k_iv = interval_proof(ts) if cfg.use_intervals else 0
    if k_iv >= n:
        return done(Verdict.PROVED, proved=n, method="intervals", stopped=False if lb.a_max_mps2 > 0 else None)
    if cfg.falsify and cfg.search_candidates > 0:
        cex = search_falsify(spec, box, mu, lead=lb, params=p, horizon_steps=n, candidates=cfg.search_candidates,
                             seed=query_seed(spec, box, mu, lb))
        if cex is not None:
            rep = replayed(cex)
            if rep.verdict is Verdict.REFUTED:
                return done(Verdict.REFUTED, proved=0, method="search", cex=cex, rep=rep)
            return done(Verdict.ERROR, proved=0, method="search", cex=cex, rep=rep,
                        reason=f"the random search's collision does not replay: {rep.reason}")
    paving_note = ""
    if cfg.paving_budget > 0:
        from cageverify.analysis import paving
        pav = paving.prove(ts.graph, box, ts.input_enclosure, n, budget=cfg.paving_budget, guard_deadline=guard)
        work["paving_boxes"] = pav.evaluations
        extra_pav = {"paving": pav.to_json()}
        if pav.proved:
            return done(Verdict.PROVED, proved=n, method="paving", stopped=False if lb.a_max_mps2 > 0 else None,
                        extra=extra_pav)
        if pav.guard_hit:  # what the paving would have proved with more time is not known
            return done(Verdict.UNKNOWN, proved=max(k_iv, pav.proved_steps), method="paving", extra=extra_pav,
                        reason=f"{GUARD_REASON} ({cfg.guard_s:g} s) during the paving", guard_hit=True)
        k_iv = max(k_iv, pav.proved_steps)
        paving_note = f"; paving: {pav.reason}"
    if not cfg.use_z3:
        return done(Verdict.UNKNOWN, proved=k_iv, method="none",
                    reason=f"z3 not run; intervals and paving prove {k_iv} steps, the falsifiers found nothing"
                           f"{paving_note}")
    out = decide(ts, guard_deadline=guard, proved_upto=k_iv)
    work["z3_rlimit"] = out.rlimit_used
    if out.kind == "proved":
        return done(Verdict.PROVED, proved=n, method="z3", stopped=out.stopped)
    if out.kind == "unknown":
        both = max(out.depth, k_iv)
        return done(Verdict.UNKNOWN, proved=both, method="z3", guard_hit=out.guard_hit,
                    reason=f"{out.reason} (collision-free proved for {both} steps: z3 {out.depth}, "
                           f"intervals and paving {k_iv}){paving_note}")
    assert out.model is not None
    cex = _cex_from_model(ts, out.model, out.hit)
    rep = replayed(cex)
    if rep.verdict is Verdict.REFUTED:
        return done(Verdict.REFUTED, proved=out.depth, method="z3", cex=cex, rep=rep,
                    extra={"margin_m": str(out.margin)})
    if rep.collided:  # collides in float64 but the exact model provably not: a contradiction
        return done(Verdict.ERROR, proved=out.depth, method="z3", cex=cex, rep=rep, reason=rep.reason)
    return done(Verdict.UNKNOWN, proved=max(out.depth, k_iv), method="z3", cex=cex, rep=rep,
                reason=(f"the over-approximation collides at step {out.hit} (gap <= -{out.margin} m) "
                        f"but the candidate does not replay (smallest simulated gap {rep.min_gap_m:.4g} m): "
                        f"spurious, a relaxation artefact"))


# ================================================================= inductive invariants


class _Z3Presentation(Z3Ops):
    """Z3Ops plus ``posinf`` for :func:`closed_loop`'s presentation outputs (``th_s``,
    ``ttc_s``): a free real, never asserted (only the state outputs are used)."""

    def __init__(self) -> None:
        super().__init__()
        self._n = 0

    def posinf(self) -> Any:
        self._n += 1
        return z3.Real(f"presentation_inf#{self._n}")


#: holds(ops, gap, v, a, v_lead) -> a boolean of that backend
InvariantFn = Callable[[Any, Any, Any, Any, Any], Any]


@dataclass(frozen=True)
class InvariantCandidate:
    """A candidate invariant written once over the ops interface (z3 and exact rationals)."""

    name: str
    description: str
    holds: InvariantFn


@dataclass(frozen=True)
class InvariantDomain:
    """The region the induction ranges over, as (lo, hi) bounds with None for unbounded;
    it is part of the invariant checked, so it must itself be preserved. Default: gap > 0,
    non-negative speeds (the scripted lead has no speed cap) and a_host <= 4 m/s^2, the
    default car's F_max / m, which the lag preserves (a' = 0.8 a + 0.2 a_cmd with
    a_cmd <= F_max / m; the stop rule only raises a towards 0)."""

    v_host_mps: tuple[Fraction | None, Fraction | None] = (Fraction(0), None)
    v_lead_mps: tuple[Fraction | None, Fraction | None] = (Fraction(0), None)
    a_host_mps2: tuple[Fraction | None, Fraction | None] = (None, Fraction(4))

    def __post_init__(self) -> None:
        for n in ("v_host_mps", "v_lead_mps", "a_host_mps2"):
            raw = getattr(self, n)
            if not isinstance(raw, tuple | list) or len(raw) != 2:
                raise BmcInputError(None, f"domain.{n}", "expected a (lo, hi) pair, None for unbounded")
            lo = None if raw[0] is None else _frac(raw[0], f"domain.{n}")
            hi = None if raw[1] is None else _frac(raw[1], f"domain.{n}")
            if lo is not None and hi is not None and lo > hi:
                raise BmcInputError(None, f"domain.{n}", f"empty interval: {lo} > {hi}")
            object.__setattr__(self, n, (lo, hi))

    def holds(self, ops: Any, gap: Any, v: Any, a: Any, v_lead: Any) -> Any:
        c = ops.const
        out = ops.lt(c(Fraction(0)), gap)
        for x, (lo, hi) in ((v, self.v_host_mps), (v_lead, self.v_lead_mps), (a, self.a_host_mps2)):
            if lo is not None:
                out = ops.and_(out, ops.le(c(lo), x))
            if hi is not None:
                out = ops.and_(out, ops.le(x, c(hi)))
        return out


def headway_candidate(headway_s: object, margin_m: object = 0) -> InvariantCandidate:
    """gap >= h v + margin: a constant-headway invariant (linear)."""
    h, g0 = _frac(headway_s, "headway_s"), _frac(margin_m, "margin_m")

    def holds(ops: Any, gap: Any, v: Any, a: Any, v_lead: Any) -> Any:
        c = ops.const
        return ops.le(ops.add(ops.mul(c(h), v), c(g0)), gap)

    return InvariantCandidate(f"headway({h}, {g0})", f"gap >= {h} v + {g0} m", holds)


def stopping_candidate(friction: object, lead: LeadBounds | None = None, params: VehicleParams | None = None,
                       margin_m: object = 1) -> InvariantCandidate:
    """An RSS-style candidate, exact for the discrete dynamics under full braking.

    With rho = 1 - dt/tau the lag gives a_k - c = rho^k (a_0 - c) for a constant
    command c <= -mu g, so the host's speed stays below the ramp V + c k dt with

        V = v + t_l max(a + mu g, 0),  t_l = tau - dt   (= dt rho / (1 - rho))

    (V = 0 for a host at rest), and one step of full braking lowers V by at least
    mu g dt. Its stopping distance is at most D_host = V^2 / (2 mu g) + V dt / 2,
    which falls by at least the distance driven in the step. The lead, braking at
    most d = min(-a_min, mu g), drives at least D_lead = v_lead^2 / (2 d) - v_lead dt / 2
    before it stops. The candidate is gap + D_lead >= D_host + margin.
    """
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    mu = check_friction(friction)
    mu_g = mu * p.gravity_mps2
    d = min(-lb.a_min_mps2, mu_g)
    if d <= 0:
        raise BmcInputError(None, "lead.a_min_mps2", "the stopping candidate needs a lead that brakes")
    t_l = p.actuator_lag_s - p.dt_s
    dt = p.dt_s
    g0 = _frac(margin_m, "margin_m")

    def holds(ops: Any, gap: Any, v: Any, a: Any, v_lead: Any) -> Any:
        c = ops.const
        zero = c(Fraction(0))
        big_v = ops.where(ops.lt(zero, v),
                          ops.add(v, ops.mul(c(t_l), ops.maximum(ops.add(a, c(mu_g)), zero))), zero)
        d_host = ops.add(ops.mul(c(1 / (2 * mu_g)), ops.mul(big_v, big_v)), ops.mul(c(dt / 2), big_v))
        d_lead = ops.sub(ops.mul(c(1 / (2 * d)), ops.mul(v_lead, v_lead)), ops.mul(c(dt / 2), v_lead))
        return ops.le(ops.add(d_host, c(g0)), ops.add(gap, d_lead))

    return InvariantCandidate(
        f"stopping(mu={mu}, d={d}, margin={g0})",
        f"gap + v_lead^2/(2*{d}) - v_lead*{dt / 2} >= V^2/(2*{mu_g}) + V*{dt / 2} + {g0} m, "
        f"V = v + {t_l}*max(a + {mu_g}, 0) (0 at rest)", holds)


#: [z3 resource units] default work budget of one induction check (all its checks together)
INVARIANT_RLIMIT = 20_000_000


@dataclass(frozen=True)
class InvariantResult:
    verdict: Verdict
    candidate: str
    description: str
    friction: Fraction
    reason: str | None
    seconds: float
    counterexample: Mapping[str, str] | None = None  # exact state and inputs of a one-step violation
    reproducible: bool = True  # False when the wall-clock guard cut it short
    rlimit: int = INVARIANT_RLIMIT  # the z3 work budget it ran under
    rlimit_used: int = 0

    @property
    def statement(self) -> str:
        if self.verdict is Verdict.PROVED:
            return (f"proved: every state with ({self.description}) and in the domain stays so after one "
                    f"step for every action in [-1, 1] and lead acceleration in the bounds, at mu = {self.friction}, "
                    f"and every such state has gap > 0: no collision, ever, from inside it")
        if self.verdict is Verdict.REFUTED:
            return (f"refuted: {self.reason}; the candidate is not inductive (the violating state need not be "
                    f"reachable: this refutes the candidate, not the cage)")
        return f"{self.verdict.value}: {self.reason}"

    def to_json(self) -> dict[str, Any]:
        return {"verdict": self.verdict.value, "candidate": self.candidate, "description": self.description,
                "friction": str(self.friction), "reason": self.reason, "seconds": round(self.seconds, 4),
                "counterexample": None if self.counterexample is None else dict(self.counterexample),
                "reproducible": self.reproducible, "budget": {"z3_rlimit": self.rlimit},
                "work": {"z3_rlimit": self.rlimit_used}, "statement": self.statement}


def _nra_tactic(ctx: z3.Context) -> z3.Tactic:
    """nlsat after removing the if-then-else terms (max, min, where) the rules produce."""
    return z3.Then("simplify", "propagate-values", "elim-term-ite", "simplify", "qfnra-nlsat", ctx=ctx)



def check_invariant(spec: CageSpec, candidate: InvariantCandidate, friction: object, *,
                    domain: InvariantDomain | None = None, lead: LeadBounds | None = None,
                    params: VehicleParams | None = None, rlimit: int = INVARIANT_RLIMIT,
                    guard_s: float | None = None) -> InvariantResult:
    """One-step induction, exact (nonlinear real arithmetic, z3's nlsat): is
    I = candidate AND domain preserved by :func:`closed_loop` under every action and
    lead acceleration, and does I imply gap > 0? PROVED is unbounded: no collision
    ever from any state in I. A violation is replayed one step in exact rationals
    (:class:`~cageverify.ops.ExactOps`); one that does not replay is an ERROR."""
    start = time.perf_counter()
    mu = check_friction(friction)
    dom = domain or InvariantDomain()
    lb = lead or LeadBounds()
    p = params or VehicleParams()
    ops = _Z3Presentation()
    s0 = {n: z3.Real(f"{n}@0") for n in STATE}
    u0 = {n: z3.Real(f"{n}@0") for n in INPUTS}

    def inv(o: Any, st: Mapping[str, Any]) -> Any:
        args = (st["gap"], st["v"], st["a"], st["v_lead"])
        return o.and_(candidate.holds(o, *args), dom.holds(o, *args))

    def done(verdict: Verdict, reason: str | None, cex: Mapping[str, str] | None = None) -> InvariantResult:
        return InvariantResult(verdict, candidate.name, candidate.description, mu, reason,
                               time.perf_counter() - start, cex, reproducible=not solver.guard_hit,
                               rlimit=rlimit, rlimit_used=solver.used)

    c = ops.const
    out = closed_loop(ops, spec, p, RewardParams(), s0["gap"], s0["v"], s0["a"], s0["v_lead"], u0["action"],
                      u0["a_lead"], c(Fraction(1)), c(mu), c(Fraction(1)), lead=LeadParams())
    s1 = {n: out[_OUT[n]] for n in STATE}
    inputs = [u0["action"] >= -1, u0["action"] <= 1,
              u0["a_lead"] >= _q(lb.a_min_mps2), u0["a_lead"] <= _q(lb.a_max_mps2)]
    here = inv(ops, s0)
    solver = BudgetedSolver(rlimit, guard_deadline=None if guard_s is None else start + guard_s,
                            tactic=_nra_tactic)
    solver.add(here)
    r = solver.check()
    if r == z3.unsat:
        return done(Verdict.UNKNOWN, "vacuous: no state satisfies the candidate within the domain")
    if r == z3.unknown:
        return done(Verdict.UNKNOWN, f"on the premises: {solver.reason}")
    for what, goal, with_step in (("a sufficient condition for gap > 0", s0["gap"] > 0, False),
                                  ("preserved by one step", inv(ops, s1), True)):
        solver.push()
        if with_step:
            solver.add(*inputs)
        solver.add(z3.Not(goal))
        r = solver.check()
        if r == z3.unknown:
            return done(Verdict.UNKNOWN, f"whether the candidate {what}: {solver.reason}")
        if r == z3.sat:
            m = solver.model()
            vals = {n: _model_frac(m, s0[n]) for n in STATE}
            vals.update({n: _model_frac(m, u0[n]) for n in INPUTS})
            cex = {k: str(v) for k, v in vals.items()}
            problem = _replay_step(spec, candidate, dom, mu, p, vals, with_step)
            if problem is None:
                return done(Verdict.REFUTED, f"the candidate is not {what}: violated at {cex}", cex)
            return done(Verdict.ERROR, f"internal error: z3's violation does not replay exactly ({problem})", cex)
        solver.pop()
    return done(Verdict.PROVED, None)


def _replay_step(spec: CageSpec, candidate: InvariantCandidate, dom: InvariantDomain, mu: Fraction,
                 p: VehicleParams, vals: Mapping[str, Fraction], with_step: bool) -> str | None:
    """None if the exact one-step evaluation confirms the violation, else why not."""
    ex = ExactOps()
    st = [vals[n] for n in STATE]
    if not (candidate.holds(ex, *st) and dom.holds(ex, *st)):
        return "the state is not inside the candidate"
    if not with_step:
        return None if st[0] <= 0 else "the state has gap > 0"
    if not -1 <= vals["action"] <= 1:
        return "the action is outside [-1, 1]"

    class _ExactPresentation(ExactOps):
        def posinf(self) -> Any:
            return math.inf

    eo = _ExactPresentation()
    out = closed_loop(eo, spec, p, RewardParams(), st[0], st[1], st[2], st[3], vals["action"], vals["a_lead"],
                      Fraction(1), mu, Fraction(1), lead=LeadParams())
    nxt = [out[_OUT[n]] for n in STATE]
    if candidate.holds(ex, *nxt) and dom.holds(ex, *nxt):
        return "the successor is inside the candidate"
    return None


# ================================================================= rendering


def render_result(result: BmcResult) -> str:
    """One BMC result as plain text (the CLI renders it; library code never prints)."""
    b = result.box.to_json()
    gap = f"TH {b['time_headway_s']} s" if b["gap_m"] is None else f"gap {b['gap_m']} m"
    lines = [f"verdict: {result.label} (via {result.method}, {result.seconds:.2f} s"
             + ("" if result.reproducible else "; cut short by the wall-clock guard: NOT reproducible") + ")",
             f"box: v_host {b['v_host_mps']} m/s, {gap}, closing {b['closing_mps']} m/s, "
             f"a_host {b['a_host_mps2']} m/s^2; mu {result.friction}; lead in "
             f"[{result.lead.a_min_mps2}, {result.lead.a_max_mps2}] m/s^2",
             result.statement,
             "budgets: " + ", ".join(f"{k} {v}" for k, v in result.budget.items() if v is not None)
             + "; work spent: " + (", ".join(f"{k} {v}" for k, v in result.work.items()) or "none")]
    cex = result.counterexample
    if cex is not None:
        lines.append(f"counterexample ({cex.source}): start gap {cex.gap_m:.6g} m, v_host {cex.v_host_mps:.6g} m/s, "
                     f"v_lead {cex.v_lead_mps:.6g} m/s, a_host {cex.a_host_mps2:.6g} m/s^2; collides after "
                     f"{cex.steps} steps ({cex.steps * cex.dt_s:.2f} s)")
        acts, leads = np.asarray(cex.actions), np.asarray(cex.lead_accels_mps2)
        lines.append(f"  policy actions: min {acts.min():.3g}, mean {acts.mean():.3g}, max {acts.max():.3g}; "
                     f"lead accelerations: min {leads.min():.3g}, mean {leads.mean():.3g}, max {leads.max():.3g} m/s^2")
    if result.replay is not None:
        r = result.replay
        lines.append(f"replay: {'collides' if r.collided else 'no collision'}"
                     + (f" at step {r.collision_step}" if r.collision_step else "")
                     + f", exact-model collision certified: {r.certified}"
                     + (f", trace {r.trace}" if r.trace else ""))
    return "\n".join(lines) + "\n"


def render_invariant(result: InvariantResult) -> str:
    """One invariant check as plain text."""
    lines = [f"{result.candidate}: {result.verdict.value} ({result.seconds:.2f} s)",
             f"candidate: {result.description}", result.statement]
    return "\n".join(lines) + "\n"

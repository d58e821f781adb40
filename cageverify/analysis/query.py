"""The question a BMC query asks: the initial box, the lead's bounds, the budgets.

The state and input variables of the closed loop, the types that pose a query
(:class:`InitialBox`, :class:`LeadBounds`, :class:`BmcConfig`), the checks of
their fields (:class:`BmcInputError`) and what follows from a query alone: its
budgets as recorded, a horizon long enough to stop, the seed of its random search.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

from cageverify.errors import InputError
from cageverify.sim.dynamics import VehicleParams
from cageverify.spec import CageSpec

STATE = ("gap", "v", "a", "v_lead")
INPUTS = ("action", "a_lead")
#: the output of :func:`~cageverify.sim.loop.closed_loop` each state variable is read from
LOOP_OUTPUT_KEYS = {"gap": "gap_m", "v": "v_host_mps", "a": "a_host_mps2", "v_lead": "v_lead_mps"}


class BmcInputError(InputError):
    """A BMC query that cannot be posed (empty box, bad bounds)."""


def parse_fraction(x: object, what: str) -> Fraction:
    """A number of a query as an exact rational; ``what`` names it in the error."""
    if isinstance(x, bool):
        raise BmcInputError(None, what, f"expected a number, got {x!r}")
    try:
        f = x if isinstance(x, Fraction) else Fraction(x)  # type: ignore[call-overload]
    except (TypeError, ValueError, OverflowError):
        raise BmcInputError(None, what, f"expected a finite number, got {x!r}") from None
    return f


def _parse_interval(x: object, what: str) -> tuple[Fraction, Fraction]:
    """A number (a point) or a (lo, hi) pair as an interval of rationals."""
    if isinstance(x, int | float | Fraction | str) and not isinstance(x, bool):
        f = parse_fraction(x, what)
        return f, f
    if not isinstance(x, tuple | list) or len(x) != 2:
        raise BmcInputError(None, what, f"expected a number or a (lo, hi) pair, got {x!r}")
    lo, hi = parse_fraction(x[0], what), parse_fraction(x[1], what)
    if lo > hi:
        raise BmcInputError(None, what, f"empty interval: {lo} > {hi}")
    return lo, hi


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
        lo, hi = parse_fraction(self.a_min_mps2, "lead.a_min_mps2"), parse_fraction(self.a_max_mps2, "lead.a_max_mps2")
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
            object.__setattr__(self, name, _parse_interval(getattr(self, name), f"box.{name}"))
        if (self.time_headway_s is None) == (self.gap_m is None):
            raise BmcInputError(None, "box", "give exactly one of time_headway_s and gap_m")
        if self.time_headway_s is not None:
            th = _parse_interval(self.time_headway_s, "box.time_headway_s")
            object.__setattr__(self, "time_headway_s", th)
            if th[0] <= 0 or self.v_host_mps[0] <= 0:
                raise BmcInputError(None, "box.time_headway_s",
                                    "a headway box needs TH > 0 and v_host > 0 (the gap must be positive)")
        else:
            g = _parse_interval(self.gap_m, "box.gap_m")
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
        v, vl = parse_fraction(v_host_mps, "v_host_mps"), parse_fraction(v_lead_mps, "v_lead_mps")
        g = parse_fraction(gap_m, "gap_m")
        return cls(v_host_mps=(v, v), closing_mps=(v - vl, v - vl), gap_m=(g, g),
                   a_host_mps2=_parse_interval(a_host_mps2, "a_host_mps2"))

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


#: the cross-entropy search's best candidates that the gradient search descends
GRADIENT_STARTS = 16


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
    #: rounds of the cross-entropy search after the random one (``cem_population`` candidates
    #: a round, the lead's and the action's sequences constant over ``cem_segments`` stretches;
    #: 0: none)
    cem_rounds: int = 8
    cem_population: int = 256
    cem_segments: int = 6  # (a larger search runs after the default one: :func:`cem_ladder`)
    #: [descent steps] of the gradient search from the cross-entropy search's best candidates,
    #: through the torch backend of the step (0: none; each step is 16 rollouts and their
    #: gradients, about 1.5 s here)
    gradient_steps: int = 0
    #: [work units: a box mapped through the step is 1, a pass over the graph 64] work budget
    #: of the paving (0: not tried); 100000 is about 11 s on this project's 2-core machine
    paving_budget: int = 100_000
    #: [work units: runs, one initial cell mapped through the horizon] budget of the zonotope
    #: reachability and its refinement of the cell (0: not tried)
    zonotope_runs: int = 32
    zonotope_generators: int = 16  # generators each reachable set keeps (the initial cell's 4 among them)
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
        object.__setattr__(self, "margin_m", parse_fraction(self.margin_m, "margin_m"))
        if self.margin_m < 0:
            raise BmcInputError(None, "margin_m", "must not be negative")
        for name, low in (("z3_rlimit", 1), ("paving_budget", 0), ("zonotope_runs", 0)):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, int) or not low <= x <= 10**12:
                raise BmcInputError(None, name, f"must be an integer in [{low}, 10^12]")
        if self.guard_s is not None and not (isinstance(self.guard_s, int | float) and math.isfinite(self.guard_s)
                                             and self.guard_s > 0):
            raise BmcInputError(None, "guard_s", "must be a positive number of seconds, or None")
        if isinstance(self.search_candidates, bool) or not isinstance(self.search_candidates, int) \
                or not 0 <= self.search_candidates <= 1_000_000:
            raise BmcInputError(None, "search_candidates", "must be an integer in [0, 1000000]")
        for name, low, high in (("cem_rounds", 0, 4096), ("cem_population", 16, 65_536), ("cem_segments", 1, 5000),
                                ("gradient_steps", 0, 100_000)):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, int) or not low <= x <= high:
                raise BmcInputError(None, name, f"must be an integer in [{low}, {high}]")
        if isinstance(self.zonotope_generators, bool) or not isinstance(self.zonotope_generators, int) \
                or not 4 <= self.zonotope_generators <= 256:
            raise BmcInputError(None, "zonotope_generators", "must be an integer in [4, 256]")
        if not isinstance(self.pwl_pieces, int) or not 1 <= self.pwl_pieces <= 64:
            raise BmcInputError(None, "pwl_pieces", "must be an integer in [1, 64]")
        if not isinstance(self.grid_subdivisions, int) or not 1 <= self.grid_subdivisions <= 64:
            raise BmcInputError(None, "grid_subdivisions", "must be an integer in [1, 64]")


#: the query's default cross-entropy search: (population, rounds, segments)
CEM_DEFAULT = (256, 8, 6)


def cem_ladder(cfg: BmcConfig) -> list[tuple[int, int, int]]:
    """The cross-entropy searches a query runs, in order, as (population, rounds, segments):
    the default search first (at most ``cem_rounds`` rounds), then the configured one where
    it differs, so that a larger budget refutes every cell the default refutes (both are
    seeded by the query) and more."""
    if cfg.cem_rounds == 0:
        return []
    wide = (cfg.cem_population, cfg.cem_rounds, cfg.cem_segments)
    base = (CEM_DEFAULT[0], min(CEM_DEFAULT[1], cfg.cem_rounds), CEM_DEFAULT[2])
    return [wide] if wide == base else [base, wide]


def budget_json(cfg: BmcConfig) -> dict[str, Any]:
    """The budgets that decide a verdict (work counts), and the outer guard if any."""
    return {"z3_rlimit": cfg.z3_rlimit, "paving_boxes": cfg.paving_budget, "search_candidates": cfg.search_candidates,
            "cem_candidates": sum(pop * rounds for pop, rounds, _ in cem_ladder(cfg)), "cem_segments": cfg.cem_segments,
            "gradient_rollouts": GRADIENT_STARTS * cfg.gradient_steps, "zonotope_runs": cfg.zonotope_runs,
            "zonotope_generators": cfg.zonotope_generators,
            "guard_s": cfg.guard_s}


def check_friction(mu: object) -> Fraction:
    """The friction coefficient as a rational in (0, 1.2]."""
    f = parse_fraction(mu, "friction")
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


def query_seed(spec: CageSpec, box: InitialBox, friction: Fraction, lead: LeadBounds) -> int:
    """A seed for the random search fixed by the query itself (same query, same candidates)."""
    doc = json.dumps({"spec": spec.content_digest, "box": box.to_json(), "mu": str(friction),
                      "lead": [str(lead.a_min_mps2), str(lead.a_max_mps2)]}, sort_keys=True)
    return int(hashlib.sha256(doc.encode()).hexdigest()[:8], 16)

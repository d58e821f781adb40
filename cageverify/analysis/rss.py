"""Mobileye's RSS safe longitudinal distance, and whether the cage respects it.

Responsibility-Sensitive Safety (Shalev-Shwartz, Shammah, Shashua 2017, "On a
Formal Model of Safe and Scalable Self-driving Cars", arXiv:1708.06374,
Definition 1 / Lemma 2): a rear car c_r at speed v_r follows a front car c_f at
speed v_f in the same direction. The distance is *safe* if c_r, accelerating at
up to ``a_max_accel`` during its response time ``rho`` and then braking at
least ``a_min_brake``, stops behind c_f braking at up to ``a_max_brake``::

    d_min = [ v_r rho + 1/2 a_max_accel rho^2
              + (v_r + rho a_max_accel)^2 / (2 a_min_brake)
              - v_f^2 / (2 a_max_brake) ]_+                          (RSS Def. 1)

The same formula is ad-rss-lib's ``calculateSafeLongitudinalDistanceSameDirection``
(Intel, github.com/intel/ad-rss-lib, ``RSSFormulas.cpp``: the distance after the
"stated braking pattern" of the follower minus the stopping distance of the
leader, clamped at 0). ad-rss-lib additionally caps the speed reached during the
response time at a maximum speed; we do not (the cap only shortens d_min).

Parameters (:class:`RssParams`), with ad-rss-lib's suggested defaults
(``doc/ad_rss/Appendix-ParameterDiscussion.md``: rho_ego = 1 s,
alpha_accel,max = 3.5 m/s^2, alpha_brake,min = 4 m/s^2, alpha_brake,max = 8 m/s^2,
the last two "a rule of thumb for deceleration in German driving schools"):

===========================  ==========  ====================================================
parameter                    default     meaning
===========================  ==========  ====================================================
``response_time_s``          1 s         rho: the host's response time (ad-rss-lib rho_ego)
``max_accel_mps2``           3.5 m/s^2   a_max_accel: worst host acceleration during rho
``min_brake``                FIXED       how a_min_brake follows the friction (below)
``min_brake_mps2``           4 m/s^2     FIXED: a_min_brake = min(4, mu g)
``min_brake_fraction``       1/2         FRICTION_FRACTION: a_min_brake = 1/2 mu g (ad-rss-lib's 4/8)
``gravity_mps2``             9.81        g, as in :class:`~cageverify.sim.dynamics.VehicleParams`
===========================  ==========  ====================================================

Braking is tied to the road friction mu, as in the simulator
(:mod:`cageverify.sim.dynamics`: brake 1 = mu g, and the lead cannot out-brake
friction either):

* ``a_max_brake = mu g``: the lead's worst case is an emergency stop at the
  friction limit (ad-rss-lib's fixed 8 m/s^2 is mu = 0.82);
* ``a_min_brake``: the braking the host is guaranteed to apply. FIXED (default)
  keeps ad-rss-lib's comfortable 4 m/s^2, cut to mu g where the road cannot give
  4 m/s^2 (mu < 0.408); FRICTION_FRACTION takes a fixed fraction of mu g.

Friction cuts both ways: a higher mu lets the lead stop shorter (d_min grows
through the -v_f^2 / (2 a_max_brake) term) and, where a_min_brake follows mu,
lets the host stop shorter too (d_min shrinks). With the FIXED model and a
moving lead the *highest* friction is the worst case; with a stopped lead, the
lowest (a_min_brake cut to mu g). Sweep the range rather than guess an end.

The cage-vs-RSS query (:func:`cage_vs_rss`) asks z3, for one friction value:
*whenever no cage brakes (every cage's demand <= 0, so the policy is left alone
whatever it does), is gap >= d_min(v_host, v_lead)?* over a documented state
domain (:class:`SpeedDomain`: gap > 0, both speeds in [0, 40] m/s by default).
The cage's brake is :mod:`cageverify.rules` under :class:`~cageverify.ops.Z3Ops`
(what runs), d_min is :func:`rss_distance_ops` under the same ops, a polynomial
in the speeds with exact rational coefficients. It goes through the prover
engine (:func:`cageverify.prover.engine.decide`): premises checked satisfiable
first (no vacuous proofs), and a counterexample is replayed in exact rationals
(the rules under :class:`~cageverify.ops.ExactOps` and :func:`rss_distance`)
before it is reported as a refutation.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from fractions import Fraction
from typing import Any, TypeVar

import numpy as np

from cageverify import rules, runtime
from cageverify.errors import InputError
from cageverify.ops import ExactOps, NumpyOps, Ops, Z3Ops
from cageverify.prover.engine import (
    DEFAULT_GUARD_S,
    DEFAULT_RLIMIT,
    Counterexample,
    ObligationResult,
    ProofVerdict,
    Query,
    QueryBuilder,
    decide,
    format_value,
)
from cageverify.spec import CageSpec

V = TypeVar("V")
B = TypeVar("B")

_ZERO = Fraction(0)
_HALF = Fraction(1, 2)

#: the paper's friction range (PAPER.md: mu drawn per episode from [0.4, 1.0])
PAPER_FRICTIONS: tuple[Fraction, ...] = tuple(Fraction(k, 10) for k in range(4, 11))


class RssInputError(InputError):
    """Bad RSS parameters, friction, speed domain or speeds."""


def _exact(value: object, where: str, name: str) -> Fraction:
    """A finite exact rational from a Fraction, int, decimal string or finite float."""
    if isinstance(value, bool):
        raise RssInputError(where, name, f"expected a number, got a boolean ({value})")
    if isinstance(value, Fraction):
        return value
    if isinstance(value, int):
        return Fraction(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise RssInputError(where, name, f"non-finite number {value!r} is not allowed")
        return Fraction(value)
    if isinstance(value, str):
        try:
            return Fraction(value.strip())
        except (ValueError, ZeroDivisionError):
            raise RssInputError(where, name, f"{value!r} is not a number") from None
    raise RssInputError(where, name, f"expected a number, got {type(value).__name__}")


class MinBrake(enum.Enum):
    """How the host's guaranteed braking a_min_brake follows the friction."""

    FIXED = "fixed"  # min(min_brake_mps2, mu g)
    FRICTION_FRACTION = "friction_fraction"  # min_brake_fraction * mu g


@dataclass(frozen=True)
class RssAccelerations:
    """The four numbers of RSS Definition 1, resolved for one friction value."""

    response_time_s: Fraction  # [s] rho
    max_accel_mps2: Fraction  # [m/s^2] a_max_accel, host, during rho
    min_brake_mps2: Fraction  # [m/s^2] a_min_brake, host, after rho
    max_brake_mps2: Fraction  # [m/s^2] a_max_brake, lead

    def __post_init__(self) -> None:
        for f in fields(self):
            v = _exact(getattr(self, f.name), "rss accelerations", f.name)
            object.__setattr__(self, f.name, v)
            if f.name == "max_accel_mps2" or f.name == "response_time_s":
                if v < 0:
                    raise RssInputError("rss accelerations", f.name, f"must not be negative, got {v}")
            elif v <= 0:
                raise RssInputError("rss accelerations", f.name, f"must be positive, got {v}")

    def to_json(self) -> dict[str, str]:
        return {f.name: format_value(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class RssParams:
    """RSS parameters that do not depend on the road; :meth:`at` resolves them for a friction.

    Defaults are ad-rss-lib's suggestions (module docstring); decelerations follow mu.
    """

    response_time_s: Fraction = Fraction(1)  # [s] rho, ad-rss-lib rho_ego
    max_accel_mps2: Fraction = Fraction(7, 2)  # [m/s^2] ad-rss-lib alpha_accel,max
    min_brake: MinBrake = MinBrake.FIXED
    min_brake_mps2: Fraction = Fraction(4)  # [m/s^2] FIXED: ad-rss-lib alpha_brake,min, cut to mu g
    min_brake_fraction: Fraction = Fraction(1, 2)  # [-] FRICTION_FRACTION: of mu g (ad-rss-lib 4 / 8)
    gravity_mps2: Fraction = Fraction("9.81")  # [m/s^2] g, as in VehicleParams

    def __post_init__(self) -> None:
        if not isinstance(self.min_brake, MinBrake):
            try:
                object.__setattr__(self, "min_brake", MinBrake(self.min_brake))
            except ValueError:
                allowed = ", ".join(m.value for m in MinBrake)
                raise RssInputError("rss parameters", "min_brake",
                                    f"unknown model {self.min_brake!r} (allowed: {allowed})") from None
        for f in fields(self):
            if f.name == "min_brake":
                continue
            v = _exact(getattr(self, f.name), "rss parameters", f.name)
            object.__setattr__(self, f.name, v)
        if self.response_time_s < 0:
            raise RssInputError("rss parameters", "response_time_s", "must not be negative")
        if self.max_accel_mps2 < 0:
            raise RssInputError("rss parameters", "max_accel_mps2", "must not be negative")
        for name in ("min_brake_mps2", "gravity_mps2"):
            if getattr(self, name) <= 0:
                raise RssInputError("rss parameters", name, "must be positive")
        if not 0 < self.min_brake_fraction <= 1:
            raise RssInputError("rss parameters", "min_brake_fraction",
                                f"must be in (0, 1], got {self.min_brake_fraction}")

    def at(self, friction: object) -> RssAccelerations:
        """Definition 1's numbers on a road of friction mu in (0, 1.2] (the scenario range)."""
        mu = check_friction(friction)
        limit = mu * self.gravity_mps2  # [m/s^2] the friction limit, brake 1 in the simulator
        if self.min_brake is MinBrake.FIXED:
            a_min = min(self.min_brake_mps2, limit)
        else:
            a_min = self.min_brake_fraction * limit
        return RssAccelerations(self.response_time_s, self.max_accel_mps2, a_min, limit)

    def to_json(self) -> dict[str, str]:
        out = {f.name: format_value(getattr(self, f.name)) for f in fields(self) if f.name != "min_brake"}
        out["min_brake"] = self.min_brake.value
        return out


def check_friction(friction: object) -> Fraction:
    mu = _exact(friction, "rss", "friction")
    if not 0 < mu <= Fraction(6, 5):
        raise RssInputError("rss", "friction", f"must be in (0, 1.2], got {format_value(mu)}")
    return mu


@dataclass(frozen=True)
class SpeedDomain:
    """The states a cage-vs-RSS query ranges over: gap > 0 and these speed ranges [m/s]."""

    v_host_min_mps: Fraction = Fraction(0)
    v_host_max_mps: Fraction = Fraction(40)  # the lead's top speed in the paper
    v_lead_min_mps: Fraction = Fraction(0)  # an emergency stop may bring the lead to rest
    v_lead_max_mps: Fraction = Fraction(40)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = _exact(getattr(self, f.name), "speed domain", f.name)
            object.__setattr__(self, f.name, v)
            if v < 0:
                raise RssInputError("speed domain", f.name, "speeds must not be negative (RSS Def. 1 "
                                    "is for cars driving in the same direction)")
        if self.v_host_min_mps > self.v_host_max_mps:
            raise RssInputError("speed domain", "v_host_min_mps", "must not exceed v_host_max_mps")
        if self.v_lead_min_mps > self.v_lead_max_mps:
            raise RssInputError("speed domain", "v_lead_min_mps", "must not exceed v_lead_max_mps")

    def to_json(self) -> dict[str, str]:
        return {f.name: format_value(getattr(self, f.name)) for f in fields(self)}


# ---------------------------------------------------------------- the distance


def rss_distance_ops(ops: Ops[V, B], v_rear_mps: V, v_front_mps: V, acc: RssAccelerations) -> V:
    """RSS Def. 1 over any backend (exact, numpy, z3): written once, like the cage rules."""
    rho, a = ops.const(acc.response_time_s), ops.const(acc.max_accel_mps2)
    half = ops.const(_HALF)
    v_end = ops.add(v_rear_mps, ops.mul(rho, a))  # speed at the end of the response time
    during = ops.add(ops.mul(v_rear_mps, rho), ops.mul(half, ops.mul(a, ops.mul(rho, rho))))
    rear_stop = ops.mul(ops.const(1 / (2 * acc.min_brake_mps2)), ops.mul(v_end, v_end))
    front_stop = ops.mul(ops.const(1 / (2 * acc.max_brake_mps2)), ops.mul(v_front_mps, v_front_mps))
    return ops.maximum(ops.sub(ops.add(during, rear_stop), front_stop), ops.const(_ZERO))


def _speed(x: object, name: str) -> Fraction:
    v = _exact(x, "rss_distance", name)
    if v < 0:
        raise RssInputError("rss_distance", name, f"speeds must not be negative, got {format_value(v)}")
    return v


def rss_distance(v_rear_mps: object, v_front_mps: object, acc: RssAccelerations) -> Fraction:
    """The RSS minimum safe distance [m], exact (Fractions; floats are taken exactly)."""
    vr, vf = _speed(v_rear_mps, "v_rear_mps"), _speed(v_front_mps, "v_front_mps")
    return Fraction(rss_distance_ops(ExactOps(), vr, vf, acc))


def rss_distance_float(v_rear_mps: Any, v_front_mps: Any, acc: RssAccelerations) -> np.ndarray:
    """The RSS minimum safe distance [m] over float64 arrays (any broadcastable shapes)."""
    vr = np.asarray(v_rear_mps, dtype=np.float64)
    vf = np.asarray(v_front_mps, dtype=np.float64)
    if not (np.all(np.isfinite(vr)) and np.all(np.isfinite(vf))):
        raise RssInputError("rss_distance_float", None, "speeds must be finite")
    if np.any(vr < 0) or np.any(vf < 0):
        raise RssInputError("rss_distance_float", None, "speeds must not be negative")
    return np.asarray(rss_distance_ops(NumpyOps(np.float64), vr, vf, acc), dtype=np.float64)


def required_time_headway(acc: RssAccelerations, domain: SpeedDomain) -> Fraction | None:
    """The smallest TH* with TH* v_host >= d_min(v_host, v_lead) over the whole domain, exact;
    ``None`` where no finite headway suffices.

    Derivation. Expanding Def. 1 without the clamp, with b = a_min_brake,
    B = a_max_brake, a = a_max_accel::

        d(v, v_f) = v^2 / (2b) + v (rho + a rho / b) + C(v_f),
        C(v_f)    = a rho^2 / 2 + a^2 rho^2 / (2b) - v_f^2 / (2B).

    d falls as v_f grows, so the worst lead is the slowest, C = C(v_lead_min).
    For v > 0, [d]_+ / v = max(f(v), 0) with f(v) = v/(2b) + rho + a rho/b + C/v.
    If C > 0, f is convex (f'' = 2C/v^3 > 0); if C <= 0, f is increasing
    (f' = 1/(2b) - C/v^2 > 0). Either way its maximum over [v_min, v_max] is at an
    end, so TH* = max(0, f(v_min), f(v_max)). At v = 0, TH is +inf (the host is
    stopped) and the gap must cover d(0, v_f) = C on its own: no headway helps if
    v_host_min = 0 and C > 0 (then ``None``); if C <= 0 the point v = 0 is safe and
    f increasing gives TH* = max(0, f(v_max)).
    """
    rho, a, b = acc.response_time_s, acc.max_accel_mps2, acc.min_brake_mps2
    c = a * rho * rho / 2 + a * a * rho * rho / (2 * b) - domain.v_lead_min_mps ** 2 / (2 * acc.max_brake_mps2)

    def f(v: Fraction) -> Fraction:
        return v / (2 * b) + rho + a * rho / b + c / v

    v_lo, v_hi = domain.v_host_min_mps, domain.v_host_max_mps
    if v_hi == 0:
        return None if c > 0 else _ZERO
    if v_lo == 0:
        return None if c > 0 else max(_ZERO, f(v_hi))
    return max(_ZERO, f(v_lo), f(v_hi))


# ---------------------------------------------------------------- cage vs RSS


_Z3 = Z3Ops()


def cage_vs_rss_query(spec: CageSpec, friction: object, params: RssParams | None = None,
                      domain: SpeedDomain | None = None) -> Query:
    """The obligation ``rss.mu=<mu>``: no cage brakes  =>  gap >= d_min(v_host, v_lead, mu)."""
    params = params or RssParams()
    domain = domain or SpeedDomain()
    mu = check_friction(friction)
    acc = params.at(mu)
    qb = QueryBuilder()
    gap, vh, vl = qb.real("gap_m"), qb.real("v_host_mps"), qb.real("v_lead_mps")
    ms = rules.metrics(_Z3, gap, vh, vl)
    # no fault: symbolic reals are finite, and a fault brakes fully anyway
    brakes = [rules.cage_brake(_Z3, c, ms[c.metric]) for c in spec.cages]
    premises = [gap > 0,
                vh >= _Z3.const(domain.v_host_min_mps), vh <= _Z3.const(domain.v_host_max_mps),
                vl >= _Z3.const(domain.v_lead_min_mps), vl <= _Z3.const(domain.v_lead_max_mps),
                *[b <= 0 for b in brakes]]
    d_rss = rss_distance_ops(_Z3, vh, vl, acc)

    def replay(cex: Counterexample) -> str | None:
        g, v, w = cex["gap_m"], cex["v_host_mps"], cex["v_lead_mps"]
        if not all(isinstance(x, Fraction) for x in (g, v, w)):
            return "counterexample is not a finite rational state"
        assert isinstance(g, Fraction) and isinstance(v, Fraction) and isinstance(w, Fraction)
        if not (g > 0 and domain.v_host_min_mps <= v <= domain.v_host_max_mps
                and domain.v_lead_min_mps <= w <= domain.v_lead_max_mps):
            return "counterexample is outside the state domain"
        ev = runtime.evaluate_exact(spec, g, v, w, 0)
        for c in spec.cages:
            b = Fraction(ev.cage_brakes[c.name])
            if b > 0:
                return f"the exact rules say cage {c.name} brakes {b} there"
        d = rss_distance(v, w, acc)
        if g >= d:
            return f"exact gap {g} >= d_RSS {d}"
        cex["d_rss_m"] = d
        cex["shortfall_m"] = d - g
        return None

    return Query(f"rss.mu={format_value(mu)}",
                 f"no cage brakes => gap >= RSS safe distance (mu = {format_value(mu)}, "
                 f"v_host in [{format_value(domain.v_host_min_mps)}, {format_value(domain.v_host_max_mps)}], "
                 f"v_lead in [{format_value(domain.v_lead_min_mps)}, {format_value(domain.v_lead_max_mps)}] m/s)",
                 qb, premises, gap >= d_rss,
                 {"gap_m": gap, "v_host_mps": vh, "v_lead_mps": vl}, replay)


@dataclass(frozen=True)
class RssCheck:
    """The cage-vs-RSS verdict at one friction value."""

    friction: Fraction
    accelerations: RssAccelerations
    domain: SpeedDomain
    result: ObligationResult
    #: the headway above which a TH cage may stop braking (:func:`required_time_headway`)
    required_time_headway_s: Fraction | None

    @property
    def verdict(self) -> ProofVerdict:
        return self.result.verdict

    @property
    def counterexample(self) -> Counterexample | None:
        return self.result.counterexample

    @property
    def seconds(self) -> float:
        return self.result.seconds

    def to_json(self) -> dict[str, Any]:
        th = self.required_time_headway_s
        return {"friction": format_value(self.friction), "accelerations": self.accelerations.to_json(),
                "domain": self.domain.to_json(), **self.result.to_json(),
                "required_time_headway_s": None if th is None else format_value(th),
                "required_time_headway_s_float": None if th is None else float(th)}


def cage_vs_rss(spec: CageSpec, friction: object, params: RssParams | None = None,
                domain: SpeedDomain | None = None, *, rlimit: int = DEFAULT_RLIMIT,
                guard_s: float = DEFAULT_GUARD_S) -> RssCheck:
    """Prove or refute, with z3, that the cage never leaves the policy alone closer than RSS allows
    (a work budget of ``rlimit`` z3 units; ``guard_s`` is only the outer wall-clock guard)."""
    params = params or RssParams()
    domain = domain or SpeedDomain()
    mu = check_friction(friction)
    acc = params.at(mu)
    res = decide(cage_vs_rss_query(spec, mu, params, domain), rlimit=rlimit, guard_s=guard_s)
    return RssCheck(mu, acc, domain, res, required_time_headway(acc, domain))


@dataclass(frozen=True)
class RssSweep:
    spec_name: str
    spec_sha256: str
    params: RssParams
    domain: SpeedDomain
    checks: tuple[RssCheck, ...] = field(default_factory=tuple)
    #: z3's work budget per friction value [resource units]
    rlimit: int = DEFAULT_RLIMIT

    @property
    def reproducible(self) -> bool:
        """False when the wall-clock guard cut any verdict short."""
        return all(c.result.reproducible for c in self.checks)

    @property
    def seconds(self) -> float:
        return sum(c.seconds for c in self.checks)

    @property
    def exit_code(self) -> int:
        """0 all proved, 1 a refutation, 3 inconclusive (unknown or internal error)."""
        verdicts = {c.verdict for c in self.checks}
        if ProofVerdict.ERROR in verdicts or ProofVerdict.UNKNOWN in verdicts:
            return 3
        return 1 if ProofVerdict.REFUTED in verdicts else 0

    def to_json(self) -> dict[str, Any]:
        return {"spec": {"name": self.spec_name, "sha256": self.spec_sha256},
                "params": self.params.to_json(), "domain": self.domain.to_json(),
                "budget": {"rlimit": self.rlimit}, "reproducible": self.reproducible,
                "checks": [c.to_json() for c in self.checks], "seconds": round(self.seconds, 4)}


def cage_vs_rss_sweep(spec: CageSpec, frictions: Iterable[object] = PAPER_FRICTIONS,
                      params: RssParams | None = None, domain: SpeedDomain | None = None, *,
                      rlimit: int = DEFAULT_RLIMIT, guard_s: float = DEFAULT_GUARD_S) -> RssSweep:
    """:func:`cage_vs_rss` at each friction value (default: 0.4, 0.5, ..., 1.0, the paper's range)."""
    params = params or RssParams()
    domain = domain or SpeedDomain()
    mus: Sequence[Fraction] = [check_friction(m) for m in frictions]
    if not mus:
        raise RssInputError("rss", "frictions", "give at least one friction value")
    checks = tuple(cage_vs_rss(spec, mu, params, domain, rlimit=rlimit, guard_s=guard_s) for mu in mus)
    return RssSweep(spec.name, spec.sha256, params, domain, checks, rlimit)


def _num(x: Fraction | None, nd: int = 3) -> str:
    if x is None:
        return "inf"
    exact = format_value(x)
    return exact if len(exact) <= 12 else f"~{float(x):.{nd}f}"  # the exact value is in to_json()


def render(sweep: RssSweep | RssCheck) -> str:
    """Plain-text table of a sweep (or of one check) for the CLI."""
    checks = sweep.checks if isinstance(sweep, RssSweep) else (sweep,)
    head = ""
    if isinstance(sweep, RssSweep):
        p = sweep.params
        head = (f"cage vs RSS: {sweep.spec_name} (sha256 {sweep.spec_sha256[:12]}…)\n"
                f"RSS: rho {_num(p.response_time_s)} s, a_max_accel {_num(p.max_accel_mps2)} m/s^2, "
                f"a_min_brake {p.min_brake.value} ("
                + (f"min({_num(p.min_brake_mps2)}, mu g)" if p.min_brake is MinBrake.FIXED
                   else f"{_num(p.min_brake_fraction)} mu g")
                + f"), a_max_brake mu g, g {_num(p.gravity_mps2)} m/s^2\n")
    d = checks[0].domain
    head += (f"claim: no cage brakes => gap >= d_RSS(v_host, v_lead); gap > 0, "
             f"v_host in [{_num(d.v_host_min_mps)}, {_num(d.v_host_max_mps)}], "
             f"v_lead in [{_num(d.v_lead_min_mps)}, {_num(d.v_lead_max_mps)}] m/s\n"
             "TH*: the headway a TH cage must brake below for the claim to hold "
             "(none suffices when the host may be stopped)\n")
    rows = [("mu", "a_min / a_max_brake [m/s^2]", "verdict", "TH* [s]", "counterexample / reason", "s")]
    for c in checks:
        cex = c.counterexample
        if cex and c.verdict is ProofVerdict.REFUTED:
            g, v, w = cex["gap_m"], cex["v_host_mps"], cex["v_lead_mps"]
            detail = (f"gap={_num(_frac(g))} m, v_host={_num(_frac(v))}, v_lead={_num(_frac(w))} m/s, "
                      f"d_RSS={_num(_frac(cex.get('d_rss_m')))} m")
        else:
            detail = c.result.reason or ""
        acc = c.accelerations
        rows.append((format_value(c.friction),
                     f"{float(acc.min_brake_mps2):.3f} / {float(acc.max_brake_mps2):.3f}",
                     c.verdict.value, _headway_text(c.required_time_headway_s), detail, f"{c.seconds:.3f}"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(widths[i]) for i, cell in enumerate(r)).rstrip() for r in rows]
    return head + "\n".join(lines) + "\n"


def _headway_text(x: Fraction | None) -> str:
    return "none suffices" if x is None else f"{float(x):.3f}"


def _frac(x: object) -> Fraction | None:
    return x if isinstance(x, Fraction) else None


__all__ = [
    "PAPER_FRICTIONS", "MinBrake", "RssAccelerations", "RssCheck", "RssInputError", "RssParams",
    "RssSweep", "SpeedDomain", "cage_vs_rss", "cage_vs_rss_query", "cage_vs_rss_sweep",
    "check_friction", "render", "required_time_headway", "rss_distance", "rss_distance_float",
    "rss_distance_ops",
]

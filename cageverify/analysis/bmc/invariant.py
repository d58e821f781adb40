"""Inductive invariants of the caged closed loop: the unbounded tool, by one-step induction.

A candidate (:class:`InvariantCandidate`, written once over the ops interface) and a
domain are checked exactly in nonlinear real arithmetic (z3's nlsat) by
:func:`check_invariant`: PROVED means no collision ever from any state inside; a
violation is replayed one step in exact rationals.

A *separable* candidate, ``gap + L(v_lead) >= H(v, a) + margin`` (the stopping-distance
one), is first checked by parts, each a far smaller nonlinear problem than the whole
step: the lead's part falls by at most the distance the lead drives, the host's part
falls by at least the distance the host drives, the step's gap update is that
difference of distances, and the domain is preserved. Together they give
``g(s') >= g(s)`` for ``g = gap + L - H - margin``, hence induction; where a part fails
(it is only sufficient) the whole step is checked as before, so a refutation is
always of the candidate itself.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import z3

from cageverify.analysis.query import (
    INPUTS,
    LOOP_OUTPUT_KEYS,
    STATE,
    BmcInputError,
    LeadBounds,
    check_friction,
    parse_fraction,
)
from cageverify.analysis.z3work import BudgetedSolver, model_fraction, z3_rational
from cageverify.ops import ExactOps, Z3Ops
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.lead import LeadParams
from cageverify.sim.loop import RewardParams, closed_loop
from cageverify.spec import CageSpec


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


#: part(ops, x, y) -> a value of that backend: L(v_lead) (y unused) or H(v, a)
PartFn = Callable[[Any, Any, Any], Any]


@dataclass(frozen=True)
class Separable:
    """``gap + lead(v_lead) >= host(v, a) + margin``, the form :func:`check_invariant`
    can check by parts."""

    lead: PartFn
    host: PartFn
    margin: Fraction


@dataclass(frozen=True)
class InvariantCandidate:
    """A candidate invariant written once over the ops interface (z3 and exact rationals)."""

    name: str
    description: str
    holds: InvariantFn
    parts: Separable | None = None  # set by separable(): the same condition, by parts


def separable(name: str, description: str, lead: PartFn, host: PartFn, margin: Fraction) -> InvariantCandidate:
    """The candidate ``gap + lead(v_lead) >= host(v, a) + margin`` (``holds`` built from the parts)."""
    def holds(ops: Any, gap: Any, v: Any, a: Any, v_lead: Any) -> Any:
        return ops.le(ops.add(host(ops, v, a), ops.const(margin)), ops.add(gap, lead(ops, v_lead, None)))

    return InvariantCandidate(name, description, holds, Separable(lead, host, margin))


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
            lo = None if raw[0] is None else parse_fraction(raw[0], f"domain.{n}")
            hi = None if raw[1] is None else parse_fraction(raw[1], f"domain.{n}")
            if lo is not None and hi is not None and lo > hi:
                raise BmcInputError(None, f"domain.{n}", f"empty interval: {lo} > {hi}")
            object.__setattr__(self, n, (lo, hi))

    def describe(self) -> str:
        """The domain in words: ``gap > 0, v >= 0, v_lead >= 0, a <= 4``."""
        out = ["gap > 0"]
        for name, (lo, hi) in (("v", self.v_host_mps), ("v_lead", self.v_lead_mps), ("a", self.a_host_mps2)):
            if lo is not None and hi is not None:
                out.append(f"{lo} <= {name} <= {hi}")
            elif lo is not None:
                out.append(f"{name} >= {lo}")
            elif hi is not None:
                out.append(f"{name} <= {hi}")
        return ", ".join(out)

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
    h, g0 = parse_fraction(headway_s, "headway_s"), parse_fraction(margin_m, "margin_m")

    def holds(ops: Any, gap: Any, v: Any, a: Any, v_lead: Any) -> Any:
        c = ops.const
        return ops.le(ops.add(ops.mul(c(h), v), c(g0)), gap)

    return InvariantCandidate(f"headway({h}, {g0})", f"gap >= {h} v + {g0} m", holds)


def stopping_candidate(friction: object, lead: LeadBounds | None = None, params: VehicleParams | None = None,
                       margin_m: object = 1) -> InvariantCandidate:
    """An RSS-style candidate for a host that brakes fully, in the separable form.

    With rho = 1 - dt/tau the lag gives a_k - c = rho^k (a_0 - c) for a constant
    command c <= -mu g, so the host's speed stays below the ramp V + c k dt with

        V = v + t_l max(a + mu g, 0),  t_l = tau - dt   (= dt rho / (1 - rho)),

    and one step of full braking lowers V by at least mu g dt. A host at rest stays at
    rest under full braking unless the lag still holds a > mu g dt / t_l (then
    rho a + (1 - rho) c > 0 and it moves off): V = 0 at rest with a at most that, the
    formula above otherwise (an earlier version took V = 0 at every state at rest, which
    z3 refuted at rest with a = 3.49 for a cage that always brakes).

    Both cars are taken to brake at d = min(-a_min, mu g), the lead's hardest braking:
    the host brakes at least that hard (mu g >= d), so its stopping distance is at most
    H = V^2 / (2 d) + V dt / 2, which falls by at least V dt >= the distance it drives
    in a step; the lead drives at least L = v_lead^2 / (2 d) - v_lead dt / 2 before it
    stops, and L falls by at most what the lead drives. Taking the host's braking as
    weak as the lead's is what makes the gap stay positive *during* the stop, not only
    at its end (a host that brakes harder than the lead closes the gap first, and an
    earlier version with H = V^2 / (2 mu g) let z3 reach gap <= 0 one step later).
    The candidate is gap + L >= H + margin.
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
    g0 = parse_fraction(margin_m, "margin_m")
    rest_a = mu_g * dt / t_l

    def host(ops: Any, v: Any, a: Any) -> Any:
        c = ops.const
        zero = c(Fraction(0))
        moves = ops.or_(ops.lt(zero, v), ops.lt(c(rest_a), a))
        big_v = ops.where(moves, ops.add(v, ops.mul(c(t_l), ops.maximum(ops.add(a, c(mu_g)), zero))), zero)
        return ops.add(ops.mul(c(1 / (2 * d)), ops.mul(big_v, big_v)), ops.mul(c(dt / 2), big_v))

    def lead_part(ops: Any, v_lead: Any, _: Any) -> Any:
        c = ops.const
        return ops.sub(ops.mul(c(1 / (2 * d)), ops.mul(v_lead, v_lead)), ops.mul(c(dt / 2), v_lead))

    return separable(
        f"stopping(mu={mu}, d={d}, margin={g0})",
        f"gap + v_lead^2/(2*{d}) - v_lead*{dt / 2} >= V^2/(2*{d}) + V*{dt / 2} + {g0} m, "
        f"V = v + {t_l}*max(a + {mu_g}, 0) (0 at rest with a <= {rest_a})", lead_part, host, g0)


#: [z3 resource units] default work budget of one induction check (all its checks together)
INVARIANT_RLIMIT = 20_000_000


@dataclass(frozen=True)
class InvariantResult:
    verdict: ProofVerdict
    candidate: str
    description: str
    friction: Fraction
    reason: str | None
    seconds: float
    counterexample: Mapping[str, str] | None = None  # exact state and inputs of a one-step violation
    reproducible: bool = True  # False when the wall-clock guard cut it short
    rlimit: int = INVARIANT_RLIMIT  # the z3 work budget it ran under
    rlimit_used: int = 0
    method: str = "one step"  # "by parts" when the separable checks proved it
    domain: str = ""  # InvariantDomain.describe()
    parts: tuple[Mapping[str, Any], ...] = ()  # the separable checks: name, answer, work

    @property
    def statement(self) -> str:
        if self.verdict is ProofVerdict.PROVED:
            return (f"proved: every state with ({self.description}) and in the domain ({self.domain}) stays so "
                    f"after one "
                    f"step for every action in [-1, 1] and lead acceleration in the bounds, at mu = {self.friction}, "
                    f"and every such state has gap > 0: no collision, ever, from inside it")
        if self.verdict is ProofVerdict.REFUTED:
            return (f"refuted: {self.reason}; the candidate is not inductive (the violating state need not be "
                    f"reachable: this refutes the candidate, not the cage)")
        return f"{self.verdict.value}: {self.reason}"

    def to_json(self) -> dict[str, Any]:
        return {"verdict": self.verdict.value, "candidate": self.candidate, "description": self.description,
                "friction": str(self.friction), "domain": self.domain, "reason": self.reason, "seconds": round(self.seconds, 4),
                "counterexample": None if self.counterexample is None else dict(self.counterexample),
                "reproducible": self.reproducible, "budget": {"z3_rlimit": self.rlimit},
                "work": {"z3_rlimit": self.rlimit_used}, "method": self.method, "parts": [dict(x) for x in self.parts],
                "statement": self.statement}


def _nra_tactic(ctx: z3.Context) -> z3.Tactic:
    """nlsat after removing the if-then-else terms (max, min, where) the rules produce."""
    return z3.Then("simplify", "propagate-values", "elim-term-ite", "simplify", "qfnra-nlsat", ctx=ctx)


def _parts_tactic(ctx: z3.Context) -> z3.Tactic:
    """nlsat for the separable checks, with less preprocessing: z3 5.5's nlsat ran for
    over 14 minutes, past its resource limit, on the host's part at mu 0.4 and 0.6 with
    the lead braking at 3 m/s^2 after propagate-values and a second simplify; this
    pipeline decides each of those in seconds (the grid of known answers in the tests)."""
    return z3.Then("simplify", "elim-term-ite", "qfnra-nlsat", ctx=ctx)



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

    parts: list[dict[str, Any]] = []

    def done(verdict: ProofVerdict, reason: str | None, cex: Mapping[str, str] | None = None,
             method: str = "one step") -> InvariantResult:
        return InvariantResult(verdict, candidate.name, candidate.description, mu, reason,
                               time.perf_counter() - start, cex,
                               reproducible=not solver.guard_hit and all(x["reproducible"] for x in parts),
                               rlimit=rlimit, rlimit_used=solver.used + sum(x["work"] for x in parts),
                               method=method, domain=dom.describe(), parts=tuple(parts))

    c = ops.const
    out = closed_loop(ops, spec, p, RewardParams(), s0["gap"], s0["v"], s0["a"], s0["v_lead"], u0["action"],
                      u0["a_lead"], c(Fraction(1)), c(mu), c(Fraction(1)), lead=LeadParams())
    s1 = {n: out[LOOP_OUTPUT_KEYS[n]] for n in STATE}
    inputs = [u0["action"] >= -1, u0["action"] <= 1,
              u0["a_lead"] >= z3_rational(lb.a_min_mps2), u0["a_lead"] <= z3_rational(lb.a_max_mps2)]
    here = inv(ops, s0)
    solver = BudgetedSolver(rlimit, guard_deadline=None if guard_s is None else start + guard_s,
                            tactic=_nra_tactic)
    solver.add(here)
    r = solver.check()
    if r == z3.unsat:
        return done(ProofVerdict.UNKNOWN, "vacuous: no state satisfies the candidate within the domain")
    if r == z3.unknown:
        return done(ProofVerdict.UNKNOWN, f"on the premises: {solver.reason}")
    if candidate.parts is not None:
        deadline = None if guard_s is None else start + guard_s
        if _by_parts(candidate.parts, dom, ops, s0, s1, inputs, here, p.dt_s, rlimit, deadline, parts):
            return done(ProofVerdict.PROVED, None, method="by parts")
    for what, goal, with_step in (("a sufficient condition for gap > 0", s0["gap"] > 0, False),
                                  ("preserved by one step", inv(ops, s1), True)):
        solver.push()
        if with_step:
            solver.add(*inputs)
        solver.add(z3.Not(goal))
        r = solver.check()
        if r == z3.unknown:
            return done(ProofVerdict.UNKNOWN, f"whether the candidate {what}: {solver.reason}")
        if r == z3.sat:
            m = solver.model()
            vals = {n: model_fraction(m, s0[n]) for n in STATE}
            vals.update({n: model_fraction(m, u0[n]) for n in INPUTS})
            cex = {k: str(v) for k, v in vals.items()}
            problem = _replay_step(spec, candidate, dom, mu, p, vals, with_step)
            if problem is None:
                return done(ProofVerdict.REFUTED, f"the candidate is not {what}: violated at {cex}", cex)
            return done(ProofVerdict.ERROR, f"internal error: z3's violation does not replay exactly ({problem})", cex)
        solver.pop()
    return done(ProofVerdict.PROVED, None)


def _by_parts(parts: Separable, dom: InvariantDomain, ops: Any, s0: Mapping[str, Any], s1: Mapping[str, Any],
              inputs: list[Any], here: Any, dt: Fraction, rlimit: int, deadline: float | None,
              log: list[dict[str, Any]]) -> bool:
    """The separable checks (module docstring), each in its own solver, ``rlimit`` for all of
    them together; True when every one is proved. With g = gap + L - H - margin:

    * lead: L(v_lead') - L(v_lead) + dt (v_lead + v_lead') / 2 >= 0, over the domain;
    * host: H(v', a') - H(v, a) + dt (v + v') / 2 <= 0, over the domain, then (if that
      fails) over the candidate;
    * gap: gap' - gap = dt ((v_lead + v_lead') - (v + v')) / 2, the step's own gap update;
    * domain: the candidate and the domain give the domain one step later.

    Then g' - g = (lead) - (host) >= 0, so g >= 0 is preserved, and the domain with it."""
    def args(st: Mapping[str, Any]) -> tuple[Any, ...]:
        return st["gap"], st["v"], st["a"], st["v_lead"]

    c = ops.const
    half = c(dt / 2)
    lead_drop = ops.add(ops.sub(parts.lead(ops, s1["v_lead"], None), parts.lead(ops, s0["v_lead"], None)),
                        ops.mul(half, ops.add(s0["v_lead"], s1["v_lead"])))
    host_drop = ops.add(ops.sub(parts.host(ops, s1["v"], s1["a"]), parts.host(ops, s0["v"], s0["a"])),
                        ops.mul(half, ops.add(s0["v"], s1["v"])))
    gap_step = ops.mul(half, ops.sub(ops.add(s0["v_lead"], s1["v_lead"]), ops.add(s0["v"], s1["v"])))
    in_dom = dom.holds(ops, *args(s0))
    checks = [("lead", in_dom, ops.le(c(Fraction(0)), lead_drop)),
              ("host", in_dom, ops.le(host_drop, c(Fraction(0)))),
              ("host", here, ops.le(host_drop, c(Fraction(0)))),
              ("gap", z3.BoolVal(True), s1["gap"] - s0["gap"] == gap_step),
              ("domain", here, dom.holds(ops, *args(s1)))]
    used = 0
    proved: set[str] = set()
    for name, premise, goal in checks:
        if name in proved:
            continue
        solver = BudgetedSolver(max(1, rlimit - used), guard_deadline=deadline, tactic=_parts_tactic)
        solver.add(premise, *inputs, z3.Not(goal))
        r = solver.check()
        used += solver.used
        log.append({"part": name, "premise": "domain" if premise is in_dom else "candidate" if premise is here
                    else "step alone", "answer": "proved" if r == z3.unsat else "violated" if r == z3.sat else "unknown",
                    "work": solver.used, "reproducible": not solver.guard_hit,
                    **({"reason": solver.reason} if r == z3.unknown else {})})
        if r == z3.unsat:
            proved.add(name)
        elif name != "host" or premise is here:
            return False  # this part fails (it is only sufficient): the whole step decides
    return proved == {"lead", "host", "gap", "domain"}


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
    nxt = [out[LOOP_OUTPUT_KEYS[n]] for n in STATE]
    if candidate.holds(ex, *nxt) and dom.holds(ex, *nxt):
        return "the successor is inside the candidate"
    return None


def render_invariant(result: InvariantResult) -> str:
    """One invariant check as plain text."""
    lines = [f"{result.candidate}: {result.verdict.value} ({result.seconds:.2f} s, {result.method}, "
             f"{result.rlimit_used} z3 resource units)", f"candidate: {result.description}", result.statement]
    lines += [f"  part {x['part']} over the {x['premise']}: {x['answer']} ({x['work']} units)" for x in result.parts]
    return "\n".join(lines) + "\n"

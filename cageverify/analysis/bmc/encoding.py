"""The caged closed loop as a transition system in z3: the step encoded exactly where it
is linear and by sound relaxations where it is not (docs/closed_loop.md, "The encoding").

:class:`TransitionSystem` gives the formulas ``init()``, ``trans(k)`` and ``bad(k)``
over time-indexed reals (:func:`symbol_at`); each step's nonlinear nodes become fresh
variables bounded by the step's enclosures, McCormick envelopes and piecewise-linear
tangents and chords, with every rational drawn from a coarse lattice.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import z3

from cageverify.analysis.enclosure import affine_eval
from cageverify.analysis.interval import Interval, decide_comparison
from cageverify.analysis.query import (
    INPUTS,
    STATE,
    BmcConfig,
    InitialBox,
    LeadBounds,
    check_friction,
)
from cageverify.analysis.step_graph import StepGraph, quotient_leaves, trace_step
from cageverify.analysis.z3work import z3_rational
from cageverify.errors import InternalError
from cageverify.sim.dynamics import VehicleParams
from cageverify.spec import CageSpec

#: bump when the encoding changes: part of every cache key
ENCODING_VERSION = "bmc-2"


def _float_to_fraction(x: float) -> Fraction:
    return Fraction(x)


#: enclosure bounds handed to z3 are rounded outward to multiples of 1/_LATTICE: small
#: rationals keep z3's exact simplex fast (53-bit denominators make it crawl)
_LATTICE = 8


def _lattice_below(x: float) -> Fraction:
    """A small rational <= x (x finite)."""
    return Fraction(math.floor(x * _LATTICE), _LATTICE)


def _lattice_above(x: float) -> Fraction:
    """A small rational >= x (x finite)."""
    return Fraction(math.ceil(x * _LATTICE), _LATTICE)


def _lattice_below_positive(x: float) -> Fraction:
    """A small rational in (0, x] for x > 0."""
    k = _LATTICE
    while math.floor(x * k) == 0:
        k *= 2
    return Fraction(math.floor(x * k), k)


@dataclass
class _EncodingStats:
    fresh: int = 0
    constraints: int = 0
    unbounded: int = 0  # relaxed nodes left free for lack of finite bounds

    def to_json(self) -> dict[str, int]:
        return {"fresh": self.fresh, "constraints": self.constraints, "unbounded": self.unbounded}


class _StepEncoder:
    """Interprets the step graph in z3 for one step: exact where linear, relaxed soundly elsewhere."""

    def __init__(self, graph: StepGraph, config: BmcConfig) -> None:
        self.g = graph
        self.cfg = config
        self.stats = _EncodingStats()
        self._grids: dict[int, tuple[Fraction, ...]] = {}
        for i, bs in graph.bounds.items():
            self._grids[i] = _quotient_grid(bs, config.grid_subdivisions)

    def step(self, k: int, state: Sequence[tuple[Any, Interval]], inputs: Sequence[tuple[Any, Interval]]
             ) -> tuple[dict[str, tuple[Any, Interval]], list[Any]]:
        """Terms and enclosures of the post-step state, and the side constraints of the step."""
        g = self.g
        nodes = g.nodes
        leaves = list(state) + list(inputs)
        iv = affine_eval(g, [b for _, b in leaves])  # enclosures and decided booleans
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
            d = decide_comparison(op, iv[i], Interval.of(c))
            if d is not None:
                r = z3.BoolVal(d)
            elif n.op == "div" and n.args[1] in g.positive:
                num, den = term[n.args[0]], term[n.args[1]]
                r = (num < z3_rational(c) * den) if op == "lt" else (num <= z3_rational(c) * den)
            elif n.op == "where" and n.kind == "r":
                cond = iv[n.args[0]]
                if cond is True:
                    r = qcmp(n.args[1], op, c)
                elif cond is False:
                    r = qcmp(n.args[2], op, c)
                else:
                    r = z3.If(term[n.args[0]], qcmp(n.args[1], op, c), qcmp(n.args[2], op, c))
            else:
                r = (term[i] < z3_rational(c)) if op == "lt" else (term[i] <= z3_rational(c))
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
                term[i] = z3_rational(n.value)
                continue
            if op in ("lt", "le"):
                a, b = args
                ca, cb = nodes[a], nodes[b]
                if cb.op == "const" and isinstance(cb.value, Fraction) and next(quotient_leaves(nodes, a), None) is not None:
                    term[i] = qcmp(a, op, cb.value)
                elif ca.op == "const" and isinstance(ca.value, Fraction) and next(quotient_leaves(nodes, b), None) is not None:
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
            cons.append(w >= z3_rational(_lattice_below(b.lo)))
        if math.isfinite(b.hi):
            cons.append(w <= z3_rational(_lattice_above(b.hi)))
        return w

    def _const_of(self, i: int, xi: Interval) -> Fraction | None:
        n = self.g.nodes[i]
        if n.op == "const" and isinstance(n.value, Fraction):
            return n.value
        if xi.is_point:
            return _float_to_fraction(xi.lo)  # the value is pinned: substituting it is exact
        return None

    def _mul(self, k: int, i: int, args: tuple[int, ...], x: list[Any], xi: list[Interval], b: Interval,
             cons: list[Any]) -> Any:
        c0, c1 = self._const_of(args[0], xi[0]), self._const_of(args[1], xi[1])
        if c0 is not None:
            return z3_rational(c0) * x[1]
        if c1 is not None:
            return x[0] * z3_rational(c1)
        if args[0] == args[1]:
            w = self._fresh("sq", i, k, b, cons)
            if xi[0].finite:
                cons.extend(_pwl_square(w, x[0], _lattice_below(xi[0].lo), _lattice_above(xi[0].hi), self.cfg.pwl_pieces))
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
            return x[0] * z3_rational(1 / cden)
        cnum = self._const_of(args[0], xi[0])
        if cnum is not None and xi[1].finite and xi[1].lo > 0:
            if cnum == 0:
                return z3_rational(Fraction(0))
            w = self._fresh("recip", i, k, b, cons)
            cons.extend(_pwl_reciprocal(w, x[1], cnum, _lattice_below_positive(xi[1].lo), _lattice_above(xi[1].hi), self.cfg.pwl_pieces))
            return w
        if args[1] in self.g.positive:
            w = self._fresh("q", i, k, b, cons)
            num, den = x[0], x[1]
            for gpt in self._grids.get(i, (Fraction(0),)):
                cons.append((w <= z3_rational(gpt)) == (num <= z3_rational(gpt) * den))
            return w
        self.stats.unbounded += 1
        return self._fresh("div", i, k, b, cons)


def _quotient_grid(bounds: Sequence[Fraction], n: int) -> tuple[Fraction, ...]:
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
    aL, aH, bL, bH = z3_rational(_lattice_below(a.lo)), z3_rational(_lattice_above(a.hi)), z3_rational(_lattice_below(b.lo)), z3_rational(_lattice_above(b.hi))
    return [w >= aL * y + x * bL - aL * bL, w >= aH * y + x * bH - aH * bH,
            w <= aH * y + x * bL - aH * bL, w <= aL * y + x * bH - aL * bH]


def _breakpoints(lo: Fraction, hi: Fraction, n: int, geometric: bool) -> list[Fraction]:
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
    pts = _breakpoints(lo, hi, n, geometric=False)
    cons: list[Any] = [w >= 2 * z3_rational(p) * x - z3_rational(p * p) for p in pts]
    if len(pts) == 1:
        return [*cons, w <= z3_rational(lo * lo)]
    cons.append(w <= z3_rational(lo + hi) * x - z3_rational(lo * hi))
    for p0, p1 in itertools.pairwise(pts):
        cons.append(z3.Implies(z3.And(x >= z3_rational(p0), x <= z3_rational(p1)), w <= z3_rational(p0 + p1) * x - z3_rational(p0 * p1)))
    return cons


def _pwl_reciprocal(w: Any, x: Any, c: Fraction, lo: Fraction, hi: Fraction, n: int) -> list[Any]:
    """w = c / x for x in [lo, hi], lo > 0: tangents and chords of the convex |c| / x."""
    pts = _breakpoints(lo, hi, n, geometric=True)
    s = 1 if c > 0 else -1
    ac = abs(c)
    # convex f(x) = ac / x: tangent at p: 2 ac / p - ac x / p^2; chord on [p0, p1]: ac (p0 + p1 - x) / (p0 p1)
    lower = [(z3_rational(2 * ac / p) - z3_rational(ac / (p * p)) * x) for p in pts]
    cons: list[Any] = []

    def bound_below(t: Any) -> Any:  # f >= t  ->  w >= s t (s = 1) or w <= -t (s = -1)
        return w >= t if s > 0 else w <= -t

    def bound_above(t: Any) -> Any:
        return w <= t if s > 0 else w >= -t

    cons.extend(bound_below(t) for t in lower)
    if len(pts) == 1:
        return [*cons, bound_above(z3_rational(ac / lo))]
    cons.append(bound_above(z3_rational(ac / (lo * hi)) * (z3_rational(lo + hi) - x)))
    for p0, p1 in itertools.pairwise(pts):
        cons.append(z3.Implies(z3.And(x >= z3_rational(p0), x <= z3_rational(p1)),
                               bound_above(z3_rational(ac / (p0 * p1)) * (z3_rational(p0 + p1) - x))))
    return cons


def symbol_at(name: str, k: int) -> z3.ArithRef:
    """The time-indexed real ``name@k`` (a state or input variable at step k)."""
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
        self.encoder = _StepEncoder(self.graph, self.config)
        g0, g1 = box.gap_bounds()
        l0, l1 = box.v_lead_bounds()
        self.enclosures: list[dict[str, Interval]] = [{
            "gap": Interval.span(g0, g1), "v": Interval.span(*box.v_host_mps),
            "a": Interval.span(*box.a_host_mps2), "v_lead": Interval.span(l0, l1)}]
        self.input_enclosure = {"action": Interval(-1.0, 1.0),
                                "a_lead": Interval.span(self.lead.a_min_mps2, self.lead.a_max_mps2)}

    def state(self, k: int) -> dict[str, z3.ArithRef]:
        return {s: symbol_at(s, k) for s in STATE}

    def inputs(self, k: int) -> dict[str, z3.ArithRef]:
        return {u: symbol_at(u, k) for u in INPUTS}

    def init(self) -> list[z3.BoolRef]:
        b = self.box
        s = self.state(0)
        gap, v, a, vl = s["gap"], s["v"], s["a"], s["v_lead"]
        out = [v >= z3_rational(b.v_host_mps[0]), v <= z3_rational(b.v_host_mps[1]),
               v - vl >= z3_rational(b.closing_mps[0]), v - vl <= z3_rational(b.closing_mps[1]),
               a >= z3_rational(b.a_host_mps2[0]), a <= z3_rational(b.a_host_mps2[1])]
        if b.gap_m is not None:
            out += [gap >= z3_rational(b.gap_m[0]), gap <= z3_rational(b.gap_m[1])]
        else:
            th = b.time_headway_s
            assert th is not None
            out += [gap >= z3_rational(th[0]) * v, gap <= z3_rational(th[1]) * v]
        out += _enclosure_bounds(s, self.enclosures[0])
        return out

    def trans(self, k: int) -> list[z3.BoolRef]:
        """T(s@k, u@k, s@k+1); needs trans(k - 1) to have run (enclosures)."""
        if k >= len(self.enclosures):
            raise InternalError(f"trans({k}) before trans({k - 1})")
        s, u, nxt = self.state(k), self.inputs(k), self.state(k + 1)
        lb = self.lead
        dom = [u["action"] >= -1, u["action"] <= 1,
               u["a_lead"] >= z3_rational(lb.a_min_mps2), u["a_lead"] <= z3_rational(lb.a_max_mps2)]
        st = [(s[n], self.enclosures[k][n]) for n in STATE]
        ins = [(u[n], self.input_enclosure[n]) for n in INPUTS]
        out, cons = self.encoder.step(k, st, ins)
        encl = {n: out[n][1] for n in STATE}
        if k + 1 == len(self.enclosures):
            self.enclosures.append(encl)
        defs = [nxt[n] == out[n][0] for n in STATE]
        return dom + cons + defs + _enclosure_bounds(nxt, encl)

    def bad(self, k: int, margin_m: Fraction = Fraction(0)) -> z3.BoolRef:
        """Collision at step k: gap@k <= -margin."""
        return symbol_at("gap", k) <= z3_rational(-margin_m)


def _enclosure_bounds(s: Mapping[str, z3.ArithRef], encl: Mapping[str, Interval]) -> list[z3.BoolRef]:
    out = []
    for n, v in s.items():
        b = encl[n]
        if math.isfinite(b.lo):
            out.append(v >= z3_rational(_lattice_below(b.lo)))
        if math.isfinite(b.hi):
            out.append(v <= z3_rational(_lattice_above(b.hi)))
    return out

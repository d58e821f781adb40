"""Enclosures of one traced step: affine arithmetic over the step graph, rounded outward.

:func:`interval_step` gives, for states and inputs in given intervals, an interval
containing every value each node of the graph takes (a boolean node: True, False or
undecided). Within the step values are affine forms (:class:`AffineForm`), so a value
used twice cancels; a cage segment's piece is enclosed under its own guard, and a
comparison of two variables narrows both branches (interval constraint propagation).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from fractions import Fraction
from typing import Any

from cageverify.analysis.interval import (
    ROUNDING_UNIT,
    Interval,
    decide_comparison,
    fsum_up,
    meet,
    round_down,
    round_up,
)
from cageverify.analysis.query import STATE
from cageverify.analysis.step_graph import StepGraph, StepNode, dependents_of
from cageverify.errors import InternalError
from cageverify.graph import BOOLEAN_OPS, three_valued


class AffineForm:
    """An affine form c + sum co[i] e_i + [-e, e] with e_i in [-1, 1] (float, outward)."""

    __slots__ = ("c", "co", "e")

    def __init__(self, c: float, co: dict[int, float], e: float) -> None:
        self.c, self.co, self.e = c, co, e

    def rad(self) -> float:
        return fsum_up([self.e, *map(abs, self.co.values())])

    def interval(self) -> Interval:
        if not math.isfinite(self.c) or not math.isfinite(self.e):
            return Interval(-math.inf, math.inf)
        r = self.rad()
        if r == 0:  # no noise and no accumulated error: c is exact
            return Interval(self.c, self.c)
        return Interval(round_down(self.c - r), round_up(self.c + r))

    @staticmethod
    def of_interval(b: Interval, sym: int | None) -> AffineForm:
        if b.lo == b.hi and math.isfinite(b.lo):
            return AffineForm(b.lo, {}, 0.0)  # a float point is exact
        if not b.finite:
            return AffineForm(0.0, {}, math.inf)
        c = b.lo / 2 + b.hi / 2
        r = round_up(max(round_up(b.hi - c), round_up(c - b.lo)))
        if sym is None or r == 0:
            return AffineForm(c, {}, r)
        return AffineForm(c, {sym: r}, 0.0)

    @staticmethod
    def const(x: Fraction) -> AffineForm:
        c = float(x)
        return AffineForm(c, {}, round_up(float(abs(Fraction(c) - x))) if Fraction(c) != x else 0.0)

    def _rounding(self, c: float, co: Mapping[int, float]) -> float:
        return ROUNDING_UNIT * fsum_up([abs(c), *map(abs, co.values())])

    def add(self, o: AffineForm) -> AffineForm:
        c = self.c + o.c
        co = dict(self.co)
        for k, v in o.co.items():
            co[k] = co.get(k, 0.0) + v
        return AffineForm(c, co, fsum_up([self.e, o.e, self._rounding(c, co)]))

    def neg(self) -> AffineForm:
        return AffineForm(-self.c, {k: -v for k, v in self.co.items()}, self.e)

    def scale(self, x: Fraction) -> AffineForm:
        got = _SCALES.get(x)
        if got is None:
            k = float(x)
            dk = round_up(float(abs(Fraction(k) - x))) if Fraction(k) != x else 0.0
            got = _SCALES[x] = (k, dk)
        k, dk = got
        c = self.c * k
        co = {i: v * k for i, v in self.co.items()}
        if dk == 0 and self.e == 0 and not co and (c == 0 or Fraction(c) == Fraction(self.c) * Fraction(k)):
            return AffineForm(c, co, 0.0)  # an exact product of a point
        parts = [abs(k) * self.e, self._rounding(c, co)]
        if dk:
            parts.append(fsum_up([abs(self.c), self.rad()]) * dk)
        return AffineForm(c, co, fsum_up(parts))


_SCALES: dict[Fraction, tuple[float, float]] = {}


def interval_apply(n: StepNode, v: Sequence[Any]) -> Any:
    """One node by plain interval arithmetic (booleans: True/False/None)."""
    op = n.op
    if op == "const":
        return bool(n.value) if n.kind == "b" else Interval.of(n.value)  # type: ignore[arg-type]
    if op == "add":
        return v[0] + v[1]
    if op == "sub":
        return v[0] - v[1]
    if op == "neg":
        return -v[0]
    if op == "mul":
        return v[0].square() if n.args[0] == n.args[1] else v[0] * v[1]
    if op == "div":
        return v[0] / v[1]
    if op == "maximum":
        return Interval(max(v[0].lo, v[1].lo), max(v[0].hi, v[1].hi))
    if op == "minimum":
        return Interval(min(v[0].lo, v[1].lo), min(v[0].hi, v[1].hi))
    if op in ("lt", "le"):
        return decide_comparison(op, v[0], v[1])
    if op in BOOLEAN_OPS:
        return three_valued(op, v)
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


def _guarded_where(g: StepGraph, i: int, env: Mapping[int, Interval], base: Mapping[int, Any]) -> Interval:
    """where(x op K, a, b) enclosed branch by branch: a with x <= K (or >= K), b with
    the complement, both closed (a sound superset of the strict case)."""
    x, _op, k, left = g.guards[i]
    n = g.nodes[i]
    xi = env.get(x, base[x])
    kf = Interval.of(k)
    below, above = meet(xi, -math.inf, kf.hi), meet(xi, kf.lo, math.inf)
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
        region |= dependents_of(g, x) if dependents else g.depends.get(x, {x})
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
                got = interval_apply(n, [ev(a) for a in n.args])
            memo[j] = got
        return got

    return ev(i)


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
    new = meet(cur, lo, hi)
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
        return v if isinstance(v, Interval) else Interval(-math.inf, math.inf)

    def push(j: int, b: Interval) -> bool:
        return _narrow(g, env, base, j, b.lo, b.hi, depth + 1)

    if op == "add":
        p, q = get(args[0]), get(args[1])
        return push(args[0], new - q) and push(args[1], new - p)
    if op == "sub":
        p, q = get(args[0]), get(args[1])
        return push(args[0], new + q) and push(args[1], p - new)
    if op == "neg":
        return push(args[0], -new)
    if op == "mul":
        for k, o in ((0, 1), (1, 0)):
            c = g.nodes[args[o]]
            if c.op == "const" and isinstance(c.value, Fraction) and c.value != 0:
                return push(args[k], new.scale(1 / c.value))
        return True
    if op == "div":
        c = g.nodes[args[1]]
        if c.op == "const" and isinstance(c.value, Fraction) and c.value != 0:
            return push(args[0], new.scale(c.value))
        return True
    if op in ("maximum", "minimum"):
        p, q = get(args[0]), get(args[1])
        if op == "maximum":  # max(p, q) in [L, U]: both <= U; the one that alone can reach L >= L
            ok = push(args[0], Interval(-math.inf, new.hi)) and push(args[1], Interval(-math.inf, new.hi))
            if ok and q.hi < new.lo:
                ok = push(args[0], Interval(new.lo, math.inf))
            if ok and p.hi < new.lo:
                ok = push(args[1], Interval(new.lo, math.inf))
            return ok
        ok = push(args[0], Interval(new.lo, math.inf)) and push(args[1], Interval(new.lo, math.inf))
        if ok and q.lo > new.hi:
            ok = push(args[0], Interval(-math.inf, new.hi))
        if ok and p.lo > new.hi:
            ok = push(args[1], Interval(-math.inf, new.hi))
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
            ok = _narrow(g, env, base, x, -math.inf, Y.hi) and _narrow(g, env, base, y, env.get(x, X).lo, math.inf)
        else:  # x >= y
            ok = _narrow(g, env, base, x, Y.lo, math.inf) and _narrow(g, env, base, y, -math.inf, env.get(x, X).hi)
        if not ok:
            continue  # no point of the enclosure takes this branch
        got = _eval_refined(g, branch, env, base, dependents=True) if env else base[branch]
        plain = base[branch]
        parts.append(meet(got, plain.lo, plain.hi) or got)
    if not parts:
        raise InternalError("empty enclosure in a relational where")
    out = parts[0]
    for p in parts[1:]:
        out = out.hull(p)
    return out


def _constant_forms(graph: StepGraph) -> tuple[dict[int, AffineForm], dict[int, Any]]:
    """The affine forms and enclosures of the graph's constants, computed once per graph
    and kept on it (a table keyed by ``id()`` handed a dead graph's constants to a new
    graph whose tuple got the same address: another friction's mu g, a false proof)."""
    got: tuple[dict[int, AffineForm], dict[int, Any]] | None = graph.memo.get("consts")
    if got is None:
        aff: dict[int, AffineForm] = {}
        out: dict[int, Any] = {}
        for i in graph.order:
            n = graph.nodes[i]
            if n.op == "const":
                if n.kind == "b":
                    out[i] = bool(n.value)
                else:
                    assert isinstance(n.value, Fraction)
                    aff[i] = AffineForm.const(n.value)
                    out[i] = Interval.of(n.value)
        got = graph.memo["consts"] = (aff, out)
    return got


def _diff_interval(a: AffineForm, b: AffineForm) -> Interval:
    """An enclosure of a - b, with their shared noise cancelled."""
    c = a.c - b.c
    if not (math.isfinite(c) and math.isfinite(a.e) and math.isfinite(b.e)):
        return Interval(-math.inf, math.inf)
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
    r = round_up(r + ROUNDING_UNIT * (abs(c) + 2 * r))
    return Interval(round_down(c - r), round_up(c + r))


def affine_eval(graph: StepGraph, inputs: Sequence[Interval]) -> dict[int, Any]:
    """Affine arithmetic over the step graph (fresh noise per input and per nonlinear
    node): per node an enclosure (:class:`Interval`) of every value it takes for inputs
    in the given intervals, or for a boolean True/False when decided, None if not."""
    nodes = graph.nodes
    caff, cout = _constant_forms(graph)
    aff: dict[int, AffineForm] = dict(caff)
    out: dict[int, Any] = dict(cout)
    for j, i in enumerate(graph.inputs):
        aff[i] = AffineForm.of_interval(inputs[j], -1 - j)
        out[i] = inputs[j]

    def fresh(i: int, b: Interval) -> None:
        aff[i] = AffineForm.of_interval(b, i)
        out[i] = b

    zero = Interval(0.0, 0.0)

    def cmp(op: str, a: int, b: int) -> bool | None:
        got = decide_comparison(op, out[a], out[b])
        if got is None:
            got = decide_comparison(op, _diff_interval(aff[a], aff[b]), zero)  # a - b, with its correlations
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
            aff[i] = AffineForm.const(n.value)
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
            fresh(i, xs[0].square() if args[0] == args[1] else xs[0] * xs[1])
            continue
        elif op == "div":
            fresh(i, xs[0] / xs[1])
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


def _assume(g: StepGraph, env: dict[int, Interval], base: Mapping[int, Any], c: int, holds: bool) -> bool:
    """Narrow ``env`` to the points where boolean node c is ``holds`` (HC4 through the
    comparison, backwards into what its sides are computed from). False: no such point."""
    n = g.nodes[c]
    if base.get(c) is (not holds):
        return False
    if n.op == "not_":
        return _assume(g, env, base, n.args[0], not holds)
    if (n.op == "and_" and holds) or (n.op == "or_" and not holds):
        return all(_assume(g, env, base, a, holds) for a in n.args)
    if n.op not in ("lt", "le"):
        return True  # nothing known to narrow with: every point may take the branch
    x, y = n.args

    def cur(j: int) -> Interval | None:
        v = env.get(j, base.get(j))
        return v if isinstance(v, Interval) else None

    X, Y = cur(x), cur(y)
    if X is None or Y is None:
        return True
    if holds:  # x <= y (closed: a superset of x < y)
        return _narrow(g, env, base, x, -math.inf, Y.hi) and _narrow(
            g, env, base, y, (cur(x) or X).lo, math.inf)
    return _narrow(g, env, base, x, Y.lo, math.inf) and _narrow(g, env, base, y, -math.inf, (cur(x) or X).hi)


def conditional_branches(g: StepGraph, i: int, base: Mapping[int, Any]) -> list[tuple[int, Interval]]:
    """An undecided real where-node's branches that some point takes, each with its value's
    enclosure on those points: the condition assumed (narrowed backwards through the
    graph), every dependent node re-evaluated and met with its enclosure in ``base``."""
    n = g.nodes[i]
    parts: list[tuple[int, Interval]] = []
    for branch, holds in ((n.args[1], True), (n.args[2], False)):
        env: dict[int, Interval] = {}
        if not _assume(g, env, base, n.args[0], holds):
            continue
        got = _refined_within(g, branch, env, base) if env else base[branch]
        if got is not None:
            parts.append((branch, got))
    if not parts:
        raise InternalError("empty enclosure in a conditional where")
    return parts


def _refined_within(g: StepGraph, i: int, env: Mapping[int, Interval], base: Mapping[int, Any]) -> Any:
    """Node i re-evaluated with ``env``'s narrowed enclosures, every dependent node met
    with its own enclosure in ``base`` (the narrowed points are among the enclosed ones).
    None when a meet is empty: no point of the enclosure satisfies the assumption."""
    region: set[int] = set()
    for x in env:
        region |= dependents_of(g, x)
    memo: dict[int, Any] = {}

    class _Empty(Exception):
        pass

    def ev(j: int) -> Any:
        if j in env:
            return env[j]
        if j not in region:
            return base[j]
        if j in memo:
            return memo[j]
        nd = g.nodes[j]
        old = base[j]
        if isinstance(old, bool):
            got: Any = old  # decided on every point, so on these
        else:
            got = interval_apply(nd, [ev(a) for a in nd.args])
            if isinstance(old, Interval) and isinstance(got, Interval):
                got = meet(got, old.lo, old.hi)
                if got is None:
                    raise _Empty
            elif old is not None and got is None:
                got = old
        memo[j] = got
        return got

    try:
        return ev(i)
    except _Empty:
        return None


def interval_step(graph: StepGraph, inputs: Sequence[Interval]) -> tuple[dict[str, Interval], dict[int, Any]]:
    """Enclosures of the post-step state for states and inputs in the given intervals
    (affine arithmetic within the step), and every node's enclosure or decision."""
    info = affine_eval(graph, inputs)
    return {k: info[graph.outputs[k]] for k in STATE}, info

"""Certificates in the exact real-arithmetic model: does a counterexample collide there?

A refutation is found and replayed in the float64 simulator; a proof is about the
exact real-arithmetic model (:mod:`cageverify.analysis.bmc`).
:func:`~cageverify.analysis.bmc.counterexample.certify_collision`
closes the gap: it re-simulates the counterexample's inputs, taken as the exact
rationals of its floats, through the *same traced step graph* the proofs use, in
**exact rational affine arithmetic**:

* every value is a form ``c + sum_k co_k e_k`` with rational ``c``, ``co_k`` and
  noise symbols ``e_k`` in [-1, 1] (one per state variable at the start of a step,
  one per nonlinear result); sums, differences, negation and products or quotients
  by a constant are exact, so the stop clamp's ``v + (-v / dt) dt`` is exactly 0
  and a stopped car is *exactly* at rest (the rolling-resistance switch
  ``0 < v`` is then decided, not straddled);
* a comparison, min, max or where is decided by the range of the *difference* of
  its operands (shared noise cancels); an undecided one is enclosed soundly (the
  hull, as a fresh symbol), so the certificate can only get weaker, never wrong;
* nonlinear products and quotients (drag v^2, the power limit P / v, the throttle
  limit, TH and TTC as values) are enclosed by exact interval arithmetic and
  rounded outward to multiples of 2^-PRECISION_BITS, so the rationals stay small.

Between steps each state variable is re-boxed (a point stays an exact rational
when its denominator is small). The certificate is sound for the exact model: if
some step's gap is surely <= 0 the exact model collides (``True``); if every gap
is surely > 0 it does not (``False``); otherwise it is ``None`` (undecided).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from fractions import Fraction
from typing import Any

from cageverify.errors import InternalError
from cageverify.graph import BOOLEAN_OPS, three_valued

#: outward rounding of nonlinear results and re-boxed states to multiples of 2^-bits
PRECISION_BITS = 384
_SCALE = 1 << PRECISION_BITS


def _down(x: Fraction) -> Fraction:
    return x if x.denominator <= _SCALE else Fraction(math.floor(x * _SCALE), _SCALE)


def _round_up_to_scale(x: Fraction) -> Fraction:
    return x if x.denominator <= _SCALE else Fraction(math.ceil(x * _SCALE), _SCALE)


class Form:
    """An exact affine form ``c + sum co[k] e_k``, every e_k in [-1, 1]."""

    __slots__ = ("c", "co")

    def __init__(self, c: Fraction, co: Mapping[int, Fraction] | None = None) -> None:
        self.c = c
        self.co: dict[int, Fraction] = {k: v for k, v in (co or {}).items() if v != 0}

    @property
    def rad(self) -> Fraction:
        return sum((abs(v) for v in self.co.values()), Fraction(0))

    def range(self) -> tuple[Fraction, Fraction]:
        r = self.rad
        return self.c - r, self.c + r

    def __add__(self, o: Form) -> Form:
        co = dict(self.co)
        for k, v in o.co.items():
            co[k] = co.get(k, Fraction(0)) + v
        return Form(self.c + o.c, co)

    def __neg__(self) -> Form:
        return Form(-self.c, {k: -v for k, v in self.co.items()})

    def __sub__(self, o: Form) -> Form:
        return self + (-o)

    def scale(self, k: Fraction) -> Form:
        return Form(self.c * k, {i: v * k for i, v in self.co.items()})


class _Symbols:
    """Fresh noise symbols, and forms enclosing an interval with one of them."""

    def __init__(self) -> None:
        self.next = 0

    def box(self, lo: Fraction, hi: Fraction) -> Form:
        lo, hi = _down(lo), _round_up_to_scale(hi)
        if lo == hi:
            return Form(lo)
        mid = _round_up_to_scale((lo + hi) / 2)  # mid >= the true midpoint: the radius covers both ends
        rad = max(mid - lo, hi - mid)
        self.next += 1
        return Form(mid, {self.next: rad})


def _mul_range(a: tuple[Fraction, Fraction], b: tuple[Fraction, Fraction]) -> tuple[Fraction, Fraction]:
    ps = [a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]]
    return min(ps), max(ps)


def _cmp(op: str, a: Form, b: Form) -> bool | None:
    lo, hi = (a - b).range()
    if op == "lt":
        return True if hi < 0 else (False if lo >= 0 else None)
    if op == "le":
        return True if hi <= 0 else (False if lo > 0 else None)
    raise InternalError(f"no comparison {op}")


def _hull(sym: _Symbols, a: Form, b: Form) -> Form:
    alo, ahi = a.range()
    blo, bhi = b.range()
    return sym.box(min(alo, blo), max(ahi, bhi))


def _apply(n: Any, v: Sequence[Any], sym: _Symbols) -> Any:
    """One node of the step graph on exact forms (booleans: True, False or None)."""
    op = n.op
    if op == "const":
        return bool(n.value) if n.kind == "b" else Form(n.value)
    if op == "add":
        return v[0] + v[1]
    if op == "sub":
        return v[0] - v[1]
    if op == "neg":
        return -v[0]
    if op == "mul":
        a, b = v
        if not b.co:
            return a.scale(b.c)
        if not a.co:
            return b.scale(a.c)
        ra, rb = a.range(), b.range()
        if n.args[0] == n.args[1]:  # a square is never negative
            lo, hi = _mul_range(ra, ra)
            lo = Fraction(0) if ra[0] <= 0 <= ra[1] else min(ra[0] ** 2, ra[1] ** 2)
            return sym.box(lo, hi)
        return sym.box(*_mul_range(ra, rb))
    if op == "div":
        a, b = v
        if not b.co:
            if b.c == 0:
                raise InternalError("the traced step divides by 0")
            return a.scale(1 / b.c)
        blo, bhi = b.range()
        if blo <= 0 <= bhi:
            raise _Undecided("a denominator's enclosure contains 0")
        return sym.box(*_mul_range(a.range(), (1 / bhi, 1 / blo)))
    if op in ("maximum", "minimum"):
        a, b = v
        lo, hi = (a - b).range()
        if lo >= 0:
            return a if op == "maximum" else b
        if hi <= 0:
            return b if op == "maximum" else a
        return _hull(sym, a, b)
    if op in ("lt", "le"):
        return _cmp(op, v[0], v[1])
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
        return _hull(sym, v[1], v[2])
    raise InternalError(f"no exact rule for {op}")


class _Undecided(Exception):
    """The enclosure cannot be continued soundly (a denominator may be 0)."""


def exact_step(graph: Any, state: Sequence[Form], inputs: Sequence[Form], sym: _Symbols) -> list[Form]:
    """The post-step (gap, v, a, v_lead) of ``graph`` (a :class:`~cageverify.analysis.step_graph.StepGraph`)
    as exact forms, for the state and input forms given (in ``graph.inputs`` order)."""
    val: dict[int, Any] = dict(zip(graph.inputs, [*state, *inputs], strict=True))
    for i in graph.order:
        if i in val:
            continue
        n = graph.nodes[i]
        if n.op in ("input", "posinf"):
            raise InternalError(f"unbound leaf {n.op} in the step graph")
        val[i] = _apply(n, [val[a] for a in n.args], sym)
    return [val[graph.outputs[s]] for s in ("gap", "v", "a", "v_lead")]


def certify_run(graph: Any, initial: Sequence[Fraction], actions: Sequence[Fraction],
                lead_accels: Sequence[Fraction]) -> tuple[bool | None, int | None]:
    """Whether the exact model collides (gap <= 0 at some step 1..N) from the exact initial
    state (gap, v, a, v_lead) under the exact input sequences: (True, the first step whose
    gap is surely <= 0), (False, None) if every gap is surely > 0, (None, None) if undecided."""
    sym = _Symbols()
    state = [Form(Fraction(x)) for x in initial]
    surely_safe = True
    for k, (act, al) in enumerate(zip(actions, lead_accels, strict=True)):
        try:
            out = exact_step(graph, state, [Form(Fraction(act)), Form(Fraction(al))], sym)
        except _Undecided:
            return None, None
        lo, hi = out[0].range()
        if hi <= 0:
            return True, k + 1
        if not lo > 0:
            surely_safe = False
        state = [f if not f.co and f.c.denominator <= _SCALE else sym.box(*f.range()) for f in out]
    return (False, None) if surely_safe else (None, None)


__all__ = ["PRECISION_BITS", "Form", "certify_run", "exact_step"]

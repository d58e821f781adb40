"""Affine forms over a fixed table of noise symbols, in floats rounded outward.

A :class:`DenseForm` is ``c + g . eps + [-e, e]``: a float centre ``c``, a dense vector
``g`` of float coefficients over the symbols eps_j in [-1, 1] (one table per step, so
every form of a step has the same length) and an independent remainder ``e >= 0``.
It stands for one real quantity: for the true values of the symbols there is a value
in ``[-e, e]`` that makes the equation exact. Every operation keeps that true:

* a linear combination (:func:`lin`) is computed in floats and the rounding error of
  every float operation is added to ``e`` (a bound of gamma_n times the magnitudes);
* a rational constant that is not a float carries its conversion error;
* a non-linear operation is a linear approximation plus a *fresh* symbol whose radius
  bounds the approximation error over the operand's enclosure (:func:`square`,
  :func:`reciprocal`, :func:`product`, :func:`relu_of`, :func:`choice`), each error
  bound computed in the interval kernel (outward rounded) for the float slope chosen.

The slopes are free: any float slope gives a sound form, because the error is bounded
for that slope, never assumed from the ideal one (docs/reachability.md).
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from cageverify.analysis.interval import Interval, const_bounds, round_down, round_up
from cageverify.errors import InternalError

_INF = math.inf
U = 2.0 ** -53  # unit roundoff of float64
TINY = 2.0 ** -1074  # the smallest subnormal: bounds the absolute error of an underflowing operation
#: a float sum (or product) of at most 2^12 non-negative terms, times this, bounds the exact one
_INFLATE = 1.0 + 2.0 ** -40


def up(x: float) -> float:
    """An upper bound of a non-negative quantity computed in floats from non-negative
    terms (sums of at most 2^12 terms, products of two): relative slack plus underflow."""
    return x * _INFLATE + TINY if x == x else _INF


class DenseForm:
    """An affine form ``c + g . eps + [-e, e]`` (see the module docstring)."""

    __slots__ = ("_l1", "c", "e", "g")

    def __init__(self, c: float, g: np.ndarray, e: float) -> None:
        self.c, self.g, self.e = c, g, e
        self._l1: float | None = None

    def l1(self) -> float:
        """An upper bound of sum |g_j|."""
        if self._l1 is None:
            self._l1 = up(float(np.abs(self.g).sum()))
        return self._l1

    def radius(self) -> float:
        """An upper bound of |value - c|."""
        return up(self.l1() + self.e)

    @property
    def finite(self) -> bool:
        return math.isfinite(self.c) and self.e < _INF and self.l1() < _INF

    def bounds(self) -> Interval:
        """An interval containing every value the form takes."""
        if not self.finite:
            return Interval(-_INF, _INF)
        if self.is_point():
            return Interval(self.c, self.c)  # no symbol and no error: exactly c
        r = self.radius()
        return Interval(round_down(self.c - r), round_up(self.c + r))

    def is_point(self) -> bool:
        return self.e == 0 and not self.g.any() and math.isfinite(self.c)


def zeros(m: int) -> np.ndarray:
    return np.zeros(m, dtype=float)


def unbounded(m: int) -> DenseForm:
    return DenseForm(0.0, zeros(m), _INF)


def const(x: Fraction, m: int) -> DenseForm:
    """The rational x (its float and the conversion error)."""
    lo, hi = const_bounds(x)
    if lo == hi:
        return DenseForm(lo, zeros(m), 0.0)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return unbounded(m)
    c = lo / 2 + hi / 2
    return DenseForm(c, zeros(m), up(max(hi - c, c - lo)))


def point(x: float, m: int) -> DenseForm:
    return DenseForm(float(x), zeros(m), 0.0) if math.isfinite(x) else unbounded(m)


def symbol(iv: Interval, col: int, m: int) -> DenseForm:
    """A quantity known only to lie in ``iv``: its midpoint plus a fresh symbol (column ``col``)."""
    if iv.lo == iv.hi and math.isfinite(iv.lo):
        return DenseForm(iv.lo, zeros(m), 0.0)
    if not iv.finite:
        return unbounded(m)
    c = iv.lo / 2 + iv.hi / 2
    r = round_up(max(round_up(iv.hi - c), round_up(c - iv.lo)))
    g = zeros(m)
    g[col] = r
    return DenseForm(c, g, 0.0)


def lin(terms: list[tuple[float, DenseForm]], b: float = 0.0) -> DenseForm:
    """sum k_i f_i + b for float k_i and b, with every rounding error in the remainder.

    Computed left to right: each of the n + 1 terms takes part in at most n + 1 float
    operations, so the error of the centre is at most gamma_{2n+2} (sum |k_i c_i| + |b|)
    and that of the coefficient vector, summed over the symbols, at most
    gamma_{2n+2} sum |k_i| |g_i|_1 (gamma_k = k U / (1 - k U)), plus one TINY per
    operation for underflow.
    """
    m = terms[0][1].g.shape[0]
    if len(terms) == 1 and terms[0][0] == 1.0 and b == 0.0:
        return terms[0][1]  # exactly itself (forms are never changed once made)
    c = b
    g: np.ndarray | None = None
    mag_c = abs(b)
    mag_g = 0.0
    e = 0.0
    for k, f in terms:
        c = c + k * f.c
        if g is None:
            g = f.g if k == 1.0 else -f.g if k == -1.0 else k * f.g
        else:
            g = g + f.g if k == 1.0 else g - f.g if k == -1.0 else g + k * f.g
        ak = abs(k)
        mag_c += ak * abs(f.c)
        mag_g += ak * f.l1()
        e += ak * f.e
    assert g is not None
    n = 2 * len(terms) + 2
    gamma = n * U / (1 - n * U)
    err = gamma * up(mag_c) + gamma * up(mag_g) + n * (m + 1) * TINY * 2
    out = DenseForm(c, g, up(up(e) + up(err)))
    if not (mag_c < _INF and mag_g < _INF and out.finite):  # an unbounded or undefined operand or result
        return unbounded(m)
    return out


_CONSTANTS: dict[Fraction, tuple[float, float]] = {}  # keyed by the rational itself


def _bounds_of(x: Fraction) -> tuple[float, float]:
    got = _CONSTANTS.get(x)
    if got is None:
        if len(_CONSTANTS) > 4096:
            _CONSTANTS.clear()
        got = _CONSTANTS[x] = const_bounds(x)
    return got


def scale(f: DenseForm, x: Fraction) -> DenseForm:
    """f times the rational x (x's conversion error included)."""
    lo, hi = _bounds_of(x)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return unbounded(f.g.shape[0])
    if x == 0:
        return point(0.0, f.g.shape[0])
    k = lo if lo == hi else lo / 2 + hi / 2
    out = lin([(k, f)])
    if lo != hi:
        dk = up(max(hi - k, k - lo))
        out.e = up(out.e + up(dk * up(abs(f.c) + f.radius())))
    return out


def plus_symbol(f: DenseForm, err: Interval, col: int) -> DenseForm:
    """f + d for a d known only to lie in ``err``: the midpoint into the centre, the
    radius onto a fresh symbol (column ``col``)."""
    m = f.g.shape[0]
    if not err.finite or not f.finite:
        return unbounded(m)
    if err.lo == err.hi:
        return lin([(1.0, f)], err.lo)
    mid = err.lo / 2 + err.hi / 2
    r = round_up(max(round_up(err.hi - mid), round_up(mid - err.lo)))
    base = lin([(1.0, f)], mid)
    if base.g[col] != 0:
        raise InternalError(f"symbol {col} is not fresh")
    g = base.g.copy()  # the vector may be shared with an operand: never change one in place
    g[col] = r
    return DenseForm(base.c, g, base.e)


def _pt(x: float) -> Interval:
    return Interval(x, x)


def square(x: DenseForm, xb: Interval, col: int) -> DenseForm:
    """x * x for x in ``xb``: the chord slope s = l + u and x^2 - s x (convex) bounded
    over [l, u] (its minimum at s / 2, its maximum at an end)."""
    m = x.g.shape[0]
    lo, hi = xb.lo, xb.hi
    if not xb.finite:
        return unbounded(m)
    s = lo + hi

    def h(t: float) -> Interval:
        p = _pt(t)
        return p.square() - _pt(s) * p

    hl, hu = h(lo), h(hi)
    top = max(hl.hi, hu.hi)
    mid = s / 2
    bottom = h(mid).lo if lo <= mid <= hi else min(hl.lo, hu.lo)
    return plus_symbol(lin([(s, x)]), Interval(bottom, top), col)


def reciprocal(y: DenseForm, yb: Interval, col: int) -> DenseForm | None:
    """1 / y for y in ``yb`` with 0 < l or u < 0 (None otherwise): the chord slope
    s = -1 / (l u), and 1/y - s y (convex on a side of 0) bounded by its values at the
    ends (above) and by its tangent at the clamped minimiser (below)."""
    m = y.g.shape[0]
    lo, hi = yb.lo, yb.hi
    if not yb.finite:
        return unbounded(m)
    if lo > 0:
        sign = 1.0
    elif hi < 0:
        sign, lo, hi = -1.0, -hi, -lo
        y = lin([(-1.0, y)])
    else:
        return None
    s = -1.0 / (lo * hi)
    if not math.isfinite(s) or s == 0:
        s = -1.0 / hi / lo if math.isfinite(-1.0 / hi / lo) else 0.0
    one = _pt(1.0)

    def h(t: Interval) -> Interval:
        return one / t - _pt(s) * t

    hl, hu = h(_pt(lo)), h(_pt(hi))
    top = max(hl.hi, hu.hi)
    star = math.sqrt(-1.0 / s) if s < 0 else hi
    star = min(max(star, lo), hi)
    ps = _pt(star)
    slope = _pt(0.0) - one / ps.square() - _pt(s)  # h'(star)
    base = h(ps)
    bottom = min((base + slope * (_pt(lo) - ps)).lo, (base + slope * (_pt(hi) - ps)).lo)
    out = plus_symbol(lin([(s, y)]), Interval(bottom, top), col)
    return out if sign > 0 else lin([(-1.0, out)])


def product(x: DenseForm, xb: Interval, y: DenseForm, yb: Interval, col: int) -> DenseForm:
    """x * y = cx y + cy x + (x - cx)(y - cy) - cx cy, the last two bounded over the
    enclosures (affine arithmetic's product)."""
    m = x.g.shape[0]
    if not (xb.finite and yb.finite and x.finite and y.finite):
        return unbounded(m)
    cx, cy = x.c, y.c
    dx = Interval(xb.lo, xb.hi) - _pt(cx)
    dy = Interval(yb.lo, yb.hi) - _pt(cy)
    rest = dx * dy - _pt(cx) * _pt(cy)
    return plus_symbol(lin([(cx, y), (cy, x)]), rest, col)


def relu_of(d: DenseForm, db: Interval, col: int) -> DenseForm:
    """max(d, 0) for d in ``db`` with l < 0 < u: lambda d + [0, t], lambda = u / (u - l)
    and t bounding max(d, 0) - lambda d over [l, u] for that float lambda."""
    m = d.g.shape[0]
    lo, hi = db.lo, db.hi
    if not db.finite:
        return unbounded(m)
    lam = hi / (hi - lo)
    lam = min(max(lam, 0.0), 1.0)
    t = max((( _pt(1.0) - _pt(lam)) * _pt(hi)).hi, (_pt(0.0) - _pt(lam) * _pt(lo)).hi, 0.0)
    return plus_symbol(lin([(lam, d)]), Interval(0.0, t), col)


def choice(a: DenseForm, b: DenseForm, diff: Interval, col: int) -> DenseForm:
    """One of a and b, which one unknown: (a + b) / 2 + (a - b) / 2 * (+-1), with
    a - b in ``diff``."""
    m = a.g.shape[0]
    if not diff.finite:
        return unbounded(m)
    t = round_up(max(abs(diff.lo), abs(diff.hi)) / 2)
    return plus_symbol(lin([(0.5, a), (0.5, b)]), Interval(-t, t), col)


__all__ = ["DenseForm", "U", "choice", "const", "lin", "plus_symbol", "point", "product", "reciprocal", "relu_of",
           "scale", "square", "symbol", "unbounded", "up", "zeros"]


def lower_given(f: DenseForm, d: DenseForm) -> float:
    """A lower bound of f over the points where d >= 0 (one linear constraint): the best
    of the Lagrangian bounds min over the box of f - alpha d, alpha >= 0 (the dual of the
    one-constraint LP; its optimum lies at 0 or where alpha g_d meets g_f in a symbol),
    evaluated with the rounding of every float operation subtracted."""
    if not (f.finite and d.finite):
        return -_INF
    gf, gd = f.g, d.g
    # phi(alpha) = f.c - alpha (d.c + d.e) - sum_j |gd_j| |r_j - alpha| (r_j = gf_j / gd_j) - (the
    # symbols d does not hold): concave; its slope -(d.c + d.e) + sum_j |gd_j| sign(r_j - alpha)
    # falls through 0 at a weighted median of the ratios, the maximiser (clamped to alpha >= 0)
    nz = gd != 0
    r = gf[nz] / gd[nz]
    w = np.abs(gd[nz])
    alpha = 0.0
    if r.size:
        order = np.argsort(r, kind="stable")
        r, w = r[order], w[order]
        slope_after = -(d.c + d.e) + float(w.sum()) - 2.0 * np.cumsum(w)  # slope just above r_k
        k = int(np.searchsorted(-slope_after, 0.0))  # first k with slope_after <= 0
        alpha = max(float(r[min(k, r.size - 1)]), 0.0)
    m = gf.shape[0]
    s = float(np.abs(gf - alpha * gd).sum())
    value = f.c - alpha * d.c - alpha * d.e - s - f.e
    mag = up(abs(f.c) + f.e + alpha * (abs(d.c) + d.e) + f.l1() + alpha * d.l1())
    slack = up(4 * (m + 4) * U * mag + 4 * (m + 4) * TINY)
    out = value - slack
    return round_down(out) if math.isfinite(out) else -_INF


#: glibc's tanh is within 1 ulp of the true value (its manual's table); the bounds below
#: step 4 ulps outward, and the relaxation's extreme points carry an explicit slack
_TANH_ULPS = 4
_TANH_SLACK = 1e-12


def _tanh_bounds(x: float) -> tuple[float, float]:
    t = math.tanh(x)
    lo = hi = t
    for _ in range(_TANH_ULPS):
        lo, hi = math.nextafter(lo, -_INF), math.nextafter(hi, _INF)
    return max(lo, -1.0), min(hi, 1.0)


def tanh_interval(xb: Interval) -> Interval:
    """tanh over an enclosure (monotone: its ends), within [-1, 1]."""
    lo = -1.0 if xb.lo == -_INF else _tanh_bounds(xb.lo)[0]
    hi = 1.0 if xb.hi == _INF else _tanh_bounds(xb.hi)[1]
    return Interval(lo, hi)


def tanh_of(x: DenseForm, xb: Interval, col: int) -> DenseForm:
    """tanh(x) for x in ``xb``: the chord slope s and tanh(x) - s x bounded by its values at
    the ends and at its stationary points +-atanh(sqrt(1 - s)) (where sech^2 = s) inside
    [l, u], each tanh value bounded in ulps, the stationary points' float error covered by
    a slack (tanh(x) - s x is flat there: the error is second order)."""
    m = x.g.shape[0]
    if not xb.finite or xb.hi - xb.lo > 1e6:
        return symbol(tanh_interval(xb), col, m)
    lo, hi = xb.lo, xb.hi
    if lo == hi:
        return symbol(tanh_interval(xb), col, m)
    s = (math.tanh(hi) - math.tanh(lo)) / (hi - lo)
    s = min(max(s, 0.0), 1.0)
    pts = [lo, hi]
    if 0.0 < s < 1.0:
        c = math.atanh(math.sqrt(1.0 - s))
        pts += [p for p in (c, -c) if lo < p < hi]
    vals_lo, vals_hi = [], []
    for p in pts:
        tl, th = _tanh_bounds(p)
        sp = _pt(s) * _pt(p)
        vals_lo.append((_pt(tl) - sp).lo)
        vals_hi.append((_pt(th) - sp).hi)
    err = Interval(round_down(min(vals_lo) - _TANH_SLACK), round_up(max(vals_hi) + _TANH_SLACK))
    return plus_symbol(lin([(s, x)]), err, col)

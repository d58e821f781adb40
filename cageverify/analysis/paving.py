"""Reachability of the caged closed loop by box paving: vectorised interval arithmetic.

The states reachable at each step, for every action and lead acceleration, as a union
of boxes over (gap, v, a, v_lead), mapped all at once through the traced step
(:class:`~cageverify.analysis.step_graph.StepGraph`) in outward-rounded interval
arithmetic, split where a cage decision is undecided and merged on a grid. If no box
reaches gap <= 0 within the horizon, the exact real-arithmetic model is proved
collision-free; a box that does is no counterexample (the union over-approximates).
The design and its measured cost: docs/closed_loop.md.
"""

from __future__ import annotations

import contextlib
import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.analysis.interval import Interval
from cageverify.analysis.query import STATE, InitialBox
from cageverify.analysis.step_graph import StepGraph, dependents_of
from cageverify.errors import InternalError

_INF = math.inf
_QUIET = contextlib.nullcontext()  # the evaluation runs under one np.errstate(all="ignore")
_U = 2.0 ** -52  # bounds the relative rounding error of one float operation, with room
_CASE_DEPTH = 0  # default case splits on undecided min/max atoms per linear combination (see _form_iv)

#: merge grids at resolution 1, per state dimension (gap [m], v [m/s], a [m/s^2], v_lead [m/s]):
#: ("geo", c, rho) has cells ~ rho c wide near 0 and ~ rho |x| far from it (relative precision,
#: where TH = gap / v and TTC are decided); ("lin", w) has cells w wide. "fast" is coarse in
#: speed and cheap; "creep" resolves a host crawling off from rest, where TH and TTC blow up.
GRIDS: dict[str, tuple[tuple[Any, ...], ...]] = {
    "fast": (("geo", 1.0, 0.1), ("lin", 1.0), ("lin", 4.0), ("lin", 4.0)),
    "creep": (("geo", 1.0, 0.1), ("geo", 1.0, 0.1), ("lin", 1.0), ("geo", 1.0, 0.1)),
}
#: what :func:`prove` tries, in order, until one proves the horizon: (grid, resolution, case depth)
PORTFOLIO: tuple[tuple[str, float, int], ...] = (("fast", 8.0, 0), ("fast", 4.0, 0), ("creep", 4.0, 1), ("creep", 2.0, 1))


def _grid_coords(x: Arr, grid: Sequence[tuple[Any, ...]], resolution: float) -> Arr:
    """State coordinates (boxes x 4) in cell units of a merge grid."""
    out = np.empty_like(x)
    for j, g in enumerate(grid):
        if g[0] == "geo":
            _, c, rho = g
            out[:, j] = np.sign(x[:, j]) * np.log1p(np.abs(x[:, j]) / c) / (rho * resolution)
        else:
            out[:, j] = x[:, j] / (g[1] * resolution)
    return out


Arr = np.ndarray
Iv = tuple[Arr, Arr]  # (lo, hi), one entry per box
Tri = Arr  # int8: 1 true, 0 false, -1 undecided


def _dn(x: Arr) -> Arr:
    return np.nextafter(x, -_INF)


def _up(x: Arr) -> Arr:
    return np.nextafter(x, _INF)


def _sub_dn(a: Arr, b: Arr) -> Arr:
    """a - b rounded down: the float difference, stepped down only where it is inexact
    (TwoSum's error term), so an exact 0 stays 0."""
    with _QUIET:
        s = a - b
        bb = s - a
        err = (a - (s - bb)) + (-b - bb)
    return np.where(np.isfinite(s) & (err < 0), _dn(s), np.where(np.isnan(s), -_INF, s))


def _sub_up(a: Arr, b: Arr) -> Arr:
    with _QUIET:
        s = a - b
        bb = s - a
        err = (a - (s - bb)) + (-b - bb)
    return np.where(np.isfinite(s) & (err > 0), _up(s), np.where(np.isnan(s), _INF, s))


def _const_iv(x: Fraction) -> tuple[float, float]:
    iv = Interval.of(x)
    return iv.lo, iv.hi


def _mulb(a: Arr, b: Arr) -> Arr:
    with _QUIET:
        p = a * b
    return np.where((a == 0) | (b == 0), 0.0, p)  # a bound of 0 times an unbounded one: 0


def _iv_mul(a: Iv, b: Iv) -> Iv:
    ps = [_mulb(x, y) for x in a for y in b]
    lo = np.minimum(np.minimum(ps[0], ps[1]), np.minimum(ps[2], ps[3]))
    hi = np.maximum(np.maximum(ps[0], ps[1]), np.maximum(ps[2], ps[3]))
    return _dn(lo), _up(hi)


def _iv_square(a: Iv) -> Iv:
    lo, hi = a
    with _QUIET:
        l2, h2 = lo * lo, hi * hi
    out_lo = np.where(lo >= 0, l2, np.where(hi <= 0, h2, 0.0))
    out_hi = np.where(lo >= 0, h2, np.where(hi <= 0, l2, np.maximum(l2, h2)))
    return np.where(out_lo > 0, _dn(out_lo), out_lo), _up(out_hi)


def _iv_recip(b: Iv, positive: bool) -> Iv:
    lo, hi = b
    with _QUIET:
        r_lo = np.where(np.isfinite(hi), 1.0 / hi, 0.0)
        r_hi = np.where(lo == 0, _INF, 1.0 / np.where(lo == 0, 1.0, lo))
    ok = (lo > 0) | (hi < 0) | (positive & (lo >= 0))
    r_lo, r_hi = _dn(r_lo), _up(r_hi)
    return np.where(ok, r_lo, -_INF), np.where(ok, r_hi, _INF)


@dataclass(frozen=True)
class _Linear:
    const: Fraction
    coef: tuple[tuple[int, Fraction], ...]  # (atom node, coefficient)

    @functools.cached_property
    def fcoef(self) -> tuple[tuple[int, float], ...]:
        return tuple((k, float(v)) for k, v in self.coef)

    @functools.cached_property
    def fconst(self) -> float:
        return float(self.const)


@dataclass
class _Form:
    """A linear combination in floats, per box, with its running error bound: ``cabs``
    is the same combination taken in absolute values (|coefficient| chains, never
    cancelling), ``nops`` how many substitutions built it. Every float coefficient then
    lies within (4 nops + 8) U cabs[k] of the exact rational it stands for."""
    coef: dict[int, Any]
    cabs: dict[int, Any]
    const: Any
    kabs: Any
    nops: int = 0


class BatchGraph:
    """The step graph prepared for vectorised interval evaluation (docs/closed_loop.md)."""

    def __init__(self, g: StepGraph) -> None:
        self.g = g
        nodes = g.nodes
        self.lin: dict[int, _Linear] = {}
        forms: dict[int, dict[int, Fraction]] = {}
        consts: dict[int, Fraction] = {}
        for i in g.order:
            n = nodes[i]
            if n.kind != "r":
                continue
            if n.op == "const":
                assert isinstance(n.value, Fraction)
                consts[i], forms[i] = n.value, {}
                continue
            op, args = n.op, n.args
            form: dict[int, Fraction] | None = None
            c0 = Fraction(0)
            if op in ("add", "sub") and all(a in forms for a in args):
                s = 1 if op == "add" else -1
                form = dict(forms[args[0]])
                for k, v in forms[args[1]].items():
                    form[k] = form.get(k, Fraction(0)) + s * v
                c0 = consts[args[0]] + s * consts[args[1]]
            elif op == "neg" and args[0] in forms:
                form = {k: -v for k, v in forms[args[0]].items()}
                c0 = -consts[args[0]]
            elif op == "mul" and any(nodes[a].op == "const" for a in args) and all(a in forms for a in args):
                ci, xi = (args[0], args[1]) if nodes[args[0]].op == "const" else (args[1], args[0])
                k_ = nodes[ci].value
                assert isinstance(k_, Fraction)
                form = {k: k_ * v for k, v in forms[xi].items()}
                c0 = k_ * consts[xi]
            elif op == "div" and nodes[args[1]].op == "const" and args[0] in forms:
                d = nodes[args[1]].value
                assert isinstance(d, Fraction) and d != 0
                form = {k: v / d for k, v in forms[args[0]].items()}
                c0 = consts[args[0]] / d
            if form is None:  # an atom
                forms[i], consts[i] = {i: Fraction(1)}, Fraction(0)
            else:
                form = {k: v for k, v in form.items() if v != 0}
                forms[i], consts[i] = form, c0
                self.lin[i] = _Linear(c0, tuple(sorted(form.items())))
        self.forms = forms
        self.consts = consts
        self.fforms = {k: {a: float(c) for a, c in f.items()} for k, f in forms.items()}
        self.fconsts = {k: float(c) for k, c in consts.items()}
        self._diffs: dict[tuple[int, int], _Linear] = {}
        self._anc: dict[int, frozenset[int]] = {}
        self.guard_conditions = sorted({nodes[i].args[0] for i in g.guards})
        self.case_depth = _CASE_DEPTH

    # ------------------------------------------------------------ structure
    def ancestors(self, x: int) -> frozenset[int]:
        got = self._anc.get(x)
        if got is None:
            seen: set[int] = set()
            stack = [x]
            while stack:
                i = stack.pop()
                if i not in seen:
                    seen.add(i)
                    stack.extend(self.g.nodes[i].args)
            got = self._anc[x] = frozenset(seen)
        return got

    # ------------------------------------------------------------ evaluation
    def evaluate(self, inputs: Sequence[Iv], case_depth: int = _CASE_DEPTH) -> dict[Any, Any]:
        """Every live node's enclosure (real: (lo, hi) arrays) or decision (int8 array).
        ``case_depth``: case splits per linear combination (:meth:`_form_iv`): 1 keeps a
        braking host's speed falling to 0 at the stop clamp, at about twice the cost."""
        self.case_depth = case_depth
        n = len(inputs[0][0])
        vals: dict[Any, Any] = {}
        for j, i in enumerate(self.g.inputs):
            vals[i] = (np.asarray(inputs[j][0], dtype=float), np.asarray(inputs[j][1], dtype=float))
        with np.errstate(all="ignore"):
            self._run(self.g.order, vals, n, frozenset())
        return vals

    def _run(self, order: Sequence[int], vals: dict[Any, Any], n: int, fixed: frozenset[int]) -> None:
        nodes = self.g.nodes
        for i in order:
            if i in fixed or (i in vals and nodes[i].op == "input"):
                continue
            node = nodes[i]
            if node.kind == "b":
                vals[i] = self._bool(i, vals, n)
            else:
                vals[i] = self._real(i, vals, n)

    def _linear_iv(self, lf: _Linear, vals: Mapping[Any, Any], n: int) -> Iv:
        """Enclosure of a linear combination of atoms (see :meth:`_form_iv`)."""
        lin = _Form(dict(lf.fcoef), {k: abs(c) for k, c in lf.fcoef}, lf.fconst, abs(lf.fconst))
        return self._form_iv(self._expand(lin, vals), vals, n, self.case_depth)

    def _add_form(self, f: _Form, arg: int, share: Any, share_abs: Any) -> None:
        """f += share * (arg's combination), in place; cabs += share_abs * |arg's|."""
        for k, v in self.fforms[arg].items():
            f.coef[k] = f.coef.get(k, 0.0) + share * v
            f.cabs[k] = f.cabs.get(k, 0.0) + share_abs * abs(v)
        c = self.fconsts[arg]
        f.const = f.const + share * c
        f.kabs = f.kabs + share_abs * abs(c)
        f.nops += 1

    def _expand(self, f: _Form, vals: Mapping[Any, Any]) -> _Form:
        """Affine pass-through: an atom that is a min, max or where *decided* for a box is
        replaced, for that box, by the combination of the argument it equals, so that
        v + (-v/dt) dt cancels to 0. Highest node first (arguments have lower indices)."""
        f = _Form(dict(f.coef), dict(f.cabs), f.const, f.kabs, f.nops)
        pending = sorted((k for k in f.coef if ("sel", k) in vals), reverse=True)
        while pending:
            m = pending.pop(0)
            sel = vals[("sel", m)]
            if not (sel >= 0).any():
                continue
            c_m, a_m = f.coef[m], f.cabs[m]
            node = self.g.nodes[m]
            choices = (node.args[0], node.args[1]) if node.op != "where" else (node.args[1], node.args[2])
            for which, arg in enumerate(choices):
                mask = sel == which
                if not mask.any():
                    continue
                self._add_form(f, arg, np.where(mask, c_m, 0.0), np.where(mask, a_m, 0.0))
                for k in self.fforms[arg]:
                    if ("sel", k) in vals and k not in pending:
                        pending.append(k)
                        pending.sort(reverse=True)
            f.coef[m] = np.where(sel >= 0, 0.0, c_m)
            f.cabs[m] = np.where(sel >= 0, 0.0, a_m)
        return f

    def _form_iv(self, f: _Form, vals: Mapping[Any, Any], n: int, depth: int) -> Iv:
        """Enclosure of sum(coef[k] * atom k) + const, per box, widened by a running
        error bound: the coefficients' distance from the exact rationals, the products
        and the sums, all within (4 nops + 4 terms + 8) U of the combination taken in
        absolute values.

        Then, up to ``depth`` times, a case split on the undecided min or max atom that
        contributes the most width: c max(p, q) + R = max(c p + R, c q + R) for c > 0
        (min for c < 0, and the other way round for a min), applied only where the sign
        of c is certain. Each case is enclosed with its argument's combination
        substituted, which keeps the correlations a plain atom loses
        (v + max(a', -v/dt) dt = max(v + a' dt, 0): a braking host's speed falls to 0
        instead of keeping its upper bound); the result is intersected with the plain
        enclosure, both being sound."""
        lo = np.full(n, 0.0) + f.const
        hi = np.full(n, 0.0) + f.const
        bound = np.full(n, 0.0) + f.kabs
        terms = 0
        best: int | None = None
        score = 0.0
        for k, c in f.coef.items():
            alo, ahi = vals[k]
            if isinstance(c, float):
                if c == 0:
                    continue
                tl, th = (c * alo, c * ahi) if c > 0 else (c * ahi, c * alo)  # c != 0: no 0 * inf
            else:
                if not c.any():
                    continue
                p1 = np.where(c == 0, 0.0, c * alo)
                p2 = np.where(c == 0, 0.0, c * ahi)
                tl, th = np.minimum(p1, p2), np.maximum(p1, p2)
            terms += 1
            lo = lo + tl
            hi = hi + th
            ca = f.cabs[k]
            bound = bound + np.where(np.asarray(ca) == 0, 0.0, ca * np.maximum(np.abs(alo), np.abs(ahi)))
            sel = vals.get(("sel", k))
            if depth > 0 and sel is not None and self.g.nodes[k].op != "where":
                und = sel == -1
                if und.any():
                    w = np.where(und, th - tl, 0.0)
                    sc = float(np.max(np.where(np.isnan(w), np.inf, w)))
                    if sc > score:
                        best, score = k, sc
        err = (4 * f.nops + 4 * terms + 8) * _U * bound
        lo = _dn(lo - err)
        hi = _up(hi + err)
        lo = np.where(np.isnan(lo), -_INF, lo)
        hi = np.where(np.isnan(hi), _INF, hi)
        if best is None:
            return lo, hi
        node = self.g.nodes[best]
        c_m = np.broadcast_to(np.asarray(f.coef[best], dtype=float), (n,))
        a_m = np.broadcast_to(np.asarray(f.cabs[best], dtype=float), (n,))
        cases: list[Iv] = []
        for arg in node.args[:2]:
            g2 = _Form(dict(f.coef), dict(f.cabs), f.const, f.kabs, f.nops)
            g2.coef[best] = 0.0
            g2.cabs[best] = 0.0
            self._add_form(g2, arg, c_m, a_m)
            cases.append(self._form_iv(self._expand(g2, vals), vals, n, depth - 1))
        (l1, h1), (l2, h2) = cases
        use_max = (node.op == "maximum") == (c_m > 0)
        cl = np.where(use_max, np.maximum(l1, l2), np.minimum(l1, l2))
        ch = np.where(use_max, np.maximum(h1, h2), np.minimum(h1, h2))
        # only where the sign of the exact coefficient is certain
        split = (vals[("sel", best)] == -1) & (np.abs(c_m) > (4 * f.nops + 8) * _U * a_m)
        nlo = np.where(split, np.maximum(lo, cl), lo)
        nhi = np.where(split, np.minimum(hi, ch), hi)
        ok = nlo <= nhi  # both enclose the same value, so they overlap; keep the plain one if not
        return np.where(ok, nlo, lo), np.where(ok, nhi, hi)

    def _real(self, i: int, vals: dict[Any, Any], n: int) -> Iv:
        node = self.g.nodes[i]
        op, args = node.op, node.args
        if op == "const":
            assert isinstance(node.value, Fraction)
            lo, hi = _const_iv(node.value)
            return np.full(n, lo), np.full(n, hi)
        lf = self.lin.get(i)
        if lf is not None:
            return self._linear_iv(lf, vals, n)
        if op == "mul":
            return _iv_square(vals[args[0]]) if args[0] == args[1] else _iv_mul(vals[args[0]], vals[args[1]])
        if op == "div":
            return _iv_mul(vals[args[0]], _iv_recip(vals[args[1]], args[1] in self.g.positive))
        if op in ("maximum", "minimum"):
            (al, ah), (bl, bh) = vals[args[0]], vals[args[1]]
            b_le_a = self._cmp("le", args[1], args[0], vals, n) == 1
            a_le_b = self._cmp("le", args[0], args[1], vals, n) == 1
            big = op == "maximum"
            first = b_le_a if big else a_le_b  # the node equals its first argument
            second = (a_le_b if big else b_le_a) & ~first
            vals[("sel", i)] = np.where(first, 0, np.where(second, 1, -1)).astype(np.int8)
            if big:
                return np.maximum(al, bl), np.maximum(ah, bh)
            return np.minimum(al, bl), np.minimum(ah, bh)
        if op == "where":
            return self._where(i, vals, n)
        raise InternalError(f"no vectorised interval rule for {op}")

    def _cmp(self, op: str, x: int, y: int, vals: Mapping[int, Any], n: int) -> Tri:
        (xl, xh), (yl, yh) = vals[x], vals[y]
        fx, fy = self.forms.get(x), self.forms.get(y)
        dl, dh = _sub_dn(xl, yh), _sub_up(xh, yl)  # the plain difference, rounded outward
        if fx is not None and fy is not None and (x in self.lin or y in self.lin or ("sel", x) in vals
                                                  or ("sel", y) in vals):
            # a combination can cancel what the plain difference counts twice
            lf = self._diffs.get((x, y))
            if lf is None:
                form = dict(fx)
                for k, v in fy.items():
                    form[k] = form.get(k, Fraction(0)) - v
                lf = self._diffs[(x, y)] = _Linear(self.consts[x] - self.consts[y],
                                                  tuple((k, v) for k, v in sorted(form.items()) if v != 0))
            ll, lh = self._linear_iv(lf, vals, n)
            dl, dh = np.maximum(dl, ll), np.minimum(dh, lh)
        if op == "lt":
            t, f = dh < 0, dl >= 0
        else:
            t, f = dh <= 0, dl > 0
        return np.where(t, 1, np.where(f, 0, -1)).astype(np.int8)

    def _bool(self, i: int, vals: dict[Any, Any], n: int) -> Tri:
        node = self.g.nodes[i]
        op, args = node.op, node.args
        if op == "const":
            return np.full(n, 1 if node.value else 0, dtype=np.int8)
        if op in ("lt", "le"):
            return self._cmp(op, args[0], args[1], vals, n)
        v = [vals[a] for a in args]
        if op == "and_":
            return np.where((v[0] == 0) | (v[1] == 0), 0, np.where((v[0] == 1) & (v[1] == 1), 1, -1)).astype(np.int8)
        if op == "or_":
            return np.where((v[0] == 1) | (v[1] == 1), 1, np.where((v[0] == 0) & (v[1] == 0), 0, -1)).astype(np.int8)
        if op == "not_":
            return np.where(v[0] == -1, -1, 1 - v[0]).astype(np.int8)
        if op == "where":
            c, a, b = v
            same = np.where(a == b, a, -1)
            return np.where(c == 1, a, np.where(c == 0, b, same)).astype(np.int8)
        raise InternalError(f"no vectorised rule for boolean {op}")

    def _where(self, i: int, vals: dict[Any, Any], n: int) -> Iv:
        node = self.g.nodes[i]
        c, a, b = node.args
        cv = vals[c]
        vals[("sel", i)] = np.where(cv == 1, 0, np.where(cv == 0, 1, -1)).astype(np.int8)
        (al, ah), (bl, bh) = vals[a], vals[b]
        lo = np.where(cv == 1, al, np.where(cv == 0, bl, np.minimum(al, bl)))
        hi = np.where(cv == 1, ah, np.where(cv == 0, bh, np.maximum(ah, bh)))
        und = cv == -1
        cond = self.g.nodes[c]
        if not und.any() or cond.op not in ("lt", "le"):
            return lo, hi
        x, y = cond.args
        if self.g.nodes[x].kind != "r":
            return lo, hi
        idx = np.nonzero(und)[0]
        sub = {k: _take(v, idx) for k, v in vals.items()}
        m = len(idx)
        parts_lo: list[Arr] = []
        parts_hi: list[Arr] = []
        feas_any = np.zeros(m, dtype=bool)
        for branch, holds in ((a, True), (b, False)):
            env: dict[int, Iv] = {}
            feas = np.ones(m, dtype=bool)
            yl, yh = sub[y]
            if holds:  # x <= y (closed: a superset of x < y)
                self._narrow(x, np.full(m, -_INF), yh, env, sub, feas, 0)
                self._narrow(y, env.get(x, sub[x])[0], np.full(m, _INF), env, sub, feas, 0)
            else:  # x >= y
                self._narrow(x, yl, np.full(m, _INF), env, sub, feas, 0)
                self._narrow(y, np.full(m, -_INF), env.get(x, sub[x])[1], env, sub, feas, 0)
            local = dict(sub)
            local.update(env)
            for k in env:  # a narrowed node stands for itself: no pass-through to its arguments
                local.pop(("sel", k), None)
            region: set[int] = set()
            for k in env:
                region |= dependents_of(self.g, k)
            order = [j for j in self.g.order if j in region and j in self.ancestors(branch)]
            self._run(order, local, m, frozenset(env))
            gl, gh = local[branch]
            pl, ph = sub[branch]
            gl, gh = np.maximum(gl, pl), np.minimum(gh, ph)
            feas &= gl <= gh
            parts_lo.append(np.where(feas, gl, _INF))
            parts_hi.append(np.where(feas, gh, -_INF))
            feas_any |= feas
        rl = np.minimum(parts_lo[0], parts_lo[1])
        rh = np.maximum(parts_hi[0], parts_hi[1])
        plain_l, plain_h = lo[idx], hi[idx]
        rl = np.where(feas_any, np.maximum(rl, plain_l), plain_l)
        rh = np.where(feas_any, np.minimum(rh, plain_h), plain_h)
        lo = lo.copy()
        hi = hi.copy()
        lo[idx], hi[idx] = rl, rh
        return lo, hi

    def _narrow(self, i: int, lo: Arr, hi: Arr, env: dict[int, Iv], base: Mapping[int, Any], feas: Arr,
                depth: int) -> None:
        """Narrow node i to [lo, hi] (per box) and propagate back (docs/closed_loop.md, HC4-revise).
        ``feas`` is cleared where the narrowed enclosure is empty."""
        cur = env.get(i, base.get(i))
        node = self.g.nodes[i]
        if cur is None or node.kind != "r" or node.op == "const":
            if node.op == "const" and cur is not None:
                feas &= (cur[0] <= hi) & (cur[1] >= lo)
            return
        cl, ch = cur
        nl, nh = np.maximum(cl, lo), np.minimum(ch, hi)
        empty = nl > nh
        feas &= ~empty
        nl, nh = np.where(empty, cl, nl), np.where(empty, ch, nh)
        if not ((nl > cl).any() or (nh < ch).any()):
            return
        env[i] = (nl, nh)
        if depth >= 16:
            return
        op, args = node.op, node.args
        m = len(nl)
        inf = np.full(m, _INF)

        def get(j: int) -> Iv:
            v = env.get(j, base.get(j))
            return v if isinstance(v, tuple) else (-inf, inf)

        def push(j: int, lo_: Arr, hi_: Arr) -> None:
            self._narrow(j, lo_, hi_, env, base, feas, depth + 1)

        if op == "add":
            (pl, ph), (ql, qh) = get(args[0]), get(args[1])
            push(args[0], _dn(nl - qh), _up(nh - ql))
            (pl, ph) = get(args[0])
            push(args[1], _dn(nl - ph), _up(nh - pl))
        elif op == "sub":  # x = p - q
            (pl, ph), (ql, qh) = get(args[0]), get(args[1])
            push(args[0], _dn(nl + ql), _up(nh + qh))
            (pl, ph) = get(args[0])
            push(args[1], _dn(pl - nh), _up(ph - nl))
        elif op == "neg":
            push(args[0], -nh, -nl)
        elif op == "mul":
            for k, o in ((0, 1), (1, 0)):
                c = self.g.nodes[args[o]]
                if c.op == "const" and isinstance(c.value, Fraction) and c.value != 0:
                    r = _iv_mul((nl, nh), _const_arr(1 / c.value, m))
                    push(args[k], *r)
                    break
        elif op == "div":
            c = self.g.nodes[args[1]]
            if c.op == "const" and isinstance(c.value, Fraction) and c.value != 0:
                push(args[0], *_iv_mul((nl, nh), _const_arr(c.value, m)))
        elif op == "maximum":  # max(p, q) in [L, U]: both <= U; one that alone can reach L is >= L
            (pl, ph), (ql, qh) = get(args[0]), get(args[1])
            push(args[0], -inf, nh)
            push(args[1], -inf, nh)
            push(args[0], np.where(qh < nl, nl, -inf), inf)
            push(args[1], np.where(ph < nl, nl, -inf), inf)
        elif op == "minimum":
            (pl, ph), (ql, qh) = get(args[0]), get(args[1])
            push(args[0], nl, inf)
            push(args[1], nl, inf)
            push(args[0], -inf, np.where(ql > nh, nh, inf))
            push(args[1], -inf, np.where(pl > nh, nh, inf))


def _const_arr(x: Fraction, m: int) -> Iv:
    lo, hi = _const_iv(x)
    return np.full(m, lo), np.full(m, hi)


def _take(v: Any, idx: Arr) -> Any:
    if isinstance(v, tuple):
        return v[0][idx], v[1][idx]
    return v[idx]


def batch_graph(g: StepGraph) -> BatchGraph:
    """The vectorised evaluator of ``g``, built once and kept on the graph itself."""
    got = g.memo.get("batch")
    if got is None:
        got = g.memo["batch"] = BatchGraph(g)
    assert isinstance(got, BatchGraph)
    return got


# ================================================================= boxes


def initial_boxes(box: InitialBox, splits: tuple[int, int, int] = (1, 1, 1)) -> tuple[Arr, Arr]:
    """Enclosures over (gap, v, a, v_lead) of a grid of sub-boxes of ``box`` (speed x
    headway or gap x closing, split in ``splits`` parts each): their union covers the box."""
    def parts(lo: Fraction, hi: Fraction, k: int) -> list[tuple[Fraction, Fraction]]:
        if lo == hi or k <= 1:
            return [(lo, hi)]
        return [(lo + (hi - lo) * j / k, lo + (hi - lo) * (j + 1) / k) for j in range(k)]

    gap_pair = box.time_headway_s if box.time_headway_s is not None else box.gap_m
    assert gap_pair is not None
    los, his = [], []
    for v in parts(*box.v_host_mps, splits[0]):
        for gp in parts(*gap_pair, splits[1]):
            for cl in parts(*box.closing_mps, splits[2]):
                if box.time_headway_s is not None:
                    sub = InitialBox(v_host_mps=v, time_headway_s=gp, closing_mps=cl, a_host_mps2=box.a_host_mps2)
                else:
                    sub = InitialBox(v_host_mps=v, gap_m=gp, closing_mps=cl, a_host_mps2=box.a_host_mps2)
                g0, g1 = sub.gap_bounds()
                l0, l1 = sub.v_lead_bounds()
                ivs = [Interval.span(g0, g1), Interval.span(*sub.v_host_mps), Interval.span(*sub.a_host_mps2),
                       Interval.span(l0, l1)]
                los.append([x.lo for x in ivs])
                his.append([x.hi for x in ivs])
    return np.array(los, dtype=float), np.array(his, dtype=float)


@dataclass(frozen=True)
class PavingResult:
    proved_steps: int  # steps 1..proved_steps proved collision-free
    horizon_steps: int
    reason: str | None  # why it stopped short (None when the whole horizon is proved)
    max_boxes: int  # the largest union carried between two steps
    evaluations: int  # work spent: boxes mapped through the step plus BATCH_COST per pass
    seconds: float
    resolution: float  # the cell-width factor that was used
    grid: str = "fast"  # the merge grid that was used (GRIDS)
    guard_hit: bool = False  # the wall-clock guard stopped it (not reproducible)

    @property
    def proved(self) -> bool:
        return self.proved_steps >= self.horizon_steps

    def to_json(self) -> dict[str, Any]:
        return {"proved_steps": self.proved_steps, "horizon_steps": self.horizon_steps, "reason": self.reason,
                "max_boxes": self.max_boxes, "evaluations": self.evaluations, "seconds": round(self.seconds, 4),
                "grid": self.grid, "resolution": self.resolution, "guard_hit": self.guard_hit}


def _widths(lo: Arr, hi: Arr, grid: Sequence[tuple[Any, ...]], resolution: float) -> Arr:
    with np.errstate(invalid="ignore"):
        w = _grid_coords(hi, grid, resolution) - _grid_coords(lo, grid, resolution)
    return np.where(np.isnan(w), np.inf, w)


def _split(lo: Arr, hi: Arr, grid: Sequence[tuple[Any, ...]], resolution: float) -> tuple[Arr, Arr]:
    """Bisect every box along its widest dimension, measured in grid cells."""
    dim = np.argmax(_widths(lo, hi, grid, resolution), axis=1)
    r = np.arange(len(lo))
    mid = (lo[r, dim] + hi[r, dim]) / 2
    lo2, hi2 = lo.copy(), hi.copy()
    hi_a = hi.copy()
    hi_a[r, dim] = mid
    lo2[r, dim] = mid
    return np.concatenate([lo, lo2]), np.concatenate([hi_a, hi2])


def _merge(lo: Arr, hi: Arr, grid: Sequence[tuple[Any, ...]], resolution: float) -> tuple[Arr, Arr]:
    """Replace the boxes whose centres share a grid cell by their hull."""
    if len(lo) <= 1:
        return lo, hi
    with np.errstate(invalid="ignore"):
        key = np.floor(_grid_coords((lo + hi) / 2, grid, resolution))
    key = np.where(np.isfinite(key), key, 0).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    k = int(inv.max()) + 1
    mlo = np.full((k, lo.shape[1]), _INF)
    mhi = np.full((k, lo.shape[1]), -_INF)
    np.minimum.at(mlo, inv, lo)
    np.maximum.at(mhi, inv, hi)
    return mlo, mhi


#: [work units] the charge for one vectorised pass over the graph, on top of one unit per box:
#: a pass costs about as much as this many boxes (numpy's per-call overhead), so the budget
#: follows the time a query takes on a given machine, but counts work, never seconds
BATCH_COST = 64


def pave(graph: StepGraph, box: InitialBox, inputs: Mapping[str, Interval], horizon_steps: int, *,
         budget: int, guard_deadline: float | None = None, grid: str = "fast", resolution: float = 4.0, case_depth: int = 0, max_boxes: int = 4000,
         split_depth: int = 3, max_width: float = 4.0,
         initial_splits: tuple[int, int, int] = (2, 2, 2),
         progress: Callable[[int, int], None] | None = None) -> PavingResult:
    """Prove steps 1..horizon_steps collision-free by paving (docs/closed_loop.md), or say
    how far it got. ``inputs``: the enclosures of "action" and "a_lead". ``budget``: at
    most this many work units are spent (a box mapped through the step is one, a pass over
    the graph BATCH_COST more; work, never seconds:
    the answer is the same on any machine); ``guard_deadline``: an optional outer
    wall-clock guard (a result it stops has ``guard_hit``)."""
    start = time.perf_counter()
    bg = batch_graph(graph)
    cells = GRIDS[grid]
    lo, hi = initial_boxes(box, initial_splits)
    a_act, a_lead = inputs["action"], inputs["a_lead"]
    gap_out = [graph.outputs[s] for s in STATE]
    conds = bg.guard_conditions
    evaluations = 0
    peak = len(lo)

    def result(k: int, reason: str | None, guard_hit: bool = False) -> PavingResult:
        return PavingResult(k, horizon_steps, reason, peak, evaluations, time.perf_counter() - start, resolution,
                            grid, guard_hit)

    for k in range(horizon_steps):
        out_lo: list[Arr] = []
        out_hi: list[Arr] = []
        plo, phi = lo, hi
        for depth in range(split_depth + 1):
            m = len(plo)
            cost = m + BATCH_COST
            if evaluations + cost > budget:
                return result(k, f"paving work budget exhausted at step {k + 1}")
            if guard_deadline is not None and time.perf_counter() > guard_deadline:
                return result(k, f"wall-clock guard at step {k + 1}", guard_hit=True)
            ins = [(plo[:, j], phi[:, j]) for j in range(4)]
            ins += [(np.full(m, a_act.lo), np.full(m, a_act.hi)), (np.full(m, a_lead.lo), np.full(m, a_lead.hi))]
            vals = bg.evaluate(ins, case_depth)
            evaluations += cost
            nlo = np.stack([vals[o][0] for o in gap_out], axis=1)
            nhi = np.stack([vals[o][1] for o in gap_out], axis=1)
            bad = ~(nlo[:, 0] > 0)
            und = np.zeros(m, dtype=bool)
            for c in conds:
                und |= vals[c] == -1
            wmax = _widths(plo, phi, cells, resolution).max(axis=1)
            want = ((bad | und) & (wmax > 1) | (wmax > max_width)) & (depth < split_depth)
            if (bad & ~want).any():
                return result(k, f"a box reaches gap <= 0 at step {k + 1} "
                                 f"(the union over-approximates: not a counterexample)")
            out_lo.append(nlo[~want])
            out_hi.append(nhi[~want])
            if not want.any():
                break
            plo, phi = _split(plo[want], phi[want], cells, resolution)
        lo, hi = _merge(np.concatenate(out_lo), np.concatenate(out_hi), cells, resolution)
        if not np.isfinite(lo).all() or not np.isfinite(hi).all():
            return result(k + 1, f"an enclosure became unbounded at step {k + 1}")
        peak = max(peak, len(lo))
        if len(lo) > max_boxes:
            return result(k + 1, f"more than {max_boxes} boxes at step {k + 1}")
        if progress is not None:
            progress(k + 1, len(lo))
    return result(horizon_steps, None)


def prove(graph: StepGraph, box: InitialBox, inputs: Mapping[str, Interval], horizon_steps: int, *,
          budget: int, guard_deadline: float | None = None,
          portfolio: Sequence[tuple[str, float, int]] = PORTFOLIO) -> PavingResult:
    """Run :func:`pave` with each (grid, resolution) of the portfolio until one proves the
    horizon or the ``budget`` (boxes mapped, over the whole portfolio) is spent; the
    result that proved the most steps (its time and work are the whole portfolio's)."""
    start = time.perf_counter()
    best: PavingResult | None = None
    spent = 0
    guard_hit = False
    for grid, res, depth in portfolio:
        if spent >= budget:
            break
        r = pave(graph, box, inputs, horizon_steps, budget=budget - spent, guard_deadline=guard_deadline,
                 grid=grid, resolution=res, case_depth=depth)
        spent += r.evaluations
        guard_hit = guard_hit or r.guard_hit
        if best is None or r.proved_steps > best.proved_steps:
            best = r
        if r.proved or r.guard_hit:
            break
    if best is None:
        best = PavingResult(0, horizon_steps, "no paving budget", 0, 0, 0.0, 0.0, "none")
    return PavingResult(best.proved_steps, best.horizon_steps, best.reason, best.max_boxes, spent,
                        time.perf_counter() - start, best.resolution, best.grid, guard_hit and not best.proved)


__all__ = ["GRIDS", "PORTFOLIO", "BatchGraph", "PavingResult", "batch_graph", "initial_boxes", "pave", "prove"]

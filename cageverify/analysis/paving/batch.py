"""The step graph prepared for vectorised interval evaluation of many boxes at once
(:class:`BatchGraph`): linear combinations kept exact, decisions per box, narrowing
(docs/closed_loop.md)."""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.analysis.interval import (
    ROUNDING_UNIT,
    Arr,
    Iv,
    Tri,
    add_down,
    add_up,
    const_bounds,
    const_boxes,
    iv_div,
    iv_mul,
    iv_square,
    next_down,
    next_up,
    sub_down,
    sub_up,
    take_boxes,
)
from cageverify.analysis.step_graph import StepGraph, dependents_of
from cageverify.errors import InternalError

_INF = math.inf
_CASE_DEPTH = 0  # default case splits on undecided min/max atoms per linear combination (see _form_iv)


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
        err = (4 * f.nops + 4 * terms + 8) * ROUNDING_UNIT * bound
        lo = next_down(lo - err)
        hi = next_up(hi + err)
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
        split = (vals[("sel", best)] == -1) & (np.abs(c_m) > (4 * f.nops + 8) * ROUNDING_UNIT * a_m)
        nlo = np.where(split, np.maximum(lo, cl), lo)
        nhi = np.where(split, np.minimum(hi, ch), hi)
        ok = nlo <= nhi  # both enclose the same value, so they overlap; keep the plain one if not
        return np.where(ok, nlo, lo), np.where(ok, nhi, hi)

    def _real(self, i: int, vals: dict[Any, Any], n: int) -> Iv:
        node = self.g.nodes[i]
        op, args = node.op, node.args
        if op == "const":
            assert isinstance(node.value, Fraction)
            lo, hi = const_bounds(node.value)
            return np.full(n, lo), np.full(n, hi)
        lf = self.lin.get(i)
        if lf is not None:
            return self._linear_iv(lf, vals, n)
        if op == "mul":
            return iv_square(vals[args[0]]) if args[0] == args[1] else iv_mul(vals[args[0]], vals[args[1]])
        if op == "div":
            return iv_div(vals[args[0]], vals[args[1]], args[1] in self.g.positive)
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
        dl, dh = sub_down(xl, yh), sub_up(xh, yl)  # the plain difference, rounded outward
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
        sub = {k: take_boxes(v, idx) for k, v in vals.items()}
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
            push(args[0], sub_down(nl, qh), sub_up(nh, ql))
            (pl, ph) = get(args[0])
            push(args[1], sub_down(nl, ph), sub_up(nh, pl))
        elif op == "sub":  # x = p - q
            (pl, ph), (ql, qh) = get(args[0]), get(args[1])
            push(args[0], add_down(nl, ql), add_up(nh, qh))
            (pl, ph) = get(args[0])
            push(args[1], sub_down(pl, nh), sub_up(ph, nl))
        elif op == "neg":
            push(args[0], -nh, -nl)
        elif op == "mul":
            for k, o in ((0, 1), (1, 0)):
                c = self.g.nodes[args[o]]
                if c.op == "const" and isinstance(c.value, Fraction) and c.value != 0:
                    r = iv_mul((nl, nh), const_boxes(1 / c.value, m))
                    push(args[k], *r)
                    break
        elif op == "div":
            c = self.g.nodes[args[1]]
            if c.op == "const" and isinstance(c.value, Fraction) and c.value != 0:
                push(args[0], *iv_mul((nl, nh), const_boxes(c.value, m)))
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


def batch_graph(g: StepGraph) -> BatchGraph:
    """The vectorised evaluator of ``g``, built once and kept on the graph itself."""
    got = g.memo.get("batch")
    if got is None:
        got = g.memo["batch"] = BatchGraph(g)
    assert isinstance(got, BatchGraph)
    return got


__all__ = ["BatchGraph", "batch_graph"]

"""Reachable sets of the caged loop as zonotopes with an interval remainder.

The set after k steps is ``x = c + G xi + [-r, r]`` over the state (gap, v, a, v_lead),
xi in [-1, 1]^K, together with a box that also contains it (the two are met at every
node). One step interprets the traced step graph (:mod:`cageverify.analysis.step_graph`)
node by node in affine forms (:mod:`cageverify.analysis.reach.forms`) over a table of
symbols: the K carried generators, one symbol per state remainder, one per input (the
policy's action and the lead's acceleration, fresh at every step) and one per
non-linear node. Comparisons are decided on the difference of the two forms, and a
quotient against a constant (the cage's TH and TTC guards) as ``num - K den`` on forms
(the denominator proved positive), so correlated values decide what a box cannot.
After the step the generators are reduced to K (Girard's method: those closest to
axis-aligned go into the remainder), always keeping the initial cell's own symbols, so
the sensitivity of the gap to each initial dimension is known where a proof fails.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.analysis.enclosure import conditional_branches, interval_apply
from cageverify.analysis.interval import Interval, decide_comparison, iv_div, meet
from cageverify.analysis.query import INPUTS, STATE, InitialBox
from cageverify.analysis.reach import forms as F
from cageverify.analysis.reach.forms import DenseForm
from cageverify.analysis.reach.network import FeedForward, forms_through
from cageverify.analysis.step_graph import OBSERVATION_OUTPUTS, StepGraph
from cageverify.errors import InternalError
from cageverify.graph import BOOLEAN_OPS, three_valued

#: the initial cell's symbols, always kept: v, closing, gap (or TH), a
INITIAL_SYMBOLS = ("v_host_mps", "closing_mps", "gap", "a_host_mps2")
_PINNED = len(INITIAL_SYMBOLS)
_NONLINEAR_COLUMNS = {"mul": 1, "div": 2, "maximum": 1, "minimum": 1, "where": 1}


@dataclass(frozen=True)
class Zonotope:
    """States x = c + G xi + [-r, r] (rows in STATE order), all of which also lie in ``box``."""

    c: np.ndarray  # (4,)
    G: np.ndarray  # (4, k): columns 0.._PINNED-1 are the initial cell's symbols
    r: np.ndarray  # (4,) >= 0
    box: tuple[Interval, ...]  # (4,) in STATE order

    def forms(self, m: int) -> list[DenseForm]:
        """The state variables as forms over a table of m >= k + 4 symbols: the
        generators, then one symbol per remainder."""
        k = self.G.shape[1]
        out = []
        for i in range(len(STATE)):
            g = F.zeros(m)
            g[:k] = self.G[i]
            g[k + i] = self.r[i]
            out.append(DenseForm(float(self.c[i]), g, 0.0))
        return out

    def sensitivity(self, var: str = "gap") -> dict[str, float]:
        """|coefficient| of ``var`` on each initial symbol (how much it owes each dimension)."""
        row = self.G[STATE.index(var)]
        return {name: float(abs(row[j])) for j, name in enumerate(INITIAL_SYMBOLS)}


def initial_zonotope(box: InitialBox) -> Zonotope:
    """The initial cell: v, closing, gap (or TH, gap = TH v) and a on their own symbols."""
    m = _PINNED + 1
    vb = Interval.span(*box.v_host_mps)
    v = F.symbol(vb, 0, m)
    cl = F.symbol(Interval.span(*box.closing_mps), 1, m)
    a = F.symbol(Interval.span(*box.a_host_mps2), 3, m)
    if box.gap_m is not None:
        gap = F.symbol(Interval.span(*box.gap_m), 2, m)
    else:
        assert box.time_headway_s is not None
        thb = Interval.span(*box.time_headway_s)
        gap = F.product(F.symbol(thb, 2, m), thb, v, vb, _PINNED)
    v_lead = F.lin([(1.0, v), (-1.0, cl)])
    fs = {"gap": gap, "v": v, "a": a, "v_lead": v_lead}
    exact = {"gap": Interval.span(*box.gap_bounds()), "v": vb, "a": Interval.span(*box.a_host_mps2),
             "v_lead": Interval.span(*box.v_lead_bounds())}
    boxes = []
    for s in STATE:
        got = meet(fs[s].bounds(), exact[s].lo, exact[s].hi)
        boxes.append(exact[s] if got is None else got)
    return Zonotope(np.array([fs[s].c for s in STATE]), np.stack([fs[s].g for s in STATE]),
                    np.array([fs[s].e for s in STATE]), tuple(boxes))


def reduce(c: np.ndarray, G: np.ndarray, r: np.ndarray, box: tuple[Interval, ...], k: int) -> Zonotope:
    """At most k generators: the initial cell's kept, then those farthest from
    axis-aligned (largest |g|_1 - |g|_inf); the rest boxed into the remainder."""
    head, tail = G[:, :_PINNED], G[:, _PINNED:]
    tail = tail[:, np.abs(tail).sum(axis=0) > 0]
    keep = max(k - _PINNED, 0)
    if tail.shape[1] > keep:
        a = np.abs(tail)
        score = a.sum(axis=0) - a.max(axis=0)
        order = np.argsort(-score, kind="stable")
        kept, boxed = tail[:, order[:keep]], tail[:, order[keep:]]
        r = np.array([F.up(F.up(float(r[i])) + F.up(float(np.abs(boxed[i]).sum()))) for i in range(len(r))])
        tail = kept
    return Zonotope(c, np.concatenate([head, tail], axis=1), r, box)


@dataclass(frozen=True)
class _Plan:
    """What one step needs from the graph, computed once per graph."""

    fresh: int  # columns for non-linear nodes
    consts: Mapping[int, Fraction | bool]
    #: the constants' forms per symbol-table size (forms are never changed once made)
    forms: dict[int, dict[int, tuple[DenseForm, Interval]]] = field(default_factory=dict)


def _plan(graph: StepGraph) -> _Plan:
    got: _Plan | None = graph.memo.get("zonotope_plan")
    if got is None:
        fresh = 0
        consts: dict[int, Fraction | bool] = {}
        for i in graph.order:
            n = graph.nodes[i]
            if n.op == "const":
                consts[i] = bool(n.value) if n.kind == "b" else n.value  # type: ignore[assignment]
            elif n.kind == "r":
                fresh += _NONLINEAR_COLUMNS.get(n.op, 0)
        got = graph.memo["zonotope_plan"] = _Plan(fresh, consts)
    return got


class _Step:
    """One step's interpretation of the graph in forms (a fresh column per approximation),
    with the linear facts (forms >= 0 on every point) its relaxations would forget."""

    def __init__(self, graph: StepGraph, m: int, col: int) -> None:
        self.g, self.m, self.col = graph, m, col
        self.form: dict[int, DenseForm] = {}
        self.val: dict[int, Any] = {}  # Interval for a real node, True/False/None for a boolean
        self.cons: list[DenseForm] = []

    def facts(self, ts: list[DenseForm]) -> None:
        """Linear facts (forms >= 0) that hold on every point of the piece, kept for bounds."""
        self.cons.extend(t for t in ts if t.finite)

    def bounds_of(self, f: DenseForm) -> Interval:
        b = f.bounds()
        for d in self.cons:
            lo, hi = F.lower_given(f, d), -F.lower_given(F.lin([(-1.0, f)]), d)
            got = meet(b, lo, hi)
            if got is None:
                raise InternalError("the facts of a step exclude every point")
            b = got
        return b

    def column(self) -> int:
        c = self.col
        if c >= self.m:
            raise InternalError("the step ran out of fresh symbols")
        self.col += 1
        return c

    def set(self, i: int, f: DenseForm, extra: Interval | None = None) -> None:
        b = f.bounds()
        if extra is not None:
            got = meet(b, extra.lo, extra.hi)
            if got is None:
                raise InternalError(f"empty enclosure at node {i}")
            b = got
        self.form[i], self.val[i] = f, b

    def resolve(self, x: int) -> int:
        """x, through the where-nodes whose condition is decided."""
        nodes = self.g.nodes
        while nodes[x].op == "where" and self.val.get(nodes[x].args[0]) in (True, False):
            n = nodes[x]
            x = n.args[1] if self.val[n.args[0]] is True else n.args[2]
        return x

    def margin(self, x: int, y: int) -> DenseForm:
        """A form t with x <= y exactly where t >= 0: y - x, or for a quotient against a
        constant (the cage's TH and TTC guards) K den - num or num - K den (den > 0)."""
        nodes = self.g.nodes
        for q, k, q_left in ((x, y, True), (y, x, False)):
            if nodes[k].op != "const":
                continue
            n = nodes[self.resolve(q)]
            if n.op != "div" or n.args[1] not in self.g.positive:
                continue
            kv = nodes[k].value
            assert isinstance(kv, Fraction)
            t = F.lin([(1.0, self.form[n.args[0]]), (-1.0, F.scale(self.form[n.args[1]], kv))])  # num - K den
            return F.lin([(-1.0, t)]) if q_left else t
        return F.lin([(1.0, self.form[y]), (-1.0, self.form[x])])

    def compare(self, op: str, x: int, y: int) -> tuple[bool | None, DenseForm | None]:
        """x < y (``lt``) or x <= y (``le``) decided, else None with the margin form."""
        got = decide_comparison(op, self.val[x], self.val[y])
        if got is not None:
            return got, None
        t = self.margin(x, y)
        zero = Interval(0.0, 0.0)
        tb = self.bounds_of(t) if self.cons else t.bounds()
        got = decide_comparison(op, zero, tb)  # x op y  <=>  0 op t
        return got, t

    def run(self) -> None:
        nodes, order = self.g.nodes, self.g.order
        for i in order:
            if i in self.val:
                continue
            n = nodes[i]
            op, args = n.op, n.args
            if n.kind == "b":
                if op in ("lt", "le"):
                    self.val[i], _ = self.compare(op, args[0], args[1])
                elif op in BOOLEAN_OPS:
                    self.val[i] = three_valued(op, [self.val[a] for a in args])
                elif op == "where":
                    c, a, b = (self.val[x] for x in args)
                    self.val[i] = a if c is True else b if c is False else (a if a == b else None)
                else:
                    raise InternalError(f"no zonotope rule for boolean {op}")
                continue
            self._real(i, op, args)

    def _real(self, i: int, op: str, args: tuple[int, ...]) -> None:
        nodes, fm, val = self.g.nodes, self.form, self.val
        if op == "add":
            return self.set(i, F.lin([(1.0, fm[args[0]]), (1.0, fm[args[1]])]))
        if op == "sub":
            return self.set(i, F.lin([(1.0, fm[args[0]]), (-1.0, fm[args[1]])]))
        if op == "neg":
            return self.set(i, F.lin([(-1.0, fm[args[0]])]))
        plain = interval_apply(nodes[i], [val[a] for a in args])
        if op == "mul":
            x, y = args
            for a, b in ((x, y), (y, x)):
                if nodes[a].op == "const":
                    return self.set(i, F.scale(fm[b], nodes[a].value), plain)  # type: ignore[arg-type]
            if x == y:
                return self.set(i, F.square(fm[x], val[x], self.column()), plain)
            for a, b in ((x, y), (y, x)):
                if fm[a].is_point():
                    return self.set(i, F.lin([(fm[a].c, fm[b])]), plain)
            return self.set(i, F.product(fm[x], val[x], fm[y], val[y], self.column()), plain)
        if op == "div":
            num, den = args
            if den in self.g.positive:  # proved > 0 for every input: a quotient >= 0 side stays bounded
                plain = Interval.of_batch(iv_div(val[num].batch(), val[den].batch(), positive=True))
            if nodes[den].op == "const":
                kv = nodes[den].value
                assert isinstance(kv, Fraction)
                return self.set(i, F.scale(fm[num], 1 / kv), plain)
            rec = F.reciprocal(fm[den], val[den], self.column())
            if rec is None:
                return self.set(i, F.symbol(plain, self.column(), self.m), plain)
            rb = meet(rec.bounds(), *_recip_bounds(val[den]))
            if rb is None:
                raise InternalError(f"empty enclosure of a reciprocal at node {i}")
            if fm[num].is_point():
                return self.set(i, F.lin([(fm[num].c, rec)]), plain)
            return self.set(i, F.product(fm[num], val[num], rec, rb, self.column()), plain)
        if op in ("maximum", "minimum"):
            x, y = args
            big = op == "maximum"
            iv = decide_comparison("le", val[y], val[x])  # True: y <= x
            if iv is None and decide_comparison("le", val[x], val[y]) is True:
                iv = False
            if iv is None:
                d = F.lin([(1.0, fm[x]), (-1.0, fm[y])])
                db = meet(self.bounds_of(d) if self.cons else d.bounds(), *_diff_bounds(val[x], val[y]))
                if db is None:
                    raise InternalError(f"empty enclosure of a difference at node {i}")
                if db.lo >= 0:
                    iv = True  # y <= x
                elif db.hi <= 0:
                    iv = False  # x <= y
                else:
                    relu = F.relu_of(d, db, self.column())
                    # max(x, y) = y + relu(x - y); min(x, y) = x - relu(x - y)
                    f = F.lin([(1.0, fm[y]), (1.0, relu)]) if big else F.lin([(1.0, fm[x]), (-1.0, relu)])
                    # what the relaxation forgets, kept for the rest of the step as facts of
                    # every point: max(x, y) >= x, y (min <=), the triangle's two sides
                    sgn = 1.0 if big else -1.0
                    self.facts([F.lin([(sgn, f), (-sgn, fm[x])]), F.lin([(sgn, f), (-sgn, fm[y])])])
                    return self.set(i, f, plain)
            pick = (x if big else y) if iv else (y if big else x)
            return self.set(i, fm[pick], plain)
        if op == "where":
            c, a, b = args
            cv = val[c]
            if cv is True or cv is False:
                j = a if cv is True else b
                return self.set(i, fm[j], val[j])
            parts = conditional_branches(self.g, i, val)
            if len(parts) == 1:  # no point takes the other branch
                j, b_j = parts[0]
                return self.set(i, fm[j], b_j)
            plain = parts[0][1].hull(parts[1][1])
            col = self.column()
            db = meet(F.lin([(1.0, fm[a]), (-1.0, fm[b])]).bounds(), *_diff_bounds(val[a], val[b]))
            f = F.choice(fm[a], fm[b], db, col) if db is not None else F.symbol(plain, col, self.m)
            if not f.radius() <= (plain.hi - plain.lo) / 2:
                f = F.symbol(plain, col, self.m)
            return self.set(i, f, plain)
        raise InternalError(f"no zonotope rule for {op}")


def _diff_bounds(x: Interval, y: Interval) -> tuple[float, float]:
    d = x - y
    return d.lo, d.hi


def _recip_bounds(y: Interval) -> tuple[float, float]:
    r = Interval(1.0, 1.0) / y
    return r.lo, r.hi


@dataclass(frozen=True)
class PolicyInLoop:
    """A learned policy in the loop instead of the adversary: its network over the
    traced observation of the pre-step state (:func:`~cageverify.analysis.step_graph.trace_observation`)."""

    network: FeedForward
    observation: StepGraph

    def columns(self) -> int:
        return _plan(self.observation).fresh + self.network.units


def _fill(st: _Step, graph: StepGraph, m: int) -> None:
    """The graph's constants into a step (their forms made once per table size)."""
    plan = _plan(graph)
    cf = plan.forms.get(m)
    if cf is None:
        cf = plan.forms[m] = {i: (F.const(v, m), Interval.of(v)) for i, v in plan.consts.items()
                              if not isinstance(v, bool)}
    for i, v in plan.consts.items():
        if isinstance(v, bool):
            st.val[i] = v
        else:
            st.form[i], st.val[i] = cf[i]


def _start(graph: StepGraph, z: Zonotope, inputs: Mapping[str, Interval], policy: PolicyInLoop | None = None
           ) -> _Step:
    plan = _plan(graph)
    k = z.G.shape[1]
    m = k + len(STATE) + len(INPUTS) + plan.fresh + (policy.columns() if policy is not None else 0)
    st = _Step(graph, m, k + len(STATE) + len(INPUTS))
    _fill(st, graph, m)
    state = z.forms(m)
    for s, i, f in zip(STATE, graph.inputs, state, strict=False):
        st.set(i, f, z.box[STATE.index(s)])
    for j, u in enumerate(INPUTS):
        node = graph.inputs[len(STATE) + j]
        if u == "action" and policy is not None:
            obs = _Step(policy.observation, m, st.col)
            _fill(obs, policy.observation, m)
            for s, i, f in zip(STATE, policy.observation.inputs, state, strict=True):
                obs.set(i, f, z.box[STATE.index(s)])
            obs.run()
            outs = [policy.observation.outputs[o] for o in OBSERVATION_OUTPUTS]
            act, act_box = forms_through(policy.network, [obs.form[o] for o in outs], [obs.val[o] for o in outs],
                                         obs.column)
            st.col = obs.col
            st.set(node, act, act_box)
        else:
            st.set(node, F.symbol(inputs[u], k + len(STATE) + j, m), inputs[u])
    return st


def _outputs(graph: StepGraph, st: _Step) -> list[DenseForm]:
    return [st.form[graph.outputs[s]] for s in STATE]


def _finish(graph: StepGraph, st: _Step, generators: int) -> Zonotope:
    fs = _outputs(graph, st)
    return reduce(np.array([f.c for f in fs]), np.stack([f.g for f in fs]), np.array([f.e for f in fs]),
                  tuple(st.val[graph.outputs[s]] for s in STATE), generators)


def zonotope_step(graph: StepGraph, z: Zonotope, inputs: Mapping[str, Interval], generators: int,
                  policy: PolicyInLoop | None = None) -> tuple[Zonotope, dict[int, Any]]:
    """The states one step after ``z`` for inputs in the given intervals (the action, with
    ``policy``, the policy's output instead), every undecided decision relaxed, reduced to
    at most ``generators`` generators; and every node's enclosure (or decision)."""
    st = _start(graph, z, inputs, policy)
    st.run()
    return _finish(graph, st, generators), st.val

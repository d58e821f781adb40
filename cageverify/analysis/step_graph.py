"""The closed-loop step traced once into an exact graph, the graph every analysis interprets.

:func:`trace_step` runs :func:`~cageverify.sim.loop.closed_loop` (cage on, scripted
lead, a fixed friction) under a recording backend: every operation becomes a
:class:`StepNode` with exact rational constants, so the graph *is* the simulator's step.
It also finds what the encodings rely on: denominators proved positive by z3, the
constants each quotient is compared with, and the where-nodes guarded by a cage segment.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import z3

from cageverify.analysis.query import LOOP_OUTPUT_KEYS, STATE
from cageverify.analysis.z3work import BudgetedSolver, z3_rational
from cageverify.errors import InternalError
from cageverify.ops import ExactOps, Z3Ops
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.lead import LeadParams
from cageverify.sim.loop import RewardParams, closed_loop
from cageverify.spec import CageSpec


@dataclass(frozen=True)
class StepNode:
    op: str
    args: tuple[int, ...] = ()
    value: Fraction | bool | None = None
    kind: str = "r"  # "r" real, "b" boolean


class _Tracer:
    """An Ops backend that records the closed-loop step as a graph, exactly.

    Constants stay rationals; operations on constants are folded with the
    exact semantics of :class:`~cageverify.ops.ExactOps`, so the constant
    ``cage_on``/``emergency``/friction inputs select their branches here.
    """

    name = "bmc-trace"

    def __init__(self) -> None:
        self.nodes: list[StepNode] = []
        self._index: dict[StepNode, int] = {}
        self._exact = ExactOps()

    def _add(self, node: StepNode) -> int:
        idx = self._index.get(node)
        if idx is None:
            idx = len(self.nodes)
            self.nodes.append(node)
            self._index[node] = idx
        return idx

    def input(self, k: int) -> int:
        return self._add(StepNode("input", (), Fraction(k)))

    def _c(self, i: int) -> Fraction | bool | None:
        n = self.nodes[i]
        return n.value if n.op == "const" else None

    def const(self, x: Fraction) -> int:
        return self._add(StepNode("const", (), Fraction(x)))

    def _bconst(self, x: bool) -> int:
        return self._add(StepNode("const", (), bool(x), "b"))

    def posinf(self) -> int:
        return self._add(StepNode("posinf"))

    def _fold(self, op: str, *args: int) -> Any:
        vals = [self._c(a) for a in args]
        if all(v is not None for v in vals) and all(self.nodes[a].op != "posinf" for a in args):
            return getattr(self._exact, op)(*vals)
        return None

    def _real(self, op: str, *args: int) -> int:
        v = self._fold(op, *args)
        if v is not None:
            return self.const(v)
        return self._add(StepNode(op, args))

    def _bool(self, op: str, *args: int) -> int:
        v = self._fold(op, *args)
        if v is not None:
            return self._bconst(v)
        return self._add(StepNode(op, args, kind="b"))

    def add(self, a: int, b: int) -> int:
        if self._c(b) == 0:
            return a
        if self._c(a) == 0:
            return b
        return self._real("add", a, b)

    def sub(self, a: int, b: int) -> int:
        if self._c(b) == 0:
            return a
        return self._real("sub", a, b)

    def mul(self, a: int, b: int) -> int:
        if self._c(a) == 1:
            return b
        if self._c(b) == 1:
            return a
        if (self._c(a) == 0 and self.nodes[b].op != "posinf") or (self._c(b) == 0 and self.nodes[a].op != "posinf"):
            return self.const(Fraction(0))
        return self._real("mul", a, b)

    def div(self, a: int, b: int) -> int:
        if self._c(b) == 0:
            raise InternalError("the traced step divides by the constant 0")
        if self._c(b) == 1:
            return a
        return self._real("div", a, b)

    def neg(self, a: int) -> int:
        return self._real("neg", a)

    def maximum(self, a: int, b: int) -> int:
        return a if a == b else self._real("maximum", a, b)

    def minimum(self, a: int, b: int) -> int:
        return a if a == b else self._real("minimum", a, b)

    def lt(self, a: int, b: int) -> int:
        return self._bool("lt", a, b)

    def le(self, a: int, b: int) -> int:
        return self._bool("le", a, b)

    def and_(self, a: int, b: int) -> int:
        ca, cb = self._c(a), self._c(b)
        if ca is False or cb is False:
            return self._bconst(False)
        if ca is True:
            return b
        if cb is True:
            return a
        return self._bool("and_", a, b)

    def or_(self, a: int, b: int) -> int:
        ca, cb = self._c(a), self._c(b)
        if ca is True or cb is True:
            return self._bconst(True)
        if ca is False:
            return b
        if cb is False:
            return a
        return self._bool("or_", a, b)

    def not_(self, a: int) -> int:
        return self._bool("not_", a)

    def where(self, c: int, a: int, b: int) -> int:
        cv = self._c(c)
        if cv is True:
            return a
        if cv is False:
            return b
        if a == b:
            return a
        return self._add(StepNode("where", (c, a, b), kind=self.nodes[a].kind))

    def is_finite(self, a: int) -> int:
        return self._bconst(True)  # the encoded inputs are reals: the fault path never fires


@dataclass(frozen=True)
class StepGraph:
    """One closed-loop step as an exact graph: inputs ``gap, v, a, v_lead, action, a_lead``."""

    nodes: tuple[StepNode, ...]
    inputs: tuple[int, ...]
    outputs: Mapping[str, int]  # gap, v, a, v_lead of the post-step state
    order: tuple[int, ...]  # the live nodes, topologically
    positive: frozenset[int]  # nodes proved > 0 for every input (denominators)
    bounds: Mapping[int, tuple[Fraction, ...]]  # quotient node -> constants it is compared with
    friction: Fraction
    #: real where-nodes guarded by "x op K": node -> (x, op, K, x on the left)
    guards: Mapping[int, tuple[int, str, Fraction, bool]] = field(default_factory=dict)
    #: for each guarded x: the live nodes whose value depends on x
    depends: Mapping[int, frozenset[int]] = field(default_factory=dict)
    #: tables derived from this graph alone (constants' enclosures, dependents, the
    #: vectorised evaluator), memoised on the graph itself so they live and die with it
    memo: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)


#: traced graphs, keyed by everything that determines them: the cages' content (never the
#: file's hash or the spec's name), the vehicle parameters and the friction. Each graph
#: carries its own derived tables (:attr:`StepGraph.memo`), so nothing derived from a graph
#: is ever keyed by ``id()`` and outlives it.
_GRAPHS: dict[tuple[str, str, Fraction], StepGraph] = {}
GRAPH_CACHE_MAX = 64  # the most graphs kept (the oldest goes first)


def vehicle_key(params: VehicleParams) -> str:
    """The vehicle parameters as a cache key (their JSON, keys sorted)."""
    return json.dumps(params.to_json(), sort_keys=True)


def trace_step(spec: CageSpec, friction: Fraction, params: VehicleParams) -> StepGraph:
    """Record :func:`closed_loop` (cage on, scripted lead) at a fixed friction (memoised)."""
    key = (spec.content_digest, vehicle_key(params), Fraction(friction))
    got = _GRAPHS.get(key)
    if got is None:
        while len(_GRAPHS) >= GRAPH_CACHE_MAX:  # drop the oldest (dicts keep insertion order)
            del _GRAPHS[next(iter(_GRAPHS))]
        got = _GRAPHS[key] = _trace_step(spec, Fraction(friction), params)
    return got


def clear_graph_cache() -> None:
    """Forget every memoised graph (tests compare against a cold start)."""
    _GRAPHS.clear()


def _trace_step(spec: CageSpec, friction: Fraction, params: VehicleParams) -> StepGraph:
    tr = _Tracer()
    ins = [tr.input(i) for i in range(6)]
    gap, v, a, v_lead, action, a_lead = ins
    one = tr.const(Fraction(1))
    out = closed_loop(tr, spec, params, RewardParams(), gap, v, a, v_lead, action, a_lead,
                      one, tr.const(friction), one, lead=LeadParams())
    outputs = {k: int(out[LOOP_OUTPUT_KEYS[k]]) for k in STATE}
    live: set[int] = set()
    stack = list(outputs.values())
    while stack:
        i = stack.pop()
        if i in live:
            continue
        live.add(i)
        stack.extend(tr.nodes[i].args)
    order = tuple(sorted(live))
    for i in order:
        if tr.nodes[i].op == "posinf":
            raise InternalError("+inf reaches the encoded state of the closed-loop step")
    nodes = tuple(tr.nodes)
    positive = _positive_denominators(nodes, order, ins)
    bounds = _quotient_bounds(nodes, order, positive)
    guards, depends = _segment_guards(nodes, order)
    return StepGraph(nodes, tuple(ins), outputs, order, positive, bounds, friction, guards, depends)


def _segment_guards(nodes: Sequence[StepNode], order: Sequence[int]
            ) -> tuple[dict[int, tuple[int, str, Fraction, bool]], dict[int, frozenset[int]]]:
    """Real where-nodes whose condition compares a node with a constant (a cage segment)."""
    guards: dict[int, tuple[int, str, Fraction, bool]] = {}
    for i in order:
        n = nodes[i]
        if n.op != "where" or n.kind != "r":
            continue
        c = nodes[n.args[0]]
        if c.op not in ("lt", "le"):
            continue
        x, y = c.args
        if nodes[y].op == "const" and nodes[x].op != "const":
            guards[i] = (x, c.op, nodes[y].value, True)  # type: ignore[assignment]
        elif nodes[x].op == "const" and nodes[y].op != "const":
            guards[i] = (y, c.op, nodes[x].value, False)  # type: ignore[assignment]
    depends: dict[int, frozenset[int]] = {}
    for x in {g[0] for g in guards.values()}:
        dep = {x}
        for i in order:
            if i > x and any(a in dep for a in nodes[i].args):
                dep.add(i)
        depends[x] = frozenset(dep)
    return guards, depends


def _exact_z3_terms(nodes: Sequence[StepNode], order: Sequence[int], leaves: Mapping[int, Any]) -> dict[int, Any]:
    """The graph's exact z3 terms (real division and products) over the given leaves."""
    z = Z3Ops()
    t: dict[int, Any] = dict(leaves)
    for i in order:
        if i in t:
            continue
        n = nodes[i]
        if n.op == "const":
            t[i] = z3.BoolVal(bool(n.value)) if n.kind == "b" else z3_rational(n.value)  # type: ignore[arg-type]
        elif n.op in ("input", "posinf"):
            raise InternalError(f"unbound leaf {n.op} in the step graph")
        else:
            t[i] = getattr(z, n.op)(*(t[a] for a in n.args))
    return t


def _subgraph(nodes: Sequence[StepNode], root: int) -> list[int]:
    seen: set[int] = set()
    stack = [root]
    while stack:
        i = stack.pop()
        if i not in seen:
            seen.add(i)
            stack.extend(nodes[i].args)
    return sorted(seen)


_POSITIVITY_RLIMIT = 200_000  # [z3 resource units] per denominator (a linear check, ~1e3 used)


def _positive_denominators(nodes: Sequence[StepNode], order: Sequence[int], ins: Sequence[int]) -> frozenset[int]:
    """Denominators of live divisions that are > 0 for *every* real input, proved by z3.

    The rules guard each denominator (``where(0 < v, v, 1)``); the proof makes
    the exact comparison encoding of a quotient independent of trusting that.
    """
    leaves = {i: z3.Real(f"in{j}") for j, i in enumerate(ins)}
    out: set[int] = set()
    for i in order:
        n = nodes[i]
        if n.op != "div" or nodes[n.args[1]].op == "const":
            continue
        den = n.args[1]
        sub = _subgraph(nodes, den)
        if any(nodes[j].op in ("mul", "div") for j in sub):
            continue  # keep the check linear and instant
        terms = _exact_z3_terms(nodes, sub, leaves)
        # a work budget, never seconds: the set decides the encoding, so it must not
        # depend on how busy the machine is (a check that runs out only loses precision)
        s = BudgetedSolver(_POSITIVITY_RLIMIT)
        s.add(z3.Not(terms[den] > 0))
        if s.check() == z3.unsat:
            out.add(den)
    return frozenset(out)


def quotient_leaves(nodes: Sequence[StepNode], i: int) -> Iterator[int]:
    """The divisions node i is, or selects between through where-nodes."""
    n = nodes[i]
    if n.op == "div":
        yield i
    elif n.op == "where":
        yield from quotient_leaves(nodes, n.args[1])
        yield from quotient_leaves(nodes, n.args[2])


def _quotient_bounds(nodes: Sequence[StepNode], order: Sequence[int], positive: frozenset[int]
                     ) -> dict[int, tuple[Fraction, ...]]:
    """For every quotient with a positive denominator: the constants it is compared with."""
    found: dict[int, set[Fraction]] = {}
    for i in order:
        n = nodes[i]
        if n.op not in ("lt", "le"):
            continue
        x, y = n.args
        for var, cst in ((x, y), (y, x)):
            c = nodes[cst]
            if c.op == "const" and isinstance(c.value, Fraction):
                for leaf in quotient_leaves(nodes, var):
                    if nodes[leaf].args[1] in positive:
                        found.setdefault(leaf, set()).add(c.value)
    return {k: tuple(sorted(v)) for k, v in found.items()}


def dependents_of(g: StepGraph, x: int) -> frozenset[int]:
    """The live nodes whose value depends on node x (x included), memoised on the graph."""
    table: dict[int, frozenset[int]] = g.memo.setdefault("dependents", {})
    dep = table.get(x)
    if dep is None:
        d = {x}
        for i in g.order:
            if i > x and any(a in d for a in g.nodes[i].args):
                d.add(i)
        dep = table[x] = frozenset(d)
    return dep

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
from cageverify.graph import GraphNode, GraphRecorder, live_nodes
from cageverify.ops import Z3Ops
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.lead import LeadParams
from cageverify.sim.loop import RewardParams, closed_loop, observation
from cageverify.spec import CageSpec

#: a node of the step graph: the recorder's node (rational constants, kind "r" or "b")
StepNode = GraphNode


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
_GRAPHS: dict[tuple[str, str, Fraction, bool], StepGraph] = {}
GRAPH_CACHE_MAX = 64  # the most graphs kept (the oldest goes first)


def vehicle_key(params: VehicleParams) -> str:
    """The vehicle parameters as a cache key (their JSON, keys sorted)."""
    return json.dumps(params.to_json(), sort_keys=True)


def trace_step(spec: CageSpec, friction: Fraction, params: VehicleParams, *, cage: bool = True) -> StepGraph:
    """Record :func:`closed_loop` (cage on, or off with ``cage=False``; scripted lead) at a
    fixed friction (memoised)."""
    key = (spec.content_digest, vehicle_key(params), Fraction(friction), bool(cage))
    got = _GRAPHS.get(key)
    if got is None:
        while len(_GRAPHS) >= GRAPH_CACHE_MAX:  # drop the oldest (dicts keep insertion order)
            del _GRAPHS[next(iter(_GRAPHS))]
        got = _GRAPHS[key] = _trace_step(spec, Fraction(friction), params, cage)
    return got


#: the observation's outputs, in the order a policy reads them (cageverify.sim.loop.observation)
OBSERVATION_OUTPUTS = ("v", "a", "v_rel", "th")


def trace_observation(th_cap_s: Fraction) -> StepGraph:
    """Record :func:`~cageverify.sim.loop.observation` (what a policy sees of a state:
    speed, acceleration, closing speed, headway capped at ``th_cap_s``, clipped to the
    observation box) as a graph over the inputs gap, v, a, v_lead, with the same tables
    as a step's (positive denominators, guards); ``friction`` is unused (0)."""
    key = ("observation", "", Fraction(th_cap_s), True)
    got = _GRAPHS.get(key)
    if got is None:
        tr = GraphRecorder(exact=True)
        ins = [tr.input() for _ in range(4)]
        obs = observation(tr, ins[0], ins[1], ins[2], ins[3], Fraction(th_cap_s))
        outputs = {k: int(x) for k, x in zip(OBSERVATION_OUTPUTS, obs, strict=True)}
        order = tuple(sorted(live_nodes(tr.nodes, list(outputs.values()))))
        nodes = tuple(tr.nodes)
        positive = _positive_denominators(nodes, order, ins)
        guards, depends = _segment_guards(nodes, order)
        got = _GRAPHS[key] = StepGraph(nodes, tuple(ins), outputs, order, positive,
                                       _quotient_bounds(nodes, order, positive), Fraction(0), guards, depends)
    return got


def clear_graph_cache() -> None:
    """Forget every memoised graph (tests compare against a cold start)."""
    _GRAPHS.clear()


def _trace_step(spec: CageSpec, friction: Fraction, params: VehicleParams, cage: bool = True) -> StepGraph:
    tr = GraphRecorder(exact=True)
    ins = [tr.input() for _ in range(6)]
    gap, v, a, v_lead, action, a_lead = ins
    one = tr.const(Fraction(1))
    out = closed_loop(tr, spec, params, RewardParams(), gap, v, a, v_lead, action, a_lead,
                      one, tr.const(friction), one if cage else tr.const(Fraction(0)), lead=LeadParams())
    outputs = {k: int(out[LOOP_OUTPUT_KEYS[k]]) for k in STATE}
    order = tuple(sorted(live_nodes(tr.nodes, list(outputs.values()))))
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

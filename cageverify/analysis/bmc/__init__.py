"""Bounded model checking of the caged closed loop: is a collision reachable within N steps?

The policy and the lead are both adversaries; the host follows the simulator's own
closed-loop step. What each verdict means, how a query is decided and what z3
manages are in docs/closed_loop.md. The package: :mod:`~.encoding` (the transition
system in z3), :mod:`~.unrolling` (deciding it incrementally), :mod:`~.falsifiers`
(adversaries in the simulator), :mod:`~.counterexample` (replay and exact
certificates), :mod:`~.pipeline` (one query, method by method) and :mod:`~.invariant`
(one-step induction, unbounded). The query's types, the step graph, the intervals and
the enclosures live beside it in :mod:`cageverify.analysis` (``query``, ``step_graph``,
``interval``, ``enclosure``), so that :mod:`~cageverify.analysis.paving` needs nothing
from here.
"""

from __future__ import annotations

from cageverify.analysis.bmc.counterexample import (
    Counterexample,
    CounterexampleReplay,
    certify_collision,
    load_counterexample,
    replay,
    write_counterexample,
)
from cageverify.analysis.bmc.encoding import ENCODING_VERSION, TransitionSystem
from cageverify.analysis.bmc.falsifiers import clear_simulator_cache, falsify, search_falsify
from cageverify.analysis.bmc.invariant import (
    INVARIANT_RLIMIT,
    InvariantCandidate,
    InvariantDomain,
    InvariantFn,
    InvariantResult,
    check_invariant,
    headway_candidate,
    render_invariant,
    stopping_candidate,
)
from cageverify.analysis.bmc.pipeline import BmcResult, bmc, interval_proof, render_result
from cageverify.analysis.bmc.unrolling import UnrollOutcome, decide
from cageverify.analysis.enclosure import interval_step
from cageverify.analysis.interval import Interval
from cageverify.analysis.query import (
    INPUTS,
    STATE,
    BmcConfig,
    BmcInputError,
    InitialBox,
    LeadBounds,
    budget_json,
    check_friction,
    query_seed,
    stopping_horizon_steps,
)
from cageverify.analysis.step_graph import StepGraph, clear_graph_cache, trace_step


def clear_caches() -> None:
    """Forget every memoised graph and simulator (tests compare against a cold start)."""
    clear_graph_cache()
    clear_simulator_cache()


__all__ = [
    "ENCODING_VERSION",
    "INPUTS",
    "INVARIANT_RLIMIT",
    "STATE",
    "BmcConfig",
    "BmcInputError",
    "BmcResult",
    "Counterexample",
    "CounterexampleReplay",
    "InitialBox",
    "Interval",
    "InvariantCandidate",
    "InvariantDomain",
    "InvariantFn",
    "InvariantResult",
    "LeadBounds",
    "StepGraph",
    "TransitionSystem",
    "UnrollOutcome",
    "bmc",
    "budget_json",
    "certify_collision",
    "check_friction",
    "check_invariant",
    "clear_caches",
    "decide",
    "falsify",
    "headway_candidate",
    "interval_proof",
    "interval_step",
    "load_counterexample",
    "query_seed",
    "render_invariant",
    "render_result",
    "replay",
    "search_falsify",
    "stopping_candidate",
    "stopping_horizon_steps",
    "trace_step",
    "write_counterexample",
]

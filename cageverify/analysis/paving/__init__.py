"""Reachability of the caged closed loop by box paving: vectorised interval arithmetic.

The states reachable at each step, for every action and lead acceleration, as a union
of boxes over (gap, v, a, v_lead), mapped all at once through the traced step
(:class:`~cageverify.analysis.step_graph.StepGraph`) in outward-rounded interval
arithmetic, split where a cage decision is undecided and merged on a grid. If no box
reaches gap <= 0 within the horizon, the exact real-arithmetic model is proved
collision-free; a box that does is no counterexample (the union over-approximates).
The design and its measured cost: docs/closed_loop.md.

The modules: ``arrays`` (outward-rounded interval operations on arrays of boxes),
``batch`` (the step graph evaluated over all boxes at once), ``pave`` (the boxes: split,
merged, mapped to the horizon); this package re-exports their public names.
"""

from __future__ import annotations

from cageverify.analysis.paving.batch import BatchGraph, batch_graph
from cageverify.analysis.paving.pave import (
    BATCH_COST,
    GRIDS,
    PORTFOLIO,
    PavingResult,
    initial_boxes,
    pave,
    prove,
)

__all__ = ["BATCH_COST", "GRIDS", "PORTFOLIO", "BatchGraph", "PavingResult", "batch_graph", "initial_boxes", "pave",
           "prove"]

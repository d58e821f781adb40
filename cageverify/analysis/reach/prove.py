"""A query proved by zonotope reachability, the initial cell refined where it fails.

:func:`reach` maps one initial cell through the horizon and stops at the first step
whose gap is not surely positive. :func:`prove` splits a cell that fails on the
dimension the gap's enclosure owes most to (its coefficient on that dimension's
symbol), largest cells first, until every piece is proved or the budget of runs is
spent. An unproved query reports the largest proved sub-cells, so a user learns
which part of the cell *is* safe. It only ever proves: a failed run says nothing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from fractions import Fraction
from typing import Any

from cageverify.analysis.interval import Interval
from cageverify.analysis.query import InitialBox
from cageverify.analysis.reach.zonotope import (
    INITIAL_SYMBOLS,
    PolicyInLoop,
    Zonotope,
    initial_zonotope,
    zonotope_step,
)
from cageverify.analysis.step_graph import StepGraph

DEFAULT_GENERATORS = 16  # generators kept after each step (the initial cell's 4 among them)
DEFAULT_CELLS = 32  # runs of one query's refinement (a run maps one cell through the horizon)


@dataclass(frozen=True)
class ReachRun:
    """One cell mapped through the horizon."""

    proved_steps: int  # gap > 0 proved at steps 1..proved_steps
    last: Zonotope  # the set where it failed, or at the horizon


def reach(graph: StepGraph, box: InitialBox, inputs: Mapping[str, Interval], horizon_steps: int, *,
          generators: int = DEFAULT_GENERATORS, policy: PolicyInLoop | None = None) -> ReachRun:
    """Map ``box`` through up to ``horizon_steps`` steps; stop where gap > 0 is not proved.
    With ``policy`` the action is the policy's (its network over the observation)."""
    z = initial_zonotope(box)
    for k in range(1, horizon_steps + 1):
        z, _ = zonotope_step(graph, z, inputs, generators, policy)
        if not z.box[0].lo > 0:
            return ReachRun(k - 1, z)
    return ReachRun(horizon_steps, z)


_FIELDS = {"v_host_mps": "v_host_mps", "closing_mps": "closing_mps", "a_host_mps2": "a_host_mps2"}


def _gap_field(box: InitialBox) -> str:
    return "gap_m" if box.gap_m is not None else "time_headway_s"


def _width(box: InitialBox, name: str) -> Fraction:
    field = _gap_field(box) if name == "gap" else _FIELDS[name]
    lo, hi = getattr(box, field)
    return hi - lo


def _magnitude(box: InitialBox, name: str) -> Fraction:
    field = _gap_field(box) if name == "gap" else _FIELDS[name]
    lo, hi = getattr(box, field)
    return max(abs(lo), abs(hi))


def split(box: InitialBox, name: str) -> tuple[InitialBox, InitialBox]:
    """The two halves of ``box`` along one initial dimension (exact rational midpoint)."""
    field = _gap_field(box) if name == "gap" else _FIELDS[name]
    lo, hi = getattr(box, field)
    mid = (lo + hi) / 2
    return replace(box, **{field: (lo, mid)}), replace(box, **{field: (mid, hi)})


def _volume(box: InitialBox) -> Fraction:
    out = Fraction(1)
    for name in INITIAL_SYMBOLS:
        w = _width(box, name)
        out *= w if w > 0 else 1
    return out


@dataclass(frozen=True)
class ReachProof:
    """The outcome of :func:`prove` on one query."""

    proved: bool
    proved_steps: int  # the least proved steps over the parts not proved (the horizon if proved)
    runs: int  # work spent: cells mapped through the horizon
    proved_cells: tuple[InitialBox, ...]  # proved sub-cells, largest first
    open_cells: tuple[tuple[InitialBox, int], ...]  # the parts left, with the steps each proved
    reason: str | None

    def to_json(self) -> dict[str, Any]:
        return {"proved": self.proved, "proved_steps": self.proved_steps, "runs": self.runs,
                "proved_cells": [b.to_json() for b in self.proved_cells[:8]],
                "proved_cell_count": len(self.proved_cells),
                "open_cells": [{"box": b.to_json(), "proved_steps": k} for b, k in self.open_cells[:8]],
                "open_cell_count": len(self.open_cells), "reason": self.reason}


def prove(graph: StepGraph, box: InitialBox, inputs: Mapping[str, Interval], horizon_steps: int, *,
          generators: int = DEFAULT_GENERATORS, cells: int = DEFAULT_CELLS,
          policy: PolicyInLoop | None = None) -> ReachProof:
    """Prove gap > 0 at steps 1..N for every state of ``box`` (refining it), within
    ``cells`` runs. Deterministic: the order of the work is fixed by the box alone."""
    todo: list[tuple[InitialBox, int]] = [(box, 0)]  # (cell, steps its parent proved)
    proved: list[InitialBox] = []
    left: list[tuple[InitialBox, int]] = []
    runs = 0
    while todo:
        todo.sort(key=lambda t: -_volume(t[0]))  # stable: ties keep their order
        cell, _ = todo.pop(0)
        if runs >= cells:
            left.append((cell, _))
            continue
        run = reach(graph, cell, inputs, horizon_steps, generators=generators, policy=policy)
        runs += 1
        if run.proved_steps >= horizon_steps:
            proved.append(cell)
            continue
        wide = [n for n in INITIAL_SYMBOLS if _width(cell, n) > 0]
        if not wide:  # a point: the inputs alone defeat it
            left.append((cell, run.proved_steps))
            continue
        sens = run.last.sensitivity("gap")
        owed = [n for n in wide if math.isfinite(sens[n]) and sens[n] > 0]
        if owed:  # the dimension the gap's enclosure owes most
            best = max(owed, key=lambda n: sens[n])
        else:  # the set blew up (no usable coefficients): the widest dimension, relative to its size
            best = max(wide, key=lambda n: _width(cell, n) / max(_magnitude(cell, n), Fraction(1)))
        a, b = split(cell, best)
        todo.extend([(a, run.proved_steps), (b, run.proved_steps)])
    proved.sort(key=lambda b: -_volume(b))
    if not left:
        return ReachProof(True, horizon_steps, runs, tuple(proved), (), None)
    least = min(k for _, k in left)
    if len(left) == 1 and left[0][0] is box:
        reason = f"the zonotope proves gap > 0 for {least} steps only (a point: nothing to split)"
    elif runs >= cells:
        reason = (f"refinement budget of {cells} runs spent: {len(proved)} sub-cells proved, "
                  f"{len(left)} open (the least proved {least} steps)")
    else:
        reason = f"{len(left)} sub-cells cannot be split further (the least proved {least} steps)"
    return ReachProof(False, least, runs, tuple(proved), tuple(left), reason)


__all__ = ["DEFAULT_CELLS", "DEFAULT_GENERATORS", "ReachProof", "ReachRun", "prove", "reach", "split"]

"""Box paving of the caged closed loop: the reachable states as a union of boxes, mapped
through :class:`~cageverify.analysis.paving.batch.BatchGraph`, split where a cage
decision is undecided and merged on a grid, until the horizon is proved or the work
budget is spent."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from cageverify.analysis.interval import Arr, Interval
from cageverify.analysis.paving.batch import batch_graph
from cageverify.analysis.query import STATE, InitialBox
from cageverify.analysis.step_graph import StepGraph

_INF = math.inf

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


__all__ = ["BATCH_COST", "GRIDS", "PORTFOLIO", "PavingResult", "initial_boxes", "pave", "prove"]

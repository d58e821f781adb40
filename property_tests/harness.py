"""Small helpers the suites share: run a batch, read a row, compare bits."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from cageverify import runtime
from cageverify.spec import CageSpec
from property_tests.strategies import Sample, Width

#: the float outputs of a runtime.CageResult, besides the per-cage demands
FLOAT_FIELDS = ("time_headway_s", "time_to_collision_s", "demand", "throttle", "brake", "action")
BOOL_FIELDS = ("intervened", "fault")


def dtype_of(width: Width) -> Any:
    return np.float32 if width == 32 else np.float64


def columns(batch: Sequence[Sample], width: Width = 64) -> tuple[np.ndarray, ...]:
    """(gap, v_host, v_lead, action) as arrays of the width."""
    dt = dtype_of(width)
    with np.errstate(over="ignore"):
        return (np.array([s.state.gap_m for s in batch], dt),
                np.array([s.state.v_host_mps for s in batch], dt),
                np.array([s.state.v_lead_mps for s in batch], dt),
                np.array([s.action for s in batch], dt))


def run_numpy(cages: CageSpec, batch: Sequence[Sample], width: Width = 64) -> runtime.CageResult:
    return runtime.evaluate(cages, *columns(batch, width))


def run_torch(cages: CageSpec, batch: Sequence[Sample], width: Width = 64) -> runtime.CageResult:
    import torch

    dt = torch.float32 if width == 32 else torch.float64
    return runtime.evaluate(cages, *(torch.from_numpy(c).to(dt) for c in columns(batch, width)))


def as_numpy(x: Any) -> np.ndarray:
    if type(x).__module__.startswith("torch"):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def row(res: runtime.CageResult, i: int) -> dict[str, Any]:
    """Sample ``i`` of a result as Python values (cage demands under ``cage:<name>``)."""
    out: dict[str, Any] = {k: float(as_numpy(getattr(res, k)).reshape(-1)[i]) for k in FLOAT_FIELDS}
    out.update({k: bool(as_numpy(getattr(res, k)).reshape(-1)[i]) for k in BOOL_FIELDS})
    out.update({f"cage:{k}": float(as_numpy(v).reshape(-1)[i]) for k, v in res.cage_brake.items()})
    return out


def saturate(a: float) -> float:
    """The policy action saturated to [-1, 1], in float (exact: no rounding)."""
    return min(max(a, -1.0), 1.0)


def policy_brake(a: float) -> float:
    """b_pi = max(-a, 0) of the saturated action (exact in float)."""
    return max(-saturate(a), 0.0)


def bits(x: Any) -> np.ndarray:
    """The bit patterns of a float array, for bit-exact comparisons (NaNs included)."""
    arr = np.ascontiguousarray(as_numpy(x))
    return arr.view(np.uint64 if arr.dtype == np.float64 else np.uint32)


def same_bits(a: Any, b: Any) -> bool:
    a_, b_ = as_numpy(a), as_numpy(b)
    return a_.dtype == b_.dtype and a_.shape == b_.shape and bool(np.array_equal(bits(a_), bits(b_)))


def float_eq(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def outputs(res: runtime.CageResult) -> dict[str, np.ndarray]:
    """Every output of a result as a flat numpy array (cage demands as ``cage:<name>``)."""
    out = {k: as_numpy(getattr(res, k)).reshape(-1) for k in FLOAT_FIELDS + BOOL_FIELDS}
    out.update({f"cage:{k}": as_numpy(v).reshape(-1) for k, v in res.cage_brake.items()})
    return out


def identical(a: Any, b: Any) -> bool:
    """Same shape, dtype and bits (booleans: same values)."""
    a_, b_ = as_numpy(a), as_numpy(b)
    if a_.dtype == bool or b_.dtype == bool:
        return a_.dtype == b_.dtype and bool(np.array_equal(a_, b_))
    return same_bits(a_, b_)

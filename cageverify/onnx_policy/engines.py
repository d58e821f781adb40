"""The two engines (onnxruntime and the importer) and the cross-check between them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.onnx_policy.graph import Array, OnnxGraph
from cageverify.onnx_policy.model import (
    CROSS_CHECK_ATOL,
    CROSS_CHECK_RTOL,
    OnnxModelError,
    one_line,
    read_model,
)

log = logging.getLogger(__name__)


def onnxruntime_version() -> str | None:
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    return str(ort.__version__)


class OrtEngine:
    """An onnxruntime session: CPU, one thread, sequential, deterministic compute."""

    def __init__(self, model_bytes: bytes, source: str | Path) -> None:
        import onnxruntime as ort

        self.source = str(source)
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.use_deterministic_compute = True
        so.log_severity_level = 3  # errors only: legacy-opset warnings are reported as refusals instead
        self.session = ort.InferenceSession(model_bytes, sess_options=so, providers=["CPUExecutionProvider"])
        self.output_names = tuple(o.name for o in self.session.get_outputs())

    def run(self, feeds: Mapping[str, Any], outputs: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        want = list(outputs) if outputs is not None else list(self.output_names)
        try:
            res = self.session.run(want, dict(feeds))
        except Exception as err:  # onnxruntime raises its own exception types
            raise OnnxModelError(self.source, "onnxruntime", one_line(err)) from None
        return {n: np.asarray(v) for n, v in zip(want, res, strict=True)}


def open_onnxruntime(model_bytes: bytes, source: str | Path) -> tuple[OrtEngine | None, str | None]:
    """(session, None) or (None, onnxruntime's refusal in one line)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return None, "onnxruntime is not installed"
    try:
        return OrtEngine(model_bytes, source), None
    except Exception as err:  # any refusal at load is reported, not raised
        return None, one_line(err)


def open_importer(model: Any, source: str | Path) -> tuple[OnnxGraph | None, str | None]:
    try:
        return OnnxGraph(model, source), None
    except OnnxModelError as err:
        return None, err.line()


# ================================================================== cross-check


@dataclass(frozen=True)
class CrossCheckResult:
    """How far cageverify's importer is from onnxruntime on the same feeds."""

    ok: bool
    max_abs_diff: float  # over every element of every output; inf if shapes or NaN positions differ
    worst_output: str
    n_samples: int  # the batch size of the feeds
    outputs: tuple[str, ...]
    atol: float = CROSS_CHECK_ATOL
    rtol: float = CROSS_CHECK_RTOL
    problem: str | None = None  # why ok is False, in one line

    def to_json(self) -> dict[str, Any]:
        return {"ok": self.ok, "max_abs_diff": self.max_abs_diff, "worst_output": self.worst_output,
                "n_samples": self.n_samples, "outputs": list(self.outputs), "atol": self.atol,
                "rtol": self.rtol, "problem": self.problem}


def _compare(ours: Mapping[str, Array], ort: Mapping[str, Array], n: int, atol: float, rtol: float
             ) -> CrossCheckResult:
    worst, worst_name, problem = 0.0, "", None
    for name, ref in ort.items():
        mine = ours[name]
        if mine.shape != ref.shape:
            problem = f"output {name!r}: shape {list(mine.shape)} (cageverify) vs {list(ref.shape)} (onnxruntime)"
            return CrossCheckResult(False, math.inf, name, n, tuple(ort), atol, rtol, problem)
        a, b = mine.astype(np.float64), ref.astype(np.float64)
        nan_a, nan_b = np.isnan(a), np.isnan(b)
        if (nan_a != nan_b).any():
            problem = f"output {name!r}: NaN in one engine only"
            return CrossCheckResult(False, math.inf, name, n, tuple(ort), atol, rtol, problem)
        same = (a == b) | nan_a  # equal infinities and NaNs agree
        diff = np.where(same, 0.0, np.abs(a - b))
        d = float(diff.max()) if diff.size else 0.0
        if d >= worst:
            worst, worst_name = d, name
        bad = ~same & ~(diff <= atol + rtol * np.abs(b))
        if bad.any() and problem is None:
            k = int(np.flatnonzero(bad.reshape(-1))[0])
            problem = (f"output {name!r} element {k}: {a.reshape(-1)[k]!r} (cageverify) vs "
                       f"{b.reshape(-1)[k]!r} (onnxruntime), beyond {atol:g} + {rtol:g} * |ort|")
    return CrossCheckResult(problem is None, worst, worst_name, n, tuple(ort), atol, rtol, problem)


def cross_check_engines(ours: OnnxGraph, ort: OrtEngine, feeds: Mapping[str, Any], n: int,
                         atol: float, rtol: float) -> CrossCheckResult:
    return _compare(ours.run(feeds), ort.run(feeds, ours.output_names), n, atol, rtol)


def cross_check(onnx_path: str | Path, feeds: Mapping[str, Any], *, atol: float = CROSS_CHECK_ATOL,
                rtol: float = CROSS_CHECK_RTOL) -> CrossCheckResult:
    """Run ``feeds`` through onnxruntime and through :class:`OnnxGraph`; compare every output.

    Returns the comparison (``ok`` False on disagreement); raises
    :class:`OnnxModelError` when either engine cannot run the model at all.
    """
    model, data = read_model(onnx_path)
    ort, refusal = open_onnxruntime(data, onnx_path)
    if ort is None:
        raise OnnxModelError(onnx_path, "onnxruntime", f"cannot cross-check: onnxruntime refuses the model: {refusal}")
    ours = OnnxGraph(model, onnx_path)
    first = next(iter(feeds.values()), None)
    n = int(np.asarray(first).shape[0]) if first is not None and np.ndim(first) else 1
    return cross_check_engines(ours, ort, feeds, n, atol, rtol)


# ========================================================================= card

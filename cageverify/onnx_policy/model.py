"""The model file: reading it as untrusted input, parsing it, its opset and signature, and the
errors of this package.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.errors import InputError, InternalError
from cageverify.io import read_bytes

log = logging.getLogger(__name__)


CARD_VERSION = 1
#: the largest card and model file read [bytes]
MAX_CARD_BYTES = 2**20
MAX_MODEL_BYTES = 256 * 2**20
SHA256_RE = re.compile(r"[0-9a-f]{64}")
#: cross-check tolerance: |ours - ort| <= ATOL + RTOL * |ort|, elementwise (float32 rounding
#: of a differently ordered accumulation stays orders of magnitude below this)
CROSS_CHECK_ATOL = 1e-5
CROSS_CHECK_RTOL = 1e-5
CROSS_CHECK_SAMPLES = 256
CROSS_CHECK_SEED = 20210316  # [-] fixed: the cross-check is the same on every load
#: (low, high) of [v_host_mps, a_host_mps2, v_rel_mps, th_s] in the cross-check sample
CROSS_CHECK_BOX = ((0.0, 45.0), (-8.0, 4.0), (-15.0, 15.0), (0.0, 10.0))

#: ops that are not feed-forward: refused with a pointer to engine="onnxruntime"
RECURRENT_OPS = frozenset({"LSTM", "GRU", "RNN", "Loop", "If", "Scan"})


class Engine(StrEnum):
    AUTO = "auto"
    ONNXRUNTIME = "onnxruntime"
    CAGEVERIFY = "cageverify"


class OnnxCardError(InputError):
    """A card that cannot be read, is malformed, or does not fit its model."""


class OnnxModelError(InputError):
    """A model file that cannot be read, is not ONNX, or fails when evaluated."""


class UnsupportedGraphError(OnnxModelError):
    """A valid model that cageverify's importer does not evaluate (op, domain, opset)."""


class NoEngineError(OnnxModelError):
    """Neither onnxruntime nor cageverify's importer can run the model."""


class CrossCheckError(InternalError):
    """onnxruntime and cageverify's importer disagree on the same model and inputs."""


def one_line(text: object) -> str:
    return " ".join(str(text).split())


# ====================================================================== importer


@dataclass(frozen=True)
class TensorInfo:
    """A graph input or output: name, numpy element type, dims (int, symbol name, or None)."""

    name: str
    dtype: np.dtype[Any] | None
    dims: tuple[int | str | None, ...] | None  # None: rank unknown

    def describe(self) -> str:
        if self.dims is None:
            return "[?]"
        return "[" + ", ".join("?" if d is None else str(d) for d in self.dims) + "]"


def _tensor_info(vi: Any) -> TensorInfo:
    from onnx import helper

    tt = vi.type.tensor_type if vi.type.HasField("tensor_type") else None
    if tt is None:
        return TensorInfo(vi.name, None, None)
    try:
        dtype: np.dtype[Any] | None = np.dtype(helper.tensor_dtype_to_np_dtype(tt.elem_type))
    except (KeyError, TypeError, ValueError):
        dtype = None
    if not tt.HasField("shape"):
        return TensorInfo(vi.name, dtype, None)
    dims: list[int | str | None] = []
    for d in tt.shape.dim:
        if d.HasField("dim_value"):
            dims.append(int(d.dim_value))
        elif d.HasField("dim_param"):
            dims.append(str(d.dim_param))
        else:
            dims.append(None)
    return TensorInfo(vi.name, dtype, tuple(dims))


def read_model_bytes(path: str | Path) -> bytes:
    """A model file's bytes (a regular file of at most :data:`MAX_MODEL_BYTES`), else an
    :class:`OnnxModelError`."""
    p = Path(path)
    try:
        return read_bytes(p, None, max_bytes=MAX_MODEL_BYTES)
    except InputError as err:
        raise OnnxModelError(p, None, f"cannot read the model: {err.problem}") from None


def read_model(path: str | Path) -> tuple[Any, bytes]:
    """(onnx.ModelProto, the file's bytes); :class:`OnnxModelError` if it is no ONNX model."""
    p = Path(path)
    data = read_model_bytes(p)
    return parse_model(data, p), data


def parse_model(data: bytes, path: str | Path) -> Any:
    """The onnx.ModelProto in ``data`` (read from ``path``); :class:`OnnxModelError` if it is none."""
    import onnx

    p = Path(path)
    try:
        model = onnx.load_from_string(data)
    except Exception as err:  # protobuf's DecodeError and whatever onnx wraps it in
        raise OnnxModelError(p, None, f"not an ONNX model ({one_line(err) or 'protobuf parse failed'})") from None
    # protobuf parses many byte strings leniently: insist on the parts every model has
    if model.ir_version <= 0 or not model.HasField("graph") or not model.opset_import:
        raise OnnxModelError(p, None, "not an ONNX model (no ir_version, graph or opset_import)")
    return model


def default_opset(model: Any, source: str | Path) -> int:
    """The model's opset of the default domain ('' or 'ai.onnx'), checked."""
    import onnx.defs

    versions = [int(o.version) for o in model.opset_import if o.domain in ("", "ai.onnx")]
    if not versions:
        raise OnnxModelError(source, "opset_import", "imports no opset of the default ONNX domain")
    v = max(versions)
    newest = int(onnx.defs.onnx_opset_version())
    if not 1 <= v <= newest:
        raise OnnxModelError(source, "opset_import", f"opset {v} is outside 1..{newest} known to this onnx")
    return v


def graph_signature(model: Any) -> tuple[tuple[TensorInfo, ...], tuple[TensorInfo, ...]]:
    """(inputs the caller must feed, outputs) of a model; initializers are not inputs."""
    inits = {t.name for t in model.graph.initializer}
    ins = tuple(_tensor_info(vi) for vi in model.graph.input if vi.name not in inits)
    outs = tuple(_tensor_info(vi) for vi in model.graph.output)
    return ins, outs

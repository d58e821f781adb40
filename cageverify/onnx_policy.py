"""External controllers given as ONNX models: a card, two engines, one cross-check.

An external vehicle-following controller arrives as an ``.onnx`` file whose
input and output mean whatever its authors chose. A **card** (TOML, beside the
model) says how our observation maps onto the model's input and how its output
becomes our action; :func:`load_onnx_policy` turns the pair into an
:class:`OnnxPolicy` that the simulator, the campaign runner and the audits
drive like any other policy.

Card
====

.. code-block:: toml

    card_version = 1                   # required; the only version there is
    name = "acc_linear"                # optional, free text
    description = "..."                # optional, free text
    model = "acc_linear.onnx"          # required; relative to this card (an absolute path as is)
    model_sha256 = "3c6f...e1"         # required; the SHA-256 of the model file (sha256sum), 64 hex digits

    [input]
    name = "obs"                       # required; a graph input of the model
    shape = [-1, 4]                    # required; the model input's shape, batch first as -1
    window = 1                         # optional (default 1): stack the last `window` steps

    [[observation]]                    # one table per model-input feature, in the model's order
    field = "th_s"                     # required; one of the fields below
    offset = 2.0                       # optional (default 0)   [unit of the field]
    scale = 1.0                        # optional (default 1)   [model unit per field unit]

    [output]
    name = "action"                    # required; a graph output of the model
    index = -1                         # optional (default -1): which element, per sample

    [action]                           # optional table
    scale = 1.0                        # optional (default 1)
    offset = 0.0                       # optional (default 0)

Our observation is ``obs`` (N, 4) float32 ``[v_host_mps, a_host_mps2, v_rel_mps, th_s]``
(``cageverify.train.export.OBSERVATION``). A feature's ``field`` is one of

==================  ======  ==========================================================
``v_host_mps``      m/s     host speed, ``obs[:, 0]``
``a_host_mps2``     m/s^2   host acceleration, ``obs[:, 1]``
``v_rel_mps``       m/s     closing speed ``v_host - v_lead``, ``obs[:, 2]``
``th_s``            s       time headway gap / v_host (capped at 10 s), ``obs[:, 3]``
``v_lead_mps``      m/s     lead speed ``v_host - v_rel``
==================  ======  ==========================================================

and the model sees ``model_in = (ours - offset) * scale``, computed in float64
and rounded once to float32. With F features and window W, each sample is the
(W, F) array of the last W steps (oldest first, feature index fastest), reshaped
in C order to ``shape[1:]``; so ``prod(shape[1:])`` must equal ``W * F``. The
first call after :meth:`OnnxPolicy.reset` (or a change of batch size) fills the
window with copies of the current step, as ``cageverify.train.export.LoadedPolicy``
does: a card for our exported LSTM policies is ``shape = [-1, 8, 4]``,
``window = 8``, four identity features, output ``action`` with ``index = -1``.

The output named by ``output.name`` must have the batch as its first axis; each
sample's output is flattened (C order) and element ``output.index`` (Python
indexing, -1 is the last) is the model's action ``y``. Our action is
``clip(y * action.scale + action.offset, -1, 1)`` in float64: positive is gas,
negative brake. A non-finite ``y`` stays NaN, so the cage's fail-safe sees it.

Numbers must be finite, scales non-zero; unknown keys are errors. A bad card
is an :class:`OnnxCardError` naming the card and the field, e.g.
``examples/onnx/x.card.toml: observation[2].field: unknown field 'gap' (allowed: ...)``.
``model_sha256`` pins the model: a model file whose bytes hash to anything else (a
swapped or edited ``.onnx``) is refused before it is parsed, naming the card, the
field and both hashes' first digits; a card without it is refused too. Cards are at
most :data:`MAX_CARD_BYTES`, models at most :data:`MAX_MODEL_BYTES`, both read only
from regular files (:func:`cageverify.io.read_bytes`: a FIFO never blocks a load).
The model's batch axis may be symbolic or fixed at 1 (then rows run one at a time).

Engines
=======

``engine="onnxruntime"`` runs onnxruntime (CPU, one thread, sequential,
deterministic compute). ``engine="cageverify"`` runs :class:`OnnxGraph`, the
numpy importer below. ``engine="auto"`` (the default) tries onnxruntime; if
the importer also supports the graph, both run the **cross-check sample** and
must agree within ``|ours - ort| <= CROSS_CHECK_ATOL + CROSS_CHECK_RTOL * |ort|``
on every element of every graph output, else :class:`CrossCheckError`; the
policy then runs on onnxruntime. If onnxruntime refuses the model (or is not
installed) the importer runs it and the refusal is recorded in
:attr:`OnnxPolicy.provenance`; if both refuse, :class:`NoEngineError` gives both
reasons.

The cross-check sample: :data:`CROSS_CHECK_SAMPLES` windows drawn with
``numpy.random.default_rng(CROSS_CHECK_SEED)``, every step of every window
independently uniform in the box :data:`CROSS_CHECK_BOX`
(v_host in [0, 45] m/s, a_host in [-8, 4] m/s^2, v_rel in [-15, 15] m/s,
TH in [0, 10] s), mapped through the card like a real observation.

Importer
========

:class:`OnnxGraph` evaluates feed-forward graphs of the default ONNX domain,
opsets 1 to the ``onnx`` package's newest, nodes in topological order, with
numpy in the tensors' own element types (float32 stays float32 throughout,
as in onnxruntime; no float64 accumulation). Supported ops:

* ``Gemm`` (alpha, beta, transA, transB; opset < 7 ``broadcast``, opset >= 11 optional C),
  ``MatMul``;
* ``Add``, ``Sub``, ``Mul``, ``Div`` (numpy broadcasting; opset < 7 ``broadcast``/``axis``);
* ``Relu``, ``LeakyRelu``, ``Elu``, ``Tanh``, ``Sigmoid``, ``Softplus``,
  ``Clip`` (opset < 11 attributes ``min``/``max``, opset >= 11 inputs);
* ``Flatten`` (axis), ``Reshape`` (attribute before opset 5, else input; 0, -1, allowzero),
  ``Squeeze``/``Unsqueeze`` (attribute before opset 13, else input), ``Transpose``,
  ``Concat``, ``Identity``, ``Gather``, ``Shape``, ``ConstantOfShape``;
* ``Constant`` (value, value_float(s), value_int(s)), ``Cast`` (to a numeric or bool type);
* initializers (also when listed among the graph inputs, as IR < 4 requires).

Recurrent and control-flow ops (``LSTM``, ``GRU``, ``RNN``, ``Loop``, ``If``,
``Scan``) and any other op are refused with an :class:`UnsupportedGraphError`
naming the model, the node and its op type; ``engine="onnxruntime"`` still
runs such models (e.g. the deep LSTM policies in ``training/runs``).
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cageverify.errors import InputError, InternalError
from cageverify.io import decode_text, loads_toml, read_bytes

log = logging.getLogger(__name__)

CARD_VERSION = 1
#: the largest card and model file read [bytes]
MAX_CARD_BYTES = 2**20
MAX_MODEL_BYTES = 256 * 2**20
_SHA256 = re.compile(r"[0-9a-f]{64}")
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


def _one_line(text: object) -> str:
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
        raise OnnxModelError(p, None, f"not an ONNX model ({_one_line(err) or 'protobuf parse failed'})") from None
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


@dataclass(frozen=True)
class _Node:
    index: int
    name: str
    op: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    attrs: Mapping[str, Any]

    @property
    def label(self) -> str:
        return f"graph.node[{self.index}] {self.name!r}" if self.name else f"graph.node[{self.index}] (unnamed)"


@dataclass(frozen=True)
class _Ctx:
    """What an op implementation may look at besides its inputs."""

    node: _Node
    opset: int

    def attr(self, name: str, default: Any = None) -> Any:
        return self.node.attrs.get(name, default)


Array = np.ndarray
_OpFn = Callable[[_Ctx, list[Array | None]], list[Array]]


class _OpError(Exception):
    """A node's inputs or attributes do not fit its op; becomes an OnnxModelError."""


def _req(x: Array | None, what: str) -> Array:
    if x is None:
        raise _OpError(f"missing required input {what}")
    return x


def _ints(x: Array | None) -> list[int] | None:
    return None if x is None else [int(v) for v in np.asarray(x).reshape(-1)]


def _axis(axis: int, rank: int) -> int:
    a = axis + rank if axis < 0 else axis
    if not 0 <= a < rank:
        raise _OpError(f"axis {axis} is out of range for rank {rank}")
    return a


def _same_type(a: Array, b: Array) -> None:
    if a.dtype != b.dtype:
        raise _OpError(f"operand types differ ({a.dtype} and {b.dtype})")


def _legacy_broadcast(ctx: _Ctx, a: Array, b: Array) -> Array:
    """Opsets < 7: B broadcasts onto A only with ``broadcast=1``, aligned at ``axis``."""
    if not ctx.attr("broadcast", 0):
        if a.shape != b.shape:
            raise _OpError(f"shapes {a.shape} and {b.shape} differ and broadcast=0 (opset {ctx.opset})")
        return b
    axis = ctx.attr("axis")
    if axis is None or b.ndim == 0:
        return b  # trailing alignment, numpy's rule
    start = _axis(int(axis), a.ndim)
    if start + b.ndim > a.ndim:
        raise _OpError(f"B of shape {b.shape} does not fit A of shape {a.shape} at axis {axis}")
    return b.reshape((1,) * start + b.shape + (1,) * (a.ndim - start - b.ndim))


def _binary(fn: Callable[[Array, Array], Array]) -> _OpFn:
    def run(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
        a, b = _req(xs[0], "A"), _req(xs[1], "B")
        _same_type(a, b)
        if ctx.opset < 7:
            b = _legacy_broadcast(ctx, a, b)
        return [fn(a, b)]

    return run


def _div(a: Array, b: Array) -> Array:
    if np.issubdtype(a.dtype, np.integer):
        return np.trunc(np.true_divide(a, b)).astype(a.dtype)  # C-style truncation, as onnxruntime
    return np.divide(a, b)


def _unary(fn: Callable[[_Ctx, Array], Array]) -> _OpFn:
    def run(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
        return [fn(ctx, _req(xs[0], "X"))]

    return run


def _f(x: Array, value: float) -> Any:
    """A float attribute in the tensor's own type: float32 stays float32."""
    return x.dtype.type(value)


def _leaky_relu(ctx: _Ctx, x: Array) -> Array:
    return np.where(x < 0, _f(x, ctx.attr("alpha", 0.01)) * x, x)


def _elu(ctx: _Ctx, x: Array) -> Array:
    neg = _f(x, ctx.attr("alpha", 1.0)) * (np.exp(np.minimum(x, _f(x, 0.0))) - _f(x, 1.0))
    return np.where(x < 0, neg, x)


def _sigmoid(ctx: _Ctx, x: Array) -> Array:
    one = _f(x, 1.0)
    with np.errstate(over="ignore"):
        e = np.exp(-np.abs(x))  # never overflows; both branches are the exact logistic
        return np.where(x >= 0, one / (one + e), e / (one + e))


def _gemm(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    a, b = _req(xs[0], "A"), _req(xs[1], "B")
    c = xs[2] if len(xs) > 2 else None
    _same_type(a, b)
    if a.ndim != 2 or b.ndim != 2:
        raise _OpError(f"A and B must be matrices, got shapes {a.shape} and {b.shape}")
    if ctx.attr("transA", 0):
        a = a.T
    if ctx.attr("transB", 0):
        b = b.T
    if a.shape[1] != b.shape[0]:
        raise _OpError(f"inner dimensions differ: A' {a.shape}, B' {b.shape}")
    alpha, beta = float(ctx.attr("alpha", 1.0)), float(ctx.attr("beta", 1.0))
    y = np.matmul(a, b)
    if alpha != 1.0:
        y = _f(y, alpha) * y
    if c is not None and beta != 0.0:
        _same_type(a, c)
        if ctx.opset < 7 and not ctx.attr("broadcast", 0):
            if c.shape != y.shape:
                raise _OpError(f"C of shape {c.shape} is not {y.shape} and broadcast=0 (opset {ctx.opset})")
        else:
            try:
                ok = np.broadcast_shapes(c.shape, y.shape) == y.shape
            except ValueError:
                ok = False
            if not ok:
                raise _OpError(f"C of shape {c.shape} does not broadcast to {y.shape}")
        y = y + (c if beta == 1.0 else _f(c, beta) * c)
    return [y]


def _matmul(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    a, b = _req(xs[0], "A"), _req(xs[1], "B")
    _same_type(a, b)
    return [np.matmul(a, b)]


def _clip(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    x = _req(xs[0], "input")
    if ctx.opset < 11:
        lo: Any = ctx.attr("min")
        hi: Any = ctx.attr("max")
        lo = None if lo is None else _f(x, lo)
        hi = None if hi is None else _f(x, hi)
    else:
        lo = xs[1].reshape(()) if len(xs) > 1 and xs[1] is not None else None
        hi = xs[2].reshape(()) if len(xs) > 2 and xs[2] is not None else None
        for bound in (lo, hi):
            if bound is not None:
                _same_type(x, np.asarray(bound))
    y = x
    if lo is not None:
        y = np.maximum(y, lo)
    if hi is not None:
        y = np.minimum(y, hi)
    return [y]


def _flatten(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    x = _req(xs[0], "input")
    axis = int(ctx.attr("axis", 1))
    a = axis + x.ndim if axis < 0 else axis
    if not 0 <= a <= x.ndim:
        raise _OpError(f"axis {axis} is out of range for rank {x.ndim}")
    return [x.reshape(math.prod(x.shape[:a]), math.prod(x.shape[a:]))]


def _reshape(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    x = _req(xs[0], "data")
    shape = _ints(ctx.attr("shape")) if ctx.opset < 5 else _ints(_req(xs[1] if len(xs) > 1 else None, "shape"))
    if shape is None:
        raise _OpError("no shape given")
    if shape.count(-1) > 1 or any(d < -1 for d in shape):
        raise _OpError(f"invalid target shape {shape}")
    allowzero = bool(ctx.attr("allowzero", 0))
    out = []
    for i, d in enumerate(shape):
        if d == 0 and not allowzero:
            if i >= x.ndim:
                raise _OpError(f"target dim {i} is 0 (copy) but the input has rank {x.ndim}")
            out.append(x.shape[i])
        else:
            out.append(d)
    try:
        return [x.reshape(out)]
    except ValueError:
        raise _OpError(f"cannot reshape {x.shape} to {shape}") from None


def _axes(ctx: _Ctx, xs: list[Array | None]) -> list[int] | None:
    if ctx.opset < 13:
        return _ints(ctx.attr("axes"))
    return _ints(xs[1] if len(xs) > 1 else None)


def _squeeze(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    x = _req(xs[0], "data")
    axes = _axes(ctx, xs)
    if axes is None:
        return [x.reshape([d for d in x.shape if d != 1])]
    norm = sorted({_axis(a, x.ndim) for a in axes})
    for a in norm:
        if x.shape[a] != 1:
            raise _OpError(f"cannot squeeze axis {a} of size {x.shape[a]}")
    return [np.squeeze(x, axis=tuple(norm))]


def _unsqueeze(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    x = _req(xs[0], "data")
    axes = _axes(ctx, xs)
    if axes is None:
        raise _OpError("no axes given")
    rank = x.ndim + len(axes)
    norm = [_axis(a, rank) for a in axes]
    if len(set(norm)) != len(norm):
        raise _OpError(f"repeated axes {axes}")
    return [np.expand_dims(x, axis=tuple(norm))]


def _transpose(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    x = _req(xs[0], "data")
    perm = _ints(ctx.attr("perm"))
    if perm is not None and sorted(perm) != list(range(x.ndim)):
        raise _OpError(f"perm {perm} is not a permutation of the {x.ndim} axes")
    return [np.transpose(x, perm)]


def _concat(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    parts = [x for x in xs if x is not None]
    if not parts:
        raise _OpError("no inputs")
    for p in parts[1:]:
        _same_type(parts[0], p)
    axis = ctx.attr("axis")
    if axis is None:
        if ctx.opset >= 4:
            raise _OpError("missing attribute axis")
        axis = 1  # opsets 1-3 default
    return [np.concatenate(parts, axis=_axis(int(axis), parts[0].ndim))]


def _gather(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    data, idx = _req(xs[0], "data"), _req(xs[1], "indices")
    if not np.issubdtype(idx.dtype, np.integer):
        raise _OpError(f"indices must be integers, got {idx.dtype}")
    axis = _axis(int(ctx.attr("axis", 0)), data.ndim)
    try:
        return [np.take(data, idx.astype(np.int64), axis=axis)]
    except IndexError as err:
        raise _OpError(f"index out of range ({err})") from None


def _shape(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    x = _req(xs[0], "data")
    start, end = ctx.attr("start"), ctx.attr("end")
    s = slice(None if start is None else int(start), None if end is None else int(end))
    return [np.array(x.shape[s], dtype=np.int64)]


def _constant_of_shape(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    from onnx import numpy_helper

    shape = _ints(_req(xs[0], "input")) or []
    value = ctx.attr("value")
    v = np.zeros(1, np.float32) if value is None else numpy_helper.to_array(value).reshape(-1)
    if v.size != 1:
        raise _OpError("value must hold one element")
    return [np.full(shape, v[0], dtype=v.dtype)]


def _constant(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    from onnx import numpy_helper

    attrs = ctx.node.attrs
    if "value" in attrs:
        return [np.asarray(numpy_helper.to_array(attrs["value"]))]
    if "value_float" in attrs:
        return [np.array(attrs["value_float"], dtype=np.float32)]
    if "value_floats" in attrs:
        return [np.array(list(attrs["value_floats"]), dtype=np.float32)]
    if "value_int" in attrs:
        return [np.array(attrs["value_int"], dtype=np.int64)]
    if "value_ints" in attrs:
        return [np.array(list(attrs["value_ints"]), dtype=np.int64)]
    raise _OpError(f"unsupported Constant attribute(s) {sorted(attrs)}")


def _cast_target(ctx: _Ctx) -> np.dtype[Any]:
    from onnx import TensorProto, helper

    to = ctx.attr("to")
    if isinstance(to, bytes):  # opsets < 6 name the type as a string
        try:
            to = TensorProto.DataType.Value(to.decode())
        except ValueError:
            raise _OpError(f"unknown type {to!r}") from None
    if to is None:
        raise _OpError("missing attribute to")
    try:
        dtype = np.dtype(helper.tensor_dtype_to_np_dtype(int(to)))
    except (KeyError, TypeError, ValueError):
        raise _OpError(f"cannot cast to type {to}") from None
    if dtype.kind not in "biuf":
        raise _OpError(f"cannot cast to {dtype} (numeric and bool types only)")
    return dtype


def _cast(ctx: _Ctx, xs: list[Array | None]) -> list[Array]:
    x = _req(xs[0], "input")
    with np.errstate(invalid="ignore", over="ignore"):
        return [x.astype(_cast_target(ctx))]


_OPS: dict[str, _OpFn] = {
    "Gemm": _gemm,
    "MatMul": _matmul,
    "Add": _binary(np.add),
    "Sub": _binary(np.subtract),
    "Mul": _binary(np.multiply),
    "Div": _binary(_div),
    "Relu": _unary(lambda c, x: np.maximum(x, _f(x, 0.0))),
    "LeakyRelu": _unary(_leaky_relu),
    "Elu": _unary(_elu),
    "Tanh": _unary(lambda c, x: np.tanh(x)),
    "Sigmoid": _unary(_sigmoid),
    "Softplus": _unary(lambda c, x: np.logaddexp(_f(x, 0.0), x)),
    "Clip": _clip,
    "Flatten": _flatten,
    "Reshape": _reshape,
    "Squeeze": _squeeze,
    "Unsqueeze": _unsqueeze,
    "Transpose": _transpose,
    "Concat": _concat,
    "Identity": _unary(lambda c, x: x),
    "Gather": _gather,
    "Shape": _shape,
    "ConstantOfShape": _constant_of_shape,
    "Constant": _constant,
    "Cast": _cast,
}
#: the op types :class:`OnnxGraph` evaluates
SUPPORTED_OPS = frozenset(_OPS)


def _check_schema(n: Any, opset: int, label: str, source: str | Path) -> None:
    """The node against its op's schema at the model's opset: arity and attribute names and types.

    (Not ``onnx.checker``: it also insists on typed, shaped graph outputs, which
    onnxruntime does not, and would make the importer refuse models that run.)
    """
    import onnx.defs

    try:
        schema = onnx.defs.get_schema(n.op_type, opset, "")
    except onnx.defs.SchemaError:
        raise OnnxModelError(source, label, f"op {n.op_type} does not exist in opset {opset}") from None
    what = f"{n.op_type}-{schema.since_version}"
    if not schema.min_input <= len(n.input) <= schema.max_input:
        raise OnnxModelError(source, label, f"{what} takes {schema.min_input} to {schema.max_input} inputs, "
                             f"got {len(n.input)}")
    if not schema.min_output <= len(n.output) <= schema.max_output:
        raise OnnxModelError(source, label, f"{what} gives {schema.min_output} to {schema.max_output} outputs, "
                             f"got {len(n.output)}")
    for a in n.attribute:
        spec = schema.attributes.get(a.name)
        if spec is None:
            raise OnnxModelError(source, label, f"{what} has no attribute {a.name!r}")
        want: Any = spec.type  # a pybind enum; its stub lacks __int__ and name
        if int(want) != int(a.type):
            raise OnnxModelError(source, label, f"{what} attribute {a.name!r} must be of type {want.name}")
    given = {a.name for a in n.attribute}
    for name, spec in schema.attributes.items():
        if spec.required and name not in given:
            raise OnnxModelError(source, label, f"{what} is missing its required attribute {name!r}")


class OnnxGraph:
    """A feed-forward ONNX graph evaluated with numpy (see the module docstring)."""

    def __init__(self, model: Any, source: str | Path) -> None:
        from onnx import helper, numpy_helper

        self.source = str(source)
        self.opset = default_opset(model, source)
        self.ir_version = int(model.ir_version)
        self.inputs, self.outputs = graph_signature(model)
        g = model.graph
        self._consts: dict[str, Array] = {t.name: np.asarray(numpy_helper.to_array(t)) for t in g.initializer}
        nodes = []
        for i, n in enumerate(g.node):
            node = _Node(i, n.name, n.op_type, tuple(n.input), tuple(n.output),
                         {a.name: helper.get_attribute_value(a) for a in n.attribute})
            if n.domain not in ("", "ai.onnx"):
                raise UnsupportedGraphError(source, node.label, f"op {n.domain}.{n.op_type}: domain {n.domain!r} "
                                            "is not supported by cageverify's importer (default domain only)")
            if n.op_type in RECURRENT_OPS:
                raise UnsupportedGraphError(
                    source, node.label, f"op {n.op_type} is recurrent or control flow; cageverify's importer "
                    "evaluates feed-forward graphs only (use engine='onnxruntime')")
            if n.op_type not in _OPS:
                raise UnsupportedGraphError(source, node.label, f"op {n.op_type} is not supported by cageverify's "
                                            f"importer (supported: {', '.join(sorted(_OPS))})")
            _check_schema(n, self.opset, node.label, source)
            nodes.append(node)
        self._order = self._toposort(nodes)

    def _toposort(self, nodes: list[_Node]) -> list[_Node]:
        """Kahn's order; a tensor nothing produces, or a cycle, is a bad model."""
        known = {"", *self._consts, *(i.name for i in self.inputs)}
        pending, order = list(nodes), []
        while pending:
            ready = [n for n in pending if all(x in known for x in n.inputs)]
            if not ready:
                n = pending[0]
                missing = next(x for x in n.inputs if x not in known)
                raise OnnxModelError(self.source, n.label, f"input {missing!r} is produced by no node, "
                                     "initializer or graph input (or the graph has a cycle)")
            for n in ready:
                order.append(n)
                known.update(n.outputs)
            pending = [n for n in pending if n not in ready]
        for o in self.outputs:
            if o.name not in known:
                raise OnnxModelError(self.source, f"graph.output {o.name!r}", "is produced by no node")
        return order

    @classmethod
    def load(cls, path: str | Path) -> OnnxGraph:
        model, _ = read_model(path)
        return cls(model, path)

    @property
    def input_names(self) -> tuple[str, ...]:
        return tuple(i.name for i in self.inputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.outputs)

    def run(self, feeds: Mapping[str, Any], outputs: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Evaluate the graph; returns {output name: array} (all graph outputs by default)."""
        want = list(outputs) if outputs is not None else list(self.output_names)
        for name in want:
            if name not in self.output_names:
                raise OnnxModelError(self.source, "outputs", f"the model has no output {name!r}")
        unknown = sorted(set(feeds) - set(self.input_names))
        if unknown:
            raise OnnxModelError(self.source, "feeds", f"the model has no input {unknown[0]!r} "
                                 f"(inputs: {', '.join(self.input_names)})")
        env: dict[str, Array] = dict(self._consts)
        for info in self.inputs:
            if info.name not in feeds:
                raise OnnxModelError(self.source, "feeds", f"input {info.name!r} is not fed")
            x = np.asarray(feeds[info.name], dtype=info.dtype)
            if info.dims is not None and (x.ndim != len(info.dims) or any(
                    isinstance(d, int) and d != s for d, s in zip(info.dims, x.shape, strict=False))):
                raise OnnxModelError(self.source, f"graph.input {info.name!r}",
                                     f"fed shape {list(x.shape)} does not fit the declared {info.describe()}")
            env[info.name] = x
        for node in self._order:
            args = [env[x] if x else None for x in node.inputs]
            try:
                with np.errstate(all="ignore"):  # inf and NaN propagate as in onnxruntime
                    outs = _OPS[node.op](_Ctx(node, self.opset), args)
            except _OpError as err:
                raise OnnxModelError(self.source, node.label, f"{node.op}: {err}") from None
            except (ValueError, IndexError, TypeError) as err:
                raise OnnxModelError(self.source, node.label, f"{node.op}: {_one_line(err)}") from None
            for name, value in zip(node.outputs, outs, strict=False):
                if name:
                    env[name] = np.asarray(value)
        return {name: env[name] for name in want}


# ================================================================== onnxruntime


def onnxruntime_version() -> str | None:
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    return str(ort.__version__)


class _OrtEngine:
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
            raise OnnxModelError(self.source, "onnxruntime", _one_line(err)) from None
        return {n: np.asarray(v) for n, v in zip(want, res, strict=True)}


def _open_ort(model_bytes: bytes, source: str | Path) -> tuple[_OrtEngine | None, str | None]:
    """(session, None) or (None, onnxruntime's refusal in one line)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return None, "onnxruntime is not installed"
    try:
        return _OrtEngine(model_bytes, source), None
    except Exception as err:  # any refusal at load is reported, not raised
        return None, _one_line(err)


def _open_ours(model: Any, source: str | Path) -> tuple[OnnxGraph | None, str | None]:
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


def _cross_check_engines(ours: OnnxGraph, ort: _OrtEngine, feeds: Mapping[str, Any], n: int,
                         atol: float, rtol: float) -> CrossCheckResult:
    return _compare(ours.run(feeds), ort.run(feeds, ours.output_names), n, atol, rtol)


def cross_check(onnx_path: str | Path, feeds: Mapping[str, Any], *, atol: float = CROSS_CHECK_ATOL,
                rtol: float = CROSS_CHECK_RTOL) -> CrossCheckResult:
    """Run ``feeds`` through onnxruntime and through :class:`OnnxGraph`; compare every output.

    Returns the comparison (``ok`` False on disagreement); raises
    :class:`OnnxModelError` when either engine cannot run the model at all.
    """
    model, data = read_model(onnx_path)
    ort, refusal = _open_ort(data, onnx_path)
    if ort is None:
        raise OnnxModelError(onnx_path, "onnxruntime", f"cannot cross-check: onnxruntime refuses the model: {refusal}")
    ours = OnnxGraph(model, onnx_path)
    first = next(iter(feeds.values()), None)
    n = int(np.asarray(first).shape[0]) if first is not None and np.ndim(first) else 1
    return _cross_check_engines(ours, ort, feeds, n, atol, rtol)


# ========================================================================= card

#: our fields: name -> function of obs (N, 4) float64
FIELDS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "v_host_mps": lambda o: o[..., 0],
    "a_host_mps2": lambda o: o[..., 1],
    "v_rel_mps": lambda o: o[..., 2],
    "th_s": lambda o: o[..., 3],
    "v_lead_mps": lambda o: o[..., 0] - o[..., 2],
}


@dataclass(frozen=True)
class Feature:
    field: str
    offset: float = 0.0
    scale: float = 1.0


@dataclass(frozen=True)
class Card:
    """A parsed card (see the module docstring)."""

    path: Path
    model_path: Path
    input_name: str
    input_shape: tuple[int, ...]
    window: int
    features: tuple[Feature, ...]
    output_name: str
    output_index: int
    action_scale: float
    action_offset: float
    name: str = ""
    description: str = ""
    model_sha256: str = ""  # the SHA-256 of the model file's bytes the card pins

    def features_of(self, obs: np.ndarray) -> np.ndarray:
        """obs (..., 4) -> model features (..., F) float32: (ours - offset) * scale."""
        o = np.asarray(obs, dtype=np.float64)
        cols = [(FIELDS[f.field](o) - f.offset) * f.scale for f in self.features]
        return np.stack(cols, axis=-1).astype(np.float32)

    def model_input(self, windows: np.ndarray) -> np.ndarray:
        """windows (N, W, 4) of our observations -> the model's input (N, *shape[1:])."""
        x = self.features_of(windows)
        return x.reshape((x.shape[0], *self.input_shape[1:]))


class _Table:
    """Typed reads from one TOML table, each failure an OnnxCardError naming the field."""

    def __init__(self, path: Path, prefix: str, data: Any) -> None:
        self.path, self.prefix = path, prefix
        if not isinstance(data, dict):
            raise OnnxCardError(path, prefix, f"must be a table, got {type(data).__name__}")
        self.data: dict[str, Any] = data

    def name(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def err(self, key: str, problem: str) -> OnnxCardError:
        return OnnxCardError(self.path, self.name(key), problem)

    def only(self, *allowed: str) -> None:
        for key in self.data:
            if key not in allowed:
                raise self.err(key, f"unknown key (allowed: {', '.join(allowed)})")

    def get(self, key: str, required: bool) -> Any:
        if key not in self.data and required:
            raise self.err(key, "missing")
        return self.data.get(key)

    def string(self, key: str, *, required: bool = True, default: str = "") -> str:
        v = self.get(key, required)
        if v is None:
            return default
        if not isinstance(v, str) or (required and not v.strip()):
            raise self.err(key, f"must be a non-empty string, got {v!r}")
        return v

    def integer(self, key: str, *, required: bool = True, default: int = 0) -> int:
        v = self.get(key, required)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, f"must be an integer, got {v!r}")
        return v

    def number(self, key: str, *, default: float, nonzero: bool = False) -> float:
        v = self.get(key, False)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.err(key, f"must be a finite number, got {v!r}")
        if nonzero and v == 0:
            raise self.err(key, "must not be 0")
        return float(v)


def load_card(path: str | Path) -> tuple[Card, bytes]:
    """Parse and check a card (not yet against its model); returns it and its bytes."""
    p = Path(path)
    try:
        data = read_bytes(p, None, max_bytes=MAX_CARD_BYTES)
    except InputError as err:
        raise OnnxCardError(p, None, f"cannot read the card: {err.problem}") from None
    try:
        doc = loads_toml(decode_text(data, p), p)
    except InputError as err:
        raise OnnxCardError(p, None, _one_line(err.problem)) from None
    top = _Table(p, "", doc)
    top.only("card_version", "name", "description", "model", "model_sha256", "input", "observation", "output",
             "action")
    version = top.integer("card_version")
    if version != CARD_VERSION:
        raise top.err("card_version", f"unsupported version {version} (this cageverify reads {CARD_VERSION})")
    model_name = top.string("model")
    if "\0" in model_name:
        raise top.err("model", "holds a NUL character")
    model = p.parent / model_name
    if "model_sha256" not in top.data:
        raise top.err("model_sha256", f"missing: a card pins its model by SHA-256 (model_sha256 = the sha256sum "
                      f"of {Path(model_name).name}), so that a swapped model is refused")
    pin = top.string("model_sha256")
    if not _SHA256.fullmatch(pin):
        raise top.err("model_sha256", f"must be the model's SHA-256 as 64 lower-case hex digits, got {pin[:80]!r}")

    inp = _Table(p, "input", top.get("input", True))
    inp.only("name", "shape", "window")
    input_name = inp.string("name")
    window = inp.integer("window", required=False, default=1)
    if window < 1:
        raise inp.err("window", f"must be at least 1, got {window}")
    shape_v = inp.get("shape", True)
    if not isinstance(shape_v, list) or len(shape_v) < 2:
        raise inp.err("shape", f"must be a list of at least 2 integers (batch first, as -1), got {shape_v!r}")
    for k, d in enumerate(shape_v):
        if isinstance(d, bool) or not isinstance(d, int):
            raise inp.err(f"shape[{k}]", f"must be an integer, got {d!r}")
        if k == 0 and d != -1:
            raise inp.err("shape[0]", f"the batch axis must be -1, got {d}")
        if k > 0 and d < 1:
            raise inp.err(f"shape[{k}]", f"must be a positive size, got {d}")
    shape = tuple(int(d) for d in shape_v)

    obs_v = top.get("observation", True)
    if not isinstance(obs_v, list) or not obs_v:
        raise top.err("observation", "must be a non-empty array of tables ([[observation]])")
    features = []
    for k, item in enumerate(obs_v):
        t = _Table(p, f"observation[{k}]", item)
        t.only("field", "offset", "scale")
        name = t.string("field")
        if name not in FIELDS:
            raise t.err("field", f"unknown field {name!r} (allowed: {', '.join(FIELDS)})")
        features.append(Feature(name, t.number("offset", default=0.0), t.number("scale", default=1.0, nonzero=True)))
    if math.prod(shape[1:]) != window * len(features):
        raise inp.err("shape", f"{list(shape)} holds {math.prod(shape[1:])} values per sample, but window x "
                      f"features is {window} x {len(features)} = {window * len(features)}")

    out = _Table(p, "output", top.get("output", True))
    out.only("name", "index")
    act_v = top.get("action", False)
    act = _Table(p, "action", {} if act_v is None else act_v)
    act.only("scale", "offset")
    card = Card(path=p, model_path=model, input_name=input_name, input_shape=shape, window=window,
                features=tuple(features), output_name=out.string("name"),
                output_index=out.integer("index", required=False, default=-1),
                action_scale=act.number("scale", default=1.0, nonzero=True),
                action_offset=act.number("offset", default=0.0),
                name=top.string("name", required=False), description=top.string("description", required=False),
                model_sha256=pin)
    return card, data


def _check_card_fits(card: Card, model: Any) -> bool:
    """The card's input/output against the model's signature; True if the batch is fixed at 1."""
    ins, outs = graph_signature(model)
    by_name = {i.name: i for i in ins}
    if card.input_name not in by_name:
        raise OnnxCardError(card.path, "input.name", f"the model has no input {card.input_name!r} "
                            f"(its inputs: {', '.join(by_name) or 'none'})")
    others = [n for n in by_name if n != card.input_name]
    if others:
        raise OnnxModelError(card.model_path, "graph.input", f"input {others[0]!r} is not fed by the card "
                             "(only one model input can be fed)")
    if card.output_name not in {o.name for o in outs}:
        raise OnnxCardError(card.path, "output.name", f"the model has no output {card.output_name!r} "
                            f"(its outputs: {', '.join(o.name for o in outs)})")
    info = by_name[card.input_name]
    if info.dtype is not None and info.dtype != np.float32:
        raise OnnxModelError(card.model_path, f"graph.input {info.name!r}",
                             f"element type {info.dtype}; only float32 inputs can be fed")
    fixed_batch = False
    if info.dims is not None:
        if len(info.dims) != len(card.input_shape):
            raise OnnxCardError(card.path, "input.shape", f"{list(card.input_shape)} does not fit the model's "
                                f"input {info.name!r} of shape {info.describe()}")
        b = info.dims[0]
        if isinstance(b, int):
            if b != 1:
                raise OnnxModelError(card.model_path, f"graph.input {info.name!r}",
                                     f"fixes the batch at {b}; only a free batch axis or 1 can be driven")
            fixed_batch = True
        for k, (d, c) in enumerate(zip(info.dims[1:], card.input_shape[1:], strict=True), start=1):
            if isinstance(d, int) and d != c:
                raise OnnxCardError(card.path, f"input.shape[{k}]", f"is {c}, but the model's input {info.name!r} "
                                    f"has shape {info.describe()}")
    return fixed_batch


def cross_check_sample(card: Card) -> np.ndarray:
    """The documented cross-check sample: our observations (N, window, 4), float32."""
    rng = np.random.default_rng(CROSS_CHECK_SEED)
    lo, hi = np.array(CROSS_CHECK_BOX).T
    return rng.uniform(lo, hi, (CROSS_CHECK_SAMPLES, card.window, 4)).astype(np.float32)


# ======================================================================= policy


@dataclass(frozen=True)
class Provenance:
    """Which engine runs the policy, and why."""

    engine: Engine
    requested: Engine
    model_path: str
    card_path: str
    onnx_sha256: str
    card_sha256: str
    opset: int
    onnxruntime_version: str | None
    onnxruntime_refusal: str | None = None  # onnxruntime's own message when it refused the model
    importer_refusal: str | None = None  # why cageverify's importer does not evaluate the graph
    cross_check: CrossCheckResult | None = None

    def to_json(self) -> dict[str, Any]:
        return {"engine": str(self.engine), "requested": str(self.requested), "model_path": self.model_path,
                "card_path": self.card_path, "onnx_sha256": self.onnx_sha256, "card_sha256": self.card_sha256,
                "opset": self.opset, "onnxruntime_version": self.onnxruntime_version,
                "onnxruntime_refusal": self.onnxruntime_refusal, "importer_refusal": self.importer_refusal,
                "cross_check": None if self.cross_check is None else self.cross_check.to_json()}


class Runner(Protocol):
    """Either engine, behind one signature."""

    def run(self, feeds: Mapping[str, Any], outputs: Sequence[str] | None = None) -> dict[str, np.ndarray]: ...


@dataclass
class OnnxPolicy:
    """An ONNX controller as a batched policy: obs (N, 4) -> actions (N,) in [-1, 1].

    It keeps the window of the last observations of each of the N episodes;
    call :meth:`reset` at the start of a batch of episodes.
    """

    card: Card
    provenance: Provenance
    engine: Runner
    fixed_batch: bool = False
    _window: np.ndarray | None = field(default=None, repr=False)

    def fingerprint(self) -> str:
        """sha256 of ``"<sha256 of the onnx bytes>\\n<sha256 of the card bytes>\\n"``."""
        text = f"{self.provenance.onnx_sha256}\n{self.provenance.card_sha256}\n"
        return hashlib.sha256(text.encode()).hexdigest()

    def reset(self) -> None:
        """Forget the observation windows: the next call starts new episodes."""
        self._window = None

    def raw_output(self, windows: np.ndarray) -> np.ndarray:
        """The model's output named by the card for windows (N, W, 4): (N, per-sample elements)."""
        c = self.card
        x = c.model_input(windows)
        n = x.shape[0]
        if self.fixed_batch:
            rows = [self.engine.run({c.input_name: x[i:i + 1]}, [c.output_name])[c.output_name] for i in range(n)]
            y = np.concatenate(rows, axis=0) if rows else np.empty((0, 1), np.float32)
        else:
            y = self.engine.run({c.input_name: x}, [c.output_name])[c.output_name]
        if y.ndim == 0 or y.shape[0] != n:
            raise OnnxModelError(c.model_path, f"graph.output {c.output_name!r}",
                                 f"shape {list(y.shape)} does not have the batch ({n}) as its first axis")
        return y.reshape(n, -1)

    def action_of(self, y: np.ndarray) -> np.ndarray:
        """Per-sample outputs (N, S) -> our actions (N,) float64."""
        c = self.card
        if not -y.shape[1] <= c.output_index < y.shape[1]:
            raise OnnxCardError(c.path, "output.index", f"{c.output_index} is out of range for the output "
                                f"{c.output_name!r} with {y.shape[1]} elements per sample")
        a = y[:, c.output_index].astype(np.float64) * c.action_scale + c.action_offset
        return np.clip(a, -1.0, 1.0)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32).reshape(-1, 4)
        w = self.card.window
        if self._window is None or self._window.shape[0] != obs.shape[0]:
            self._window = np.repeat(obs[:, None, :], w, axis=1)
        else:
            self._window[:, :-1] = self._window[:, 1:]
            self._window[:, -1] = obs
        return self.action_of(self.raw_output(self._window))


def _resolve_paths(path: Path) -> Path:
    """The card of a card or model path."""
    if path.suffix == ".onnx":
        card = path.with_name(f"{path.stem}.card.toml")
        if not card.exists():
            raise OnnxCardError(path, None, f"no card beside the model (expected {card.name})")
        return card
    if path.suffix == ".toml":
        return path
    raise OnnxCardError(path, None, "expected an ONNX card (.toml) or a .onnx file with a card beside it")


def load_onnx_policy(path: str | Path, *, engine: Engine | str = Engine.AUTO) -> OnnxPolicy:
    """Load an ONNX controller from its card (``.toml``) or its ``.onnx`` with ``<stem>.card.toml`` beside it."""
    p = Path(path)
    try:
        eng = Engine(engine)
    except ValueError:
        raise InputError(None, "engine", f"unknown engine {engine!r} (allowed: {', '.join(Engine)})") from None
    card_path = _resolve_paths(p)
    card, card_bytes = load_card(card_path)
    if p.suffix == ".onnx" and p.resolve() != card.model_path.resolve():
        raise OnnxCardError(card_path, "model", f"names {card.model_path}, not the model {p} it is beside")
    if not os.path.lexists(card.model_path):
        raise OnnxCardError(card_path, "model", f"no such model file {str(card.model_path)!r}")
    model_bytes = read_model_bytes(card.model_path)
    sha = hashlib.sha256(model_bytes).hexdigest()
    if sha != card.model_sha256:  # before the bytes are parsed: a swapped model is never even decoded
        raise OnnxCardError(card_path, "model_sha256", f"expected {card.model_sha256[:16]}..., but "
                            f"{card.model_path.name} has {sha[:16]}...: not the model the card pins, refused")
    model = parse_model(model_bytes, card.model_path)
    opset = default_opset(model, card.model_path)
    fixed_batch = _check_card_fits(card, model)
    card_sha = hashlib.sha256(card_bytes).hexdigest()
    base: dict[str, Any] = dict(requested=eng, model_path=str(card.model_path), card_path=str(card_path),
                                onnx_sha256=sha, card_sha256=card_sha, opset=opset,
                                onnxruntime_version=onnxruntime_version())

    runner: OnnxGraph | _OrtEngine
    check: CrossCheckResult | None = None
    ort_refusal = importer_refusal = None
    if eng is Engine.CAGEVERIFY:
        runner = OnnxGraph(model, card.model_path)
        used = Engine.CAGEVERIFY
    elif eng is Engine.ONNXRUNTIME:
        ort, ort_refusal = _open_ort(model_bytes, card.model_path)
        if ort is None:
            raise OnnxModelError(card.model_path, "onnxruntime", f"refuses the model: {ort_refusal}")
        runner, used = ort, Engine.ONNXRUNTIME
    else:
        ort, ort_refusal = _open_ort(model_bytes, card.model_path)
        ours, importer_refusal = _open_ours(model, card.model_path)
        if ort is not None and ours is not None:
            x = card.model_input(cross_check_sample(card))
            # a model whose batch is fixed at 1 is cross-checked row by row
            batches = [x[i:i + 1] for i in range(x.shape[0])] if fixed_batch else [x]
            results = [_cross_check_engines(ours, ort, {card.input_name: b}, b.shape[0], CROSS_CHECK_ATOL,
                                            CROSS_CHECK_RTOL) for b in batches]
            bad = [r for r in results if not r.ok]
            worst = max(results, key=lambda r: r.max_abs_diff)
            check = CrossCheckResult(not bad, worst.max_abs_diff, worst.worst_output, x.shape[0], worst.outputs,
                                     problem=bad[0].problem if bad else None)
            if bad:
                raise CrossCheckError(f"{card.model_path}: onnxruntime and cageverify's importer disagree on the "
                                      f"cross-check sample: {check.problem}")
        if ort is not None:
            runner, used = ort, Engine.ONNXRUNTIME
        elif ours is not None:
            runner, used = ours, Engine.CAGEVERIFY
        else:
            raise NoEngineError(card.model_path, None, f"no engine runs the model: onnxruntime: {ort_refusal}; "
                                f"cageverify importer: {importer_refusal}")
    prov = Provenance(engine=used, onnxruntime_refusal=ort_refusal, importer_refusal=importer_refusal,
                      cross_check=check, **base)
    policy = OnnxPolicy(card, prov, runner, fixed_batch)
    # probe once: the output's batch axis and the card's output.index, before any episode runs
    policy.action_of(policy.raw_output(cross_check_sample(card)[:4]))
    log.info("ONNX policy %s runs on %s (cross-check: %s)", card_path, used,
             "skipped" if check is None else f"max |diff| {check.max_abs_diff:.3g}")
    return policy

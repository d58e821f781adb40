"""cageverify's own importer: a numpy interpreter of feed-forward ONNX graphs (docs/onnx.md
lists the ops), in the tensors' own element types.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.onnx_policy.model import (
    RECURRENT_OPS,
    OnnxModelError,
    UnsupportedGraphError,
    default_opset,
    graph_signature,
    one_line,
    read_model,
)

log = logging.getLogger(__name__)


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


def _float_like(x: Array, value: float) -> Any:
    """A float attribute in the tensor's own type: float32 stays float32."""
    return x.dtype.type(value)


def _leaky_relu(ctx: _Ctx, x: Array) -> Array:
    return np.where(x < 0, _float_like(x, ctx.attr("alpha", 0.01)) * x, x)


def _elu(ctx: _Ctx, x: Array) -> Array:
    neg = _float_like(x, ctx.attr("alpha", 1.0)) * (np.exp(np.minimum(x, _float_like(x, 0.0))) - _float_like(x, 1.0))
    return np.where(x < 0, neg, x)


def _sigmoid(ctx: _Ctx, x: Array) -> Array:
    one = _float_like(x, 1.0)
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
        y = _float_like(y, alpha) * y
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
        y = y + (c if beta == 1.0 else _float_like(c, beta) * c)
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
        lo = None if lo is None else _float_like(x, lo)
        hi = None if hi is None else _float_like(x, hi)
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
    "Relu": _unary(lambda c, x: np.maximum(x, _float_like(x, 0.0))),
    "LeakyRelu": _unary(_leaky_relu),
    "Elu": _unary(_elu),
    "Tanh": _unary(lambda c, x: np.tanh(x)),
    "Sigmoid": _unary(_sigmoid),
    "Softplus": _unary(lambda c, x: np.logaddexp(_float_like(x, 0.0), x)),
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
    def nodes(self) -> tuple[_Node, ...]:
        """The nodes in the order they run (a topological order of the graph)."""
        return tuple(self._order)

    @property
    def constants(self) -> Mapping[str, Array]:
        """The initializers by name, in their own element types."""
        return dict(self._consts)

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
                raise OnnxModelError(self.source, node.label, f"{node.op}: {one_line(err)}") from None
            for name, value in zip(node.outputs, outs, strict=False):
                if name:
                    env[name] = np.asarray(value)
        return {name: env[name] for name in want}


# ================================================================== onnxruntime

"""An ONNX controller with its card as a :class:`~cageverify.analysis.reach.network.FeedForward`.

:func:`from_onnx` turns what the card and the model compute, from our observation to our
action, into exact layers, so that the loop's proofs bound the controller as it runs:

* the card's features, ``(field - offset) * scale`` of our observation fields;
* the model's graph, walked from the card's input to its output: Gemm, MatMul, Add, Sub,
  Mul and Div by constants, Relu, Tanh, Sigmoid (``1/2 + tanh(z/2)/2``, exactly), LeakyRelu
  and Clip (by ReLUs, exactly), and the shape ops that keep a sample's values in order
  (Identity, Cast, Flatten, Reshape, Squeeze, Unsqueeze);
* the card's output element, its action mapping ``y * scale + offset`` and the clip to
  [-1, 1] that :class:`~cageverify.onnx_policy.OnnxPolicy` applies.

Every weight is taken as the float it is (a float32 is a float64 exactly), and every
layer added (a selection, a bias, a diagonal) holds exact values: nothing is rounded in
taking the network, so the bound is of the controller in exact real arithmetic (its
float32 inference differs by rounding, outside the claim as for the shipped actors). What
cannot be put in exact layers is refused with one line naming the model's node: a branch
(a value used twice), an op without a sound relaxation here (Elu, Softplus, Concat,
Gather), a card's window of more than one observation (a memory the loop does not model).
A division by a constant is exact too: folded into the input's scaling before any layer,
else the layer's exact divisor.
"""

from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.analysis.reach.network import FeedForward, Layer, NetworkError

#: our observation's fields as rows over (v, a, v_rel, th) (cageverify.onnx_policy.card.FIELDS)
FIELD_ROWS = {"v_host_mps": (1, 0, 0, 0), "a_host_mps2": (0, 1, 0, 0), "v_rel_mps": (0, 0, 1, 0),
              "th_s": (0, 0, 0, 1), "v_lead_mps": (1, 0, -1, 0)}
#: the ops that only reshape a sample's values, keeping their order
SHAPE_OPS = ("Identity", "Cast", "Flatten", "Reshape", "Squeeze", "Unsqueeze")
SUPPORTED = ("Gemm", "MatMul", "Add", "Sub", "Mul", "Div", "Relu", "Tanh", "Sigmoid", "LeakyRelu", "Clip",
             *SHAPE_OPS)


class _Chain:
    """The layers built so far, over a sample's values as one vector of ``width``."""

    def __init__(self, source: Path, width: int) -> None:
        self.source = source
        self.width = width
        self.layers: list[Layer] = []
        self.scale = [Fraction(1)] * width  # the network's input scaling (x / scale), exact
        self.foldable = True  # a division is folded into the scaling while no layer exists

    def err(self, where: str, problem: str) -> NetworkError:
        return NetworkError(self.source, where, problem)

    def linear(self, weight: np.ndarray, bias: np.ndarray) -> None:
        w = np.asarray(weight, dtype=np.float64)
        b = np.asarray(bias, dtype=np.float64).reshape(-1)
        if w.shape[1] != self.width or b.shape != (w.shape[0],):
            raise self.err("layers", f"a layer of shape {w.shape} does not follow a vector of {self.width}")
        self.layers.append(Layer(w.copy(), b.copy(), "none"))
        self.width = w.shape[0]
        self.foldable = False

    def bias(self, c: np.ndarray) -> None:
        """x + c: into the last layer's bias where that is exact (a layer without activation
        whose bias plus c are floats exactly), else a layer of its own."""
        if self.layers and self.layers[-1].activation == "none" and self.layers[-1].divisor is None:
            last = self.layers[-1]
            b = last.bias + c
            if all(Fraction(float(x)) + Fraction(float(y)) == Fraction(float(z))
                   for x, y, z in zip(last.bias, c, b, strict=True)):
                self.layers[-1] = Layer(last.weight, b, "none")
                return
        self.linear(np.eye(self.width), c)

    def divide(self, d: list[Fraction]) -> None:
        """x / d, exactly: the last layer's divisor where it has no activation yet."""
        if not (self.layers and self.layers[-1].activation == "none"):
            self.linear(np.eye(self.width), np.zeros(self.width))
        last = self.layers[-1]
        old = last.divisor or (Fraction(1),) * self.width
        self.layers[-1] = Layer(last.weight, last.bias, "none", tuple(a * b for a, b in zip(old, d, strict=True)))

    def activate(self, activation: str) -> None:
        if self.layers and self.layers[-1].activation == "none":
            last = self.layers[-1]
            self.layers[-1] = Layer(last.weight, last.bias, activation, last.divisor)
        else:
            self.linear(np.eye(self.width), np.zeros(self.width))
            self.activate(activation)

    def relu_pair(self, upper: np.ndarray, lower: np.ndarray, out_w: tuple[float, float], out_b: np.ndarray) -> None:
        """out = out_w[0] relu(x - upper) + out_w[1] relu(lower - x) + out_b, per value."""
        n, eye = self.width, np.eye(self.width)
        self.linear(np.vstack([eye, -eye]), np.concatenate([-upper, lower]))
        self.activate("relu")
        self.linear(np.hstack([out_w[0] * eye, out_w[1] * eye]), out_b)
        assert self.width == n


def _vector(c: np.ndarray, width: int, chain: _Chain, where: str) -> np.ndarray:
    """A constant broadcast over a sample's vector: a scalar or ``width`` values (leading 1s)."""
    a = np.asarray(c, dtype=np.float64)
    if a.size == 1:
        return np.full(width, float(a.reshape(-1)[0]))
    if a.shape[-1] == width and a.size == width:
        return a.reshape(-1)
    raise chain.err(where, f"a constant of shape {list(a.shape)} does not broadcast over the sample's {width} "
                           "values along its last axis")


def _const_floats(a: np.ndarray, chain: _Chain, where: str) -> np.ndarray:
    if a.dtype.kind != "f":
        raise chain.err(where, f"a constant of element type {a.dtype} (floats only)")
    if not np.all(np.isfinite(a)):
        raise chain.err(where, "a non-finite constant")
    return np.asarray(a, dtype=np.float64)


def _new_shape(op: str, node: Any, shape: tuple[int, ...], consts: dict[str, np.ndarray], opset: int,
               chain: _Chain, where: str) -> tuple[int, ...]:
    """A sample's shape after a shape op (the batch axis first and kept)."""
    size = math.prod(shape)
    rank = len(shape) + 1
    if op in ("Identity", "Cast"):
        if op == "Cast" and node.attrs.get("to") not in (1, 10, 11, 16):
            raise chain.err(where, "a Cast to a non-float type")
        return shape
    if op == "Flatten":
        axis = int(node.attrs.get("axis", 1))
        if axis != 1:
            raise chain.err(where, f"Flatten on axis {axis} would merge the batch axis (only axis 1)")
        return (size,)

    def axes() -> list[int]:
        raw = node.attrs.get("axes") if opset < 13 else (consts.get(node.inputs[1]) if len(node.inputs) > 1 else None)
        if raw is None:
            raise chain.err(where, f"{op} without constant axes")
        return [int(a) for a in np.asarray(raw).reshape(-1)]

    if op == "Squeeze":
        ax = sorted({a % rank for a in axes()})
        if 0 in ax or any(shape[a - 1] != 1 for a in ax):
            raise chain.err(where, "Squeeze of the batch axis or of an axis longer than 1")
        return tuple(d for i, d in enumerate(shape, start=1) if i not in ax)
    if op == "Unsqueeze":
        full = [None, *shape]
        out_rank = rank + len(axes())
        ax = sorted({a % out_rank for a in axes()})
        if 0 in ax:
            raise chain.err(where, "Unsqueeze before the batch axis")
        for a in ax:
            full.insert(a, 1)
        return tuple(int(d) for d in full[1:])  # type: ignore[arg-type]
    target = consts.get(node.inputs[1]) if len(node.inputs) > 1 else None  # Reshape
    if target is None:
        raise chain.err(where, "Reshape to a shape that is not a constant")
    t = [int(d) for d in np.asarray(target).reshape(-1)]
    if not t or t[0] not in (-1, 0) or node.attrs.get("allowzero", 0):
        raise chain.err(where, f"Reshape to {t}: the batch axis must stay first (as 0 or -1)")
    dims = [shape[i - 1] if d == 0 and i - 1 < len(shape) else d for i, d in enumerate(t[1:], start=1)]
    if dims.count(-1) > 1 or any(d < -1 or d == 0 for d in dims):
        raise chain.err(where, f"Reshape to {t} is not a shape of the sample")
    if -1 in dims:
        known = math.prod(d for d in dims if d != -1)
        if known == 0 or size % known:
            raise chain.err(where, f"Reshape to {t} does not fit {size} values")
        dims[dims.index(-1)] = size // known
    if math.prod(dims) != size:
        raise chain.err(where, f"Reshape to {t} does not hold the sample's {size} values")
    return tuple(dims)


def from_onnx(policy: Any) -> FeedForward:
    """The network of a loaded ONNX controller (:func:`cageverify.onnx_policy.load_onnx_policy`),
    card included (module doc); raises :class:`NetworkError` for what it cannot take."""
    import hashlib

    from cageverify.onnx_policy.graph import OnnxGraph
    from cageverify.onnx_policy.model import parse_model, read_model_bytes

    card = policy.card
    source = Path(card.model_path)
    if card.window != 1:
        raise NetworkError(card.path, "input.window", f"a window of {card.window} observations is a memory the "
                                                      "loop's proofs do not model (window = 1 is supported)")
    data = read_model_bytes(source)
    if hashlib.sha256(data).hexdigest() != policy.provenance.onnx_sha256:
        raise NetworkError(source, None, "the model changed on disk since the policy was loaded")
    graph = OnnxGraph(parse_model(data, source), source)
    consts: dict[str, np.ndarray] = {k: np.asarray(v) for k, v in graph.constants.items()}
    chain = _Chain(source, 4)  # our observation (v, a, v_rel, th)
    # the card's features: (field - offset) * scale
    rows = np.array([FIELD_ROWS[f.field] for f in card.features], dtype=np.float64)
    offsets = np.array([f.offset for f in card.features])
    scales = np.array([f.scale for f in card.features])
    if rows.shape != (4, 4) or not np.array_equal(rows, np.eye(4)) or offsets.any():
        chain.linear(rows, -offsets)
    if np.any(scales != 1):
        chain.linear(np.diag(scales), np.zeros(len(scales)))
    current, shape = card.input_name, tuple(card.input_shape[1:])
    uses = {current: 0}
    for node in graph.nodes:
        where = f"graph.node[{node.index}] {node.name!r}" if node.name else f"graph.node[{node.index}]"
        ins = [x for x in node.inputs if x]
        if node.op == "Constant" and not ins:
            consts[node.outputs[0]] = _constant_value(node, chain, where)
            continue
        if current not in ins:
            if all(x in consts for x in ins) and node.op in ("Identity", "Cast") and ins:
                consts[node.outputs[0]] = consts[ins[0]]
                continue
            raise chain.err(where, f"{node.op} does not read the running value (the graph is not a chain of "
                                   "layers from the input)")
        if ins.count(current) > 1 or uses[current] > 0:
            raise chain.err(where, f"{node.op} uses a value twice (the graph branches)")
        uses[current] += 1
        others = [x for x in ins if x != current]
        if any(x not in consts for x in others):
            raise chain.err(where, f"{node.op} combines the running value with a computed one (only constants)")
        op, width = node.op, math.prod(shape)
        if op not in SUPPORTED:
            raise chain.err(where, f"op {op} has no exact layer or sound relaxation here (supported: "
                                   f"{', '.join(SUPPORTED)})")
        if op in SHAPE_OPS:
            shape = _new_shape(op, node, shape, consts, graph.opset, chain, where)
        elif op in ("Gemm", "MatMul"):
            if node.inputs[0] != current or math.prod(shape[:-1]) != 1:
                raise chain.err(where, f"{op} must multiply the sample's vector from the left")
            b = _const_floats(consts[node.inputs[1]], chain, where)
            if op == "Gemm":
                if node.attrs.get("transA", 0):
                    raise chain.err(where, "Gemm with transA")
                if node.attrs.get("transB", 0):
                    b = b.T
                alpha = float(node.attrs.get("alpha", 1.0))
                bias = np.zeros(b.shape[1])
                if len(node.inputs) > 2 and node.inputs[2]:
                    bias = float(node.attrs.get("beta", 1.0)) * _vector(_const_floats(consts[node.inputs[2]], chain,
                                                                                       where), b.shape[1], chain, where)
                b = alpha * b  # float32 x float32 in float64: exact
            else:
                bias = np.zeros(b.shape[1])
            if b.ndim != 2 or b.shape[0] != width:
                raise chain.err(where, f"{op} weight of shape {list(b.shape)} does not take {width} values")
            chain.linear(b.T, bias)
            shape = (*shape[:-1], b.shape[1])
        elif op in ("Add", "Sub", "Mul", "Div"):
            c = _vector(_const_floats(consts[others[0]], chain, where), width, chain, where)
            first = node.inputs[0] == current
            if op in ("Add", "Sub") and (first or op == "Add"):
                chain.bias(c if op == "Add" else -c)
            elif op == "Sub":
                chain.linear(-np.eye(width), c)
            elif op == "Mul":
                chain.linear(np.diag(c), np.zeros(width))
            else:
                if not first or np.any(c == 0):
                    raise chain.err(where, "Div of a constant by the running value, or by 0")
                if chain.foldable:  # folded into the input's scaling
                    chain.scale = [s * Fraction(float(x)) for s, x in zip(chain.scale, c, strict=True)]
                else:
                    chain.divide([Fraction(float(x)) for x in c])
        elif op in ("Relu", "Tanh"):
            chain.activate(op.lower())
        elif op == "Sigmoid":  # 1/2 + tanh(z/2)/2, exactly
            chain.linear(np.eye(width) / 2, np.zeros(width))
            chain.activate("tanh")
            chain.linear(np.eye(width) / 2, np.full(width, 0.5))
        elif op == "LeakyRelu":  # relu(x) - alpha relu(-x)
            alpha = float(node.attrs.get("alpha", 0.01))
            chain.relu_pair(np.zeros(width), np.zeros(width), (1.0, -alpha), np.zeros(width))
        else:  # Clip
            lo, hi = _clip_bounds(node, consts, graph.opset, chain, where)
            _clip(chain, lo, hi)
        current = node.outputs[0]
        uses[current] = 0
    if current != card.output_name:
        raise NetworkError(source, f"graph.output {card.output_name!r}", "is not the end of the chain of layers "
                                                                         "from the card's input")
    width = math.prod(shape)
    if not -width <= card.output_index < width:
        raise NetworkError(card.path, "output.index", f"{card.output_index} is out of range for {width} values")
    if width > 1:
        sel = np.zeros((1, width))
        sel[0, card.output_index % width] = 1.0
        chain.linear(sel, np.zeros(1))
    last_tanh = chain.layers[-1].activation == "tanh" if chain.layers else False
    if card.action_scale != 1 or card.action_offset != 0:
        chain.linear(np.array([[card.action_scale]]), np.array([card.action_offset]))
        last_tanh = False
    if not last_tanh:  # the policy's clip to [-1, 1] (a tanh output is inside already)
        _clip(chain, -1.0, 1.0)
    if not chain.layers:
        raise NetworkError(source, None, "the model computes no layer")
    return FeedForward(tuple(chain.scale), tuple(chain.layers))


def _clip(chain: _Chain, lo: float, hi: float) -> None:
    """min(max(x, lo), hi) = lo + relu(x - lo) - relu(x - hi), two ReLU units a value."""
    n, eye = chain.width, np.eye(chain.width)
    if math.isinf(lo) and math.isinf(hi):
        return
    if math.isinf(lo):  # min(x, hi) = hi - relu(hi - x)
        chain.linear(-eye, np.full(n, hi))
        chain.activate("relu")
        chain.linear(-eye, np.full(n, hi))
        return
    if math.isinf(hi):  # max(x, lo) = lo + relu(x - lo)
        chain.linear(eye, np.full(n, -lo))
        chain.activate("relu")
        chain.linear(eye, np.full(n, lo))
        return
    chain.linear(np.vstack([eye, eye]), np.concatenate([np.full(n, -lo), np.full(n, -hi)]))
    chain.activate("relu")
    chain.linear(np.hstack([eye, -eye]), np.full(n, lo))


def _clip_bounds(node: Any, consts: dict[str, np.ndarray], opset: int, chain: _Chain, where: str
                 ) -> tuple[float, float]:
    if opset < 11:
        lo, hi = node.attrs.get("min", -math.inf), node.attrs.get("max", math.inf)
    else:
        def bound(k: int, default: float) -> float:
            if len(node.inputs) <= k or not node.inputs[k]:
                return default
            if node.inputs[k] not in consts:
                raise chain.err(where, "Clip with a bound that is not a constant")
            return float(np.asarray(consts[node.inputs[k]]).reshape(-1)[0])
        lo, hi = bound(1, -math.inf), bound(2, math.inf)
    lo, hi = float(lo), float(hi)
    if math.isnan(lo) or math.isnan(hi) or lo > hi:
        raise chain.err(where, f"Clip to [{lo}, {hi}]")
    return lo, hi


def _constant_value(node: Any, chain: _Chain, where: str) -> np.ndarray:
    from onnx import numpy_helper

    value = node.attrs.get("value")
    if value is None:
        raise chain.err(where, "a Constant without a tensor value")
    return np.asarray(numpy_helper.to_array(value))


__all__ = ["FIELD_ROWS", "SUPPORTED", "from_onnx"]

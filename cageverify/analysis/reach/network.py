"""A learned policy's feed-forward network, bounded over a set of observations.

:class:`FeedForward` is the network as exact data: each layer's float weights (a float32
weight is a float64 exactly, so nothing is rounded in taking them), its activation
(ReLU, tanh, or none) and the observation scaling it starts with. Two bounds of its
output over a set of inputs:

* :func:`ibp`: interval bound propagation, every layer in the interval kernel;
* :func:`forms_through`: the layers in affine forms (DeepZ: a ReLU undecided over its
  input's enclosure is ``lambda d + [0, t]``, a tanh its chord plus a bounded error),
  so the correlation between units is kept, and the output's pre-activation also by
  CROWN-style back-substitution of linear ReLU bounds to the input (the tighter kept);
  used inside the closed-loop step, where the observation is itself a form over the
  state's symbols.

Both bound the network in exact real arithmetic (the float32 inference of the simulator
differs from it by rounding; that difference is outside the claim, as the simulator's
float64 rounding is for the loop). The deep actors read an 8-step window through an
LSTM and are refused (:class:`NetworkError`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.analysis.interval import Interval, meet, round_down, round_up
from cageverify.analysis.reach import forms as F
from cageverify.analysis.reach.forms import DenseForm
from cageverify.errors import InputError, InternalError

ACTIVATIONS = ("relu", "tanh", "none")


class NetworkError(InputError):
    """A policy whose network cannot be bounded (an LSTM, an unsupported layer)."""


@dataclass(frozen=True)
class Layer:
    """activation((weight h + bias) / divisor), the divisor exact (None: 1)."""

    weight: np.ndarray  # (out, in) float64
    bias: np.ndarray  # (out,) float64
    activation: str  # "relu", "tanh" or "none"
    #: per unit, an exact rational the pre-activation is divided by (an ONNX Div by a constant
    #: whose reciprocal is not a float)
    divisor: tuple[Fraction, ...] | None = None


@dataclass(frozen=True)
class FeedForward:
    """y = layers(x / scale) for an observation x (scale exact, per input)."""

    scale: tuple[Fraction, ...]
    layers: tuple[Layer, ...]

    def __post_init__(self) -> None:
        width = len(self.scale)
        for k, layer in enumerate(self.layers):
            if layer.activation not in ACTIVATIONS:
                raise NetworkError(None, f"layer {k}", f"unsupported activation {layer.activation!r}")
            if layer.weight.ndim != 2 or layer.weight.shape[1] != width or layer.bias.shape != (layer.weight.shape[0],):
                raise NetworkError(None, f"layer {k}", f"weights of shape {layer.weight.shape} do not follow "
                                                       f"a layer of width {width}")
            if not (np.all(np.isfinite(layer.weight)) and np.all(np.isfinite(layer.bias))):
                raise NetworkError(None, f"layer {k}", "non-finite weights")
            if layer.divisor is not None and (len(layer.divisor) != layer.weight.shape[0]
                                              or any(not isinstance(d, Fraction) or d == 0 for d in layer.divisor)):
                raise NetworkError(None, f"layer {k}", "a divisor must be one non-zero rational per unit")
            width = layer.weight.shape[0]
        if width != 1:
            raise NetworkError(None, "output", f"the network has {width} outputs; a policy has one action")

    @property
    def units(self) -> int:
        """Non-linear units: one fresh symbol each in :func:`forms_through`."""
        return sum(layer.weight.shape[0] for layer in self.layers if layer.activation != "none")

    def evaluate(self, x: np.ndarray) -> np.ndarray:
        """The network in float64 on a batch of observations (n, inputs) -> (n,)."""
        h = np.asarray(x, dtype=float) / np.array([float(s) for s in self.scale])
        for layer in self.layers:
            h = h @ layer.weight.T + layer.bias
            if layer.divisor is not None:
                h = h / np.array([float(d) for d in layer.divisor])
            if layer.activation == "relu":
                h = np.maximum(h, 0.0)
            elif layer.activation == "tanh":
                h = np.tanh(h)
        return h[:, 0]


def from_policy(policy: Any, source: str | Path | None = None) -> FeedForward:
    """The network of a loaded shipped policy (:func:`cageverify.train.export.load_policy`):
    its feed-forward ReLU layers and tanh head; an LSTM actor is refused (an ONNX controller
    with its card: :func:`cageverify.analysis.reach.onnx_net.from_onnx`)."""
    if getattr(policy, "_lstm", None) is not None:
        raise NetworkError(source, "architecture", "the deep actor reads an 8-step window through an LSTM; bounding "
                                                   "an LSTM is not supported (the shallow actors are)")
    layers = [Layer(np.asarray(w, dtype=np.float64).T.copy(), np.asarray(b, dtype=np.float64).copy(), "relu")
              for w, b in policy._ff]
    hw, hb = policy._head
    layers.append(Layer(np.asarray(hw, dtype=np.float64).T.copy(), np.asarray(hb, dtype=np.float64).copy(), "tanh"))
    scale = tuple(Fraction(float(s)) for s in np.asarray(policy._scale, dtype=np.float64))
    return FeedForward(scale, tuple(layers))


def _activate(activation: str, b: Interval) -> Interval:
    if activation == "relu":
        return Interval(max(b.lo, 0.0), max(b.hi, 0.0))
    if activation == "tanh":
        return F.tanh_interval(b)
    return b


def pre_activation(layer: Layer, j: int, inputs: Sequence[Interval]) -> Interval:
    """Unit j's pre-activation (w_j . x + b_j) / d_j over enclosures of its inputs (the interval kernel)."""
    acc = Interval(float(layer.bias[j]), float(layer.bias[j]))
    for k, hk in enumerate(inputs):
        w = float(layer.weight[j, k])
        if w != 0:
            acc = acc + Interval(w, w) * hk
    return acc if layer.divisor is None else acc.scale(1 / layer.divisor[j])


def ibp(net: FeedForward, inputs: Sequence[Interval]) -> Interval:
    """The output's enclosure by interval bound propagation (the interval kernel, layer by layer)."""
    h = [b.scale(1 / s) for b, s in zip(inputs, net.scale, strict=True)]
    for layer in net.layers:
        h = [_activate(layer.activation, pre_activation(layer, j, h)) for j in range(layer.weight.shape[0])]
    return h[0]


def affine_bounds(net: FeedForward, inputs: Sequence[Interval]) -> Interval:
    """The output's enclosure over a box of inputs by :func:`forms_through` (each input on
    its own symbol)."""
    m = len(inputs) + net.units + 1
    fs = [F.symbol(b, i, m) for i, b in enumerate(inputs)]
    nxt = [len(inputs)]

    def column() -> int:
        nxt[0] += 1
        return nxt[0] - 1

    return forms_through(net, fs, inputs, column)[1]


def random_relu(seed: int, widths: Sequence[int] = (4, 8, 8, 1)) -> FeedForward:
    """A seeded random ReLU network (weights N(0, 1), biases N(0, 0.25)), unscaled: the
    known-answer networks of the tests and the bench (small enough for :func:`milp_extreme`)."""
    rng = np.random.default_rng(seed)
    layers = [Layer(rng.normal(0, 1, (widths[k + 1], widths[k])), rng.normal(0, 0.5, widths[k + 1]),
                    "relu" if k < len(widths) - 2 else "none") for k in range(len(widths) - 1)]
    return FeedForward(tuple(Fraction(1) for _ in range(widths[0])), tuple(layers))


def forms_through(net: FeedForward, inputs: Sequence[DenseForm], boxes: Sequence[Interval],
                  column: Callable[[], int], *, crown: bool = True) -> tuple[DenseForm, Interval]:
    """The output as an affine form over the inputs' symbols, and its enclosure (met with
    interval propagation at every unit); ``column`` hands out a fresh symbol per unit.
    With ``crown`` the last layer's pre-activation is also bounded by back-substitution
    (:func:`_crown_output`) and the tighter of the two kept.

    A layer is computed on all its units at once: centres ``W c + b``, coefficients
    ``W G``, remainders ``|W| e`` plus every product's and sum's rounding, bounded by
    gamma_{n+2} (|W| (|c| + |g|_1) + |b|) for a dot product of n terms in any order."""
    fs = [F.scale(f, 1 / s) for f, s in zip(inputs, net.scale, strict=True)]
    m = fs[0].g.shape[0]
    if not all(f.finite for f in fs):
        return F.unbounded(m), Interval(-1.0, 1.0) if net.layers[-1].activation == "tanh" else Interval(-np.inf, np.inf)
    c = np.array([f.c for f in fs])
    G = np.stack([f.g for f in fs])
    e = np.array([f.e for f in fs])
    hb = [b.scale(1 / s) for b, s in zip(boxes, net.scale, strict=True)]
    c0, G0, e0 = c, G, e
    pre_bounds: list[list[Interval]] = []  # each hidden layer's pre-activation enclosures
    act_boxes: list[list[Interval]] = [list(hb)]  # each layer's input enclosures
    for li, layer in enumerate(net.layers):
        W, bias = layer.weight, layer.bias
        n = W.shape[1]
        gamma = (n + 2) * F.U / (1 - (n + 2) * F.U)
        aw = np.abs(W)
        l1 = np.abs(G).sum(axis=1)
        cn = W @ c + bias
        Gn = W @ G
        mag = aw @ (np.abs(c) + l1) + np.abs(bias)
        en = (aw @ e) * (1 + 2.0 ** -40) + gamma * mag * (1 + 2.0 ** -40) + (n + 2) * (m + 1) * 2 * F.TINY
        nf, nb = [], []
        pres: list[Interval] = []
        for j in range(W.shape[0]):
            pre = DenseForm(float(cn[j]), Gn[j], float(en[j]))
            if layer.divisor is not None:
                pre = F.scale(pre, 1 / layer.divisor[j])
            plain = pre_activation(layer, j, hb)
            pb = meet(pre.bounds(), plain.lo, plain.hi) if pre.finite else plain
            if pb is None:
                raise InternalError("a unit's two enclosures do not meet")
            if li == len(net.layers) - 1 and crown and li > 0 and all(
                    h.activation in ("relu", "none") for h in net.layers[:-1]) and all(
                    h.divisor is None for h in net.layers):
                pre, pb = _crown_output(net, pre_bounds, act_boxes, c0, G0, e0, pre, pb, column)
            f, b = _unit(layer.activation, pre, pb, column)
            nf.append(f)
            nb.append(b)
            pres.append(pb)
        pre_bounds.append(pres)
        act_boxes.append(list(nb))
        if not all(f.finite for f in nf):
            last = net.layers[-1].activation == "tanh"
            return F.unbounded(m), Interval(-1.0, 1.0) if last else Interval(-np.inf, np.inf)
        c = np.array([f.c for f in nf])
        G = np.stack([f.g for f in nf])
        e = np.array([f.e for f in nf])
        hb = nb
    out = DenseForm(float(c[0]), G[0], float(e[0]))
    return out, hb[0]


def _lines(lam: np.ndarray, lo: np.ndarray, hi: np.ndarray, upper: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per unit a line D z + c bounding relu(z) over [lo, hi] from above where the
    coefficient ``lam`` needs an upper bound (``upper`` and lam >= 0, or not upper and
    lam < 0), from below otherwise: active units relu = z, inactive 0; an undecided unit's
    upper line is the chord s (z - lo) with s = u / (u - l) rounded up (any s above it
    holds), its lower line alpha z with alpha 1 if u >= -l else 0 (CROWN's choice)."""
    D = np.where(lo >= 0, 1.0, 0.0)
    c = np.zeros_like(lo)
    und = (lo < 0) & (hi > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.nextafter(hi / (hi - lo), np.inf)
    s = np.minimum(np.where(und, s, 0.0), 1.0)
    want_upper = (lam >= 0) if upper else (lam < 0)
    cu = np.nextafter(-s * lo, np.inf)  # the chord's offset, rounded up (a higher line still holds)
    D = np.where(und & want_upper, s, np.where(und, np.where(hi >= -lo, 1.0, 0.0), D))
    c = np.where(und & want_upper, cu, c)
    return D, c


def _crown_side(net: FeedForward, pre_bounds: Sequence[Sequence[Interval]], act_boxes: Sequence[Sequence[Interval]],
                upper: bool) -> tuple[np.ndarray, float, float]:
    """The output's pre-activation bounded by a linear function of the network's (scaled)
    input, lam . x + off, from above (``upper``) or below, by back-substitution of the
    ReLU lines through every layer; and a bound of the float rounding of the whole
    computation (in the output's units) to add on that side."""
    last = net.layers[-1]
    lam = last.weight[0].astype(float).copy()
    off = float(last.bias[0])
    slack = 0.0
    for k in range(len(net.layers) - 2, -1, -1):
        layer = net.layers[k]
        lo = np.array([b.lo for b in pre_bounds[k]])
        hi = np.array([b.hi for b in pre_bounds[k]])
        zmax = np.maximum(np.abs(lo), np.abs(hi))
        if layer.activation == "none":
            D, c = np.ones_like(lo), np.zeros_like(lo)
        else:
            D, c = _lines(lam, lo, hi, upper)
        v = lam * D  # one rounding per entry: relative U
        slack += F.U * float(np.abs(v) @ zmax)
        n = layer.weight.shape[1]
        gamma = (n + 2) * F.U / (1 - (n + 2) * F.U)
        term_c = float(lam @ c)
        term_b = float(v @ layer.bias)
        slack += gamma * (float(np.abs(lam) @ np.abs(c)) + float(np.abs(v) @ np.abs(layer.bias)))
        off = off + term_c + term_b
        slack += F.U * (abs(off) + abs(term_c) + abs(term_b))
        xmax = np.array([max(abs(b.lo), abs(b.hi)) for b in act_boxes[k]])
        lam_new = v @ layer.weight
        gam_w = (layer.weight.shape[0] + 2) * F.U / (1 - (layer.weight.shape[0] + 2) * F.U)
        slack += gam_w * float((np.abs(v) @ np.abs(layer.weight)) @ xmax)
        lam = lam_new
    return lam, off, F.up(slack)


def _crown_output(net: FeedForward, pre_bounds: Sequence[Sequence[Interval]], act_boxes: Sequence[Sequence[Interval]],
                  c0: np.ndarray, G0: np.ndarray, e0: np.ndarray, deepz: DenseForm, deepz_b: Interval,
                  column: Callable[[], int]) -> tuple[DenseForm, Interval]:
    """The last layer's pre-activation by CROWN-style back-substitution: lower and upper
    linear functions L(x) <= y <= U(x) of the scaled input x = c0 + G0 xi (+- e0), their
    middle as a form plus a fresh symbol for max (U - L) / 2; kept if narrower than
    DeepZ's, and its bounds met with DeepZ's."""
    m = G0.shape[1]
    lu, ou, su = _crown_side(net, pre_bounds, act_boxes, True)
    ll, ol, sl = _crown_side(net, pre_bounds, act_boxes, False)
    n = c0.shape[0]
    gamma = (n + 4) * F.U / (1 - (n + 4) * F.U)

    def at_input(lam: np.ndarray, off: float) -> tuple[float, np.ndarray, float]:
        """lam . x + off over the symbols: centre, coefficients, the remainder's share and rounding."""
        cc = float(lam @ c0) + off
        gg = lam @ G0
        err = float(np.abs(lam) @ e0) + gamma * (float(np.abs(lam) @ (np.abs(c0) + np.abs(G0).sum(axis=1)))
                                                 + abs(off)) + (n + 4) * (m + 1) * 2 * F.TINY
        return cc, gg, F.up(err)

    cu, gu, eu = at_input(lu, ou)
    cl, gl, el = at_input(ll, ol)
    # centre plus (minus) the radius, the radius a bound of non-negative terms, the sum rounded outward
    hi = round_up(cu + F.up(float(np.abs(gu).sum()) + eu + su)) if np.isfinite(cu) else np.inf
    lo = round_down(cl - F.up(float(np.abs(gl).sum()) + el + sl)) if np.isfinite(cl) else -np.inf
    if not (np.isfinite(hi) and np.isfinite(lo)) or lo > hi:
        return deepz, deepz_b
    bounds = meet(deepz_b, lo, hi)
    if bounds is None:
        raise InternalError("the back-substituted and the affine bounds of the output do not meet")
    # y = (L + U) / 2 + d with |d| <= max (U - L) / 2: the middle is linear in x, so a form
    mid_c = cu / 2 + cl / 2
    mid_g = gu / 2 + gl / 2
    half = F.up(F.up(abs(cu - cl) / 2 + float(np.abs(gu - gl).sum()) / 2) + (eu + el + su + sl) / 2
                + 4 * F.U * (abs(cu) + abs(cl) + float(np.abs(gu).sum() + np.abs(gl).sum())))
    if not half < deepz.radius():
        return deepz, bounds
    g = mid_g.copy()
    col = column()
    g[col] = half
    return DenseForm(mid_c, g, 0.0), bounds


def _unit(activation: str, pre: DenseForm, pb: Interval, column: Callable[[], int]) -> tuple[DenseForm, Interval]:
    out_b = _activate(activation, pb)
    if activation == "none":
        return pre, pb
    if activation == "relu":
        if pb.lo >= 0:
            return pre, pb
        if pb.hi <= 0:
            return F.point(0.0, pre.g.shape[0]), Interval(0.0, 0.0)
        f = F.relu_of(pre, pb, column())
    else:
        f = F.tanh_of(pre, pb, column())
    got = meet(f.bounds(), out_b.lo, out_b.hi)
    if got is None:
        raise InternalError("a unit's two enclosures do not meet")
    return f, got


def milp_extreme(net: FeedForward, box: Sequence[tuple[float, float]], sign: float) -> tuple[float, np.ndarray]:
    """The exact max (``sign`` 1) or min (-1) of a ReLU network's output (no tanh layer)
    over an input box, and where it is attained: a mixed-integer programme (big-M, the
    pre-activation bounds from interval propagation; scipy's HiGHS). The known answer the
    bounds are tested against; exponential in the undecided units, so for small networks."""
    from scipy.optimize import Bounds, LinearConstraint, milp

    if any(layer.activation == "tanh" for layer in net.layers):
        raise NetworkError(None, "activation", "the exact programme takes ReLU networks only")
    scale = np.array([float(s) for s in net.scale])
    box = [(lo / sc, hi / sc) for (lo, hi), sc in zip(box, scale, strict=True)]  # the scaled inputs are the variables
    n0 = len(box)
    names: list[tuple[str, int, int]] = [("x", 0, i) for i in range(n0)]
    lows, highs = [b[0] for b in box], [b[1] for b in box]
    integ = [0] * n0
    rows: list[tuple[dict[int, float], float, float]] = []
    prev = list(range(n0))
    prev_b = [Interval(lo, hi) for lo, hi in box]
    for k, layer in enumerate(net.layers):
        cur = []
        cur_b = []
        for j in range(layer.weight.shape[0]):
            pre = pre_activation(layer, j, prev_b)
            z = len(names)
            names.append(("z", k, j))
            lows.append(-np.inf)
            highs.append(np.inf)
            integ.append(0)
            coef = {z: -1.0 if layer.divisor is None else -float(layer.divisor[j])}  # W x - d z = -b
            for t, pi in enumerate(prev):
                coef[pi] = coef.get(pi, 0.0) + float(layer.weight[j, t])
            rows.append((coef, -float(layer.bias[j]), -float(layer.bias[j])))  # W x - z = -b
            if layer.activation == "none":
                cur.append(z)
                cur_b.append(pre)
                continue
            h, d = len(names), len(names) + 1
            names += [("h", k, j), ("d", k, j)]
            lows += [0.0, 0.0]
            highs += [np.inf, 1.0]
            integ += [0, 1]
            lo_, hi_ = pre.lo, pre.hi
            rows.append(({h: 1.0, z: -1.0}, 0.0, np.inf))  # h >= z
            rows.append(({h: 1.0, z: -1.0, d: -lo_}, -np.inf, -lo_))  # h <= z - L (1 - d)
            rows.append(({h: 1.0, d: -hi_}, -np.inf, 0.0))  # h <= U d
            cur.append(h)
            cur_b.append(Interval(max(lo_, 0.0), max(hi_, 0.0)))
        prev, prev_b = cur, cur_b
    nv = len(names)
    A = np.zeros((len(rows), nv))
    lo_r, hi_r = [], []
    for r, (coef, lo_v, hi_v) in enumerate(rows):
        for i, v in coef.items():
            A[r, i] = v
        lo_r.append(lo_v)
        hi_r.append(hi_v)
    c = np.zeros(nv)
    c[prev[0]] = -sign
    res = milp(c, constraints=LinearConstraint(A, lo_r, hi_r), integrality=np.array(integ),
               bounds=Bounds(np.array(lows), np.array(highs)), options={"mip_rel_gap": 1e-9})
    if res.status != 0:
        raise InternalError(f"the exact programme failed: {res.message}")
    return sign * -res.fun, res.x[:n0] * scale



__all__ = ["ACTIVATIONS", "FeedForward", "Layer", "NetworkError", "affine_bounds", "forms_through", "from_policy", "ibp", "milp_extreme", "pre_activation",
           "random_relu"]

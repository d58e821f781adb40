"""The small operations interface every rule is written against.

The cage rules (:mod:`cageverify.rules`) are written once, over an :class:`Ops`
object, and evaluated by each backend below:

=============  =========================================  =====================
backend        values                                     used by
=============  =========================================  =====================
NumpyOps       float arrays (any float dtype)             runtime, simulator
TorchOps       float tensors (any float dtype, device)    runtime, trainer
Z3Ops          z3 real and boolean terms                  prover
ExactOps       :class:`fractions.Fraction` scalars        counterexample replay, tests
ScalarOps      Python floats                              per-sample baseline
=============  =========================================  =====================

Only total operations are offered: there is no division that can divide by
zero, because the rules guard every denominator (see ``rules.metrics``).
Comparisons follow IEEE semantics on the float backends (a NaN compares false);
the rules compute a separate fault mask so that a NaN never decides anything.
"""

from __future__ import annotations

import math
from fractions import Fraction
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

V = TypeVar("V")  # a value: array, tensor, term or scalar
B = TypeVar("B")  # a boolean of the same backend


class Ops(Protocol, Generic[V, B]):
    """What a rule may do with values. Every method is elementwise."""

    def const(self, x: Fraction) -> V: ...
    def add(self, a: V, b: V) -> V: ...
    def sub(self, a: V, b: V) -> V: ...
    def mul(self, a: V, b: V) -> V: ...
    def div(self, a: V, b: V) -> V: ...  # callers guarantee b != 0
    def neg(self, a: V) -> V: ...
    def maximum(self, a: V, b: V) -> V: ...
    def minimum(self, a: V, b: V) -> V: ...
    def lt(self, a: V, b: V) -> B: ...
    def le(self, a: V, b: V) -> B: ...
    def and_(self, a: B, b: B) -> B: ...
    def or_(self, a: B, b: B) -> B: ...
    def not_(self, a: B) -> B: ...
    def where(self, c: B, a: V, b: V) -> V: ...
    def is_finite(self, a: V) -> B: ...


class NumpyOps:
    """numpy arrays of one float dtype. Constants are scalars of that dtype, so a
    float32 input gives float32 results and a float64 one float64."""

    name = "numpy"

    def __init__(self, dtype: Any = np.float64) -> None:
        self.dtype = np.dtype(dtype).type

    def const(self, x: Fraction) -> Any:
        return self.dtype(float(x))  # correctly rounded to double, then to dtype

    def add(self, a: Any, b: Any) -> Any:
        return np.add(a, b)

    def sub(self, a: Any, b: Any) -> Any:
        return np.subtract(a, b)

    def mul(self, a: Any, b: Any) -> Any:
        return np.multiply(a, b)

    def div(self, a: Any, b: Any) -> Any:
        return np.divide(a, b)

    def neg(self, a: Any) -> Any:
        return np.negative(a)

    def maximum(self, a: Any, b: Any) -> Any:
        return np.maximum(a, b)

    def minimum(self, a: Any, b: Any) -> Any:
        return np.minimum(a, b)

    def lt(self, a: Any, b: Any) -> Any:
        return np.less(a, b)

    def le(self, a: Any, b: Any) -> Any:
        return np.less_equal(a, b)

    def and_(self, a: Any, b: Any) -> Any:
        return np.logical_and(a, b)

    def or_(self, a: Any, b: Any) -> Any:
        return np.logical_or(a, b)

    def not_(self, a: Any) -> Any:
        return np.logical_not(a)

    def where(self, c: Any, a: Any, b: Any) -> Any:
        return np.where(c, a, b)

    def is_finite(self, a: Any) -> Any:
        return np.isfinite(a)

    def posinf(self) -> Any:
        """+inf, for presenting an infinite metric (never used by the rules)."""
        return self.dtype(np.inf)


class TorchOps:
    """torch tensors of one float dtype on one device. Constants are 0-d tensors."""

    name = "torch"

    def __init__(self, dtype: Any = None, device: Any = None) -> None:
        import torch

        self._t = torch
        self.dtype = dtype if dtype is not None else torch.float64
        self.device = device if device is not None else torch.device("cpu")
        self._consts: dict[Fraction, Any] = {}

    def const(self, x: Fraction) -> Any:
        c = self._consts.get(x)
        if c is None:
            c = self._t.tensor(float(x), dtype=self.dtype, device=self.device)
            self._consts[x] = c
        return c

    def add(self, a: Any, b: Any) -> Any:
        return self._t.add(a, b)

    def sub(self, a: Any, b: Any) -> Any:
        return self._t.sub(a, b)

    def mul(self, a: Any, b: Any) -> Any:
        return self._t.mul(a, b)

    def div(self, a: Any, b: Any) -> Any:
        return self._t.div(a, b)

    def neg(self, a: Any) -> Any:
        return self._t.neg(a)

    def maximum(self, a: Any, b: Any) -> Any:
        return self._t.maximum(a, b)

    def minimum(self, a: Any, b: Any) -> Any:
        return self._t.minimum(a, b)

    def lt(self, a: Any, b: Any) -> Any:
        return self._t.lt(a, b)

    def le(self, a: Any, b: Any) -> Any:
        return self._t.le(a, b)

    def and_(self, a: Any, b: Any) -> Any:
        return self._t.logical_and(a, b)

    def or_(self, a: Any, b: Any) -> Any:
        return self._t.logical_or(a, b)

    def not_(self, a: Any) -> Any:
        return self._t.logical_not(a)

    def where(self, c: Any, a: Any, b: Any) -> Any:
        return self._t.where(c, a, b)

    def is_finite(self, a: Any) -> Any:
        return self._t.isfinite(a)

    def posinf(self) -> Any:
        """+inf, for presenting an infinite metric (never used by the rules)."""
        return self._t.tensor(float("inf"), dtype=self.dtype, device=self.device)


class Z3Ops:
    """z3 terms over the reals: the exact mathematics of the spec.

    Inputs are symbolic reals and so always finite; the fault path is encoded
    by passing a free boolean for the fault mask instead (see the prover).
    """

    name = "z3"

    def __init__(self) -> None:
        import z3

        self._z3 = z3

    def const(self, x: Fraction) -> Any:
        return self._z3.RealVal(f"{x.numerator}/{x.denominator}")

    def add(self, a: Any, b: Any) -> Any:
        return a + b

    def sub(self, a: Any, b: Any) -> Any:
        return a - b

    def mul(self, a: Any, b: Any) -> Any:
        return a * b

    def div(self, a: Any, b: Any) -> Any:
        return a / b

    def neg(self, a: Any) -> Any:
        return -a

    def maximum(self, a: Any, b: Any) -> Any:
        return self._z3.If(a >= b, a, b)

    def minimum(self, a: Any, b: Any) -> Any:
        return self._z3.If(a <= b, a, b)

    def lt(self, a: Any, b: Any) -> Any:
        return a < b

    def le(self, a: Any, b: Any) -> Any:
        return a <= b

    def and_(self, a: Any, b: Any) -> Any:
        return self._z3.And(a, b)

    def or_(self, a: Any, b: Any) -> Any:
        return self._z3.Or(a, b)

    def not_(self, a: Any) -> Any:
        return self._z3.Not(a)

    def where(self, c: Any, a: Any, b: Any) -> Any:
        return self._z3.If(c, a, b)

    def is_finite(self, a: Any) -> Any:
        return self._z3.BoolVal(True)



def to_exact(x: object) -> Fraction | float:
    """A Fraction for a finite number; a non-finite float is kept as it is."""
    if isinstance(x, Fraction):
        return x
    if isinstance(x, int | str):
        return Fraction(x)
    f = float(x)  # type: ignore[arg-type]
    return Fraction(f) if math.isfinite(f) else f


class ExactOps:
    """Exact rational scalars (Fraction). A non-finite float input is allowed and
    flagged by ``is_finite``; the rules never let it decide a result."""

    name = "exact"

    def const(self, x: Fraction) -> Any:
        return x

    def add(self, a: Any, b: Any) -> Any:
        return a + b

    def sub(self, a: Any, b: Any) -> Any:
        return a - b

    def mul(self, a: Any, b: Any) -> Any:
        return a * b

    def div(self, a: Any, b: Any) -> Any:
        return a / b

    def neg(self, a: Any) -> Any:
        return -a

    def maximum(self, a: Any, b: Any) -> Any:
        return a if a >= b else b

    def minimum(self, a: Any, b: Any) -> Any:
        return a if a <= b else b

    def lt(self, a: Any, b: Any) -> bool:
        return bool(a < b)

    def le(self, a: Any, b: Any) -> bool:
        return bool(a <= b)

    def and_(self, a: bool, b: bool) -> bool:
        return a and b

    def or_(self, a: bool, b: bool) -> bool:
        return a or b

    def not_(self, a: bool) -> bool:
        return not a

    def where(self, c: bool, a: Any, b: Any) -> Any:
        return a if c else b

    def is_finite(self, a: Any) -> bool:
        return isinstance(a, Fraction | int) or math.isfinite(a)



class ScalarOps(ExactOps):
    """Python floats, one sample at a time: the plain per-sample baseline."""

    name = "scalar"

    def const(self, x: Fraction) -> Any:
        return float(x)

    def maximum(self, a: Any, b: Any) -> Any:
        # NaN-propagating like np.maximum, so the baseline computes the same thing
        if a != a or b != b:
            return math.nan
        return a if a >= b else b

    def minimum(self, a: Any, b: Any) -> Any:
        if a != a or b != b:
            return math.nan
        return a if a <= b else b

    def div(self, a: Any, b: Any) -> Any:
        try:
            return a / b
        except ZeroDivisionError:
            return math.copysign(math.inf, a) if a else math.nan

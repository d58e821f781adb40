"""The one graph recorder: an :class:`~cageverify.ops.Ops` backend that records the
operations of the rules (or of the closed-loop step) into a hash-consed graph instead
of computing them.

Two modes, one recorder. ``exact=False`` records every operation as written, for the
compiled kernel (:mod:`cageverify.kernel`), whose float semantics must match numpy's bit
for bit: nothing is folded, ``is_finite`` is kept. ``exact=True`` records the step the
analyses interpret (:mod:`cageverify.analysis.step_graph`): constants are rationals and
operations on them are folded with the exact semantics of :class:`~cageverify.ops.ExactOps`
(so constant flags select their branches), the identities ``x + 0``, ``x * 1``, ``x * 0``
and the boolean shortcuts are applied, and ``is_finite`` is True (the inputs are reals).
Graphs are interpreted by the compiled kernel, by z3, by interval arithmetic and exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

from cageverify.errors import InternalError
from cageverify.ops import ExactOps


@dataclass(frozen=True)
class GraphNode:
    """One recorded operation: ``op`` over the nodes ``args``. A ``const`` holds its exact
    value (a rational, or a bool for a boolean), an ``input`` its position; ``kind`` is
    "r" (real) or "b" (boolean)."""

    op: str
    args: tuple[int, ...] = ()
    value: Fraction | bool | None = None
    kind: str = "r"


@dataclass(frozen=True)
class Sym:
    """A recorded value handed back to the traced code: the index of its node."""

    node: int


class GraphRecorder:
    """An Ops backend that records into :attr:`nodes`; identical sub-expressions are
    shared (hash-consing). Values are :class:`Sym` (``exact=False``) or plain node
    indices (``exact=True``, the step graph's convention)."""

    name = "trace"

    def __init__(self, *, exact: bool) -> None:
        self.exact = exact
        self.nodes: list[GraphNode] = []
        self._index: dict[GraphNode, int] = {}
        self.inputs: list[int] = []
        self._exact_ops = ExactOps()

    # ------------------------------------------------------------ recording
    def _add(self, node: GraphNode) -> int:
        idx = self._index.get(node)
        if idx is None:
            idx = len(self.nodes)
            self.nodes.append(node)
            self._index[node] = idx
        return idx

    def _node_of(self, v: Any) -> int:
        return v.node if isinstance(v, Sym) else int(v)

    def _out(self, idx: int) -> Any:
        return idx if self.exact else Sym(idx)

    def _const_value(self, i: int) -> Fraction | bool | None:
        n = self.nodes[i]
        return n.value if (self.exact and n.op == "const") else None

    def input(self) -> Any:
        """A fresh input, numbered in order of creation."""
        idx = self._add(GraphNode("input", (), Fraction(len(self.inputs))))
        self.inputs.append(idx)
        return self._out(idx)

    def const(self, x: Fraction) -> Any:
        return self._out(self._add(GraphNode("const", (), Fraction(x))))

    def _bconst(self, x: bool) -> int:
        return self._add(GraphNode("const", (), bool(x), "b"))

    def posinf(self) -> Any:
        return self._out(self._add(GraphNode("posinf")))

    def _fold(self, op: str, args: tuple[int, ...]) -> Any:
        vals = [self._const_value(a) for a in args]
        if self.exact and all(v is not None for v in vals) and all(self.nodes[a].op != "posinf" for a in args):
            return getattr(self._exact_ops, op)(*vals)
        return None

    def _real(self, op: str, *args: Any) -> Any:
        ix = tuple(self._node_of(a) for a in args)
        v = self._fold(op, ix)
        if v is not None:
            return self.const(v)
        return self._out(self._add(GraphNode(op, ix)))

    def _bool(self, op: str, *args: Any) -> Any:
        ix = tuple(self._node_of(a) for a in args)
        v = self._fold(op, ix)
        if v is not None:
            return self._out(self._bconst(v))
        return self._out(self._add(GraphNode(op, ix, kind="b")))

    # ------------------------------------------------------------ the Ops interface
    def add(self, a: Any, b: Any) -> Any:
        if self._const_value(self._node_of(b)) == 0:
            return a
        if self._const_value(self._node_of(a)) == 0:
            return b
        return self._real("add", a, b)

    def sub(self, a: Any, b: Any) -> Any:
        if self._const_value(self._node_of(b)) == 0:
            return a
        return self._real("sub", a, b)

    def mul(self, a: Any, b: Any) -> Any:
        ia, ib = self._node_of(a), self._node_of(b)
        if self._const_value(ia) == 1:
            return b
        if self._const_value(ib) == 1:
            return a
        if (self._const_value(ia) == 0 and self.nodes[ib].op != "posinf") or (self._const_value(ib) == 0 and self.nodes[ia].op != "posinf"):
            return self.const(Fraction(0))
        return self._real("mul", a, b)

    def div(self, a: Any, b: Any) -> Any:
        ib = self._node_of(b)
        if self._const_value(ib) == 0:
            raise InternalError("the traced step divides by the constant 0")
        if self._const_value(ib) == 1:
            return a
        return self._real("div", a, b)

    def neg(self, a: Any) -> Any:
        return self._real("neg", a)

    def maximum(self, a: Any, b: Any) -> Any:
        return a if (self.exact and a == b) else self._real("maximum", a, b)

    def minimum(self, a: Any, b: Any) -> Any:
        return a if (self.exact and a == b) else self._real("minimum", a, b)

    def lt(self, a: Any, b: Any) -> Any:
        return self._bool("lt", a, b)

    def le(self, a: Any, b: Any) -> Any:
        return self._bool("le", a, b)

    def and_(self, a: Any, b: Any) -> Any:
        ca, cb = self._const_value(self._node_of(a)), self._const_value(self._node_of(b))
        if ca is False or cb is False:
            return self._out(self._bconst(False))
        if ca is True:
            return b
        if cb is True:
            return a
        return self._bool("and_", a, b)

    def or_(self, a: Any, b: Any) -> Any:
        ca, cb = self._const_value(self._node_of(a)), self._const_value(self._node_of(b))
        if ca is True or cb is True:
            return self._out(self._bconst(True))
        if ca is False:
            return b
        if cb is False:
            return a
        return self._bool("or_", a, b)

    def not_(self, a: Any) -> Any:
        return self._bool("not_", a)

    def where(self, c: Any, a: Any, b: Any) -> Any:
        ic, ia, ib = self._node_of(c), self._node_of(a), self._node_of(b)
        cv = self._const_value(ic)
        if cv is True:
            return a
        if cv is False:
            return b
        if self.exact and ia == ib:
            return a
        return self._out(self._add(GraphNode("where", (ic, ia, ib), kind=self.nodes[ia].kind)))

    def is_finite(self, a: Any) -> Any:
        if self.exact:
            return self._out(self._bconst(True))  # the recorded inputs are reals: the fault path never fires
        return self._bool("is_finite", a)


#: the boolean connectives of a graph
BOOLEAN_OPS = ("and_", "or_", "not_")


def three_valued(op: str, v: Sequence[bool | None]) -> bool | None:
    """A boolean connective over True, False and None (undecided): Kleene's logic, the
    way every enclosing interpreter (intervals, certificates) decides a boolean node."""
    if op == "and_":
        return False if False in v else (True if v[0] is True and v[1] is True else None)
    if op == "or_":
        return True if True in v else (False if v[0] is False and v[1] is False else None)
    if op == "not_":
        return None if v[0] is None else not v[0]
    raise InternalError(f"{op} is not a boolean connective")


def live_nodes(nodes: list[GraphNode] | tuple[GraphNode, ...], roots: list[int]) -> set[int]:
    """The nodes the ``roots`` depend on, the roots included."""
    live: set[int] = set()
    stack = list(roots)
    while stack:
        i = stack.pop()
        if i in live:
            continue
        live.add(i)
        stack.extend(nodes[i].args)
    return live


__all__ = ["BOOLEAN_OPS", "GraphNode", "GraphRecorder", "Sym", "live_nodes", "three_valued"]

"""The one graph recorder, in its two modes: as written (the compiled kernel's float
semantics) and exact (the step graph the analyses interpret)."""

from __future__ import annotations

from fractions import Fraction

import numpy as np

from cageverify import kernel, rules, spec
from cageverify.graph import GraphRecorder, Sym, live_nodes
from cageverify.ops import NumpyOps


def test_identical_subexpressions_are_one_node_in_both_modes() -> None:
    for exact in (False, True):
        g = GraphRecorder(exact=exact)
        x, y = g.input(), g.input()
        assert g.add(x, y) == g.add(x, y)
        assert g.lt(g.mul(x, y), g.const(Fraction(3))) == g.lt(g.mul(x, y), g.const(Fraction(3)))
        assert len(g.inputs) == 2 and g.inputs == [0, 1]


def test_as_written_nothing_is_folded() -> None:
    g = GraphRecorder(exact=False)
    x = g.input()
    one, zero = g.const(Fraction(1)), g.const(Fraction(0))
    r = g.add(g.mul(x, one), zero)
    assert isinstance(r, Sym)
    assert g.nodes[r.node].op == "add"
    assert g.nodes[g.is_finite(x).node].op == "is_finite"  # kept: a float input can be nan
    assert g.nodes[g.where(g.lt(one, zero), x, x).node].op == "where"


def test_exact_mode_folds_with_rational_semantics() -> None:
    g = GraphRecorder(exact=True)
    x = g.input()
    third = g.div(g.const(Fraction(1)), g.const(Fraction(3)))
    assert g.nodes[third].op == "const" and g.nodes[third].value == Fraction(1, 3)  # not 0.333...
    assert g.add(g.mul(x, g.const(Fraction(1))), g.const(Fraction(0))) == x
    assert g.nodes[g.mul(x, g.const(Fraction(0)))].value == 0
    assert g.nodes[g.mul(g.posinf(), g.const(Fraction(0)))].op == "mul"  # inf * 0 is not 0
    assert g.where(g.lt(g.const(Fraction(1)), g.const(Fraction(2))), x, g.neg(x)) == x
    assert g.nodes[g.is_finite(x)].value is True  # the inputs are reals
    assert live_nodes(g.nodes, [g.neg(x)]) == {x, g.neg(x)}


def test_the_kernel_generated_from_the_recording_matches_numpy() -> None:
    """The kernel-mode recording of the rules, compiled, gives numpy's values bit for bit."""
    s = spec.resolve(None)

    def cage(ops, gap, v, v_lead, action):  # type: ignore[no-untyped-def]
        return [rules.evaluate(ops, s, gap, v, v_lead, action).arbitration.action]

    ops, outs = kernel.trace(cage, 4)
    assert all(n.op != "const" or isinstance(n.value, Fraction) for n in ops.nodes)
    fn = kernel.compile_source(kernel.generate_source(ops, outs, name="k"), name="k")
    rng = np.random.default_rng(7)
    xs = [rng.uniform(-5, 120, 500), rng.uniform(-1, 40, 500), rng.uniform(-1, 40, 500), rng.uniform(-1.5, 1.5, 500)]
    xs[0][:3] = [np.nan, np.inf, -0.0]  # the fault path: kept in the recording
    out = np.empty(500)
    fn(*xs, out)
    want = rules.evaluate(NumpyOps(), s, *xs).arbitration.action
    assert np.array_equal(out, np.asarray(want, dtype=float), equal_nan=True)

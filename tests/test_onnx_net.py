"""ONNX controllers with their cards as networks the loop's proofs bound (analysis/reach/onnx_net):
the same function as the controller runs, sound bounds, known answers by MILP, clear refusals,
and the controller in the loop from the CLI."""

from __future__ import annotations

import json
from fractions import Fraction as Fr
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from cageverify.analysis.bmc import BmcConfig, InitialBox, LeadBounds
from cageverify.analysis.bmc.policy import bmc_policy, load_loop_policy, loop_network, policy_name
from cageverify.analysis.interval import Interval
from cageverify.analysis.reach.network import NetworkError, affine_bounds, ibp, milp_extreme
from cageverify.onnx_policy import load_onnx_policy
from cageverify.prover.engine import ProofVerdict
from cageverify.spec import resolve
from tests.test_onnx_policy import SHALLOW, write_card

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "onnx"
F32 = np.float32
#: a box of observations (v, a, v_rel, th) and the samples drawn from it
BOX = [(12.0, 18.0), (-2.0, 1.0), (-1.0, 3.0), (1.2, 2.5)]


def samples(n: int = 2000, seed: int = 0) -> np.ndarray:
    lo, hi = np.array(BOX).T
    return np.random.default_rng(seed).uniform(lo, hi, (n, 4))


def model(nodes: list[Any], inits: list[Any], *, shape: tuple[Any, ...] = ("n", 4), out: tuple[Any, ...] = ("n", 1),
          opset: int = 17) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "net", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, list(shape))],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, list(out))], inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    m.ir_version = 8
    return m


def const(name: str, x: Any) -> Any:
    return numpy_helper.from_array(np.asarray(x, dtype=F32), name)


def saved(tmp_path: Path, m: onnx.ModelProto, *, shape: tuple[int, ...] = (-1, 4), **card: Any) -> Path:
    path = tmp_path / "net.onnx"
    path.write_bytes(m.SerializeToString())
    return write_card(tmp_path, path, shape=shape, output="y", **card)


def every_op_model(rng: np.random.Generator) -> onnx.ModelProto:
    """Each supported op once: Sub from a constant, Mul, Div (after the card's layers and after
    an activation: exact divisors), Gemm with
    transB, alpha and beta, Sigmoid, LeakyRelu, Clip, MatMul + Add, Unsqueeze/Reshape/Squeeze, Tanh."""
    w1 = rng.normal(0, 0.5, (6, 4)).astype(F32)  # transB: (out, in)
    w2 = rng.normal(0, 0.5, (6, 5)).astype(F32)
    w3 = rng.normal(0, 0.5, (5, 2)).astype(F32)
    nodes = [
        helper.make_node("Div", ["obs", "scale"], ["d"]),
        helper.make_node("Sub", ["c0", "d"], ["s"]),
        helper.make_node("Mul", ["s", "m"], ["ms"]),
        helper.make_node("Gemm", ["ms", "W1", "b1"], ["g"], transB=1, alpha=0.5, beta=2.0),
        helper.make_node("Sigmoid", ["g"], ["h1"]),
        helper.make_node("MatMul", ["h1", "W2"], ["z2"]),
        helper.make_node("Add", ["z2", "b2"], ["a2"]),
        helper.make_node("LeakyRelu", ["a2"], ["h2"], alpha=0.1),
        helper.make_node("Div", ["h2", "three"], ["h2d"]),  # after a layer: an exact divisor of 3
        helper.make_node("Clip", ["h2d", "lo", "hi"], ["h3"]),
        helper.make_node("Unsqueeze", ["h3", "ax1"], ["u"]),
        helper.make_node("Reshape", ["u", "shp"], ["r"]),
        helper.make_node("MatMul", ["r", "W3"], ["z3"]),
        helper.make_node("Tanh", ["z3"], ["t"]),
        helper.make_node("Identity", ["t"], ["y"]),
    ]
    inits = [const("scale", [10, 2, 4, 2]), const("c0", [1, 0, 0.5, 1]), const("m", [0.5, 2, 1, 3]),
             const("W1", w1), const("b1", rng.normal(0, 0.2, 6)), const("W2", w2), const("b2", rng.normal(0, 0.2, 5)),
             const("three", 3.0), const("lo", -0.3), const("hi", 0.4),
             numpy_helper.from_array(np.array([1], np.int64), "ax1"), numpy_helper.from_array(np.array([-1, 5], np.int64),
                                                                                              "shp"),
             const("W3", w3)]
    return model(nodes, inits, out=("n", 2))


def test_the_shipped_actor_through_its_onnx_is_the_shipped_network(tmp_path: Path) -> None:
    from cageverify.train.export import load_policy

    folder = SHALLOW[0]
    shipped = loop_network(load_policy(folder))
    via = loop_network(load_onnx_policy(write_card(tmp_path, folder / "policy.onnx")))
    assert via.scale == shipped.scale  # the graph's Div by the observation scale, folded exactly
    assert [layer.activation for layer in via.layers] == [layer.activation for layer in shipped.layers]
    x = samples()
    np.testing.assert_array_equal(via.evaluate(x), shipped.evaluate(x))
    boxes = [Interval(lo, hi) for lo, hi in BOX]
    assert affine_bounds(via, boxes) == affine_bounds(shipped, boxes)


@pytest.mark.parametrize("card", ["acc_linear.card.toml", "acc_legacy.card.toml"])
def test_example_controllers_are_bounded_as_they_run(card: str) -> None:
    pol = load_onnx_policy(EXAMPLES / card)
    net = loop_network(pol)
    x = samples()
    pol.reset()
    np.testing.assert_allclose(net.evaluate(x), pol(x.astype(F32)), atol=2e-6)  # float32 inference vs exact
    boxes = [Interval(lo, hi) for lo, hi in BOX]
    for b in (ibp(net, boxes), affine_bounds(net, boxes)):
        y = net.evaluate(x)
        assert b.lo <= y.min() and y.max() <= b.hi
    assert policy_name(pol) == card.split(".")[0]


def test_every_supported_op_and_the_cards_mappings(tmp_path: Path) -> None:
    m = every_op_model(np.random.default_rng(5))
    extra = '\n[action]\nscale = 2.5\noffset = -0.5\n'
    card = saved(tmp_path, m, index=0, features=("v_host_mps", "a_host_mps2", "v_lead_mps", "th_s"), extra=extra)
    text = card.read_text().replace('field = "th_s"\n', 'field = "th_s"\noffset = 2.0\nscale = 0.5\n')
    card.write_text(text)
    for engine in ("cageverify", "onnxruntime"):
        pol = load_onnx_policy(card, engine=engine)
        net = loop_network(pol)
        x = samples(seed=1)
        pol.reset()
        np.testing.assert_allclose(net.evaluate(x).clip(-1, 1), pol(x.astype(F32)), atol=5e-6)
    boxes = [Interval(lo, hi) for lo, hi in BOX]
    y = net.evaluate(samples(20_000, seed=2))
    for b in (ibp(net, boxes), affine_bounds(net, boxes)):
        assert b.lo <= y.min() and y.max() <= b.hi and b.lo >= -1 and b.hi <= 1  # the action's clip kept


def test_relu_controller_bounds_against_the_exact_maximum(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    nodes = [helper.make_node("Gemm", ["obs", "W1", "b1"], ["z1"]), helper.make_node("Relu", ["z1"], ["h1"]),
             helper.make_node("Gemm", ["h1", "W2", "b2"], ["z2"]), helper.make_node("Relu", ["z2"], ["h2"]),
             helper.make_node("Gemm", ["h2", "W3", "b3"], ["y"])]
    inits = [const("W1", rng.normal(0, 0.4, (4, 8))), const("b1", rng.normal(0, 0.5, 8)),
             const("W2", rng.normal(0, 0.4, (8, 8))), const("b2", rng.normal(0, 0.5, 8)),
             const("W3", rng.normal(0, 0.4, (8, 1))), const("b3", [0.1])]
    card = saved(tmp_path, model(nodes, inits), extra='\n[action]\nscale = 0.05\n')
    net = loop_network(load_onnx_policy(card))
    boxes = [Interval(lo, hi) for lo, hi in BOX]
    got = affine_bounds(net, boxes)
    plain = ibp(net, boxes)
    # the exact extremes of the network without its last clip (a ReLU network: MILP)
    from cageverify.analysis.reach.network import FeedForward

    body = FeedForward(net.scale, net.layers[:-2])  # the clip's two layers off: y * 0.05 exactly
    hi, _ = milp_extreme(body, BOX, 1.0)
    lo, _ = milp_extreme(body, BOX, -1.0)
    want = Interval(max(lo, -1.0), min(hi, 1.0))
    assert got.lo <= want.lo + 1e-9 and want.hi - 1e-9 <= got.hi
    assert got.hi - got.lo <= plain.hi - plain.lo  # tighter than (or as tight as) interval propagation


@pytest.mark.parametrize(("case", "field"), [
    ("window", "input.window"), ("elu", "graph.node[1]"), ("branch", "graph.node[1]"), ("div3", "graph.node[2]"),
    ("computed", "graph.node[1]"), ("output", "graph.output"),
])
def test_what_cannot_be_bounded_is_refused_in_one_line(case: str, field: str, tmp_path: Path) -> None:
    w = const("W", np.eye(4, 1))
    base = [helper.make_node("MatMul", ["obs", "W"], ["z"])]
    nodes = {
        "window": [*base, helper.make_node("Tanh", ["z"], ["y"])],
        "elu": [*base, helper.make_node("Elu", ["z"], ["y"])],
        "branch": [*base, helper.make_node("Add", ["z", "z"], ["y"])],
        "div3": [*base, helper.make_node("Tanh", ["z"], ["t"]), helper.make_node("Div", ["three", "t"], ["y"])],
        "computed": [helper.make_node("MatMul", ["obs", "W"], ["z"]), helper.make_node("Mul", ["z", "obs"], ["y"])],
        "output": [helper.make_node("MatMul", ["obs", "W"], ["y"]), helper.make_node("Tanh", ["y"], ["t"])],
    }[case]
    inits = [w, const("three", 3.0)]
    shape, out = ((-1, 8), ("n", 8)) if case == "window" else ((-1, 4), ("n", 1))
    m = model(nodes, inits, shape=("n", shape[1]), out=out if case != "computed" else ("n", 4))
    if case == "window":
        m = model([helper.make_node("MatMul", ["obs", "W8"], ["z"]), helper.make_node("Tanh", ["z"], ["y"])],
                  [const("W8", np.ones((8, 1)))], shape=("n", 8))
    kw: dict[str, Any] = {"window": 2} if case == "window" else {}
    card = saved(tmp_path, m, shape=shape, **kw)
    with pytest.raises(NetworkError) as err:
        load_loop_policy(card)
    msg = str(err.value)
    assert field in msg and "\n" not in msg and str(tmp_path) in msg


def test_an_onnx_controller_in_the_loop_is_proved_over_a_short_horizon() -> None:
    pol = load_loop_policy(EXAMPLES / "acc_linear.card.toml")
    box = InitialBox(v_host_mps=(Fr(20), Fr(20)), time_headway_s=(Fr(2), Fr(2)), closing_mps=(Fr(0), Fr(0)))
    res = bmc_policy(resolve(None), box, Fr(4, 5), pol, lead=LeadBounds(a_min_mps2=Fr(-3)),
                     config=BmcConfig(horizon_steps=50, cem_rounds=1))
    assert res.verdict is ProofVerdict.PROVED and res.method == "zonotope"
    assert res.policy is not None and res.policy["name"] == "acc_linear"
    assert res.policy["weights_sha256"] == pol.fingerprint()


@pytest.mark.slow
def test_cli_envelope_takes_an_onnx_card(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cageverify.cli import app

    card = EXAMPLES / "acc_linear.card.toml"
    r = CliRunner().invoke(app, ["envelope", "--policy", str(card), "--at", "v=20,th=2,closing=0,mu=0.8,decel=3",
                                 "--horizon", "2", "-o", str(tmp_path / "at"), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["verdict"] == "proved"
    r = CliRunner().invoke(app, ["envelope", "--policy", str(card), "--speeds", "20", "--headways", "2",
                                 "--closings", "0", "--frictions", "0.8", "--decels", "3", "--horizon", "2",
                                 "--no-cache", "-o", str(tmp_path / "grid"), "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "grid" / "envelope.json").read_text())
    assert doc["policy"]["path"] == str(card) and doc["policy"]["class"] == "OnnxPolicy"
    assert [c["verdict"] for c in doc["cells"]] == ["proved"]
    m = model([helper.make_node("MatMul", ["obs", "W8"], ["z"]), helper.make_node("Tanh", ["z"], ["y"])],
              [const("W8", np.ones((8, 1)))], shape=("n", 8))
    (tmp_path / "w2").mkdir()
    bad = saved(tmp_path / "w2", m, shape=(-1, 8), window=2)
    r = CliRunner().invoke(app, ["envelope", "--policy", str(bad), "--at", "v=20,th=2,closing=0,mu=0.8,decel=3",
                                 "-o", str(tmp_path / "bad")])
    assert r.exit_code == 2 and "input.window" in r.output and "Traceback" not in r.output


def test_cli_refuses_a_descent_with_a_policy_driving(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cageverify.cli import app

    r = CliRunner().invoke(app, ["envelope", "--policy", str(EXAMPLES / "acc_linear.card.toml"), "--at",
                                 "v=20,th=2,closing=0,mu=0.8,decel=3", "--gradient-steps", "3",
                                 "-o", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--gradient-steps" in r.output and len(r.output.strip().splitlines()) == 1

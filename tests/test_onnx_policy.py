"""ONNX controllers: the numpy importer, the card, the engines and their cross-check.

Known answers per op are computed by hand (the expected arrays are written out);
everything else is compared against onnxruntime and, for the shipped policies,
against the torch actor behind ``cageverify.train.export.load_policy``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from cageverify import onnx_policy as op
from cageverify.errors import InputError
from cageverify.onnx_policy import (
    CrossCheckError,
    Engine,
    NoEngineError,
    OnnxCardError,
    OnnxGraph,
    OnnxModelError,
    OnnxPolicy,
    UnsupportedGraphError,
    cross_check,
    load_onnx_policy,
)

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples" / "onnx"
LINEAR_CARD = EXAMPLES / "acc_linear.card.toml"
LEGACY_CARD = EXAMPLES / "acc_legacy.card.toml"
RUNS = REPO / "training" / "runs"
SHALLOW = sorted(RUNS.glob("shallow_ddpg*/seed*/policy"))
DEEP = RUNS / "ddpg_sc" / "seed0" / "policy"

F32 = np.float32

# ----------------------------------------------------------------- helpers


def single_node(op_type: str, feeds: Mapping[str, np.ndarray], *, consts: Mapping[str, np.ndarray] | None = None,
                inputs: Sequence[str] | None = None, n_out: int = 1, opset: int = 17,
                ir_version: int | None = None, **attrs: Any) -> OnnxGraph:
    """A one-node model: ``feeds`` become graph inputs, ``consts`` initializers."""
    consts = dict(consts or {})
    names = list(inputs) if inputs is not None else [*feeds, *consts]
    node = helper.make_node(op_type, names, [f"y{i}" for i in range(n_out)], name="under_test", **attrs)
    vis = [helper.make_tensor_value_info(k, helper.np_dtype_to_tensor_dtype(v.dtype), list(v.shape))
           for k, v in feeds.items()]
    outs = [helper.make_empty_tensor_value_info(f"y{i}") for i in range(n_out)]
    inits = [numpy_helper.from_array(np.asarray(v), k) for k, v in consts.items()]
    if ir_version is not None and ir_version < 4:
        vis += [helper.make_tensor_value_info(k, helper.np_dtype_to_tensor_dtype(np.asarray(v).dtype),
                                              list(np.shape(v))) for k, v in consts.items()]
    graph = helper.make_graph([node], "t", vis, outs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = ir_version if ir_version is not None else min(model.ir_version, 8)
    return OnnxGraph(model, "test.onnx")


def run1(op_type: str, feeds: Mapping[str, np.ndarray], **kw: Any) -> np.ndarray:
    g = single_node(op_type, feeds, **kw)
    return g.run(feeds)["y0"]


def check(got: np.ndarray, want: Any, dtype: Any = F32) -> None:
    want = np.asarray(want, dtype=dtype)
    assert got.dtype == want.dtype, (got.dtype, want.dtype)
    assert got.shape == want.shape, (got.shape, want.shape)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=0)


def write_card(folder: Path, model: Path, *, name: str = "card.toml", input_name: str = "obs",
               shape: Sequence[int] = (-1, 1, 4), window: int = 1, output: str = "action", index: int = -1,
               features: Sequence[str] = ("v_host_mps", "a_host_mps2", "v_rel_mps", "th_s"),
               extra: str = "") -> Path:
    obs = "".join(f'\n[[observation]]\nfield = "{f}"\n' for f in features)
    pin = hashlib.sha256(model.read_bytes()).hexdigest() if model.is_file() else "0" * 64
    text = (f'card_version = 1\nmodel = "{model}"\nmodel_sha256 = "{pin}"\n\n[input]\nname = "{input_name}"\n'
            f"shape = {list(shape)}\nwindow = {window}\n{obs}\n[output]\nname = \"{output}\"\n"
            f"index = {index}\n{extra}")
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


def save(model: onnx.ModelProto, path: Path) -> Path:
    path.write_bytes(model.SerializeToString())
    return path


def mlp_model(rng: np.random.Generator, *, opset: int) -> onnx.ModelProto:
    """A random small MLP on input (batch, 1, 4), mixing Gemm and MatMul+Add layers."""
    acts = ["Relu", "Tanh", "Sigmoid", "LeakyRelu", "Elu", "Softplus"]
    nodes = [helper.make_node("Flatten", ["x"], ["h0"], axis=1)]
    inits = []
    width, h = 4, "h0"
    depth = int(rng.integers(1, 4))
    for k in range(depth + 1):
        out_w = int(rng.integers(3, 12)) if k < depth else 2
        w = rng.normal(0, 1 / math.sqrt(width), (width, out_w)).astype(F32)
        b = rng.normal(0, 0.5, (out_w,)).astype(F32)
        if rng.random() < 0.5:
            trans = bool(rng.random() < 0.5)
            inits += [numpy_helper.from_array(w.T.copy() if trans else w, f"W{k}"),
                      numpy_helper.from_array(b, f"b{k}")]
            nodes.append(helper.make_node("Gemm", [h, f"W{k}", f"b{k}"], [f"z{k}"], transB=int(trans),
                                          alpha=float(rng.choice([1.0, 0.5])), beta=float(rng.choice([1.0, 2.0]))))
        else:
            inits += [numpy_helper.from_array(w, f"W{k}"), numpy_helper.from_array(b, f"b{k}")]
            nodes += [helper.make_node("MatMul", [h, f"W{k}"], [f"m{k}"]),
                      helper.make_node("Add", [f"m{k}", f"b{k}"], [f"z{k}"])]
        act = str(rng.choice(acts)) if k < depth else "Tanh"
        attrs: dict[str, Any] = {"alpha": 0.2} if act == "LeakyRelu" else {}
        nodes.append(helper.make_node(act, [f"z{k}"], [f"h{k + 1}"], **attrs))
        h, width = f"h{k + 1}", out_w
    nodes.append(helper.make_node("Identity", [h], ["y"]))
    graph = helper.make_graph(nodes, "mlp", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 1, 4])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", 2])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 8
    return model


def observations(n: int, seed: int) -> np.ndarray:
    """Plausible observations [v_host, a_host, v_rel, th] (n, 4) float32."""
    return np.random.default_rng(seed).uniform([5, -3, -5, 0.3], [40, 2, 5, 8], (n, 4)).astype(F32)


# ------------------------------------------------ known answers, per op


def test_gemm_alpha_beta_and_broadcast_c() -> None:
    a, b = np.array([[1, 2], [3, 4]], F32), np.array([[5, 6], [7, 8]], F32)
    c = np.array([1, -1], F32)
    # A B = [[19, 22], [43, 50]]; 2 A B + 0.5 C
    check(run1("Gemm", {"A": a}, consts={"B": b, "C": c}, alpha=2.0, beta=0.5), [[38.5, 43.5], [86.5, 99.5]])


def test_gemm_transposes_and_optional_c() -> None:
    at, bt = np.array([[1, 3], [2, 4]], F32), np.array([[5, 7], [6, 8]], F32)  # A^T and B^T of the test above
    check(run1("Gemm", {"A": at}, consts={"B": bt, "C": np.array([10], F32)}, transA=1, transB=1),
          [[29, 32], [53, 60]])
    check(run1("Gemm", {"A": at}, consts={"B": bt}, transA=1, transB=1, opset=13), [[19, 22], [43, 50]])


def test_gemm_legacy_broadcast_attribute() -> None:
    a, b = np.array([[1, 2], [3, 4]], F32), np.array([[5, 6], [7, 8]], F32)
    c = np.array([1, -1], F32)
    got = run1("Gemm", {"A": a}, consts={"B": b, "C": c}, broadcast=1, opset=6, ir_version=3)
    check(got, [[20, 21], [44, 49]])
    g = single_node("Gemm", {"A": a}, consts={"B": b, "C": c}, broadcast=0, opset=6, ir_version=3)
    with pytest.raises(OnnxModelError, match=r"graph.node\[0\] 'under_test': Gemm: C of shape \(2,\) .*broadcast=0"):
        g.run({"A": a})


def test_matmul_batched() -> None:
    a = np.array([[[1, 2]], [[3, 4]]], F32)  # (2, 1, 2)
    check(run1("MatMul", {"A": a}, consts={"B": np.array([[1, 0], [1, -1]], F32)}), [[[3, -2]], [[7, -4]]])


@pytest.mark.parametrize(("op_type", "want"), [
    ("Add", [[11, 22, 33], [14, 25, 36]]),
    ("Sub", [[-9, -18, -27], [-6, -15, -24]]),
    ("Mul", [[10, 40, 90], [40, 100, 180]]),
    ("Div", [[0.1, 0.1, 0.1], [0.4, 0.25, 0.2]]),
])
def test_binary_ops_broadcast(op_type: str, want: list[list[float]]) -> None:
    a = np.array([[1, 2, 3], [4, 5, 6]], F32)
    check(run1(op_type, {"A": a}, consts={"B": np.array([10, 20, 30], F32)}), want)


def test_binary_ops_legacy_axis_broadcast() -> None:
    a = np.array([[1, 2, 3], [4, 5, 6]], F32)
    b = np.array([10, 20], F32)
    check(run1("Add", {"A": a}, consts={"B": b}, broadcast=1, axis=0, opset=6, ir_version=3),
          [[11, 12, 13], [24, 25, 26]])
    g = single_node("Mul", {"A": a}, consts={"B": b}, opset=6, ir_version=3)
    with pytest.raises(OnnxModelError, match="broadcast=0"):
        g.run({"A": a})


def test_integer_div_truncates() -> None:
    check(run1("Div", {"A": np.array([7, -7], np.int64)}, consts={"B": np.array([2, 2], np.int64)}),
          [3, -3], np.int64)


@pytest.mark.parametrize(("op_type", "attrs", "x", "want"), [
    ("Relu", {}, [-1.0, 0.0, 2.0], [0.0, 0.0, 2.0]),
    ("LeakyRelu", {"alpha": 0.1}, [-2.0, 3.0], [-0.2, 3.0]),
    ("LeakyRelu", {}, [-2.0], [-0.02]),
    ("Elu", {"alpha": 2.0}, [-1.0, 0.0, 1.0], [2 * (math.exp(-1) - 1), 0.0, 1.0]),
    ("Tanh", {}, [0.0, 0.5, -30.0], [0.0, 0.46211715726, -1.0]),
    ("Sigmoid", {}, [0.0, 2.0, -20.0, 100.0], [0.5, 0.88079707797, 2.0611536181e-09, 1.0]),
    ("Softplus", {}, [0.0, 1.0, -30.0, 100.0], [math.log(2), 1.31326168752, 9.3576229688e-14, 100.0]),
    ("Identity", {}, [1.5, -2.5], [1.5, -2.5]),
])
def test_activations(op_type: str, attrs: dict[str, float], x: list[float], want: list[float]) -> None:
    check(run1(op_type, {"X": np.array(x, F32)}, **attrs), want)


def test_clip_attribute_and_input_forms() -> None:
    x = np.array([-3, 0.5, 5], F32)
    check(run1("Clip", {"X": x}, min=-1.0, max=2.0, opset=6), [-1, 0.5, 2])
    check(run1("Clip", {"X": x}, consts={"lo": np.array(-1, F32)}, inputs=["X", "lo", ""], opset=13), [-1, 0.5, 5])
    check(run1("Clip", {"X": x}, consts={"hi": np.array(0, F32)}, inputs=["X", "", "hi"], opset=13), [-3, 0, 0])


def test_flatten_axes() -> None:
    x = np.arange(24, dtype=F32).reshape(2, 3, 4)
    assert run1("Flatten", {"X": x}, axis=2).shape == (6, 4)
    assert run1("Flatten", {"X": x}, axis=0).shape == (1, 24)
    assert run1("Flatten", {"X": x}, axis=-1, opset=13).shape == (6, 4)
    check(run1("Flatten", {"X": x})[1, :3], [12, 13, 14])


def test_reshape_zero_minus_one_and_legacy_attribute() -> None:
    x = np.arange(24, dtype=F32).reshape(2, 3, 4)
    got = run1("Reshape", {"X": x}, consts={"s": np.array([0, -1], np.int64)})
    assert got.shape == (2, 12) and got[1, 0] == 12
    assert run1("Reshape", {"X": x}, shape=[4, 0, -1], opset=4).shape == (4, 3, 2)
    g = single_node("Reshape", {"X": x}, consts={"s": np.array([5, -1], np.int64)})
    with pytest.raises(OnnxModelError, match=r"cannot reshape \(2, 3, 4\) to \[5, -1\]"):
        g.run({"X": x})


def test_squeeze_and_unsqueeze_both_forms() -> None:
    x = np.zeros((2, 1, 3, 1), F32)
    assert run1("Squeeze", {"X": x}, axes=[1], opset=11).shape == (2, 3, 1)
    assert run1("Squeeze", {"X": x}, consts={"a": np.array([-1], np.int64)}, opset=13).shape == (2, 1, 3)
    assert run1("Squeeze", {"X": x}, opset=13).shape == (2, 3)
    g = single_node("Squeeze", {"X": x}, axes=[0], opset=11)
    with pytest.raises(OnnxModelError, match="cannot squeeze axis 0 of size 2"):
        g.run({"X": x})
    y = np.zeros((2, 3), F32)
    assert run1("Unsqueeze", {"X": y}, axes=[0, 3], opset=11).shape == (1, 2, 3, 1)
    assert run1("Unsqueeze", {"X": y}, consts={"a": np.array([-1, 1], np.int64)}, opset=13).shape == (2, 1, 3, 1)


def test_transpose_concat_gather_shape() -> None:
    x = np.arange(6, dtype=F32).reshape(1, 2, 3)
    t = run1("Transpose", {"X": x}, perm=[2, 0, 1])
    assert t.shape == (3, 1, 2)
    check(t[:, 0, :], [[0, 3], [1, 4], [2, 5]])
    assert run1("Transpose", {"X": x}).shape == (3, 2, 1)
    a, b = np.array([[1, 2]], F32), np.array([[3], [4]], F32).T
    check(run1("Concat", {"A": a}, consts={"B": b}, axis=-1), [[1, 2, 3, 4]])
    check(run1("Concat", {"A": a}, consts={"B": b}, axis=0), [[1, 2], [3, 4]])
    data = np.array([[1, 2], [3, 4], [5, 6]], F32)
    check(run1("Gather", {"I": np.array([2, -3], np.int64)}, consts={"D": data}, inputs=["D", "I"]),
          [[5, 6], [1, 2]])
    check(run1("Gather", {"I": np.array([1], np.int64)}, consts={"D": data}, inputs=["D", "I"], axis=1),
          [[2], [4], [6]])
    check(run1("Shape", {"X": x}), [1, 2, 3], np.int64)
    check(run1("Shape", {"X": x}, start=1, opset=15), [2, 3], np.int64)


def test_constants_constant_of_shape_and_cast() -> None:
    g = single_node("Constant", {}, value=numpy_helper.from_array(np.array([[1.5, 2.5]], F32)))
    check(g.run({})["y0"], [[1.5, 2.5]])
    check(single_node("Constant", {}, value_floats=[0.25, 4.0]).run({})["y0"], [0.25, 4.0])
    check(single_node("Constant", {}, value_int=7).run({})["y0"], 7, np.int64)
    got = run1("ConstantOfShape", {"S": np.array([2, 3], np.int64)})
    check(got, np.zeros((2, 3)))
    got = run1("ConstantOfShape", {"S": np.array([2], np.int64)},
               value=numpy_helper.from_array(np.array([4], np.int64)))
    check(got, [4, 4], np.int64)
    check(run1("Cast", {"X": np.array([1, -2], np.int64)}, to=TensorProto.FLOAT), [1, -2])
    check(run1("Cast", {"X": np.array([1.7, -1.7], F32)}, to=TensorProto.INT32), [1, -1], np.int32)
    check(run1("Cast", {"X": np.array([3], np.int64)}, to="FLOAT", opset=5, ir_version=3), [3])


def test_float32_stays_float32() -> None:
    # float32 in, float32 out: 1/3 rounds to float32 and is not computed in float64
    got = run1("Div", {"A": np.array([1], F32)}, consts={"B": np.array([3], F32)})
    assert got.dtype == F32 and got[0] == np.float32(1) / np.float32(3)


# ------------------------------------------------ importer vs onnxruntime


@pytest.mark.parametrize("seed", range(6))
def test_random_mlps_match_onnxruntime(seed: int, tmp_path: Path) -> None:
    rng = np.random.default_rng(seed)
    model = mlp_model(rng, opset=int(rng.choice([11, 13, 17])))
    path = save(model, tmp_path / "mlp.onnx")
    x = rng.uniform(-5, 5, (64, 1, 4)).astype(F32)
    res = cross_check(path, {"x": x})
    assert res.ok, res.problem
    assert res.max_abs_diff < 1e-5 and res.n_samples == 64 and res.outputs == ("y",)
    ours = OnnxGraph.load(path).run({"x": x})["y"]
    theirs = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    assert ours.dtype == theirs.dtype == F32 and ours.shape == theirs.shape == (64, 2)
    np.testing.assert_allclose(ours, theirs, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("folder", SHALLOW, ids=[f"{p.parents[1].name}/{p.parent.name}" for p in SHALLOW])
def test_shipped_shallow_policies_three_ways(folder: Path, tmp_path: Path) -> None:
    from cageverify.train.export import load_policy

    assert len(SHALLOW) == 6
    torch_policy = load_policy(folder)
    card = write_card(tmp_path, folder / "policy.onnx")
    auto = load_onnx_policy(card)
    assert auto.provenance.engine is Engine.ONNXRUNTIME
    assert auto.provenance.cross_check is not None and auto.provenance.cross_check.ok
    assert auto.provenance.cross_check.n_samples == op.CROSS_CHECK_SAMPLES
    ours = load_onnx_policy(card, engine="cageverify")
    assert ours.provenance.engine is Engine.CAGEVERIFY
    for step in range(3):
        obs = observations(16, seed=step)
        want = torch_policy(obs)
        np.testing.assert_allclose(auto(obs), want, atol=1e-5)
        np.testing.assert_allclose(ours(obs), want, atol=1e-5)
    # the graph itself, fed the ONNX input (batch, 1, 4)
    x = observations(32, seed=9)[:, None, :]
    got = OnnxGraph.load(folder / "policy.onnx").run({"obs": x})["action"]
    torch_policy.reset()
    np.testing.assert_allclose(got[:, -1], torch_policy(x[:, 0]), atol=1e-5)


def test_deep_lstm_policy_refused_by_importer_but_runs_on_onnxruntime(tmp_path: Path) -> None:
    from cageverify.train.export import load_policy

    with pytest.raises(UnsupportedGraphError) as err:
        OnnxGraph.load(DEEP / "policy.onnx")
    msg = str(err.value)
    assert msg.startswith(str(DEEP / "policy.onnx")) and "'/lstm/LSTM'" in msg and "op LSTM" in msg
    assert "feed-forward" in msg and "\n" not in msg

    card = write_card(tmp_path, DEEP / "policy.onnx", shape=(-1, 8, 4), window=8)
    with pytest.raises(UnsupportedGraphError, match="op LSTM"):
        load_onnx_policy(card, engine="cageverify")
    auto = load_onnx_policy(card)
    assert auto.provenance.engine is Engine.ONNXRUNTIME and auto.provenance.cross_check is None
    assert "op LSTM" in (auto.provenance.importer_refusal or "")
    policy = load_onnx_policy(card, engine=Engine.ONNXRUNTIME)
    torch_policy = load_policy(DEEP)
    rng = np.random.default_rng(3)
    obs = observations(5, seed=4)
    for step in range(12):  # the windows fill, then shift
        obs = (obs + rng.normal(0, 0.3, obs.shape)).astype(F32)
        a, b = policy(obs), torch_policy(obs)
        assert a.dtype == np.float64 and a.shape == (5,)
        np.testing.assert_allclose(a, b, atol=1e-5, err_msg=f"step {step}")
    # reset forgets the windows, as load_policy's does
    policy.reset()
    torch_policy.reset()
    np.testing.assert_allclose(policy(obs), torch_policy(obs), atol=1e-5)
    assert policy(obs[:3]).shape == (3,)  # a new batch size starts new windows


# ----------------------------------------------------------- the examples


def acc_law(obs: np.ndarray) -> np.ndarray:
    """The examples' law, written from make_examples.py's docstring, in float64."""
    v, a, vrel, th = (obs[:, k].astype(np.float64) for k in range(4))
    return np.tanh(0.005 * v - 0.05 * a - 0.3 * vrel + 0.5 * (th - 2.0))


def test_linear_example_runs_on_onnxruntime_and_drives_sensibly() -> None:
    policy = load_onnx_policy(LINEAR_CARD)
    prov = policy.provenance
    assert prov.engine is Engine.ONNXRUNTIME and prov.onnxruntime_refusal is None
    assert prov.onnxruntime_version == ort.__version__ and prov.opset == 17
    assert prov.cross_check is not None and prov.cross_check.ok and prov.cross_check.max_abs_diff < 1e-5
    obs = observations(64, seed=11)
    np.testing.assert_allclose(policy(obs), acc_law(obs), atol=1e-6)
    # at a 2 s headway: closing in brakes, falling back accelerates; a long gap accelerates
    probe = np.array([[30, 0, 3, 2.0], [30, 0, -3, 2.0], [30, 0, 0, 4.0], [30, 0, 0, 1.0]], F32)
    a = policy(probe)
    assert a[0] < -0.5 and a[1] > 0.5 and a[2] > 0.5 and a[3] < -0.2


def test_legacy_example_refused_by_onnxruntime_run_by_importer() -> None:
    model = EXAMPLES / "acc_legacy.onnx"
    with pytest.raises(Exception, match=r"Gemm\(6\)"):
        ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    legacy = load_onnx_policy(LEGACY_CARD)
    prov = legacy.provenance
    assert prov.engine is Engine.CAGEVERIFY and prov.cross_check is None and prov.opset == 6
    assert "Could not find an implementation for Gemm(6)" in (prov.onnxruntime_refusal or "")
    with pytest.raises(OnnxModelError, match=r"onnxruntime: refuses the model: .*Gemm\(6\)"):
        load_onnx_policy(LEGACY_CARD, engine="onnxruntime")
    obs = observations(128, seed=12)
    linear_ours = load_onnx_policy(LINEAR_CARD, engine="cageverify")
    linear_ort = load_onnx_policy(LINEAR_CARD, engine="onnxruntime")
    # the same function: bit-identical through our importer, float32-close to onnxruntime
    np.testing.assert_array_equal(legacy(obs), linear_ours(obs))
    np.testing.assert_allclose(legacy(obs), linear_ort(obs), atol=1e-6)
    np.testing.assert_allclose(legacy(obs), acc_law(obs), atol=1e-6)


def test_onnx_path_with_card_beside_it_and_campaign_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    from cageverify.campaign import policies

    by_model = load_onnx_policy(EXAMPLES / "acc_linear.onnx")
    assert by_model.card.path == LINEAR_CARD
    monkeypatch.chdir(REPO)
    p = policies.load("examples/onnx/acc_linear.card.toml")
    assert isinstance(p, OnnxPolicy)
    assert p.fingerprint() == by_model.fingerprint()
    assert policies.fingerprint("examples/onnx/acc_legacy.onnx") == ("OnnxPolicy", load_onnx_policy(LEGACY_CARD)
                                                                       .fingerprint())


def test_fingerprint_covers_model_and_card(tmp_path: Path) -> None:
    policy = load_onnx_policy(LINEAR_CARD)
    onnx_sha = hashlib.sha256((EXAMPLES / "acc_linear.onnx").read_bytes()).hexdigest()
    card_sha = hashlib.sha256(LINEAR_CARD.read_bytes()).hexdigest()
    assert policy.fingerprint() == hashlib.sha256(f"{onnx_sha}\n{card_sha}\n".encode()).hexdigest()
    card = tmp_path / "c.card.toml"
    card.write_text(LINEAR_CARD.read_text().replace('model = "acc_linear.onnx"',
                                                    f'model = "{EXAMPLES / "acc_linear.onnx"}"'))
    other = load_onnx_policy(card)
    assert other.fingerprint() != policy.fingerprint()
    assert other.provenance.onnx_sha256 == policy.provenance.onnx_sha256


def test_rollout_with_an_onnx_policy() -> None:
    from cageverify.sim.rollout import rollout
    from cageverify.sim.vector import SimConfig

    policy = load_onnx_policy(LINEAR_CARD)
    [ep] = rollout(policy, seeds=[1000000], cage_enabled=False, config=SimConfig(episode_steps=500))
    assert ep.steps == 500 and not ep.collided
    for name in ("episode_return", "min_gap_m", "mean_gap_m", "max_v_rel_mps", "min_th_s", "mean_th_s"):
        assert math.isfinite(getattr(ep, name)), name
    assert 1.5 < ep.mean_th_s < 3.0 and ep.min_th_s > 1.0  # it keeps roughly a 2 s headway


def test_make_examples_regenerates_byte_identical_files(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("make_examples", EXAMPLES / "make_examples.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    written = mod.main(tmp_path)
    assert sorted(p.name for p in written) == ["acc_legacy.card.toml", "acc_legacy.onnx", "acc_linear.card.toml",
                                               "acc_linear.onnx"]
    for p in written:
        assert p.read_bytes() == (EXAMPLES / p.name).read_bytes(), p.name
    assert mod.onnxruntime_refusal(tmp_path / "acc_linear.onnx") is None
    assert "Gemm(6)" in (mod.onnxruntime_refusal(tmp_path / "acc_legacy.onnx") or "")


# ---------------------------------------------------------- the card


def test_card_features_scale_offset_and_derived_fields(tmp_path: Path) -> None:
    text = LINEAR_CARD.read_text()
    text = text.replace('field = "v_host_mps"\n', 'field = "v_lead_mps"\noffset = 10.0\nscale = 0.5\n', 1)
    card_path = tmp_path / "c.toml"
    card_path.write_text(text.replace('model = "acc_linear.onnx"', f'model = "{EXAMPLES / "acc_linear.onnx"}"'))
    card, _ = op.load_card(card_path)
    obs = np.array([[30.0, 0.5, 2.0, 1.5]], F32)
    # v_lead = 30 - 2 = 28; (28 - 10) * 0.5 = 9; th - 2 = -0.5
    check(card.features_of(obs), [[9.0, 0.5, 2.0, -0.5]])
    assert card.model_input(obs[:, None, :]).shape == (1, 4)


def test_action_map_scales_offsets_and_clips(tmp_path: Path) -> None:
    text = LINEAR_CARD.read_text().replace("scale = 1.0\noffset = 0.0", "scale = 2.0\noffset = -0.25")
    card = tmp_path / "c.toml"
    card.write_text(text.replace('model = "acc_linear.onnx"', f'model = "{EXAMPLES / "acc_linear.onnx"}"'))
    policy = load_onnx_policy(card)
    obs = observations(64, seed=5)
    want = np.clip(acc_law(obs) * 2.0 - 0.25, -1, 1)
    np.testing.assert_allclose(policy(obs), want, atol=1e-5)
    assert (np.abs(want) == 1).any() and (np.abs(want) < 1).any()  # the sample exercises the clip


def bad_card_cases() -> list[tuple[str, Callable[[str], str], str | None]]:
    def sub(old: str, new: str, count: int = 1) -> Callable[[str], str]:
        def f(t: str) -> str:
            assert old in t, old
            return t.replace(old, new, count)
        return f

    return [
        ("version", sub("card_version = 1", "card_version = 2"), "card_version"),
        ("version type", sub("card_version = 1", 'card_version = "1"'), "card_version"),
        ("no model", sub('model = "MODEL"\n', ""), "model"),
        ("missing model", sub('model = "MODEL"', 'model = "nowhere.onnx"'), "model"),
        ("unknown top key", sub("card_version = 1", "card_version = 1\nmodle = 3"), "modle"),
        ("no input", sub('[input]\nname = "obs"\nshape = [-1, 4]\n', ""), "input"),
        ("input name", sub('name = "obs"', 'name = "observation"'), "input.name"),
        ("shape not list", sub("shape = [-1, 4]", "shape = 4"), "input.shape"),
        ("batch not -1", sub("shape = [-1, 4]", "shape = [8, 4]"), "input.shape[0]"),
        ("bad size", sub("shape = [-1, 4]", "shape = [-1, 0]"), "input.shape[1]"),
        ("size type", sub("shape = [-1, 4]", "shape = [-1, 4.0]"), "input.shape[1]"),
        ("product", sub("shape = [-1, 4]", "shape = [-1, 5]"), "input.shape"),
        ("rank vs model", sub("shape = [-1, 4]", "shape = [-1, 2, 2]"), "input.shape"),
        ("window", sub("shape = [-1, 4]", "shape = [-1, 4]\nwindow = 0"), "input.window"),
        ("window vs shape", sub("shape = [-1, 4]", "shape = [-1, 4]\nwindow = 2"), "input.shape"),
        ("no features", lambda t: t.split("[[observation]]")[0] + t.split('offset = 2.0                # the model sees TH - 2 s\n')[1],
         "observation"),
        ("field", sub('field = "v_rel_mps"', 'field = "gap_m"'), "observation[2].field"),
        ("field type", sub('field = "v_rel_mps"', "field = 3"), "observation[2].field"),
        ("scale zero", sub("offset = 2.0 ", "offset = 2.0\nscale = 0 "), "observation[3].scale"),
        ("offset text", sub("offset = 2.0 ", 'offset = "2" '), "observation[3].offset"),
        ("offset nan", sub("offset = 2.0 ", "offset = nan "), "observation[3].offset"),
        ("offset bool", sub("offset = 2.0 ", "offset = true "), "observation[3].offset"),
        ("feature key", sub('field = "a_host_mps2"', 'field = "a_host_mps2"\nunit = "m/s^2"'), "observation[1].unit"),
        ("output name", sub('name = "action"', 'name = "u"'), "output.name"),
        ("output index", sub("index = -1", "index = 1"), "output.index"),
        ("output index type", sub("index = -1", "index = -1.0"), "output.index"),
        ("no output", sub('[output]\nname = "action"\nindex = -1\n', ""), "output"),
        ("action scale", sub("scale = 1.0\noffset = 0.0", "scale = inf\noffset = 0.0"), "action.scale"),
        ("action key", sub("scale = 1.0\noffset = 0.0", "scale = 1.0\nclip = 1"), "action.clip"),
        ("action table", lambda t: sub("card_version = 1", "card_version = 1\naction = 0")(
            sub("[action]\nscale = 1.0\noffset = 0.0", "")(t)), "action"),
        ("not toml", lambda t: t + "\n[input\n", None),
    ]


@pytest.mark.parametrize(("mutate", "field"), [(m, f) for _, m, f in bad_card_cases()],
                         ids=[n for n, _, _ in bad_card_cases()])
def test_bad_card_is_one_line_naming_card_and_field(mutate: Callable[[str], str], field: str | None,
                                                    tmp_path: Path) -> None:
    text = LINEAR_CARD.read_text().replace('model = "acc_linear.onnx"', 'model = "MODEL"')
    (tmp_path / "m.onnx").write_bytes((EXAMPLES / "acc_linear.onnx").read_bytes())
    card = tmp_path / "bad.card.toml"
    card.write_text(mutate(text).replace("MODEL", "m.onnx"))
    with pytest.raises(OnnxCardError) as err:
        load_onnx_policy(card)
    line = str(err.value)
    assert "\n" not in line
    assert err.value.source == str(card) and line.startswith(f"{card}: ")
    assert err.value.field == field, line


def test_card_is_checked_against_fixed_model_dims(tmp_path: Path) -> None:
    card = write_card(tmp_path, SHALLOW[0] / "policy.onnx", shape=(-1, 4, 1))
    with pytest.raises(OnnxCardError, match=r"input.shape\[1\]: is 4, but the model's input 'obs' has shape "
                                            r"\[batch, 1, 4\]"):
        load_onnx_policy(card)


def test_onnx_path_without_card_and_card_naming_another_model(tmp_path: Path) -> None:
    lone = tmp_path / "lone.onnx"
    lone.write_bytes((EXAMPLES / "acc_linear.onnx").read_bytes())
    with pytest.raises(OnnxCardError, match=r"lone.onnx: no card beside the model \(expected lone.card.toml\)"):
        load_onnx_policy(lone)
    write_card(tmp_path, EXAMPLES / "acc_linear.onnx", name="lone.card.toml", shape=(-1, 4))
    with pytest.raises(OnnxCardError, match=r"lone\.card\.toml: model: names .*acc_linear\.onnx, not the model"):
        load_onnx_policy(lone)
    with pytest.raises(InputError, match="engine: unknown engine 'torch'"):
        load_onnx_policy(LINEAR_CARD, engine="torch")


# ---------------------------------------------------------- bad models


def _model_with(nodes: list[onnx.NodeProto], *, inputs: Sequence[onnx.ValueInfoProto] | None = None,
                opset: int = 17, domains: Sequence[tuple[str, int]] = ()) -> onnx.ModelProto:
    ins = list(inputs) if inputs is not None else [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["n", 4])]
    graph = helper.make_graph(nodes, "g", ins, [helper.make_tensor_value_info("action", TensorProto.FLOAT, None)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset),
                                                    *(helper.make_opsetid(d, v) for d, v in domains)])
    model.ir_version = 8
    return model


@pytest.mark.parametrize("content", [b"this is not an ONNX model\n", bytes(range(256)) * 4, b""],
                         ids=["text", "bytes", "empty"])
def test_not_onnx(content: bytes, tmp_path: Path) -> None:
    model = tmp_path / "m.onnx"
    model.write_bytes(content)
    card = write_card(tmp_path, model, shape=(-1, 4))
    with pytest.raises(OnnxModelError) as err:
        load_onnx_policy(card)
    assert str(err.value).startswith(f"{model}: not an ONNX model") and "\n" not in str(err.value)
    with pytest.raises(OnnxModelError, match="not an ONNX model"):
        OnnxGraph.load(model)


def test_missing_model_file() -> None:
    with pytest.raises(OnnxModelError, match=r"nowhere.onnx: cannot read the model: no such file"):
        OnnxGraph.load("nowhere.onnx")


def test_unsupported_op_refused_by_importer_run_by_onnxruntime(tmp_path: Path) -> None:
    nodes = [helper.make_node("Tanh", ["obs"], ["t"], name="squash"),
             helper.make_node("Erf", ["t"], ["action"], name="odd_one")]
    model = save(_model_with(nodes), tmp_path / "erf.onnx")
    with pytest.raises(UnsupportedGraphError) as err:
        OnnxGraph.load(model)
    assert str(err.value).startswith(f"{model}: graph.node[1] 'odd_one': op Erf is not supported")
    card = write_card(tmp_path, model, shape=(-1, 4), index=3)  # the th_s column
    with pytest.raises(UnsupportedGraphError, match="op Erf"):
        load_onnx_policy(card, engine="cageverify")
    p = load_onnx_policy(card)
    assert p.provenance.engine is Engine.ONNXRUNTIME and "op Erf" in (p.provenance.importer_refusal or "")
    obs = observations(4, seed=1)
    want = np.array([math.erf(math.tanh(float(v))) for v in obs[:, 3]])
    np.testing.assert_allclose(p(obs), want, atol=1e-6)


def test_no_engine_runs_a_custom_domain_op(tmp_path: Path) -> None:
    nodes = [helper.make_node("Frobnicate", ["obs"], ["action"], name="custom", domain="com.example")]
    model = save(_model_with(nodes, domains=[("com.example", 1)]), tmp_path / "custom.onnx")
    card = write_card(tmp_path, model, shape=(-1, 4), index=0)
    with pytest.raises(NoEngineError) as err:
        load_onnx_policy(card)
    line = str(err.value)
    assert line.startswith(f"{model}: no engine runs the model: onnxruntime: ") and "Frobnicate" in line
    assert "cageverify importer:" in line and "\n" not in line


def test_model_inputs_the_card_cannot_feed(tmp_path: Path) -> None:
    two = [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["n", 4]),
           helper.make_tensor_value_info("h0", TensorProto.FLOAT, ["n", 4])]
    model = save(_model_with([helper.make_node("Add", ["obs", "h0"], ["action"])], inputs=two), tmp_path / "a.onnx")
    with pytest.raises(OnnxModelError, match=r"a.onnx: graph.input: input 'h0' is not fed by the card"):
        load_onnx_policy(write_card(tmp_path, model, shape=(-1, 4)))
    ints = [helper.make_tensor_value_info("obs", TensorProto.INT64, ["n", 4])]
    model = save(_model_with([helper.make_node("Identity", ["obs"], ["action"])], inputs=ints), tmp_path / "i.onnx")
    with pytest.raises(OnnxModelError, match=r"i.onnx: graph.input 'obs': element type int64"):
        load_onnx_policy(write_card(tmp_path, model, shape=(-1, 4)))


def test_wrong_feed_shape_and_names_in_the_importer() -> None:
    g = OnnxGraph.load(EXAMPLES / "acc_legacy.onnx")
    assert g.input_names == ("state",) and g.output_names == ("u",) and g.opset == 6
    with pytest.raises(OnnxModelError, match=r"graph.input 'state': fed shape \[3, 4\] does not fit the declared "
                                             r"\[N, 1, 1, 4\]"):
        g.run({"state": np.zeros((3, 4), F32)})
    with pytest.raises(OnnxModelError, match="feeds: the model has no input 'obs'"):
        g.run({"obs": np.zeros((3, 1, 1, 4), F32)})
    with pytest.raises(OnnxModelError, match="feeds: input 'state' is not fed"):
        g.run({})


def test_dangling_input_and_bad_opset(tmp_path: Path) -> None:
    nodes = [helper.make_node("Add", ["obs", "ghost"], ["action"], name="adds_a_ghost")]
    model = _model_with(nodes)
    with pytest.raises(OnnxModelError, match=r"ghost.onnx: graph.node\[0\] 'adds_a_ghost': input 'ghost' is produced by no node"):
        OnnxGraph(model, "ghost.onnx")
    model = _model_with([helper.make_node("Identity", ["obs"], ["action"])])
    del model.opset_import[:]
    model.opset_import.append(helper.make_opsetid("ai.onnx.ml", 3))
    with pytest.raises(OnnxModelError, match="opset_import: imports no opset of the default ONNX domain"):
        op.default_opset(model, "ml.onnx")


def test_fixed_batch_of_one_runs_row_by_row(tmp_path: Path) -> None:
    one = [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 4])]
    w = numpy_helper.from_array(np.array([[0.1], [0.0], [-0.2], [0.3]], F32), "W")
    graph = helper.make_graph([helper.make_node("MatMul", ["obs", "W"], ["action"])], "g", one,
                              [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 1])], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    card = write_card(tmp_path, save(model, tmp_path / "one.onnx"), shape=(-1, 4))
    p = load_onnx_policy(card)
    assert p.fixed_batch and p.provenance.cross_check is not None and p.provenance.cross_check.ok
    obs = observations(5, seed=2)
    want = np.clip(obs.astype(np.float64) @ np.array([0.1, 0.0, -0.2, 0.3]), -1, 1)
    np.testing.assert_allclose(p(obs), want, atol=1e-5)


# ---------------------------------------------------------- cross-check


def test_cross_check_detects_a_wrong_evaluator(monkeypatch: pytest.MonkeyPatch) -> None:
    real_run = OnnxGraph.run

    def perturbed(delta: float) -> Callable[..., dict[str, np.ndarray]]:
        def run(self: OnnxGraph, feeds: Mapping[str, Any], outputs: Sequence[str] | None = None
                ) -> dict[str, np.ndarray]:
            return {k: v + F32(delta) for k, v in real_run(self, feeds, outputs).items()}
        return run

    x = {"obs": observations(32, seed=3)}
    monkeypatch.setattr(OnnxGraph, "run", perturbed(1e-3))
    with pytest.raises(CrossCheckError, match=r"acc_linear\.onnx: onnxruntime and cageverify's importer disagree"):
        load_onnx_policy(LINEAR_CARD)
    res = cross_check(EXAMPLES / "acc_linear.onnx", x)
    assert not res.ok and res.max_abs_diff == pytest.approx(1e-3, rel=1e-2) and "element 0" in (res.problem or "")
    # a float32-sized disagreement is within the stated tolerance
    monkeypatch.setattr(OnnxGraph, "run", perturbed(2e-6))
    assert load_onnx_policy(LINEAR_CARD).provenance.cross_check.ok  # type: ignore[union-attr]
    monkeypatch.setattr(OnnxGraph, "run", real_run)
    res = cross_check(EXAMPLES / "acc_linear.onnx", x)
    assert res.ok and res.max_abs_diff < 1e-6


def test_cross_check_refuses_a_model_onnxruntime_cannot_load() -> None:
    with pytest.raises(OnnxModelError, match=r"acc_legacy.onnx: onnxruntime: cannot cross-check: .*Gemm\(6\)"):
        cross_check(EXAMPLES / "acc_legacy.onnx", {"state": np.zeros((2, 1, 1, 4), F32)})


def test_provenance_json_round_trips_through_json() -> None:
    import json

    prov = load_onnx_policy(LEGACY_CARD).provenance.to_json()
    assert json.loads(json.dumps(prov)) == prov
    assert prov["engine"] == "cageverify" and prov["requested"] == "auto" and prov["opset"] == 6


def test_node_checked_against_its_schema_at_the_model_opset() -> None:
    x = np.array([1.0], F32)
    with pytest.raises(OnnxModelError, match=r"test.onnx: graph.node\[0\] 'under_test': Clip-13 has no attribute 'min'"):
        single_node("Clip", {"X": x}, min=0.0, opset=13)
    with pytest.raises(OnnxModelError, match=r"Gemm-13 has no attribute 'broadcast'"):
        single_node("Gemm", {"A": np.eye(2, dtype=F32)}, consts={"B": np.eye(2, dtype=F32)}, broadcast=1, opset=13)
    with pytest.raises(OnnxModelError, match=r"LeakyRelu-16 attribute 'alpha' must be of type FLOAT"):
        single_node("LeakyRelu", {"X": x}, alpha=1)
    with pytest.raises(OnnxModelError, match=r"Cast-13 is missing its required attribute 'to'"):
        single_node("Cast", {"X": x}, opset=13)


def test_non_finite_model_output_reaches_the_cage_as_nan() -> None:
    policy = load_onnx_policy(LINEAR_CARD, engine="cageverify")
    obs = observations(3, seed=6)
    obs[1, 2] = np.nan
    a = policy(obs)
    assert np.isnan(a[1]) and np.isfinite(a[[0, 2]]).all()


def test_the_documented_ops_are_the_supported_ones() -> None:
    """docs/onnx.md lists the importer's ops: the list and SUPPORTED_OPS must not drift apart."""
    import re

    from cageverify.onnx_policy import SUPPORTED_OPS

    text = (REPO / "docs" / "onnx.md").read_text(encoding="utf-8")
    section = text.split("## Importer", 1)[1].split("Recurrent and control-flow ops", 1)[0]
    bullets = "\n".join(line for line in section.splitlines() if line.startswith(("* ", "  ")))
    documented = {m for m in re.findall(r"`([A-Z][A-Za-z]+)`", bullets)}
    assert documented == set(SUPPORTED_OPS), (documented ^ set(SUPPORTED_OPS))

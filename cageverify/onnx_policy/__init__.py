"""External controllers given as ONNX models: a card, two engines, one cross-check.

An ``.onnx`` controller comes with a **card** (TOML) that says how our observation maps onto
the model's input and how its output becomes our action; :func:`load_onnx_policy` turns the
pair into an :class:`OnnxPolicy` driven like any other policy. It runs on onnxruntime, with
cageverify's own importer (:class:`OnnxGraph`) as the cross-check, or on the importer alone
where onnxruntime refuses the model. The card format, the engines, the cross-check sample
and the importer's ops are documented in ``docs/onnx.md``.

Modules: :mod:`~cageverify.onnx_policy.model` (reading and parsing the model, the errors),
:mod:`~cageverify.onnx_policy.graph` (the importer), :mod:`~cageverify.onnx_policy.engines`
(both engines and the cross-check), :mod:`~cageverify.onnx_policy.card` (the card) and
:mod:`~cageverify.onnx_policy.policy` (the policy).
"""

from __future__ import annotations

from cageverify.onnx_policy.card import FIELDS, Card, Feature, cross_check_sample, load_card
from cageverify.onnx_policy.engines import CrossCheckResult, cross_check, onnxruntime_version
from cageverify.onnx_policy.graph import SUPPORTED_OPS, OnnxGraph
from cageverify.onnx_policy.model import (
    CARD_VERSION,
    CROSS_CHECK_ATOL,
    CROSS_CHECK_BOX,
    CROSS_CHECK_RTOL,
    CROSS_CHECK_SAMPLES,
    CROSS_CHECK_SEED,
    MAX_CARD_BYTES,
    MAX_MODEL_BYTES,
    RECURRENT_OPS,
    CrossCheckError,
    Engine,
    NoEngineError,
    OnnxCardError,
    OnnxModelError,
    TensorInfo,
    UnsupportedGraphError,
    default_opset,
    graph_signature,
    parse_model,
    read_model,
    read_model_bytes,
)
from cageverify.onnx_policy.policy import EngineProvenance, OnnxPolicy, Runner, load_onnx_policy

__all__ = [
    "CARD_VERSION", "CROSS_CHECK_ATOL", "CROSS_CHECK_BOX", "CROSS_CHECK_RTOL",
    "CROSS_CHECK_SAMPLES", "CROSS_CHECK_SEED", "FIELDS", "MAX_CARD_BYTES", "MAX_MODEL_BYTES",
    "RECURRENT_OPS", "SUPPORTED_OPS", "Card", "CrossCheckError", "CrossCheckResult", "Engine",
    "EngineProvenance", "Feature", "NoEngineError", "OnnxCardError", "OnnxGraph", "OnnxModelError",
    "OnnxPolicy", "Runner", "TensorInfo", "UnsupportedGraphError", "cross_check",
    "cross_check_sample", "default_opset", "graph_signature", "load_card", "load_onnx_policy",
    "onnxruntime_version", "parse_model", "read_model", "read_model_bytes",
]

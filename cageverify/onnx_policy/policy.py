"""An ONNX model with its card as a policy the simulator, the campaigns and the audits drive.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cageverify.errors import InputError
from cageverify.onnx_policy.card import Card, check_card_fits, cross_check_sample, load_card
from cageverify.onnx_policy.engines import (
    CrossCheckResult,
    OrtEngine,
    cross_check_engines,
    onnxruntime_version,
    open_importer,
    open_onnxruntime,
)
from cageverify.onnx_policy.graph import OnnxGraph
from cageverify.onnx_policy.model import (
    CROSS_CHECK_ATOL,
    CROSS_CHECK_RTOL,
    CrossCheckError,
    Engine,
    NoEngineError,
    OnnxCardError,
    OnnxModelError,
    default_opset,
    parse_model,
    read_model_bytes,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EngineProvenance:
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
    provenance: EngineProvenance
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
    fixed_batch = check_card_fits(card, model)
    card_sha = hashlib.sha256(card_bytes).hexdigest()
    base: dict[str, Any] = dict(requested=eng, model_path=str(card.model_path), card_path=str(card_path),
                                onnx_sha256=sha, card_sha256=card_sha, opset=opset,
                                onnxruntime_version=onnxruntime_version())

    runner: OnnxGraph | OrtEngine
    check: CrossCheckResult | None = None
    ort_refusal = importer_refusal = None
    if eng is Engine.CAGEVERIFY:
        runner = OnnxGraph(model, card.model_path)
        used = Engine.CAGEVERIFY
    elif eng is Engine.ONNXRUNTIME:
        ort, ort_refusal = open_onnxruntime(model_bytes, card.model_path)
        if ort is None:
            raise OnnxModelError(card.model_path, "onnxruntime", f"refuses the model: {ort_refusal}")
        runner, used = ort, Engine.ONNXRUNTIME
    else:
        ort, ort_refusal = open_onnxruntime(model_bytes, card.model_path)
        ours, importer_refusal = open_importer(model, card.model_path)
        if ort is not None and ours is not None:
            x = card.model_input(cross_check_sample(card))
            # a model whose batch is fixed at 1 is cross-checked row by row
            batches = [x[i:i + 1] for i in range(x.shape[0])] if fixed_batch else [x]
            results = [cross_check_engines(ours, ort, {card.input_name: b}, b.shape[0], CROSS_CHECK_ATOL,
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
    prov = EngineProvenance(engine=used, onnxruntime_refusal=ort_refusal, importer_refusal=importer_refusal,
                      cross_check=check, **base)
    policy = OnnxPolicy(card, prov, runner, fixed_batch)
    # probe once: the output's batch axis and the card's output.index, before any episode runs
    policy.action_of(policy.raw_output(cross_check_sample(card)[:4]))
    log.info("ONNX policy %s runs on %s (cross-check: %s)", card_path, used,
             "skipped" if check is None else f"max |diff| {check.max_abs_diff:.3g}")
    return policy

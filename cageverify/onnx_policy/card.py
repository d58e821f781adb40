"""The card: how our observation maps onto the model's input and its output onto our action.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.errors import InputError
from cageverify.io import decode_text, loads_toml, read_bytes
from cageverify.onnx_policy.model import (
    CARD_VERSION,
    CROSS_CHECK_BOX,
    CROSS_CHECK_SAMPLES,
    CROSS_CHECK_SEED,
    MAX_CARD_BYTES,
    SHA256_RE,
    OnnxCardError,
    OnnxModelError,
    graph_signature,
    one_line,
)

log = logging.getLogger(__name__)


#: our fields: name -> function of obs (N, 4) float64
FIELDS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "v_host_mps": lambda o: o[..., 0],
    "a_host_mps2": lambda o: o[..., 1],
    "v_rel_mps": lambda o: o[..., 2],
    "th_s": lambda o: o[..., 3],
    "v_lead_mps": lambda o: o[..., 0] - o[..., 2],
}


@dataclass(frozen=True)
class Feature:
    field: str
    offset: float = 0.0
    scale: float = 1.0


@dataclass(frozen=True)
class Card:
    """A parsed card (see the module docstring)."""

    path: Path
    model_path: Path
    input_name: str
    input_shape: tuple[int, ...]
    window: int
    features: tuple[Feature, ...]
    output_name: str
    output_index: int
    action_scale: float
    action_offset: float
    name: str = ""
    description: str = ""
    model_sha256: str = ""  # the SHA-256 of the model file's bytes the card pins

    def features_of(self, obs: np.ndarray) -> np.ndarray:
        """obs (..., 4) -> model features (..., F) float32: (ours - offset) * scale."""
        o = np.asarray(obs, dtype=np.float64)
        cols = [(FIELDS[f.field](o) - f.offset) * f.scale for f in self.features]
        return np.stack(cols, axis=-1).astype(np.float32)

    def model_input(self, windows: np.ndarray) -> np.ndarray:
        """windows (N, W, 4) of our observations -> the model's input (N, *shape[1:])."""
        x = self.features_of(windows)
        return x.reshape((x.shape[0], *self.input_shape[1:]))


class _Table:
    """Typed reads from one TOML table, each failure an OnnxCardError naming the field."""

    def __init__(self, path: Path, prefix: str, data: Any) -> None:
        self.path, self.prefix = path, prefix
        if not isinstance(data, dict):
            raise OnnxCardError(path, prefix, f"must be a table, got {type(data).__name__}")
        self.data: dict[str, Any] = data

    def name(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def err(self, key: str, problem: str) -> OnnxCardError:
        return OnnxCardError(self.path, self.name(key), problem)

    def only(self, *allowed: str) -> None:
        for key in self.data:
            if key not in allowed:
                raise self.err(key, f"unknown key (allowed: {', '.join(allowed)})")

    def get(self, key: str, required: bool) -> Any:
        if key not in self.data and required:
            raise self.err(key, "missing")
        return self.data.get(key)

    def string(self, key: str, *, required: bool = True, default: str = "") -> str:
        v = self.get(key, required)
        if v is None:
            return default
        if not isinstance(v, str) or (required and not v.strip()):
            raise self.err(key, f"must be a non-empty string, got {v!r}")
        return v

    def integer(self, key: str, *, required: bool = True, default: int = 0) -> int:
        v = self.get(key, required)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, f"must be an integer, got {v!r}")
        return v

    def number(self, key: str, *, default: float, nonzero: bool = False) -> float:
        v = self.get(key, False)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.err(key, f"must be a finite number, got {v!r}")
        if nonzero and v == 0:
            raise self.err(key, "must not be 0")
        return float(v)


def load_card(path: str | Path) -> tuple[Card, bytes]:
    """Parse and check a card (not yet against its model); returns it and its bytes."""
    p = Path(path)
    try:
        data = read_bytes(p, None, max_bytes=MAX_CARD_BYTES)
    except InputError as err:
        raise OnnxCardError(p, None, f"cannot read the card: {err.problem}") from None
    try:
        doc = loads_toml(decode_text(data, p), p)
    except InputError as err:
        raise OnnxCardError(p, None, one_line(err.problem)) from None
    top = _Table(p, "", doc)
    top.only("card_version", "name", "description", "model", "model_sha256", "input", "observation", "output",
             "action")
    version = top.integer("card_version")
    if version != CARD_VERSION:
        raise top.err("card_version", f"unsupported version {version} (this cageverify reads {CARD_VERSION})")
    model_name = top.string("model")
    if "\0" in model_name:
        raise top.err("model", "holds a NUL character")
    model = p.parent / model_name
    if "model_sha256" not in top.data:
        raise top.err("model_sha256", f"missing: a card pins its model by SHA-256 (model_sha256 = the sha256sum "
                      f"of {Path(model_name).name}), so that a swapped model is refused")
    pin = top.string("model_sha256")
    if not SHA256_RE.fullmatch(pin):
        raise top.err("model_sha256", f"must be the model's SHA-256 as 64 lower-case hex digits, got {pin[:80]!r}")

    inp = _Table(p, "input", top.get("input", True))
    inp.only("name", "shape", "window")
    input_name = inp.string("name")
    window = inp.integer("window", required=False, default=1)
    if window < 1:
        raise inp.err("window", f"must be at least 1, got {window}")
    shape_v = inp.get("shape", True)
    if not isinstance(shape_v, list) or len(shape_v) < 2:
        raise inp.err("shape", f"must be a list of at least 2 integers (batch first, as -1), got {shape_v!r}")
    for k, d in enumerate(shape_v):
        if isinstance(d, bool) or not isinstance(d, int):
            raise inp.err(f"shape[{k}]", f"must be an integer, got {d!r}")
        if k == 0 and d != -1:
            raise inp.err("shape[0]", f"the batch axis must be -1, got {d}")
        if k > 0 and d < 1:
            raise inp.err(f"shape[{k}]", f"must be a positive size, got {d}")
    shape = tuple(int(d) for d in shape_v)

    obs_v = top.get("observation", True)
    if not isinstance(obs_v, list) or not obs_v:
        raise top.err("observation", "must be a non-empty array of tables ([[observation]])")
    features = []
    for k, item in enumerate(obs_v):
        t = _Table(p, f"observation[{k}]", item)
        t.only("field", "offset", "scale")
        name = t.string("field")
        if name not in FIELDS:
            raise t.err("field", f"unknown field {name!r} (allowed: {', '.join(FIELDS)})")
        features.append(Feature(name, t.number("offset", default=0.0), t.number("scale", default=1.0, nonzero=True)))
    if math.prod(shape[1:]) != window * len(features):
        raise inp.err("shape", f"{list(shape)} holds {math.prod(shape[1:])} values per sample, but window x "
                      f"features is {window} x {len(features)} = {window * len(features)}")

    out = _Table(p, "output", top.get("output", True))
    out.only("name", "index")
    act_v = top.get("action", False)
    act = _Table(p, "action", {} if act_v is None else act_v)
    act.only("scale", "offset")
    card = Card(path=p, model_path=model, input_name=input_name, input_shape=shape, window=window,
                features=tuple(features), output_name=out.string("name"),
                output_index=out.integer("index", required=False, default=-1),
                action_scale=act.number("scale", default=1.0, nonzero=True),
                action_offset=act.number("offset", default=0.0),
                name=top.string("name", required=False), description=top.string("description", required=False),
                model_sha256=pin)
    return card, data


def check_card_fits(card: Card, model: Any) -> bool:
    """The card's input/output against the model's signature; True if the batch is fixed at 1."""
    ins, outs = graph_signature(model)
    by_name = {i.name: i for i in ins}
    if card.input_name not in by_name:
        raise OnnxCardError(card.path, "input.name", f"the model has no input {card.input_name!r} "
                            f"(its inputs: {', '.join(by_name) or 'none'})")
    others = [n for n in by_name if n != card.input_name]
    if others:
        raise OnnxModelError(card.model_path, "graph.input", f"input {others[0]!r} is not fed by the card "
                             "(only one model input can be fed)")
    if card.output_name not in {o.name for o in outs}:
        raise OnnxCardError(card.path, "output.name", f"the model has no output {card.output_name!r} "
                            f"(its outputs: {', '.join(o.name for o in outs)})")
    info = by_name[card.input_name]
    if info.dtype is not None and info.dtype != np.float32:
        raise OnnxModelError(card.model_path, f"graph.input {info.name!r}",
                             f"element type {info.dtype}; only float32 inputs can be fed")
    fixed_batch = False
    if info.dims is not None:
        if len(info.dims) != len(card.input_shape):
            raise OnnxCardError(card.path, "input.shape", f"{list(card.input_shape)} does not fit the model's "
                                f"input {info.name!r} of shape {info.describe()}")
        b = info.dims[0]
        if isinstance(b, int):
            if b != 1:
                raise OnnxModelError(card.model_path, f"graph.input {info.name!r}",
                                     f"fixes the batch at {b}; only a free batch axis or 1 can be driven")
            fixed_batch = True
        for k, (d, c) in enumerate(zip(info.dims[1:], card.input_shape[1:], strict=True), start=1):
            if isinstance(d, int) and d != c:
                raise OnnxCardError(card.path, f"input.shape[{k}]", f"is {c}, but the model's input {info.name!r} "
                                    f"has shape {info.describe()}")
    return fixed_batch


def cross_check_sample(card: Card) -> np.ndarray:
    """The documented cross-check sample: our observations (N, window, 4), float32."""
    rng = np.random.default_rng(CROSS_CHECK_SEED)
    lo, hi = np.array(CROSS_CHECK_BOX).T
    return rng.uniform(lo, hi, (CROSS_CHECK_SAMPLES, card.window, 4)).astype(np.float32)


# ======================================================================= policy

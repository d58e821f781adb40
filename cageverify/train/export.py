"""Exported policies: weights that load without executing code, a card, and ONNX.

A policy folder holds

* ``policy.pt``: the actor's ``state_dict``, loaded with ``torch.load(weights_only=True)``
  (no pickled code runs);
* ``policy.json``: the card: architecture, observation order, units and scaling,
  action convention, window length, and the SHA-256 of the weights, of the
  training config and of the cage spec used in training;
* ``policy.onnx``: the same actor for external tools (input ``obs`` of shape
  (batch, window, 4), output ``action`` (batch, window); the last column is the action).

:func:`load_policy` refuses a folder whose card does not match its weights, and reads
both as untrusted input: regular files of bounded size (:data:`MAX_CARD_BYTES`,
:data:`MAX_WEIGHTS_BYTES`), a card whose sizes are integers in range
(:data:`MAX_UNITS`, :data:`MAX_WINDOW`) and match the weights' own shapes, so a card
cannot make cageverify allocate more than its weights file holds.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cageverify import __version__
from cageverify.errors import InputError
from cageverify.io import atomic_write_bytes, atomic_write_text, loads_json, read_bytes, read_text
from cageverify.train.config import TrainConfig
from cageverify.train.nets import OBS_SCALE, Actor

CARD_VERSION = 1
OBSERVATION = [
    {"name": "v_host_mps", "unit": "m/s", "meaning": "host speed"},
    {"name": "a_host_mps2", "unit": "m/s^2", "meaning": "host acceleration"},
    {"name": "v_rel_mps", "unit": "m/s", "meaning": "v_host - v_lead (closing speed)"},
    {"name": "th_s", "unit": "s", "meaning": "time headway gap / v_host, capped at 10 s"},
]


#: the largest policy card and weights file read [bytes]
MAX_CARD_BYTES = 4 * 2**20
MAX_WEIGHTS_BYTES = 64 * 2**20
#: the most units per layer, and the longest window, a policy card may declare (the paper's are 50 and 16, 8)
MAX_UNITS = 4096
MAX_WINDOW = 10_000


class PolicyError(InputError):
    """A policy folder that cannot be loaded, or whose card does not match."""


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def config_sha256(cfg: TrainConfig) -> str:
    return sha256_bytes(json.dumps(cfg.to_json(), sort_keys=True).encode())


def export_policy(actor: Actor, cfg: TrainConfig, spec_sha256: str, out_dir: str | Path, *,
                  onnx: bool = True) -> Path:
    out = Path(out_dir)
    buf = io.BytesIO()
    torch.save({k: v.detach().clone() for k, v in actor.state_dict().items()}, buf)
    weights = buf.getvalue()
    atomic_write_bytes(out / "policy.pt", weights)
    card = {
        "card_version": CARD_VERSION, "cageverify": __version__, "name": cfg.name,
        "architecture": cfg.architecture, "hidden": cfg.hidden, "lstm_units": cfg.lstm_units,
        "window": cfg.window, "observation": OBSERVATION, "observation_scale": list(OBS_SCALE),
        "action": "one value in [-1, 1]: positive gas pedal, negative brake pedal (tanh output)",
        "weights_sha256": sha256_bytes(weights), "config_sha256": config_sha256(cfg),
        "spec_sha256": spec_sha256 if cfg.cage else None, "config": cfg.to_json(),
    }
    if onnx:
        onnx_path = out / "policy.onnx"
        tmp = out / ".policy.onnx.tmp"
        actor.eval()
        with warnings.catch_warnings():
            # the legacy exporter warns about LSTM batch sizes; the initial state is zero
            # inside the graph, so any batch size runs (tests cross-check onnxruntime)
            warnings.simplefilter("ignore")
            torch.onnx.export(actor, (torch.zeros(1, cfg.window, 4),), str(tmp), dynamo=False,
                              input_names=["obs"], output_names=["action"], dynamic_axes={"obs": {0: "batch"}})
        tmp.replace(onnx_path)
        card["onnx_sha256"] = sha256_bytes(read_bytes(onnx_path, None, max_bytes=None))
    atomic_write_text(out / "policy.json", json.dumps(card, indent=2) + "\n")
    return out


class LoadedPolicy:
    """A trained actor as a batched policy: obs (N, 4) -> actions (N,).

    It keeps the window of the last observations of each of the N episodes;
    call :meth:`reset` at the start of a batch of episodes.
    """

    def __init__(self, actor: Actor, card: dict[str, Any]) -> None:
        self.actor = actor.eval()
        self.card = card
        self.window_len = int(card["window"])
        self._window: np.ndarray | None = None
        # inference runs in numpy float32 from these copies of the weights (torch's per-call
        # overhead is larger than the whole network at these sizes); tested against the actor
        sd = {k: v.detach().numpy().astype(np.float32) for k, v in actor.state_dict().items()}
        self._scale = sd["obs_scale"]
        self._ff = [(sd[f"ff.{i}.weight"].T.copy(), sd[f"ff.{i}.bias"])
                    for i in range(0, len(actor.ff), 2)]
        self._lstm = None if actor.lstm is None else (
            sd["lstm.weight_ih_l0"].T.copy(), sd["lstm.weight_hh_l0"].T.copy(),
            sd["lstm.bias_ih_l0"] + sd["lstm.bias_hh_l0"])
        self._head = (sd["head.weight"].T.copy(), sd["head.bias"])

    def fingerprint(self) -> str:
        return str(self.card["weights_sha256"])

    def reset(self) -> None:
        """Forget the observation windows: the next call starts new episodes."""
        self._window = None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32).reshape(-1, 4)
        n, w = obs.shape[0], self.window_len
        # the feed-forward layers and the LSTM's input projection act on each observation
        # alone, so they are computed once per observation and kept per window slot
        x = obs / self._scale
        for weight, bias in self._ff:
            x = np.maximum(x @ weight + bias, np.float32(0))
        if self._lstm is not None:
            x = x @ self._lstm[0] + self._lstm[2]  # (N, 4H) input projection + both biases
        if self._window is None or self._window.shape[0] != n:
            self._window = np.repeat(x[:, None, :], w, axis=1)
        else:
            self._window[:, :-1] = self._window[:, 1:]
            self._window[:, -1] = x
        if self._lstm is None:
            h = self._window[:, -1]
        else:  # the LSTM reads the window from a zero state (torch's gate order i, f, g, o)
            w_hh = self._lstm[1]
            k = w_hh.shape[0]
            half = np.float32(0.5)
            h = np.zeros((n, k), np.float32)
            c = np.zeros((n, k), np.float32)
            for t in range(w):
                g = self._window[:, t] + h @ w_hh
                s = np.tanh(g * half) * half + half  # sigmoid of every gate at once: (1 + tanh(x/2)) / 2
                c = s[:, k:2 * k] * c + s[:, :k] * np.tanh(g[:, 2 * k:3 * k])
                h = s[:, 3 * k:] * np.tanh(c)
        return np.tanh(h @ self._head[0] + self._head[1])[:, 0].astype(np.float64)


def _card_int(card: dict[str, Any], key: str, source: Path, top: int) -> int:
    v = card[key]
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= top:
        raise PolicyError(source, key, f"must be an integer in [1, {top}], got {v!r}")
    return v


def load_policy(path: str | Path) -> LoadedPolicy:
    """Load a policy folder (or its policy.json), checking the card against the weights."""
    p = Path(path)
    folder = p.parent if p.suffix == ".json" else p
    card_path = folder / "policy.json"
    try:
        text = read_text(card_path, None, max_bytes=MAX_CARD_BYTES)
    except InputError as err:
        raise PolicyError(card_path, None, f"cannot read the policy card: {err.problem}") from None
    try:
        card = loads_json(text, card_path)
    except InputError as err:
        raise PolicyError(card_path, None, err.problem) from None
    if not isinstance(card, dict):
        raise PolicyError(card_path, None, f"must be a JSON object, not {type(card).__name__}")
    for key in ("architecture", "hidden", "lstm_units", "window", "weights_sha256", "observation_scale"):
        if key not in card:
            raise PolicyError(card_path, key, "missing from the policy card")
    if card.get("card_version") != CARD_VERSION:
        raise PolicyError(card_path, "card_version", f"unsupported version {card.get('card_version')!r}")
    if card["architecture"] not in ("deep", "shallow"):
        raise PolicyError(card_path, "architecture", f"must be 'deep' or 'shallow', got {card['architecture']!r}")
    hidden = _card_int(card, "hidden", card_path, MAX_UNITS)
    lstm_units = _card_int(card, "lstm_units", card_path, MAX_UNITS)
    _card_int(card, "window", card_path, MAX_WINDOW)
    if not isinstance(card["observation_scale"], list) or list(card["observation_scale"]) != list(OBS_SCALE):
        raise PolicyError(card_path, "observation_scale", "does not match this cageverify's observation scaling")
    if not isinstance(card["weights_sha256"], str):
        raise PolicyError(card_path, "weights_sha256", "must be a string")
    weights_path = folder / "policy.pt"
    try:
        data = read_bytes(weights_path, None, max_bytes=MAX_WEIGHTS_BYTES)
    except InputError as err:
        raise PolicyError(weights_path, None, f"cannot read the weights: {err.problem}") from None
    if sha256_bytes(data) != card["weights_sha256"]:
        raise PolicyError(weights_path, None, "weights do not match the card's weights_sha256")
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as err:  # a pickle naming code, a corrupt zip: torch's own exception types
        first = next((line.strip() for line in str(err).splitlines() if "GLOBAL" in line), "") or \
            " ".join(str(err).split())[:200]
        raise PolicyError(weights_path, None, f"not a weights-only state dict ({first})") from None
    # the card's sizes must be the weights' own before a network of those sizes is built
    want = {"ff.0.weight": (hidden, 4), "head.weight": (1, lstm_units if card["architecture"] == "deep" else hidden)}
    if not isinstance(state, dict):
        raise PolicyError(weights_path, None, f"must hold a state dict, not {type(state).__name__}")
    for key, shape in want.items():
        t = state.get(key)
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape:
            got = list(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            raise PolicyError(weights_path, key, f"is {got}, but the card's architecture needs {list(shape)}")
    actor = Actor(card["architecture"], hidden, lstm_units)
    try:
        actor.load_state_dict(state)
    except Exception as err:
        raise PolicyError(weights_path, None, f"weights do not fit the card's architecture ({err})") from None
    return LoadedPolicy(actor, card)

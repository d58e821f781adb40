"""Plots of the reward function and of training curves (the paper's Figures 5 and 6)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cageverify.errors import InputError
from cageverify.io import loads_json, read_text
from cageverify.ops import NumpyOps
from cageverify.plot import save_figure
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.loop import RewardParams, headway_reward


def _plt():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_reward(out: str | Path, reward: RewardParams | None = None) -> Path:
    """r as a function of the headway, holding it (rate 0), closing in and falling back.

    Evaluated with the very function the simulator runs (``headway_reward``)."""
    rp = reward or RewardParams()
    dt = VehicleParams().dt_s
    plt = _plt()
    th = np.linspace(0.0, 5.0, 1001)
    ops = NumpyOps()
    no = np.zeros_like(th, dtype=bool)
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for rate, label in ((0.0, "TH held (dTH/dt = 0)"), (0.5, "TH rising, 0.5 s/s"), (-0.5, "TH falling, 0.5 s/s")):
        nxt = th + rate * float(dt)
        ax.plot(nxt, headway_reward(ops, rp, th, nxt, no, dt), label=label)
    held = headway_reward(ops, rp, th, th, ~no, dt)
    ax.plot(th, held, "--", color="0.5", label=f"TH held, cage intervening (r_sc = {float(rp.cage_penalty):g})")
    ax.axvline(float(rp.target_th_s), color="0.8", lw=0.8)
    ax.set_xlabel("time headway TH after the step [s]")
    ax.set_ylabel("reward per step")
    ax.set_title("reward: r_th + r_dir + r_sc (cageverify.sim.loop)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, out)


#: a metrics log of the paper's 5,000 episodes is about 2 MB, of 100,000 (the most a config may ask) 40 MB
MAX_METRICS_BYTES = 64 * 2**20


def read_metrics(run: str | Path) -> list[dict[str, object]]:
    """The per-episode rows of a run's ``metrics.jsonl`` (untrusted: each line one JSON object)."""
    path = Path(run) / "metrics.jsonl"
    rows = []
    for i, line in enumerate(read_text(path, max_bytes=MAX_METRICS_BYTES).splitlines()):
        if not line.strip():
            continue
        try:
            row = loads_json(line, path, allow_nan=True)
        except InputError as e:
            raise InputError(path, f"line {i + 1}", e.problem) from None
        if not isinstance(row, dict):
            raise InputError(path, f"line {i + 1}", f"expected a JSON object, got {type(row).__name__}")
        rows.append(row)
    return rows


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    if x.size == 0:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    k = np.minimum(np.arange(1, x.size + 1), window)
    return (c[1:] - c[np.arange(1, x.size + 1) - k]) / k


def plot_training(runs: dict[str, list[Path]], out: str | Path, *, window: int = 20,
                  optimum: float = 7500.0) -> Path:
    """Per-episode return, raw and moving average, per model (mean over its seeds)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.2, 4.2))
    for i, (model, dirs) in enumerate(sorted(runs.items())):
        curves = [np.array([float(m["charts/episode_return"]) for m in read_metrics(d)]) for d in dirs]  # type: ignore[arg-type]
        n = min(c.size for c in curves)
        raw = np.mean([c[:n] for c in curves], axis=0)
        color = f"C{i}"
        ax.plot(np.arange(n), raw, color=color, alpha=0.25, lw=0.8)
        ax.plot(np.arange(n), moving_average(raw, window), color=color, lw=2,
                label=f"{model} ({len(dirs)} seed{'s' if len(dirs) > 1 else ''})")
    ax.axhline(optimum, color="0.5", ls=":", lw=1, label=f"optimum ~{optimum:g}")
    ax.axhline(0.95 * optimum, color="0.7", ls=":", lw=1, label="95 % of the optimum")
    ax.set_xlabel("training episode")
    ax.set_ylabel("episode return")
    ax.set_title(f"training curves: raw (light) and {window}-episode moving average")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, out)


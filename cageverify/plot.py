"""Brake curves of a spec's cages (the paper's Figure 2), with the prover's jumps marked.

The curve is computed by the runtime's numpy evaluator (what runs), not
re-typed; jumps are the ``<cage>.continuity`` refutations of the prover.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from cageverify import runtime
from cageverify.prover import ProofVerdict, prove
from cageverify.spec import Cage, CageSpec

_UNITS = {"time_headway": "TH [s]", "time_to_collision": "TTC [s]"}


def _curve(cage: Cage, x_max: float) -> tuple[np.ndarray, np.ndarray]:
    bounds = np.array([float(b) for b in cage.bounds if 0 <= b <= x_max])
    grid = np.linspace(0.0, x_max, 2001)
    x = np.unique(np.concatenate([grid, bounds, np.nextafter(bounds, np.inf)]))
    y = runtime.cage_curve(cage, x)
    # break the line where consecutive samples straddle a jump
    jump = np.flatnonzero((np.abs(np.diff(y)) > 1e-9) & (np.diff(x) < 1e-9))
    x = np.insert(x, jump + 1, np.nan)
    y = np.insert(y, jump + 1, np.nan)
    return x, y


def plot_spec(spec: CageSpec, out: str | Path, *, check_jumps: bool = True) -> list[tuple[str, Fraction, Fraction, Fraction]]:
    """Draw every cage to ``out`` (format from the suffix: png, pdf, svg).

    Returns the jumps marked: (cage, breakpoint, left value, right value).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    jumps: list[tuple[str, Fraction, Fraction, Fraction]] = []
    if check_jumps:
        report = prove(spec, only=lambda oid: oid.endswith(".continuity"))
        for r in report.results:
            if r.verdict is ProofVerdict.REFUTED and r.counterexample:
                name = r.id.removesuffix(".continuity")
                cex = r.counterexample
                p, left, right = cex[f"{name}.metric"], cex["left"], cex["right"]
                if isinstance(p, Fraction) and isinstance(left, Fraction) and isinstance(right, Fraction):
                    jumps.append((name, p, left, right))

    n = len(spec.cages)
    fig, axes = plt.subplots(1, n, figsize=(4.8 * n, 3.6), squeeze=False)
    for ax, cage in zip(axes[0], spec.cages, strict=True):
        x_max = max(1.0, float(max(cage.bounds)) * 1.4)
        x, y = _curve(cage, x_max)
        ax.plot(x, y, color="tab:blue", lw=2)
        for b in cage.bounds:
            ax.axvline(float(b), color="0.85", lw=0.8, zorder=0)
        for name, p, left, right in jumps:
            if name != cage.name:
                continue
            ax.plot([float(p)], [float(left)], "o", color="tab:red", ms=7, zorder=3)
            ax.plot([float(p)], [float(right)], "o", mfc="white", mec="tab:red", ms=7, zorder=3)
            ax.annotate(f"jump at {p}: {left} → {right}", (float(p), float(left)),
                        xytext=(-6, 14), textcoords="offset points", ha="right",
                        color="tab:red", fontsize=9)
        ax.set_title(f"{cage.name} cage ({cage.metric.value})")
        ax.set_xlabel(_UNITS.get(cage.metric.value, cage.metric.value))
        ax.set_ylabel("minimum brake [0, 1]")
        ax.set_xlim(0, x_max)
        ax.set_ylim(-0.05, 1.1)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{spec.name}: brake demanded by each cage", fontsize=11)
    save_figure(fig, out)
    return jumps


def save_figure(fig: Any, out: str | Path) -> Path:
    """Lay out, write (format from the suffix, no software stamp in PNGs) and close a figure.

    The figure is rendered to memory first and then written with
    :func:`~cageverify.io.atomic_write_bytes`: a run killed while matplotlib renders leaves the
    old image (or none) at ``out``, never an empty or half-written one."""
    from io import BytesIO

    import matplotlib.pyplot as plt

    from cageverify.io import atomic_write_bytes

    out = Path(out)
    try:
        fig.tight_layout()
        buf = BytesIO()
        fmt = out.suffix.lower().removeprefix(".") or None
        fig.savefig(buf, format=fmt, dpi=120, metadata={"Software": None} if fmt == "png" else None)
        atomic_write_bytes(out, buf.getvalue())
    finally:
        plt.close(fig)
    return out

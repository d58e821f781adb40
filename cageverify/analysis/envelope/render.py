"""The envelope as a person reads it: the counts per friction and lead deceleration, the heat maps."""

from __future__ import annotations

from collections import Counter
from fractions import Fraction
from pathlib import Path

from cageverify.analysis.envelope.grid import VERDICTS, EnvelopeResult
from cageverify.analysis.query import BmcConfig, cem_ladder
from cageverify.prover.engine import ProofVerdict


def fmt(x: Fraction) -> str:
    return f"{float(x):g}"


def cem_words(cfg: BmcConfig) -> str:
    """The cross-entropy searches of a configuration, in words."""
    ladder = cem_ladder(cfg)
    if not ladder:
        return "no cross-entropy search"
    cands = " + ".join(str(pop * rounds) for pop, rounds, _ in ladder)
    segs = " and ".join(str(seg) for _, _, seg in ladder)
    return f"{cands} cross-entropy candidates ({segs} segments)"


def render_summary(result: EnvelopeResult) -> str:
    """A plain-text table: counts per friction and lead deceleration, then the totals."""
    g = result.grid
    dt = float(result.dt_s)
    hw = g.half_widths or (Fraction(0),) * 3
    cell_word = (f"box cells (v +-{fmt(hw[0])} m/s, TH +-{fmt(hw[1])} s, closing +-{fmt(hw[2])} m/s)"
                 if g.cells == "box" else "point cells")
    n = result.config.horizon_steps
    cfg = result.config
    if result.policy is None:
        who = f"envelope of {result.spec_name}: {len(result.cells)} {cell_word}, any policy"
        descent = f", {cfg.gradient_steps} gradient-descent steps" if cfg.gradient_steps else ""
        budget = (f"per cell: {cfg.search_candidates} random adversaries, {cem_words(cfg)}"
                  f"{descent}, {cfg.zonotope_runs} zonotope runs, paving {cfg.paving_budget} boxes, z3 "
                  f"{cfg.z3_rlimit} resource units")
    else:
        who = (f"envelope of {result.policy['path']} driving, the {result.spec_name} cage "
               f"{'on' if result.cage else 'OFF'}: {len(result.cells)} {cell_word}")
        budget = (f"per cell: {cfg.zonotope_runs} zonotope runs with the policy's network in the loop, "
                  f"{cem_words(cfg)} for the lead with the policy driving")
    lines = [
        who,
        f"horizon {n} steps ({n * dt:g} s), lead acceleration in [-decel, {fmt(g.lead_a_max_mps2)}] m/s^2, {budget}",
        "",
        f" {'mu':>5} {'decel':>6} {'proved':>7} {'refuted':>8} {'unknown':>8} {'error':>6}   earliest collision [s]",
    ]
    for mu in g.friction:
        for d in g.lead_decel_mps2:
            cs = [c for c in result.cells if c.friction == mu and c.lead_decel_mps2 == d]
            cnt = Counter(c.verdict for c in cs)
            steps = [c.collision_step for c in cs if c.verdict is ProofVerdict.REFUTED and c.collision_step]
            first = f"{min(steps) * dt:.2f}" if steps else "-"
            lines.append(f" {fmt(mu):>5} {fmt(d):>6} {cnt[ProofVerdict.PROVED]:>7} {cnt[ProofVerdict.REFUTED]:>8} "
                         f"{cnt[ProofVerdict.UNKNOWN]:>8} {cnt[ProofVerdict.ERROR]:>6}   {first}")
    tot = result.counts()
    unk = [c.proved_steps for c in result.cells if c.verdict is ProofVerdict.UNKNOWN]
    lines.append(f" {'total':>12} {tot[ProofVerdict.PROVED]:>7} {tot[ProofVerdict.REFUTED]:>8} {tot[ProofVerdict.UNKNOWN]:>8} "
                 f"{tot[ProofVerdict.ERROR]:>6}")
    lines.append("")
    refuted = [c for c in result.cells if c.verdict is ProofVerdict.REFUTED]
    if refuted:
        exact = sum(1 for c in refuted if c.certified is True)
        lines.append(f"refuted cells: {exact} of {len(refuted)} certified in the exact real-arithmetic model"
                     + ("" if exact == len(refuted) else
                        f", {len(refuted) - exact} in the float64 simulator only"))
    guarded = sum(1 for c in result.cells if not c.reproducible)
    if guarded:
        lines.append(f"NOT reproducible: {guarded} cell(s) cut short by the wall-clock guard")
    if unk:
        lines.append(f"unknown cells: no collision proved for the first {min(unk) * dt:g}-{max(unk) * dt:g} s "
                     f"(median {sorted(unk)[len(unk) // 2] * dt:g} s) of the horizon")
    src = "loaded from the cache" if result.cached else f"computed in {result.seconds:.1f} s with {result.jobs} job(s)"
    lines.append(f"{src}; digest {result.digest[:16]}")
    return "\n".join(lines) + "\n"


_COLORS = {ProofVerdict.PROVED: "#2e7d32", ProofVerdict.REFUTED: "#c62828", ProofVerdict.UNKNOWN: "#9e9e9e", ProofVerdict.ERROR: "#000000"}


def plot_envelope(result: EnvelopeResult, path: str | Path) -> Path:
    """Speed x headway heat maps, one panel per (friction, lead deceleration, closing speed).

    Refuted cells show the counterexample's collision time [s]; unknown cells
    the proved collision-free time [s] (">= t")."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    from cageverify.plot import save_figure

    g = result.grid
    dt = float(result.dt_s)
    cols = [(d, cl) for d in g.lead_decel_mps2 for cl in g.closing_mps]
    rows = list(g.friction)
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(2.6 * len(cols) + 1, 2.3 * len(rows) + 1),
                             squeeze=False, sharex=True, sharey=True)
    code = {v: k for k, v in enumerate(VERDICTS)}
    cmap = ListedColormap([_COLORS[v] for v in VERDICTS])
    index = {(c.friction, c.lead_decel_mps2, c.closing_mps, c.time_headway_s, c.v_host_mps): c for c in result.cells}
    for r, mu in enumerate(rows):
        for k, (d, cl) in enumerate(cols):
            ax = axes[r][k]
            img = [[code[index[(mu, d, cl, th, v)].verdict] for v in g.v_host_mps] for th in g.time_headway_s]
            ax.imshow(img, cmap=cmap, vmin=-0.5, vmax=len(VERDICTS) - 0.5, origin="lower", aspect="auto")
            for yi, th in enumerate(g.time_headway_s):
                for xi, v in enumerate(g.v_host_mps):
                    cell = index[(mu, d, cl, th, v)]
                    if cell.verdict is ProofVerdict.REFUTED and cell.collision_step:
                        txt = f"{cell.collision_step * dt:.1f}"
                    elif cell.verdict is ProofVerdict.UNKNOWN:
                        txt = f">={cell.proved_steps * dt:.1f}"
                    else:
                        txt = ""
                    ax.text(xi, yi, txt, ha="center", va="center", fontsize=6, color="white")
            ax.set_xticks(range(len(g.v_host_mps)), [fmt(v) for v in g.v_host_mps], fontsize=7)
            ax.set_yticks(range(len(g.time_headway_s)), [fmt(t) for t in g.time_headway_s], fontsize=7)
            ax.set_title(f"mu {fmt(mu)}, decel {fmt(d)}, closing {fmt(cl)}", fontsize=8)
            if r == len(rows) - 1:
                ax.set_xlabel("host speed [m/s]", fontsize=7)
            if k == 0:
                ax.set_ylabel("TH [s]", fontsize=7)
    axes[0][-1].legend(handles=[Patch(color=_COLORS[v], label=v.value) for v in VERDICTS], loc="upper left",
                       bbox_to_anchor=(1.02, 1.0), fontsize=7, frameon=False)
    who = (f"{result.spec_name}, any policy" if result.policy is None else
           f"{result.policy['path']} driving, the {result.spec_name} cage {'on' if result.cage else 'OFF'}")
    fig.suptitle(f"{who}\ncollision within {result.config.horizon_steps * dt:g} s? "
                 f"(text: collision time / proved-safe time [s])", fontsize=9)
    return save_figure(fig, path)


__all__ = ["fmt", "plot_envelope", "render_summary"]

"""The standstill query: host and lead at rest, where a TH/TTC cage sees +inf and brakes nothing."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import replace
from fractions import Fraction
from pathlib import Path
from typing import Any

from cageverify.analysis.bmc import BmcConfig, InitialBox, LeadBounds, bmc, write_counterexample
from cageverify.analysis.envelope.render import fmt as _fmt
from cageverify.io import atomic_write_text
from cageverify.sim.dynamics import VehicleParams
from cageverify.spec import CageSpec

#: the standstill query: host and lead at rest, this gap [m], this many steps (30 s)
STANDSTILL_GAP_M = (Fraction(2), Fraction(3))
STANDSTILL_STEPS = 750


def standstill(spec: CageSpec, frictions: Sequence[Fraction], *, params: VehicleParams | None = None,
               out_dir: str | Path | None = None, config: BmcConfig | None = None) -> list[dict[str, Any]]:
    """Per friction: can a policy drive a host at rest into a lead at rest 2-3 m ahead
    within 30 s? A TH/TTC cage sees TH = TTC = +inf at rest and brakes nothing, so this
    is where such a cage is weakest; a grid of moving states never asks it. Every
    counterexample is replayed (by :func:`bmc`) and written to ``out_dir/standstill/mu*``;
    ``out_dir/standstill.json`` gets the rows."""
    p = params or VehicleParams()
    cfg = replace(config or BmcConfig(), horizon_steps=STANDSTILL_STEPS)
    box = InitialBox(v_host_mps=(Fraction(0), Fraction(0)), gap_m=STANDSTILL_GAP_M,
                     closing_mps=(Fraction(0), Fraction(0)))
    rows: list[dict[str, Any]] = []
    for mu in frictions:
        folder = None if out_dir is None else Path(out_dir) / "standstill" / f"mu{_fmt(mu)}"
        r = bmc(spec, box, mu, lead=LeadBounds(), params=p, config=cfg, replay_dir=None)
        if r.counterexample is not None and folder is not None:
            write_counterexample(r.counterexample, folder)
        cex = r.counterexample
        rows.append({"friction": str(mu), "gap_m": [str(x) for x in STANDSTILL_GAP_M],
                     "horizon_steps": STANDSTILL_STEPS, "verdict": r.verdict.value, "method": r.method,
                     "refutation_model": r.refutation_model, "reproducible": r.reproducible,
                     "budget": dict(r.budget),
                     "proved_steps": r.proved_steps, "seconds": round(r.seconds, 3), "reason": r.reason,
                     "collision_step": None if cex is None else cex.steps,
                     "source": None if cex is None else cex.source,
                     "files": None if cex is None or folder is None else str(folder)})
    if out_dir is not None:
        atomic_write_text(Path(out_dir) / "standstill.json", json.dumps(rows, indent=1) + "\n")
    return rows


def render_standstill(rows: Sequence[Mapping[str, Any]], dt_s: Fraction = Fraction(1, 25)) -> str:
    lines = [f"standstill: host and lead at rest, gap {rows[0]['gap_m'][0]}-{rows[0]['gap_m'][1]} m, "
             f"{rows[0]['horizon_steps'] * float(dt_s):g} s, any policy" if rows else "standstill: not run"]
    for r in rows:
        when = "" if r["collision_step"] is None else f", contact after {r['collision_step'] * float(dt_s):.2f} s"
        how = f" ({r['source']})" if r["source"] else (f" ({r['reason']})" if r["reason"] else "")
        model = r.get("refutation_model")
        verdict = r["verdict"] + (" (float64 only)" if model == "float64" else
                                  " (exact model)" if model == "exact" else "")
        guard = "" if r.get("reproducible", True) else " [wall-clock guard: NOT reproducible]"
        lines.append(f"  mu {float(Fraction(r['friction'])):g}: {verdict} by {r['method']}{when}{how}{guard}")
    return "\n".join(lines) + "\n"


__all__ = ["STANDSTILL_GAP_M", "STANDSTILL_STEPS", "render_standstill", "standstill"]

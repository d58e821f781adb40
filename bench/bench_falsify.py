"""How many of the envelope's unknown cells are unsafe: the cross-entropy search
(`cageverify.analysis.bmc.cem`) against the built-in random search at the same candidate
budget, on the unknown cells of `proofs/kuutti2021/envelope/envelope.json`.

Every hit is certified in exact arithmetic (`bmc.certify_collision`): only a certified
collision counts as a refutation. Prints per method the cells refuted, the median
seconds per cell, and the ratio of refutations against the baseline (random search).

    python bench/bench_falsify.py [--stride 3] [--seed 0] [--population 256] [--rounds 8]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from fractions import Fraction
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cageverify import spec as specmod  # noqa: E402
from cageverify.analysis import bmc, envelope  # noqa: E402
from cageverify.analysis.bmc import LeadBounds  # noqa: E402
from cageverify.analysis.bmc.cem import CemBudget, cem_falsify  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stride", type=int, default=3, help="every Nth unknown cell (default 3; 1 = all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--population", type=int, default=CemBudget.population)
    ap.add_argument("--rounds", type=int, default=CemBudget.rounds)
    args = ap.parse_args()
    doc = json.loads((ROOT / "proofs" / "kuutti2021" / "envelope" / "envelope.json").read_text())
    grid = envelope.EnvelopeGrid()
    params = grid.cell_params()
    unknown = [c["index"] for c in doc["cells"] if c["verdict"] == "unknown"][::args.stride]
    spec = specmod.resolve(None)
    budget = CemBudget(population=args.population, rounds=args.rounds,
                       elite=max(1, round(args.population * CemBudget.elite / CemBudget.population)))
    results: dict[str, list[tuple[bool, float]]] = {"random search": [], "cross-entropy": []}
    for n, i in enumerate(unknown):
        c = params[i]
        box = grid.box(c)
        lead = LeadBounds(-c["lead_decel_mps2"], grid.lead_a_max_mps2)
        mu = Fraction(c["friction"])
        t = time.perf_counter()
        cex = bmc.search_falsify(spec, box, mu, lead=lead, horizon_steps=250, candidates=budget.candidates,
                                 seed=args.seed)
        results["random search"].append((cex is not None and bmc.certify_collision(spec, cex) is True,
                                         time.perf_counter() - t))
        t = time.perf_counter()
        out = cem_falsify(spec, box, mu, lead=lead, horizon_steps=250, budget=budget, seed=args.seed)
        results["cross-entropy"].append((out.counterexample is not None
                                         and bmc.certify_collision(spec, out.counterexample) is True,
                                         time.perf_counter() - t))
        print(f"\r{n + 1}/{len(unknown)} cells", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"unknown cells of the committed envelope: 1 in {args.stride} of "
          f"{sum(c['verdict'] == 'unknown' for c in doc['cells'])} = {len(unknown)}; "
          f"{budget.candidates} candidates per cell and method, seed {args.seed}")
    base = max(sum(ok for ok, _ in results["random search"]), 1)
    print(f"{'method':16s} {'refuted (certified)':>20s} {'median s/cell':>14s} {'/ baseline':>11s}")
    for name, rs in results.items():
        k = sum(ok for ok, _ in rs)
        print(f"{name:16s} {k:>13d} of {len(rs):<4d} {statistics.median(s for _, s in rs):14.2f} {k / base:10.2f}x")


if __name__ == "__main__":
    main()

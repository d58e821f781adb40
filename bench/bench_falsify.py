"""How many of the envelope's unknown cells are unsafe: the optimising searches against the
built-in random search at the same candidate budget, on the unknown cells of
`proofs/kuutti2021/envelope/envelope.json`.

Per cell: the random search (baseline), the cross-entropy search at the query's default
budget (8 rounds of 256 over 6 segments), the envelope's (24 rounds of 512 over 10
segments: `envelope.ENVELOPE_CONFIG`), and, where that one failed, the gradient search
(`cageverify.analysis.bmc.gradient`) from its 16 best candidates. Every hit is certified in
exact arithmetic (`bmc.certify_collision`): only a certified collision counts. Prints per
method the cells refuted, the median seconds per cell, and the ratio of refutations against
the random search at the envelope's candidate budget.

    python bench/bench_falsify.py [--stride 3] [--seed 0] [--gradient-steps 10]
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
from cageverify.analysis.bmc.cem import CemBudget, cem_budgets, cem_falsify  # noqa: E402
from cageverify.analysis.bmc.gradient import GradientBudget, gradient_falsify  # noqa: E402
from cageverify.analysis.query import GRADIENT_STARTS  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stride", type=int, default=3, help="every Nth unknown cell (default 3; 1 = all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gradient-steps", type=int, default=10, help="descent steps where the search failed (0: none)")
    args = ap.parse_args()
    doc = json.loads((ROOT / "proofs" / "kuutti2021" / "envelope" / "envelope.json").read_text())
    grid = envelope.EnvelopeGrid()
    params = grid.cell_params()
    unknown = [c["index"] for c in doc["cells"] if c["verdict"] == "unknown"][::args.stride]
    spec = specmod.resolve(None)
    wide = cem_budgets(envelope.ENVELOPE_CONFIG)[-1]
    budgets = {"cross-entropy 8x256x6": CemBudget(), f"cross-entropy {wide.rounds}x{wide.population}x{wide.segments}": wide}
    results: dict[str, list[tuple[bool, float]]] = {"random search": [], **{k: [] for k in budgets}}
    descent = f"+ gradient ({args.gradient_steps} steps)"
    if args.gradient_steps:
        results[descent] = []

    def certified(cex: object) -> bool:
        return cex is not None and bmc.certify_collision(spec, cex) is True  # type: ignore[arg-type]

    for n, i in enumerate(unknown):
        c = params[i]
        box = grid.box(c)
        lead = LeadBounds(-c["lead_decel_mps2"], grid.lead_a_max_mps2)
        mu = Fraction(c["friction"])
        t = time.perf_counter()
        cex = bmc.search_falsify(spec, box, mu, lead=lead, horizon_steps=250, candidates=wide.candidates,
                                 seed=args.seed)
        results["random search"].append((certified(cex), time.perf_counter() - t))
        for name, budget in budgets.items():
            t = time.perf_counter()
            out = cem_falsify(spec, box, mu, lead=lead, horizon_steps=250, budget=budget, seed=args.seed)
            results[name].append((certified(out.counterexample), time.perf_counter() - t))
        if args.gradient_steps:  # from the wide search's best, where it failed
            ok = results[name][-1][0]
            t = time.perf_counter()
            if not ok:
                gd = gradient_falsify(spec, box, mu, out.elite, lead=lead,
                                      budget=GradientBudget(starts=GRADIENT_STARTS, steps=args.gradient_steps))
                ok = certified(gd.counterexample)
            results[descent].append((ok, results[name][-1][1] + time.perf_counter() - t))
        print(f"\r{n + 1}/{len(unknown)} cells", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"unknown cells of the committed envelope: 1 in {args.stride} of "
          f"{sum(c['verdict'] == 'unknown' for c in doc['cells'])} = {len(unknown)}; seed {args.seed}; "
          f"the random search at {wide.candidates} candidates per cell")
    base = max(sum(ok for ok, _ in results["random search"]), 1)
    print(f"{'method':28s} {'refuted (certified)':>20s} {'median s/cell':>14s} {'/ baseline':>11s}")
    for name, rs in results.items():
        k = sum(ok for ok, _ in rs)
        print(f"{name:28s} {k:>13d} of {len(rs):<4d} {statistics.median(s for _, s in rs):14.2f} {k / base:10.2f}x")


if __name__ == "__main__":
    main()

"""Safety forever, two ways: the stopping-distance candidate checked by parts against the
whole step at once, in the same run (docs/closed_loop.md, "Safety forever").

For each friction x lead deceleration of the envelope's grid, on the cage that always
brakes fully (where the candidate holds), ``check_invariant`` runs by parts (its
default) and on the whole step alone (the same candidate without its parts), each under
the same z3 work budget; prints the verdicts, the z3 work spent and the median seconds of
``--repeat`` runs, and the ratio whole / parts. The whole step is expected to run out of
budget where the parts prove.

    python bench/bench_invariant.py [--repeat 3] [--rlimit 20000000]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from fractions import Fraction
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cageverify import spec as specmod  # noqa: E402
from cageverify.analysis import bmc  # noqa: E402
from cageverify.analysis.bmc import LeadBounds  # noqa: E402

FRICTIONS = (Fraction(2, 5), Fraction(3, 5), Fraction(4, 5), Fraction(1))
DECELS = (Fraction(3), Fraction(6))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--rlimit", type=int, default=20_000_000)
    args = ap.parse_args()
    spec = specmod.load(ROOT / "tests" / "specs" / "toy" / "always_brake.toml")
    print(f"always_brake.toml, candidate margin 0.5 m, z3 budget {args.rlimit} per way, {args.repeat} repeats")
    print(f"{'mu':>4} {'decel':>5}  {'by parts':<22} {'whole step':<22} {'ratio':>6}")
    ratios = []
    for mu in FRICTIONS:
        for d in DECELS:
            lead = LeadBounds(a_min_mps2=-d)
            cand = bmc.stopping_candidate(mu, lead, margin_m=Fraction(1, 2))
            whole = dataclasses.replace(cand, parts=None)
            row = []
            for c in (cand, whole):
                times, res = [], None
                for _ in range(args.repeat):
                    t = time.perf_counter()
                    res = bmc.check_invariant(spec, c, mu, lead=lead, rlimit=args.rlimit)
                    times.append(time.perf_counter() - t)
                assert res is not None
                row.append((res.verdict.value, res.rlimit_used, statistics.median(times)))
            ratio = row[1][2] / row[0][2]
            ratios.append(ratio)
            cells = [f"{v} {w / 1e6:.1f}M {s:.2f}s" for v, w, s in row]
            print(f"{float(mu):>4g} {float(d):>5g}  {cells[0]:<22} {cells[1]:<22} {ratio:>6.2f}")
    print(f"median ratio whole / parts: {statistics.median(ratios):.2f}")


if __name__ == "__main__":
    main()

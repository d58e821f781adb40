"""One bounded-model-checking query over 10 s at 25 Hz: wall time of each method.

Three queries of ``cageverify envelope --at`` kind, each decided by the full
pipeline (falsifiers, intervals, box paving, z3) and, as the baseline measured
in the same run, by z3 alone on the same unrolling with the same 10 s budget
(intervals still skip the windows they prove):

* the full-braking toy cage from 30 m/s at 60 m, lead in [-3, 2] m/s^2, 250 steps
  (provable: the cage out-brakes the lead);
* the same cage over a box of initial states (v 20-25 m/s, TH 1.5-2 s, closing
  0-2 m/s, lead in [-6, 2]) to the horizon where both have stopped (107 steps);
* the bundled cages from rest 2-3 m behind a stopped lead, 750 steps (a creeping
  collision: refuted).

Prints medians of ``--repeat`` runs and, per query, steps proved per second
against z3 alone.

    python bench/bench_bmc.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import time
from fractions import Fraction

from cageverify import spec as specmod
from cageverify.analysis import bmc
from cageverify.analysis.bmc import BmcConfig, InitialBox, LeadBounds

ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    toy = specmod.load(ROOT / "tests" / "specs" / "toy" / "full_brake_below_10s.toml")
    bundled = specmod.resolve(None)
    mu = Fraction(4, 5)
    queries = [
        ("toy cage, point, 250 steps", toy,
         InitialBox.point(gap_m=Fraction(60), v_host_mps=Fraction(30), v_lead_mps=Fraction(30)),
         LeadBounds(Fraction(-3), Fraction(2)), 250),
        ("toy cage, box, 107 steps (both stopped)", toy,
         InitialBox(v_host_mps=(Fraction(20), Fraction(25)), time_headway_s=(Fraction(3, 2), Fraction(2)),
                    closing_mps=(Fraction(0), Fraction(2))), LeadBounds(), 107),
        ("bundled cages, at rest 2-3 m behind a stopped lead, 750 steps", bundled,
         InitialBox(v_host_mps=(Fraction(0), Fraction(0)), gap_m=(Fraction(2), Fraction(3)),
                    closing_mps=(Fraction(0), Fraction(0))), LeadBounds(), 750),
    ]
    print(f"one BMC query, median of {args.repeat} (this machine; 10 s = 250 steps at 25 Hz)")
    for name, spec, box, lead, n in queries:
        runs = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            r = bmc.bmc(spec, box, mu, lead=lead, config=BmcConfig(horizon_steps=n))
            runs.append((time.perf_counter() - t, r))
        wall = statistics.median(s for s, _ in runs)
        r = runs[0][1]
        t = time.perf_counter()
        z = bmc.bmc(spec, box, mu, lead=lead, config=BmcConfig(horizon_steps=n, falsify=False, paving_budget=0,
                                                                z3_rlimit=10_000_000))
        zwall = time.perf_counter() - t
        print(f"\n{name}")
        print(f"  pipeline: {r.verdict.value} by {r.method}, {r.proved_steps}/{n} steps proved, "
              f"{wall:.2f} s (runs: {', '.join(f'{s:.2f}' for s, _ in runs)})")
        if r.counterexample is not None:
            print(f"    counterexample: {r.counterexample.source}, collision at step {r.counterexample.steps} "
                  f"({r.counterexample.steps * 0.04:.2f} s), replayed: {r.replay is not None and r.replay.collided}")
        print(f"  baseline, z3 alone (10 s budget): {z.verdict.value}, {z.proved_steps}/{n} steps proved, "
              f"{zwall:.2f} s")
        if r.verdict.value == "proved" and z.proved_steps > 0:
            rate, zrate = r.proved_steps / wall, z.proved_steps / zwall
            print(f"  steps proved per second: {rate:.1f} vs {zrate:.1f} = {rate / zrate:.1f}x")


if __name__ == "__main__":
    main()

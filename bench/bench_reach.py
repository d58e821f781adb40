"""One long query three ways: zonotope reachability against the box paving and z3
alone, in the same run (docs/reachability.md).

Queries (all 250 steps at 25 Hz, the lead in [-6, 2] m/s^2, any policy action):

* the issue's always-braking cell: ``always_brake.toml`` from 25 m/s at TH 2 s behind a
  lead at 25 m/s, mu 0.8;
* the full-braking toy cage from 20 m/s at TH 2 s, mu 0.8 (stops, then creeps: what the
  zonotope cannot prove yet, measured so the gap is seen);
* a cell of the published cages (v 30, TH 1.5, closing -3, mu 1).

Each method runs alone through ``bmc`` (the others switched off), ``--repeat`` times;
prints the verdict, the steps proved, the median seconds and the ratio of the paving's
and z3's medians to the zonotope's. Goal (issue 16): one 250-step query under 1 s.

    python bench/bench_reach.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from fractions import Fraction
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cageverify import spec as specmod  # noqa: E402
from cageverify.analysis import bmc  # noqa: E402
from cageverify.analysis.bmc import BmcConfig, InitialBox, LeadBounds  # noqa: E402

SPECS = ROOT / "tests" / "specs" / "toy"
QUERIES = [
    ("always_brake v25 TH2 mu0.8", SPECS / "always_brake.toml", 25, 2, 0, Fraction(4, 5)),
    ("full_brake v20 TH2 mu0.8", SPECS / "full_brake_below_10s.toml", 20, 2, 0, Fraction(4, 5)),
    ("kuutti2021 v30 TH1.5 cl-3 mu1", None, 30, Fraction(3, 2), -3, Fraction(1)),
]
OFF = {"falsify": False, "use_intervals": False, "search_candidates": 0, "zonotope_runs": 0, "paving_budget": 0,
       "use_z3": False}
METHODS = {
    "zonotope": {**OFF, "zonotope_runs": 32},
    "paving": {**OFF, "paving_budget": 100_000},
    "z3": {**OFF, "use_z3": True},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    lead = LeadBounds(Fraction(-6), Fraction(2))
    print(f"{'query':32} {'method':9} {'verdict':8} {'proved':>6} {'median s':>9} {'vs zonotope':>11}")
    for name, path, v, th, closing, mu in QUERIES:
        spec = specmod.resolve(None) if path is None else specmod.load(path)
        box = InitialBox(v_host_mps=(Fraction(v), Fraction(v)), time_headway_s=(Fraction(th), Fraction(th)),
                         closing_mps=(Fraction(closing), Fraction(closing)))
        bmc.bmc(spec, box, mu, lead=lead, config=BmcConfig(**METHODS["zonotope"]))  # warm: trace the graph once
        medians: dict[str, float] = {}
        for method, cfg in METHODS.items():
            times = []
            res = None
            for _ in range(args.repeat):
                t = time.perf_counter()
                res = bmc.bmc(spec, box, mu, lead=lead, config=BmcConfig(horizon_steps=250, **cfg))
                times.append(time.perf_counter() - t)
            assert res is not None
            medians[method] = statistics.median(times)
            ratio = medians[method] / medians["zonotope"]
            print(f"{name:32} {method:9} {res.verdict.value:8} {res.proved_steps:6d} {medians[method]:9.2f} "
                  f"{ratio:10.1f}x", flush=True)


if __name__ == "__main__":
    main()

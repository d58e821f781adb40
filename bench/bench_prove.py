"""`cageverify prove` on the bundled spec: wall time and per-obligation times.

Prints the wall time of the whole CLI (process start, imports, every
obligation), the per-obligation z3 times (medians over repeats) and, as the
baseline measured in the same run, cvc5 deciding the very same SMT-LIB queries.

    python bench/bench_prove.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from cageverify import prover, spec
from cageverify.prover.engine import cross_check, to_smtlib
from cageverify.prover.obligations import catalogue


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    exe = shutil.which("cageverify") or str(Path(sys.executable).with_name("cageverify"))
    walls = []
    for _ in range(args.repeat):
        t = time.perf_counter()
        subprocess.run([exe, "prove", "--json"], stdout=subprocess.DEVNULL, check=False)
        walls.append(time.perf_counter() - t)
    cages = spec.resolve(None)
    per: dict[str, list[float]] = {}
    for _ in range(args.repeat):
        for r in prover.prove(cages).results:
            per.setdefault(r.id, []).append(r.seconds)
    header = prover.smtlib_header(cages)
    cvc: dict[str, list[float]] = {}
    for q in catalogue(cages):
        text = to_smtlib(q, header)
        for _ in range(args.repeat):
            t = time.perf_counter()
            cross_check(text, q.id)
            cvc.setdefault(q.id, []).append(time.perf_counter() - t)
    print(f"cageverify prove (CLI, whole process), median of {args.repeat}: "
          f"{statistics.median(walls):.2f} s wall (target < 2 s)")
    print(f"{'obligation':32s} {'z3 [ms]':>9s} {'cvc5 [ms]':>10s}")
    tz = tc = 0.0
    for oid, ts in per.items():
        mz, mc = statistics.median(ts) * 1e3, statistics.median(cvc[oid]) * 1e3
        tz, tc = tz + mz, tc + mc
        print(f"{oid:32s} {mz:9.1f} {mc:10.1f}")
    print(f"{'all obligations':32s} {tz:9.1f} {tc:10.1f}   cvc5/z3 = {tc / tz:.2f}x")


if __name__ == "__main__":
    main()

"""Batched arbitration throughput: 10^6 states of the bundled spec, one core.

Prints states/s of the compiled kernel, the numpy array backend and torch,
beside a plain per-sample Python loop of the same rule (ScalarOps), with
ratios against that loop, all measured in this run. Medians of repeated runs.

    python bench/bench_arbitration.py [--n 1000000] [--repeat 7]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from cageverify import runtime, spec


def states(n: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    gap = rng.uniform(0.0, 120.0, n)  # [m]
    v_host = rng.uniform(0.0, 40.0, n)  # [m/s]
    v_lead = rng.uniform(0.0, 40.0, n)  # [m/s]
    action = rng.uniform(-1.0, 1.0, n)
    return gap, v_host, v_lead, action


def median_time(fn, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--loop-n", type=int, default=20_000, help="samples timed in the Python loop")
    args = ap.parse_args()
    cages = spec.resolve(None)
    g, vh, vl, a = states(args.n)

    t0 = time.perf_counter()
    runtime.evaluate(cages, g[:1], vh[:1], vl[:1], a[:1], backend="compiled")
    print(f"kernel load/compile: {time.perf_counter() - t0:.2f} s (once per process; disk-cached)")

    import torch

    torch.set_num_threads(1)
    tg, tvh, tvl, ta = (torch.from_numpy(x) for x in (g, vh, vl, a))
    k = args.loop_n

    def loop() -> None:
        for i in range(k):
            runtime.evaluate_scalar(cages, g[i], vh[i], vl[i], a[i])

    rows = {
        "compiled kernel": args.n / median_time(lambda: runtime.evaluate(cages, g, vh, vl, a, backend="compiled"), args.repeat),
        "numpy arrays": args.n / median_time(lambda: runtime.evaluate(cages, g, vh, vl, a, backend="numpy"), args.repeat),
        "torch tensors": args.n / median_time(lambda: runtime.evaluate(cages, tg, tvh, tvl, ta), args.repeat),
        "python loop (baseline)": k / median_time(loop, max(3, args.repeat // 2)),
    }
    base = rows["python loop (baseline)"]
    print(f"bundled spec {cages.name}, {args.n:,} states, median of {args.repeat}, one core")
    print(f"{'backend':24s} {'states/s':>14s} {'vs loop':>9s}")
    for name, rate in rows.items():
        print(f"{name:24s} {rate:14,.0f} {rate / base:8.1f}x")
    target = 30e6
    best = rows["compiled kernel"]
    print(f"target >= {target:,.0f} states/s: {'met' if best >= target else 'NOT met'} "
          f"({best / target:.2f}x the target)")


if __name__ == "__main__":
    main()

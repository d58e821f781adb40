"""Simulator throughput: the batched env at N = 4096 beside the single gymnasium env.

    python bench/bench_env.py [--n 4096] [--steps 1000] [--repeat 5]

Prints env-steps/s (median of repeats) of VectorFollowing (compiled closed-loop
step, cage on, naturalistic lead) and of one FollowingEnv stepped through the
gymnasium API, and their ratio, measured in this run. Target: >= 10 million
env-steps/s batched.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from cageverify.sim.env import FollowingEnv
from cageverify.sim.vector import VectorFollowing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--single-steps", type=int, default=5000)
    args = ap.parse_args()

    env = VectorFollowing(args.n)
    rates = []
    for r in range(args.repeat):
        env.reset(seeds=1000 * r)
        act = np.zeros(args.n)
        t = time.perf_counter()
        for _ in range(args.steps):
            env.step(act)
        rates.append(args.n * args.steps / (time.perf_counter() - t))
    batched = statistics.median(rates)

    single = FollowingEnv()
    srates = []
    a = np.zeros(1, dtype=np.float32)
    for r in range(args.repeat):
        single.reset(seed=r)
        t = time.perf_counter()
        for _ in range(args.single_steps):
            _, _, term, trunc, _ = single.step(a)
            if term or trunc:
                single.reset(seed=r)
        srates.append(args.single_steps / (time.perf_counter() - t))
    one = statistics.median(srates)
    print(f"batched VectorFollowing, N={args.n}: {batched:14,.0f} env-steps/s (median of {args.repeat})")
    print(f"single gymnasium FollowingEnv:   {one:14,.0f} env-steps/s")
    print(f"ratio batched / single: {batched / one:,.0f}x")
    print(f"target >= 10,000,000 env-steps/s: {'met' if batched >= 1e7 else 'NOT met'} ({batched / 1e7:.2f}x)")


if __name__ == "__main__":
    main()

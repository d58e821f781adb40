"""How tight the policy-network bounds are: affine forms (DeepZ, CROWN back-substitution
at the output) against interval bound propagation, in the same run.

* small random ReLU networks (4-8-8-1) over random boxes: each bound's width over the
  exact range (max - min by a MILP, `network.milp_extreme`); the ratio is >= 1, 1 is exact;
* the shipped shallow policies (`shallow_ddpg_sc`, each seed) over observation boxes:
  each bound's width over the sampled range (20,000 samples: a lower bound of the exact
  range, so these ratios overstate the looseness).

Prints the median ratio per method and the median of DeepZ's over IBP's (below 1: tighter).

    python bench/bench_netbounds.py [--nets 6] [--boxes 4]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cageverify.analysis.interval import Interval  # noqa: E402
from cageverify.analysis.reach import network as N  # noqa: E402
from cageverify.train.export import load_policy  # noqa: E402

OBS_BOXES = [[(20.0, 21.0), (0.0, 0.1), (0.0, 1.0), (1.5, 1.6)],
             [(25.0, 26.0), (-1.0, 1.0), (-1.0, 1.0), (1.8, 2.2)],
             [(5.0, 8.0), (-2.0, 0.0), (-2.0, 2.0), (2.0, 3.0)],
             [(30.0, 30.5), (0.0, 0.5), (2.0, 3.0), (1.0, 1.2)]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nets", type=int, default=6)
    ap.add_argument("--boxes", type=int, default=4)
    args = ap.parse_args()
    rz, ri, rel = [], [], []
    for seed in range(args.nets):
        net = N.random_relu(seed)
        rng = np.random.default_rng(1000 + seed)
        for _ in range(args.boxes):
            lo = rng.uniform(-1.5, 1.0, 4)
            box = [(float(a), float(a + w)) for a, w in zip(lo, rng.uniform(0.2, 1.5, 4), strict=True)]
            exact = N.milp_extreme(net, box, 1.0)[0] - N.milp_extreme(net, box, -1.0)[0]
            if exact <= 1e-9:
                continue
            dz, ib = N.affine_bounds(net, [Interval(a, b) for a, b in box]), N.ibp(net, [Interval(a, b) for a, b in box])
            rz.append((dz.hi - dz.lo) / exact)
            ri.append((ib.hi - ib.lo) / exact)
            rel.append((dz.hi - dz.lo) / (ib.hi - ib.lo))
    print(f"random ReLU nets 4-8-8-1, {len(rz)} boxes, width over the exact (MILP) range:")
    print(f"  affine median {statistics.median(rz):.3f}  IBP median {statistics.median(ri):.3f}  "
          f"affine/IBP median {statistics.median(rel):.3f}")
    for seed in range(3):
        pol = load_policy(ROOT / "training" / "runs" / "shallow_ddpg_sc" / f"seed{seed}" / "policy")
        net = N.from_policy(pol)
        rng = np.random.default_rng(seed)
        zs, iz, rr = [], [], []
        for box in OBS_BOXES:
            y = net.evaluate(rng.uniform([a for a, _ in box], [b for _, b in box], (20000, 4)))
            sampled = float(y.max() - y.min())
            dz, ib = N.affine_bounds(net, [Interval(a, b) for a, b in box]), N.ibp(net, [Interval(a, b) for a, b in box])
            zs.append((dz.hi - dz.lo) / sampled)
            iz.append((ib.hi - ib.lo) / sampled)
            rr.append((dz.hi - dz.lo) / (ib.hi - ib.lo))
        print(f"shallow_ddpg_sc seed{seed}, {len(OBS_BOXES)} observation boxes, width over the sampled range: "
              f"affine median {statistics.median(zs):.3f}  IBP median {statistics.median(iz):.3f}  "
              f"affine/IBP median {statistics.median(rr):.3f}")


if __name__ == "__main__":
    main()

"""Sound output bounds of a policy's network (cageverify.analysis.reach.network).

Known answers: the exact extrema of small ReLU networks over an input box, by a
mixed-integer program (scipy's HiGHS, big-M with interval pre-activation bounds); the
affine-form bounds (DeepZ) and interval bound propagation must both contain them, the
affine ones inside the interval ones; every sampled output inside both. The shipped
shallow policies: the network is the loaded policy's, the deep (LSTM) ones refused.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cageverify.analysis.interval import Interval
from cageverify.analysis.reach import forms as F
from cageverify.analysis.reach import network as N
from cageverify.train.export import load_policy

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("seed", range(6))
def test_bounds_contain_the_exact_extrema_of_small_relu_networks(seed: int) -> None:
    net = N.random_relu(seed)
    rng = np.random.default_rng(100 + seed)
    for _ in range(3):
        lo = rng.uniform(-2, 1, 4)
        box = [(float(a), float(a + w)) for a, w in zip(lo, rng.uniform(0.05, 2.0, 4), strict=True)]
        top, x_top = N.milp_extreme(net, box, 1.0)
        bottom, x_bottom = N.milp_extreme(net, box, -1.0)
        dz, ib = N.affine_bounds(net, [Interval(a, b) for a, b in box]), N.ibp(net, [Interval(a, b) for a, b in box])
        for b in (dz, ib):
            # the arg-extrema evaluated directly (rigorous up to float64 evaluation), and the optima
            assert b.lo <= net.evaluate(x_bottom[None, :])[0] + 1e-9 and net.evaluate(x_top[None, :])[0] - 1e-9 <= b.hi
            assert b.lo <= bottom + 1e-7 and top - 1e-7 <= b.hi, (b, bottom, top)
        assert ib.lo <= dz.lo and dz.hi <= ib.hi  # the affine bounds are met with the intervals' at every unit
        pts = rng.uniform([a for a, _ in box], [b for _, b in box], (2000, 4))
        y = net.evaluate(pts)
        assert dz.lo <= y.min() and y.max() <= dz.hi


def test_the_affine_bounds_are_tighter_than_intervals_on_average() -> None:
    """The tightness ratio (bound width over the exact range) of both methods, over 12 boxes
    of 4 random networks: the affine forms' mean ratio is below the intervals'."""
    ratios_dz, ratios_ib = [], []
    for seed in range(4):
        net = N.random_relu(seed)
        rng = np.random.default_rng(seed)
        for _ in range(3):
            lo = rng.uniform(-1, 1, 4)
            box = [(float(a), float(a + 0.5)) for a in lo]
            exact = N.milp_extreme(net, box, 1.0)[0] - N.milp_extreme(net, box, -1.0)[0]
            if exact <= 1e-6:
                continue
            dz, ib = N.affine_bounds(net, [Interval(a, b) for a, b in box]), N.ibp(net, [Interval(a, b) for a, b in box])
            ratios_dz.append((dz.hi - dz.lo) / exact)
            ratios_ib.append((ib.hi - ib.lo) / exact)
    assert len(ratios_dz) >= 8
    assert min(ratios_dz) >= 1 - 1e-6 and min(ratios_ib) >= 1 - 1e-6
    assert np.mean(ratios_dz) < np.mean(ratios_ib)


def test_tanh_relaxation_holds_on_sampled_points() -> None:
    rng = np.random.default_rng(7)
    for _ in range(300):
        lo = float(rng.uniform(-6, 6))
        hi = lo + float(rng.choice([1e-9, 1e-3, 0.5, 3.0, 12.0]))
        xb = Interval(lo, hi)
        x = F.symbol(xb, 0, 2)
        f = F.tanh_of(x, xb, 1)
        for t in np.linspace(lo, hi, 9):
            eps0 = (t - x.c) / x.g[0] if x.g[0] else 0.0
            base = f.c + f.g[0] * eps0
            assert abs(math.tanh(t) - base) <= abs(f.g[1]) + f.e + 1e-12
        tb = F.tanh_interval(xb)
        assert tb.lo <= math.tanh(lo) and math.tanh(hi) <= tb.hi


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_shipped_shallow_policy_is_the_network_bounded(seed: int) -> None:
    pol = load_policy(ROOT / "training" / "runs" / "shallow_ddpg_sc" / f"seed{seed}" / "policy")
    net = N.from_policy(pol)
    rng = np.random.default_rng(seed)
    x = rng.uniform([0, -5, -10, 0], [40, 5, 10, 10], (500, 4))
    assert np.abs(net.evaluate(x) - pol(x.astype(np.float32))).max() < 1e-5  # float32 inference vs the reals
    box = [(20.0, 21.0), (0.0, 0.1), (0.0, 1.0), (1.5, 1.6)]
    dz = N.affine_bounds(net, [Interval(a, b) for a, b in box])
    y = net.evaluate(rng.uniform([a for a, _ in box], [b for _, b in box], (5000, 4)))
    assert dz.lo <= y.min() and y.max() <= dz.hi


def test_a_deep_lstm_actor_is_refused_with_a_reason() -> None:
    pol = load_policy(ROOT / "training" / "runs" / "ddpg_sc" / "seed0" / "policy")
    with pytest.raises(N.NetworkError, match="LSTM"):
        N.from_policy(pol)

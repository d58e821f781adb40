"""Zonotope reachability (cageverify.analysis.reach): sound first, then precise.

Soundness: exact rational trajectories (the simulator's step in rationals) from
sampled states of a cell, under sampled policy and lead sequences (their extremes
included), stay inside every step's zonotope, checked exactly on its support
function in many directions, for every spec shape in tests/specs/ and at the corners
(at rest, creeping, gap near 0, friction extremes). Then the forms' relaxations one by
one against exact values, the known answers (the always-braking cage proved over 10 s
from the issue's cell; a never-braking cage never proved), the refinement, and the
pipeline: a verdict from the zonotope is the same on every run.
"""

from __future__ import annotations

import math
import random
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from cageverify import spec as specmod
from cageverify.analysis import bmc
from cageverify.analysis.bmc import BmcConfig, InitialBox, LeadBounds
from cageverify.analysis.interval import Interval
from cageverify.analysis.query import STATE
from cageverify.analysis.reach import forms as F
from cageverify.analysis.reach import prove as reach
from cageverify.analysis.reach.zonotope import Zonotope, initial_zonotope, zonotope_step
from cageverify.errors import InputError
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from tests.test_bmc import exact_step

P = VehicleParams()
SPECS = Path(__file__).parent / "specs"


def _all_specs() -> list[tuple[str, specmod.CageSpec]]:
    out = [("bundled", specmod.resolve(None))]
    for path in sorted(SPECS.rglob("*.toml")):
        try:
            out.append((str(path.relative_to(SPECS)), specmod.load(path)))
        except InputError:
            continue  # a spec the parser refuses has no step to enclose
    return out


ALL_SPECS = _all_specs()
INPUTS = {"action": Interval(-1.0, 1.0), "a_lead": Interval(-6.0, 2.0)}

#: cells at the corners: at rest behind a stopped lead, creeping, a gap near 0, fast and
#: closing, and a wide cell in every dimension
CELLS = [
    InitialBox(v_host_mps=(Fraction(0), Fraction(0)), gap_m=(Fraction(1, 2), Fraction(1, 2))),
    InitialBox(v_host_mps=(Fraction(0), Fraction(3, 10)), gap_m=(Fraction(1, 5), Fraction(2)),
               closing_mps=(Fraction(-3, 10), Fraction(0))),
    InitialBox(v_host_mps=(Fraction(30), Fraction(30)), time_headway_s=(Fraction(1), Fraction(1)),
               closing_mps=(Fraction(3), Fraction(3))),
    InitialBox(v_host_mps=(Fraction(12), Fraction(16)), time_headway_s=(Fraction(7, 5), Fraction(9, 5)),
               closing_mps=(Fraction(-1), Fraction(1)), a_host_mps2=(Fraction(-2), Fraction(1))),
]


def _inside(z: Zonotope, x: tuple[Fraction, ...], dirs: list[tuple[int, ...]]) -> bool:
    """x lies in the box and within the zonotope's support in every direction (exact)."""
    for i in range(len(STATE)):
        b = z.box[i]
        if not ((b.lo == -math.inf or Fraction(b.lo) <= x[i]) and (b.hi == math.inf or x[i] <= Fraction(b.hi))):
            return False
    if not (np.all(np.isfinite(z.G)) and np.all(np.isfinite(z.r)) and np.all(np.isfinite(z.c))):
        return True  # an unbounded set holds every point
    c = [Fraction(float(v)) for v in z.c]
    G = [[Fraction(float(v)) for v in row] for row in z.G]
    r = [Fraction(float(v)) for v in z.r]
    for d in dirs:
        dx = sum(di * (xi - ci) for di, xi, ci in zip(d, x, c, strict=True))
        supp = sum(abs(sum(d[i] * G[i][j] for i in range(4))) for j in range(len(G[0])))
        supp += sum(abs(d[i]) * r[i] for i in range(4))
        if abs(dx) > supp:
            return False
    return True


def _point_in(rnd: random.Random, box: InitialBox) -> tuple[Fraction, ...]:
    def pick(iv: tuple[Fraction, Fraction]) -> Fraction:
        u = rnd.random()
        return iv[0] if u < 0.2 else iv[1] if u < 0.4 else iv[0] + Fraction(rnd.randint(0, 1000), 1000) * (iv[1] - iv[0])
    v, cl, a = pick(box.v_host_mps), pick(box.closing_mps), pick(box.a_host_mps2)
    gap = pick(box.gap_m) if box.gap_m is not None else pick(box.time_headway_s) * v  # type: ignore[arg-type]
    return gap, v, a, v - cl


def _sample(rnd: random.Random, z: Zonotope) -> tuple[Fraction, ...] | None:
    """A point of the zonotope (its symbols at vertices or simple rationals), if it is in the box."""
    if not (np.all(np.isfinite(z.G)) and np.all(np.isfinite(z.r)) and np.all(np.isfinite(z.c))):
        return None  # an unbounded set: its points are not sampled

    def pick() -> Fraction:
        u = rnd.random()
        return Fraction(1) if u < 0.3 else Fraction(-1) if u < 0.6 else Fraction(rnd.randint(-8, 8), 8)
    xi = [pick() for _ in range(z.G.shape[1])]
    eta = [pick() for _ in range(len(STATE))]
    x = tuple(Fraction(float(z.c[i])) + sum(Fraction(float(z.G[i, j])) * xi[j] for j in range(len(xi)))
              + Fraction(float(z.r[i])) * eta[i] for i in range(len(STATE)))
    for i, b in enumerate(z.box):
        if not ((b.lo == -math.inf or Fraction(b.lo) <= x[i]) and (b.hi == math.inf or x[i] <= Fraction(b.hi))):
            return None
    return x


def _inputs(rnd: random.Random) -> tuple[Fraction, Fraction]:
    act = Fraction(rnd.choice([-1, 1])) if rnd.random() < 1 / 3 else Fraction(rnd.randint(-100, 100), 100)
    lead = Fraction(rnd.choice([-6, 2])) if rnd.random() < 1 / 3 else Fraction(rnd.randint(-600, 200), 100)
    return act, lead


#: every spec at the friction extremes, the bundled and the continuous cages also at mu 1
CASES = [(n, s, mu) for n, s in ALL_SPECS for mu in (Fraction(2, 5), Fraction(6, 5))]
CASES += [(n, s, Fraction(1)) for n, s in ALL_SPECS if n in ("bundled", "clean.toml")]


@pytest.mark.parametrize("name,spec,mu", CASES, ids=[f"{n}-mu{m}" for n, _, m in CASES])
def test_every_exact_successor_stays_in_the_zonotopes(name: str, spec: specmod.CageSpec, mu: Fraction) -> None:
    """4 corner cells mapped 40 steps. The step maps a set: from every point of step k's
    set (sampled: symbols at vertices and simple rationals), under any inputs (random,
    extremes one in three), the exact rational successor lies in step k + 1's set, checked
    exactly on its support function in 16 directions. Also exact trajectories from the
    cell itself for the first 5 steps (before their rationals grow too long)."""
    rnd = random.Random(f"{name}{mu}")
    dirs = [tuple(1 if i == j else 0 for i in range(4)) for j in range(4)]
    dirs += [tuple(rnd.randint(-3, 3) for _ in range(4)) for _ in range(12)]
    g = bmc.trace_step(spec, mu, P)
    checked = 0
    for cell in CELLS:
        zs: list[Zonotope] = [initial_zonotope(cell)]
        for _ in range(40):
            zs.append(zonotope_step(g, zs[-1], INPUTS, 8)[0])
        for _ in range(2):  # from the cell itself, exactly, a few steps
            x = _point_in(rnd, cell)
            assert _inside(zs[0], x, dirs)
            for k in range(5):
                x = exact_step(spec, x, *_inputs(rnd), mu)
                assert _inside(zs[k + 1], x, dirs), (name, cell, k, [float(t) for t in x], zs[k + 1].box)
                checked += 1
        for k in range(0, 40, 3):  # from points of the set at step k, one step
            for _ in range(3):
                x = _sample(rnd, zs[k])
                if x is None:
                    continue
                y = exact_step(spec, x, *_inputs(rnd), mu)
                assert _inside(zs[k + 1], y, dirs), (name, cell, k, [float(t) for t in y], zs[k + 1].box)
                checked += 1
    assert checked >= len(CELLS) * 2 * 5 + 20


def test_there_are_spec_shapes_to_check() -> None:
    assert len(ALL_SPECS) >= 10


# ---------------------------------------------------------------- the relaxations, one by one

def _holds(f: F.DenseForm, eps: list[Fraction], x: Fraction) -> bool:
    """x = c + g . eps + d for some |d| <= e (exact)."""
    lin = Fraction(f.c) + sum(Fraction(float(gj)) * ej for gj, ej in zip(f.g, eps, strict=True))
    return abs(x - lin) <= Fraction(f.e)


@pytest.mark.parametrize("seed", range(6))
def test_each_relaxation_holds_with_the_fresh_symbol_in_range(seed: int) -> None:
    """For random operands in random enclosures, the form of square, reciprocal, product,
    max(., 0) and choice equals the exact result for some fresh symbol in [-1, 1]."""
    rnd = random.Random(seed)
    m = 4
    for _ in range(200):
        lo = rnd.choice([-50.0, -3.0, -1e-3, 0.0, 0.5, 7.0])
        hi = lo + rnd.choice([1e-9, 0.1, 2.0, 60.0])
        xb = Interval(lo, hi)
        x = F.symbol(xb, 0, m)
        t = Fraction(rnd.randint(0, 10**6), 10**6)
        xv = Fraction(lo) + t * (Fraction(hi) - Fraction(lo))
        eps0 = (xv - Fraction(x.c)) / Fraction(float(x.g[0])) if x.g[0] else Fraction(0)
        yb = Interval(lo + 1.0, hi + 3.0)
        y = F.symbol(yb, 1, m)
        yv = Fraction(yb.lo) + Fraction(rnd.randint(0, 1000), 1000) * (Fraction(yb.hi) - Fraction(yb.lo))
        eps1 = (yv - Fraction(y.c)) / Fraction(float(y.g[1])) if y.g[1] else Fraction(0)
        cases = [(F.square(x, xb, 2), xv * xv), (F.product(x, xb, y, yb, 2), xv * yv),
                 (F.choice(x, y, xb - yb, 2), rnd.choice([xv, yv]))]
        if lo < 0 < hi:
            cases.append((F.relu_of(x, xb, 2), max(xv, Fraction(0))))
        rec = F.reciprocal(x, xb, 2)
        if rec is not None and xv != 0:
            cases.append((rec, 1 / xv))
        for f, exact in cases:
            # the fresh symbol's value is whatever makes the form exact; it must lie in [-1, 1]
            base = Fraction(f.c) + Fraction(float(f.g[0])) * eps0 + Fraction(float(f.g[1])) * eps1
            r = abs(Fraction(float(f.g[2])))
            gap = exact - base
            assert abs(gap) <= r + Fraction(f.e), (lo, hi, float(xv), float(exact), f.c, f.g, f.e)


def test_linear_combinations_carry_their_rounding() -> None:
    """0.1 + 0.2 - 0.3 is not 0 in floats: the form's remainder covers the true value."""
    m = 2
    a, b, c = (F.const(Fraction(k, 10), m) for k in (1, 2, 3))
    s = F.lin([(1.0, a), (1.0, b), (-1.0, c)])
    assert _holds(s, [Fraction(0)] * m, Fraction(0))
    big = F.point(1e308, m)
    assert not F.lin([(1.0, big), (1.0, big)]).finite  # overflow: unbounded, never a wrong bound


# ---------------------------------------------------------------- known answers

def test_the_always_braking_cage_is_proved_over_ten_seconds_from_the_issue_cell(always_brake) -> None:
    """25 m/s, 50 m behind a lead at 25 m/s, mu 0.8, the lead braking down to -6 m/s^2:
    the box paving needed 31,556 boxes; one zonotope run proves all 250 steps."""
    box = InitialBox(v_host_mps=(Fraction(25), Fraction(25)), time_headway_s=(Fraction(2), Fraction(2)))
    g = bmc.trace_step(always_brake, Fraction(4, 5), P)
    run = reach.reach(g, box, {"action": Interval(-1.0, 1.0), "a_lead": Interval(-6.0, 2.0)}, 250)
    assert run.proved_steps == 250
    v = run.last.box[STATE.index("v")]
    assert v.lo == 0 and v.hi < 1e-300  # stopped (up to the underflow allowances)
    assert run.last.box[0].lo > 40  # the lead stops 52 m on, the host within 46 m


def test_a_never_braking_cage_is_never_proved(never_brake) -> None:
    """Full throttle into a braking lead collides: the zonotope must fail before that."""
    box = InitialBox(v_host_mps=(Fraction(20), Fraction(20)), gap_m=(Fraction(30), Fraction(30)))
    g = bmc.trace_step(never_brake, Fraction(4, 5), P)
    got = reach.prove(g, box, INPUTS, 250, cells=4)
    assert not got.proved and got.proved_steps < 250
    cex = bmc.falsify(never_brake, box, Fraction(4, 5), lead=LeadBounds(Fraction(-6), Fraction(2)), horizon_steps=250)
    assert cex is not None and got.proved_steps < cex.steps


def test_refinement_proves_a_cell_that_one_run_cannot(always_brake) -> None:
    """A cell of the always-braking cage with the host speed 24.5-25.5 m/s fails in one
    piece (the host stops at different steps across it) and is proved in pieces; every
    proved piece proves again on its own, and the pieces cover the cell."""
    box = InitialBox(v_host_mps=(Fraction(49, 2), Fraction(51, 2)), time_headway_s=(Fraction(2), Fraction(2)))
    g = bmc.trace_step(always_brake, Fraction(4, 5), P)
    ins = {"action": Interval(-1.0, 1.0), "a_lead": Interval(-6.0, 2.0)}
    one = reach.reach(g, box, ins, 150)
    got = reach.prove(g, box, ins, 150, cells=16)
    assert one.proved_steps < 150
    assert got.proved, got.reason
    assert got.runs > 1 and len(got.proved_cells) > 1
    for cell in got.proved_cells[:3]:
        assert reach.reach(g, cell, ins, 150).proved_steps == 150
    assert sum(reach._volume(c) for c in got.proved_cells) == reach._volume(box)


def test_an_unproved_cell_reports_its_proved_parts_and_its_budget(bundled) -> None:
    box = InitialBox(v_host_mps=(Fraction(20), Fraction(30)), time_headway_s=(Fraction(1), Fraction(3)),
                     closing_mps=(Fraction(-3), Fraction(3)))
    g = bmc.trace_step(bundled, Fraction(4, 5), P)
    got = reach.prove(g, box, INPUTS, 250, cells=6)
    assert not got.proved and got.runs == 6
    assert "budget of 6 runs" in (got.reason or "")
    doc = got.to_json()
    assert doc["open_cell_count"] == len(got.open_cells) >= 1


# ---------------------------------------------------------------- the pipeline

def test_the_pipeline_proves_the_issue_cell_by_zonotope_and_repeats_itself(always_brake) -> None:
    box = InitialBox(v_host_mps=(Fraction(25), Fraction(25)), time_headway_s=(Fraction(2), Fraction(2)))
    cfg = BmcConfig(horizon_steps=250, search_candidates=0)
    a = bmc.bmc(always_brake, box, Fraction(4, 5), lead=LeadBounds(Fraction(-6), Fraction(2)), config=cfg)
    b = bmc.bmc(always_brake, box, Fraction(4, 5), lead=LeadBounds(Fraction(-6), Fraction(2)), config=cfg)
    assert a.verdict is ProofVerdict.PROVED and a.method == "zonotope"
    assert a.work == b.work == {"zonotope_runs": 1}
    assert a.to_json()["budget"]["zonotope_runs"] == 32


def test_the_zonotope_can_be_switched_off(always_brake) -> None:
    box = InitialBox(v_host_mps=(Fraction(25), Fraction(25)), time_headway_s=(Fraction(2), Fraction(2)))
    cfg = BmcConfig(horizon_steps=40, search_candidates=0, zonotope_runs=0, paving_budget=0, use_z3=False)
    got = bmc.bmc(always_brake, box, Fraction(4, 5), lead=LeadBounds(Fraction(-6), Fraction(2)), config=cfg)
    assert got.method != "zonotope" and "zonotope_runs" not in got.work


@pytest.mark.parametrize("bad", [3, 257, True, "16"])
def test_a_bad_generator_count_is_refused(bad) -> None:
    with pytest.raises(InputError, match="zonotope_generators"):
        BmcConfig(zonotope_generators=bad)


# ---------------------------------------------------------------- a learned policy in the loop

@pytest.mark.parametrize("cage", [True, False], ids=["caged", "uncaged"])
def test_with_the_policy_in_the_loop_every_successor_stays_in_the_zonotopes(bundled, cage: bool) -> None:
    """shallow_ddpg_sc (seed 0) drives instead of the adversary: from sampled points of
    each step's set, the policy's action (its network on the exact observation) lies in
    the step's action enclosure, and the exact successor under it lies in the next set."""
    from cageverify.analysis.reach import network as N
    from cageverify.analysis.reach.zonotope import PolicyInLoop
    from cageverify.analysis.step_graph import trace_observation
    from cageverify.ops import ExactOps
    from cageverify.sim.lead import LeadParams
    from cageverify.sim.loop import RewardParams, closed_loop, observation
    from cageverify.train.export import load_policy

    class _Exact(ExactOps):
        def posinf(self) -> float:
            return float("inf")

    root = Path(__file__).resolve().parents[1]
    pol = load_policy(root / "training" / "runs" / "shallow_ddpg_sc" / "seed0" / "policy")
    net = N.from_policy(pol)
    loop = PolicyInLoop(net, trace_observation(Fraction(10)))
    mu = Fraction(4, 5)
    g = bmc.trace_step(bundled, mu, P, cage=cage)
    rnd = random.Random(f"policy{cage}")
    dirs = [tuple(1 if i == j else 0 for i in range(4)) for j in range(4)]
    dirs += [tuple(rnd.randint(-3, 3) for _ in range(4)) for _ in range(8)]
    checked = 0
    for cell in CELLS[2:]:
        zs = [initial_zonotope(cell)]
        vals = []
        for _ in range(30):
            z, val = zonotope_step(g, zs[-1], INPUTS, 8, loop)
            zs.append(z)
            vals.append(val)
        for k in range(0, 30, 3):
            for _ in range(3):
                x = _sample(rnd, zs[k])
                if x is None:
                    continue
                obs = observation(_Exact(), *x, Fraction(10))
                act = float(net.evaluate(np.array([[float(o) for o in obs]]))[0])
                box = vals[k][g.inputs[4]]
                assert box.lo - 1e-9 <= act <= box.hi + 1e-9, (k, act, box)
                lead = Fraction(rnd.choice([-6, 2])) if rnd.random() < 1 / 3 else Fraction(rnd.randint(-600, 200), 100)
                one = Fraction(1)
                out = closed_loop(_Exact(), bundled, P, RewardParams(), *x, Fraction(act), lead, one, mu,
                                  one if cage else Fraction(0), lead=LeadParams())
                y = tuple(out[s] for s in ("gap_m", "v_host_mps", "a_host_mps2", "v_lead_mps"))
                assert _inside(zs[k + 1], y, dirs), (k, [float(t) for t in y], zs[k + 1].box)
                checked += 1
    assert checked >= 20

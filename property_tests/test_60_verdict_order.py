"""A closed-loop verdict is a function of its query: not of what ran before in the process.

A pool of distinct BMC queries (specs from files and built in code, one with another's
file hash and name, frictions, vehicle parameters, points and boxes) is decided once
each in a *fresh process* (the reference); Hypothesis then runs them through one
process in random orders, with repeats, and with the graph cache shrunk to 3 entries
so graphs are evicted, freed and traced again all the time. Every answer (verdict,
method, proved steps, counterexample, work spent) must equal the reference.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing as mp
from fractions import Fraction
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cageverify import spec as specmod
from cageverify.analysis import bmc, step_graph
from cageverify.analysis.bmc import BmcConfig, InitialBox, LeadBounds, falsifiers
from cageverify.sim.dynamics import VehicleParams

from .budget import examples


def _toy(name: str, above: int, upto: int, brake: int) -> specmod.CageSpec:
    """A one-segment TH cage (as tests/specs/toy/, written here: bench/mutation.py copies
    only cageverify/ and property_tests/)."""
    return specmod.loads(f'name = "{name}"\n[[cage]]\nname = "TH"\nmetric = "time_headway"\nabove = {above}\n'
                         f'segments = [{{ upto = {upto}, slope = 0, intercept = {brake} }}]\n', name)


POOL_SIZE = 8
#: z3 is off: its determinism across contexts is tested in tests/test_soundness_regressions.py,
#: and a BMC unrolling costs seconds per query (this suite runs in CI)
CFG = BmcConfig(horizon_steps=100, paving_budget=3_000, use_z3=False, search_candidates=64)


def _pool() -> list[tuple[Any, ...]]:
    bundled = specmod.resolve(None)
    never = _toy("toy_never_brake", 0, 1, 0)
    always = _toy("toy_always_brake", 1, 1, 1)
    full = _toy("toy_full_brake_below_10s", 0, 10, 1)
    mixed = dataclasses.replace(always, cages=never.cages)  # always's hash and name, never's cages
    renamed = dataclasses.replace(full, name="other", sha256="0" * 64)  # same cages, other identity
    point = InitialBox.point(gap_m=50, v_host_mps=25, v_lead_mps=25)
    box = InitialBox(v_host_mps=(Fraction(20), Fraction(25)), time_headway_s=(Fraction(3, 2), Fraction(2)),
                     closing_mps=(Fraction(0), Fraction(2)))
    heavy = VehicleParams(mass_kg=Fraction(2500))
    return [
        (never, point, Fraction(4, 5), None), (never, point, Fraction(1, 10), None),
        (mixed, point, Fraction(4, 5), None), (always, point, Fraction(4, 5), None),
        (full, box, Fraction(4, 5), None), (renamed, box, Fraction(4, 5), None),
        (full, box, Fraction(2, 5), heavy), (bundled, point, Fraction(1), heavy),
    ]


def _answer(q: tuple[Any, ...]) -> tuple[Any, ...]:
    spec, box, mu, params = q
    r = bmc.bmc(spec, box, mu, lead=LeadBounds(Fraction(-6), Fraction(2)), params=params, config=CFG)
    return (r.verdict.value, r.method, r.proved_steps, None if r.counterexample is None else r.counterexample.to_json(),
            dict(r.work), r.reproducible)


def _fresh(i: int) -> tuple[Any, ...]:
    return _answer(_pool()[i])


@pytest.fixture(scope="module")
def reference() -> list[tuple[Any, ...]]:
    """Each query's answer in a process of its own (spawned: nothing inherited)."""
    n = len(_pool())
    assert n == POOL_SIZE
    with cf.ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn"), max_tasks_per_child=1) as ex:
        return list(ex.map(_fresh, range(n)))


def test_the_pool_has_every_kind_of_answer(reference: list[tuple[Any, ...]]) -> None:
    """The pool is worth running: it holds proofs, refutations and unknowns (and the mixed
    spec is refuted like the never-braking cage whose cages it has)."""
    verdicts = {r[0] for r in reference}
    assert verdicts == {"proved", "refuted", "unknown"}
    assert reference[2][0] == reference[0][0] == "refuted"


@given(order=st.lists(st.integers(0, POOL_SIZE - 1), min_size=3, max_size=6))
@examples(0.02, minimum=3)
def test_any_order_in_one_process_gives_the_fresh_answers(reference: list[tuple[Any, ...]],
                                                          order: list[int]) -> None:
    pool = _pool()
    saved = step_graph.GRAPH_CACHE_MAX, falsifiers.SIMULATOR_CACHE_MAX
    step_graph.GRAPH_CACHE_MAX = falsifiers.SIMULATOR_CACHE_MAX = 3  # evict, free and re-trace graphs all the time
    try:
        for i in order:
            assert _answer(pool[i]) == reference[i], f"query {i} after {order}"
    finally:
        step_graph.GRAPH_CACHE_MAX, falsifiers.SIMULATOR_CACHE_MAX = saved

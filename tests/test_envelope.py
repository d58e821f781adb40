"""The safety envelope: per-cell BMC over a grid, cached, parallel, rendered.

The grids here are small and use the toy cages of ``tests/specs/toy/`` so that
every cell's answer is known by hand (see tests/test_bmc.py for the derivations):
the never-braking cage collides under full throttle and a braking lead; the
cage that brakes fully below TH = 10 s is proved for the 20-25 m/s, 1.5-2 s box.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from cageverify import spec as specmod
from cageverify.analysis import bmc
from cageverify.analysis.bmc import BmcConfig, BmcInputError
from cageverify.analysis.envelope import (
    EnvelopeGrid,
    EnvelopeResult,
    envelope_digest,
    plot_envelope,
    render_summary,
    run_envelope,
)
from cageverify.errors import InputError
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.policies import ReplayPolicy
from cageverify.sim.rollout import rollout
from tests.conftest import SPECS_DIR

TOY = SPECS_DIR / "toy"
CFG = BmcConfig(horizon_steps=40, z3_rlimit=500_000)


def refuting_grid() -> EnvelopeGrid:
    """4 cells, all colliding for the never-braking cage: 1-2 s headway at 20-25 m/s,
    closing 2 m/s, the lead braking at 6 m/s^2 (or harder, capped at mu g)."""
    return EnvelopeGrid(v_host_mps=(20, 25), time_headway_s=(Fraction(1, 2),), closing_mps=(2,),
                        friction=(Fraction(4, 5),), lead_decel_mps2=(6, 9),
                        half_widths=(Fraction(1), Fraction(1, 10), Fraction(1, 2)))


def proving_grid() -> EnvelopeGrid:
    """One box cell equal to the box of test_full_braking_cage_is_proved_for_a_box."""
    return EnvelopeGrid(v_host_mps=(Fraction(45, 2),), time_headway_s=(Fraction(7, 4),), closing_mps=(1,),
                        friction=(Fraction(4, 5),), lead_decel_mps2=(6,),
                        half_widths=(Fraction(5, 2), Fraction(1, 4), Fraction(1)))


# ------------------------------------------------------------------ the grid


def test_default_grid_is_large_and_tiles() -> None:
    g = EnvelopeGrid()
    assert len(g) >= 500 and len(g.cell_params()) == len(g)
    assert g.cells == "box" and g.half_widths == (Fraction(5, 2), Fraction(1, 4), Fraction(3, 2))
    box = g.box(g.cell_params()[0])  # v 10 +- 2.5, TH 1 +- 0.25, closing -3 +- 1.5
    assert box.v_host_mps == (Fraction(15, 2), Fraction(25, 2))
    assert box.time_headway_s == (Fraction(3, 4), Fraction(5, 4))
    assert box.closing_mps == (Fraction(-9, 2), Fraction(-3, 2))
    point = EnvelopeGrid(cells="point").box(g.cell_params()[0])
    assert point.is_point


@pytest.mark.parametrize("kwargs", [
    {"friction": (0,)}, {"friction": ()}, {"lead_decel_mps2": (-1,)}, {"cells": "cube"},
    {"time_headway_s": (1, 1)}, {"half_widths": (1, 2, 3)},  # TH 1 +- 2 reaches TH <= 0
    {"v_host_mps": ("fast",)},
])
def test_bad_grids_are_input_errors(kwargs: dict) -> None:
    with pytest.raises(BmcInputError) as err:
        EnvelopeGrid(**kwargs)
    assert isinstance(err.value, InputError)


def test_digest_covers_what_the_result_depends_on(never_brake: specmod.CageSpec,
                                                  full_brake: specmod.CageSpec) -> None:
    g, p = refuting_grid(), VehicleParams()
    d = envelope_digest(never_brake, g, CFG, p)
    assert d == envelope_digest(never_brake, refuting_grid(), CFG, VehicleParams())
    assert d != envelope_digest(full_brake, g, CFG, p)
    assert d != envelope_digest(never_brake, g, BmcConfig(horizon_steps=41, z3_rlimit=500_000), p)
    assert d != envelope_digest(never_brake, g, CFG, VehicleParams(mass_kg=Fraction(1600)))
    assert d != envelope_digest(never_brake, EnvelopeGrid(**{**refuting_grid().__dict__, "cells": "point"}), CFG, p)


# ------------------------------------------------------------------ running


def test_refuted_cells_carry_counterexamples_that_replay(never_brake: specmod.CageSpec, tmp_path) -> None:
    calls: list[tuple[int, int]] = []
    res = run_envelope(never_brake, grid=refuting_grid(), config=CFG, out_dir=tmp_path / "out",
                       cache_dir=tmp_path / "cache", progress=lambda d, t: calls.append((d, t)))
    assert res.counts()[ProofVerdict.REFUTED] == 4 and not res.cached
    assert calls[-1] == (4, 4) and [d for d, _ in calls] == sorted(d for d, _ in calls)
    for cell in res.cells:
        assert cell.verdict is ProofVerdict.REFUTED and cell.files is not None
        box = refuting_grid().box({"v_host_mps": cell.v_host_mps, "time_headway_s": cell.time_headway_s,
                                   "closing_mps": cell.closing_mps})
        cex = cell.counterexample
        assert cex is not None
        assert box.contains(Fraction(cex.gap_m), Fraction(cex.v_host_mps), Fraction(cex.v_lead_mps),
                            Fraction(cex.a_host_mps2))  # a state of the cell's box
        scn, actions = bmc.load_counterexample(cell.files)
        rows = rollout(ReplayPolicy(actions), scenarios=[scn], spec=never_brake, cage_enabled=True)
        assert rows[0].collided and rows[0].steps == cell.collision_step
    doc = (tmp_path / "out" / "envelope.json").read_text()
    again = EnvelopeResult.from_json(__import__("json").loads(doc))
    assert [c.verdict for c in again.cells] == [c.verdict for c in res.cells]
    text = render_summary(res)
    assert "4 box cells" in text and "total" in text and "computed in" in text


def test_proved_cell_is_the_whole_box(full_brake: specmod.CageSpec, tmp_path) -> None:
    res = run_envelope(full_brake, grid=proving_grid(), config=CFG, cache_dir=tmp_path / "cache")
    (cell,) = res.cells
    assert cell.verdict is ProofVerdict.PROVED and cell.proved_steps == 40 and cell.counterexample is None


def test_rerun_is_served_from_the_cache(never_brake: specmod.CageSpec, tmp_path) -> None:
    first = run_envelope(never_brake, grid=refuting_grid(), config=CFG, cache_dir=tmp_path / "cache")
    second = run_envelope(never_brake, grid=refuting_grid(), config=CFG, cache_dir=tmp_path / "cache",
                          out_dir=tmp_path / "o2")
    assert second.cached and second.digest == first.digest
    assert [c.to_json() | {"files": None, "seconds": 0} for c in second.cells] == \
        [c.to_json() | {"files": None, "seconds": 0} for c in first.cells]
    assert all((tmp_path / "o2" / "counterexamples" / f"cell{c.index:04d}" / "scenario.toml").is_file()
               for c in second.cells)  # files are written for a cached result too
    other = run_envelope(never_brake, grid=refuting_grid(), config=BmcConfig(horizon_steps=41, z3_rlimit=500_000),
                         cache_dir=tmp_path / "cache")
    assert not other.cached


def test_interrupted_run_resumes(never_brake: specmod.CageSpec, tmp_path) -> None:
    class Stop(Exception):
        pass

    def stop_after_two(done: int, total: int) -> None:
        if done >= 2:
            raise Stop

    with pytest.raises(Stop):
        run_envelope(never_brake, grid=refuting_grid(), config=CFG, cache_dir=tmp_path / "cache",
                     progress=stop_after_two, shard_cells=1)
    calls: list[int] = []
    res = run_envelope(never_brake, grid=refuting_grid(), config=CFG, cache_dir=tmp_path / "cache",
                       progress=lambda d, t: calls.append(d), shard_cells=1)
    assert calls[0] == 2 and calls[-1] == 4  # two cells came from the finished shards
    assert len(res.cells) == 4 and res.counts()[ProofVerdict.REFUTED] == 4


def test_two_jobs_agree_with_one(never_brake: specmod.CageSpec, full_brake: specmod.CageSpec, tmp_path) -> None:
    grid = EnvelopeGrid(v_host_mps=(Fraction(45, 2),), time_headway_s=(Fraction(1, 2), Fraction(7, 4)),
                        closing_mps=(1,), friction=(Fraction(4, 5),), lead_decel_mps2=(6,),
                        half_widths=(Fraction(5, 2), Fraction(1, 4), Fraction(1)))
    for spec in (never_brake, full_brake):
        one = run_envelope(spec, grid=grid, config=CFG, cache_dir=tmp_path / "c1", jobs=1)
        two = run_envelope(spec, grid=grid, config=CFG, cache_dir=tmp_path / "c2", jobs=2)
        assert [c.verdict for c in one.cells] == [c.verdict for c in two.cells]
        assert [c.collision_step for c in one.cells] == [c.collision_step for c in two.cells]


def test_plot_writes_an_image(never_brake: specmod.CageSpec, tmp_path) -> None:
    res = run_envelope(never_brake, grid=refuting_grid(), config=CFG, cache_dir=tmp_path / "cache")
    out = plot_envelope(res, tmp_path / "env.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert np.isfinite(res.seconds)

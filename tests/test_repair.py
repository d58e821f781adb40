"""The least intrusive cage repair (cvxpy LP): exact lower bound, known answers, full proofs.

The repaired cages are checked against the given ones with the test suite's own
reference semantics (``tests/conftest.py``: ``ref_brake``, ``ref_right_limit``),
and the LP's optimum against the closed form of the pointwise smallest feasible
cage computed here independently (a running maximum of the lower bounds).
"""

from __future__ import annotations

import itertools
from fractions import Fraction
from pathlib import Path

import pytest

from cageverify import spec as specmod
from cageverify.analysis import repair as rp
from cageverify.analysis.repair import RepairError, RssRequirement, repair, toml_number
from cageverify.analysis.rss import RssParams, SpeedDomain, cage_vs_rss_sweep, required_time_headway
from cageverify.errors import InputError
from cageverify.prover import prove
from cageverify.prover.engine import DEFAULT_RLIMIT, ProofVerdict
from cageverify.spec import Cage, CageSpec, Segment
from tests.conftest import BROKEN_DIR, ref_brake, ref_right_limit

F = Fraction


def _points(cage: Cage, end: Fraction) -> list[Fraction]:
    """Rationals over [0, end + 1] dense around every breakpoint (and off the knot grid)."""
    pts = {F(k, 37) for k in range(0, int((end + 1) * 37) + 1)}
    for b in cage.bounds:
        pts |= {b, b + F(1, 10**9), b - F(1, 10**9)}
    return sorted(p for p in pts if p >= 0)


def _assert_dominates(new: Cage, old: Cage, end: Fraction) -> None:
    for m in _points(old, end) + _points(new, end):
        assert ref_brake(new, m) >= ref_brake(old, m), (new.name, m)
        assert ref_right_limit(new, m) >= ref_right_limit(old, m), (new.name, m)
    assert ref_brake(new, None) >= ref_brake(old, None)


def _assert_continuous_monotone(cage: Cage) -> None:
    for b in cage.bounds:
        assert ref_brake(cage, b) == ref_right_limit(cage, b), (cage.name, b)
    vals = [ref_brake(cage, m) for m in _points(cage, max(cage.bounds))]
    assert all(x >= y for x, y in itertools.pairwise(vals))
    assert ref_brake(cage, F(0)) == 1 and all(0 <= v <= 1 for v in vals)


def _all_proved(s: CageSpec) -> bool:
    return all(r.verdict is ProofVerdict.PROVED for r in prove(s).results)


# ------------------------------------------------------------ the paper's cages


def test_bundled_repair_known_answer(bundled: CageSpec, tmp_path: Path) -> None:
    out = tmp_path / "repaired.toml"
    res = repair(bundled, out=out)
    th, ttc = res.cages
    # the jump at TH = 1.6 (left 0.2, right 0) becomes a one-step ramp 0.2 -> 0 over
    # (1.6, 1.65]: b = -4 TH + 6.6 there (0.2 at 1.6, 0 at 1.65)
    assert res.spec.cage("TH").segments == (
        Segment(F(1, 2), F(0), F(1)), Segment(F(1), F(-1), F(3, 2)),
        Segment(F(8, 5), F(-1, 2), F(1)), Segment(F(33, 20), F(-4), F(33, 5)))
    assert th.changed and th.max_extra == F(1, 5) and th.max_extra_at == F(8, 5)
    assert th.max_extra_side == "just right of"
    # integrated extra braking: the triangle 0.2 * 0.05 / 2 = 0.005 = 1/200
    assert th.extra_integral == F(1, 200) and th.regions == ((F(8, 5), F(33, 20)),)
    assert th.solver_status == "optimal" and th.solver_objective == pytest.approx(0.005, abs=1e-7)
    # the TTC cage is already continuous and monotone: the least intrusive repair is itself
    assert not ttc.changed and ttc.extra_integral == 0
    assert res.spec.cage("TTC").segments == bundled.cage("TTC").segments
    # written atomically, and what was written is what was proved
    assert out.read_text() == res.toml
    assert specmod.load(out).sha256 == res.spec.sha256
    assert res.proved_in_full
    # decided under z3's work budget, never cut short by the wall-clock guard (it
    # used to say "z3 says unknown (canceled)" under load, with a 30 s timeout)
    assert res.proof is not None and res.proof.reproducible and res.proof.rlimit == DEFAULT_RLIMIT
    assert _all_proved(specmod.load(out))
    # the bundled spec itself is not (TH.continuity): the repair changed the verdict
    assert not _all_proved(bundled)


def test_repaired_cage_dominates_everywhere_including_the_jump(bundled: CageSpec) -> None:
    res = repair(bundled)
    for old in bundled.cages:
        new = res.spec.cage(old.name)
        _assert_dominates(new, old, F(4))
        _assert_continuous_monotone(new)
    # just right of the jump the old cage is 0, the new one ~0.2
    assert ref_brake(bundled.cage("TH"), F(8, 5) + F(1, 10**6)) == 0
    assert ref_brake(res.spec.cage("TH"), F(8, 5) + F(1, 10**6)) == F(1, 5) - 4 * F(1, 10**6)


def _pointwise_minimum(cage: Cage, knots: list[Fraction], floor_min: dict[Fraction, Fraction]) -> list[Fraction]:
    """The smallest non-increasing knot values >= both one-sided limits (and any extra floor),
    with 1 at 0 and `above` at the end: a running maximum from the right."""
    lo = [max(ref_brake(cage, k), ref_right_limit(cage, k), floor_min.get(k, F(0)), F(0)) for k in knots]
    lo[0] = F(1)
    lo[-1] = max(cage.above, F(0))
    for i in range(len(lo) - 2, -1, -1):
        lo[i] = max(lo[i], lo[i + 1])
    return lo


@pytest.mark.parametrize("step", [F(1, 20), F(1, 10), F(1, 7)])
def test_lp_optimum_is_the_pointwise_minimum(bundled: CageSpec, step: Fraction) -> None:
    res = repair(bundled, knot_step=step, verify=False)
    for c in res.cages:
        assert list(c.values) == _pointwise_minimum(bundled.cage(c.name), list(c.knots), {})
        assert all(k in c.knots for k in bundled.cage(c.name).bounds)
        assert all((k / step).denominator == 1 or k in bundled.cage(c.name).bounds for k in c.knots)
    # the ramp runs from 1.6 to the next grid knot k: extra braking 0.2 * (k - 1.6) / 2
    # (one step when 1.6 is on the grid; 12/7 - 8/5 = 4/35 for step 1/7)
    k = (F(8, 5) // step + 1) * step
    assert res.cages[0].extra_integral == F(1, 5) * (k - F(8, 5)) / 2
    assert res.cages[0].regions == ((F(8, 5), k),)


def test_knot_ranges_are_configurable(bundled: CageSpec) -> None:
    from cageverify.spec import Metric

    res = repair(bundled, ranges={Metric.TIME_HEADWAY: 2, Metric.TIME_TO_COLLISION: F(5, 2)}, verify=False)
    th, ttc = res.cages
    assert th.range_end == 2
    assert ttc.range_end == F(51, 20)  # raised to the last bound 2.5 plus one step (0.05)


# ------------------------------------------------------------ RSS


def test_rss_repair_brakes_below_the_rss_headway_and_is_proved(bundled: CageSpec) -> None:
    req = RssRequirement()
    res = repair(bundled, rss=req)
    th = res.cages[0]
    # TH* = max over the paper's frictions of required_time_headway; the stopped lead at
    # 40 m/s governs, worst at mu = 0.4 where a_min_brake is cut to 3.924 m/s^2
    expected = max(required_time_headway(RssParams().at(mu), req.domain) or F(0) for mu in req.frictions)
    assert th.rss_headway_s == expected == required_time_headway(RssParams().at(F(2, 5)), req.domain)
    assert th.rss_knot_s == F(71, 10) and F(7) < expected <= F(71, 10)
    new = res.spec.cage("TH")
    assert ref_brake(new, F(71, 10)) == 0 and ref_brake(new, F(71, 10) - F(1, 10**6)) > 0
    assert all(ref_brake(new, F(k, 100)) >= F(1, 100) for k in range(0, 705))
    _assert_dominates(new, bundled.cage("TH"), F(8))
    _assert_continuous_monotone(new)
    assert res.proved_in_full
    # proved by z3, at every friction, over the requirement's domain ...
    assert [c.verdict for c in res.rss_checks] == [ProofVerdict.PROVED] * len(req.frictions)
    # ... where the paper's cage is refuted
    before = cage_vs_rss_sweep(bundled, req.frictions, req.params, req.domain)
    assert all(c.verdict is ProofVerdict.REFUTED for c in before.checks)
    assert "proved in full" in rp.render(res)


def test_rss_repair_needs_a_moving_host_and_a_th_cage(bundled: CageSpec) -> None:
    with pytest.raises(RepairError, match="v_host_min_mps"):
        repair(bundled, rss=RssRequirement(domain=SpeedDomain()))
    ttc_only = specmod.loads(
        'name = "t"\n[[cage]]\nname = "TTC"\nmetric = "time_to_collision"\nabove = 0\n'
        "segments = [{ upto = 1, slope = 0, intercept = 1 }, { upto = 2, slope = -1, intercept = 2 }]\n")
    with pytest.raises(RepairError, match="time_headway"):
        repair(ttc_only, rss=RssRequirement())


# ------------------------------------------------------------ other specs


def test_clean_spec_is_left_as_it_is(clean: CageSpec) -> None:
    res = repair(clean, verify=False)
    for c in res.cages:
        assert not c.changed and c.extra_integral == 0
        assert res.spec.cage(c.name).segments == clean.cage(c.name).segments  # collinear pieces merged back


@pytest.mark.parametrize("name", ["jump", "jump_up", "rising_slope", "range_negative", "contact_below_one"])
def test_broken_specs_are_repaired_into_fully_proved_ones(name: str) -> None:
    broken = specmod.load(BROKEN_DIR / f"{name}.toml")
    res = repair(broken)
    assert res.proved_in_full, [(r.id, r.verdict) for r in (res.proof.results if res.proof else ())]
    for old in broken.cages:
        new = res.spec.cage(old.name)
        for m in _points(old, F(4)):
            assert ref_brake(new, m) >= ref_brake(old, m)
        _assert_continuous_monotone(new)


def test_a_ttc_cage_braking_on_an_opening_gap_cannot_be_fixed_by_braking_more() -> None:
    broken = specmod.load(BROKEN_DIR / "ttc_brakes_when_opening.toml")
    res = repair(broken)
    assert not res.proved_in_full and res.proof is not None
    bad = [r.id for r in res.proof.results if r.verdict is not ProofVerdict.PROVED]
    assert bad == ["semantics.ttc_opening_gap"]
    assert "semantics.ttc_opening_gap: refuted" in rp.render(res)


@pytest.mark.parametrize(("name", "field"), [("range_above_one", "cage[0].segments"),
                                             ("rising_out_of_range", "cage[0].above")])
def test_brakes_above_one_cannot_be_dominated(name: str, field: str) -> None:
    with pytest.raises(RepairError) as info:
        repair(specmod.load(BROKEN_DIR / f"{name}.toml"))
    assert isinstance(info.value, InputError) and info.value.field == field
    assert "\n" not in str(info.value) and f"{name}.toml" in str(info.value)


def test_smoothness_term_keeps_every_guarantee(bundled: CageSpec) -> None:
    res = repair(bundled, smoothness=1e-3, knot_step=F(1, 10))
    assert res.proved_in_full
    plain = repair(bundled, knot_step=F(1, 10), verify=False)
    for old in bundled.cages:
        new = res.spec.cage(old.name)
        _assert_dominates(new, old, F(4))
        _assert_continuous_monotone(new)
    # smoother, never less braking than the least intrusive cage
    assert res.cages[0].extra_integral >= plain.cages[0].extra_integral


@pytest.mark.parametrize("kwargs", [{"knot_step": 0}, {"knot_step": "abc"}, {"solver": "NOPE"},
                                    {"smoothness": -1.0}, {"digits": 0}])
def test_bad_options(bundled: CageSpec, kwargs: dict[str, object]) -> None:
    with pytest.raises(RepairError):
        repair(bundled, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(("x", "text"), [(F(1, 5), "0.2"), (F(-33, 5), "-6.6"), (F(3), "3"), (F(-1), "-1"),
                                         (F(1, 3), '"1/3"'), (F(1, 10**6), "0.000001"), (F(-1, 8), "-0.125"),
                                         (F(157, 25), "6.28")])
def test_toml_number_is_exact(x: Fraction, text: str) -> None:
    assert toml_number(x) == text
    parsed = specmod.loads(f'name = "n"\n[[cage]]\nname = "c"\nmetric = "time_headway"\nabove = 0\n'
                           f"segments = [{{ upto = 1, slope = 0, intercept = {text} }}]\n")
    assert parsed.cages[0].segments[0].intercept == x

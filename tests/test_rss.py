"""RSS safe distance (known answers worked out by hand) and the cage-vs-RSS query.

Oracle: :func:`d_rss_by_hand` below re-types RSS Definition 1 (Shalev-Shwartz
et al. 2017) from the paper, independently of cageverify's ops-based code, and
the cage brakes of a counterexample are recomputed with the test suite's own
reference semantics (``tests/conftest.py``), not with cageverify's rules.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest

from cageverify import spec as specmod
from cageverify.analysis import rss
from cageverify.analysis.rss import (
    MinBrake,
    RssAccelerations,
    RssInputError,
    RssParams,
    SpeedDomain,
    cage_vs_rss,
    cage_vs_rss_sweep,
    required_time_headway,
    rss_distance,
    rss_distance_float,
)
from cageverify.errors import InputError
from cageverify.prover.engine import ProofVerdict
from tests.conftest import cage_toml, ref_cage_brakes, spec_toml

F = Fraction

#: the brief's example: rho 0.5 s, a_max_accel 2, a_min_brake 4, a_max_brake 8 [m/s^2]
EXAMPLE = RssAccelerations(F(1, 2), F(2), F(4), F(8))
#: ad-rss-lib's suggested values (doc/ad_rss/Appendix-ParameterDiscussion.md)
AD_RSS = RssAccelerations(F(1), F(7, 2), F(4), F(8))


def d_rss_by_hand(v_r: Fraction, v_f: Fraction, rho: Fraction, a: Fraction, b_min: Fraction,
                  b_max: Fraction) -> Fraction:
    """RSS Def. 1, typed from the paper: [v_r rho + a rho^2/2 + (v_r + rho a)^2/(2 b_min) - v_f^2/(2 b_max)]_+."""
    d = v_r * rho + a * rho**2 / 2 + (v_r + rho * a) ** 2 / (2 * b_min) - v_f**2 / (2 * b_max)
    return max(d, F(0))


# ------------------------------------------------------------ known answers


def test_both_at_20_mps_brief_example() -> None:
    # response:  v_r rho + a rho^2 / 2  = 20 * 0.5 + 2 * 0.25 / 2  = 10 + 0.25 = 10.25
    # rear stop: (v_r + rho a)^2 / (2 b_min) = (20 + 1)^2 / 8 = 441 / 8 = 55.125
    # front:     v_f^2 / (2 b_max) = 400 / 16 = 25
    # d = 10.25 + 55.125 - 25 = 40.375 = 323/8 m
    assert rss_distance(20, 20, EXAMPLE) == F(323, 8)


def test_both_stopped_brief_example() -> None:
    # 0 + 2 * 0.25 / 2 + (0 + 1)^2 / 8 - 0 = 0.25 + 0.125 = 0.375 = 3/8 m: RSS lets the stopped
    # rear car accelerate for rho before braking, so even two stopped cars need 3/8 m
    assert rss_distance(0, 0, EXAMPLE) == F(3, 8)


def test_front_much_faster_clamps_to_zero() -> None:
    # v_r = 10, v_f = 30: 5 + 0.25 + 11^2 / 8 - 900 / 16 = 5.25 + 15.125 - 56.25 = -35.875 -> [.]_+ = 0
    assert rss_distance(10, 30, EXAMPLE) == 0


def test_ad_rss_lib_defaults_at_10_mps() -> None:
    # rho 1, a 3.5, b_min 4, b_max 8, both at 10 m/s:
    # 10 * 1 + 3.5 / 2 = 11.75;  (10 + 3.5)^2 / 8 = 182.25 / 8 = 22.78125;  100 / 16 = 6.25
    # d = 11.75 + 22.78125 - 6.25 = 28.28125 = 905/32 m
    assert rss_distance(10, 10, AD_RSS) == F(905, 32)


def test_exact_matches_hand_formula_and_float_on_a_grid() -> None:
    speeds = [F(k, 2) for k in range(0, 81, 7)]
    vr, vf = np.meshgrid([float(v) for v in speeds], [float(v) for v in speeds], indexing="ij")
    floats = rss_distance_float(vr, vf, AD_RSS)
    for i, a in enumerate(speeds):
        for j, b in enumerate(speeds):
            exact = rss_distance(a, b, AD_RSS)
            assert exact == d_rss_by_hand(a, b, F(1), F(7, 2), F(4), F(8))
            assert floats[i, j] == pytest.approx(float(exact), rel=1e-12, abs=1e-12)


def test_floats_are_taken_exactly() -> None:
    # 0.1 as a float is not 1/10: the exact distance is that of the binary value
    assert rss_distance(0.1, 0, EXAMPLE) == d_rss_by_hand(F(0.1), F(0), F(1, 2), F(2), F(4), F(8))
    assert rss_distance(0.1, 0, EXAMPLE) != rss_distance(F(1, 10), 0, EXAMPLE)


# ------------------------------------------------------------ friction


def test_fixed_min_brake_is_cut_to_the_friction_limit() -> None:
    p = RssParams()
    # mu = 0.5: mu g = 0.5 * 9.81 = 4.905 >= 4, so a_min_brake stays 4; a_max_brake = 4.905
    acc = p.at(F(1, 2))
    assert (acc.min_brake_mps2, acc.max_brake_mps2) == (F(4), F("4.905"))
    # mu = 0.4: mu g = 3.924 < 4: the road cannot give 4 m/s^2, both are 3.924
    acc = p.at(F(2, 5))
    assert (acc.min_brake_mps2, acc.max_brake_mps2) == (F("3.924"), F("3.924"))
    assert (acc.response_time_s, acc.max_accel_mps2) == (F(1), F(7, 2))


def test_friction_fraction_model() -> None:
    p = RssParams(min_brake=MinBrake.FRICTION_FRACTION, min_brake_fraction=F(1, 2))
    # mu = 0.8: mu g = 7.848; a_min = 0.5 * 7.848 = 3.924
    acc = p.at(F(4, 5))
    assert (acc.min_brake_mps2, acc.max_brake_mps2) == (F("3.924"), F("7.848"))
    assert RssParams(min_brake="friction_fraction").min_brake is MinBrake.FRICTION_FRACTION  # type: ignore[arg-type]


def test_friction_cuts_both_ways() -> None:
    p = RssParams()
    # both at 20 m/s, rho 1, a 3.5, a_min 4: 20 + 1.75 + 23.5^2 / 8 = 90.78125, minus the lead's
    # stop 400 / (2 mu g): mu = 1/2 -> 400 / 9.81 = 40.77.. ; mu = 1 -> 400 / 19.62 = 20.38..
    # so the lead braking harder on a grippy road makes RSS ask for MORE distance
    assert rss_distance(20, 20, p.at(F(1, 2))) == F("90.78125") - F(400) / F("9.81")
    assert rss_distance(20, 20, p.at(F(1))) == F("90.78125") - F(400) / F("19.62")
    assert rss_distance(20, 20, p.at(F(1))) > rss_distance(20, 20, p.at(F(1, 2)))
    # a stopped lead: only the host's braking matters; at mu = 0.4 it is cut to 3.924 < 4
    assert rss_distance(20, 0, p.at(F(2, 5))) > rss_distance(20, 0, p.at(F(1, 2))) == \
        rss_distance(20, 0, p.at(F(1)))


# ------------------------------------------------------------ bad input


@pytest.mark.parametrize("call", [
    lambda: rss_distance(-1, 0, EXAMPLE),
    lambda: rss_distance(0, float("nan"), EXAMPLE),
    lambda: rss_distance("fast", 0, EXAMPLE),
    lambda: rss_distance_float([1.0, -2.0], 0.0, EXAMPLE),
    lambda: RssParams().at(0),
    lambda: RssParams().at(F(3, 2)),
    lambda: RssParams().at(float("inf")),
    lambda: RssParams(response_time_s=F(-1)),
    lambda: RssParams(min_brake_fraction=F(3, 2)),
    lambda: RssParams(min_brake="sometimes"),  # type: ignore[arg-type]
    lambda: RssAccelerations(F(1), F(1), F(0), F(8)),
    lambda: SpeedDomain(v_host_min_mps=F(-1)),
    lambda: SpeedDomain(v_lead_min_mps=F(30), v_lead_max_mps=F(20)),
    lambda: cage_vs_rss_sweep(specmod.resolve(None), frictions=[]),
])
def test_bad_input_is_one_line_input_error(call) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(RssInputError) as info:
        call()
    assert isinstance(info.value, InputError)
    assert "\n" not in str(info.value) and str(info.value)


# ------------------------------------------------------------ required headway


def test_required_time_headway_by_hand() -> None:
    # EXAMPLE (rho 0.5, a 2, b 4, B 8), host in [10, 30], lead at 20 m/s:
    # C = a rho^2/2 + a^2 rho^2/(2b) - v_f^2/(2B) = 0.25 + 0.125 - 25 = -24.625
    # f(v) = v/(2b) + rho + a rho/b + C/v = v/8 + 0.75 - 24.625/v
    # f(10) = 1.25 + 0.75 - 2.4625 = -0.4625,  f(30) = 3.75 + 0.75 - 24.625/30 = 4.5 - 197/240 = 883/240
    dom = SpeedDomain(F(10), F(30), F(20), F(20))
    th = required_time_headway(EXAMPLE, dom)
    assert th == F(883, 240)
    # brute force: no grid state needs more, and the worst grid state needs exactly that
    worst = max(d_rss_by_hand(F(v), F(20), F(1, 2), F(2), F(4), F(8)) / F(v) for v in range(10, 31))
    assert worst == th


def test_required_time_headway_is_worst_over_lead_and_host_speeds() -> None:
    dom = SpeedDomain(F(1), F(40), F(0), F(40))
    th = required_time_headway(AD_RSS, dom)
    assert th is not None
    grid = [F(k, 4) for k in range(4, 161, 3)] + [F(40)]
    ratios = [d_rss_by_hand(v, w, F(1), F(7, 2), F(4), F(8)) / v for v in grid for w in (F(0), F(10), F(40))]
    assert max(ratios) <= th
    # the worst case is the stopped lead at the top host speed: f(40) with C = 1.75 + 12.25 / 8 = 3.28125
    # = 40/8 + 1 + 3.5/4 + 3.28125/40 = 5 + 1 + 0.875 + 0.08203125 = 6.95703125 = 1781/256
    assert th == F(1781, 256) == d_rss_by_hand(F(40), F(0), F(1), F(7, 2), F(4), F(8)) / 40


def test_no_headway_suffices_when_the_host_may_be_stopped() -> None:
    # at v_host = 0, TH = +inf but d_RSS(0, 0) = 3/8 m > 0 (EXAMPLE): no TH threshold helps
    assert required_time_headway(EXAMPLE, SpeedDomain()) is None
    # unless the slowest lead is fast enough that d_RSS(0, v_f) <= 0: C = 0.375 - 100/16 < 0
    th = required_time_headway(EXAMPLE, SpeedDomain(F(0), F(30), F(10), F(40)))
    assert th is not None and th > 0


# ------------------------------------------------------------ cage vs RSS


def _replay_by_hand(spec: specmod.CageSpec, cex: dict[str, object], acc: RssAccelerations) -> None:
    g, v, w = (cex[k] for k in ("gap_m", "v_host_mps", "v_lead_mps"))
    assert isinstance(g, Fraction) and isinstance(v, Fraction) and isinstance(w, Fraction)
    assert g > 0 and 0 <= v <= 40 and 0 <= w <= 40
    assert all(b <= 0 for b in ref_cage_brakes(spec, g, v, w).values())  # no cage brakes there
    d = d_rss_by_hand(v, w, acc.response_time_s, acc.max_accel_mps2, acc.min_brake_mps2, acc.max_brake_mps2)
    assert g < d and cex["d_rss_m"] == d  # and yet the gap is closer than RSS allows


def test_paper_cage_is_refuted_at_every_friction(bundled: specmod.CageSpec) -> None:
    sweep = cage_vs_rss_sweep(bundled)
    assert [c.friction for c in sweep.checks] == list(rss.PAPER_FRICTIONS)
    for c in sweep.checks:
        assert c.verdict is ProofVerdict.REFUTED, c.result
        assert c.counterexample is not None
        _replay_by_hand(bundled, c.counterexample, c.accelerations)
    assert sweep.exit_code == 1
    text = rss.render(sweep)
    assert text.count("refuted") == len(rss.PAPER_FRICTIONS)


def test_paper_cage_is_refuted_for_moving_hosts_too(bundled: specmod.CageSpec) -> None:
    dom = SpeedDomain(v_host_min_mps=F(1))
    for mu in (F(2, 5), F(1)):
        c = cage_vs_rss(bundled, mu, domain=dom)
        assert c.verdict is ProofVerdict.REFUTED
        assert c.counterexample is not None
        cex = c.counterexample
        assert isinstance(cex["v_host_mps"], Fraction) and cex["v_host_mps"] >= 1
        _replay_by_hand(bundled, cex, c.accelerations)
        # the TH cage lets go at 1.6 s, far below what RSS needs over this domain
        assert c.required_time_headway_s is not None and c.required_time_headway_s > F(8, 5)


def _ramp_th_spec(release_s: Fraction) -> specmod.CageSpec:
    """One TH cage: brake 1 at TH = 0 falling linearly to 0 at ``release_s``, 0 beyond."""
    seg = (f'{{ upto = "{release_s.numerator}/{release_s.denominator}", '
           f'slope = "{-1 / release_s}", intercept = 1 }}')
    return specmod.loads(spec_toml([cage_toml(segments=[seg])], name='"ramp"'))


def test_proved_exactly_at_the_derived_headway_and_refuted_just_below() -> None:
    p, dom = RssParams(), SpeedDomain(v_host_min_mps=F(1))
    for mu in (F(2, 5), F(7, 10)):
        th = required_time_headway(p.at(mu), dom)
        assert th is not None
        proved = cage_vs_rss(_ramp_th_spec(th), mu, p, dom)
        assert proved.verdict is ProofVerdict.PROVED, proved.result
        below = _ramp_th_spec(th - F(1, 100))
        refuted = cage_vs_rss(below, mu, p, dom)
        assert refuted.verdict is ProofVerdict.REFUTED
        assert refuted.counterexample is not None
        g, v, w = (refuted.counterexample[k] for k in ("gap_m", "v_host_mps", "v_lead_mps"))
        assert isinstance(g, Fraction) and isinstance(v, Fraction) and isinstance(w, Fraction)
        assert ref_cage_brakes(below, g, v, w)["TH"] <= 0
        acc = p.at(mu)
        assert g < d_rss_by_hand(v, w, acc.response_time_s, acc.max_accel_mps2, acc.min_brake_mps2,
                                 acc.max_brake_mps2)


def test_a_cage_that_always_brakes_is_vacuous_not_proved() -> None:
    # brake 1 everywhere, also past the bound: "no cage brakes" never holds, so the
    # claim would be proved of nothing: the engine's vacuity check says UNKNOWN
    always = specmod.loads(spec_toml([cage_toml(above="1", segments=["{ upto = 1, slope = 0, intercept = 1 }"])]))
    c = cage_vs_rss(always, F(1))
    assert c.verdict is ProofVerdict.UNKNOWN
    assert c.result.reason is not None and "vacuous" in c.result.reason


def test_to_json_is_exact_text(bundled: specmod.CageSpec) -> None:
    out = cage_vs_rss_sweep(bundled, frictions=[F(1, 2)]).to_json()
    check = out["checks"][0]
    assert check["verdict"] == "refuted" and check["friction"] == "1/2"
    assert all(isinstance(v, str) for v in check["counterexample"].values())
    assert Fraction(check["counterexample"]["d_rss_m"]) > Fraction(check["counterexample"]["gap_m"])


def test_rss_budget_is_work_and_in_the_json(bundled: specmod.CageSpec) -> None:
    """The cage-vs-RSS query runs under z3's work budget: a tiny one is unknown by
    that budget, the same on any machine (reproducible); the JSON names the budget."""
    out = cage_vs_rss_sweep(bundled, frictions=[F(1, 2)], rlimit=30).to_json()
    assert out["budget"] == {"rlimit": 30} and out["reproducible"] is True
    check = out["checks"][0]
    assert check["verdict"] == "unknown" and "work budget" in check["reason"] and check["reproducible"]
    full = cage_vs_rss_sweep(bundled, frictions=[F(1, 2)]).checks[0].result
    assert full.verdict is ProofVerdict.REFUTED and full.reproducible and full.rlimit_count

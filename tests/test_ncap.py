"""Euro NCAP CCR cases: the protocol's published parameters, the scenario files, and runs.

Known answers come from the Euro NCAP Test Protocol - AEB Car-to-Car systems
v4.3.1 (``cageverify/scenarios/ncap/README.md`` cites the sections), and the
expected initial states and impacts are computed here by hand.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from cageverify.campaign import ncap
from cageverify.campaign.ncap import CaseKind, EndOfTest, Grid, NcapCase, NcapError, NcapResult
from cageverify.errors import InputError
from cageverify.sim import scenario as scenmod
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.policies import IDMPolicy
from cageverify.sim.rollout import EpisodeSummary

KMH = 1 / 3.6  # [m/s] per km/h
DT = 0.04  # [s] 25 Hz


def by_name() -> dict[str, NcapCase]:
    return {c.name: c for c in ncap.cases()}


def zero_policy(obs: np.ndarray) -> np.ndarray:
    """Never brakes, never accelerates: the car coasts."""
    return np.zeros(np.asarray(obs).reshape(-1, 4).shape[0])


def cruise_policy(obs: np.ndarray) -> np.ndarray:
    """Holds its speed and never brakes: gas = resistance / tractive limit, the
    inverse of (1) and (3) in cageverify/sim/dynamics.py, worked out here."""
    p = VehicleParams()
    g = float(p.gravity_mps2)
    v = np.asarray(obs, dtype=np.float64).reshape(-1, 4)[:, 0]
    k_aero = 0.5 * 1.225 * 0.30 * 2.2 / 1500.0  # [1/m] 0.5 rho Cd A / m
    resist = k_aero * v * v + 0.012 * g * (v > 0)  # [m/s^2] drag + rolling
    drive_max = np.minimum(np.minimum(6000.0 / 1500.0, 110000.0 / 1500.0 / np.maximum(v, 1.0)), 0.9 * g)
    return np.clip(resist / drive_max, 0.0, 1.0)


# ---------------------------------------------------------------- the protocol's parameters


def test_ccrb_cases_are_the_published_four() -> None:
    # 8.2.2.3: VUT and GVT at 50 km/h, headway 12 or 40 m, GVT at -2 or -6 m/s^2
    ccrb = [c for c in ncap.cases() if c.kind is CaseKind.CCRB]
    assert sorted((c.gap_m, c.target_decel_mps2) for c in ccrb) == [
        (12.0, -6.0), (12.0, -2.0), (40.0, -6.0), (40.0, -2.0)]
    for c in ccrb:
        assert (c.v_vut_kmh, c.v_target_kmh, c.friction) == (50.0, 50.0, 0.9)
        s = ncap.to_scenario(c)
        assert s.v_host_mps == pytest.approx(13.8889, abs=1e-4) == s.v_lead_mps
        assert s.gap_m == c.gap_m
        # T0 = T_GVT_deceleration_start - 1 s: the GVT holds 50 km/h for 1 s, then brakes
        assert s.profile == "acceleration"
        assert s.times_s == (0.0, 1.0)
        assert s.values == (0.0, c.target_decel_mps2)


def test_ccrs_and_ccrm_speeds_are_the_published_grids() -> None:
    cases = ncap.cases()
    ccrs = [c for c in cases if c.kind is CaseKind.CCRS]
    ccrm = [c for c in cases if c.kind is CaseKind.CCRM]
    # 8.2.2.1: 5 km/h steps, 10-50 km/h AEB and 55-80 km/h FCW (AEB and FCW combined), 10-80 AEB only
    assert [c.v_vut_kmh for c in ccrs] == [10, 15, 20, 25, 30, 35, 40, 45, 50, 55, 60, 65, 70, 75, 80]
    assert all(c.v_target_kmh == 0 for c in ccrs)
    assert [c.v_vut_kmh for c in ccrs if c.grid is Grid.AEB] == [10, 15, 20, 25, 30, 35, 40, 45, 50]
    # 8.2.2.2: 30-80 km/h in 5 km/h steps behind a GVT at 20 km/h
    assert [c.v_vut_kmh for c in ccrm] == [30, 35, 40, 45, 50, 55, 60, 65, 70, 75, 80]
    assert all(c.v_target_kmh == 20 and c.grid is Grid.AEB for c in ccrm)
    assert len(cases) == 15 + 11 + 4
    assert len({c.name for c in cases}) == len(cases)
    # 7.1.1: dry, PBC >= 0.9
    assert {c.friction for c in cases} == {0.9}
    assert ncap.PROTOCOL["version"] == "4.3.1"


def test_initial_states_by_hand() -> None:
    cases = by_name()
    # CCRs at 50 km/h, T0 at TTC 4 s: gap = 4 s x 13.889 m/s = 55.556 m
    s = ncap.to_scenario(cases["CCRs_50kmh"])
    assert s.v_host_mps == pytest.approx(13.888889, abs=1e-6)
    assert s.v_lead_mps == 0.0
    assert s.gap_m == pytest.approx(4 * 13.888889, abs=1e-5)
    assert s.gap_m == pytest.approx(55.5556, abs=1e-4)
    assert s.a_host_mps2 == 0.0
    # CCRm at 30 km/h behind 20 km/h: closing 10 km/h = 2.778 m/s, gap = 11.111 m
    s = ncap.to_scenario(cases["CCRm_30kmh"])
    assert (s.v_host_mps, s.v_lead_mps) == (pytest.approx(8.333333, abs=1e-6), pytest.approx(5.555556, abs=1e-6))
    assert s.gap_m == pytest.approx(11.1111, abs=1e-4)
    # every CCRs/CCRm case starts at TTC = gap / closing speed = 4 s
    for c in cases.values():
        if c.kind is not CaseKind.CCRB:
            s = ncap.to_scenario(c)
            assert s.gap_m / (s.v_host_mps - s.v_lead_mps) == pytest.approx(4.0, rel=1e-12)


def test_window_lets_the_host_stop_after_the_target_settles() -> None:
    cases = by_name()
    # CCRb -2 m/s^2: the GVT stops 1 + 13.889 / 2 = 7.94 s after T0; a host braking at
    # 1 m/s^2 from 13.889 m/s needs 13.89 s more: ceil(21.83) + 10 s margin = 32 s
    assert cases["CCRb_12m_-2mps2"].duration_s == 32.0
    # CCRs 80 km/h: ceil(22.22 / 1) + 10 = 33 s
    assert cases["CCRs_80kmh"].duration_s == 33.0


# ---------------------------------------------------------------- the bundled files


def test_bundled_files_are_generate_output_byte_for_byte(tmp_path: object) -> None:
    out = ncap.generate(tmp_path)  # type: ignore[arg-type]
    bundled = sorted(ncap.bundled_dir().glob("*.toml"))
    assert [p.name for p in bundled] == sorted(p.name for p in out)
    for p in out:
        assert (ncap.bundled_dir() / p.name).read_bytes() == p.read_bytes(), p.name


def test_bundled_files_load_as_their_scenarios() -> None:
    for case in ncap.cases():
        path = ncap.bundled_dir() / f"{case.name}.toml"
        loaded = scenmod.load(path)
        assert loaded == dataclasses.replace(ncap.to_scenario(case), source=str(path))


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(("changes", "field"), [
    ({"gap_m": 0.0}, "gap_m"),
    ({"friction": 1.5}, "friction"),
    ({"v_vut_kmh": math.nan}, "v_vut_kmh"),
    ({"target_decel_mps2": -2.0}, "target_decel_mps2"),  # a CCRs target does not brake
    ({"v_target_kmh": 10.0}, "v_target_kmh"),  # nor move
    ({"name": "a b"}, "name"),
])
def test_bad_case_is_an_input_error(changes: dict[str, object], field: str) -> None:
    with pytest.raises(InputError) as err:
        dataclasses.replace(by_name()["CCRs_30kmh"], **changes)  # type: ignore[arg-type]
    assert isinstance(err.value, NcapError)
    assert err.value.field == field


def test_ccrb_needs_a_braking_target() -> None:
    with pytest.raises(NcapError):
        ncap.ccrb(12.0, 0.0)


def test_run_refuses_empty_and_duplicate_cases() -> None:
    with pytest.raises(NcapError):
        ncap.run(zero_policy, cage_enabled=False, cases=[])
    c = by_name()["CCRs_10kmh"]
    with pytest.raises(NcapError, match="twice"):
        ncap.run(zero_policy, cage_enabled=False, cases=[c, c])


# ---------------------------------------------------------------- runs


def test_never_braking_host_hits_at_its_test_speed() -> None:
    ccrs = [c for c in ncap.cases() if c.kind is CaseKind.CCRS]
    for r in ncap.run(cruise_policy, cage_enabled=False, cases=ccrs):
        v = r.case.v_vut_mps
        assert r.impact and r.end is EndOfTest.CONTACT, r.case.name
        # at constant speed the gap 4 s x v closes at t = 4 s, at the full test speed
        assert r.impact_speed_mps == pytest.approx(v, abs=0.02), r.case.name
        assert r.impact_speed_kmh == pytest.approx(r.case.v_vut_kmh, abs=0.07)
        assert r.vut_impact_speed_mps == pytest.approx(r.impact_speed_mps, abs=1e-12)  # stationary GVT
        assert r.end_time_s == pytest.approx(4.0, abs=DT + 1e-9)
        assert (r.min_gap_m, r.min_th_s, r.min_ttc_s) == (0.0, 0.0, 0.0)


def test_coasting_host_hits_ccrs_between_hand_bounds() -> None:
    # coasting from v0 the deceleration c_rr g + k v^2 (eq. (3)) is at most its value at v0;
    # it builds up through the 0.2 s actuator lag, and contact comes after 4 s to 4.5 s, so
    # v0 - 4.5 s x (c_rr g + k v0^2) < v_impact < v0 - (4 - 0.2) s x (c_rr g + k (0.9 v0)^2)
    p = VehicleParams()
    k, rr = float(p.aero_coefficient_per_m), 0.012 * 9.81
    for r in ncap.run(zero_policy, cage_enabled=False, cases=[by_name()["CCRs_50kmh"]]):
        v0 = 50 * KMH
        lo = v0 - 4.5 * (rr + k * v0 * v0)
        assert r.impact
        assert lo < r.impact_speed_mps < v0 - 3.8 * (rr + k * (0.9 * v0) ** 2)
        assert 4.0 < r.end_time_s < 4.5


def test_idm_results_are_finite() -> None:
    for flag in (False, True):
        results = ncap.run(IDMPolicy(), cage_enabled=flag)
        assert len(results) == 30
        for r in results:
            assert r.cage_enabled is flag
            values = (r.impact_speed_mps, r.vut_impact_speed_mps, r.min_th_s, r.min_ttc_s, r.min_gap_m,
                      r.end_time_s)
            assert all(math.isfinite(x) for x in values), r
            assert r.end is not EndOfTest.UNRESOLVED, r.case.name


def test_cage_never_raises_the_impact_speed_of_a_coasting_host() -> None:
    off = {r.case.name: r for r in ncap.run(zero_policy, cage_enabled=False)}
    on = {r.case.name: r for r in ncap.run(zero_policy, cage_enabled=True)}
    assert sum(r.impact for r in off.values()) >= 15  # every CCRs case at least: not vacuous
    for name, r_on in on.items():
        assert r_on.impact_speed_mps <= off[name].impact_speed_mps + 1e-9, name
    assert any(r.interventions > 0 for r in on.values())
    assert all(r.interventions == 0 for r in off.values())


# ---------------------------------------------------------------- the end of a test


def summary(collided: bool, impact_speed_mps: float = 0.0) -> EpisodeSummary:
    return EpisodeSummary(index=0, seed=None, scenario="x", steps=0, collided=collided, episode_return=0.0,
                          interventions=0, trace=None, impact_speed_mps=impact_speed_mps)


def columns(v: list[float], v_lead: list[float], gap: list[float], collision_at: int | None
            ) -> dict[str, np.ndarray]:
    n = len(v)
    va, vl, g = np.array(v), np.array(v_lead), np.array(gap)
    with np.errstate(divide="ignore"):
        th = np.where(va > 0, g / va, np.inf)
        ttc = np.where(va > vl, g / (va - vl), np.inf)
    col = np.zeros(n, dtype=bool)
    if collision_at is not None:
        col[collision_at] = True
    return {"t_s": np.arange(n) * DT, "gap_m": g, "v_host_mps": va, "v_lead_mps": vl, "th_s": th,
            "ttc_s": ttc, "intervened": np.zeros(n, dtype=bool), "collision": col}


def test_a_contact_after_the_host_stopped_is_not_an_ncap_impact() -> None:
    case = by_name()["CCRs_10kmh"]
    # stops at row 2 (gap 1.0 m), then creeps into the target during step 4
    cols = columns([2.0, 1.0, 0.0, 0.02, 0.02], [0.0] * 5, [3.0, 1.5, 1.0, 1.0, 0.01], collision_at=4)
    r = ncap._assess(case, False, cols, summary(True, 0.02), final_v_host_mps=0.02, dt_s=DT)
    assert not r.impact and r.impact_speed_mps == 0.0
    assert r.end is EndOfTest.STOPPED and r.end_time_s == pytest.approx(2 * DT)
    assert r.contact_after_end and r.contact_after_end_speed_kmh == pytest.approx(0.072)
    assert r.min_gap_m == 1.0  # over the test only: rows 0..2
    assert r.min_th_s == pytest.approx(1.5)


def test_slower_than_a_braking_ccrb_target_does_not_end_the_test() -> None:
    case = by_name()["CCRb_12m_-6mps2"]
    # the host is slower than the (still braking) GVT from row 1, then hits it during step 3
    cols = columns([13.0, 12.0, 11.0, 10.0], [12.5, 12.5, 11.5, 9.0], [12.0, 11.0, 5.0, 0.5], collision_at=3)
    r = ncap._assess(case, True, cols, summary(True, 1.5), final_v_host_mps=9.5, dt_s=DT)
    assert r.impact and r.end is EndOfTest.CONTACT
    assert r.impact_speed_mps == 1.5 and r.vut_impact_speed_kmh == pytest.approx(34.2)
    # the same speeds behind a CCRm target (constant speed) end the test at row 1
    r = ncap._assess(by_name()["CCRm_50kmh"], True, cols, summary(True, 1.5), final_v_host_mps=9.5, dt_s=DT)
    assert not r.impact and r.end is EndOfTest.SLOWER and r.contact_after_end


def test_an_open_case_is_unresolved() -> None:
    cols = columns([5.0] * 4, [5.0 - 1.0] * 4, [10.0, 9.96, 9.92, 9.88], collision_at=None)
    r = ncap._assess(by_name()["CCRm_30kmh"], False, cols, summary(False), final_v_host_mps=5.0, dt_s=DT)
    assert r.end is EndOfTest.UNRESOLVED and not r.impact and not r.contact_after_end
    assert r.min_ttc_s == pytest.approx(9.88)


# ---------------------------------------------------------------- reporting


def result(name: str, cage: bool, impact_kmh: float = 0.0, after: bool = False) -> NcapResult:
    return NcapResult(case=by_name()[name], cage_enabled=cage, impact=impact_kmh > 0,
                      impact_speed_mps=impact_kmh * KMH, vut_impact_speed_mps=impact_kmh * KMH,
                      min_th_s=0.0 if impact_kmh else 1.25, min_ttc_s=0.0 if impact_kmh else math.inf,
                      min_gap_m=0.0 if impact_kmh else 3.5,
                      end=EndOfTest.CONTACT if impact_kmh else EndOfTest.STOPPED, end_time_s=4.0,
                      interventions=0, contact_after_end=after, contact_after_end_speed_mps=0.1 if after else 0.0)


def test_markdown_puts_cage_off_beside_cage_on() -> None:
    results = {"mine": {False: [result("CCRs_50kmh", False, 42.0), result("CCRs_10kmh", False)],
                        True: [result("CCRs_50kmh", True, after=True), result("CCRs_10kmh", True)]}}
    md = ncap.render_markdown(results)
    assert "### mine" in md
    assert "| case | cage off: impact | min TH | min TTC | min gap | cage on: impact |" in md
    assert "| CCRs_50kmh | **42.0** | 0.00 | 0.00 | 0.00 | none †0.4 | 1.25 | inf | 3.50 |" in md
    assert "| CCRs_10kmh | none | 1.25 | inf | 3.50 | none | 1.25 | inf | 3.50 |" in md
    assert "cage off: 1/2 impacts" in md and "cage on: 0/2 impacts, 1 contacts after the end" in md


def test_results_under_the_wrong_cage_key_are_refused() -> None:
    with pytest.raises(NcapError):
        ncap.render_markdown({"mine": {True: [result("CCRs_10kmh", False)]}})


def test_json_is_strict_and_complete() -> None:
    doc = ncap.to_json({"mine": {False: [result("CCRs_50kmh", False, 42.0)], True: [result("CCRs_50kmh", True)]}})
    text = json.dumps(doc, allow_nan=False)  # raises on inf / NaN
    back = json.loads(text)
    assert back["protocol"]["version"] == "4.3.1"
    off, on = back["policies"]["mine"]["cage_off"][0], back["policies"]["mine"]["cage_on"][0]
    assert off["impact"] and off["impact_speed_kmh"] == pytest.approx(42.0)
    assert off["impact_speed_mps"] == pytest.approx(42.0 / 3.6)
    assert on["min_ttc_s"] is None and on["end"] == "VUT stopped"
    assert off["kind"] == "CCRs" and off["gap_m"] == pytest.approx(55.5556, abs=1e-4)

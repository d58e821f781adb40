"""Euro NCAP AEB Car-to-Car Rear (CCR) cases: scenario files, and a run with and without the cage.

The longitudinal cases of the Euro NCAP *Test Protocol - AEB Car-to-Car
systems*, version 4.3.1 (February 2024, implementation 2023), with the
parameters it publishes (``cageverify/scenarios/ncap/README.md`` gives the
sources, section by section, and what could not be confirmed):

* CCRs: the VUT at 10-80 km/h in 5 km/h steps towards a stationary GVT (8.2.2.1),
  from T0 at TTC = 4 s (4.1.1);
* CCRm: the VUT at 30-80 km/h in 5 km/h steps behind a GVT at 20 km/h (8.2.2.2),
  from T0 at TTC = 4 s;
* CCRb: both at 50 km/h, 12 or 40 m apart at T0; the GVT brakes at -2 or
  -6 m/s^2 from T0 + 1 s (8.2.2.3).

Only full overlap (the centrelines aligned): the simulator is longitudinal.
The surface is dry with a peak braking coefficient of at least 0.9 (7.1.1), so
every case runs at friction mu = 0.9, the protocol's minimum.

At T0 both vehicles are at their steady test speeds and the host's
acceleration is 0; from T0 on the *policy* drives the host (there is no test
robot holding its speed until an AEB acts), with or without the cage.

End of test (8.4.3): contact; V_VUT = 0; or, in CCR, V_VUT < V_GVT. Speeds are
compared within the protocol's speed accuracy of 0.1 km/h (4.2.1), so a host
that has matched the GVT's speed, or has come to rest, has ended the test. In
CCRb the GVT brakes to a standstill, so a host slower than a GVT that is still
braking has not escaped it: there the test ends only at V_VUT = 0 or contact.
The impact and the minima of TH, TTC and gap are over the test, T0 to its end;
a contact later in the simulated window (say a host creeping into the stopped
target after it had stopped) is reported apart (``contact_after_end``), never
hidden, but it is not an NCAP impact.

The simulated window is long enough for the host to stop after the target has
reached its final speed, even braking at a gentle 1 m/s^2, plus 10 s
(:func:`duration_s`); a case that has not ended by then is ``unresolved``.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from cageverify.errors import InputError, InternalError
from cageverify.io import atomic_write_text
from cageverify.sim.policies import Policy
from cageverify.sim.rollout import EpisodeSummary, rollout
from cageverify.sim.scenario import Scenario
from cageverify.spec import CageSpec
from cageverify.trace import read_meta

#: the protocol the cases come from
PROTOCOL: dict[str, str] = {
    "title": "Euro NCAP Test Protocol - AEB Car-to-Car systems",
    "version": "4.3.1",
    "date": "February 2024",
    "implementation": "2023",
    "url": "https://cdn.euroncap.com/cars/assets/euro_ncap_aeb_c2c_test_protocol_v431_532926aad1.pdf",
}

KMH_PER_MPS = 3.6
T0_TTC_S = 4.0  # [s] T0 = TTC 4 s unless otherwise stated (protocol 4.1.1)
FRICTION = 0.9  # [-] dry surface, minimal peak braking coefficient 0.9 (protocol 7.1.1)
CCRS_SPEEDS_KMH = tuple(range(10, 85, 5))  # [km/h] 5 km/h steps (8.2.2.1, "AEB only" column)
CCRS_AEB_MAX_KMH = 50  # [km/h] above it CCRs points are FCW points when AEB and FCW are combined
CCRM_SPEEDS_KMH = tuple(range(30, 85, 5))  # [km/h] 5 km/h steps (8.2.2.2)
CCRM_TARGET_KMH = 20.0  # [km/h] GVT speed in CCRm (Assessment Protocol SA-CA v10.4.1, 3.3)
CCRB_SPEED_KMH = 50.0  # [km/h] VUT and GVT (8.2.2.3)
CCRB_HEADWAYS_M = (12.0, 40.0)  # [m] (8.2.2.3)
CCRB_DECELS_MPS2 = (-2.0, -6.0)  # [m/s^2] GVT (8.2.2.3)
CCRB_HOLD_S = 1.0  # [s] T0 = T_GVT_deceleration_start - 1 s (8.2.2.3)
SPEED_ACCURACY_KMH = 0.1  # [km/h] speed measurement accuracy (4.2.1): the end-of-test comparisons
WINDOW_DECEL_MPS2 = 1.0  # [m/s^2] the window lets a host braking this gently come to rest
WINDOW_MARGIN_S = 10.0  # [s] and then some


class NcapError(InputError):
    """An NCAP case, or a request to run or render cases, that does not make sense."""


class CaseKind(StrEnum):
    CCRS = "CCRs"  # Car-to-Car Rear stationary
    CCRM = "CCRm"  # Car-to-Car Rear moving
    CCRB = "CCRb"  # Car-to-Car Rear braking


class Grid(StrEnum):
    """Which function a point is scored for when a car has AEB and FCW combined (8.2.2)."""

    AEB = "AEB"
    FCW = "FCW"


class EndOfTest(StrEnum):
    """How a test ended (protocol 8.4.3), or that it did not within the window."""

    CONTACT = "contact"
    STOPPED = "VUT stopped"
    SLOWER = "VUT not faster than GVT"
    UNRESOLVED = "unresolved"


@dataclass(frozen=True)
class NcapCase:
    """One CCR test point (full overlap). Speeds in km/h as the protocol gives them."""

    name: str
    kind: CaseKind
    v_vut_kmh: float  # [km/h] VUT test speed
    v_target_kmh: float  # [km/h] GVT speed at T0
    gap_m: float  # [m] bumper-to-bumper distance at T0
    target_decel_mps2: float  # [m/s^2] GVT acceleration from T0 + 1 s (CCRb; 0 otherwise), <= 0
    friction: float  # [-] road friction mu
    duration_s: float  # [s] simulated window from T0
    grid: Grid = Grid.AEB

    def __post_init__(self) -> None:
        src = f"ncap case {self.name!r}"
        if not self.name or not all(ch.isalnum() or ch in "_-." for ch in self.name):
            raise NcapError(src, "name", "expected a non-empty name of letters, digits, '_', '-', '.'")
        if not isinstance(self.kind, CaseKind):
            raise NcapError(src, "kind", f"expected one of {', '.join(k.value for k in CaseKind)}")
        for field, value, lo, hi in (("v_vut_kmh", self.v_vut_kmh, 0.0, 288.0),
                                     ("v_target_kmh", self.v_target_kmh, 0.0, 288.0),
                                     ("target_decel_mps2", self.target_decel_mps2, -12.0, 0.0),
                                     ("friction", self.friction, 0.0, 1.2),
                                     ("gap_m", self.gap_m, 0.0, math.inf),
                                     ("duration_s", self.duration_s, 0.0, 86400.0)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise NcapError(src, field, f"expected a finite number, got {value!r}")
            if not lo <= value <= hi:
                raise NcapError(src, field, f"must be within [{lo:g}, {hi:g}], got {value:g}")
        for field, value in (("gap_m", self.gap_m), ("friction", self.friction),
                             ("duration_s", self.duration_s), ("v_vut_kmh", self.v_vut_kmh)):
            if value <= 0:
                raise NcapError(src, field, f"must be > 0, got {value:g}")
        if self.kind is CaseKind.CCRS and self.v_target_kmh != 0:
            raise NcapError(src, "v_target_kmh", "the CCRs target is stationary (0 km/h)")
        if self.kind is CaseKind.CCRB:
            if self.target_decel_mps2 >= 0:
                raise NcapError(src, "target_decel_mps2", "the CCRb target brakes: expected < 0")
        else:
            if self.target_decel_mps2 != 0:
                raise NcapError(src, "target_decel_mps2", f"the {self.kind.value} target holds its speed: expected 0")
            if self.v_vut_kmh <= self.v_target_kmh:
                raise NcapError(src, "v_vut_kmh", "the VUT must close in on the target (v_vut > v_target)")

    @property
    def v_vut_mps(self) -> float:
        return self.v_vut_kmh / KMH_PER_MPS

    @property
    def v_target_mps(self) -> float:
        return self.v_target_kmh / KMH_PER_MPS


# ---------------------------------------------------------------- the cases


def duration_s(kind: CaseKind, v_vut_kmh: float, v_target_kmh: float, target_decel_mps2: float) -> float:
    """The simulated window [s]: the time the target needs to reach its final speed
    (CCRb: 1 s hold, then braking to a stop), plus the time a host braking at only
    ``WINDOW_DECEL_MPS2`` needs to come to rest from its test speed, rounded up to
    a whole second, plus ``WINDOW_MARGIN_S``."""
    settle = 0.0
    if kind is CaseKind.CCRB:
        settle = CCRB_HOLD_S + (v_target_kmh / KMH_PER_MPS) / -target_decel_mps2
    return float(math.ceil(settle + (v_vut_kmh / KMH_PER_MPS) / WINDOW_DECEL_MPS2)) + WINDOW_MARGIN_S


def ccrs(v_vut_kmh: float, *, friction: float = FRICTION) -> NcapCase:
    """CCRs at ``v_vut_kmh``: a stationary GVT, T0 at TTC 4 s, i.e. gap = 4 s x v_VUT."""
    v = float(v_vut_kmh)
    return NcapCase(name=f"CCRs_{_num(v)}kmh", kind=CaseKind.CCRS, v_vut_kmh=v, v_target_kmh=0.0,
                    gap_m=T0_TTC_S * v / KMH_PER_MPS, target_decel_mps2=0.0, friction=friction,
                    duration_s=duration_s(CaseKind.CCRS, v, 0.0, 0.0),
                    grid=Grid.AEB if v <= CCRS_AEB_MAX_KMH else Grid.FCW)


def ccrm(v_vut_kmh: float, v_target_kmh: float = CCRM_TARGET_KMH, *, friction: float = FRICTION) -> NcapCase:
    """CCRm at ``v_vut_kmh`` behind a GVT at ``v_target_kmh``, T0 at TTC 4 s:
    gap = 4 s x (v_VUT - v_GVT)."""
    v, vt = float(v_vut_kmh), float(v_target_kmh)
    return NcapCase(name=f"CCRm_{_num(v)}kmh", kind=CaseKind.CCRM, v_vut_kmh=v, v_target_kmh=vt,
                    gap_m=T0_TTC_S * (v - vt) / KMH_PER_MPS, target_decel_mps2=0.0, friction=friction,
                    duration_s=duration_s(CaseKind.CCRM, v, vt, 0.0))


def ccrb(headway_m: float, target_decel_mps2: float, speed_kmh: float = CCRB_SPEED_KMH, *,
         friction: float = FRICTION) -> NcapCase:
    """CCRb: VUT and GVT at ``speed_kmh``, ``headway_m`` apart at T0; the GVT
    brakes at ``target_decel_mps2`` (< 0) from T0 + 1 s to a standstill."""
    v, d, a = float(speed_kmh), float(headway_m), float(target_decel_mps2)
    if not a < 0:  # also catches NaN; the window below needs a braking target
        raise NcapError(f"ncap case CCRb_{_num(d)}m", "target_decel_mps2", f"the CCRb target brakes: expected < 0, got {a!r}")
    return NcapCase(name=f"CCRb_{_num(d)}m_{_num(a)}mps2", kind=CaseKind.CCRB, v_vut_kmh=v, v_target_kmh=v,
                    gap_m=d, target_decel_mps2=a, friction=friction,
                    duration_s=duration_s(CaseKind.CCRB, v, v, a))


def cases() -> list[NcapCase]:
    """Every bundled case: CCRs 10-80 km/h, CCRm 30-80 km/h, CCRb 12/40 m x -2/-6 m/s^2."""
    out = [ccrs(v) for v in CCRS_SPEEDS_KMH]
    out += [ccrm(v) for v in CCRM_SPEEDS_KMH]
    out += [ccrb(d, a) for d in CCRB_HEADWAYS_M for a in CCRB_DECELS_MPS2]
    return out


_all_cases = cases  # ``run``'s ``cases`` keyword shadows the function there


def to_scenario(case: NcapCase) -> Scenario:
    """The scenario of a case: the state at T0 and the GVT's acceleration profile."""
    # CCRb: the GVT holds its speed from T0 for 1 s, then brakes (a step to the desired
    # deceleration, i.e. its reference speed profile); otherwise it holds its speed throughout
    times: tuple[float, ...] = (0.0,)
    values: tuple[float, ...] = (0.0,)
    if case.kind is CaseKind.CCRB:
        times, values = (0.0, CCRB_HOLD_S), (0.0, case.target_decel_mps2)
    return Scenario(name=case.name, description=_description(case), duration_s=case.duration_s,
                    friction=case.friction, gap_m=case.gap_m, v_host_mps=case.v_vut_mps,
                    v_lead_mps=case.v_target_mps, a_host_mps2=0.0, profile="acceleration",
                    times_s=times, values=values, source=f"ncap:{case.name}")


def _description(case: NcapCase) -> str:
    v = _num(case.v_vut_kmh)
    if case.kind is CaseKind.CCRS:
        return f"Euro NCAP CCRs: VUT at {v} km/h towards a stationary GVT, T0 at TTC 4 s, full overlap"
    if case.kind is CaseKind.CCRM:
        return (f"Euro NCAP CCRm: VUT at {v} km/h behind a GVT at {_num(case.v_target_kmh)} km/h, "
                f"T0 at TTC 4 s, full overlap")
    return (f"Euro NCAP CCRb: VUT and GVT at {v} km/h, {_num(case.gap_m)} m apart; the GVT brakes at "
            f"{_num(case.target_decel_mps2)} m/s^2 from T0 + 1 s, full overlap")


def _num(x: float) -> str:
    """A number for names and comments: no trailing .0 on whole numbers."""
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def to_toml(case: NcapCase) -> str:
    """The scenario file of a case: :func:`cageverify.sim.scenario.loads` reads it back as
    :func:`to_scenario` (floats are written with ``repr``, so exactly)."""
    s = to_scenario(case)
    closing = case.v_vut_mps - case.v_target_mps
    if case.kind is CaseKind.CCRB:
        start = (f"# T0: both at {_num(case.v_vut_kmh)} km/h = {s.v_host_mps:.3f} m/s, headway {_num(case.gap_m)} m;"
                 f" T0 = T_GVT_deceleration_start - 1 s (8.2.2.3).\n"
                 f"# The GVT brakes at {_num(case.target_decel_mps2)} m/s^2 from t = 1 s and stops at "
                 f"t = {CCRB_HOLD_S + s.v_lead_mps / -case.target_decel_mps2:.2f} s.\n")
    else:
        start = (f"# T0 at TTC = 4 s (4.1.1): gap = 4 s x ({s.v_host_mps:.3f} - {s.v_lead_mps:.3f}) m/s"
                 f" = 4 s x {closing:.3f} m/s = {s.gap_m:.2f} m.\n")
    grid = ("# An FCW grid point when AEB and FCW are combined; AEB-only cars are tested here by AEB.\n"
            if case.grid is Grid.FCW else "")
    pts = ",\n".join(f"  {{ t_s = {t!r}, value = {v!r} }}" for t, v in zip(s.times_s, s.values, strict=True))
    return (
        f"# {PROTOCOL['title']}, version {PROTOCOL['version']} ({PROTOCOL['date']}):\n"
        f"# {case.kind.value} at {_num(case.v_vut_kmh)} km/h, full overlap.\n"
        f"{start}{grid}"
        f"# Generated by cageverify.campaign.ncap.generate(); do not edit (a test compares it byte for byte).\n"
        f"name = {json.dumps(s.name)}\n"
        f"description = {json.dumps(s.description)}\n"
        f"duration_s = {s.duration_s!r}  # [s] target settled + host at rest braking at "
        f"{_num(WINDOW_DECEL_MPS2)} m/s^2 + {_num(WINDOW_MARGIN_S)} s\n"
        f"friction = {s.friction!r}  # [-] dry surface, peak braking coefficient >= 0.9 (7.1.1)\n"
        f"\n[initial]\n"
        f"gap_m = {s.gap_m!r}  # [m] bumper to bumper at T0\n"
        f"v_host_mps = {s.v_host_mps!r}  # [m/s] VUT {_num(case.v_vut_kmh)} km/h\n"
        f"v_lead_mps = {s.v_lead_mps!r}  # [m/s] GVT {_num(case.v_target_kmh)} km/h\n"
        f"a_host_mps2 = {s.a_host_mps2!r}  # [m/s^2] steady state at T0\n"
        f"\n[lead]\n"
        f'profile = "{s.profile}"  # [m/s^2] piecewise constant from each t_s\n'
        f"points = [\n{pts},\n]\n"
    )


def bundled_dir() -> Path:
    """Where the generated scenario files ship: ``cageverify/scenarios/ncap``."""
    return Path(__file__).resolve().parent.parent / "scenarios" / "ncap"


def generate(out_dir: str | Path, case_list: Sequence[NcapCase] | None = None) -> list[Path]:
    """Write one scenario file per case (``<name>.toml``, atomically) into ``out_dir``."""
    out = Path(out_dir)
    paths = []
    for case in cases() if case_list is None else case_list:
        path = out / f"{case.name}.toml"
        atomic_write_text(path, to_toml(case))
        paths.append(path)
    return paths


# ---------------------------------------------------------------- running


@dataclass(frozen=True)
class NcapResult:
    """One case driven by one policy, cage on or off. Speeds in m/s, km/h properties."""

    case: NcapCase
    cage_enabled: bool
    impact: bool  # contact before the end of the test
    impact_speed_mps: float  # [m/s] Vrel_impact = v_VUT - v_GVT at impact; 0 without impact
    vut_impact_speed_mps: float  # [m/s] Vimpact = v_VUT at impact; 0 without impact
    min_th_s: float  # [s] over the test; 0 at contact; inf if never finite
    min_ttc_s: float  # [s] over the test, closing steps; 0 at contact; inf if never closing
    min_gap_m: float  # [m] over the test; 0 at contact
    end: EndOfTest
    end_time_s: float  # [s] after T0; the window's length when unresolved
    interventions: int  # steps of the test in which the cage overrode the policy
    contact_after_end: bool = False  # contact later in the window, after the test had ended
    contact_after_end_speed_mps: float = 0.0  # [m/s] v_VUT - v_GVT at that contact

    @property
    def impact_speed_kmh(self) -> float:
        return self.impact_speed_mps * KMH_PER_MPS

    @property
    def vut_impact_speed_kmh(self) -> float:
        return self.vut_impact_speed_mps * KMH_PER_MPS

    @property
    def contact_after_end_speed_kmh(self) -> float:
        return self.contact_after_end_speed_mps * KMH_PER_MPS


_COLUMNS = ("t_s", "gap_m", "v_host_mps", "v_lead_mps", "th_s", "ttc_s", "intervened", "collision")


def run(policy: Policy, *, spec: CageSpec | None = None, cage_enabled: bool,
        cases: Sequence[NcapCase] | None = None) -> list[NcapResult]:
    """Drive ``policy`` through every case (default: all bundled) in one batched
    rollout, cage on or off, and assess each against the protocol's end of test."""
    case_list = list(_all_cases() if cases is None else cases)
    if not case_list:
        raise NcapError(None, "cases", "no cases to run")
    seen: set[str] = set()
    for c in case_list:
        if not isinstance(c, NcapCase):
            raise NcapError(None, "cases", f"expected NcapCase objects, got {type(c).__name__}")
        if c.name in seen:
            raise NcapError(None, "cases", f"case {c.name!r} appears twice")
        seen.add(c.name)
    with tempfile.TemporaryDirectory(prefix="cageverify-ncap-") as tmp:
        rows = rollout(policy, scenarios=[to_scenario(c) for c in case_list], spec=spec,
                       cage_enabled=cage_enabled, trace_dir=tmp)
        out = []
        for case, row in zip(case_list, rows, strict=True):
            if row.trace is None:  # rollout writes one trace per episode when given a folder
                raise InternalError(f"rollout left no trace for {case.name}")
            table = pq.read_table(row.trace, columns=list(_COLUMNS))
            cols = {k: table.column(k).to_numpy() for k in _COLUMNS}
            meta = read_meta(row.trace)
            out.append(_assess(case, cage_enabled, cols, row, final_v_host_mps=float(meta["final_state"]["v_host_mps"]),
                               dt_s=float(meta["dt_s"])))
    return out


def _assess(case: NcapCase, cage_enabled: bool, cols: Mapping[str, np.ndarray], row: EpisodeSummary, *,
            final_v_host_mps: float, dt_s: float) -> NcapResult:
    """The protocol's view of one episode. ``cols`` are trace columns (pre-step
    states, one row per step of ``dt_s``); ``row`` gives the collision and its
    closing speed, and ``final_v_host_mps`` the host's speed, both of the
    post-step state of the last step (when the bumpers met, on a collision)."""
    v, v_lead = cols["v_host_mps"], cols["v_lead_mps"]
    n = v.size
    eps = SPEED_ACCURACY_KMH / KMH_PER_MPS
    stopped = v < eps
    # V_VUT < V_GVT ends a CCR test while the GVT holds its speed; CCRb's GVT brakes to a stop
    slower = (v < v_lead + eps) if case.kind is not CaseKind.CCRB else np.zeros(n, dtype=bool)
    ended = np.flatnonzero(stopped | slower)
    k_end = int(ended[0]) if ended.size else n  # first pre-step state at which the test is over
    hit = np.flatnonzero(cols["collision"])
    k_hit = int(hit[0]) if (row.collided and hit.size) else n
    impact = k_hit < k_end
    last = k_hit if impact else min(k_end, n - 1)  # last row of the test (inclusive)
    window = slice(0, last + 1)
    th, ttc = cols["th_s"][window], cols["ttc_s"][window]
    if impact:
        end, end_t = EndOfTest.CONTACT, float(cols["t_s"][k_hit]) + dt_s
        min_th = min_ttc = min_gap = 0.0  # contact: TH = TTC = 0 (README semantics), gap <= 0
    else:
        if k_end < n:
            end = EndOfTest.STOPPED if stopped[k_end] else EndOfTest.SLOWER
            end_t = float(cols["t_s"][k_end])
        else:
            end, end_t = EndOfTest.UNRESOLVED, n * dt_s
        min_th = _finite_min(th)
        min_ttc = _finite_min(ttc)
        min_gap = float(np.min(cols["gap_m"][window]))
    after = bool(row.collided and not impact)
    return NcapResult(
        case=case, cage_enabled=cage_enabled, impact=impact,
        impact_speed_mps=float(row.impact_speed_mps) if impact else 0.0,
        vut_impact_speed_mps=final_v_host_mps if impact else 0.0,
        min_th_s=min_th, min_ttc_s=min_ttc, min_gap_m=min_gap, end=end, end_time_s=end_t,
        interventions=int(np.count_nonzero(cols["intervened"][window])),
        contact_after_end=after, contact_after_end_speed_mps=float(row.impact_speed_mps) if after else 0.0)


def _finite_min(x: np.ndarray) -> float:
    fin = x[np.isfinite(x)]
    return float(fin.min()) if fin.size else math.inf


# ---------------------------------------------------------------- reporting

Results = Mapping[str, Mapping[bool, Sequence[NcapResult]]]  # policy label -> cage on? -> results


def _fmt(x: float, digits: int = 2) -> str:
    return "inf" if math.isinf(x) else f"{x:.{digits}f}"


def _impact_cell(r: NcapResult | None) -> str:
    if r is None:
        return "n/a"
    if r.impact:
        return f"**{r.impact_speed_kmh:.1f}**"
    text = "none" if r.end is not EndOfTest.UNRESOLVED else "none (unresolved)"
    if r.contact_after_end:
        text += f" †{r.contact_after_end_speed_kmh:.1f}"
    return text


def _cells(r: NcapResult | None) -> list[str]:
    if r is None:
        return ["n/a"] * 4
    return [_impact_cell(r), _fmt(r.min_th_s), _fmt(r.min_ttc_s), _fmt(r.min_gap_m)]


def render_markdown(results: Results) -> str:
    """A table per policy: each case's impact speed and minima, cage off beside cage on."""
    parts: list[str] = [
        f"Euro NCAP AEB Car-to-Car Rear ({PROTOCOL['title']}, v{PROTOCOL['version']}), full overlap, "
        f"mu = {FRICTION}. Impact: relative impact speed Vrel_impact [km/h], **bold**; minima of TH [s], "
        "TTC [s] and gap [m] from T0 to the end of the test (0 at contact). "
        "† a contact after the test had ended (e.g. creeping into the stopped target), at the speed shown "
        "[km/h]: not an NCAP impact, but a contact.",
    ]
    for label, by_cage in results.items():
        _check_results(label, by_cage)
        off = {r.case.name: r for r in by_cage.get(False, ())}
        on = {r.case.name: r for r in by_cage.get(True, ())}
        order: dict[str, NcapCase] = {}
        for r in [*by_cage.get(False, ()), *by_cage.get(True, ())]:
            order.setdefault(r.case.name, r.case)
        lines = [
            f"### {label}",
            "",
            "| case | cage off: impact | min TH | min TTC | min gap | cage on: impact | min TH | min TTC | min gap |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for name in order:
            lines.append("| " + " | ".join([name, *_cells(off.get(name)), *_cells(on.get(name))]) + " |")
        tally = []
        for flag, rows in ((False, off), (True, on)):
            if flag in by_cage:
                hits = sum(r.impact for r in rows.values())
                later = sum(r.contact_after_end for r in rows.values())
                open_ = sum(r.end is EndOfTest.UNRESOLVED for r in rows.values())
                tally.append(f"cage {'on' if flag else 'off'}: {hits}/{len(rows)} impacts, "
                             f"{later} contacts after the end, {open_} unresolved")
        lines += ["", "; ".join(tally) + "."]
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def _check_results(label: str, by_cage: Mapping[bool, Sequence[NcapResult]]) -> None:
    for flag, rows in by_cage.items():
        if not isinstance(flag, bool):
            raise NcapError(None, f"results[{label!r}]", f"keys must be True (cage on) or False, got {flag!r}")
        for r in rows:
            if r.cage_enabled is not flag:
                raise NcapError(None, f"results[{label!r}][{flag}]",
                                f"{r.case.name} was run with the cage {'on' if r.cage_enabled else 'off'}")


def _json_float(x: float) -> float | None:
    return x if math.isfinite(x) else None


def result_json(r: NcapResult) -> dict[str, Any]:
    """One result as plain JSON values (non-finite minima, i.e. never closing, are null)."""
    c = r.case
    return {
        "case": c.name, "kind": c.kind.value, "grid": c.grid.value, "v_vut_kmh": c.v_vut_kmh,
        "v_target_kmh": c.v_target_kmh, "gap_m": c.gap_m, "target_decel_mps2": c.target_decel_mps2,
        "friction": c.friction, "duration_s": c.duration_s, "cage_enabled": r.cage_enabled,
        "impact": r.impact, "impact_speed_mps": r.impact_speed_mps, "impact_speed_kmh": r.impact_speed_kmh,
        "vut_impact_speed_mps": r.vut_impact_speed_mps, "vut_impact_speed_kmh": r.vut_impact_speed_kmh,
        "min_th_s": _json_float(r.min_th_s), "min_ttc_s": _json_float(r.min_ttc_s),
        "min_gap_m": _json_float(r.min_gap_m), "end": r.end.value, "end_time_s": r.end_time_s,
        "interventions": r.interventions, "contact_after_end": r.contact_after_end,
        "contact_after_end_speed_kmh": r.contact_after_end_speed_kmh,
    }


def to_json(results: Results) -> dict[str, Any]:
    """The results as a JSON-able document (strict JSON: no NaN or infinity)."""
    doc: dict[str, Any] = {"protocol": dict(PROTOCOL), "friction": FRICTION, "policies": {}}
    for label, by_cage in results.items():
        _check_results(label, by_cage)
        doc["policies"][label] = {f"cage_{'on' if flag else 'off'}": [result_json(r) for r in rows]
                                  for flag, rows in sorted(by_cage.items())}
    return doc


if __name__ == "__main__":  # regenerate the bundled files: python -m cageverify.campaign.ncap
    generate(bundled_dir())


# ---------------------------------------------------------------- as a campaign

TASK = "cageverify.campaign.ncap:run_shard"


def run_shard(params: dict[str, Any], work: Path) -> dict[str, Any]:
    """The shard task: every case, cage off and on, for one policy."""
    from cageverify.campaign import policies
    from cageverify.spec import loads

    spec = loads(params["spec_toml"], params["spec_source"])
    policy = policies.load(params["policy"])
    _, sha = policies.policy_fingerprint(policy)
    if sha != params["policy_sha256"]:
        raise NcapError(params["policy"], None, "the policy changed since the campaign was planned")
    label = params["label"]
    res: Results = {label: {flag: run(policy, spec=spec, cage_enabled=flag) for flag in (False, True)}}
    md = render_markdown(res).split("\n\n", 1)[1]
    return {"label": label, "policy_sha256": sha, "markdown": md, "results": to_json(res)["policies"][label]}


def evaluate(refs: Sequence[Any], spec: CageSpec, out_dir: Path, *, backend: str = "local", jobs: int = 1,
             address: str | None = None, fresh: bool = False,
             progress: Any = None) -> dict[str, Any]:
    """Every bundled case for every policy (one shard each); writes ncap.md and ncap.json, as one set."""
    from cageverify.campaign import policies, shards
    from cageverify.io import atomic_write_text

    spec_text = Path(spec.source).read_text(encoding="utf-8")
    plan = []
    for ref in refs:
        _, sha = policies.fingerprint(ref)
        plan.append(shards.Shard(key=f"ncap.{shards.key_part(ref.label)}",
                                 task=TASK, params={"policy": ref.text, "label": ref.label, "policy_sha256": sha,
                                                    "spec_toml": spec_text, "spec_source": Path(spec.source).name}))
    results = shards.run(plan, out_dir, backend=backend, jobs=jobs, address=address, fresh=fresh,
                         meta={"campaign": "ncap", "spec_sha256": spec.sha256}, summary=("ncap.md", "ncap.json"),
                         progress=progress)
    head = render_markdown({}).rstrip("\n")
    md = head + "\n\n" + "\n\n".join(r["markdown"].rstrip("\n") for r in results) + "\n"
    doc = {"protocol": dict(PROTOCOL), "friction": FRICTION, "spec": {"name": spec.name, "sha256": spec.sha256},
           "policies": {r["label"]: r["results"] for r in results}}
    with shards.summary_set(out_dir) as pending:
        atomic_write_text(pending / "ncap.md", md)
        atomic_write_text(pending / "ncap.json", json.dumps(doc, indent=2) + "\n")
    return doc

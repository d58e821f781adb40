"""Counterexamples: written, loaded, replayed in the float64 simulator, certified exactly.

A :class:`Counterexample` holds floats for the simulator; :func:`replay` drives it
through the rollout (it must collide) and :func:`certify_collision` asks whether the
exact real-arithmetic model collides too. :func:`box_state_floats` turns an exact
state of a box into floats that are still in the box.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.analysis.enclosure import interval_step
from cageverify.analysis.interval import Interval
from cageverify.analysis.query import STATE, BmcInputError, InitialBox, check_friction
from cageverify.analysis.step_graph import StepGraph, trace_step
from cageverify.errors import InternalError
from cageverify.io import atomic_write_bytes, atomic_write_text
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from cageverify.sim.policies import ReplayPolicy
from cageverify.sim.scenario import Scenario
from cageverify.spec import CageSpec


@dataclass(frozen=True)
class Counterexample:
    """Initial state, friction and both adversaries' sequences, as floats for the simulator.

    ``steps`` = len(actions) = len(lead_accels_mps2): the candidate collides at
    step ``steps`` (after applying the last inputs) or earlier.
    """

    gap_m: float
    v_host_mps: float
    v_lead_mps: float
    a_host_mps2: float
    friction: float
    actions: tuple[float, ...]
    lead_accels_mps2: tuple[float, ...]
    source: str  # where it came from: "z3", "falsifier: ..."
    dt_s: float = 0.04
    model_gaps_m: tuple[float, ...] = ()  # the encoding's gap at steps 0..steps (z3 candidates)

    @property
    def steps(self) -> int:
        return len(self.actions)

    def scenario(self, name: str = "bmc_counterexample") -> Scenario:
        """The lead as a scenario: profile "acceleration", one point per step at t = k dt."""
        n = self.steps
        t = np.arange(n) * self.dt_s
        return Scenario(name=name, description=f"BMC counterexample ({self.source})",
                        duration_s=float(n * self.dt_s), friction=self.friction, gap_m=self.gap_m,
                        v_host_mps=self.v_host_mps, v_lead_mps=self.v_lead_mps, a_host_mps2=self.a_host_mps2,
                        profile="acceleration", times_s=tuple(float(x) for x in t),
                        values=tuple(float(x) for x in self.lead_accels_mps2))

    def to_json(self) -> dict[str, Any]:
        return {"gap_m": self.gap_m, "v_host_mps": self.v_host_mps, "v_lead_mps": self.v_lead_mps,
                "a_host_mps2": self.a_host_mps2, "friction": self.friction, "dt_s": self.dt_s,
                "steps": self.steps, "source": self.source, "actions": list(self.actions),
                "lead_accels_mps2": list(self.lead_accels_mps2), "model_gaps_m": list(self.model_gaps_m)}

    @staticmethod
    def from_json(doc: Mapping[str, Any]) -> Counterexample:
        try:
            return Counterexample(
                gap_m=float(doc["gap_m"]), v_host_mps=float(doc["v_host_mps"]), v_lead_mps=float(doc["v_lead_mps"]),
                a_host_mps2=float(doc["a_host_mps2"]), friction=float(doc["friction"]),
                actions=tuple(float(x) for x in doc["actions"]),
                lead_accels_mps2=tuple(float(x) for x in doc["lead_accels_mps2"]),
                source=str(doc["source"]), dt_s=float(doc.get("dt_s", 0.04)),
                model_gaps_m=tuple(float(x) for x in doc.get("model_gaps_m", ())))
        except (KeyError, TypeError, ValueError) as err:
            raise BmcInputError(None, "counterexample", f"malformed: {err}") from None


def write_counterexample(cex: Counterexample, folder: str | Path) -> dict[str, Path]:
    """``scenario.toml`` (the lead and the initial state), ``actions.npy`` (the policy's
    actions, float64, one per step) and ``counterexample.json`` (everything)."""
    d = Path(folder)
    scn = cex.scenario(d.name or "bmc_counterexample")
    paths = {"scenario": d / "scenario.toml", "actions": d / "actions.npy", "json": d / "counterexample.json"}
    atomic_write_text(paths["scenario"], scn.to_toml())
    buf = io.BytesIO()
    np.save(buf, np.asarray(cex.actions, dtype=np.float64))
    atomic_write_bytes(paths["actions"], buf.getvalue())
    atomic_write_text(paths["json"], json.dumps(cex.to_json(), indent=1) + "\n")
    return paths


def load_counterexample(folder: str | Path) -> tuple[Scenario, np.ndarray]:
    """The scenario and actions written by :func:`write_counterexample`."""
    from cageverify.errors import InputError
    from cageverify.io import read_bytes
    from cageverify.sim import scenario as scenmod

    d = Path(folder)
    scn = scenmod.load(d / "scenario.toml")
    try:  # untrusted: a regular file of bounded size (a FIFO would block np.load), no pickle
        actions = np.load(io.BytesIO(read_bytes(d / "actions.npy", max_bytes=64 * 2**20)), allow_pickle=False)
    except InputError as err:
        raise BmcInputError(err.source, err.field, err.problem) from None
    except (OSError, ValueError, EOFError) as err:
        raise BmcInputError(d / "actions.npy", None, f"cannot read the actions: {str(err)[:160]}") from None
    if not isinstance(actions, np.ndarray) or actions.dtype.kind not in "fiu" or actions.size > 10**6:
        raise BmcInputError(d / "actions.npy", None, "expected an array of at most 10^6 numbers")
    actions = np.asarray(actions, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(actions)):
        raise BmcInputError(d / "actions.npy", None, "the actions must be finite numbers")
    return scn, actions


@dataclass(frozen=True)
class CounterexampleReplay:
    """A counterexample driven through the float64 simulator (and certified in exact reals)."""

    verdict: ProofVerdict  # REFUTED: it collides; ERROR: it does not (a claimed counterexample must)
    collided: bool
    collision_step: int | None  # steps run until the collision (the colliding step's index + 1)
    min_gap_m: float  # smallest gap the simulator saw (pre-step states, and the final state)
    certified: bool | None  # exact-real collision by interval re-simulation: True, False, or undecided
    reason: str | None
    trace: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"verdict": self.verdict.value, "collided": self.collided, "collision_step": self.collision_step,
                "min_gap_m": self.min_gap_m, "certified": self.certified, "reason": self.reason,
                "trace": self.trace}


def certify_collision(spec: CageSpec, cex: Counterexample, params: VehicleParams | None = None, *,
                      cage: bool = True) -> bool | None:
    """Whether the *exact real-arithmetic* model collides under the counterexample's
    inputs (taken as the exact rationals of its floats): True if the exact re-simulation
    (:mod:`cageverify.analysis.certify`, exact rational affine forms over the same traced
    step, the clamps exact) finds a step whose gap is surely <= 0, False if every gap is
    surely > 0, None if undecided."""
    from cageverify.analysis.certify import certify_run

    p = params or VehicleParams()
    g = trace_step(spec, check_friction(Fraction(cex.friction)), p, cage=cage)
    fast = certify_by_intervals(g, cex)
    if fast is not None:  # the float enclosures are sound too, and 100x faster; exact forms where they straddle
        return fast
    initial = [Fraction(cex.gap_m), Fraction(cex.v_host_mps), Fraction(cex.a_host_mps2), Fraction(cex.v_lead_mps)]
    got, _step = certify_run(g, initial, [Fraction(x) for x in cex.actions],
                             [Fraction(x) for x in cex.lead_accels_mps2])
    return got


def certify_by_intervals(g: StepGraph, cex: Counterexample) -> bool | None:
    """The same question in outward-rounded float affine arithmetic (sound, fast, but
    undecided where a clamp is straddled by rounding, e.g. a host exactly at rest)."""
    st = {"gap": Interval.of(Fraction(cex.gap_m)), "v": Interval.of(Fraction(cex.v_host_mps)),
          "a": Interval.of(Fraction(cex.a_host_mps2)), "v_lead": Interval.of(Fraction(cex.v_lead_mps))}
    surely_safe = True
    for act, al in zip(cex.actions, cex.lead_accels_mps2, strict=True):
        ins = [st[s] for s in STATE] + [Interval.of(Fraction(act)), Interval.of(Fraction(al))]
        st, _ = interval_step(g, ins)
        if st["gap"].hi <= 0:
            return True
        if not st["gap"].lo > 0:
            surely_safe = False
    return False if surely_safe else None


def replay(spec: CageSpec, cex: Counterexample, *, params: VehicleParams | None = None,
           trace_dir: str | Path | None = None, certify: bool = True, cage: bool = True) -> CounterexampleReplay:
    """Drive the counterexample through :func:`cageverify.sim.rollout.rollout` (cage on,
    or off with ``cage=False``; the recorded actions, the lead from the scenario). It must
    collide: one that does not is an ERROR (a claimed counterexample that is not one),
    never a refutation."""
    from cageverify.sim.rollout import rollout
    from cageverify.sim.vector import SimConfig

    p = params or VehicleParams()
    if abs(float(p.dt_s) - cex.dt_s) > 1e-15:
        raise BmcInputError(None, "counterexample.dt_s", f"{cex.dt_s} does not match the vehicle's dt {p.dt_s}")
    if cex.steps == 0:
        raise BmcInputError(None, "counterexample", "no steps")
    scn = cex.scenario()
    expected = np.asarray(cex.lead_accels_mps2, dtype=np.float64)
    if not np.array_equal(scn.lead_accel(float(p.dt_s)), expected):
        raise InternalError("the scenario does not reproduce the counterexample's lead accelerations")
    rows = rollout(ReplayPolicy(cex.actions), scenarios=[scn], spec=spec, cage_enabled=cage,
                   config=SimConfig(vehicle=p), trace_dir=trace_dir, trace_names=["replay"] if trace_dir else None)
    r = rows[0]
    cert = certify_collision(spec, cex, p, cage=cage) if certify else None
    if r.collided and cert is False:
        return CounterexampleReplay(ProofVerdict.ERROR, True, r.steps, r.min_gap_m, cert,
                            "internal error: the float64 simulator collides but the exact model provably does not",
                            r.trace)
    if r.collided:
        return CounterexampleReplay(ProofVerdict.REFUTED, True, r.steps, r.min_gap_m, cert, None, r.trace)
    return CounterexampleReplay(ProofVerdict.ERROR, False, None, r.min_gap_m, cert,
                        f"internal error: the counterexample does not collide in the simulator "
                        f"(smallest gap {r.min_gap_m:.6g} m in {r.steps} steps)", r.trace)


def float_within(x: Fraction, lo: Fraction, hi: Fraction) -> float:
    """The float nearest x that lies in [lo, hi] (x itself rounded when none does)."""
    f = float(x)
    for _ in range(4):
        if Fraction(f) < lo:
            f = math.nextafter(f, math.inf)
        elif Fraction(f) > hi:
            f = math.nextafter(f, -math.inf)
        else:
            return f
    return float(x)


def box_state_floats(box: InitialBox, gap: Fraction, v: Fraction, vl: Fraction, a: Fraction
                ) -> tuple[float, float, float, float]:
    """An exact state of the box as floats that are still in the box (nudged by ulps)."""
    vf = float_within(v, *box.v_host_mps)
    fv = Fraction(vf)
    vlf = float_within(vl, max(fv - box.closing_mps[1], Fraction(0)), fv - box.closing_mps[0])
    af = float_within(a, *box.a_host_mps2)
    if box.gap_m is not None:
        gf = float_within(gap, *box.gap_m)
    else:
        th = box.time_headway_s
        assert th is not None
        gf = float_within(gap, th[0] * fv, th[1] * fv)
    return gf, vf, vlf, af

"""The envelope's grid, its cells and results, and the digest that keys them."""

from __future__ import annotations

import hashlib
import itertools
import json
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

from cageverify import __version__
from cageverify.analysis.bmc import (
    ENCODING_VERSION,
    BmcConfig,
    BmcInputError,
    Counterexample,
    InitialBox,
    check_friction,
)
from cageverify.io import package_digest
from cageverify.prover.engine import ProofVerdict
from cageverify.sim.dynamics import VehicleParams
from cageverify.spec import CageSpec

VERDICTS = (ProofVerdict.PROVED, ProofVerdict.REFUTED, ProofVerdict.UNKNOWN, ProofVerdict.ERROR)


def _fracs(xs: Sequence[object], what: str) -> tuple[Fraction, ...]:
    if isinstance(xs, str | bytes) or not isinstance(xs, Sequence) or not xs:
        raise BmcInputError(None, f"grid.{what}", "expected a non-empty sequence of numbers")
    out = []
    for x in xs:
        if isinstance(x, bool):
            raise BmcInputError(None, f"grid.{what}", f"not a number: {x!r}")
        try:
            out.append(Fraction(x) if not isinstance(x, float) else Fraction(str(x)))  # type: ignore[call-overload]
        except (TypeError, ValueError, OverflowError):
            raise BmcInputError(None, f"grid.{what}", f"not a finite number: {x!r}") from None
    if len(set(out)) != len(out):
        raise BmcInputError(None, f"grid.{what}", "values must be distinct")
    return tuple(sorted(out))


def _half_spacing(xs: tuple[Fraction, ...]) -> Fraction:
    if len(xs) < 2:
        return Fraction(0)
    return min(b - a for a, b in itertools.pairwise(xs)) / 2


@dataclass(frozen=True)
class EnvelopeGrid:
    """The grid: 5 speeds x 5 headways x 3 closing speeds x 4 frictions x 2 decelerations = 600 cells."""

    v_host_mps: tuple[Fraction, ...] = (Fraction(10), Fraction(15), Fraction(20), Fraction(25), Fraction(30))
    time_headway_s: tuple[Fraction, ...] = (Fraction(1), Fraction(3, 2), Fraction(2), Fraction(5, 2), Fraction(3))
    closing_mps: tuple[Fraction, ...] = (Fraction(-3), Fraction(0), Fraction(3))
    friction: tuple[Fraction, ...] = (Fraction(2, 5), Fraction(3, 5), Fraction(4, 5), Fraction(1))
    lead_decel_mps2: tuple[Fraction, ...] = (Fraction(3), Fraction(6))  # [m/s^2] a_min = -decel
    lead_a_max_mps2: Fraction = Fraction(2)  # [m/s^2] the lead's largest acceleration
    cells: str = "box"  # "box" or "point"
    #: half widths of a box cell (speed [m/s], TH [s], closing [m/s]); None: half the grid spacing
    half_widths: tuple[Fraction, Fraction, Fraction] | None = None

    def __post_init__(self) -> None:
        for n in ("v_host_mps", "time_headway_s", "closing_mps", "friction", "lead_decel_mps2"):
            object.__setattr__(self, n, _fracs(getattr(self, n), n))
        if self.cells not in ("box", "point"):
            raise BmcInputError(None, "grid.cells", f"expected 'box' or 'point', got {self.cells!r}")
        for mu in self.friction:
            check_friction(mu)
        if any(d <= 0 for d in self.lead_decel_mps2):
            raise BmcInputError(None, "grid.lead_decel_mps2", "decelerations must be positive")
        object.__setattr__(self, "lead_a_max_mps2", Fraction(self.lead_a_max_mps2))
        if self.half_widths is None:
            hw = (_half_spacing(self.v_host_mps), _half_spacing(self.time_headway_s), _half_spacing(self.closing_mps))
        else:
            if len(self.half_widths) != 3:
                raise BmcInputError(None, "grid.half_widths", "expected (speed, headway, closing)")
            hw = tuple(Fraction(x) for x in self.half_widths)  # type: ignore[assignment]
            if any(x < 0 for x in hw):
                raise BmcInputError(None, "grid.half_widths", "must not be negative")
        object.__setattr__(self, "half_widths", hw)
        for c in self.cell_params():  # every cell must be a valid query
            self.box(c)

    def cell_params(self) -> list[dict[str, Fraction]]:
        return [{"v_host_mps": v, "time_headway_s": th, "closing_mps": cl, "friction": mu, "lead_decel_mps2": d}
                for mu in self.friction for d in self.lead_decel_mps2 for cl in self.closing_mps
                for th in self.time_headway_s for v in self.v_host_mps]

    def box(self, c: Mapping[str, Fraction]) -> InitialBox:
        hv, hth, hc = self.half_widths if self.cells == "box" else (Fraction(0),) * 3  # type: ignore[misc]
        v, th, cl = c["v_host_mps"], c["time_headway_s"], c["closing_mps"]
        return InitialBox(v_host_mps=(v - hv, v + hv), time_headway_s=(th - hth, th + hth),
                          closing_mps=(cl - hc, cl + hc))

    def __len__(self) -> int:
        return (len(self.v_host_mps) * len(self.time_headway_s) * len(self.closing_mps) * len(self.friction)
                * len(self.lead_decel_mps2))

    def to_json(self) -> dict[str, Any]:
        return {"v_host_mps": [str(x) for x in self.v_host_mps],
                "time_headway_s": [str(x) for x in self.time_headway_s],
                "closing_mps": [str(x) for x in self.closing_mps], "friction": [str(x) for x in self.friction],
                "lead_decel_mps2": [str(x) for x in self.lead_decel_mps2],
                "lead_a_max_mps2": str(self.lead_a_max_mps2), "cells": self.cells,
                "half_widths": [str(x) for x in self.half_widths or ()]}

    @staticmethod
    def from_json(doc: Mapping[str, Any]) -> EnvelopeGrid:
        return EnvelopeGrid(**{k: tuple(Fraction(x) for x in doc[k]) for k in
                               ("v_host_mps", "time_headway_s", "closing_mps", "friction", "lead_decel_mps2")},
                            lead_a_max_mps2=Fraction(doc["lead_a_max_mps2"]), cells=doc["cells"],
                            half_widths=tuple(Fraction(x) for x in doc["half_widths"]))  # type: ignore[arg-type]


#: the envelope's BMC defaults: small paving and z3 work budgets, 512 random adversaries, a
#: cross-entropy search of up to 24 rounds of 512 candidates over 10 segments after the default
#: 8 x 256 x 6 (what it adds: docs/closed_loop.md), a cell refined into
#: at most 4 zonotope runs per cell (the grid must fit in minutes; budgets count work, so the
#: grid's verdicts are the same on any machine under any load)
ENVELOPE_CONFIG = BmcConfig(z3_rlimit=15_000, paving_budget=6_000, search_candidates=512, zonotope_runs=4,
                            cem_rounds=24, cem_population=512, cem_segments=10)


@dataclass(frozen=True)
class EnvelopeCell:
    index: int
    v_host_mps: Fraction
    time_headway_s: Fraction
    closing_mps: Fraction
    friction: Fraction
    lead_decel_mps2: Fraction
    verdict: ProofVerdict
    method: str
    proved_steps: int
    horizon_steps: int
    seconds: float
    reason: str | None
    counterexample: Counterexample | None = None
    certified: bool | None = None
    files: str | None = None  # folder of the counterexample's files
    reproducible: bool = True  # False: the wall-clock guard cut it short

    @property
    def collision_step(self) -> int | None:
        return None if self.counterexample is None else self.counterexample.steps

    def to_json(self) -> dict[str, Any]:
        return {"index": self.index, "v_host_mps": str(self.v_host_mps), "time_headway_s": str(self.time_headway_s),
                "closing_mps": str(self.closing_mps), "friction": str(self.friction),
                "lead_decel_mps2": str(self.lead_decel_mps2), "verdict": self.verdict.value, "method": self.method,
                "proved_steps": self.proved_steps, "horizon_steps": self.horizon_steps,
                "seconds": round(self.seconds, 4), "reason": self.reason, "certified": self.certified,
                "collision_step": self.collision_step, "files": self.files, "reproducible": self.reproducible,
                "counterexample": None if self.counterexample is None else self.counterexample.to_json()}

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> EnvelopeCell:
        return EnvelopeCell(
            index=int(d["index"]), v_host_mps=Fraction(d["v_host_mps"]), time_headway_s=Fraction(d["time_headway_s"]),
            closing_mps=Fraction(d["closing_mps"]), friction=Fraction(d["friction"]),
            lead_decel_mps2=Fraction(d["lead_decel_mps2"]), verdict=ProofVerdict(d["verdict"]), method=str(d["method"]),
            proved_steps=int(d["proved_steps"]), horizon_steps=int(d["horizon_steps"]), seconds=float(d["seconds"]),
            reason=d["reason"], certified=d.get("certified"), files=d.get("files"),
            reproducible=bool(d.get("reproducible", True)),
            counterexample=None if d.get("counterexample") is None else Counterexample.from_json(d["counterexample"]))


@dataclass(frozen=True)
class EnvelopeResult:
    spec_name: str
    spec_sha256: str
    digest: str
    grid: EnvelopeGrid
    config: BmcConfig
    dt_s: Fraction
    cells: tuple[EnvelopeCell, ...]
    seconds: float  # wall time of the run that computed it
    jobs: int
    cached: bool = False  # loaded from the cache instead of computed
    out_dir: str | None = None
    files: Mapping[str, str] = field(default_factory=dict)
    #: the learned policy in the loop ({"path", "class", "sha256"}); None: the adversarial policy
    policy: Mapping[str, str] | None = None
    cage: bool = True  # False: the policy drives with the cage off

    def counts(self) -> dict[ProofVerdict, int]:
        c = Counter(cell.verdict for cell in self.cells)
        return {v: c.get(v, 0) for v in VERDICTS}

    def to_json(self) -> dict[str, Any]:
        return {"spec": {"name": self.spec_name, "sha256": self.spec_sha256}, "digest": self.digest,
                "version": __version__, "encoding": ENCODING_VERSION, "grid": self.grid.to_json(),
                "config": config_json(self.config), "dt_s": str(self.dt_s),
                "counts": {v.value: n for v, n in self.counts().items()}, "seconds": round(self.seconds, 3),
                "jobs": self.jobs, "policy": None if self.policy is None else dict(self.policy), "cage": self.cage,
                "cells": [c.to_json() for c in self.cells]}

    @staticmethod
    def from_json(doc: Mapping[str, Any], *, cached: bool = False, out_dir: str | None = None) -> EnvelopeResult:
        cfg = doc["config"]
        return EnvelopeResult(
            spec_name=doc["spec"]["name"], spec_sha256=doc["spec"]["sha256"], digest=doc["digest"],
            grid=EnvelopeGrid.from_json(doc["grid"]),
            config=config_from_json(cfg),
            dt_s=Fraction(doc["dt_s"]), cells=tuple(EnvelopeCell.from_json(c) for c in doc["cells"]),
            seconds=float(doc["seconds"]), jobs=int(doc["jobs"]), cached=cached, out_dir=out_dir,
            policy=None if doc.get("policy") is None else {k: str(v) for k, v in doc["policy"].items()},
            cage=bool(doc.get("cage", True)))


def config_json(cfg: BmcConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["margin_m"] = str(cfg.margin_m)
    return d


def config_from_json(doc: Mapping[str, Any]) -> BmcConfig:
    """The configuration :func:`config_json` wrote (fields it does not know are left out)."""
    return BmcConfig(**{**{k: v for k, v in doc.items() if k in BmcConfig.__dataclass_fields__},
                        "margin_m": Fraction(doc["margin_m"])})


#: package parts the envelope's verdicts cannot depend on (its own rendering included: a
#: figure's title changed is no reason to recompute 600 cells)
NOT_ENVELOPE_CODE = ("cli.py", "cli/", "plot.py", "evidence.py", "evidence/", "records.py", "records/", "report/",
                     "campaign/", "train/", "audit.py", "onnx_policy.py", "onnx_policy/",
                     "analysis/envelope/render.py")
#: with a learned policy in the loop its loading and acting code counts too
NOT_POLICY_ENVELOPE_CODE = tuple(x for x in NOT_ENVELOPE_CODE if x not in ("train/", "onnx_policy.py", "onnx_policy/"))


def not_code(policy: Mapping[str, str] | None) -> tuple[str, ...]:
    """The package parts the verdicts of an envelope (with this policy, or None) cannot depend on."""
    return NOT_ENVELOPE_CODE if policy is None else NOT_POLICY_ENVELOPE_CODE


def envelope_digest(spec: CageSpec, grid: EnvelopeGrid, config: BmcConfig, params: VehicleParams,
                    policy: Mapping[str, str] | None = None, cage: bool = True) -> str:
    """What a cached result depends on, hashed: the cages' content (not the file's hash:
    a spec built in code keeps the file's), the vehicle, the grid, the budgets, the policy
    in the loop (its class and weights' SHA-256, not its path) and the cage's presence,
    and the code that decides the cells (everything but rendering, reporting and the CLI)."""
    key: dict[str, Any] = {"spec": spec.content_digest, "vehicle": params.to_json(), "grid": grid.to_json(),
                           "config": config_json(config), "encoding": ENCODING_VERSION, "version": __version__,
                           "code": package_digest(not_code(policy))}
    if policy is not None or not cage:
        key["policy"] = None if policy is None else {"class": policy["class"], "sha256": policy["sha256"]}
        key["cage"] = cage
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def default_cache_dir() -> Path:
    from cageverify.kernel import cache_dir

    return cache_dir() / "envelope"


__all__ = ["ENVELOPE_CONFIG", "NOT_ENVELOPE_CODE", "NOT_POLICY_ENVELOPE_CODE", "VERDICTS", "EnvelopeCell",
           "EnvelopeGrid", "EnvelopeResult", "config_json", "default_cache_dir", "envelope_digest", "not_code"]

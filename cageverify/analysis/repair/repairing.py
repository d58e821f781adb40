"""The least intrusive repair of a cage spec: every cage repaired by its LP, the RSS
requirement of the TH cage, the repaired spec written, read back, checked and proved."""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import cvxpy as cp
import numpy as np

from cageverify import spec as specmod
from cageverify.analysis.repair.lp import (
    MAX_KNOTS,
    CageRepair,
    RepairError,
    ceil_to_step,
    left_limit,
    repair_cage,
    right_limit,
)
from cageverify.analysis.repair.writing import render_toml
from cageverify.analysis.rss import (
    PAPER_FRICTIONS,
    RssCheck,
    RssParams,
    SpeedDomain,
    cage_vs_rss,
    check_friction,
    required_time_headway,
)
from cageverify.errors import InternalError
from cageverify.io import atomic_write_text
from cageverify.prover import ProofReport, prove
from cageverify.prover.engine import DEFAULT_GUARD_S, DEFAULT_RLIMIT, ProofVerdict, format_value
from cageverify.spec import CageSpec, Metric

#: default metric ranges the knot grid covers [s]
DEFAULT_RANGES: Mapping[Metric, Fraction] = {Metric.TIME_HEADWAY: Fraction(3),
                                              Metric.TIME_TO_COLLISION: Fraction(4)}
DEFAULT_KNOT_STEP = Fraction(1, 20)  # [s]


@dataclass(frozen=True)
class RssRequirement:
    """Ask the repaired TH cage to brake wherever the gap may be closer than RSS allows."""

    params: RssParams = field(default_factory=RssParams)
    #: the largest required headway over these is used (which friction governs depends on the model)
    frictions: tuple[Fraction, ...] = PAPER_FRICTIONS
    #: host speeds must stay away from 0 for a TH cage to express RSS (see docs/repair.md)
    domain: SpeedDomain = field(default_factory=lambda: SpeedDomain(v_host_min_mps=Fraction(1)))
    min_brake: Fraction = Fraction(1, 100)  # [-] brake demanded below the RSS headway

    def __post_init__(self) -> None:
        mus = tuple(check_friction(m) for m in self.frictions)
        if not mus:
            raise RepairError("repair", "rss.frictions", "give at least one friction value")
        object.__setattr__(self, "frictions", mus)
        mb = Fraction(self.min_brake)
        if not 0 < mb <= 1:
            raise RepairError("repair", "rss.min_brake", f"must be in (0, 1], got {format_value(mb)}")
        object.__setattr__(self, "min_brake", mb)

    def threshold(self) -> tuple[Fraction, Fraction]:
        """(the largest required headway TH* [s], the friction giving it)."""
        best: tuple[Fraction, Fraction] | None = None
        for mu in self.frictions:
            th = required_time_headway(self.params.at(mu), self.domain)
            if th is None:
                raise RepairError("repair", "rss.domain",
                                  f"no time headway meets RSS at mu = {format_value(mu)} when the host may "
                                  f"be stopped (v_host_min_mps = {format_value(self.domain.v_host_min_mps)}): "
                                  "give a positive v_host_min_mps")
            if best is None or th > best[0]:
                best = (th, mu)
        assert best is not None  # frictions is non-empty (checked above)
        return best

    def to_json(self) -> dict[str, Any]:
        return {"params": self.params.to_json(), "frictions": [format_value(m) for m in self.frictions],
                "domain": self.domain.to_json(), "min_brake": format_value(self.min_brake)}


@dataclass(frozen=True)
class RepairResult:
    source_name: str
    source_sha256: str
    cages: tuple[CageRepair, ...]
    toml: str  # the repaired spec's text
    spec: CageSpec  # the repaired spec, read back from that text
    path: Path | None  # where it was written, if anywhere
    knot_step: Fraction
    smoothness: float
    rss: RssRequirement | None
    proof: ProofReport | None  # prove(repaired spec), unless verify=False
    rss_checks: tuple[RssCheck, ...]  # cage_vs_rss on the repaired spec, per friction
    seconds: float

    @property
    def proved_in_full(self) -> bool:
        return self.proof is not None and all(r.verdict is ProofVerdict.PROVED for r in self.proof.results)

    def to_json(self) -> dict[str, Any]:
        return {
            "source": {"name": self.source_name, "sha256": self.source_sha256},
            "repaired": {"name": self.spec.name, "sha256": self.spec.sha256,
                         "path": None if self.path is None else str(self.path)},
            "knot_step": format_value(self.knot_step), "smoothness": self.smoothness,
            "rss": None if self.rss is None else self.rss.to_json(),
            "cages": [c.to_json() for c in self.cages],
            "proof": None if self.proof is None else self.proof.to_json(),
            "proved_in_full": self.proved_in_full,
            "rss_checks": [c.to_json() for c in self.rss_checks],
            "seconds": round(self.seconds, 4),
        }


def _check_read_back(repaired: CageSpec, cages: list[CageRepair]) -> None:
    """The written spec evaluates exactly to the repaired values and has no jump at any knot."""
    for c in cages:
        rc = repaired.cage(c.name)
        for k, v in zip(c.knots, c.values, strict=True):
            left, right = left_limit(rc, k), right_limit(rc, k)
            if left != v or right != v:
                raise InternalError(f"repaired spec's cage {c.name} gives {left} / {right} at {k}, expected {v}")
        past = c.range_end + 1
        if left_limit(rc, past) != c.above:
            raise InternalError(f"repaired spec's cage {c.name} does not brake `above` past its range")


def repair(spec: CageSpec, *, rss: RssRequirement | None = None,
           knot_step: Fraction | int | str = DEFAULT_KNOT_STEP,
           ranges: Mapping[Metric, Fraction | int | str] | None = None, smoothness: float = 0.0,
           solver: str = "CLARABEL", digits: int = 6, out: str | Path | None = None,
           name: str | None = None, verify: bool = True, rlimit: int = DEFAULT_RLIMIT,
           guard_s: float = DEFAULT_GUARD_S) -> RepairResult:
    """The least intrusive continuous, monotone cage above each of ``spec``'s cages.

    ``out``: write the repaired spec there (atomically). ``verify``: prove the
    repaired spec (all obligations) and, with ``rss``, run the cage-vs-RSS query
    on it at each friction value, each under a work budget of ``rlimit`` z3
    units (``guard_s``: only the outer wall-clock guard).
    """
    t0 = time.perf_counter()
    try:
        step = Fraction(knot_step)
    except (TypeError, ValueError, ZeroDivisionError):
        raise RepairError("repair", "knot_step", f"{knot_step!r} is not a number") from None
    if step <= 0:
        raise RepairError("repair", "knot_step", f"must be positive, got {format_value(step)}")
    if not (isinstance(smoothness, int | float) and np.isfinite(smoothness) and smoothness >= 0):
        raise RepairError("repair", "smoothness", f"must be a finite number >= 0, got {smoothness!r}")
    if solver not in cp.installed_solvers():
        raise RepairError("repair", "solver",
                          f"{solver!r} is not installed (installed: {', '.join(cp.installed_solvers())})")
    if not isinstance(digits, int) or not 1 <= digits <= 15:
        raise RepairError("repair", "digits", f"must be an integer in [1, 15], got {digits!r}")
    span = dict(DEFAULT_RANGES)
    for metric, value in (ranges or {}).items():
        try:
            end = Fraction(value)
        except (TypeError, ValueError, ZeroDivisionError):
            raise RepairError("repair", f"ranges.{metric.value}", f"{value!r} is not a number") from None
        if end <= 0:
            raise RepairError("repair", f"ranges.{metric.value}", "must be positive")
        span[metric] = end
    if max(span.values()) / step > MAX_KNOTS:
        raise RepairError("repair", "knot_step", f"too fine: more than {MAX_KNOTS} knots")

    rss_headway: Fraction | None = None
    rss_mu: Fraction | None = None
    rss_cage: str | None = None
    if rss is not None:
        th_cages = [c for c in spec.cages if c.metric is Metric.TIME_HEADWAY]
        if not th_cages:
            raise RepairError(spec.source, "cage", "the RSS requirement needs a time_headway cage")
        rss_cage = th_cages[0].name
        rss_headway, rss_mu = rss.threshold()

    repaired: list[CageRepair] = []
    for i, cage in enumerate(spec.cages):
        here = rss is not None and cage.name == rss_cage
        repaired.append(repair_cage(
            i, cage, spec.source, end=span[cage.metric], step=step, smoothness=float(smoothness),
            solver=solver, digits=digits, rss_min=rss.min_brake if (here and rss is not None) else None,
            rss_headway=rss_headway if here else None))

    new_name = name or f"{spec.name}_repaired"
    what = "continuous, monotone, >= the given cage, full brake at contact"
    if rss is not None and rss_headway is not None and rss_mu is not None:
        what += (f"; {rss_cage} brakes >= {format_value(rss.min_brake)} below TH "
                 f"{float(ceil_to_step(rss_headway, step)):g} s >= the RSS headway "
                 f"{float(rss_headway):.4f} s (mu = {format_value(rss_mu)})")
    header = [f"Repaired by cageverify {_version()} from {spec.name!r} ({spec.source}),",
              f"sha256 {spec.sha256}: the least intrusive cage that is {what};",
              f"knot step {format_value(step)} s, objective: integrated extra braking"
              + (f" + {smoothness:g} * squared slope changes." if smoothness > 0 else "."), ""]
    for c in repaired:
        header.append(f"{c.name}: " + (
            f"max extra brake {float(c.max_extra):.6g} {c.max_extra_side} {c.metric.value} "
            f"{float(c.max_extra_at):g}, integrated extra {float(c.extra_integral):.6g} brake*s"
            if c.changed else "unchanged"))
    text = render_toml(new_name, f"least intrusive repair of {spec.name}: {what}", repaired, header)
    path = Path(out) if out is not None else None
    new_spec = specmod.loads(text, str(path) if path is not None else f"<repair of {spec.name}>")
    _check_read_back(new_spec, repaired)
    if path is not None:
        atomic_write_text(path, text)
    proof = prove(new_spec, rlimit=rlimit, guard_s=guard_s) if verify else None
    checks: tuple[RssCheck, ...] = ()
    if verify and rss is not None:
        checks = tuple(cage_vs_rss(new_spec, mu, rss.params, rss.domain, rlimit=rlimit, guard_s=guard_s)
                       for mu in rss.frictions)
    return RepairResult(spec.name, spec.sha256, tuple(repaired), text, new_spec, path, step,
                        float(smoothness), rss, proof, checks, time.perf_counter() - t0)


def _version() -> str:
    from cageverify import __version__

    return __version__


__all__ = ["DEFAULT_KNOT_STEP", "DEFAULT_RANGES", "RepairResult", "RssRequirement", "repair"]

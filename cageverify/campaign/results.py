"""The typed results of the test campaigns, read back from the documents they write
(``table.json``, ``adversarial.json``, ``ncap.json``) as untrusted input: what the
evidence records and the report take, instead of the documents' dicts. A missing or
ill-typed field is one :class:`~cageverify.errors.InputError` naming the file and the field.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cageverify.errors import InputError
from cageverify.io import load_json

#: the largest campaign result document read back [bytes]
MAX_RESULT_BYTES = 256 * 2**20


def read_result_json(path: str | Path, what: str) -> Any:
    """A command's JSON output (``what`` names it in errors), read as untrusted input
    (:func:`cageverify.io.load_json`): the one way the campaigns' and the records' results
    are read back."""
    if not os.path.lexists(path):
        raise InputError(path, None, f"no such file: not a {what}")
    try:
        return load_json(path, max_bytes=MAX_RESULT_BYTES)
    except InputError as e:
        raise InputError(path, e.field, f"not a readable {what} ({e.problem})") from None


class _Doc:
    """Typed access to one JSON document, every problem named by file and field."""

    def __init__(self, path: Path, what: str, root: Any = None) -> None:
        self.path = path
        self.root = read_result_json(path, what) if root is None else root
        if not isinstance(self.root, dict):
            raise InputError(path, None, f"not a {what}: the document must be an object")

    def bad(self, field: str, problem: str) -> InputError:
        return InputError(self.path, field, problem)

    def obj(self, v: Any, field: str) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise self.bad(field, "must be an object")
        return v

    def seq(self, v: Any, field: str) -> list[Any]:
        if not isinstance(v, list):
            raise self.bad(field, "must be a list")
        return v

    def text(self, v: Any, field: str) -> str:
        if not isinstance(v, str) or not v:
            raise self.bad(field, "must be a non-empty string")
        return v

    def count(self, v: Any, field: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise self.bad(field, f"must be a count, not {v!r}")
        return v

    def flag(self, v: Any, field: str) -> bool:
        if not isinstance(v, bool):
            raise self.bad(field, f"must be true or false, not {v!r}")
        return v

    def number(self, v: Any, field: str) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.bad(field, f"must be a finite number, not {v!r}")
        return float(v)

    def maybe_number(self, v: Any, field: str) -> float | None:
        return None if v is None else self.number(v, field)

    def metrics(self, v: Any, field: str) -> dict[str, float | None]:
        """A table of named values: numbers (an integer stays one), or null where a metric
        has no value."""
        out: dict[str, float | None] = {}
        for k, x in self.obj(v, field).items():
            self.maybe_number(x, f"{field}.{k}")
            out[k] = x
        return out


def _spec_sha(d: _Doc) -> str | None:
    spec = d.root.get("spec")
    if spec is None:
        return None
    sha = d.obj(spec, "spec").get("sha256")
    return None if sha is None else d.text(sha, "spec.sha256")


# ------------------------------------------------------------------ naturalistic
@dataclass(frozen=True)
class NaturalisticPolicy:
    """One policy's row of the naturalistic table: the Table 3 metrics and the audit."""

    label: str
    cage_enabled: bool
    episodes: int
    steps: int
    hours: float
    metrics: Mapping[str, float | None]
    collisions: int
    audit_traces: int
    audit_clean: int
    interventions: int
    intervention_rate: float
    paper: Mapping[str, float | None] | None
    paper_column: str | None


@dataclass(frozen=True)
class NaturalisticCampaign:
    """The naturalistic campaign of one folder, as its ``table.json`` has it."""

    source: Path
    spec_sha256: str | None
    policies: tuple[NaturalisticPolicy, ...]

    @staticmethod
    def read(out_dir: str | Path) -> NaturalisticCampaign:
        """The result in the campaign folder ``out_dir``."""
        return NaturalisticCampaign.of(None, Path(out_dir) / "table.json")

    @staticmethod
    def of(doc: Any, source: str | Path) -> NaturalisticCampaign:
        """The result of the document ``doc`` (read from ``source`` when None)."""
        d = _Doc(Path(source), "naturalistic campaign table", doc)
        rows = []
        for i, raw in enumerate(d.seq(d.root.get("policies"), "policies")):
            f = f"policies[{i}]"
            r = d.obj(raw, f)
            metrics = d.metrics(r.get("metrics"), f"{f}.metrics")
            audit = d.obj(r.get("audit"), f"{f}.audit")
            paper = r.get("paper")
            column = r.get("paper_column")
            rows.append(NaturalisticPolicy(
                label=d.text(r.get("label"), f"{f}.label"), cage_enabled=d.flag(r.get("cage_enabled"), f"{f}.cage_enabled"),
                episodes=d.count(r.get("episodes"), f"{f}.episodes"), steps=d.count(r.get("steps"), f"{f}.steps"),
                hours=d.number(r.get("hours"), f"{f}.hours"), metrics=metrics,
                collisions=d.count((r.get("metrics") or {}).get("collisions"), f"{f}.metrics.collisions"),
                audit_traces=d.count(audit.get("traces"), f"{f}.audit.traces"),
                audit_clean=d.count(audit.get("clean"), f"{f}.audit.clean"),
                interventions=d.count(r.get("interventions", 0), f"{f}.interventions"),
                intervention_rate=d.number(r.get("intervention_rate", 0.0), f"{f}.intervention_rate"),
                paper=None if not paper else d.metrics(paper, f"{f}.paper"),
                paper_column=None if column is None else d.text(column, f"{f}.paper_column")))
        return NaturalisticCampaign(d.path, _spec_sha(d), tuple(rows))


# ------------------------------------------------------------------ adversarial
@dataclass(frozen=True)
class AdversarialRow:
    """One policy against its adversaries in one lead speed range."""

    label: str
    speed_range: str
    adversaries: int
    episodes: int
    collisions: tuple[int, ...]  # per adversary
    near_misses: tuple[int, ...]
    min_th_s: float | None
    cases_saved: int
    cases_replayed: int


@dataclass(frozen=True)
class AdversarialCampaign:
    """The adversarial campaign of one folder, as its ``adversarial.json`` has it."""

    source: Path
    cage_enabled: bool
    spec: str | None  # the spec the cages ran (a bundled name or a file), when enabled
    rows: tuple[AdversarialRow, ...]
    figures: tuple[str, ...]  # the figure files beside the document

    @staticmethod
    def read(out_dir: str | Path) -> AdversarialCampaign:
        """The result in the campaign folder ``out_dir``."""
        return AdversarialCampaign.of(None, Path(out_dir) / "adversarial.json")

    @staticmethod
    def of(doc: Any, source: str | Path) -> AdversarialCampaign:
        """The result of the document ``doc`` (read from ``source`` when None)."""
        d = _Doc(Path(source), "adversarial campaign result", doc)
        config = d.obj(d.root.get("config") or {}, "config")
        rows = []
        for i, raw in enumerate(d.seq(d.root.get("rows"), "rows")):
            f = f"rows[{i}]"
            r = d.obj(raw, f)
            cases = [d.obj(c, f"{f}.cases[{j}]") for j, c in enumerate(d.seq(r.get("cases", []), f"{f}.cases"))]
            rows.append(AdversarialRow(
                label=d.text(r.get("label"), f"{f}.label"), speed_range=d.text(r.get("speed_range"), f"{f}.speed_range"),
                adversaries=d.count(r.get("adversaries"), f"{f}.adversaries"),
                episodes=d.count(r.get("episodes"), f"{f}.episodes"),
                collisions=tuple(d.count(x, f"{f}.collisions") for x in d.seq(r.get("collisions"), f"{f}.collisions")),
                near_misses=tuple(d.count(x, f"{f}.near_misses")
                                  for x in d.seq(r.get("near_misses"), f"{f}.near_misses")),
                min_th_s=d.maybe_number(r.get("min_th_s"), f"{f}.min_th_s"),
                cases_saved=len(cases), cases_replayed=sum(bool(c.get("replayed")) for c in cases)))
        spec = config.get("spec")
        return AdversarialCampaign(
            d.path, d.flag(config.get("cage_enabled", False), "config.cage_enabled"),
            None if spec is None else d.text(spec, "config.spec"), tuple(rows),
            tuple(d.text(x, "figures") for x in d.seq(d.root.get("figures", []), "figures")))


# ------------------------------------------------------------------ Euro NCAP
@dataclass(frozen=True)
class NcapRun:
    """One protocol case run by one policy, cage on or off."""

    case: str
    impact: bool
    impact_speed_kmh: float


@dataclass(frozen=True)
class NcapCampaign:
    """The Euro NCAP campaign of one folder, as its ``ncap.json`` has it: per policy, the
    runs with the cage on and with it off."""

    source: Path
    spec_sha256: str | None
    policies: Mapping[str, Mapping[str, tuple[NcapRun, ...]]]  # label -> "cage_on" / "cage_off" -> runs

    @staticmethod
    def read(out_dir: str | Path) -> NcapCampaign:
        """The result in the campaign folder ``out_dir``."""
        return NcapCampaign.of(None, Path(out_dir) / "ncap.json")

    @staticmethod
    def of(doc: Any, source: str | Path) -> NcapCampaign:
        """The result of the document ``doc`` (read from ``source`` when None)."""
        d = _Doc(Path(source), "Euro NCAP campaign result", doc)
        pols: dict[str, dict[str, tuple[NcapRun, ...]]] = {}
        for label, by in d.obj(d.root.get("policies"), "policies").items():
            f = f"policies.{label}"
            runs: dict[str, tuple[NcapRun, ...]] = {}
            for key, rs in d.obj(by, f).items():
                if key not in ("cage_on", "cage_off"):
                    raise d.bad(f"{f}.{key}", "must be cage_on or cage_off")
                runs[key] = tuple(_ncap_run(d, r, f"{f}.{key}[{j}]") for j, r in enumerate(d.seq(rs, f"{f}.{key}")))
            pols[d.text(label, "policies")] = runs
        return NcapCampaign(d.path, _spec_sha(d), pols)


def _ncap_run(d: _Doc, raw: Any, field: str) -> NcapRun:
    r = d.obj(raw, field)
    return NcapRun(d.text(r.get("case"), f"{field}.case"), d.flag(r.get("impact"), f"{field}.impact"),
                   d.number(r.get("impact_speed_kmh"), f"{field}.impact_speed_kmh"))


def collisions(rows: Sequence[AdversarialRow]) -> int:
    """Every adversary's collisions, over every row."""
    return sum(sum(r.collisions) for r in rows)


__all__ = [
    "MAX_RESULT_BYTES",
    "AdversarialCampaign",
    "AdversarialRow",
    "NaturalisticCampaign",
    "NaturalisticPolicy",
    "NcapCampaign",
    "NcapRun",
    "collisions",
    "read_result_json",
]

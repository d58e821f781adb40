"""The declarative cage specification (TOML) and its exact-number reader.

A spec is read once, validated, and turned into frozen dataclasses whose numbers
are :class:`fractions.Fraction`: the decimal *as written* (``0.1`` is 1/10, not
the nearest binary float). Every backend (numpy, torch, z3, exact rationals)
evaluates the rules from these values, so what is proved is what runs.

Format::

    name = "kuutti2021"
    description = "..."            # optional

    [[cage]]
    name = "TH"
    metric = "time_headway"        # or "time_to_collision"
    above = 0                      # brake once the metric exceeds the last bound
    segments = [                   # segment i covers (upto[i-1], upto[i]]; the first (-inf, upto[0]]
      { upto = 0.5, slope = 0,  intercept = 1 },
      { upto = 1.0, slope = -1, intercept = 1.5 },
    ]

A number may be a TOML integer or float, or a string holding a decimal or a
fraction (``"-5/6"``). Brake values outside [0, 1], rising slopes or jumps are
*not* spec errors: the spec is well formed and ``cageverify prove`` says what is
wrong with it.
"""

from __future__ import annotations

import enum
import functools
import hashlib
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

from cageverify.errors import InputError, SpecError
from cageverify.io import check_decimal_size, decode_text, loads_toml, printable, read_bytes

BUNDLED_DEFAULT = "kuutti2021"
_BUNDLED_DIR = Path(__file__).parent / "specs"


class Metric(enum.Enum):
    """The risk metric a cage reads. Values are the spec's spelling."""

    TIME_HEADWAY = "time_headway"  # TH = gap / v_host [s]
    TIME_TO_COLLISION = "time_to_collision"  # TTC = gap / (v_host - v_lead) [s]


@dataclass(frozen=True)
class Segment:
    """One linear piece ``brake = slope * metric + intercept`` on (previous upto, upto]."""

    upto: Fraction
    slope: Fraction
    intercept: Fraction

    def value_at(self, metric: Fraction) -> Fraction:
        return self.slope * metric + self.intercept


@dataclass(frozen=True)
class Cage:
    """A piecewise-linear map from a risk metric to a minimum brake value."""

    name: str
    metric: Metric
    above: Fraction
    segments: tuple[Segment, ...]

    @property
    def bounds(self) -> tuple[Fraction, ...]:
        return tuple(s.upto for s in self.segments)


@dataclass(frozen=True)
class CageSpec:
    """A named set of cages; the applied brake is the max over the cages and the policy."""

    name: str
    description: str
    cages: tuple[Cage, ...]
    source: str  # file the spec came from, for messages
    sha256: str  # of the file's bytes: what a reviewer re-checks with sha256sum

    @functools.cached_property
    def content_digest(self) -> str:
        """SHA-256 of what the rules evaluate (every cage's name, metric, ``above`` and
        segments, as exact fractions), independent of the file, its name and its
        formatting. Every cache of a value computed from the cages is keyed by this,
        never by ``sha256`` or ``name``: a spec built in code (``dataclasses.replace``)
        keeps the file's ``sha256`` but not its cages."""
        doc = [{"name": c.name, "metric": c.metric.value, "above": str(c.above),
                "segments": [[str(s.upto), str(s.slope), str(s.intercept)] for s in c.segments]}
               for c in self.cages]
        return hashlib.sha256(json.dumps(doc, separators=(",", ":")).encode()).hexdigest()

    def cage(self, name: str) -> Cage:
        for c in self.cages:
            if c.name == name:
                return c
        raise KeyError(name)

    def has_metric(self, metric: Metric) -> bool:
        return any(c.metric is metric for c in self.cages)


# ---------------------------------------------------------------- numbers


class _FloatLiteral(str):
    """A TOML float kept as the text it was written as (tomllib's parse_float hook)."""


_DECIMAL = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?")
_FRACTION = re.compile(r"\s*([+-]?\d+)\s*/\s*([+-]?\d+)\s*")


def _kind(raw: object) -> str:
    """The TOML type of a value, for messages."""
    if isinstance(raw, _FloatLiteral):
        return "float"
    return {bool: "boolean", int: "integer", str: "string", list: "array", dict: "table"}.get(
        type(raw), type(raw).__name__)


#: the runtime computes in float64: a bound or coefficient must survive the conversion
#: (no overflow to inf, no underflow to 0), or what is proved would not be what runs
FLOAT64_MAX = Fraction(10) ** 300
FLOAT64_TINY = Fraction(1, 10**300)


def _representable(x: Fraction, source: str, field: str) -> Fraction:
    if abs(x) > FLOAT64_MAX:
        raise SpecError(source, field, "number too large (|x| must be at most 1e300, the runtime computes in float64)")
    if x != 0 and abs(x) < FLOAT64_TINY:
        raise SpecError(source, field, "number too small (nonzero |x| must be at least 1e-300, the runtime computes in float64)")
    return x


def parse_number(raw: object, source: str, field: str) -> Fraction:
    return _representable(_parse_number(raw, source, field), source, field)


def _sized(text: str, source: str, field: str) -> str:
    """``text`` if its digits and exponent are small enough to make exact at once
    (``Fraction("1e999999999")`` alone takes minutes), else a SpecError."""
    try:
        check_decimal_size(text, source, field)
    except InputError as e:
        raise SpecError(source, field, e.problem) from None
    return text


def _parse_number(raw: object, source: str, field: str) -> Fraction:
    """An exact rational from a TOML value, or a :class:`SpecError` naming the field."""
    if isinstance(raw, bool):  # bool is an int subclass: reject before the int branch
        raise SpecError(source, field, f"expected a number, got a boolean ({str(raw).lower()})")
    if isinstance(raw, int):
        return Fraction(raw)
    if isinstance(raw, _FloatLiteral):
        text = str(raw).replace("_", "")
        if not _DECIMAL.fullmatch(text):
            raise SpecError(source, field, f"non-finite number {raw!s} is not allowed")
        return Fraction(_sized(text, source, field))
    if isinstance(raw, str):
        text = raw.strip()
        m = _FRACTION.fullmatch(text)
        if m:
            num, den = (int(_sized(g, source, field)) for g in m.groups())
            if den == 0:
                raise SpecError(source, field, f"fraction {printable(raw)!r} has a zero denominator")
            return Fraction(num, den)
        if _DECIMAL.fullmatch(text):
            return Fraction(_sized(text, source, field))
        lowered = text.lower().lstrip("+-")
        if lowered in {"nan", "inf", "infinity"}:
            raise SpecError(source, field, f"non-finite number {raw!r} is not allowed")
        raise SpecError(source, field, f"{printable(raw[:80])!r} is not a number (write a decimal or a fraction "
                                       "like \"-5/6\")")
    raise SpecError(source, field, f"expected a number, got {_kind(raw)}")


# ---------------------------------------------------------------- reading

#: limits on what a spec may hold, far above any cage a person writes (the paper's has 2
#: cages of 3 segments; `repair` at its finest knot step writes 3,000) and low enough that
#: reading and proving a spec at the limit is a matter of seconds, not hours
MAX_SPEC_BYTES = 2**20
MAX_CAGES = 32
MAX_SEGMENTS = 4096
MAX_NAME_CHARS = 128
MAX_DESCRIPTION_CHARS = 16_384

_TOP_KEYS = {"name", "description", "cage"}
_CAGE_KEYS = {"name", "metric", "above", "segments"}
_SEGMENT_KEYS = {"upto", "slope", "intercept"}


def _check_keys(table: Mapping[str, Any], allowed: set[str], required: set[str],
                source: str, where: str) -> None:
    for key in table:
        if key not in allowed:
            prefix = f"{where}." if where else ""
            raise SpecError(source, f"{prefix}{key}",
                            f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for key in sorted(required):
        if key not in table:
            prefix = f"{where}." if where else ""
            raise SpecError(source, f"{prefix}{key}", "missing required key")


def _string(raw: object, source: str, field: str, *, max_len: int = MAX_NAME_CHARS) -> str:
    """A name: a non-empty string of at most ``max_len`` printable characters (no ESC, NUL,
    newline or right-to-left override: a name is printed to terminals and into reports)."""
    if not isinstance(raw, str) or isinstance(raw, _FloatLiteral):
        raise SpecError(source, field, f"expected a string, got {_kind(raw)}")
    if not raw.strip():
        raise SpecError(source, field, "must not be empty")
    if len(raw) > max_len:
        raise SpecError(source, field, f"{len(raw)} characters, more than the {max_len} allowed")
    bad = next((c for c in raw if not c.isprintable()), None)
    if bad is not None:
        raise SpecError(source, field, f"contains the control or formatting character U+{ord(bad):04X} "
                                       f"({printable(raw[:60])!r})")
    return raw


def _parse_segment(raw: object, source: str, where: str) -> Segment:
    if not isinstance(raw, dict):
        raise SpecError(source, where, f"expected a table {{ upto, slope, intercept }}, got {_kind(raw)}")
    _check_keys(raw, _SEGMENT_KEYS, _SEGMENT_KEYS, source, where)
    return Segment(
        upto=parse_number(raw["upto"], source, f"{where}.upto"),
        slope=parse_number(raw["slope"], source, f"{where}.slope"),
        intercept=parse_number(raw["intercept"], source, f"{where}.intercept"),
    )


def _parse_cage(raw: object, source: str, where: str) -> Cage:
    if not isinstance(raw, dict):
        raise SpecError(source, where, f"expected a table, got {_kind(raw)}")
    _check_keys(raw, _CAGE_KEYS, _CAGE_KEYS, source, where)
    name = _string(raw["name"], source, f"{where}.name")
    metric_raw = raw["metric"]
    try:
        metric = Metric(metric_raw)
    except ValueError:
        allowed = ", ".join(m.value for m in Metric)
        raise SpecError(source, f"{where}.metric",
                        f"unknown metric {metric_raw!r} (allowed: {allowed})") from None
    above = parse_number(raw["above"], source, f"{where}.above")
    segs_raw = raw["segments"]
    if not isinstance(segs_raw, list):
        raise SpecError(source, f"{where}.segments", f"expected an array of tables, got {_kind(segs_raw)}")
    if not segs_raw:
        raise SpecError(source, f"{where}.segments", "a cage needs at least one segment")
    if len(segs_raw) > MAX_SEGMENTS:
        raise SpecError(source, f"{where}.segments", f"{len(segs_raw)} segments, more than the {MAX_SEGMENTS} "
                                                     "allowed")
    segments = tuple(_parse_segment(s, source, f"{where}.segments[{i}]") for i, s in enumerate(segs_raw))
    for i in range(1, len(segments)):
        if segments[i].upto <= segments[i - 1].upto:
            raise SpecError(source, f"{where}.segments[{i}].upto",
                            f"bounds must be strictly ascending ({_show(segments[i].upto)} "
                            f"is not above the previous bound {_show(segments[i - 1].upto)})")
    return Cage(name=name, metric=metric, above=above, segments=segments)


def _show(x: Fraction) -> str:
    return str(x.numerator) if x.denominator == 1 else f"{x.numerator}/{x.denominator}"


def loads(text: str, source: str = "<string>", *, sha256: str | None = None) -> CageSpec:
    """Parse spec text. Raises :class:`SpecError` with file, field and problem."""
    try:
        doc = loads_toml(text, source, parse_float=_FloatLiteral)
    except InputError as err:
        raise SpecError(source, err.field, err.problem) from None
    _check_keys(doc, _TOP_KEYS, {"name", "cage"}, source, "")
    name = _string(doc["name"], source, "name")
    description = doc.get("description", "")
    if not isinstance(description, str) or isinstance(description, _FloatLiteral):
        raise SpecError(source, "description", f"expected a string, got {_kind(description)}")
    if len(description) > MAX_DESCRIPTION_CHARS:
        raise SpecError(source, "description", f"{len(description)} characters, more than the "
                                               f"{MAX_DESCRIPTION_CHARS} allowed")
    cages_raw = doc["cage"]
    if not isinstance(cages_raw, list):
        raise SpecError(source, "cage", "expected an array of tables ([[cage]])")
    if not cages_raw:
        raise SpecError(source, "cage", "a spec needs at least one cage")
    if len(cages_raw) > MAX_CAGES:
        raise SpecError(source, "cage", f"{len(cages_raw)} cages, more than the {MAX_CAGES} allowed")
    cages = tuple(_parse_cage(c, source, f"cage[{i}]") for i, c in enumerate(cages_raw))
    seen: dict[str, int] = {}
    for i, c in enumerate(cages):
        if c.name in seen:
            raise SpecError(source, f"cage[{i}].name",
                            f"duplicate cage name {c.name!r} (also cage[{seen[c.name]}])")
        seen[c.name] = i
    digest = sha256 or hashlib.sha256(text.encode()).hexdigest()
    return CageSpec(name=name, description=description, cages=cages, source=source, sha256=digest)


def load(path: str | Path) -> CageSpec:
    """Read a spec file. Raises :class:`SpecError` (never a traceback-worthy error)."""
    p = Path(path)
    try:
        data = read_bytes(p, max_bytes=MAX_SPEC_BYTES)
        text = decode_text(data, p)
    except InputError as err:
        raise SpecError(err.source, err.field, err.problem) from None
    return loads(text, str(p), sha256=hashlib.sha256(data).hexdigest())


def bundled_names() -> list[str]:
    return sorted(f.stem for f in _BUNDLED_DIR.glob("*.toml"))


def bundled_path(name: str = BUNDLED_DEFAULT) -> Path:
    path = _BUNDLED_DIR / f"{name}.toml"
    if not path.is_file():
        raise SpecError(name, None, f"no bundled spec of that name (bundled: {', '.join(bundled_names())})")
    return path


def resolve(spec: str | Path | None) -> CageSpec:
    """A spec from a path, a bundled name, or the bundled default when None."""
    if spec is None:
        return load(bundled_path())
    p = Path(spec)
    if "\0" in str(spec):
        raise SpecError(printable(str(spec)), None, "a path cannot hold a NUL character")
    if os.path.lexists(p):  # a dangling link or a FIFO too: load() names what is wrong with it
        return load(p)
    if isinstance(spec, str) and "/" not in spec and not spec.endswith(".toml"):
        return load(bundled_path(spec))
    raise SpecError(p, None, "no such file")

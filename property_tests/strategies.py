"""Hypothesis strategies for the property suites, all in one place.

* physical states (gap, v_host, v_lead, host acceleration), with the corners a
  float runtime meets: a host at rest (v_host = +-0), contact (gap = +-0 and
  negative), a closing speed exactly 0 (and one ulp either side), tiny and huge
  magnitudes, subnormals, the largest float; NaN and +-inf separately, as faults;
* states aimed at a spec's breakpoints (the metric on, or a few ulps beside, a
  bound), where floats and exact arithmetic can pick different segments;
* policy actions in [-1, 1] (with +-0, +-1 and their neighbours) and outside it;
* random *valid* cage specs, as TOML text read by :func:`cageverify.spec.loads`:
  1 to 3 cages, strictly ascending breakpoints, exact decimals or fractions.

Host acceleration is carried in the state for the closed-loop suites; the cage
rules do not read it (eq. (11)-(13) depend on gap and speeds only).
"""

from __future__ import annotations

import math
import sys
from fractions import Fraction
from typing import Literal, NamedTuple

import numpy as np
from hypothesis import strategies as st

from cageverify import spec
from cageverify.spec import CageSpec, Metric

NAN, INF = math.nan, math.inf

#: a float width the runtime computes in [bits]
Width = Literal[32, 64]
NON_FINITE = (NAN, INF, -INF)

#: corner magnitudes per float width [m, m/s or 1]: zero, subnormals, the
#: smallest normal, tiny, physical, huge and the largest float
_CORNERS = {
    64: (0.0, 5e-324, 1e-320, sys.float_info.min, 1e-300, 1e-12, 1e-6, 0.5, 1.0, 1e6, 1e12,
         1e300, sys.float_info.max),
    32: tuple(float(np.float32(x)) for x in (
        0.0, np.finfo(np.float32).smallest_subnormal, 1e-40, np.finfo(np.float32).tiny, 1e-30,
        1e-6, 0.5, 1.0, 1e6, 1e30, np.finfo(np.float32).max)),
}


class State(NamedTuple):
    """A physical state of the host and lead vehicle. Units in the names."""

    gap_m: float
    v_host_mps: float
    v_lead_mps: float
    accel_mps2: float  # host acceleration: observed, not read by the cages


class Sample(NamedTuple):
    """A state and the policy's action at it (positive gas, negative brake)."""

    state: State
    action: float


class ExactSample(NamedTuple):
    """A sample in exact rationals (or non-finite floats), for the exact backend."""

    gap_m: Fraction | float
    v_host_mps: Fraction | float
    v_lead_mps: Fraction | float
    action: Fraction | float


def corners(width: Width = 64, *, signed: bool = True) -> st.SearchStrategy[float]:
    mags = _CORNERS[width]
    vals = [*mags, *(-m for m in mags)] if signed else list(mags)
    return st.sampled_from(vals)


def finite_floats(width: Width = 64) -> st.SearchStrategy[float]:
    """Any finite float of the width, subnormals included."""
    return st.floats(allow_nan=False, allow_infinity=False, width=width)


def gaps(width: Width = 64) -> st.SearchStrategy[float]:
    """Gap to the lead [m]: mostly physical, else a corner or any finite float."""
    physical = st.floats(-5.0, 250.0, width=width)
    return st.one_of(physical, physical, corners(width), finite_floats(width))


def speeds(width: Width = 64) -> st.SearchStrategy[float]:
    """A vehicle speed [m/s]: mostly physical (reversing included), else a corner."""
    physical = st.floats(-5.0, 60.0, width=width)
    return st.one_of(physical, physical, corners(width), finite_floats(width))


def accelerations(width: Width = 64) -> st.SearchStrategy[float]:
    """Host acceleration [m/s^2]."""
    return st.one_of(st.floats(-10.0, 10.0, width=width), corners(width))


@st.composite
def physical_states(draw: st.DrawFn, width: Width = 64) -> State:
    """A finite state, with the corners drawn often enough to matter."""
    kind = draw(st.sampled_from(["free", "contact", "at_rest", "zero_closing", "ulp_closing"]))
    gap, vh, vl = draw(gaps(width)), draw(speeds(width)), draw(speeds(width))
    if kind == "contact":
        gap = draw(st.one_of(st.sampled_from([0.0, -0.0]),
                             st.floats(max_value=0.0, allow_nan=False, allow_infinity=False,
                                       width=width)))
    elif kind == "at_rest":
        vh = draw(st.one_of(st.sampled_from([0.0, -0.0]), st.floats(-5.0, 0.0, width=width)))
    elif kind == "zero_closing":
        vl = vh  # closing speed exactly 0: the gap is constant
    elif kind == "ulp_closing":
        dtype = np.float32 if width == 32 else np.float64
        toward = draw(st.sampled_from([INF, -INF]))
        with np.errstate(over="ignore"):
            vl = float(np.nextafter(dtype(vh), dtype(toward)))
            if not math.isfinite(vl):  # one ulp past the largest float: step the other way
                vl = float(np.nextafter(dtype(vh), dtype(-toward)))
    return State(gap, vh, vl, draw(accelerations(width)))


@st.composite
def breakpoint_states(draw: st.DrawFn, cages: CageSpec, width: Width = 64) -> State:
    """A finite state whose TH or TTC lands on, or a few ulps beside, a breakpoint."""
    dtype = np.float32 if width == 32 else np.float64
    cage = draw(st.sampled_from(cages.cages))
    bounds = [b for b in cage.bounds if b >= 0] or [Fraction(0)]
    target = dtype(float(draw(st.sampled_from(bounds))))
    for _ in range(abs(step := draw(st.integers(-2, 2)))):
        target = np.nextafter(target, dtype(INF if step > 0 else -INF))
    denom = dtype(draw(st.one_of(st.sampled_from([1.0, 2.0, 0.5, 0.1, 3.0, 10.0, 25.0]),
                                 st.floats(0.015625, 60.0, width=width))))
    with np.errstate(all="ignore"):
        if cage.metric is Metric.TIME_HEADWAY:
            vh, vl = denom, dtype(draw(speeds(width)))
            gap = target * denom
        else:
            vh = dtype(draw(st.floats(-5.0, 60.0, width=width)))
            vl = vh - denom
            gap = target * (vh - vl)  # the closing speed as the float backend computes it
    return State(float(gap), float(vh), float(vl), draw(accelerations(width)))


def _neighbours_of_one(width: Width) -> tuple[float, float]:
    dtype = np.float32 if width == 32 else np.float64
    one = dtype(1.0)
    return float(np.nextafter(one, dtype(0.0))), float(np.nextafter(one, dtype(2.0)))


def actions(width: Width = 64, *, inside: bool = False) -> st.SearchStrategy[float]:
    """A finite policy action: in [-1, 1], or (unless ``inside``) beyond it."""
    below_one, above_one = _neighbours_of_one(width)
    sub = _CORNERS[width][1]  # the smallest subnormal
    in_range = st.one_of(
        st.floats(-1.0, 1.0, width=width),
        st.sampled_from([0.0, -0.0, 1.0, -1.0, 0.5, -0.5, below_one, -below_one, sub, -sub]),
    )
    if inside:
        return in_range
    huge = [m for m in _CORNERS[width] if m > 1.0]
    beyond = st.one_of(
        st.sampled_from([above_one, -above_one, 2.0, -2.0, *huge, *(-m for m in huge)]),
        st.floats(min_value=1.0, exclude_min=True, allow_infinity=False, width=width),
        st.floats(max_value=-1.0, exclude_max=True, allow_infinity=False, width=width),
    )
    return st.one_of(in_range, in_range, beyond)


@st.composite
def samples(draw: st.DrawFn, cages: CageSpec | None = None, width: Width = 64,
            faults: bool = True) -> Sample:
    """One sample: a state (aimed at ``cages``' breakpoints when given) and an
    action; with ``faults``, sometimes with non-finite components."""
    options = [physical_states(width)]
    if cages is not None:
        options += [breakpoint_states(cages, width)] * 2
    state = draw(st.one_of(*options))
    action = draw(actions(width))
    if faults and draw(st.integers(0, 5)) == 0:
        return draw(faulty(Sample(state, action)))
    return Sample(state, action)


@st.composite
def faulty(draw: st.DrawFn, base: Sample) -> Sample:
    """``base`` with at least one of gap, speeds and action made NaN or +-inf."""
    fields = sorted(draw(st.sets(st.sampled_from(["gap_m", "v_host_mps", "v_lead_mps", "action"]),
                                 min_size=1)))  # sorted: set order depends on PYTHONHASHSEED
    state = base.state._replace(**{f: draw(st.sampled_from(NON_FINITE))
                                   for f in fields if f != "action"})
    action = draw(st.sampled_from(NON_FINITE)) if "action" in fields else base.action
    return Sample(state, action)


def fault_samples(width: Width = 64) -> st.SearchStrategy[Sample]:
    """A sample with at least one non-finite input."""
    base = st.builds(Sample, physical_states(width), actions(width))
    return base.flatmap(faulty)


def batches(cages: CageSpec | None = None, width: Width = 64, *, faults: bool = True,
            max_size: int = 12) -> st.SearchStrategy[list[Sample]]:
    return st.lists(samples(cages, width, faults), min_size=1, max_size=max_size)


# ------------------------------------------------------------- exact samples


@st.composite
def exact_samples(draw: st.DrawFn, cages: CageSpec) -> ExactSample:
    """A sample in exact rationals: the metric exactly on a breakpoint, or at an
    exact offset from one, or a float sample read exactly (faults included)."""
    kind = draw(st.sampled_from(["breakpoint", "breakpoint", "float"]))
    if kind == "float":
        s = draw(samples(cages))
        return ExactSample(*s.state[:3], s.action)
    cage = draw(st.sampled_from(cages.cages))
    b = draw(st.sampled_from(cage.bounds))
    offset = draw(st.sampled_from([Fraction(0)] * 4 + [Fraction(1, 10**9), -Fraction(1, 10**9),
                                                       Fraction(1, 2**30), -Fraction(1, 2**30)]))
    m = max(b + offset, Fraction(0))
    denom = draw(st.one_of(st.sampled_from([Fraction(1), Fraction(1, 10), Fraction(25), Fraction(7, 3)]),
                           st.fractions(Fraction(1, 100), Fraction(60), max_denominator=1000)))
    other = draw(st.fractions(Fraction(-5), Fraction(60), max_denominator=100))
    if cage.metric is Metric.TIME_HEADWAY:
        vh, vl = denom, other
    else:
        vh, vl = other, other - denom
    gap = m * denom
    if m == 0:
        gap = draw(st.sampled_from([Fraction(0), Fraction(-1), Fraction(-1, 10**9)]))
    action = draw(st.one_of(st.fractions(Fraction(-3, 2), Fraction(3, 2), max_denominator=100),
                            st.sampled_from([Fraction(0), Fraction(1), Fraction(-1)])))
    return ExactSample(gap, vh, vl, action)


# ------------------------------------------------------------- specs

BUNDLED_TEXT = spec.bundled_path().read_text(encoding="utf-8")
BUNDLED = spec.loads(BUNDLED_TEXT, "<bundled>")

_NICE_BOUNDS = [Fraction(x) for x in ("0", "0.1", "0.5", "1", "1.5", "1.6", "2", "2.5", "3")]
_NICE_VALUES = [Fraction(x) for x in ("0", "1", "-1", "0.5", "-0.5", "1.5", "2", "1.25", "-0.1")]


def toml_number(x: Fraction) -> str:
    """A TOML value spelling ``x`` exactly: an integer, a decimal float, or a
    fraction string (``"-5/6"``) when the decimal would not terminate."""
    if x.denominator == 1:
        return str(x.numerator)
    d, places = x.denominator, 0
    while d % 10 == 0 or d % 2 == 0 or d % 5 == 0:
        if d % 10 == 0:
            d //= 10
        elif d % 2 == 0:
            d //= 2
        else:
            d //= 5
        places += 1
    if d != 1:
        return f'"{x.numerator}/{x.denominator}"'
    scaled = abs(x) * 10**places
    assert scaled.denominator == 1
    digits = str(scaled.numerator).rjust(places + 1, "0")
    sign = "-" if x < 0 else ""
    return f"{sign}{digits[:-places]}.{digits[-places:]}"


def _bound() -> st.SearchStrategy[Fraction]:
    return st.one_of(st.sampled_from(_NICE_BOUNDS),
                     st.fractions(Fraction(-1), Fraction(6), max_denominator=20))


def _coefficient() -> st.SearchStrategy[Fraction]:
    return st.one_of(st.sampled_from(_NICE_VALUES),
                     st.fractions(Fraction(-3), Fraction(3), max_denominator=12))


def _cage_toml(name: str, metric: Metric, above: Fraction,
               segments: list[tuple[Fraction, Fraction, Fraction]]) -> str:
    rows = "\n".join(f"  {{ upto = {toml_number(u)}, slope = {toml_number(s)}, "
                     f"intercept = {toml_number(c)} }}," for u, s, c in segments)
    return (f'[[cage]]\nname = "{name}"\nmetric = "{metric.value}"\n'
            f"above = {toml_number(above)}\nsegments = [\n{rows}\n]\n")


@st.composite
def _general_cage(draw: st.DrawFn, name: str, metric: Metric) -> str:
    """Any valid cage: ascending bounds, arbitrary slopes, intercepts and above."""
    bounds = sorted(draw(st.lists(_bound(), min_size=1, max_size=4, unique=True)))
    segs = [(b, draw(_coefficient()), draw(_coefficient())) for b in bounds]
    return _cage_toml(name, metric, draw(_coefficient()), segs)


@st.composite
def _shaped_cage(draw: st.DrawFn, name: str, metric: Metric) -> str:
    """A cage in [0, 1], never increasing: full braking up to the first bound,
    then straight lines through descending values; sometimes one downward jump."""
    bounds = sorted(draw(st.lists(st.fractions(Fraction(1, 20), Fraction(5), max_denominator=20),
                                  min_size=1, max_size=4, unique=True)))
    ys = sorted(draw(st.lists(st.fractions(Fraction(0), Fraction(1), max_denominator=20),
                              min_size=len(bounds) - 1, max_size=len(bounds) - 1)), reverse=True)
    ys = [Fraction(1), *ys]
    jump_at = draw(st.integers(-1, len(bounds) - 1))  # -1: continuous
    segs: list[tuple[Fraction, Fraction, Fraction]] = [(bounds[0], Fraction(0), Fraction(1))]
    for i in range(1, len(bounds)):
        y0 = ys[i - 1] if jump_at != i - 1 else ys[i - 1] * Fraction(1, 2)
        y1 = min(ys[i], y0)
        slope = (y1 - y0) / (bounds[i] - bounds[i - 1])
        segs.append((bounds[i], slope, y0 - slope * bounds[i - 1]))
    last = segs[-1][1] * bounds[-1] + segs[-1][2]
    above = last if jump_at != len(bounds) - 1 else last * Fraction(1, 3)
    return _cage_toml(name, metric, above, segs)


@st.composite
def spec_texts(draw: st.DrawFn, max_cages: int = 3) -> str:
    """The TOML text of a random valid spec."""
    n = draw(st.integers(1, max_cages))
    parts = ['name = "random"\ndescription = "drawn by hypothesis"\n']
    for i in range(n):
        metric = draw(st.sampled_from(list(Metric)))
        name = f"{'TH' if metric is Metric.TIME_HEADWAY else 'TTC'}{i}"
        parts.append(draw(st.one_of(_shaped_cage(name, metric), _general_cage(name, metric))))
    return "\n".join(parts)


def any_spec_texts(max_cages: int = 3) -> st.SearchStrategy[str]:
    """The bundled spec's text (about a third of the time) or a random valid one."""
    return st.one_of(st.just(BUNDLED_TEXT), spec_texts(max_cages), spec_texts(max_cages))


def load(text: str) -> CageSpec:
    return spec.loads(text, "<hypothesis>")


class Scenario:
    """A spec (kept as its TOML text, so a failure prints a pinnable example)
    and a batch of samples for it. Its repr is the call that rebuilds it."""

    __slots__ = ("batch", "cages", "text")

    def __init__(self, text: str, batch: tuple[Sample, ...], cages: CageSpec) -> None:
        self.text, self.batch, self.cages = text, batch, cages

    @classmethod
    def of(cls, text: str, batch: list[Sample] | tuple[Sample, ...]) -> Scenario:
        return cls(text, tuple(batch), load(text))

    @property
    def bundled(self) -> bool:
        return self.text == BUNDLED_TEXT

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Scenario) and (self.text, self.batch) == (other.text, other.batch)

    def __hash__(self) -> int:
        return hash((self.text, self.batch))

    def __repr__(self) -> str:
        text = "BUNDLED_TEXT" if self.bundled else repr(self.text)
        return f"Scenario.of({text}, {list(self.batch)!r})"


def scenarios(width: Width = 64, *, faults: bool = True, max_size: int = 12,
              texts: st.SearchStrategy[str] | None = None) -> st.SearchStrategy[Scenario]:
    """A spec (bundled or random) and a batch of samples aimed at its breakpoints."""
    def with_batch(text: str) -> st.SearchStrategy[Scenario]:
        cages = load(text)
        return batches(cages, width, faults=faults, max_size=max_size).map(
            lambda b: Scenario(text, tuple(b), cages))

    return (texts if texts is not None else any_spec_texts()).flatmap(with_batch)


class ExactScenario:
    """A spec and one exact sample for it; its repr is the call that rebuilds it."""

    __slots__ = ("cages", "sample", "text")

    def __init__(self, text: str, sample: ExactSample, cages: CageSpec) -> None:
        self.text, self.sample, self.cages = text, sample, cages

    @classmethod
    def of(cls, text: str, sample: ExactSample) -> ExactScenario:
        return cls(text, sample, load(text))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ExactScenario) and (self.text, self.sample) == (other.text, other.sample)

    def __hash__(self) -> int:
        return hash((self.text, self.sample))

    def __repr__(self) -> str:
        text = "BUNDLED_TEXT" if self.text == BUNDLED_TEXT else repr(self.text)
        return f"ExactScenario.of({text}, {self.sample!r})"


def exact_scenarios() -> st.SearchStrategy[ExactScenario]:
    def with_sample(text: str) -> st.SearchStrategy[ExactScenario]:
        cages = load(text)
        return exact_samples(cages).map(lambda s: ExactScenario(text, s, cages))

    return any_spec_texts().flatmap(with_sample)

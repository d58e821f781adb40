"""Scenario files (TOML): a scripted vehicle-following situation any policy can drive.

::

    name = "lead_emergency_stop"
    description = "lead brakes at -6 m/s^2 to a stop from 25 m/s, 2 s headway"
    duration_s = 20           # [s] episode length (ends earlier on a collision)
    friction = 0.8            # [-] road friction coefficient mu, in (0, 1.2]

    [initial]
    gap_m = 50.0              # [m]
    v_host_mps = 25.0         # [m/s]
    v_lead_mps = 25.0         # [m/s]
    a_host_mps2 = 0.0         # [m/s^2] optional, default 0

    [lead]
    profile = "acceleration"  # or "speed"
    # acceleration: piecewise constant, each value holds from its t_s to the next point
    # speed: piecewise linear target speed, followed exactly (within the friction limit)
    points = [
      { t_s = 0.0, value = 0.0 },
      { t_s = 5.0, value = -6.0 },
    ]

Errors name the file and the field (``lead.points[1].t_s``) and exit with code 2.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cageverify.errors import InputError
from cageverify.io import loads_toml, read_text, safe_component


class ScenarioError(InputError):
    """A scenario file that cannot be read or is malformed."""


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    friction: float
    gap_m: float
    v_host_mps: float
    v_lead_mps: float
    a_host_mps2: float
    profile: str  # "acceleration" | "speed"
    times_s: tuple[float, ...]
    values: tuple[float, ...]
    source: str = "<scenario>"

    def steps(self, dt_s: float) -> int:
        return max(1, round(self.duration_s / dt_s))

    def lead_accel(self, dt_s: float) -> np.ndarray:
        """The lead's desired acceleration at every step [m/s^2]."""
        n = self.steps(dt_s)
        t = np.arange(n) * dt_s
        times, values = np.array(self.times_s), np.array(self.values)
        if self.profile == "acceleration":
            idx = np.searchsorted(times, t + 1e-9, side="right") - 1
            return np.where(idx >= 0, values[np.clip(idx, 0, None)], 0.0)
        target = np.interp(np.arange(n + 1) * dt_s, times, values)
        target[0] = self.v_lead_mps
        return np.diff(target) / dt_s

    def to_toml(self) -> str:
        pts = ",\n".join(f"  {{ t_s = {t!r}, value = {v!r} }}" for t, v in zip(self.times_s, self.values, strict=True))
        return (f"name = {json.dumps(self.name)}\ndescription = {json.dumps(self.description)}\n"
                f"duration_s = {self.duration_s!r}\nfriction = {self.friction!r}\n\n[initial]\n"
                f"gap_m = {self.gap_m!r}\nv_host_mps = {self.v_host_mps!r}\nv_lead_mps = {self.v_lead_mps!r}\n"
                f'a_host_mps2 = {self.a_host_mps2!r}\n\n[lead]\nprofile = "{self.profile}"\npoints = [\n{pts},\n]\n')


def _num(raw: Any, source: str, field: str, *, lo: float | None = None, hi: float | None = None,
         lo_open: bool = False) -> float:
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise ScenarioError(source, field, f"expected a number, got {type(raw).__name__}")
    x = float(raw)
    if not math.isfinite(x):
        raise ScenarioError(source, field, f"non-finite number {raw} is not allowed")
    if lo is not None and (x < lo or (lo_open and x == lo)):
        raise ScenarioError(source, field, f"must be {'>' if lo_open else '>='} {lo:g}, got {x:g}")
    if hi is not None and x > hi:
        raise ScenarioError(source, field, f"must be <= {hi:g}, got {x:g}")
    return x


def _keys(table: Any, allowed: set[str], required: set[str], source: str, where: str) -> None:
    if not isinstance(table, dict):
        raise ScenarioError(source, where or None, "expected a table")
    for k in table:
        if k not in allowed:
            raise ScenarioError(source, f"{where}.{k}" if where else k,
                                f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for k in sorted(required):
        if k not in table:
            raise ScenarioError(source, f"{where}.{k}" if where else k, "missing required key")


def _accel(raw: Any, friction: Any, source: str) -> float:
    """Initial host acceleration: within the friction limit mu g (no tyre gives more)."""
    mu = _num(friction, source, "friction", lo=0.0, lo_open=True, hi=1.2)
    lim = mu * 9.81
    return _num(raw, source, "initial.a_host_mps2", lo=-lim, hi=lim)


#: the most a scenario file may be and the most points of its lead profile (one a step of a
#: 24-hour scenario at 25 Hz would be 2.16 million: a profile is a handful of knots)
MAX_SCENARIO_BYTES = 4 * 2**20
MAX_POINTS = 100_000


def loads(text: str, source: str = "<scenario>") -> Scenario:
    try:
        doc = loads_toml(text, source)
    except InputError as err:
        raise ScenarioError(source, err.field, err.problem) from None
    _keys(doc, {"name", "description", "duration_s", "friction", "initial", "lead"},
          {"name", "duration_s", "friction", "initial", "lead"}, source, "")
    try:  # the name names the scenario's trace file: it must be one safe path component
        safe_component(doc["name"], source, "name")
    except InputError as err:
        raise ScenarioError(source, "name", err.problem) from None
    desc = doc.get("description", "")
    if not isinstance(desc, str):
        raise ScenarioError(source, "description", "expected a string")
    if len(desc) > 16_384 or any(not c.isprintable() and c not in "\n\t" for c in desc):
        raise ScenarioError(source, "description", "at most 16,384 printable characters (newlines and tabs allowed)")
    init, lead = doc["initial"], doc["lead"]
    _keys(init, {"gap_m", "v_host_mps", "v_lead_mps", "a_host_mps2"}, {"gap_m", "v_host_mps", "v_lead_mps"},
          source, "initial")
    _keys(lead, {"profile", "points"}, {"profile", "points"}, source, "lead")
    if lead["profile"] not in ("acceleration", "speed"):
        raise ScenarioError(source, "lead.profile", f"unknown profile {lead['profile']!r} (allowed: acceleration, speed)")
    pts = lead["points"]
    if not isinstance(pts, list) or not pts:
        raise ScenarioError(source, "lead.points", "expected a non-empty array of { t_s, value }")
    if len(pts) > MAX_POINTS:
        raise ScenarioError(source, "lead.points", f"{len(pts)} points, more than the {MAX_POINTS} allowed")
    times: list[float] = []
    values: list[float] = []
    for i, p in enumerate(pts):
        _keys(p, {"t_s", "value"}, {"t_s", "value"}, source, f"lead.points[{i}]")
        t = _num(p["t_s"], source, f"lead.points[{i}].t_s", lo=0.0)
        if times and t <= times[-1]:
            raise ScenarioError(source, f"lead.points[{i}].t_s", "times must be strictly ascending")
        lim = (-12.0, 12.0) if lead["profile"] == "acceleration" else (0.0, 80.0)
        values.append(_num(p["value"], source, f"lead.points[{i}].value", lo=lim[0], hi=lim[1]))
        times.append(t)
    if times[0] != 0.0:
        raise ScenarioError(source, "lead.points[0].t_s", "the first point must be at t_s = 0")
    return Scenario(
        name=doc["name"], description=desc,
        duration_s=_num(doc["duration_s"], source, "duration_s", lo=0.0, lo_open=True, hi=86400.0),
        friction=_num(doc["friction"], source, "friction", lo=0.0, lo_open=True, hi=1.2),
        gap_m=_num(init["gap_m"], source, "initial.gap_m", lo=0.0, lo_open=True),
        v_host_mps=_num(init["v_host_mps"], source, "initial.v_host_mps", lo=0.0, hi=80.0),
        v_lead_mps=_num(init["v_lead_mps"], source, "initial.v_lead_mps", lo=0.0, hi=80.0),
        a_host_mps2=_accel(init.get("a_host_mps2", 0.0), doc["friction"], source),
        profile=lead["profile"], times_s=tuple(times), values=tuple(values), source=source,
    )


def load(path: str | Path) -> Scenario:
    p = Path(path)
    try:
        text = read_text(p, max_bytes=MAX_SCENARIO_BYTES)
    except InputError as err:
        raise ScenarioError(err.source, err.field, err.problem) from None
    return loads(text, str(p))

"""The repaired spec written as TOML, in the format of ``cageverify/specs/kuutti2021.toml``,
every number exact (a finite decimal, or a ``"p/q"`` string)."""

from __future__ import annotations

import json
from fractions import Fraction

from cageverify.analysis.repair.lp import CageRepair


def toml_number(x: Fraction) -> str:
    """Exact TOML text for a rational: an integer, a finite decimal, or a ``"p/q"`` string."""
    if x.denominator == 1:
        return str(x.numerator)
    d, twos, fives = x.denominator, 0, 0
    while d % 2 == 0:
        d //= 2
        twos += 1
    while d % 5 == 0:
        d //= 5
        fives += 1
    if d != 1:
        return f'"{x.numerator}/{x.denominator}"'
    digits = max(twos, fives)
    scaled = abs(x.numerator) * 10**digits // x.denominator  # exact: the denominator divides 10^digits
    text = str(scaled).rjust(digits + 1, "0")
    return ("-" if x < 0 else "") + text[:-digits] + "." + text[-digits:]


def _toml_string(s: str) -> str:
    return json.dumps(s, ensure_ascii=True)  # JSON string escapes are valid TOML basic-string escapes


def _comment(s: str) -> str:
    return s.replace("\r", " ").replace("\n", " ")


def render_toml(name: str, description: str, cages: list[CageRepair], header: list[str]) -> str:
    lines = [f"# {_comment(h)}" if h else "#" for h in header]
    lines += [f"name = {_toml_string(name)}", f"description = {_toml_string(description)}", ""]
    for c in cages:
        lines += ["[[cage]]", f"name = {_toml_string(c.name)}", f"metric = {_toml_string(c.metric.value)}",
                  f"above = {toml_number(c.above)}", "segments = ["]
        for s in c.segments:
            lines.append(f"  {{ upto = {toml_number(s.upto)}, slope = {toml_number(s.slope)}, "
                         f"intercept = {toml_number(s.intercept)} }},")
        lines += ["]", ""]
    return "\n".join(lines)


__all__ = ["render_toml", "toml_number"]

"""Per-test example budgets relative to the loaded Hypothesis profile.

A test that costs more per example (z3, torch, thousands of exact evaluations)
runs a fraction of the profile's examples, so every profile keeps its meaning
(``dev`` fast, ``thorough`` many) without pinning absolute numbers in tests.
"""

from __future__ import annotations

from hypothesis import settings


def examples(fraction: float, *, minimum: int = 5) -> settings:
    """``settings`` with ``fraction`` of the current profile's ``max_examples``."""
    current = settings.default
    if current is None:  # a profile is always loaded by conftest.py
        raise RuntimeError("no Hypothesis profile loaded")
    return settings(max_examples=max(minimum, int(current.max_examples * fraction)))

"""Hypothesis profiles for the property suites, registered in one place.

Selected by ``HYPOTHESIS_PROFILE``; without it, ``ci`` where the ``CI``
variable is set (Hypothesis' own rule) and ``dev`` elsewhere.

========  =================================================================
profile   use
========  =================================================================
dev       local edit-run loop: few examples, no deadline (a shared 2-core box)
ci        Hypothesis' built-in ``ci`` profile (derandomised, no database, no
          deadline, blob printing) *extended* with more examples
thorough  before a release or after touching the rules: many examples
mutation  bench/mutation.py's runs against mutants: derandomised so a kill is
          reproducible, no shrinking (a kill needs one failure, not the
          smallest), no database (nothing written beside the mutant)
========  =================================================================
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, settings

settings.register_profile("ci", settings.get_profile("ci"), max_examples=200, derandomize=True)
settings.register_profile("dev", max_examples=25, deadline=None)
settings.register_profile("thorough", max_examples=2000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("mutation", settings.get_profile("ci"), max_examples=60,
                          derandomize=True, print_blob=False, database=None,
                          phases=[Phase.explicit, Phase.generate])

PROFILE = os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "dev")
settings.load_profile(PROFILE)

#: set by bench/mutation.py: the directory of the (mutated) cageverify copy that must be imported
EXPECT_ENV = "CAGEVERIFY_EXPECT_PACKAGE_DIR"


def pytest_configure(config: pytest.Config) -> None:
    expected = os.environ.get(EXPECT_ENV)
    if not expected:
        return
    import cageverify

    got = Path(cageverify.__file__).resolve().parent
    if got != Path(expected).resolve():
        raise pytest.UsageError(f"{EXPECT_ENV}: imported cageverify from {got}, expected {expected}")


def pytest_report_header(config: pytest.Config) -> list[str]:
    import cageverify

    return [f"hypothesis profile: {PROFILE}",
            f"cageverify from: {Path(cageverify.__file__).resolve().parent}"]

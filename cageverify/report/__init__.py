"""The safety case: a GSN argument (:mod:`.gsn`) weighed against evidence records
(:mod:`cageverify.evidence`) and rendered to a reproducible PDF (:mod:`.builder`)."""

from cageverify.report.builder import (
    BuildResult,
    CheckResult,
    Provenance,
    RecheckOutcome,
    ReportError,
    build,
    check,
    digest,
    provenance,
    recheck,
)

__all__ = ["BuildResult", "CheckResult", "Provenance", "RecheckOutcome", "ReportError", "build", "check", "digest",
           "provenance", "recheck"]

"""`cageverify prove`: decide every obligation of a cage spec.

The obligations are catalogued in :mod:`~cageverify.prover.obligations`, decided in
:mod:`~cageverify.prover.engine`, proved as a spec in :mod:`~cageverify.prover.proving`
and written and re-checked as ledgers in :mod:`~cageverify.prover.ledger`; this package
re-exports their public names.

>>> from cageverify import prover, spec
>>> report = prover.prove(spec.resolve(None))
>>> report.result("TH.continuity").verdict.value
'refuted'
"""

from __future__ import annotations

from cageverify.prover.engine import ObligationResult, ProofVerdict
from cageverify.prover.ledger import (
    MAX_LEDGER_BYTES,
    MAX_LEDGER_ENTRIES,
    MAX_SMT2_BYTES,
    MAX_SMT2_DEPTH,
    PENDING,
    LedgerCheck,
    ScriptRun,
    check_ledger,
    recover_ledger,
    strip_cross_check,
    write_ledger,
)
from cageverify.prover.proving import ProofReport, prove, smtlib_header

__all__ = ["MAX_LEDGER_BYTES", "MAX_LEDGER_ENTRIES", "MAX_SMT2_BYTES", "MAX_SMT2_DEPTH", "PENDING", "LedgerCheck",
           "ObligationResult", "ProofReport", "ProofVerdict", "ScriptRun", "check_ledger", "prove", "recover_ledger",
           "smtlib_header", "strip_cross_check", "write_ledger"]

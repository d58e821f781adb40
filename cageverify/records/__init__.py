"""Evidence records of the result-producing commands, one function per command.

Each turns what a command computed into an :class:`~cageverify.evidence.Evidence` record with
the id and kind the safety case's catalogue expects, writes it into the evidence folder and
returns it; the conventions every record keeps: docs/records.md.

The modules: ``common`` (what every record shares, :func:`write_record`), ``proofs``
(prove, check-ledger, rss, envelope, repair), ``runs`` (audit, train), ``campaigns``
(naturalistic, adversarial, ncap); this package re-exports their public names.
"""

from __future__ import annotations

from cageverify.records.campaigns import adversarial, naturalistic, ncap
from cageverify.records.common import (
    RecordError,
    evidence_outputs,
    inside_root,
    normalise_command,
    package_dir,
    write_record,
)
from cageverify.records.proofs import check_ledger, envelope, prove, repair, rss
from cageverify.records.runs import TRAIN_OPTIMUM, TRAIN_WINDOW, audit, train

__all__ = ["TRAIN_OPTIMUM", "TRAIN_WINDOW", "RecordError", "adversarial", "audit", "check_ledger", "envelope",
           "evidence_outputs", "inside_root", "naturalistic", "ncap", "normalise_command", "package_dir", "prove",
           "repair", "rss", "train", "write_record"]

"""Evidence records: one JSON file per result-producing run, re-checkable at report time.

A record says what ran (the command line, the versions of cageverify, Python
and the packages that matter, the code version), what it found (a verdict, a
flat dict of named figures, optional named sub-results called *checks*, optional
tables), what it produced (artefacts, each with its SHA-256) and what it was
about (role -> file or folder, each with its SHA-256: the spec, the policy
weights, the config, the code). The safety case (:mod:`cageverify.report`)
cites records by id and recomputes every hash when it is built
(:func:`status`), so a report can never present a result about files that have
changed since, or whose outputs are gone.

Records are deterministic: keys sorted, no timestamp unless one is given
explicitly (``created``), paths relative to a root with ``/`` separators.
The code version is read from ``.git`` *files* (HEAD, refs, the index and loose
objects) without running git, so building a record never touches the repository.

Example (abridged)::

    {
      "schema": 1,
      "id": "EV-prove-kuutti2021",
      "kind": "prove",
      "verdict": "fail",
      "figures": {"proved": 14, "refuted": 1, "counterexample": "TH.continuity: ..."},
      "checks": [{"name": "TH.range", "verdict": "pass", "detail": ""}, ...],
      "artefacts": [{"path": "proofs/kuutti2021/ledger.json", "sha256": "..."}],
      "about": {"spec": {"path": "cageverify/specs/kuutti2021.toml", "sha256": "..."}},
      "run": {"command": ["cageverify", "prove"], "code": {"commit": "...", "dirty": false},
              "versions": {"cageverify": "0.1.0", "python": "3.11.9", "packages": {...}}},
      "recheck": ["cageverify", "prove"]
    }

The package: :mod:`~cageverify.evidence.schema` (the record's data),
:mod:`~cageverify.evidence.fingerprint` (file and folder hashes, digest lists),
:mod:`~cageverify.evidence.gitstate` (the code version), :mod:`~cageverify.evidence.store`
(making and writing records), :mod:`~cageverify.evidence.parsing` (reading one as untrusted
input), :mod:`~cageverify.evidence.recheck` (the commands a recheck may run) and
:mod:`~cageverify.evidence.status` (a record's standing at report time).
"""

from __future__ import annotations

from cageverify.evidence.fingerprint import (
    DIGESTS_KIND,
    Hasher,
    read_digests,
    sha256_file,
    sha256_path,
    write_digests,
)
from cageverify.evidence.gitstate import code_version
from cageverify.evidence.parsing import load, load_dir, parse
from cageverify.evidence.recheck import (
    MAX_RECHECK_ARG_CHARS,
    MAX_RECHECK_ARGS,
    RECHECK_COMMANDS,
    check_recheck,
)
from cageverify.evidence.schema import (
    DEFAULT_PACKAGES,
    ID_RE,
    MAX_DIGESTS_BYTES,
    MAX_RECORD_BYTES,
    SCHEMA,
    Change,
    Check,
    CodeVersion,
    Evidence,
    EvidenceError,
    Figure,
    Fingerprint,
    Kind,
    Run,
    State,
    Status,
    Table,
    Verdict,
)
from cageverify.evidence.status import missing, status
from cageverify.evidence.store import dumps, make, packages_versions, record_path, write, write_to

__all__ = [
    "DEFAULT_PACKAGES", "DIGESTS_KIND", "ID_RE", "MAX_DIGESTS_BYTES", "MAX_RECHECK_ARGS",
    "MAX_RECHECK_ARG_CHARS", "MAX_RECORD_BYTES", "RECHECK_COMMANDS", "SCHEMA", "Change", "Check",
    "CodeVersion", "Evidence", "EvidenceError", "Figure", "Fingerprint", "Hasher", "Kind", "Run",
    "State", "Status", "Table", "Verdict", "check_recheck", "code_version", "dumps", "load",
    "load_dir", "make", "missing", "packages_versions", "parse", "read_digests", "record_path",
    "sha256_file", "sha256_path", "status", "write", "write_digests", "write_to",
]

"""A record's standing at report time, recomputed from the files now under the root.
"""

from __future__ import annotations

from pathlib import Path

from cageverify.evidence.fingerprint import Hasher, read_digests
from cageverify.evidence.schema import Change, Evidence, EvidenceError, State, Status, Verdict

# ------------------------------------------------------------------ status at report time


def missing(evidence_id: str, reason: str = "no evidence record") -> Status:
    """The status of an evidence id that has no record."""
    return Status(evidence_id, State.MISSING, (reason,))


def status(evidence: Evidence, root: str | Path, *, hasher: Hasher | None = None) -> Status:
    """Recompute a record's standing from the files now under ``root``.

    missing: an artefact or an 'about' file is gone; stale: one's hash changed
    (each named with old and new hash); otherwise the recorded verdict decides:
    pass -> supported, fail -> failed (with the counterexample or reason if the
    record gives one), inconclusive -> inconclusive.
    """
    h = hasher or Hasher()
    root_p = Path(root)
    changes: list[Change] = []
    unreadable: list[str] = []
    notes: list[str] = []
    for a in evidence.artefacts:
        cur = h(root_p / a.path)
        if cur != a.sha256:
            changes.append(Change("artefact", a.path, a.sha256, cur))
        elif a.lists:
            try:
                listed = read_digests(root_p / a.path)
            except EvidenceError as e:
                unreadable.append(f"digest list {a.path} cannot be read: {e.problem}")
                continue
            absent = 0
            for path, sha in listed:
                now = h(root_p / path)
                if now is None:
                    absent += 1
                elif now != sha:
                    changes.append(Change("listed", path, sha, now, a.path))
            if absent:
                notes.append(f"{absent} of {len(listed)} files listed in {a.path} are not present "
                             "(not kept in the repository; each is checked against its digest when "
                             "regenerated)")
    for role, fp in evidence.about.items():
        cur = h(root_p / fp.path)
        if cur != fp.sha256:
            changes.append(Change(role, fp.path, fp.sha256, cur))
    if changes or unreadable:
        gone = unreadable or any(c.current is None and c.role != "listed" for c in changes)
        state = State.MISSING if gone else State.STALE
        return Status(evidence.id, state, (*unreadable, *(c.describe() for c in changes)), tuple(changes),
                      evidence.verdict, tuple(notes))
    if evidence.verdict is Verdict.PASS:
        return Status(evidence.id, State.SUPPORTED, (), (), evidence.verdict, tuple(notes))
    detail = evidence.failure_detail()
    state = State.FAILED if evidence.verdict is Verdict.FAIL else State.INCONCLUSIVE
    reason = f"verdict {evidence.verdict.value}" + (f": {detail}" if detail else "")
    return Status(evidence.id, state, (reason,), (), evidence.verdict, tuple(notes))

"""Where a safety case's evidence comes from: one clean commit, whose date is the case's
issue date, or the reasons it does not come from one."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from cageverify import evidence as ev


@dataclass(frozen=True)
class Provenance:
    """Where the evidence comes from: one commit (and its date, the case's issue date),
    or the problems that leave the case without an issue date."""

    commit: str | None = None
    date: str | None = None  # the commit's committer date, ISO 8601
    problems: tuple[str, ...] = ()

    @property
    def issue_date(self) -> str | None:
        """YYYY-MM-DD: the date of the one clean commit all evidence comes from."""
        return self.date[:10] if self.date is not None and self.commit is not None and not self.problems else None


def provenance(records: Mapping[str, ev.Evidence]) -> Provenance:
    """The commit all ``records`` come from, and every reason they do not come from one clean commit."""
    if not records:
        return Provenance(problems=("no evidence record: nothing to date the case by",))
    by_commit: dict[str, list[str]] = {}
    for rid, rec in sorted(records.items()):
        by_commit.setdefault(rec.run.code.commit, []).append(rid)
    problems: list[str] = []
    if len(by_commit) > 1:
        problems.append(f"the evidence comes from {len(by_commit)} commits: " + "; ".join(
            f"{c[:12]} ({', '.join(ids)})" for c, ids in sorted(by_commit.items(), key=lambda x: x[1][0])))
    unknown = by_commit.get("unknown", [])
    if unknown:
        problems.append(f"not run in a git checkout (commit unknown): {', '.join(unknown)}")
    dirty = [rid for rid, rec in sorted(records.items()) if rec.run.code.dirty is True]
    if dirty:
        problems.append(f"run on a dirty tree (tracked files differed from the commit): {', '.join(dirty)}")
    undetermined = [rid for rid, rec in sorted(records.items()) if rec.run.code.dirty is None]
    if undetermined:
        problems.append(f"whether the tree was clean is not recorded: {', '.join(undetermined)}")
    commit = next(iter(by_commit)) if len(by_commit) == 1 and not unknown else None
    dates = {rec.run.code.date for rec in records.values()}
    date = next(iter(dates)) if commit is not None and len(dates) == 1 else None
    if commit is not None and date is None:
        undated = [rid for rid, rec in sorted(records.items()) if rec.run.code.date is None]
        problems.append("the date of the commit is not recorded"
                        + (f" (records made before cageverify recorded it): {', '.join(undated)}" if undated else ""))
    return Provenance(commit, date, tuple(problems))

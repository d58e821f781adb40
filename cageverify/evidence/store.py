"""Making records and writing them into an evidence folder (atomically, keys sorted).
"""

from __future__ import annotations

import json
import math
import numbers
import platform
from collections.abc import Iterable, Mapping, Sequence
from importlib import metadata
from pathlib import Path

from cageverify import __version__
from cageverify.evidence.fingerprint import read_digests, relative_path, sha256_path
from cageverify.evidence.gitstate import code_version
from cageverify.evidence.schema import (
    DEFAULT_PACKAGES,
    ID_RE,
    Check,
    CodeVersion,
    Evidence,
    EvidenceError,
    Figure,
    Fingerprint,
    Kind,
    Run,
    Table,
    Verdict,
    json_value,
)
from cageverify.io import atomic_write_text

# ------------------------------------------------------------------ making records




def _figure(name: str, value: object, source: str | None = None) -> Figure:
    if isinstance(value, bool | str):
        return value
    if isinstance(value, numbers.Integral):  # numpy integers too
        return int(value)
    if isinstance(value, numbers.Real):
        f = float(value)
        if not math.isfinite(f):
            raise EvidenceError(source, f"figures.{name}", f"not a finite number: {value}")
        return f
    raise EvidenceError(source, f"figures.{name}",
                        f"must be a number or a string, not {type(value).__name__}")


def packages_versions(names: Iterable[str] = DEFAULT_PACKAGES) -> dict[str, str]:
    """Installed versions of ``names`` (those not installed are left out)."""
    out: dict[str, str] = {}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            continue
    return out


def make(*, id: str, kind: Kind | str, command: Sequence[str], verdict: Verdict | str,
         root: str | Path, figures: Mapping[str, object] | None = None,
         checks: Sequence[Check] = (), tables: Sequence[Table] = (),
         artefacts: Sequence[str | Path] = (), captions: Mapping[str, str] | None = None,
         about: Mapping[str, str | Path] | None = None, recheck: Sequence[str] | None = None,
         title: str = "", created: str | None = None,
         packages: Iterable[str] = DEFAULT_PACKAGES, code: CodeVersion | None = None,
         digest_lists: Sequence[str | Path] = (), budgets: Mapping[str, object] | None = None,
         reproducible: bool = True, outputs: Iterable[str] = ()) -> Evidence:
    """Make a record, hashing every artefact and 'about' file now.

    Paths may be absolute or relative to ``root`` and must lie inside it; they are
    stored relative to it. ``captions`` maps an artefact path (as given) to the
    caption of its figure in the report; ``digest_lists`` names the artefacts that
    are digest lists (:func:`write_digests`). ``recheck`` defaults to ``command``.
    ``budgets`` are the work budgets the run used (a JSON object), ``reproducible``
    False when a wall-clock guard cut a verdict short. ``code`` defaults to
    :func:`code_version` of ``root``, where the artefacts and ``outputs`` (paths
    relative to the root that evidence runs rewrite) do not make the tree dirty.
    """
    root_p = Path(root)
    if not ID_RE.match(id):
        raise EvidenceError(None, "id", f"{id!r} is not an evidence id (EV-<letters, digits, . _ ->)")
    try:
        kind_v = kind if isinstance(kind, Kind) else Kind(kind)
    except ValueError:
        raise EvidenceError(None, "kind", f"unknown kind {kind!r} "
                            f"(known: {', '.join(k.value for k in Kind)})") from None
    try:
        verdict_v = verdict if isinstance(verdict, Verdict) else Verdict(verdict)
    except ValueError:
        raise EvidenceError(None, "verdict", f"{verdict!r} is not pass, fail or inconclusive") from None
    captions = dict(captions or {})
    lists = {relative_path(x, root_p, "digest_lists")[0] for x in digest_lists}
    arts: list[Fingerprint] = []
    for a in artefacts:
        rel, full = relative_path(a, root_p, "artefacts")
        if rel in lists:
            read_digests(full)  # a digest list that cannot be read is refused now, not at report time
        arts.append(Fingerprint(rel, sha256_path(full),
                                captions.get(str(a), captions.get(rel, "")), rel in lists))
    unlisted = sorted(lists - {a.path for a in arts})
    if unlisted:
        raise EvidenceError(unlisted[0], "digest_lists", "not one of the artefacts")
    budgets_v = json_value(dict(budgets or {}), "budgets")
    abouts: dict[str, Fingerprint] = {}
    for role, p in sorted((about or {}).items()):
        if not role:
            raise EvidenceError(None, "about", "a role must be a non-empty name")
        rel, full = relative_path(p, root_p, f"about.{role}")
        abouts[role] = Fingerprint(rel, sha256_path(full))
    figs = {str(k): _figure(str(k), v) for k, v in sorted((figures or {}).items())}
    return Evidence(
        id=id, kind=kind_v, verdict=verdict_v, title=title, figures=figs,
        checks=tuple(checks), tables=tuple(tables), artefacts=tuple(arts), about=abouts,
        run=Run(tuple(command), __version__, platform.python_version(),
                packages_versions(packages),
                code if code is not None else code_version(root_p, ignore=[*outputs, *(a.path for a in arts)])),
        recheck=tuple(recheck if recheck is not None else command), created=created, budgets=budgets_v,
        reproducible=bool(reproducible))


def dumps(evidence: Evidence) -> str:
    """The record's canonical JSON text (sorted keys, two-space indent, final newline)."""
    return json.dumps(evidence.to_json(), sort_keys=True, indent=2, ensure_ascii=False,
                      allow_nan=False) + "\n"


def write(path: str | Path, evidence: Evidence) -> Path:
    """Write the record atomically to ``path``."""
    atomic_write_text(path, dumps(evidence))
    return Path(path)


def record_path(evidence_dir: str | Path, evidence_id: str) -> Path:
    """Where a record lives in an evidence folder: ``<dir>/<id>.json``."""
    return Path(evidence_dir) / f"{evidence_id}.json"


def write_to(evidence_dir: str | Path, evidence: Evidence) -> Path:
    """Write the record into an evidence folder under its id."""
    return write(record_path(evidence_dir, evidence.id), evidence)

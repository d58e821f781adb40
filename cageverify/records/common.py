"""What every evidence record shares: where the package's code lies and which of it a record
is about, the spec a record cites, a command's JSON output read as untrusted input, and
:func:`write_record` (docs/records.md)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import cageverify
from cageverify import evidence as ev
from cageverify.campaign.results import MAX_RESULT_BYTES
from cageverify.campaign.results import read_result_json as read_document
from cageverify.errors import InputError, InternalError
from cageverify.evidence import Check, Evidence, Kind, Table, Verdict

if TYPE_CHECKING:
    from cageverify.spec import CageSpec


class RecordError(InputError):
    """A record that cannot be made from what the command left (exit code 2)."""


def package_dir() -> Path:
    """The folder of the running cageverify package: where its code is fingerprinted."""
    import cageverify

    return Path(cageverify.__file__).resolve().parent


def normalise_command(command: Sequence[str]) -> tuple[str, ...]:
    """The argv as recorded: the program is ``cageverify`` when it is the console
    script or the module (``.../bin/cageverify``, ``python -m cageverify.cli``:
    ``.../cageverify/cli/__main__.py``; ``.../cageverify/cli.py`` before the CLI was a package)."""
    argv = [str(a) for a in command]
    if not argv:
        raise RecordError(None, "command", "empty command line")
    p = Path(argv[0])
    if p.name in ("cageverify", "cageverify.exe") or (
            p.name in ("cli.py", "__main__.py") and p.parent.name == "cageverify") or (
            p.name == "__main__.py" and p.parent.name == "cli" and p.parent.parent.name == "cageverify"):
        argv[0] = "cageverify"
    return tuple(argv)


def root_folder() -> Path:
    """The root every record is made in: the current folder (the checkout)."""
    return Path.cwd()


def inside_root(path: str | Path, root: Path, what: str) -> Path:
    """``path`` (relative to the root, or absolute) resolved; a RecordError naming it
    unless it exists inside the root."""
    p = Path(path)
    full = (p if p.is_absolute() else root / p).resolve()
    if not full.is_relative_to(root.resolve()):
        raise RecordError(str(path), what, f"not inside the root {root} (records name files relative to "
                          "the folder the command runs in: run it from the checkout)")
    if not full.exists():
        raise RecordError(str(path), what, "does not exist: cannot fingerprint it")
    return full


def code_roles(*modules: ModuleType, init_of: Sequence[ModuleType] = ()) -> dict[str, Path]:
    """``code.<name>`` -> where each module lies in the package (under :func:`package_dir`):
    a module's file (cageverify.sim.dynamics -> code.sim.dynamics, ``sim/dynamics.py``), a
    package's folder (cageverify.prover -> code.prover, ``prover``), and for a package in
    ``init_of`` its ``__init__.py`` alone (code.prover.__init__, ``prover/__init__.py``).

    The code a record is about is named by module, never by a path string: a module that
    moves takes its role along (a module that becomes a package cites its folder), and one
    that is gone fails where it is imported, never leaving a record about nothing."""
    running = Path(cageverify.__file__).resolve().parent
    base = package_dir()
    out: dict[str, Path] = {}
    for m, whole in [*((m, True) for m in modules), *((m, False) for m in init_of)]:
        package = hasattr(m, "__path__")
        if not whole and not package:
            raise InternalError(f"init_of takes packages, and {m.__name__} is a module")
        if m.__file__ is None:
            raise InternalError(f"module {m.__name__} has no file to fingerprint")
        file = Path(m.__file__).resolve()
        where = file.parent if whole and package else file
        try:
            rel = where.relative_to(running).as_posix()
        except ValueError:
            raise InternalError(f"module {m.__name__} ({where}) is not part of the running cageverify "
                                f"package ({running})") from None
        name = rel.removesuffix(".py").replace("/", ".")
        out[f"code.{name}"] = base / rel
    return out


def package_path(*parts: str) -> Path:
    """A file or folder of the package, where :func:`package_dir` says it lies."""
    return package_dir().joinpath(*parts)


def resolve_spec(spec: CageSpec | str | Path | None) -> CageSpec:
    """A spec as :func:`cageverify.spec.resolve` gives it, a bundled name read from
    :func:`package_dir` (where the record fingerprints the package)."""
    from cageverify import spec as specmod

    if not (isinstance(spec, str | Path) or spec is None):
        return spec
    name = specmod.BUNDLED_DEFAULT if spec is None else str(spec)
    if (spec is None or (isinstance(spec, str) and not Path(spec).exists() and "/" not in spec
                         and not spec.endswith(".toml"))):
        bundled = package_dir() / "specs" / f"{name}.toml"
        if bundled.is_file():
            return specmod.load(bundled)
    return specmod.resolve(spec)


def spec_file(spec: CageSpec) -> Path:
    """The file a spec was loaded from, still holding the bytes that were loaded."""
    p = Path(spec.source)
    if not p.is_file():
        raise RecordError(spec.source, "spec", "the spec file is gone: cannot fingerprint it")
    now = ev.sha256_file(p)
    if now != spec.sha256:
        raise RecordError(spec.source, "spec", f"changed since it was loaded (sha256 {now[:12]}, "
                          f"loaded {spec.sha256[:12]})")
    return p


def check_same_spec(spec: CageSpec, recorded_sha: object, source: str | Path) -> None:
    """A RecordError naming ``source`` unless its results are about ``spec`` (by SHA-256)."""
    if recorded_sha != spec.sha256:
        raise RecordError(source, "spec", f"the results are about a spec with sha256 {str(recorded_sha)[:12]}, "
                          f"not {spec.name} ({spec.sha256[:12]})")


def evidence_outputs(evidence_dir: str | Path, root: Path) -> list[str]:
    """What evidence runs rewrite, relative to ``root``: the evidence folder and every
    artefact of a record in it. A run of ``make evidence`` rewrites them one command after
    another, so they never make the tree dirty for a later record (records that cannot be
    read are left to the report, which names them)."""
    d = Path(evidence_dir)
    full = (d if d.is_absolute() else root / d).resolve()
    out: list[str] = []
    if full.is_relative_to(root.resolve()):
        out.append(full.relative_to(root.resolve()).as_posix())
    for f in sorted(full.glob("*.json")) if full.is_dir() else []:
        try:
            rec = ev.load(f)
        except InputError:
            continue
        out += [a.path for a in rec.artefacts]
    return out


def write_record(evidence_dir: str | Path, *, id: str, kind: Kind, command: Sequence[str], verdict: Verdict,
                 title: str, about: Mapping[str, str | Path], figures: Mapping[str, object] | None = None,
                 checks: Sequence[Check] = (), tables: Sequence[Table] = (),
                 artefacts: Sequence[str | Path] = (), captions: Mapping[str, str] | None = None,
                 digest_lists: Sequence[str | Path] = (), budgets: Mapping[str, object] | None = None,
                 reproducible: bool = True) -> Evidence:
    """Make a record rooted at the current folder (every path inside it), with
    ``recheck`` = ``command`` (normalised), and write it into ``evidence_dir``.

    ``budgets`` (the work budgets the run used, a JSON object) and ``reproducible``
    (False when a wall-clock guard cut a verdict short) are stored as given; the
    code version ignores :func:`evidence_outputs`."""
    root = root_folder()
    for a in artefacts:
        inside_root(a, root, "artefacts")
    for role, p in about.items():
        inside_root(p, root, f"about.{role}")
    caps = {str(k): v for k, v in (captions or {}).items()}
    argv = normalise_command(command)
    rec = ev.make(id=id, kind=kind, command=argv, recheck=argv, verdict=verdict, root=root, title=title,
                  figures=figures, checks=checks, tables=tables, artefacts=artefacts, captions=caps,
                  about=about, digest_lists=digest_lists, budgets=budgets, reproducible=reproducible,
                  outputs=evidence_outputs(evidence_dir, root))
    ev.write_to(evidence_dir, rec)
    return rec




def read_result_json(path: Path, what: str) -> Any:
    """A command's JSON output, read as untrusted input (:func:`cageverify.campaign.results.read_result_json`),
    a problem with it a :class:`RecordError`."""
    try:
        return read_document(path, what)
    except InputError as e:
        raise RecordError(e.source, e.field, e.problem) from None


def campaign_manifest(out: Path) -> list[Path]:
    """A campaign's manifest (``campaign.json``: every shard's digest), when it wrote one."""
    return [out / "campaign.json"] if (out / "campaign.json").is_file() else []


__all__ = ["MAX_RESULT_BYTES", "RecordError", "campaign_manifest", "check_same_spec", "code_roles",
           "evidence_outputs", "inside_root", "normalise_command", "package_dir", "package_path",
           "read_result_json", "resolve_spec", "root_folder", "spec_file", "write_record"]

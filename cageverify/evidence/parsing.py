"""Reading a record as untrusted input: every field checked, every problem an
:class:`~cageverify.evidence.schema.EvidenceError` naming the file and the field.
"""

from __future__ import annotations

import datetime
import math
import os
from pathlib import Path
from typing import Any

from cageverify.errors import InputError
from cageverify.evidence.schema import (
    ID_RE,
    MAX_RECORD_BYTES,
    SCHEMA,
    SHA_RE,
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
from cageverify.io import loads_json, read_text

# ------------------------------------------------------------------ loading records


class FieldReader:
    """Typed access to a JSON object, every problem an :class:`EvidenceError` naming the field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, fieldname: str | None, problem: str) -> EvidenceError:
        return EvidenceError(self.source, fieldname, problem)

    def obj(self, value: object, name: str, required: set[str], optional: set[str]) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(name or None, f"must be an object, not {json_type(value)}")
        missing = sorted(required - value.keys())
        if missing:
            raise self.fail(_join(name, missing[0]), "missing")
        unknown = sorted(value.keys() - required - optional)
        if unknown:
            raise self.fail(_join(name, unknown[0]), "unknown key (allowed: "
                            f"{', '.join(sorted(required | optional))})")
        return value

    def str_(self, value: object, name: str, *, empty: bool = True) -> str:
        if not isinstance(value, str):
            raise self.fail(name, f"must be a string, not {json_type(value)}")
        if not empty and not value:
            raise self.fail(name, "must not be empty")
        return value

    def argv(self, value: object, name: str) -> tuple[str, ...]:
        if not isinstance(value, list):
            raise self.fail(name, f"must be a list of strings, not {json_type(value)}")
        return tuple(self.str_(v, f"{name}[{i}]") for i, v in enumerate(value))

    def sha(self, value: object, name: str) -> str:
        s = self.str_(value, name)
        if not SHA_RE.match(s):
            raise self.fail(name, f"{s!r} is not a SHA-256 (64 lower-case hex digits)")
        return s

    def relpath(self, value: object, name: str) -> str:
        s = self.str_(value, name, empty=False)
        p = Path(s)
        if p.is_absolute() or "\\" in s or ".." in p.parts:
            raise self.fail(name, f"{s!r} must be a relative path inside the root, with / separators")
        return s

    def fingerprint(self, value: object, name: str, caption: bool = False) -> Fingerprint:
        d = self.obj(value, name, {"path", "sha256"}, {"caption", "lists"} if caption else set())
        lists = d.get("lists", False)
        if not isinstance(lists, bool):
            raise self.fail(f"{name}.lists", f"must be true or false, not {json_type(lists)}")
        return Fingerprint(self.relpath(d["path"], f"{name}.path"), self.sha(d["sha256"], f"{name}.sha256"),
                           self.str_(d.get("caption", ""), f"{name}.caption"), lists)

    def figure(self, value: object, name: str) -> Figure:
        if isinstance(value, bool | int | str):
            return value
        if isinstance(value, float) and math.isfinite(value):
            return value
        raise self.fail(name, f"must be a number or a string, not {json_type(value)}")

    def enum(self, cls: type[Kind] | type[Verdict], value: object, name: str) -> Any:
        s = self.str_(value, name)
        try:
            return cls(s)
        except ValueError:
            raise self.fail(name, f"{s!r} is not one of {', '.join(m.value for m in cls)}") from None


def json_type(value: object) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean",
            int: "a number", float: "a number", type(None): "null"}.get(type(value), type(value).__name__)


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


_TOP_REQUIRED = {"schema", "id", "kind", "verdict", "run", "artefacts", "about", "recheck"}
_TOP_OPTIONAL = {"title", "figures", "checks", "tables", "created", "budgets", "reproducible"}


def parse(doc: object, source: str) -> Evidence:
    """A record from its decoded JSON; ``source`` names it in errors."""
    r = FieldReader(source)
    if isinstance(doc, dict) and "schema" in doc and doc["schema"] != SCHEMA:
        raise r.fail("schema", f"unsupported schema {doc['schema']!r} (this cageverify reads {SCHEMA})")
    d = r.obj(doc, "", _TOP_REQUIRED, _TOP_OPTIONAL)
    ev_id = r.str_(d["id"], "id")
    if not ID_RE.match(ev_id):
        raise r.fail("id", f"{ev_id!r} is not an evidence id (EV-<letters, digits, . _ ->)")
    figures_raw = d.get("figures", {})
    if not isinstance(figures_raw, dict):
        raise r.fail("figures", f"must be an object, not {json_type(figures_raw)}")
    figures = {k: r.figure(v, f"figures.{k}") for k, v in figures_raw.items()}
    checks_raw = d.get("checks", [])
    if not isinstance(checks_raw, list):
        raise r.fail("checks", f"must be a list, not {json_type(checks_raw)}")
    checks = []
    for i, c in enumerate(checks_raw):
        cd = r.obj(c, f"checks[{i}]", {"name", "verdict"}, {"detail"})
        checks.append(Check(r.str_(cd["name"], f"checks[{i}].name", empty=False),
                            r.enum(Verdict, cd["verdict"], f"checks[{i}].verdict"),
                            r.str_(cd.get("detail", ""), f"checks[{i}].detail")))
    names = [c.name for c in checks]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise r.fail("checks", f"check {dup!r} appears twice")
    tables_raw = d.get("tables", [])
    if not isinstance(tables_raw, list):
        raise r.fail("tables", f"must be a list, not {json_type(tables_raw)}")
    tables = []
    for i, t in enumerate(tables_raw):
        td = r.obj(t, f"tables[{i}]", {"title", "columns", "rows"}, set())
        cols = r.argv(td["columns"], f"tables[{i}].columns")
        rows_raw = td["rows"]
        if not isinstance(rows_raw, list):
            raise r.fail(f"tables[{i}].rows", f"must be a list, not {json_type(rows_raw)}")
        rows = []
        for j, row in enumerate(rows_raw):
            if not isinstance(row, list) or len(row) != len(cols):
                raise r.fail(f"tables[{i}].rows[{j}]", f"must be a list of {len(cols)} values")
            rows.append(tuple(r.figure(v, f"tables[{i}].rows[{j}][{k}]") for k, v in enumerate(row)))
        tables.append(Table(r.str_(td["title"], f"tables[{i}].title"), cols, tuple(rows)))
    arts_raw = d["artefacts"]
    if not isinstance(arts_raw, list):
        raise r.fail("artefacts", f"must be a list, not {json_type(arts_raw)}")
    arts = tuple(r.fingerprint(a, f"artefacts[{i}]", caption=True) for i, a in enumerate(arts_raw))
    about_raw = d["about"]
    if not isinstance(about_raw, dict):
        raise r.fail("about", f"must be an object, not {json_type(about_raw)}")
    about = {role: r.fingerprint(fp, f"about.{role}") for role, fp in about_raw.items()}
    run_d = r.obj(d["run"], "run", {"command", "versions", "code"}, set())
    ver = r.obj(run_d["versions"], "run.versions", {"cageverify", "python", "packages"}, set())
    pk = ver["packages"]
    if not isinstance(pk, dict):
        raise r.fail("run.versions.packages", f"must be an object, not {json_type(pk)}")
    code_d = r.obj(run_d["code"], "run.code", {"commit", "dirty"}, {"date"})
    dirty = code_d["dirty"]
    if dirty is not None and not isinstance(dirty, bool):
        raise r.fail("run.code.dirty", f"must be true, false or null, not {json_type(dirty)}")
    date = code_d.get("date")
    if date is not None:
        date = r.str_(date, "run.code.date", empty=False)
        try:
            datetime.datetime.fromisoformat(date)
        except ValueError:
            raise r.fail("run.code.date", f"{date!r} is not an ISO 8601 date and time") from None
    created = d.get("created")
    if created is not None:
        created = r.str_(created, "created")
    budgets = d.get("budgets", {})
    if not isinstance(budgets, dict):
        raise r.fail("budgets", f"must be an object, not {json_type(budgets)}")
    budgets = json_value(budgets, "budgets", source)
    reproducible = d.get("reproducible", True)
    if not isinstance(reproducible, bool):
        raise r.fail("reproducible", f"must be true or false, not {json_type(reproducible)}")
    run = Run(r.argv(run_d["command"], "run.command"),
              r.str_(ver["cageverify"], "run.versions.cageverify"),
              r.str_(ver["python"], "run.versions.python"),
              {k: r.str_(v, f"run.versions.packages.{k}") for k, v in pk.items()},
              CodeVersion(r.str_(code_d["commit"], "run.code.commit"), dirty, date))
    return Evidence(id=ev_id, kind=r.enum(Kind, d["kind"], "kind"),
                    verdict=r.enum(Verdict, d["verdict"], "verdict"), run=run,
                    title=r.str_(d.get("title", ""), "title"), figures=figures,
                    checks=tuple(checks), tables=tuple(tables), artefacts=arts, about=about,
                    recheck=r.argv(d["recheck"], "recheck"), created=created, budgets=budgets,
                    reproducible=reproducible)


def load(path: str | Path) -> Evidence:
    """Read a record; a file that is absent, not JSON or not a valid record is an EvidenceError."""
    path = Path(path)
    if not os.path.lexists(path):
        raise EvidenceError(path, None, "no such evidence record")
    try:
        text = read_text(path, None, max_bytes=MAX_RECORD_BYTES)
    except InputError as e:
        raise EvidenceError(path, e.field, e.problem) from None
    try:
        doc = loads_json(text, path)
    except InputError as e:
        raise EvidenceError(path, None, e.problem.replace("not valid JSON", "not JSON", 1)) from None
    return parse(doc, str(path))


def load_dir(evidence_dir: str | Path) -> dict[str, Evidence]:
    """Every record ``<id>.json`` in a folder, by id (an absent folder holds none)."""
    d = Path(evidence_dir)
    if not d.is_dir():
        if d.exists():
            raise EvidenceError(d, None, "not a folder")
        return {}
    out: dict[str, Evidence] = {}
    for p in sorted(d.glob("*.json")):
        ev = load(p)
        if ev.id != p.stem:
            raise EvidenceError(p, "id", f"record id {ev.id!r} does not match its file name "
                                f"(expected {p.stem!r})")
        out[ev.id] = ev
    return out

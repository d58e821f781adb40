"""Evidence records: making, writing, reading, and their standing recomputed from the files."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import struct
import subprocess
import zlib
from pathlib import Path
from typing import Any

import pytest

from cageverify import evidence as ev
from cageverify.errors import InputError
from cageverify.evidence import fingerprint, gitstate


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A root with a spec, a policy folder and an artefact."""
    (tmp_path / "spec.toml").write_text('name = "x"\n', encoding="utf-8")
    (tmp_path / "policy").mkdir()
    (tmp_path / "policy" / "weights.bin").write_bytes(b"\x00\x01\x02")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "ledger.json").write_text('{"a": 1}\n', encoding="utf-8")
    return tmp_path


def _record(root: Path, **kw: object) -> ev.Evidence:
    args: dict[str, object] = {
        "id": "EV-prove-x", "kind": "prove", "command": ["cageverify", "prove", "spec.toml"],
        "verdict": "pass", "root": root, "figures": {"proved": 3, "seconds": 0.25},
        "artefacts": ["out/ledger.json"], "about": {"spec": "spec.toml", "policy": "policy"},
        "code": ev.CodeVersion("0" * 40, False), "packages": ("numpy",)}
    args.update(kw)
    return ev.make(**args)  # type: ignore[arg-type]


# ------------------------------------------------------------------ making and writing


def test_make_hashes_artefacts_and_about_files_relative_to_the_root(tree: Path) -> None:
    rec = _record(tree)
    assert [a.path for a in rec.artefacts] == ["out/ledger.json"]
    assert rec.artefacts[0].sha256 == _sha(b'{"a": 1}\n')
    assert rec.about["spec"].path == "spec.toml"
    assert rec.about["spec"].sha256 == _sha(b'name = "x"\n')
    # a folder's fingerprint is over its files' hashes and relative paths
    weights = _sha(b"\x00\x01\x02")
    expected = _sha(f"{weights}  weights.bin\n".encode())
    assert rec.about["policy"].sha256 == expected
    assert rec.recheck == ("cageverify", "prove", "spec.toml")  # defaults to the command
    assert rec.run.cageverify and rec.run.python.count(".") == 2


def test_absolute_paths_inside_the_root_are_stored_relative(tree: Path) -> None:
    rec = _record(tree, artefacts=[tree / "out" / "ledger.json"], about={"spec": tree / "spec.toml"})
    assert rec.artefacts[0].path == "out/ledger.json"
    assert rec.about["spec"].path == "spec.toml"


def test_json_is_deterministic_sorted_and_has_no_timestamp_unless_given(tree: Path) -> None:
    a, b = ev.dumps(_record(tree)), ev.dumps(_record(tree))
    assert a == b
    doc = json.loads(a)
    assert list(doc) == sorted(doc)
    assert doc["created"] is None
    assert doc["schema"] == ev.SCHEMA
    fixed = json.loads(ev.dumps(_record(tree, created="2024-01-02T03:04:05Z")))
    assert fixed["created"] == "2024-01-02T03:04:05Z"


def test_write_then_load_gives_the_same_record(tree: Path) -> None:
    rec = _record(tree, checks=[ev.Check("TH.range", ev.Verdict.PASS),
                                ev.Check("TH.continuity", ev.Verdict.FAIL, "TH.metric=8/5, left=1/5, right=0")],
                  tables=[ev.Table("Table 3", ("metric", "value"), (("min TH [s]", 1.5), ("collisions", 0)))],
                  captions={"out/ledger.json": "the ledger"})
    path = ev.write_to(tree / "evidence", rec)
    assert path == tree / "evidence" / "EV-prove-x.json"
    back = ev.load(path)
    assert back == rec
    assert ev.dumps(back) == path.read_text(encoding="utf-8")
    assert back.artefacts[0].caption == "the ledger"


def test_write_replaces_atomically_and_leaves_no_temporary_file(tree: Path) -> None:
    path = tree / "evidence" / "EV-prove-x.json"
    ev.write(path, _record(tree))
    ev.write(path, _record(tree, verdict="fail"))
    assert ev.load(path).verdict is ev.Verdict.FAIL
    assert sorted(p.name for p in path.parent.iterdir()) == ["EV-prove-x.json"]


@pytest.mark.parametrize(("kw", "field"), [
    ({"id": "prove-x"}, "id"),
    ({"kind": "astrology"}, "kind"),
    ({"verdict": "maybe"}, "verdict"),
    ({"figures": {"x": float("nan")}}, "figures.x"),
    ({"figures": {"x": [1, 2]}}, "figures.x"),
    ({"artefacts": ["out/absent.json"]}, "artefacts"),
    ({"about": {"spec": "/etc/hostname"}}, "about.spec"),
])
def test_make_refuses_bad_arguments_naming_the_field(tree: Path, kw: dict[str, object], field: str) -> None:
    with pytest.raises(ev.EvidenceError) as e:
        _record(tree, **kw)
    assert e.value.field == field


def test_numpy_numbers_are_stored_as_json_numbers(tree: Path) -> None:
    import numpy as np

    rec = _record(tree, figures={"n": np.int64(3), "x": np.float64(0.5), "ok": True})
    assert rec.figures == {"n": 3, "x": 0.5, "ok": True}
    assert type(rec.figures["n"]) is int and type(rec.figures["x"]) is float
    assert json.loads(ev.dumps(rec))["figures"] == {"n": 3, "ok": True, "x": 0.5}


@pytest.mark.parametrize(("code", "verdict"), [(0, ev.Verdict.PASS), (1, ev.Verdict.FAIL),
                                               (2, ev.Verdict.INCONCLUSIVE), (3, ev.Verdict.INCONCLUSIVE)])
def test_exit_codes_map_to_verdicts(code: int, verdict: ev.Verdict) -> None:
    assert ev.Verdict.from_exit_code(code) is verdict


# ------------------------------------------------------------------ reading bad records


def _good_doc(tree: Path) -> dict[str, object]:
    return json.loads(ev.dumps(_record(tree)))  # type: ignore[no-any-return]


@pytest.mark.parametrize(("edit", "field", "problem"), [
    (lambda d: d.pop("verdict"), "verdict", "missing"),
    (lambda d: d.update(verdict="maybe"), "verdict", "is not one of"),
    (lambda d: d.update(kind="astrology"), "kind", "is not one of"),
    (lambda d: d.update(schema=99), "schema", "unsupported schema"),
    (lambda d: d.update(extra=1), "extra", "unknown key"),
    (lambda d: d["artefacts"][0].update(sha256="abc"), "artefacts[0].sha256", "is not a SHA-256"),
    (lambda d: d["artefacts"][0].update(path="/abs/x"), "artefacts[0].path", "relative path"),
    (lambda d: d["about"]["spec"].update(path="../outside"), "about.spec.path", "relative path"),
    (lambda d: d["figures"].update(x={"a": 1}), "figures.x", "number or a string"),
    (lambda d: d["run"].update(command="cageverify prove"), "run.command", "list of strings"),
    (lambda d: d["run"]["code"].update(dirty="yes"), "run.code.dirty", "true, false or null"),
    (lambda d: d.update(checks=[{"name": "a", "verdict": "pass"}, {"name": "a", "verdict": "fail"}]),
     "checks", "appears twice"),
    (lambda d: d.update(tables=[{"title": "t", "columns": ["a", "b"], "rows": [[1]]}]),
     "tables[0].rows[0]", "list of 2 values"),
])
def test_load_names_the_file_and_field_of_a_bad_record(tree: Path, edit: object, field: str,
                                                       problem: str) -> None:
    doc = _good_doc(tree)
    edit(doc)  # type: ignore[operator]
    path = tree / "bad.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(ev.EvidenceError) as e:
        ev.load(path)
    assert isinstance(e.value, InputError)
    assert e.value.source == str(path)
    assert e.value.field == field
    assert problem in e.value.problem
    assert str(e.value).startswith(f"{path}: {field}: ")


@pytest.mark.parametrize(("text", "problem"), [
    ("{not json", "not JSON"),
    ('{"x": NaN}', "non-finite"),
    ("[]", "must be an object"),
])
def test_load_refuses_text_that_is_not_a_record(tmp_path: Path, text: str, problem: str) -> None:
    path = tmp_path / "r.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ev.EvidenceError, match=problem):
        ev.load(path)


def test_load_of_an_absent_file_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(ev.EvidenceError, match="no such evidence record"):
        ev.load(tmp_path / "nothing.json")


def test_load_dir_requires_the_file_name_to_be_the_id(tree: Path) -> None:
    ev.write(tree / "evidence" / "EV-other.json", _record(tree))
    with pytest.raises(ev.EvidenceError, match="does not match its file name"):
        ev.load_dir(tree / "evidence")
    assert ev.load_dir(tree / "no-such-folder") == {}


# ------------------------------------------------------------------ status


def test_a_passing_current_record_is_supported(tree: Path) -> None:
    st = ev.status(_record(tree), tree)
    assert st.state is ev.State.SUPPORTED
    assert st.current and not st.changes and not st.reasons


def test_a_failing_record_is_failed_with_its_counterexample(tree: Path) -> None:
    rec = _record(tree, verdict="fail", figures={"counterexample": "TH.metric=8/5, left=1/5, right=0"})
    st = ev.status(rec, tree)
    assert st.state is ev.State.FAILED
    assert "TH.metric=8/5, left=1/5, right=0" in st.reason()


def test_a_failing_record_without_a_figure_names_its_failing_checks(tree: Path) -> None:
    rec = _record(tree, verdict="fail", figures={},
                  checks=[ev.Check("a", ev.Verdict.PASS), ev.Check("b", ev.Verdict.FAIL, "x=1")])
    assert ev.status(rec, tree).reason() == "verdict fail: b fail: x=1"


def test_an_inconclusive_record_is_inconclusive(tree: Path) -> None:
    rec = _record(tree, verdict="inconclusive", figures={"reason": "z3 timeout"})
    st = ev.status(rec, tree)
    assert st.state is ev.State.INCONCLUSIVE
    assert "z3 timeout" in st.reason()


def test_editing_an_about_file_makes_the_record_stale_naming_it(tree: Path) -> None:
    rec = _record(tree)
    old = rec.about["spec"].sha256
    (tree / "spec.toml").write_text('name = "y"\n', encoding="utf-8")
    st = ev.status(rec, tree)
    assert st.state is ev.State.STALE
    assert [(c.role, c.path, c.recorded, c.current) for c in st.changes] == [
        ("spec", "spec.toml", old, _sha(b'name = "y"\n'))]
    assert "spec spec.toml changed" in st.reason()
    assert old[:12] in st.reason() and _sha(b'name = "y"\n')[:12] in st.reason()


def test_a_file_changed_inside_an_about_folder_makes_it_stale(tree: Path) -> None:
    rec = _record(tree)
    (tree / "policy" / "weights.bin").write_bytes(b"\x09")
    st = ev.status(rec, tree)
    assert st.state is ev.State.STALE
    assert st.changes[0].path == "policy"


def test_caches_inside_a_folder_do_not_change_its_fingerprint(tree: Path) -> None:
    rec = _record(tree)
    (tree / "policy" / "__pycache__").mkdir()
    (tree / "policy" / "__pycache__" / "x.cpython-311.pyc").write_bytes(b"junk")
    (tree / "policy" / "y.pyc").write_bytes(b"junk")
    assert ev.status(rec, tree).state is ev.State.SUPPORTED


def test_a_changed_artefact_makes_it_stale(tree: Path) -> None:
    rec = _record(tree)
    (tree / "out" / "ledger.json").write_text("{}\n", encoding="utf-8")
    st = ev.status(rec, tree)
    assert st.state is ev.State.STALE
    assert st.changes[0].role == "artefact"


def test_a_deleted_artefact_or_about_file_makes_it_missing(tree: Path) -> None:
    rec = _record(tree)
    (tree / "out" / "ledger.json").unlink()
    st = ev.status(rec, tree)
    assert st.state is ev.State.MISSING
    assert "out/ledger.json is absent" in st.reason()
    rec2 = _record(tree, artefacts=[])
    (tree / "spec.toml").unlink()
    assert ev.status(rec2, tree).state is ev.State.MISSING


def test_stale_beats_a_recorded_failure(tree: Path) -> None:
    rec = _record(tree, verdict="fail")
    (tree / "spec.toml").write_text("changed\n", encoding="utf-8")
    st = ev.status(rec, tree)
    assert st.state is ev.State.STALE
    assert st.verdict is ev.Verdict.FAIL


# ------------------------------------------------------------------ code version from .git files


def _obj(git: Path, kind: str, body: bytes) -> str:
    raw = f"{kind} {len(body)}".encode() + b"\0" + body
    sha = hashlib.sha1(raw).hexdigest()
    p = git / "objects" / sha[:2] / sha[2:]
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(zlib.compress(raw))
    return sha


def _index(git: Path, work: Path, files: dict[str, str]) -> None:
    """A version-2 index of ``files`` (path -> blob sha), with the files' real stat data."""
    out = [b"DIRC", struct.pack(">II", 2, len(files))]
    for path in sorted(files):
        st = (work / path).stat()
        entry = struct.pack(">10I", int(st.st_ctime), st.st_ctime_ns % 10**9, int(st.st_mtime),
                            st.st_mtime_ns % 10**9, 0, 0, 0o100644, 0, 0, st.st_size)
        entry += bytes.fromhex(files[path]) + struct.pack(">H", min(len(path), 0xFFF))
        entry += path.encode()
        entry += b"\0" * (8 - (len(entry) % 8))  # 1 to 8 NULs
        out.append(entry)
    data = b"".join(out)
    (git / "index").write_bytes(data + hashlib.sha1(data).digest())


STAMP = 1734366240  # 2024-12-16T16:24:00Z
DATE = "2024-12-16T14:54:00-01:30"  # the same instant in the committer's offset


def _repo(tmp_path: Path) -> tuple[Path, str, dict[str, str]]:
    """A repository written by hand: one commit of a.txt and d/b.txt, index and tree agreeing."""
    work = tmp_path / "repo"
    git = work / ".git"
    (git / "refs" / "heads").mkdir(parents=True)
    (work / "d").mkdir(parents=True)
    contents = {"a.txt": b"alpha\n", "d/b.txt": b"beta\n"}
    blobs = {}
    for name, data in contents.items():
        (work / name).write_bytes(data)
        blobs[name] = _obj(git, "blob", data)
    sub = _obj(git, "tree", b"100644 b.txt\0" + bytes.fromhex(blobs["d/b.txt"]))
    top = _obj(git, "tree", b"100644 a.txt\0" + bytes.fromhex(blobs["a.txt"])
               + b"40000 d\0" + bytes.fromhex(sub))
    commit = _obj(git, "commit", f"tree {top}\nauthor a <a> 0 +0000\ncommitter a <a> {STAMP} -0130\n\nm\n".encode())
    (git / "HEAD").write_text("ref: refs/heads/main\n", encoding="utf-8")
    (git / "refs" / "heads" / "main").write_text(commit + "\n", encoding="utf-8")
    _index(git, work, blobs)
    # make the index strictly newer than every file, as after a real checkout
    future = (work / "a.txt").stat().st_mtime_ns + 2_000_000_000
    os.utime(git / "index", ns=(future, future))
    return work, commit, blobs


def test_code_version_outside_a_repository_is_unknown(tmp_path: Path) -> None:
    assert ev.code_version(tmp_path) == ev.CodeVersion("unknown", None)


def test_code_version_of_a_clean_tree(tmp_path: Path) -> None:
    work, commit, _ = _repo(tmp_path)
    assert ev.code_version(work) == ev.CodeVersion(commit, False, DATE)
    assert ev.code_version(work / "d") == ev.CodeVersion(commit, False, DATE)  # from a subfolder


def test_code_version_sees_an_edited_tracked_file(tmp_path: Path) -> None:
    work, commit, _ = _repo(tmp_path)
    (work / "d" / "b.txt").write_bytes(b"BETA, edited\n")
    assert ev.code_version(work) == ev.CodeVersion(commit, True, DATE)


def test_code_version_sees_a_deleted_tracked_file_but_not_an_untracked_one(tmp_path: Path) -> None:
    work, _, _ = _repo(tmp_path)
    (work / "new.txt").write_text("untracked\n", encoding="utf-8")
    assert ev.code_version(work).dirty is False
    (work / "a.txt").unlink()
    assert ev.code_version(work).dirty is True


def test_code_version_sees_a_staged_change(tmp_path: Path) -> None:
    work, commit, blobs = _repo(tmp_path)
    (work / "a.txt").write_bytes(b"staged\n")
    blobs["a.txt"] = _obj(work / ".git", "blob", b"staged\n")
    _index(work / ".git", work, blobs)  # the index now matches the file, not the commit
    future = (work / "a.txt").stat().st_mtime_ns + 2_000_000_000
    os.utime(work / ".git" / "index", ns=(future, future))
    assert ev.code_version(work) == ev.CodeVersion(commit, True, DATE)


def test_code_version_reads_packed_refs_and_a_detached_head(tmp_path: Path) -> None:
    work, commit, _ = _repo(tmp_path)
    git = work / ".git"
    (git / "refs" / "heads" / "main").unlink()
    (git / "packed-refs").write_text(f"# pack-refs with: peeled\n{commit} refs/heads/main\n",
                                     encoding="utf-8")
    assert ev.code_version(work) == ev.CodeVersion(commit, False, DATE)
    (git / "HEAD").write_text(commit + "\n", encoding="utf-8")
    assert ev.code_version(work).commit == commit


def test_code_version_without_loose_objects_does_not_guess(tmp_path: Path) -> None:
    work, commit, _ = _repo(tmp_path)
    for p in sorted((work / ".git" / "objects").rglob("*"), reverse=True):
        if p.is_file():
            p.unlink()
    assert ev.code_version(work) == ev.CodeVersion(commit, None, None)


def test_make_records_the_code_version_of_the_root(tmp_path: Path) -> None:
    work, commit, _ = _repo(tmp_path)
    rec = ev.make(id="EV-x", kind="prove", command=["true"], verdict="pass", root=work,
                  artefacts=["a.txt"], packages=())
    assert rec.run.code == ev.CodeVersion(commit, False, DATE)


def test_code_version_leaves_out_the_outputs_of_evidence_runs(tmp_path: Path) -> None:
    work, commit, _ = _repo(tmp_path)
    (work / "d" / "b.txt").write_bytes(b"rewritten by an evidence run\n")
    assert ev.code_version(work).dirty is True
    assert ev.code_version(work, ignore=["d/b.txt"]) == ev.CodeVersion(commit, False, DATE)
    assert ev.code_version(work, ignore=["d"]).dirty is False  # a folder covers what is in it
    assert ev.code_version(work, ignore=["d/b"]).dirty is True  # a prefix of a name is not a folder
    assert ev.code_version(work / "d", ignore=["b.txt"]).dirty is False  # relative to the root given
    (work / "a.txt").write_bytes(b"an edit of the code\n")
    assert ev.code_version(work, ignore=["d"]).dirty is True


def test_make_does_not_count_its_own_artefacts_and_outputs_as_dirt(tmp_path: Path) -> None:
    work, commit, _ = _repo(tmp_path)
    (work / "d" / "b.txt").write_bytes(b"the run's output\n")
    kw: dict[str, Any] = {"id": "EV-x", "kind": "prove", "command": ["true"], "verdict": "pass", "root": work,
                          "packages": ()}
    assert ev.make(**kw).run.code.dirty is True
    assert ev.make(**kw, artefacts=["d/b.txt"]).run.code == ev.CodeVersion(commit, False, DATE)
    assert ev.make(**kw, outputs=["d"]).run.code.dirty is False


def _git(work: Path, *args: str) -> str:
    env = {**os.environ, "GIT_AUTHOR_DATE": "1734366240 +0100", "GIT_COMMITTER_DATE": "1734366240 +0100",
           "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t", "GIT_CONFIG_NOSYSTEM": "1", "HOME": str(work.parent)}
    return subprocess.run(["git", "-C", str(work), *args], check=True, capture_output=True, env=env,
                          text=True).stdout


def _packed_repo(tmp_path: Path) -> tuple[Path, str]:
    """A real repository whose objects all lie in one pack, with deltas (as after a clone)."""
    work = tmp_path / "packed"
    work.mkdir()
    _git(work, "init", "-q", "-b", "main")
    lines = [f"line {i}: {'x' * (i % 17)}\n" for i in range(400)]
    (work / "sub").mkdir()
    for k in range(3):  # three similar versions: the pack stores deltas between them
        lines[k * 50] = f"changed in commit {k}\n"
        (work / "big.txt").write_text("".join(lines), encoding="utf-8")
        (work / "sub" / f"f{k}.txt").write_text(f"file {k}\n", encoding="utf-8")
        _git(work, "add", "-A")
        _git(work, "commit", "-q", "-m", f"c{k}")
    _git(work, "repack", "-a", "-d", "-f", "--depth=10", "--window=10", "-q")
    _git(work, "prune-packed")
    assert not [p for p in (work / ".git" / "objects").glob("??/*")], "objects left loose"
    return work, _git(work, "rev-parse", "HEAD").strip()


def test_code_version_reads_pack_files(tmp_path: Path) -> None:
    work, commit = _packed_repo(tmp_path)
    assert ev.code_version(work) == ev.CodeVersion(commit, False, "2024-12-16T17:24:00+01:00")
    (work / "sub" / "f0.txt").write_text("edited\n", encoding="utf-8")
    assert ev.code_version(work).dirty is True
    _git(work, "checkout", "-q", "--", "sub/f0.txt")
    _git(work, "rm", "-q", "--cached", "sub/f1.txt")  # staged: the index no longer matches the commit
    assert ev.code_version(work).dirty is True


def test_code_version_reads_an_index_of_version_4(tmp_path: Path) -> None:
    work, commit = _packed_repo(tmp_path)  # paths sub/f0.txt, sub/f1.txt, ...: v4 stores their shared prefix once
    _git(work, "update-index", "--index-version", "4")
    assert (work / ".git" / "index").read_bytes()[4:8] == struct.pack(">I", 4)
    assert ev.code_version(work) == ev.CodeVersion(commit, False, "2024-12-16T17:24:00+01:00")
    (work / "sub" / "f2.txt").write_text("edited\n", encoding="utf-8")
    assert ev.code_version(work).dirty is True


def test_every_packed_object_reads_as_git_reads_it(tmp_path: Path) -> None:
    work, _ = _packed_repo(tmp_path)
    (pack,) = (work / ".git" / "objects" / "pack").glob("*.idx")
    rows = [line.split() for line in _git(work, "verify-pack", "-v", str(pack)).splitlines()]
    objects = [(r[0], r[1], len(r) > 5) for r in rows if len(r) >= 5 and len(r[0]) == 40]
    assert any(delta for _, _, delta in objects), "the pack holds no delta: the test would prove little"
    store = gitstate._Objects(work / ".git", 20)
    for sha, kind, _ in objects:
        body = subprocess.run(["git", "-C", str(work), "cat-file", kind, sha], check=True,
                              capture_output=True).stdout
        assert store.read(sha) == (kind, body), sha
    assert store.read("0" * 40) is None


# ------------------------------------------------------------------ budgets, reproducibility, digest lists


def test_budgets_and_reproducibility_round_trip(tree: Path) -> None:
    rec = _record(tree, budgets={"z3_rlimit": 250000, "paving": {"boxes": 2000}, "seeds": [0, 1]},
                  reproducible=False)
    back = ev.load(ev.write_to(tree / "evidence", rec))
    assert back == rec
    assert back.budgets == {"z3_rlimit": 250000, "paving": {"boxes": 2000}, "seeds": [0, 1]}
    assert back.reproducible is False
    doc = json.loads(ev.dumps(rec))
    assert doc["budgets"]["paving"] == {"boxes": 2000} and doc["reproducible"] is False


def test_an_old_record_without_budgets_or_date_reads_with_the_defaults(tree: Path) -> None:
    doc = _good_doc(tree)
    for key in ("budgets", "reproducible"):
        doc.pop(key)
    doc["run"]["code"].pop("date")  # type: ignore[index, attr-defined]
    path = tree / "old.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    rec = ev.load(path)
    assert rec.budgets == {} and rec.reproducible is True and rec.run.code.date is None


@pytest.mark.parametrize(("edit", "field", "problem"), [
    (lambda d: d.update(budgets=[1]), "budgets", "must be an object"),
    (lambda d: d.update(reproducible="no"), "reproducible", "true or false"),
    (lambda d: d["run"]["code"].update(date="yesterday"), "run.code.date", "ISO 8601"),
    (lambda d: d["artefacts"][0].update(lists="yes"), "artefacts[0].lists", "true or false"),
])
def test_bad_new_fields_are_named(tree: Path, edit: object, field: str, problem: str) -> None:
    doc = _good_doc(tree)
    edit(doc)  # type: ignore[operator]
    path = tree / "bad.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    with pytest.raises(ev.EvidenceError) as e:
        ev.load(path)
    assert (e.value.field, e.value.source) == (field, str(path))
    assert problem in e.value.problem


def test_make_refuses_budgets_that_are_not_json(tree: Path) -> None:
    with pytest.raises(ev.EvidenceError) as e:
        _record(tree, budgets={"guard_s": float("inf")})
    assert e.value.field == "budgets.guard_s"


def _traces(tree: Path, n: int = 3) -> list[str]:
    (tree / "traces").mkdir(exist_ok=True)
    for i in range(n):
        (tree / "traces" / f"t{i}.parquet").write_bytes(bytes([i]) * 100)
    return [f"traces/t{i}.parquet" for i in range(n)]


def _listed_record(tree: Path) -> ev.Evidence:
    files = _traces(tree)
    ev.write_digests(tree / "out" / "audit.json", tree, files, details={files[0]: {"rows": 7500, "clean": True}},
                     about="the traces")
    return _record(tree, artefacts=["out/audit.json"], digest_lists=["out/audit.json"], about={})


def test_a_digest_list_names_each_file_with_its_sha256(tree: Path) -> None:
    rec = _listed_record(tree)
    assert rec.artefacts[0].lists and json.loads(ev.dumps(rec))["artefacts"][0]["lists"] is True
    doc = json.loads((tree / "out" / "audit.json").read_text(encoding="utf-8"))
    assert doc["files"][0] == {"path": "traces/t0.parquet", "sha256": _sha(bytes([0]) * 100), "rows": 7500,
                               "clean": True}
    assert ev.read_digests(tree / "out" / "audit.json") == [
        (f"traces/t{i}.parquet", _sha(bytes([i]) * 100)) for i in range(3)]


def test_listed_files_are_checked_when_present_and_may_be_absent(tree: Path) -> None:
    rec = _listed_record(tree)
    assert ev.status(rec, tree).state is ev.State.SUPPORTED and not ev.status(rec, tree).notes
    (tree / "traces" / "t1.parquet").unlink()
    st = ev.status(rec, tree)
    assert st.state is ev.State.SUPPORTED
    assert st.notes == ("1 of 3 files listed in out/audit.json are not present (not kept in the repository; "
                        "each is checked against its digest when regenerated)",)
    (tree / "traces" / "t2.parquet").write_bytes(b"regenerated, but differently")
    st = ev.status(rec, tree)
    assert st.state is ev.State.STALE
    assert st.reasons == (f"traces/t2.parquet (listed in out/audit.json) changed: sha256 "
                          f"{_sha(bytes([2]) * 100)[:12]} -> {_sha(b'regenerated, but differently')[:12]}",)


def test_an_edited_digest_list_makes_the_record_stale(tree: Path) -> None:
    rec = _listed_record(tree)
    (tree / "out" / "audit.json").write_text('{"kind": "cageverify.digests", "schema": 1, "files": []}\n')
    st = ev.status(rec, tree)
    assert st.state is ev.State.STALE and "artefact out/audit.json changed" in st.reason()


def test_an_unreadable_digest_list_is_missing_not_a_crash(tree: Path) -> None:
    rec = _record(tree)
    art = rec.artefacts[0]  # out/ledger.json: not a digest list, yet marked as one
    broken = dataclasses.replace(rec, artefacts=(dataclasses.replace(art, lists=True),))
    st = ev.status(broken, tree)
    assert st.state is ev.State.MISSING
    assert st.reasons[0].startswith("digest list out/ledger.json cannot be read: ")


def test_make_refuses_a_digest_list_it_cannot_read_or_that_is_no_artefact(tree: Path) -> None:
    with pytest.raises(ev.EvidenceError, match="not a digest list"):
        _record(tree, digest_lists=["out/ledger.json"])
    _listed_record(tree)
    with pytest.raises(ev.EvidenceError) as e:
        _record(tree, artefacts=[], digest_lists=["out/audit.json"])
    assert e.value.field == "digest_lists"


@pytest.mark.parametrize(("text", "problem"), [
    ('{"kind": "other", "schema": 1, "files": []}', "not a digest list"),
    ('{"kind": "cageverify.digests", "schema": 2, "files": []}', "unsupported schema"),
    ('{"kind": "cageverify.digests", "schema": 1, "files": [{"path": "a"}]}', "missing"),
    ('{"kind": "cageverify.digests", "schema": 1, "files": [{"path": "../a", "sha256": "' + "0" * 64 + '"}]}',
     "relative path"),
    ("[", "not a readable digest list"),
])
def test_read_digests_names_what_is_wrong(tmp_path: Path, text: str, problem: str) -> None:
    (tmp_path / "d.json").write_text(text, encoding="utf-8")
    with pytest.raises(ev.EvidenceError, match=re.escape(problem)):
        ev.read_digests(tmp_path / "d.json")


def test_write_digests_refuses_folders_duplicates_and_reserved_details(tree: Path) -> None:
    files = _traces(tree)
    with pytest.raises(ev.EvidenceError, match="names files, not folders"):
        ev.write_digests(tree / "d.json", tree, ["traces"])
    with pytest.raises(ev.EvidenceError, match="listed twice"):
        ev.write_digests(tree / "d.json", tree, [files[0], tree / files[0]])
    with pytest.raises(ev.EvidenceError, match="reserved"):
        ev.write_digests(tree / "d.json", tree, files, details={files[0]: {"sha256": "x"}})
    assert not (tree / "d.json").exists()


def test_a_file_that_cannot_be_read_is_named_not_a_crash(tree: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rec = _record(tree)
    real = ev.sha256_path

    def denied(path: Path) -> str:
        if path.name == "spec.toml":
            raise PermissionError(13, "Permission denied")
        return real(path)

    monkeypatch.setattr(fingerprint, "sha256_path", denied)  # what Hasher calls
    with pytest.raises(ev.EvidenceError) as e:
        ev.status(rec, tree)
    assert str(e.value) == f"{tree / 'spec.toml'}: cannot read: Permission denied"

"""Output sets: several files written as a whole or not at all (issue 14).

A verdict ledger (ledger.json + smtlib/) and a campaign's summary (tables and figures) each
describe one run; a reader must never see half of one beside half of the last. These tests
cut a write short at every point (an exception in the block, a kill before the completion
marker, a kill between the moves) and check that the folder then holds either the old set
or the new one, never a mixture, and that ``--fresh`` removes a summary before the results
it describes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from cageverify import io, shards
from cageverify.campaign import naturalistic, policies
from cageverify.spec import bundled_path
from cageverify.spec import load as load_spec
from tests.test_atomic_outputs import _plan

PENDING = ".pending-test"


def _write_set(directory: Path, tag: str) -> None:
    with io.output_set(directory, PENDING) as pending:
        io.atomic_write_text(pending / "a.json", tag)
        io.atomic_write_text(pending / "b.md", tag)
        io.atomic_write_text(pending / "sub" / "c.txt", tag)


def _tags(directory: Path) -> set[str]:
    return {(directory / rel).read_text() for rel in ("a.json", "b.md", "sub/c.txt")}


def test_a_set_replaces_the_old_one_and_leaves_other_files(tmp_path: Path) -> None:
    (tmp_path / "other.txt").write_text("kept")
    _write_set(tmp_path, "old")
    (tmp_path / "sub" / "stale.txt").write_text("from the old set")
    _write_set(tmp_path, "new")
    assert _tags(tmp_path) == {"new"}
    assert not (tmp_path / "sub" / "stale.txt").exists(), "a folder is replaced whole"
    assert (tmp_path / "other.txt").read_text() == "kept"
    assert not (tmp_path / PENDING).exists()


def test_an_exception_in_the_block_leaves_the_old_set(tmp_path: Path) -> None:
    _write_set(tmp_path, "old")
    with pytest.raises(OSError, match="No space"), io.output_set(tmp_path, PENDING) as pending:
        io.atomic_write_text(pending / "a.json", "new")
        raise OSError(28, "No space left on device")
    assert _tags(tmp_path) == {"old"}
    assert not (tmp_path / PENDING).exists()


def test_a_kill_before_the_marker_leaves_the_old_set_and_is_dropped(tmp_path: Path) -> None:
    _write_set(tmp_path, "old")
    pending = tmp_path / PENDING  # what a SIGKILL halfway through the block leaves
    io.atomic_write_text(pending / "a.json", "new")
    io.atomic_write_text(pending / "b.md", "new")
    io.recover_set(tmp_path, PENDING)
    assert _tags(tmp_path) == {"old"} and not pending.exists()


@pytest.mark.parametrize("kill_after", [1, 2, 3])
def test_a_kill_between_the_moves_is_finished_by_the_next_write(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kill_after: int) -> None:
    _write_set(tmp_path, "old")
    real = os.replace
    moves: list[str] = []

    def dies(src: str | Path, dst: str | Path) -> None:
        real(src, dst)
        if Path(src).parent.name == PENDING and Path(dst).parent == tmp_path:
            moves.append(Path(dst).name)
            if len(moves) == kill_after:
                raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", dies)
    with pytest.raises(KeyboardInterrupt):
        _write_set(tmp_path, "new")
    monkeypatch.setattr(os, "replace", real)
    # halfway a mixture (after the last move, the new set), which the pending set records
    assert len(_tags(tmp_path)) == (2 if kill_after < 3 else 1)
    assert (tmp_path / PENDING / io.SET_COMPLETE).is_file()
    io.recover_set(tmp_path, PENDING)
    assert _tags(tmp_path) == {"new"} and not (tmp_path / PENDING).exists()


@pytest.mark.parametrize("marker", ['["../outside"]', '["a.json", 3]', '{"a": 1}', "[", '["COMPLETE"]',
                                    '["' + "x" * 200 + '"]', '[".hidden"]'])
def test_a_marker_that_is_not_ours_drops_the_pending_set_and_moves_nothing(tmp_path: Path, marker: str) -> None:
    _write_set(tmp_path, "old")
    pending = tmp_path / PENDING
    io.atomic_write_text(pending / "a.json", "new")
    (tmp_path.parent / "outside").unlink(missing_ok=True)
    io.atomic_write_text(pending / io.SET_COMPLETE, marker)
    io.recover_set(tmp_path, PENDING)
    assert _tags(tmp_path) == {"old"} and not pending.exists()
    assert not (tmp_path.parent / "outside").exists()


def test_a_pending_name_that_is_a_file_or_a_link_is_removed_not_followed(tmp_path: Path) -> None:
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep.txt").write_text("kept")
    d = tmp_path / "out"
    d.mkdir()
    (d / PENDING).symlink_to(target)
    _write_set(d, "new")
    assert _tags(d) == {"new"} and (target / "keep.txt").read_text() == "kept"
    (d / PENDING).write_text("a file")
    _write_set(d, "newer")
    assert _tags(d) == {"newer"}


# ---------------------------------------------------------------- campaign summaries


def _summarised_run(out: Path, fresh: bool = False) -> list[dict]:
    results = shards.run(_plan(2), out, fresh=fresh, summary=("summary.json", "fig_*.png"))
    with shards.summary_set(out) as pending:
        io.atomic_write_text(pending / "fig_0.png", "figure")
        io.atomic_write_text(pending / "summary.json", json.dumps([r["x"] for r in results]))
    return results


def test_fresh_removes_the_summary_before_the_results_it_describes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _summarised_run(tmp_path)
    assert json.loads((tmp_path / "summary.json").read_text()) == [1, 2]

    def killed(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt  # the fresh run is killed before its first shard finishes

    monkeypatch.setattr(shards, "_dispatch", killed)
    with pytest.raises(KeyboardInterrupt):
        _summarised_run(tmp_path, fresh=True)
    assert not (tmp_path / "shards").exists()
    assert not (tmp_path / "summary.json").exists() and not (tmp_path / "fig_0.png").exists(), \
        "a summary of results that are gone was left behind"
    monkeypatch.undo()
    assert [r["x"] for r in _summarised_run(tmp_path)] == [1, 2]
    assert json.loads((tmp_path / "summary.json").read_text()) == [1, 2]


def test_a_naturalistic_summary_is_one_set(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = load_spec(bundled_path())
    refs = [policies.parse("first=idm")]
    naturalistic.evaluate(refs, spec, tmp_path, episodes=2, shard_size=2, traces=False)
    names = set(naturalistic.SUMMARY)
    assert names <= {p.name for p in tmp_path.iterdir()}
    before = {n: (tmp_path / n).read_bytes() for n in names}

    real = naturalistic.render_csv

    def fails(rows: object) -> str:
        raise OSError(28, "No space left on device")  # after table.md and the figure were written

    monkeypatch.setattr(naturalistic, "render_csv", fails)
    with pytest.raises(OSError):
        naturalistic.evaluate([policies.parse("second=idm")], spec, tmp_path, episodes=2, shard_size=2,
                              traces=False)
    assert {n: (tmp_path / n).read_bytes() for n in names} == before, "half a new summary beside the old"
    monkeypatch.setattr(naturalistic, "render_csv", real)
    naturalistic.evaluate([policies.parse("second=idm")], spec, tmp_path, episodes=2, shard_size=2,
                          traces=False)
    doc = json.loads((tmp_path / "table.json").read_text())
    assert [r["label"] for r in doc["policies"]] == ["second"]
    assert "second" in (tmp_path / "table.md").read_text()

"""`cageverify replay` reads a saved case as untrusted input: every field of case.json is
checked (19 of them gave tracebacks), its files are plain names inside the case folder
and must match their recorded SHA-256, and a FIFO or a pickle is refused, not read."""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cageverify.campaign.adversarial import read_case, replay_case
from cageverify.errors import InputError
from tests.conftest import REPO, run_cli, stderr_lines

CASE = REPO / "examples" / "cases" / "ddpg_seed0.training.0.collision_00036"


@pytest.fixture
def case(tmp_path: Path) -> Path:
    d = tmp_path / "case"
    shutil.copytree(CASE, d)
    return d


def _edit(d: Path, fn: Callable[[dict[str, Any]], object]) -> None:
    doc = json.loads((d / "case.json").read_text())
    fn(doc)
    (d / "case.json").write_text(json.dumps(doc))


def _set(path: str, value: object) -> Callable[[dict[str, Any]], None]:
    keys = path.split(".")

    def fn(doc: dict[str, Any]) -> None:
        t = doc
        for k in keys[:-1]:
            t = t[k]
        if value is _DROP:
            t.pop(keys[-1])
        else:
            t[keys[-1]] = value
    return fn


class _Drop:
    def __repr__(self) -> str:  # a stable test id (xdist workers must collect the same ids)
        return "<dropped>"


_DROP = _Drop()

FIELD_CASES = [
    ("files", _DROP, "files"), ("files", [], "files"), ("files.scenario", _DROP, "files.scenario"),
    ("files.scenario", "../outside.toml", "files.scenario"), ("files.scenario", "/etc/passwd", "files.scenario"),
    ("files.actions", 5, "files.actions"), ("files.trace", "a\x00b", "files.trace"),
    ("spec", "kuutti2021", "spec"), ("spec.name", "../../etc/x", "spec.name"), ("spec.name", 7, "spec.name"),
    ("spec.sha256", _DROP, "spec.sha256"), ("episode_steps", "1500", "episode_steps"),
    ("episode_steps", -1, "episode_steps"), ("episode_steps", 10**30, "episode_steps"),
    ("episode_steps", True, "episode_steps"), ("cage_enabled", "yes", "cage_enabled"),
    ("speed_range", "warp", "speed_range"), ("speed_range", [], "speed_range"), ("kind", _DROP, "kind"),
    ("policy", [], "policy"), ("policy.ref", 5, "policy.ref"),
]


@pytest.mark.parametrize(("path", "value", "field"), FIELD_CASES, ids=[f"{p}={v!r}"[:40] for p, v, _ in FIELD_CASES])
def test_every_bad_field_of_case_json_is_named(case: Path, path: str, value: object, field: str) -> None:
    _edit(case, _set(path, value))
    with pytest.raises(InputError) as info:
        replay_case(case, check_policy=False)
    assert info.value.field == field, info.value.line()
    assert str(case / "case.json") == info.value.source


@pytest.mark.parametrize("content", [b"", b"[]", b"\xff\xfe garbage", b"[" * 100_000, b'{"files": NaN}'])
def test_a_case_json_that_is_not_an_object_is_one_error(case: Path, content: bytes) -> None:
    (case / "case.json").write_bytes(content)
    with pytest.raises(InputError) as info:
        replay_case(case, check_policy=False)
    assert "case.json" in str(info.value.source)


def test_a_swapped_file_does_not_match_its_recorded_digest(case: Path) -> None:
    np.save(case / "actions.npy", np.zeros(10))
    with pytest.raises(InputError, match="does not match its SHA-256"):
        replay_case(case, check_policy=False)


@pytest.mark.parametrize(("label", "array"), [
    ("pickled objects", np.array([{"a": 1}], dtype=object)), ("2-D", np.zeros((3, 3))),
    ("non-finite", np.array([0.1, np.nan])), ("out of range", np.array([5.0])),
])
def test_bad_actions_are_refused_without_unpickling(case: Path, label: str, array: np.ndarray) -> None:
    path = case / "actions.npy"
    with open(path, "wb") as f:
        np.save(f, array, allow_pickle=True)
    _edit(case, lambda doc: doc["sha256"].pop("actions.npy"))
    with pytest.raises(InputError) as info:
        replay_case(case, check_policy=False)
    assert "actions.npy" in str(info.value.source), label


@pytest.mark.parametrize("name", ["case.json", "trace.parquet", "actions.npy"])
def test_a_fifo_in_a_case_is_refused_at_once(case: Path, name: str) -> None:
    (case / name).unlink()
    os.mkfifo(case / name)
    if name != "case.json":
        _edit(case, lambda doc: doc["sha256"].pop(name))
    t = time.perf_counter()
    with pytest.raises(InputError, match="not a regular file"):
        replay_case(case, check_policy=False)
    assert time.perf_counter() - t < 10


def test_the_shipped_case_reads_and_replays(case: Path) -> None:
    doc = read_case(case)
    assert doc["files"]["actions"] == "actions.npy"
    assert replay_case(case, check_policy=False).exact


def test_cli_replay_of_a_hostile_case_is_one_line_exit_2(case: Path) -> None:
    _edit(case, _set("files.scenario", "/etc/passwd"))
    proc = run_cli("replay", case)
    assert proc.returncode == 2, proc.stderr
    lines = stderr_lines(proc)
    assert len(lines) == 1 and "files.scenario" in lines[0], lines


def test_an_envelope_counterexample_with_a_fifo_or_a_pickle_for_actions_is_refused(tmp_path: Path) -> None:
    from cageverify.analysis.bmc import load_counterexample

    d = tmp_path / "cex"
    d.mkdir()
    shutil.copy(CASE / "scenario.toml", d / "scenario.toml")
    os.mkfifo(d / "actions.npy")
    with pytest.raises(InputError, match="not a regular file"):
        load_counterexample(d)
    (d / "actions.npy").unlink()
    np.save(d / "actions.npy", np.array([object()], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="cannot read the actions"):
        load_counterexample(d)

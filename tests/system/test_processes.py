"""Processes: what only a real process tree shows (a SIGKILLed campaign's workers, the
console script and ``python -m cageverify.cli`` as a user starts them)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import CLI, REPO


def _children(pid: int) -> dict[int, str]:
    """Live processes whose parent is ``pid``, with their command lines (from /proc)."""
    out: dict[int, str] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat.rpartition(")")[2].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            out[int(d.name)] = cmd
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited; only its reaping is left


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc (Linux)")
def test_workers_do_not_outlive_a_sigkilled_campaign(tmp_path: Path) -> None:
    proc = subprocess.Popen([str(CLI), "evaluate", "naturalistic", "idm", "--episodes", "2", "--shard-size", "1",
                             "-j", "2", "--no-traces", "-o", str(tmp_path / "out")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            workers = [p for p, cmd in _children(proc.pid).items() if "spawn_main" in cmd]
            if len(workers) == 2:
                break
            time.sleep(0.1)
        assert len(workers) == 2 and proc.poll() is None, "the campaign started its two workers"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 20  # the kernel kills them at once; this only bounds the wait
        while time.monotonic() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.1)
        assert not [p for p in workers if _alive(p)], "workers outlived their SIGKILLed parent"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in workers:  # on failure: leave no orphan of this test behind
            if _alive(p):
                os.kill(p, signal.SIGKILL)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("CAGEVERIFY_DEBUG", None)
    env.pop("COLUMNS", None)
    return env


def test_the_console_script_proves_the_bundled_cages_and_reports_the_finding(tmp_path: Path) -> None:
    got = subprocess.run([str(CLI), "prove"], capture_output=True, text=True, timeout=300, check=False,
                         cwd=tmp_path, env=_env())
    assert got.returncode == 1, got.stderr  # 1: a finding (the TH cage's jump at 1.6 s is refuted)
    assert "refuted" in got.stdout and "proved" in got.stdout and "Traceback" not in got.stderr


@pytest.mark.parametrize("argv", [["--help"], ["prove", "--help"], ["report", "--help"]])
def test_python_dash_m_is_the_console_script(argv: list[str]) -> None:
    a = subprocess.run([str(CLI), *argv], capture_output=True, text=True, timeout=120, check=False, env=_env())
    b = subprocess.run([sys.executable, "-P", "-m", "cageverify.cli", *argv], capture_output=True, text=True,
                       timeout=120, check=False, cwd=REPO, env=_env())
    assert a.returncode == b.returncode == 0, (a.stderr, b.stderr)

    def words(text: str) -> list[str]:  # the program's name in the usage line shifts the box's padding
        return [w for w in text.replace("python -m cageverify.cli", "cageverify").split() if w.strip("─│╭╮╰╯")]

    assert words(a.stdout) == words(b.stdout)


def test_bad_input_is_one_line_and_exit_2_from_a_real_process(tmp_path: Path) -> None:
    spec = tmp_path / "bad spec.toml"
    spec.write_text("name = [[[\n")
    got = subprocess.run([str(CLI), "prove", str(spec)], capture_output=True, text=True, timeout=120,
                         check=False, env=_env())
    lines = [ln for ln in got.stderr.splitlines() if ln.strip()]
    assert got.returncode == 2 and len(lines) == 1 and "bad spec.toml" in lines[0], got.stderr

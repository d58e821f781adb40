"""Runs `cageverify` command lines for tests/system/test_readme_examples.py, importing the heavy
libraries once: a fork server (Linux), so that each example costs its own work and not
another five seconds of importing torch, numba and matplotlib.

Protocol: one JSON object per line on stdin, ``{"argv": [...], "cwd": DIR, "log": FILE,
"timeout_s": S}``; for each, one JSON line on stdout, ``{"code": N, "seconds": S,
"timed_out": BOOL}``. ``argv[0]`` must be ``cageverify``: the command runs the installed
console script's entry point (``cageverify = cageverify.cli:main``) in a forked child, in
its own process group, with stdout and stderr written to ``log``. Where ``os.fork`` does
not exist the child is a fresh interpreter running the same entry point instead.

Run as ``python tests/system/readme_runner.py``; the guard below keeps the spawned workers of a
campaign (multiprocessing's ``spawn`` imports this file as ``__mp_main__``) from serving.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from importlib import metadata
from typing import Any

_PRELOAD = ("cageverify.cli", "cageverify.records", "numpy", "pyarrow.parquet", "z3", "numba", "torch",
            "torch._dynamo", "onnx", "onnxruntime", "matplotlib.pyplot", "reportlab.platypus", "cvxpy",
            "cageverify.sim.vector", "cageverify.train.export", "cageverify.train.trainer", "cageverify.train.a2c",
            "cageverify.campaign.naturalistic", "cageverify.campaign.adversarial", "cageverify.campaign.ncap",
            "cageverify.audit", "cageverify.prover", "cageverify.analysis.envelope", "cageverify.analysis.rss",
            "cageverify.analysis.repair", "cageverify.analysis.lipschitz", "cageverify.report.builder")


def _entry_point() -> Callable[[], Any]:
    (ep,) = [e for e in metadata.entry_points(group="console_scripts") if e.name == "cageverify"]
    fn: Callable[[], Any] = ep.load()
    return fn


def _exit_code(e: SystemExit) -> int:
    if e.code is None:
        return 0
    if isinstance(e.code, int):
        return e.code
    print(e.code, file=sys.stderr)  # sys.exit("message") prints it and exits 1
    return 1


def _child(job: dict[str, Any], main: Callable[[], Any]) -> None:
    """In the forked child: run the command, never return."""
    code = 1
    try:
        os.setpgid(0, 0)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        fd = os.open(job["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.chdir(job["cwd"])
        sys.argv = list(job["argv"])
        try:
            main()
            code = 0
        except SystemExit as e:
            code = _exit_code(e)
        except BaseException:  # an uncaught exception: a traceback and exit 1, as the real script
            traceback.print_exc()
            code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def _run_forked(job: dict[str, Any], main: Callable[[], Any]) -> dict[str, Any]:
    sys.stdout.flush()
    t0 = time.monotonic()
    pid = os.fork()
    if pid == 0:
        _child(job, main)
    deadline = t0 + float(job["timeout_s"])
    parent = os.getppid()
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return {"code": os.waitstatus_to_exitcode(status), "seconds": time.monotonic() - t0, "timed_out": False}
        if os.getppid() != parent:  # the test run is gone: take the command with us
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pid, signal.SIGKILL)
            os._exit(1)
        if time.monotonic() > deadline:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return {"code": None, "seconds": time.monotonic() - t0, "timed_out": True}
        time.sleep(0.02)


def _run_spawned(job: dict[str, Any]) -> dict[str, Any]:
    t0 = time.monotonic()
    code = ("import sys; from importlib import metadata; "
            "(ep,) = [e for e in metadata.entry_points(group='console_scripts') if e.name == 'cageverify']; "
            "sys.argv = sys.argv[1:]; sys.exit(ep.load()())")
    with open(job["log"], "wb") as log:
        try:
            rc = subprocess.run([sys.executable, "-c", code, *job["argv"]], cwd=job["cwd"], stdout=log,
                                stderr=subprocess.STDOUT, timeout=float(job["timeout_s"])).returncode
        except subprocess.TimeoutExpired:
            return {"code": None, "seconds": time.monotonic() - t0, "timed_out": True}
    return {"code": rc, "seconds": time.monotonic() - t0, "timed_out": False}


def serve() -> None:
    fork = hasattr(os, "fork") and sys.platform.startswith("linux")
    main = _entry_point()
    if fork:
        import importlib

        os.environ.setdefault("MPLBACKEND", "Agg")
        for name in _PRELOAD:
            try:
                importlib.import_module(name)
            except ImportError:
                continue
    print(json.dumps({"ready": True, "fork": fork}), flush=True)
    for line in sys.stdin:
        if not line.strip():
            continue
        job = json.loads(line)
        if not job["argv"] or job["argv"][0] != "cageverify":
            reply: dict[str, Any] = {"code": None, "seconds": 0.0, "timed_out": False,
                                     "error": f"not a cageverify command: {job['argv']!r}"}
        else:
            reply = _run_forked(job, main) if fork else _run_spawned(job)
        print(json.dumps(reply), flush=True)


if __name__ == "__main__":
    serve()

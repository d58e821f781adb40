"""How long the `cageverify` command takes to start: `--help`, `prove --help`, `prove` on
the bundled spec and `import cageverify.cli`, each a fresh process.

Prints the median wall time of each over N runs beside the baseline measured in the same
run, interleaved with them: `python -c "import typer"` (the interpreter and typer, which
every command pays for). Each process runs this checkout's code (PYTHONPATH is set to it).
`prove` exits 1 on the bundled spec (one obligation is refuted); any other exit code is
reported and makes this script exit 1. `prove` is also split into the solving (the sum
of its obligations' own seconds, from `prove --json`) and all the rest (start-up,
imports, encoding, output): the solving is the work, the rest is what start-up costs.

    python bench/bench_cli_startup.py [--repeat 7]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cli() -> str:
    return shutil.which("cageverify") or str(Path(sys.executable).with_name("cageverify"))


#: (label, argv, expected exit code); the first is the baseline
CASES = [
    ("baseline: python -c 'import typer'", [sys.executable, "-c", "import typer"], 0),
    ("python -c 'import cageverify.cli'", [sys.executable, "-c", "import cageverify.cli"], 0),
    ("cageverify --help", [_cli(), "--help"], 0),
    ("cageverify prove --help", [_cli(), "prove", "--help"], 0),
    ("cageverify prove", [_cli(), "prove"], 1),
]

_IMPORTTIME = re.compile(r"import time:\s+\d+ \|\s+(\d+) \| cageverify\.cli$", re.MULTILINE)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env["PYTHONWARNINGS"] = "ignore"
    # a user's interpreter caches bytecode: without the .pyc files every process would
    # compile cageverify's sources again (this machine's shell sets PYTHONDONTWRITEBYTECODE)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def run(argv: list[str], env: dict[str, str]) -> tuple[float, int]:
    """Wall time [s] and exit code of one fresh process (output discarded)."""
    t = time.perf_counter()
    code = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
                          env=env, cwd=ROOT, check=False).returncode
    return time.perf_counter() - t, code


def import_time_s(env: dict[str, str]) -> float:
    """`python -X importtime -c 'import cageverify.cli'`: the cumulative import of the CLI [s]."""
    err = subprocess.run([sys.executable, "-X", "importtime", "-c", "import cageverify.cli"], capture_output=True,
                         text=True, env=env, cwd=ROOT, check=True).stderr
    m = _IMPORTTIME.search(err)
    assert m, err[-500:]
    return int(m.group(1)) / 1e6


def prove_startup_s(env: dict[str, str]) -> tuple[float, float]:
    """One `cageverify prove --json`: its wall time and the seconds its obligations' own
    solving took (the sum of the report's per-obligation seconds) [s]."""
    t = time.perf_counter()
    out = subprocess.run([_cli(), "prove", "--json"], capture_output=True, text=True, env=env, cwd=ROOT,
                         check=False).stdout
    wall = time.perf_counter() - t
    return wall, sum(float(r["seconds"]) for r in json.loads(out)["results"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7, help="fresh processes per command (default 7)")
    args = ap.parse_args()
    env = _env()
    run(CASES[0][1], env)  # warm the file cache and the .pyc files once
    for _, argv, _ in CASES[1:]:
        run(argv, env)
    walls: dict[str, list[float]] = {label: [] for label, _, _ in CASES}
    codes: dict[str, set[int]] = {label: set() for label, _, _ in CASES}
    imports = []
    solving: list[float] = []
    startup: list[float] = []
    for _ in range(args.repeat):  # interleaved: a load that comes and goes touches every command alike
        for label, argv, _ in CASES:
            wall, code = run(argv, env)
            walls[label].append(wall)
            codes[label].add(code)
        imports.append(import_time_s(env))
        wall, solve = prove_startup_s(env)
        solving.append(solve)
        startup.append(wall - solve)
    base = statistics.median(walls[CASES[0][0]])
    print(f"cageverify startup, median of {args.repeat} fresh processes ({sys.executable}, {os.cpu_count()} CPUs)")
    print(f"{'command':40s} {'median [s]':>10s} {'/ baseline':>10s} {'exit':>6s}")
    bad = False
    for label, _, expected in CASES:
        m = statistics.median(walls[label])
        seen = ",".join(str(c) for c in sorted(codes[label]))
        bad |= codes[label] != {expected}
        print(f"{label:40s} {m:10.3f} {m / base:9.2f}x {seen:>6s}"
              + ("" if codes[label] == {expected} else f"  (expected exit {expected})"))
    print(f"{'import cageverify.cli (-X importtime)':40s} {statistics.median(imports):10.3f}")
    print(f"{'cageverify prove: the solving (--json)':40s} {statistics.median(solving):10.3f}")
    print(f"{'cageverify prove: all but the solving':40s} {statistics.median(startup):10.3f}")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()

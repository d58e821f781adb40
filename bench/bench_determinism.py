"""Verdicts are a function of their inputs: the same answers quiet and under load.

Runs, through the CLI as a user would, ``cageverify prove --json``, one
``cageverify envelope --at`` query of each kind (proved, refuted, unknown) and the
600-cell envelope grid (``--no-cache``, with the standstill queries), first on a
quiet machine and then with two CPU-bound processes running beside it. It prints
each item's verdicts and wall times in both runs, and whether everything but the
timings (verdicts, proved-step counts, counterexamples, work spent) is identical.

    python bench/bench_determinism.py [--no-grid] [--jobs 2]

Exit status 1 if any answer differs between the two runs.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
TOY = ROOT / "tests" / "specs" / "toy"

#: (label, argv after `cageverify`): one envelope --at query of each kind
QUERIES = [
    ("prove (bundled spec)", ["prove", "--json"]),
    ("--at proved: always-brake toy, v 25, TH 2, mu 0.8, lead -6",
     ["envelope", str(TOY / "always_brake.toml"), "--at", "v=25,th=2,closing=0,mu=0.8,decel=6", "--json"]),
    ("--at refuted: bundled, v 25, TH 1, closing 3, mu 0.8, lead -6",
     ["envelope", "--at", "v=25,th=1,closing=3,mu=0.8,decel=6", "--json"]),
    ("--at unknown: bundled, v 10, TH 1, closing -3, mu 0.6, lead -3",
     ["envelope", "--at", "v=10,th=1,closing=-3,mu=0.6,decel=3", "--json"]),
]

#: keys that hold wall times or paths: everything else must be identical
_TIMING = {"seconds", "wall_s", "time_s", "files", "trace", "jobs", "cached", "out_dir"}


def _strip(doc: Any) -> Any:
    if isinstance(doc, dict):
        return {k: _strip(v) for k, v in doc.items() if k not in _TIMING}
    if isinstance(doc, list):
        return [_strip(x) for x in doc]
    return doc


def _burn(stop: Any) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x = (x * 1103515245 + 12345) % 2**31


def _run(argv: list[str], cwd: Path) -> tuple[int, Any, float]:
    exe = shutil.which("cageverify") or str(Path(sys.executable).with_name("cageverify"))
    t = time.perf_counter()
    p = subprocess.run([exe, *argv], cwd=cwd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    try:
        doc = json.loads(p.stdout)
    except ValueError:
        doc = {"unparsed_stdout": p.stdout[-2000:], "stderr": p.stderr[-2000:]}
    return p.returncode, _strip(doc), wall


def _summary(doc: Any) -> str:
    if isinstance(doc, dict) and "counts" in doc:
        c = doc["counts"]
        return ", ".join(f"{k} {v}" for k, v in c.items() if v) or "empty"
    if isinstance(doc, dict) and "verdict" in doc:
        return f"{doc['verdict']} ({doc.get('proved_steps')} steps proved, via {doc.get('method')})"
    if isinstance(doc, dict) and "results" in doc:
        vs = [r.get("verdict") for r in doc["results"]]
        return ", ".join(f"{v} {vs.count(v)}" for v in sorted(set(vs), key=str))
    return "?"


def _campaign(items: list[tuple[str, list[str]]], loaded: bool) -> list[tuple[int, Any, float]]:
    stop = mp.Event()
    burners = [mp.Process(target=_burn, args=(stop,), daemon=True) for _ in range(2 if loaded else 0)]
    for b in burners:
        b.start()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            out = []
            for i, (_label, argv) in enumerate(items):
                argv = [*argv, "-o", str(Path(tmp) / f"q{i}")] if argv[0] == "envelope" else argv
                out.append(_run(argv, Path(tmp)))
            return out
    finally:
        stop.set()
        for b in burners:
            b.join()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-grid", action="store_true", help="Leave out the 600-cell grid (minutes).")
    ap.add_argument("--jobs", type=int, default=2, help="Jobs of the grid run.")
    args = ap.parse_args()
    items = list(QUERIES)
    if not args.no_grid:
        items.append(("600-cell grid + standstill", ["envelope", "--no-cache", "--jobs", str(args.jobs), "--json"]))
    quiet = _campaign(items, loaded=False)
    loaded = _campaign(items, loaded=True)
    same_all = True
    print(f"{'item':<66} {'quiet [s]':>9} {'loaded [s]':>10} {'ratio':>6}  identical  answer")
    for (label, _argv), (rq, dq, tq), (rl, dl, tl) in zip(items, quiet, loaded, strict=True):
        same = rq == rl and dq == dl
        same_all &= same
        print(f"{label:<66} {tq:>9.1f} {tl:>10.1f} {tl / tq:>6.2f}  {'yes' if same else 'NO':<9}  "
              f"exit {rq}: {_summary(dq)}" + ("" if same else f"  | loaded: exit {rl}: {_summary(dl)}"))
    print("identical verdicts, proved steps, counterexamples and work quiet vs loaded:",
          "yes" if same_all else "NO")
    sys.exit(0 if same_all else 1)


if __name__ == "__main__":
    main()

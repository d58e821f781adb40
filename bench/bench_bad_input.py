"""The bad-input matrix, as a user meets it: each reader x each corruption as its own
``cageverify`` process, with its exit code, wall time and peak memory (the child's peak
RSS as GNU time reports it).

    python bench/bench_bad_input.py [--deadline 120]

Prints one row per reader (cases, exit codes seen, slowest case, largest peak) and the
totals; exit status 1 if any case exits other than 2, prints more than one line on
stderr, prints a traceback, or outlives the deadline. The checkers of evidence
(``recheck``, ``report check``) are the exception: a broken record is what they exist
to find, so theirs must exit 1 naming the record (``corrupt``), never 0 or 2.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.badinput import corruptions  # noqa: E402
from tests.test_bad_input_matrix import EVIDENCE_READERS, READERS, TOML_CONTENT, _argv  # noqa: E402


def _cli() -> str:
    return shutil.which("cageverify") or str(Path(sys.executable).with_name("cageverify"))


#: GNU time reports the peak RSS of the process it starts. The case runs under it because Linux
#: carries a process's high-water mark across fork and exec: a child forked straight from this
#: script (which has imported the test tables, torch among them) would report this script's
#: size, not its own.
TIME = shutil.which("time") or "/usr/bin/time"


def run(argv: list[str], cwd: Path, deadline: float) -> tuple[int, float, float, str, str]:
    """(exit code or -9 on the deadline, seconds, peak RSS in MiB, stderr, stdout) of one process."""
    t = time.perf_counter()
    with tempfile.TemporaryFile() as errf, tempfile.TemporaryFile() as outf, \
            tempfile.NamedTemporaryFile("r", suffix=".rss") as rssf:
        p = subprocess.Popen([TIME, "-f", "%M", "-o", rssf.name, _cli(), *argv], cwd=cwd, stdout=outf, stderr=errf,
                             stdin=subprocess.DEVNULL, start_new_session=True)
        code, rss = None, 0.0
        while code is None:
            pid, status, _ = os.wait4(p.pid, os.WNOHANG)
            if pid:
                code = os.waitstatus_to_exitcode(status)
                rss = _peak_mib(rssf.name)
                break
            if time.perf_counter() - t > deadline:
                os.killpg(p.pid, signal.SIGKILL)
                os.wait4(p.pid, 0)
                code, rss = -9, _peak_mib(rssf.name)
                break
            time.sleep(0.02)
        p.returncode = code  # reaped by wait4
        errf.seek(0)
        outf.seek(0)
        err = errf.read().decode("utf-8", "replace")
        out = outf.read(1 << 20).decode("utf-8", "replace")
    return code, time.perf_counter() - t, rss, err, out


def _peak_mib(path: str) -> float:
    """The peak RSS GNU time wrote (KiB, its last line), in MiB; 0 when it wrote none."""
    lines = [ln for ln in Path(path).read_text().splitlines() if ln.strip()]
    return int(lines[-1]) / 1024 if lines and lines[-1].strip().isdigit() else 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--deadline", type=float, default=120.0, help="Seconds before a case counts as a hang.")
    args = ap.parse_args()
    rows, bad = [], []
    slowest, largest = (0.0, ""), (0.0, "")
    with tempfile.TemporaryDirectory(prefix="cageverify-badinput-") as tmp:
        work = Path(tmp)
        jobs: list[tuple[str, str, list[str], Path]] = []
        finding = {r.name for r in EVIDENCE_READERS}
        for r in [*READERS, *EVIDENCE_READERS]:
            d = work / r.name.replace(" ", "_").replace("/", "_")
            out = d / "out"
            out.mkdir(parents=True)
            for cid, slot in corruptions(r, d / "in"):
                jobs.append((r.name, cid, _argv(r, slot, out), d))
        spec = ROOT / "cageverify" / "specs" / "kuutti2021.toml"
        for cid, edit, _ in TOML_CONTENT:
            p = work / "content" / f"{cid} spec.toml"
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(edit(spec.read_text()))
            jobs.append(("prove SPEC (content)", cid, ["prove", str(p)], work))
        by: dict[str, list[tuple[str, int, float, float]]] = {}
        for name, cid, argv, cwd in jobs:
            code, secs, rss, err, out = run(argv, cwd, args.deadline)
            lines = [ln for ln in err.splitlines() if ln.strip()]
            by.setdefault(name, []).append((cid, code, secs, rss))
            if name in finding:
                if code != 1 or "corrupt" not in out + err or "Traceback" in out + err:
                    bad.append(f"{name} / {cid}: exit {code} (a finding, 1, expected): {(out + err).strip()[:200]}")
            elif code != 2 or len(lines) != 1 or "Traceback" in err:
                bad.append(f"{name} / {cid}: exit {code}, {len(lines)} stderr lines: {err.strip()[:200]}")
            if secs > slowest[0]:
                slowest = (secs, f"{name} / {cid}")
            if rss > largest[0]:
                largest = (rss, f"{name} / {cid}")
    print(f"{'reader':34} {'cases':>5}  {'exit codes':14} {'slowest s':>9}  {'peak MiB':>8}")
    total = Counter()
    for name, cases in by.items():
        codes = Counter(c for _, c, _, _ in cases)
        total.update(codes)
        rows.append(name)
        print(f"{name:34} {len(cases):5d}  {', '.join(f'{k}: {v}' for k, v in sorted(codes.items())):14} "
              f"{max(s for *_, s, _ in cases):9.2f}  {max(m for *_, m in cases):8.0f}")
    n = sum(total.values())
    print(f"\n{n} cases over {len(rows)} readers: exit codes {dict(sorted(total.items()))}")
    print(f"slowest case {slowest[0]:.2f} s ({slowest[1]}); largest peak memory {largest[0]:.0f} MiB ({largest[1]})")
    for b in bad:
        print("BAD", b)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

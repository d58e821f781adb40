"""The auditor on a 10-hour trace: 900,000 steps at 25 Hz, read from Parquet.

    python bench/bench_audit.py [--hours 10] [--repeat 5] [--trace PATH]

Records (once, cached under $CAGEVERIFY_CACHE) one 10-hour IDM episode with the
cage on, then audits it in a fresh process per repeat and prints the median
wall time and the peak memory (max RSS) of that process. Baseline, measured in
the same run: reading the same columns from Parquet into numpy and nothing
else, so the ratio shows what the checks cost on top of the I/O.
Targets: under 0.5 s, under 1 GiB.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

from cageverify.kernel import cache_dir

TRACE_FORMAT = 2  # bump when the trace writer changes (codec, row groups), to re-record

CHILD = r"""
import json, resource, sys, time
import pyarrow.parquet as pq
path, mode = sys.argv[1], sys.argv[2]
from cageverify.audit import audit
from cageverify import runtime, spec
runtime.evaluate(spec.resolve(None), [1.0], [1.0], [1.0], [0.0], backend="compiled")  # load the kernel first
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t = time.perf_counter()
if mode == "audit":
    r = audit(path)
    rows, clean = r.rows, r.clean
else:
    rows, clean = 0, None
    for batch in pq.ParquetFile(path).iter_batches(batch_size=1 << 20):  # as the auditor reads
        cols = [c.to_numpy(zero_copy_only=False) for c in batch.columns]
        rows += batch.num_rows
wall = time.perf_counter() - t
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"wall": wall, "rows": rows, "clean": clean, "peak_kib": peak, "base_kib": before}))
"""


def ensure_trace(hours: float, path: Path | None) -> Path:
    if path is not None:
        return path
    steps = round(hours * 3600 * 25)
    out = cache_dir() / "bench" / f"idm_{steps}_v{TRACE_FORMAT}.parquet"
    if out.is_file():
        return out
    from cageverify.sim.policies import IDMPolicy
    from cageverify.sim.rollout import rollout
    from cageverify.sim.vector import SimConfig

    print(f"recording a {hours:g} h trace ({steps:,} steps) once into {out} ...", flush=True)
    rollout(IDMPolicy(), seeds=[2021], config=SimConfig(episode_steps=steps), trace_dir=out.parent,
            trace_names=[out.stem])
    return out


def run(path: Path, mode: str) -> dict[str, float]:
    res = subprocess.run([sys.executable, "-c", CHILD, str(path), mode], capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--trace", type=Path)
    args = ap.parse_args()
    path = ensure_trace(args.hours, args.trace)
    audits = [run(path, "audit") for _ in range(args.repeat)]
    reads = [run(path, "read") for _ in range(args.repeat)]
    wall = statistics.median(a["wall"] for a in audits)
    read = statistics.median(r["wall"] for r in reads)
    peak = max(a["peak_kib"] for a in audits) / 1024
    print(f"trace {path.name}: {audits[0]['rows']:,} steps, {path.stat().st_size / 2**20:.1f} MiB, "
          f"clean={audits[0]['clean']}")
    print(f"full audit:            {wall:.3f} s wall (median of {args.repeat}; target < 0.5 s)")
    print(f"baseline read to numpy: {read:.3f} s   audit / read = {wall / read:.2f}x")
    print(f"peak memory of the audit process: {peak:.0f} MiB max RSS (target < 1024 MiB)")


if __name__ == "__main__":
    main()

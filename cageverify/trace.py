"""Closed-loop traces: one row per step, streamed to Parquet, with provenance.

A trace holds one episode. Row k is the state *before* step k, what the policy
asked for, what the cage demanded and what was applied during step k; the
state after the last step is in the metadata (``final_state``). Columns:

==================  =======  ==================================================
column              type     meaning
==================  =======  ==================================================
step                int64    step index k
t_s                 float64  time k * dt [s]
gap_m               float64  gap before the step [m]
v_host_mps          float64  host speed before the step [m/s]
v_lead_mps          float64  lead speed before the step [m/s]
a_host_mps2         float64  host acceleration before the step [m/s^2]
a_lead_mps2         float64  lead acceleration applied during the step [m/s^2]
mu                  float64  road friction coefficient [-]
th_s, ttc_s         float64  TH and TTC the cage saw (inf where infinite) [s]
action              float64  the policy's action [-1, 1]
cage_<name>         float64  each cage's brake demand [0, 1]
throttle, brake     float64  applied pedals [0, 1]
intervened, fault   bool     cage override; non-finite input (full braking)
cage_enabled        bool     whether the cage was applied on this step
collision           bool     the gap closed during the step
==================  =======  ==================================================

Metadata (Parquet key ``cageverify``, JSON): version, spec name, SHA-256 and
TOML text, policy name and SHA-256, scenario or seed, ``dt_s``, vehicle and lead
parameters, ``final_state``. Files are written to a temporary name and renamed
on close, so a crash never leaves a half trace under the final name.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cageverify import __version__
from cageverify.errors import InputError
from cageverify.io import check_regular_file, decode_text, loads_json

META_KEY = b"cageverify"
STATE_COLUMNS = ("gap_m", "v_host_mps", "v_lead_mps", "a_host_mps2", "a_lead_mps2", "mu")
FLOAT_COLUMNS = ("t_s", *STATE_COLUMNS, "th_s", "ttc_s", "action", "throttle", "brake")
BOOL_COLUMNS = ("intervened", "fault", "cage_enabled", "collision")


def schema(cage_names: list[str]) -> pa.Schema:
    fields = [pa.field("step", pa.int64())]
    fields += [pa.field(c, pa.float64()) for c in FLOAT_COLUMNS]
    fields += [pa.field(f"cage_{n}", pa.float64()) for n in cage_names]
    fields += [pa.field(c, pa.bool_()) for c in BOOL_COLUMNS]
    return pa.schema(fields)


class TraceWriter:
    """Stream rows (in column batches) to a Parquet trace; atomic on close."""

    def __init__(self, path: str | Path, cage_names: list[str], meta: Mapping[str, Any],
                 row_group_rows: int = 1 << 18) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.schema = schema(cage_names)
        self.meta = dict(meta)
        self.meta.setdefault("version", __version__)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        os.close(fd)
        os.chmod(tmp, 0o644)
        self._tmp = Path(tmp)
        # lz4: decodes ~3x faster than zstd for a ~15 % larger file; audits are read-bound
        self._writer = pq.ParquetWriter(self._tmp, self.schema, compression="lz4")
        self._buf: dict[str, list[np.ndarray]] = {f.name: [] for f in self.schema}
        self._buffered = 0
        self._rows = row_group_rows
        self.rows_written = 0

    def append(self, columns: Mapping[str, Any]) -> None:
        """Append a batch of rows: one array (or scalar) per column, same length."""
        n = None
        for f in self.schema:
            if f.name not in columns:
                raise KeyError(f"trace row batch misses column {f.name}")
            arr = np.array(columns[f.name], ndmin=1)  # a copy: callers reuse their buffers
            n = arr.size if n is None else n
            if arr.size != n:
                raise ValueError(f"column {f.name} has {arr.size} rows, expected {n}")
            self._buf[f.name].append(arr)
        self._buffered += n or 0
        if self._buffered >= self._rows:
            self._flush()

    def _flush(self) -> None:
        if not self._buffered:
            return
        arrays = [pa.array(np.concatenate(self._buf[f.name]), type=f.type) for f in self.schema]
        self._writer.write_table(pa.Table.from_arrays(arrays, schema=self.schema))
        self.rows_written += self._buffered
        self._buf = {f.name: [] for f in self.schema}
        self._buffered = 0

    def close(self, **final_meta: Any) -> Path:
        self._flush()
        self.meta.update(final_meta)
        self.meta["rows"] = self.rows_written
        self._writer.add_key_value_metadata({META_KEY: json.dumps(self.meta, sort_keys=True).encode()})
        self._writer.close()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            self._writer.close()
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


#: the most a trace file may be (a 5-minute episode at 25 Hz is well under a megabyte) and
#: the most its cageverify metadata may be (it embeds the spec's text)
MAX_TRACE_BYTES = 2**30
MAX_META_BYTES = 4 * 2**20


class TraceMetaError(InputError, ValueError):
    """Unreadable cageverify metadata of a trace (also a ValueError, what a malformed
    document always was for readers that wrap it)."""


def read_meta(path: str | Path) -> dict[str, Any]:
    """The cageverify metadata of a trace file: an untrusted JSON object, bounded in size and
    nesting, or an :class:`~cageverify.errors.InputError` naming the file."""
    p = Path(path)
    check_regular_file(p, max_bytes=MAX_TRACE_BYTES)
    try:
        md = pq.read_metadata(p).metadata or {}
    except (pa.ArrowException, OSError, ValueError) as err:
        raise TraceMetaError(p, None, f"not a readable Parquet file ({str(err).strip()[:160]})") from None
    raw = md.get(META_KEY)
    if not raw:
        return {}
    if len(raw) > MAX_META_BYTES:
        raise TraceMetaError(p, "metadata", f"{len(raw)} bytes of metadata, more than the {MAX_META_BYTES} "
                                            "accepted")
    try:
        doc = loads_json(decode_text(raw, p, "metadata"), p, allow_nan=True)  # written by json.dumps
    except InputError as err:
        raise TraceMetaError(p, "metadata", err.problem) from None
    if not isinstance(doc, dict):
        raise TraceMetaError(p, "metadata", f"must be a JSON object, got {type(doc).__name__}")
    return doc

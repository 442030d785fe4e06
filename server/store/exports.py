"""The exports of a recording (:mod:`server.store.recording`): the MCAP file itself or a window
of it, CSV, MAT (MATLAB 5), Parquet and JSON, each streamed in blocks so that a long recording
is never held in memory whole."""

from __future__ import annotations

import csv
import io
import json
import math
import struct
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .layout import Layout
from .recording import (
    FORMATS,
    McapSink,
    RecordingError,
    RecordingInfo,
    blocks,
    info,
    select,
)


class _Spool(io.RawIOBase):
    """A write-only file whose bytes are taken out as they come (to stream a writer's output)."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.pos = 0

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        self.buf += bytes(b)
        self.pos += len(b)
        return len(b)

    def tell(self) -> int:
        return self.pos

    def take(self) -> bytes:
        out, self.buf = bytes(self.buf), bytearray()
        return out


def mat_name(name: str) -> str:
    """A MATLAB variable name: ``q.0`` -> ``q_0``, ``diag.e.1`` -> ``diag_e_1``."""
    out = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return out if out[:1].isalpha() else "v_" + out


def export(path: str | Path, fmt: str, signals: Sequence[str] | None = None, t0: float | None = None,
           t1: float | None = None) -> Iterator[bytes]:
    """The recording (or a window of it) in ``fmt``, as a stream of byte blocks."""
    if fmt not in FORMATS:
        raise RecordingError(f"format = {fmt!r}; allowed: {', '.join(FORMATS)}")
    rec = info(path)
    cols = select(rec.layout, signals)
    names = [rec.layout.names()[i] for i in cols]
    whole = not signals and t0 is None and t1 is None
    if fmt == "mcap":
        return _export_mcap(path, rec, cols, t0, t1, whole)
    if fmt == "csv":
        return _export_csv(path, names, cols, t0, t1)
    if fmt == "json":
        return _export_json(path, names, cols, t0, t1)
    if fmt == "parquet":
        return _export_parquet(path, names, cols, t0, t1)
    return _export_mat(path, names, cols, t0, t1)


def _export_mcap(path: str | Path, rec: RecordingInfo, cols: list[int], t0: float | None, t1: float | None,
                 whole: bool) -> Iterator[bytes]:
    if whole:  # the file as it is
        with open(path, "rb") as fh:
            while chunk := fh.read(1 << 20):
                yield chunk
        return
    # a window or a subset of signals: a new file with the selected blocks
    keep = [(n, w) for n, w in rec.layout.columns
            if all(i in cols for i in range(rec.layout.slice(n).start, rec.layout.slice(n).stop))]
    sub = Layout(keep)
    idx = [i for n, _ in keep for i in range(rec.layout.slice(n).start, rec.layout.slice(n).stop)]
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "window.mcap"
        sink = McapSink(out, sub, int(rec.meta.get("start_ns", 0)), {k: v for k, v in rec.meta.items() if k != "layout"})
        for b in blocks(path, idx, t0, t1):
            sink.write(b)
        sink.close()
        with open(out, "rb") as fh:
            while chunk := fh.read(1 << 20):
                yield chunk


def _export_csv(path: str | Path, names: list[str], cols: list[int], t0: float | None,
                t1: float | None) -> Iterator[bytes]:
    s = io.StringIO()
    w = csv.writer(s, lineterminator="\n")
    w.writerow(names)
    yield s.getvalue().encode()
    for b in blocks(path, cols, t0, t1):
        s = io.StringIO()
        w = csv.writer(s, lineterminator="\n")
        for row in b.tolist():
            w.writerow([repr(v) for v in row])
        yield s.getvalue().encode()


def _export_json(path: str | Path, names: list[str], cols: list[int], t0: float | None,
                 t1: float | None) -> Iterator[bytes]:
    yield (json.dumps({"columns": names})[:-1] + ', "rows": [').encode()
    first = True
    for b in blocks(path, cols, t0, t1):
        rows = [[v if math.isfinite(v) else None for v in r] for r in b.tolist()]
        text = ",".join(json.dumps(r) for r in rows)
        yield (text if first else "," + text).encode()
        first = False
    yield b"]}"


def _export_parquet(path: str | Path, names: list[str], cols: list[int], t0: float | None,
                    t1: float | None) -> Iterator[bytes]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema([(n, pa.float64()) for n in names])
    spool = _Spool()
    writer = pq.ParquetWriter(spool, schema, compression="zstd")
    for b in blocks(path, cols, t0, t1, size=65536):
        writer.write_table(pa.Table.from_arrays([pa.array(b[:, j]) for j in range(b.shape[1])], schema=schema))
        yield spool.take()
    writer.close()
    yield spool.take()


def _export_mat(path: str | Path, names: list[str], cols: list[int], t0: float | None,
                t1: float | None) -> Iterator[bytes]:
    """MAT v5, one (N, 1) double variable per column. The rows are spooled to a temporary file
    and each column is then written from a memory map, so memory stays bounded."""
    with tempfile.TemporaryFile() as tmp:
        n = 0
        for b in blocks(path, cols, t0, t1, size=65536):
            tmp.write(np.ascontiguousarray(b, dtype="<f8").tobytes())
            n += len(b)
        tmp.flush()
        header = b"MATLAB 5.0 MAT-file, Platform: teletune, Created by teletune from an MCAP recording"
        yield header.ljust(116, b" ") + b"\x00" * 8 + struct.pack("<H", 0x0100) + b"IM"
        k = len(cols)
        mm = np.memmap(tmp, dtype="<f8", mode="r", shape=(n, k)) if n else np.zeros((0, k))
        for j, name in enumerate(names):
            yield from _mat_variable(mat_name(name), mm, j, n)
        del mm


def _pad8(b: bytes) -> bytes:
    return b + b"\x00" * (-len(b) % 8)


def _mat_variable(name: str, mm: Any, j: int, n: int) -> Iterator[bytes]:
    mi_int8, mi_int32, mi_uint32, mi_double, mi_matrix, mx_double = 1, 5, 6, 9, 14, 6
    nm = name.encode()[:63]
    flags = struct.pack("<II", mi_uint32, 8) + struct.pack("<II", mx_double, 0)
    dims = struct.pack("<II", mi_int32, 8) + struct.pack("<ii", n, 1)
    aname = struct.pack("<II", mi_int8, len(nm)) + _pad8(nm)
    real = struct.pack("<II", mi_double, 8 * n)
    body = len(flags) + len(dims) + len(aname) + len(real) + 8 * n
    yield struct.pack("<II", mi_matrix, body) + flags + dims + aname + real
    step = 1 << 16
    for i in range(0, n, step):
        yield np.ascontiguousarray(mm[i:i + step, j], dtype="<f8").tobytes()


__all__ = ["export", "mat_name"]

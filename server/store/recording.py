"""Recordings: one MCAP file per experiment, and the exports made from it (CSV, MAT, Parquet,
JSON, or an MCAP window), streamed in blocks so that memory stays bounded.

The file
--------
* One channel ``/telemetry``: one message per recorded tick, a protobuf message
  ``teletune.Telemetry`` with one field per telemetry block (``t``, ``q``, ``tau``, ``diag_e``,
  ...; a dot becomes ``_``): a ``double``, or a packed ``repeated double`` for a block wider
  than one. Its schema is the message's ``FileDescriptorSet`` (schema encoding ``protobuf``),
  which Foxglove, PlotJuggler and the ROS 2 tools decode. Every row has the same fields, so
  the bytes are written (and read) for a whole block of rows at once with NumPy: float64
  values exactly, NaN and infinity included. (``encoding="json"`` writes JSON with a JSON
  Schema instead, a non-finite value as ``null``; the reader takes both.)
* One channel ``/events``: the worker's events (faults, applied and rejected commands, the
  end), JSON.
* A metadata record ``teletune`` at the start: the layout (block names and widths), the
  experiment id and the scenario, so that a file cut short still says what it holds.
* ``log_time`` is the experiment's start (UTC, ns) plus the sample's time ``t``.

Chunks are zstd-compressed and closed at every :meth:`McapSink.flush`, which the recorder
calls every 50 ms: a file cut short (the server killed) stays readable up to its last complete
chunk, so at most the last 100 ms are lost. Why protobuf and not JSON: ``benchmarks/recording.py``
(docs/rest.md, "Recordings"): the same rows in a tenth of the time and half the bytes.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from .layout import Layout

TOPIC, EVENTS = "/telemetry", "/events"
FORMATS = ("mcap", "csv", "mat", "parquet", "json")
MEDIA_TYPES = {"mcap": "application/octet-stream", "csv": "text/csv", "mat": "application/x-matlab-data",
               "parquet": "application/vnd.apache.parquet", "json": "application/json"}
#: what one recorded tick takes in the file, per value, at the most (zstd-compressed protobuf:
#: 8 bytes a double plus a field tag per block; random doubles, the worst case, do not
#: compress): for refusing up front a run whose recording would not fit
BYTES_PER_VALUE = 12


class RecordingError(ValueError):
    """A file that is not a teletune recording (or not of its own layout), or a request it
    cannot answer: an unknown format, no samples."""


class UnknownSignal(RecordingError, KeyError):
    """A signal name the recording does not hold; the message lists those it does."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def proto_name(name: str) -> str:
    """A protobuf field name for a block: ``diag.e`` -> ``diag_e``."""
    out = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return out if out[:1].isalpha() else "f_" + out


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def proto_descriptor(layout: Layout) -> bytes:
    """The ``FileDescriptorSet`` of ``teletune.Telemetry`` for ``layout`` (the MCAP schema)."""
    from google.protobuf import descriptor_pb2 as d

    fds = d.FileDescriptorSet()
    f = fds.file.add(name="teletune/telemetry.proto", package="teletune", syntax="proto3")
    m = f.message_type.add(name="Telemetry")
    for i, (name, w) in enumerate(layout.columns):
        m.field.add(name=proto_name(name), number=i + 1, type=d.FieldDescriptorProto.TYPE_DOUBLE,
                    label=d.FieldDescriptorProto.LABEL_REPEATED if w > 1 else d.FieldDescriptorProto.LABEL_OPTIONAL,
                    json_name=name)
    return fds.SerializeToString()


class ProtoRows:
    """Encodes rows of ``layout`` as ``teletune.Telemetry`` messages, all of one length: each
    field's tag (and, for a packed vector, its length) at fixed offsets, the doubles between."""

    def __init__(self, layout: Layout):
        template = bytearray()
        self.offsets: list[tuple[int, int]] = []  # (byte offset in a message, its first column)
        for i, (name, w) in enumerate(layout.columns):
            num = i + 1
            if w == 1:
                template += _varint(num << 3 | 1)  # wire type 1: 64-bit
            else:
                template += _varint(num << 3 | 2) + _varint(8 * w)  # wire type 2: packed
            self.offsets.append((len(template), layout.slice(name).start))
            template += bytes(8 * w)
        self.template = np.frombuffer(bytes(template), dtype=np.uint8)
        self.size = len(template)
        self.widths = [w for _, w in layout.columns]

    def encode(self, rows: np.ndarray) -> np.ndarray:
        """(k, size) uint8: row i's message is ``out[i].tobytes()``."""
        k = len(rows)
        out = np.tile(self.template, (k, 1))
        vals = np.ascontiguousarray(rows, dtype="<f8")
        for (off, col), w in zip(self.offsets, self.widths, strict=True):
            out[:, off:off + 8 * w] = vals[:, col:col + w].view(np.uint8).reshape(k, 8 * w)
        return out

    def decode(self, msgs: np.ndarray) -> np.ndarray:
        """(k, size) uint8 messages of this layout -> (k, width) float64."""
        k = len(msgs)
        cols = [msgs[:, off:off + 8 * w].copy().view("<f8").reshape(k, w)
                for (off, _), w in zip(self.offsets, self.widths, strict=True)]
        return np.hstack(cols) if cols else np.zeros((k, 0))


def _schema(layout: Layout) -> dict[str, Any]:
    props: dict[str, Any] = {}
    for name, w in layout.columns:
        num = {"type": ["number", "null"]}
        props[name] = num if w == 1 else {"type": "array", "items": num, "minItems": w, "maxItems": w}
    return {"title": "teletune.Telemetry", "type": "object", "properties": props, "required": list(props)}


class McapSink:
    """Writes telemetry rows (``write``) and events (``event``) to an MCAP file."""

    def __init__(self, path: str | Path, layout: Layout, start_ns: int, meta: dict[str, Any] | None = None,
                 encoding: str = "protobuf"):
        from mcap.writer import CompressionType, Writer

        if encoding not in ("protobuf", "json"):
            raise ValueError(f"encoding = {encoding!r}; allowed: protobuf, json")
        self.encoding = encoding
        self.path = Path(path)
        self.layout = layout
        self.start_ns = int(start_ns)
        self.fh: IO[bytes] = self.path.open("wb")
        self.w = Writer(self.fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="teletune")
        meta = dict(meta or {})
        meta["start_ns"] = self.start_ns
        meta["layout"] = [[n, w] for n, w in layout.columns]
        self.w.add_metadata("teletune", {k: json.dumps(v) for k, v in meta.items()})
        if encoding == "protobuf":
            self.proto = ProtoRows(layout)
            sid = self.w.register_schema("teletune.Telemetry", "protobuf", proto_descriptor(layout))
            self.ch = self.w.register_channel(TOPIC, "protobuf", sid)
        else:
            sid = self.w.register_schema("teletune.Telemetry", "jsonschema", json.dumps(_schema(layout)).encode())
            self.ch = self.w.register_channel(TOPIC, "json", sid)
        eid = self.w.register_schema("teletune.Event", "jsonschema", json.dumps({"type": "object"}).encode())
        self.ev = self.w.register_channel(EVENTS, "json", eid)
        self.seq = 0
        self.rows = 0
        self._blocks = [(name, layout.slice(name)) for name, _ in layout.columns]
        # one row as JSON by a %-template: "%r" of a float is its shortest repr, as json.dumps
        # writes it, and about four times faster than building a dict (non-finite rows, which
        # JSON cannot carry, go through json with null instead)
        self._template = "{" + ",".join(
            f'"{name}":%r' if w == 1 else f'"{name}":[' + ",".join(["%r"] * w) + "]"
            for name, w in layout.columns) + "}"
        self._t = layout.index("t")
        self._last_ns = self.start_ns
        self.closed = False

    def write(self, rows: np.ndarray) -> None:
        """Append rows (k, width) of the layout."""
        if self.encoding == "protobuf":
            self._write_proto(rows)
        else:
            self._write_json(rows)
        self.rows += len(rows)

    def _write_proto(self, rows: np.ndarray) -> None:
        msgs = self.proto.encode(rows)
        t = rows[:, self._t]
        ns = self.start_ns + np.round(np.where(np.isfinite(t), t, 0.0) * 1e9).astype(np.int64)
        add, ch, seq = self.w.add_message, self.ch, self.seq
        for i, stamp in enumerate(ns.tolist()):
            add(ch, log_time=stamp, data=msgs[i].tobytes(), publish_time=stamp, sequence=seq + i)
        self.seq += len(rows)
        if len(rows):
            self._last_ns = int(ns[-1])

    def _write_json(self, rows: np.ndarray) -> None:
        finite_rows = np.isfinite(rows).all(axis=1)
        data = rows.tolist()
        template, add, ch = self._template, self.w.add_message, self.ch
        for ok, vals in zip(finite_rows.tolist(), data, strict=True):
            if ok:
                text = template % tuple(vals)
            else:
                vals = [v if math.isfinite(v) else None for v in vals]
                obj = {name: (vals[sl.start] if sl.stop - sl.start == 1 else vals[sl]) for name, sl in self._blocks}
                text = json.dumps(obj, separators=(",", ":"))
            t = vals[self._t]
            ns = self.start_ns + round(t * 1e9) if t is not None else self._last_ns
            self._last_ns = ns
            add(ch, log_time=ns, data=text.encode(), publish_time=ns, sequence=self.seq)
            self.seq += 1

    def event(self, ev: dict[str, Any], t_ns: int | None = None) -> None:
        ns = self._last_ns if t_ns is None else int(t_ns)
        self.w.add_message(self.ev, log_time=ns, data=json.dumps(ev, default=str).encode(), publish_time=ns,
                           sequence=self.seq)
        self.seq += 1

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS (a SIGKILL loses nothing flushed)."""
        self.w.flush()

    def close(self) -> None:
        """Write the summary and index, and close the file."""
        if self.closed:
            return
        self.closed = True
        try:
            self.w.finish()
        finally:
            self.fh.close()

    def abandon(self) -> None:
        """Close the file without writing more (the disk is full): what was flushed stays readable."""
        self.closed = True
        try:
            self.fh.close()
        except OSError:
            pass


# -- reading ------------------------------------------------------------------------------------
@dataclass
class RecordingInfo:
    layout: Layout
    meta: dict[str, Any]


def _records(path: str | Path) -> Iterator[Any]:
    """The file's records in order; a file cut short ends at its last complete record."""
    from mcap.exceptions import McapError
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as fh:
        it = StreamReader(fh, record_size_limit=1 << 30).records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except (McapError, struct.error, EOFError, ValueError):
                return  # a truncated chunk or record: the file ends here
            yield rec


def info(path: str | Path) -> RecordingInfo:
    from mcap.records import Metadata

    for rec in _records(path):
        if isinstance(rec, Metadata) and rec.name == "teletune":
            meta = {k: json.loads(v) for k, v in rec.metadata.items()}
            return RecordingInfo(Layout(meta["layout"]), meta)
    raise RecordingError(f"{path}: not a teletune recording (no 'teletune' metadata record)")


def select(layout: Layout, signals: Sequence[str] | None) -> list[int]:
    """The flat column indices of ``signals`` (block names such as ``q``, or single columns such
    as ``q.1``); ``t`` is always first. Unknown names raise ``KeyError`` listing the valid ones."""
    names = layout.names()
    if not signals:
        return list(range(len(names)))
    cols = [names.index("t")]
    for s in signals:
        if s in layout:
            cols += list(range(layout.slice(s).start, layout.slice(s).stop))
        elif s in names:
            cols.append(names.index(s))
        else:
            raise UnknownSignal(f"signals: {s!r} is not a recorded signal; signals: {', '.join(n for n, _ in layout.columns)}")
    return list(dict.fromkeys(cols))


def blocks(path: str | Path, cols: Sequence[int] | None = None, t0: float | None = None, t1: float | None = None,
           size: int = 4096) -> Iterator[np.ndarray]:
    """The recorded rows as float64 blocks of at most ``size`` rows, columns ``cols`` (default
    all), with t0 <= t <= t1; memory stays bounded by ``size``."""
    from mcap.records import Channel, Message, Metadata

    layout: Layout | None = None
    channel: int | None = None
    encoding = "protobuf"
    proto: ProtoRows | None = None
    buf: list[Any] = []

    def flush() -> np.ndarray | None:
        if not buf:
            return None
        assert layout is not None
        if encoding == "protobuf":
            assert proto is not None
            raw = b"".join(buf)
            if len(raw) != proto.size * len(buf):
                raise RecordingError(f"{path}: a telemetry message is not of this recording's layout")
            a = proto.decode(np.frombuffer(raw, dtype=np.uint8).reshape(len(buf), proto.size))
        else:
            a = np.array([_json_row(m, layout) for m in buf], dtype=np.float64)
        buf.clear()
        tcol = a[:, 0]
        keep = np.ones(len(a), bool)
        if t0 is not None:
            keep &= tcol >= t0
        if t1 is not None:
            keep &= tcol <= t1
        a = a[keep]
        return a if cols is None else a[:, list(cols)]

    for rec in _records(path):
        if isinstance(rec, Metadata) and rec.name == "teletune":
            layout = Layout(json.loads(rec.metadata["layout"]))
            proto = ProtoRows(layout)
        elif isinstance(rec, Channel) and rec.topic == TOPIC:
            channel, encoding = rec.id, rec.message_encoding
        elif isinstance(rec, Message) and rec.channel_id == channel and layout is not None:
            buf.append(rec.data)
            if len(buf) >= size:
                a = flush()
                if a is not None and len(a):
                    yield a
    a = flush()
    if a is not None and len(a):
        yield a


def _json_row(data: bytes, layout: Layout) -> list[float]:
    obj = json.loads(data)
    row: list[float] = []
    for name, w in layout.columns:
        v = obj[name]
        if w == 1:
            row.append(math.nan if v is None else v)
        else:
            row += [math.nan if x is None else x for x in v]
    return row


def read_all(path: str | Path, cols: Sequence[int] | None = None) -> np.ndarray:
    """Every row at once (tests and small files)."""
    parts = list(blocks(path, cols))
    width = len(cols) if cols is not None else info(path).layout.width
    return np.vstack(parts) if parts else np.zeros((0, width))


def file_size(path: str | Path) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0


def write_rows(path: str | Path, layout: Layout, rows: Iterable[np.ndarray], start_ns: int,
               meta: dict[str, Any] | None = None, encoding: str = "protobuf") -> int:
    """A whole recording from blocks of rows (the offline simulator's result); returns its size."""
    sink = McapSink(path, layout, start_ns, meta, encoding)
    for b in rows:
        sink.write(b)
    sink.close()
    return file_size(path)


__all__ = [
    "BYTES_PER_VALUE",
    "EVENTS",
    "FORMATS",
    "MEDIA_TYPES",
    "TOPIC",
    "McapSink",
    "ProtoRows",
    "RecordingError",
    "RecordingInfo",
    "UnknownSignal",
    "blocks",
    "file_size",
    "info",
    "proto_descriptor",
    "proto_name",
    "read_all",
    "select",
    "write_rows",
]

"""MCAP recordings and their exports: exact round trips, windows, files cut short, a full disk."""

import io
import json
import os

import numpy as np
import pytest

from server.realtime.telemetry import Layout
from server.store import exports, recording

LAYOUT = Layout([("t", 1), ("q", 3), ("tau", 3), ("diag.e", 2)])
START = 1_765_000_000_000_000_000


def rows(n=5000, seed=0):
    rng = np.random.default_rng(seed)
    r = rng.standard_normal((n, LAYOUT.width)) * np.logspace(-12, 3, LAYOUT.width)
    r[:, 0] = np.arange(n) * 1e-3
    return r


@pytest.fixture
def rec(tmp_path):
    data = rows()
    data[7, 2] = np.nan
    data[8, 3] = np.inf
    path = tmp_path / "recording.mcap"
    recording.write_rows(path, LAYOUT, [data[i:i + 700] for i in range(0, len(data), 700)], START, {"id": "abc"})
    return path, data


def test_round_trip_is_exact_nan_and_infinity_included(rec):
    path, data = rec
    back = recording.read_all(path)
    assert back.shape == data.shape
    assert np.array_equal(back, data, equal_nan=True) and back[8, 3] == np.inf
    meta = recording.info(path).meta
    assert meta["id"] == "abc" and meta["start_ns"] == START and recording.info(path).layout == LAYOUT


def test_the_json_encoding_round_trips_with_nonfinite_values_as_nan(tmp_path):
    data = rows(300)
    data[7, 2], data[8, 3] = np.nan, np.inf
    path = tmp_path / "j.mcap"
    recording.write_rows(path, LAYOUT, [data], START, encoding="json")
    expect = data.copy()
    expect[8, 3] = np.nan  # JSON has no infinity: written as null, read as NaN
    assert np.array_equal(recording.read_all(path), expect, equal_nan=True)


def test_the_file_opens_with_the_mcap_librarys_own_indexed_reader(rec):
    from mcap.reader import make_reader

    path, data = rec
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(data)
        msgs = list(reader.iter_messages(topics=["/telemetry"]))
    schema, channel, message = msgs[9]
    assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf" and schema.name == "teletune.Telemetry"
    assert message.log_time == START + 9_000_000
    # decoded by the protobuf library from the schema in the file, as Foxglove and PlotJuggler do
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("teletune.Telemetry"))
    m = cls.FromString(message.data)
    assert m.t == data[9, 0] and list(m.q) == data[9, 1:4].tolist()
    assert list(m.diag_e) == data[9, 7:9].tolist() and list(m.tau) == data[9, 4:7].tolist()
    # and what the library writes for those values, we write
    assert cls(t=m.t, q=m.q, tau=m.tau, diag_e=m.diag_e).SerializeToString() == message.data


def test_exports_agree_with_the_recording(rec, tmp_path):
    import pyarrow.parquet as pq
    import scipy.io

    path, data = rec
    expect = data.copy()
    expect[8, 3] = np.nan
    w = (data[:, 0] >= 0.5) & (data[:, 0] <= 1.25)

    csv = b"".join(exports.export(path, "csv", ["tau"], 0.5, 1.25)).decode().splitlines()
    assert csv[0] == "t,tau.0,tau.1,tau.2"
    got = np.array([[float(v) for v in line.split(",")] for line in csv[1:]])
    assert np.array_equal(got, expect[w][:, [0, 4, 5, 6]])

    (tmp_path / "x.mat").write_bytes(b"".join(exports.export(path, "mat", ["q", "diag.e.1"])))
    m = scipy.io.loadmat(tmp_path / "x.mat")
    assert sorted(k for k in m if not k.startswith("__")) == ["diag_e_1", "q_0", "q_1", "q_2", "t"]
    assert np.array_equal(m["q_1"][:, 0], expect[:, 2], equal_nan=True)
    assert np.array_equal(m["diag_e_1"][:, 0], expect[:, 8])

    table = pq.read_table(io.BytesIO(b"".join(exports.export(path, "parquet"))))
    assert table.column_names == LAYOUT.names()
    assert np.array_equal(table.column("tau.2").to_numpy(), expect[:, 6])

    j = json.loads(b"".join(exports.export(path, "json", ["q.0"], None, 0.002)))
    assert j == {"columns": ["t", "q.0"], "rows": [[0.0, data[0, 1]], [0.001, data[1, 1]], [0.002, data[2, 1]]]}

    window = tmp_path / "w.mcap"
    window.write_bytes(b"".join(exports.export(path, "mcap", ["q"], 1.0, 1.01)))
    assert recording.info(window).layout == Layout([("t", 1), ("q", 3)])
    assert np.array_equal(recording.read_all(window), expect[1000:1011, :4])
    whole = b"".join(exports.export(path, "mcap"))
    assert whole == path.read_bytes()


def test_bad_export_requests_name_what_is_allowed(rec):
    path, _ = rec
    with pytest.raises(KeyError, match=r"'x' is not a recorded signal; signals: t, q, tau, diag\.e"):
        list(exports.export(path, "csv", ["x"]))
    with pytest.raises(ValueError, match="format = 'xls'; allowed: mcap, csv, mat, parquet, json"):
        list(exports.export(path, "xls"))


def test_a_file_cut_short_reads_up_to_its_last_complete_chunk(tmp_path):
    data = rows(3000)
    path = tmp_path / "cut.mcap"
    sink = recording.McapSink(path, LAYOUT, START)
    for i in range(0, 3000, 100):  # 100 rows, then a flush: as the recorder does every 50 ms
        sink.write(data[i:i + 100])
        sink.flush()
    sink.close()
    full = path.read_bytes()
    for frac in (0.33, 0.5, 0.67, 0.9):
        cut = int(len(full) * frac)
        (tmp_path / "part.mcap").write_bytes(full[:cut])
        back = recording.read_all(tmp_path / "part.mcap")
        assert len(back) % 100 == 0  # whole chunks only, never a torn row
        assert 3000 * frac - 300 <= len(back) < 3000  # the chunk being cut is lost, not the ones before
        assert np.array_equal(back, data[:len(back)])
    (tmp_path / "part.mcap").write_bytes(full[:len(full) - 10])  # only the summary is lost
    assert len(recording.read_all(tmp_path / "part.mcap")) == 3000


def test_a_full_disk_stops_the_recording_with_an_error_and_reading_goes_on(tmp_path):
    """/dev/full fails every write with ENOSPC, as a full disk does."""
    from server.realtime.recorder import Recorder
    from server.realtime.telemetry import Ring, Writer

    ring = Ring.create(LAYOUT.width, 4096)
    try:
        os.symlink("/dev/full", tmp_path / "recording.mcap")
        sink = recording.McapSink(tmp_path / "recording.mcap", LAYOUT, START)
        rec = Recorder(ring, LAYOUT.names(), tmp_path, period=0.01, mcap=sink)
        seen = []
        rec.callbacks.append(lambda r: seen.append(len(r)))
        rec.start()
        data = rows(500)
        writer = Writer(ring)
        for r in data:
            writer.write(r)
        import time

        deadline = time.monotonic() + 10
        while sum(seen) < 500 and time.monotonic() < deadline:
            time.sleep(0.01)
        out = rec.finish(csv_name=None)
        assert rec.error is not None and "No space left on device" in rec.error and "control went on" in rec.error
        assert sum(seen) == 500 and len(out) == 500  # the rows kept coming after the error
        assert np.array_equal(np.asarray(out), data)
    finally:
        ring.close()


def test_live_stats_are_the_loop_stats_of_the_last_window_and_follow_each_update():
    """LiveStats computes once per update, not per reader; what it reports must still be :func:`loop_stats` of the last ``window`` rows, after every
    update, and a reader's copy must not alias the cache."""
    from server.realtime.recorder import LiveStats, loop_stats

    cols = ["t", "wall", "q.0", "late_us", "compute_us", "busy_us", "missed", "miss_run"]
    rng = np.random.default_rng(3)
    n = 2500
    data = np.zeros((n, len(cols)))
    data[:, 1] = np.cumsum(1e-3 + 1e-5 * rng.standard_normal(n))
    data[:, 2] = rng.standard_normal(n)
    data[:, 3] = rng.exponential(5.0, n)
    data[:, 4] = rng.exponential(40.0, n)
    data[:, 5] = data[:, 4] + 3.0
    data[:, 6] = np.cumsum(rng.random(n) < 0.01)
    data[:, 7] = rng.integers(0, 3, n)
    live = LiveStats(cols, 1000.0)
    for a, b in ((0, 300), (300, 1200), (1200, 2500)):
        live.update(data[a:b])
    assert np.array_equal(live.buf, data[-1000:])
    # the window is the last 1000 rows
    want = loop_stats(data[-1000:], cols, 1000.0)
    got = live.stats()
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert got[k] == pytest.approx(v, rel=1e-12), k
    got["ticks"] = -1  # the caller's copy
    assert live.stats()["ticks"] == 1000
    live.update(data[:10] * 0 + data[-1])  # ten copies of the last row: p99 of late moves to its value
    assert live.stats()["wake_late_p99_us"] == pytest.approx(np.percentile(np.r_[data[-990:, 3], [data[-1, 3]] * 10], 99))


def test_an_event_never_waits_for_a_slow_write_and_is_recorded(tmp_path):
    """The event pump calls Recorder.event under the session's lock while a command waits for
    its Applied event: it must not wait for the recorder's file writes. A write held up (as by
    a stalled disk) for 2 s: the event returns at once, and is in the file after the finish."""
    import threading
    import time

    from mcap.reader import make_reader

    from server.realtime.recorder import Recorder
    from server.realtime.telemetry import Ring, Writer

    ring = Ring.create(LAYOUT.width, 4096)
    try:
        sink = recording.McapSink(tmp_path / "recording.mcap", LAYOUT, START)
        entered, release = threading.Event(), threading.Event()
        write = sink.write

        def slow_write(r):
            entered.set()
            release.wait(2.0)
            write(r)

        sink.write = slow_write
        rec = Recorder(ring, LAYOUT.names(), tmp_path, period=0.01, mcap=sink).start()
        writer = Writer(ring)
        for r in rows(50):
            writer.write(r)
        assert entered.wait(5.0)  # the recorder's thread is inside the held write
        t0 = time.monotonic()
        rec.event({"type": "applied", "seqs": [1]})
        waited = time.monotonic() - t0
        release.set()
        rec.finish(csv_name=None)
        assert waited < 0.5, waited
        with open(tmp_path / "recording.mcap", "rb") as fh:
            evs = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=[recording.EVENTS])]
        assert evs == [{"type": "applied", "seqs": [1]}]
    finally:
        ring.close()

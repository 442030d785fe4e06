"""The recording's message encoding: protobuf against JSON, on real telemetry, in one run.

    .venv/bin/python benchmarks/recording.py [--scenario ch7-teleop] [--repeat 5]

The rows are those of an offline run of the scenario (server.offline.result_layout), written
as the realtime recorder writes them: blocks of 50 rows (50 ms at 1 kHz), a flush (a closed,
zstd-compressed chunk) after each. Printed: the time to write a row and the bytes per row in
the file (best of ``--repeat``), and the time to read a row back, JSON as the baseline.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="ch7-teleop")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    import scenarios
    from scenarios.run import run
    from server.offline import result_layout
    from server.store import recording

    sc = scenarios.with_overrides(scenarios.load(args.scenario), {"duration": args.duration})
    layout, rows = result_layout(run(sc).result)
    n = len(rows)
    out: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as d:
        for enc in ("json", "protobuf"):
            best_w, best_r, size = np.inf, np.inf, 0
            for _ in range(args.repeat):
                path = Path(d) / f"{enc}.mcap"
                t0 = time.perf_counter()
                sink = recording.McapSink(path, layout, 0, encoding=enc)
                for i in range(0, n, 50):
                    sink.write(rows[i:i + 50])
                    sink.flush()
                sink.close()
                best_w = min(best_w, time.perf_counter() - t0)
                size = path.stat().st_size
                t0 = time.perf_counter()
                back = recording.read_all(path)
                best_r = min(best_r, time.perf_counter() - t0)
                assert np.array_equal(back, rows, equal_nan=True)
            out[enc] = {"write_us": best_w / n * 1e6, "read_us": best_r / n * 1e6, "bytes": size / n}
    base = out["json"]
    print(f"{args.scenario}: {n} rows of {layout.width} values, blocks of 50 rows, a chunk per block (zstd)")
    print(f"{'encoding':<10} {'write/row':>11} {'x json':>7} {'bytes/row':>10} {'x json':>7} {'read/row':>10} {'x json':>7}")
    for enc, r in out.items():
        print(f"{enc:<10} {r['write_us']:>9.2f}us {r['write_us'] / base['write_us']:>7.2f} {r['bytes']:>10.1f} "
              f"{r['bytes'] / base['bytes']:>7.2f} {r['read_us']:>8.2f}us {r['read_us'] / base['read_us']:>7.2f}")
    print(f"raw float64: {8 * layout.width} bytes/row")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

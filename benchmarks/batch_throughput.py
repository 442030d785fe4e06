"""Batch throughput and memory (issue 15), with its baseline in the same run.

Throughput: ``--runs`` variants (default 1000) of ``ch3-emk-nullspace``, 10 s each, sampled at
1 kHz, a seeded random sample over K_r and the plant's p1, run as one batch on the local
backend (a pool of spawned processes, one per core). Reported in simulated seconds per wall
second per core, against the baseline of running variants one at a time through
``teletune run`` (``--baseline`` of them, timed, each a new process: what a script without
batches does). Target: at least 300x real time per core.

Memory: ``--memory-runs`` short runs (default 10000, 0.05 s each) with the rows going only to
a callback (``keep=False``, as the server streams them to its store): the parent's resident
memory is sampled every 0.25 s; flat means the end is within a few MB of the start.

    .venv/bin/python benchmarks/batch_throughput.py [--runs 1000] [--baseline 5] [--memory-runs 10000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

SCENARIO = "ch3-emk-nullspace"
SWEEP = {"gains.Kr": {"dist": "uniform", "low": 0.5, "high": 1.0},  # what a 1 kHz hold holds
         "plant.scale.p1": {"dist": "uniform", "low": 0.8, "high": 1.2}}


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _spec(runs: int, duration: float):
    import scenarios
    from scenarios.batch import BatchSpec

    base = scenarios.with_overrides(scenarios.load(SCENARIO), {"mode": "sampled", "rate": 1000.0, "duration": duration})
    return BatchSpec(name="throughput", scenario=base.model_dump(mode="json"), metrics=("e_final", "e_rms"),
                     sweep={"type": "random", "samples": runs, "seed": 1, "params": SWEEP})


def throughput(runs: int, workers: int) -> tuple[float, int, int]:
    """(wall seconds, runs finished, failed) of the batch, the pool's start-up included."""
    from server.batches import run_batch

    spec = _spec(runs, 10.0)
    spec.expand()
    t0 = time.perf_counter()
    rows = run_batch(spec, workers)
    wall = time.perf_counter() - t0
    return wall, sum(r["status"] == "finished" for r in rows), sum(r["status"] == "failed" for r in rows)


def baseline(n: int) -> float:
    """Median wall seconds of one variant through ``teletune run`` (a new process each)."""
    import statistics

    from scenarios.batch import BatchSpec  # noqa: F401  (the parent's imports, out of the figure)

    exe = str(Path(sys.executable).with_name("teletune"))
    runs = _spec(n, 10.0).expand()
    times = []
    for r in runs:
        sets = [f"--set={k}={v}" for k, v in r.items()]
        t0 = time.perf_counter()
        p = subprocess.run([exe, "run", SCENARIO, "--mode", "sampled", "--rate", "1000", "--duration", "10", *sets,
                            "--json", "--out", "/tmp/teletune-bench-batch"], capture_output=True, text=True)
        times.append(time.perf_counter() - t0)
        if p.returncode != 0:
            raise SystemExit(f"teletune run failed: {p.stderr[-500:]}")
        json.loads(p.stdout)
    return statistics.median(times)


def memory(runs: int, workers: int) -> tuple[float, float, float, float]:
    """(RSS at start, peak, end [MB], wall seconds) of a ``runs``-run batch streamed to a callback."""
    from server.batches import run_batch

    spec = _spec(runs, 0.05)
    samples: list[float] = []
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            samples.append(_rss_mb())
            time.sleep(0.25)

    count = [0]
    start = _rss_mb()
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t0 = time.perf_counter()
    run_batch(spec, workers, on_row=lambda row: count.__setitem__(0, count[0] + 1), keep=False)
    wall = time.perf_counter() - t0
    done.set()
    th.join()
    assert count[0] == runs, count
    return start, max(samples), _rss_mb(), wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--baseline", type=int, default=5)
    ap.add_argument("--memory-runs", type=int, default=10000)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args()
    cores = args.workers
    base_s = baseline(args.baseline)
    base_x = 10.0 / base_s  # simulated seconds per wall second, one core
    wall, ok, failed = throughput(args.runs, cores)
    x = args.runs * 10.0 / wall / cores
    print(f"baseline, one variant per `teletune run` (median of {args.baseline}): {base_s:.2f} s, "
          f"{base_x:.1f}x real time per core")
    print(f"batch of {args.runs} variants on {cores} processes: {wall:.1f} s ({ok} finished, {failed} failed), "
          f"{x:.1f}x real time per core = {x / base_x:.1f}x the baseline")
    print(f"target >= 300x real time per core: {'met' if x >= 300 else 'NOT met'}")
    if args.memory_runs:
        m0, peak, m1, mwall = memory(args.memory_runs, cores)
        print(f"memory over a {args.memory_runs}-run batch ({mwall:.0f} s): RSS {m0:.0f} MB at the start, "
              f"peak {peak:.0f} MB, {m1:.0f} MB at the end ({m1 - m0:+.1f} MB)")


if __name__ == "__main__":
    main()

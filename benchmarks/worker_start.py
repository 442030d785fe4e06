"""Start-to-first-tick of a realtime worker: a new process (cold) against one spawned ahead
(warm, :class:`server.realtime.handle.WarmWorker`), interleaved in the same run.

Measured from the moment a caller with a validated spec asks for a worker (``WorkerHandle``:
the parent's probe, the spawn or the hand-over, the worker's build and warm-up ticks) to the
first telemetry record in the ring. numba's cache is warm in both (the first run after an
install compiles; see docs/benchmarks.md). The warm worker's own warm-up happens before it is used and
is reported apart. Target: warm at most 0.5 s.

    .venv/bin/python benchmarks/worker_start.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import time


def _first_tick(spec: dict, warm=None) -> float:
    from server.realtime.handle import WorkerHandle

    t0 = time.perf_counter()
    h = WorkerHandle(spec, warm=warm)
    h.start()
    while h.ring.count < 1:
        time.sleep(2e-4)
    dt = time.perf_counter() - t0
    h.close()
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    from server.realtime.handle import WarmWorker

    scenarios_ = ("ch3-emk-nullspace", "ch7-teleop-offset", "ch8-teleop-redundant")
    _first_tick({"scenario": scenarios_[0], "duration": 0.2})  # the parent's own imports, out of the figures
    cold: dict[str, list[float]] = {s: [] for s in scenarios_}
    warm: dict[str, list[float]] = {s: [] for s in scenarios_}
    warm_up: list[float] = []
    for _ in range(args.rounds):
        for sid in scenarios_:
            spec = {"scenario": sid, "duration": 0.2}
            cold[sid].append(_first_tick(spec))
            w = WarmWorker()
            assert w.ready(timeout=120)
            warm_up.append(w.warm_s or 0.0)
            warm[sid].append(_first_tick(spec, warm=w))
    print(f"start to first tick, median of {args.rounds} rounds (min-max):")
    print(f"{'scenario':<24} {'cold [s]':>16} {'warm [s]':>16} {'warm / cold':>12}")
    for sid in scenarios_:
        c, w = statistics.median(cold[sid]), statistics.median(warm[sid])
        print(f"{sid:<24} {c:6.3f} ({min(cold[sid]):.3f}-{max(cold[sid]):.3f}) {w:6.3f} ({min(warm[sid]):.3f}-{max(warm[sid]):.3f})"
              f" {w / c:12.2f}")
    print(f"a warm worker's own warm-up (before it is used): median {statistics.median(warm_up):.2f} s")
    worst = max(statistics.median(v) for v in warm.values())
    print(f"target warm <= 0.5 s: {'met' if worst <= 0.5 else 'NOT met'} (worst median {worst:.3f} s)")


if __name__ == "__main__":
    main()

"""The realtime worker against a bare loop on the same machine, in the same run.

1. Bare loop: a spawned process with the worker's realtime settings and clock
   (server.realtime.rt), doing nothing in its ticks, for the same duration. This is the machine's
   floor: on a shared VM the host alone makes a sleep-then-spin loop miss some ticks.
2. Worker: teleoperation of two simulated Omnis (ch7-teleop) at 1 kHz, the recorder on, and
   a reader taking the newest sample at 60 Hz (as the dashboard will). The whole loop is
   compiled (server/realtime/_fast_loop.py).
3. The same with a CPU-heavy telemetry reader (another process re-reading the whole ring
   and computing over it without pause).
4. The same with a command flood (a thread sending commands as fast as the bounded queue
   takes them).
5. The worker with the Python loop around the compiled tick (``compiled_loop`` off): what
   the compiled loop gains.
6. The compute floor: the bare loop running a fixed compiled workload each tick, as long
   with warm caches as the worker's compiled tick (25 us); its p99 wall time is what this
   host and cold caches make of that much work.

The host's noise drifts over minutes, so the conditions are interleaved: ``--rounds``
rounds of duration/rounds seconds each, bare loop first in every round, and the statistics
pooled over the rounds.

Reported: missed-tick rate, p99 wake lateness, p99 compute, each against the bare loop.
Targets (issue 5): missed ticks and p99 wake lateness within 1.5x of the bare loop's,
p99 compute < 200 us, and 3. and 4. changing neither.

With ``--every-scenario SECONDS``: each built-in scenario instead, the compiled loop against the
Python loop around the same experiment, compute p99 (target < 200 us for every one, issue 14).

Run: .venv/bin/python benchmarks/realtime_loop.py [--duration 60] [--every-scenario 5]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import threading
import time

import numpy as np


def bare_loop(duration: float, rate: float, work_us: float, out: mp.Queue) -> None:
    """The floor: the worker's clock and settings; with work_us > 0, each tick runs a fixed
    compiled workload that takes work_us with warm caches, and its wall time is the
    "compute" floor (what the host and cold caches make of a fixed amount of work)."""
    import numba as nb

    from server.realtime.rt import DeadlineClock, realtime_setup

    @nb.njit(cache=False)
    def work(a, reps):
        s = 0.0
        for _ in range(reps):
            for i in range(a.shape[0]):
                s += np.sin(a[i] + s * 1e-9)
        return s

    a = np.linspace(0, 1, 256)
    reps = 1
    if work_us > 0:
        work(a, 1)
        t = time.perf_counter()
        work(a, 1000)
        per = (time.perf_counter() - t) / 1000
        reps = max(1, round(work_us * 1e-6 / per))
    realtime_setup()
    clock = DeadlineClock(rate)
    n = round(duration * rate)
    late, comp, missed, prev = [], [], 0, -1
    while True:
        w = clock.wait()
        if w.k >= n:
            missed += n - 1 - prev
            break
        if work_us > 0:
            t0 = time.perf_counter()
            work(a, reps)
            comp.append(time.perf_counter() - t0)
        missed += w.missed
        late.append(w.late)
        prev = w.k
    out.put({"ticks": len(late), "missed": missed, "late": np.array(late), "comp": np.array(comp or [0.0])})


def run_bare(duration: float, rate: float, work_us: float = 0.0) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=bare_loop, args=(duration, rate, work_us, q))
    p.start()
    r = q.get()
    p.join()
    return {"n": round(duration * rate), "missed": r["missed"], "late_us": r["late"] * 1e6, "compute_us": r["comp"] * 1e6}


def heavy_reader(ring_name: str, stop: mp.Event) -> None:
    from server.realtime import telemetry
    ring = telemetry.Ring.attach(ring_name)
    while not stop.is_set():  # re-read everything, compute, forever
        rows = telemetry.Reader(ring, max(0, ring.count - ring.capacity + 1)).read().rows
        if len(rows):
            np.fft.rfft(rows, axis=0)
    ring.close()


def run_worker(duration: float, rate: float, mode: str, scenario: str = "ch7-teleop") -> dict:
    from server.realtime.handle import CommandQueueFull, WorkerHandle
    from server.realtime.recorder import Recorder, loop_stats

    h = WorkerHandle({"scenario": scenario, "duration": duration, "rate": rate, "compiled_loop": mode != "python_loop",
                      "miss_run_limit": 100000})
    info = h.start()
    cols = info.columns
    rec = Recorder(h.ring, cols, tempfile.mkdtemp(prefix="teletune-bench-")).start()
    stop = threading.Event()
    reader = h.reader(None)

    def view() -> None:  # the dashboard: the newest sample at 60 Hz
        while not stop.is_set():
            reader.latest()
            time.sleep(1 / 60)

    threads = [threading.Thread(target=view, daemon=True)]
    sent = refused = 0
    if mode == "flood":
        def flood() -> None:
            nonlocal sent, refused
            while not stop.is_set():
                try:
                    h.send({"type": "resume"})  # changes nothing: each one brings the compiled loop back to Python
                    sent += 1
                except CommandQueueFull:
                    refused += 1
                    time.sleep(0)
        threads.append(threading.Thread(target=flood, daemon=True))
    procs = []
    pstop = mp.get_context("spawn").Event()
    if mode == "heavy_reader":
        p = mp.get_context("spawn").Process(target=heavy_reader, args=(h.ring.name, pstop))
        p.start()
        procs.append(p)
    for t in threads:
        t.start()
    while h.alive:
        time.sleep(0.1)
    stop.set()
    pstop.set()
    for p in procs:
        p.join(10)
    h.events()
    data = rec.finish(csv_name=None)
    st = loop_stats(data, cols, rate, h.finished.missed if h.finished else None)
    h.close()
    out = {"n": round(duration * rate), "missed": st["missed_ticks"], "late_us": data[:, cols.index("late_us")],
           "compute_us": data[:, cols.index("compute_us")], "sent": sent, "refused": refused,
           "compiled_loop": bool(info.compiled_loop), "kind": info.kind}
    if info.kind == "arm":  # the task error at the end [m]
        x, xd = (data[-1, [j for j, c in enumerate(cols) if c.startswith(k + ".") or c == k]] for k in ("x", "xd"))
        out["error_final"] = float(np.linalg.norm(x - xd)) if x.shape == xd.shape else None
    else:
        out["error_final"] = float(data[-1, cols.index("xE_norm")])
    return out


def every_scenario(duration: float, rate: float, only: list[str] | None = None) -> None:
    """Each built-in scenario on the sim device for ``duration`` s: the compiled loop against the
    Python loop around the same experiment (``compiled_loop`` off), compute p99 and its ratio."""
    import scenarios

    print(f"every built-in scenario, {duration:g} s at {rate:g} Hz on the sim device: compute p99 [us], "
          f"the compiled loop against the Python loop in the same run")
    print(f"{'scenario':<30} {'compiled':>8} {'compiled p99':>13} {'Python p99':>11} {'ratio':>6} {'missed':>7} "
          f"{'error end':>10}")
    rows = {}
    for sid in only or scenarios.available():
        a = run_worker(duration, rate, "plain", sid)
        b = run_worker(duration, rate, "python_loop", sid)
        pa, pb = float(np.percentile(a["compute_us"], 99)), float(np.percentile(b["compute_us"], 99))
        rows[sid] = {"compiled_loop": a["compiled_loop"], "compute_p99_us": pa, "python_compute_p99_us": pb,
                     "missed": a["missed"], "error_final": a["error_final"]}
        err = "n/a" if a["error_final"] is None else f"{a['error_final']:.1e}"
        print(f"{sid:<30} {a['compiled_loop']!s:>8} {pa:>11.1f}us {pb:>9.1f}us {pb / pa:>6.1f} {a['missed']:>7d} {err:>10}")
    worst = max(r["compute_p99_us"] for r in rows.values())
    print(f"target compute p99 < 200 us for every scenario: {'met' if worst < 200 else 'NOT met'} (worst {worst:.1f} us)")
    print(json.dumps(rows))


def pooled(runs: list[dict]) -> dict:
    n = sum(r["n"] for r in runs)
    missed = sum(r["missed"] for r in runs)
    late = np.concatenate([r["late_us"] for r in runs])
    comp = np.concatenate([r["compute_us"] for r in runs])
    return {"missed": missed, "missed_rate": missed / n, "wake_late_p99_us": float(np.percentile(late, 99)),
            "compute_p99_us": float(np.percentile(comp, 99)), "sent": sum(r.get("sent", 0) for r in runs),
            "refused": sum(r.get("refused", 0) for r in runs),
            # the spread over the rounds (the host drifts): per-round missed ticks and p99 lateness
            "rounds_missed": [int(r["missed"]) for r in runs],
            "rounds_wake_late_p99_us": [round(float(np.percentile(r["late_us"], 99)), 1) for r in runs]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--work-us", type=float, default=25.0,
                    help="the fixed workload of the compute floor [us, warm caches]; 25 us is the compiled tick's")
    ap.add_argument("--every-scenario", type=float, metavar="SECONDS",
                    help="instead: each built-in scenario for this long, compiled against the Python loop")
    ap.add_argument("--scenarios", help="with --every-scenario: only these (comma-separated ids)")
    args = ap.parse_args()
    if args.every_scenario:
        every_scenario(args.every_scenario, args.rate, args.scenarios.split(",") if args.scenarios else None)
        return
    D, R = args.duration, args.rate
    seg = D / args.rounds
    modes = (("worker", "plain"), ("worker + heavy reader", "heavy_reader"), ("worker + command flood", "flood"),
             ("worker, Python loop", "python_loop"))
    work_label = f"bare loop + {args.work_us:g} us fixed work"
    runs: dict[str, list[dict]] = {"bare loop": [], work_label: [], **{label: [] for label, _ in modes}}
    for _ in range(args.rounds):
        runs["bare loop"].append(run_bare(seg, R))
        runs[work_label].append(run_bare(seg, R, args.work_us))
        for label, mode in modes:
            runs[label].append(run_worker(seg, R, mode))
    res = {k: pooled(v) for k, v in runs.items()}
    b, bw = res["bare loop"], res[work_label]
    print(f"{D:g} s at {R:g} Hz per condition, in {args.rounds} interleaved rounds; ch7-teleop (two simulated Omnis), "
          f"recorder on, telemetry read at 60 Hz")
    print(f"{'':<30} {'missed':>7} {'rate':>8} {'x bare':>7} {'wake p99':>10} {'x bare':>7} {'x work':>7} {'compute p99':>12}")

    def ratio(a: float, c: float) -> float:
        return a / c if c else float("nan")

    for label, r in res.items():
        print(f"{label:<30} {r['missed']:>7d} {100 * r['missed_rate']:>7.3f}% {ratio(r['missed_rate'], b['missed_rate']):>7.2f}"
              f" {r['wake_late_p99_us']:>8.1f}us {ratio(r['wake_late_p99_us'], b['wake_late_p99_us']):>7.2f}"
              f" {ratio(r['wake_late_p99_us'], bw['wake_late_p99_us']):>7.2f} {r['compute_p99_us']:>10.1f}us")
        print(f"{'':<30} rounds: missed {r['rounds_missed']}, wake p99 {r['rounds_wake_late_p99_us']} us")
    print("x work: against the bare loop doing the fixed compiled work (a loop that computes each tick)")
    f = res["worker + command flood"]
    print(f"command flood: {f['sent']} commands taken, {f['refused']} refused (queue full)")
    print(json.dumps(res))


if __name__ == "__main__":
    main()

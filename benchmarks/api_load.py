"""A realtime experiment served over REST, with and without clients, in the same run.

    .venv/bin/python benchmarks/api_load.py [--rounds 4] [--seconds 10] [--scenario ch7-teleop]

``teletune serve`` runs in a process of its own on a free loopback port. Each round runs the
same realtime experiment twice, interleaved (the host's noise drifts over minutes):

* *no clients*: started, then left alone until it ends (only a status GET every 0.5 s to see it end);
* *load*: 200 status GETs per second, 50 gain PATCHes per second and one websocket stream at 30 Hz
  against it for its whole run.

Printed, pooled over the rounds: missed ticks and wake-late p99 of the loop (from the worker's
own records) with their ratio to the no-client run, GET status p99 [ms], and the gain PATCH
latency, from the request's receipt by the server to the wake of the first tick that uses it
(``received_s`` of the response against the recorded ``wall`` of the applied tick plus the
loop's time origin ``clock_t0_s``, all CLOCK_MONOTONIC), p50 and p95 [ms].
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_serve(folder: Path) -> tuple[subprocess.Popen, str]:
    """``teletune serve`` (its dashboard on a free port too) in a process of its own on a free
    loopback port, with its data in ``folder``; returns the process and its URL once healthy."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "teletune.cli", "serve", "--port", str(port), "--viser-port",
                             str(free_port()), "--data-dir", str(folder / "data")], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while True:
        try:
            if httpx.get(url + "/api/health", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise SystemExit("teletune serve did not start")
        time.sleep(0.2)


def pace(rate: float, stop: threading.Event, fn) -> None:
    period, nxt = 1.0 / rate, time.monotonic()
    while not stop.is_set():
        fn()
        nxt += period
        time.sleep(max(0.0, nxt - time.monotonic()))


def run_once(url: str, scenario: str, seconds: float, load: bool, overrides: dict) -> dict:
    c = httpx.Client(base_url=url, timeout=30)
    eid = c.post("/api/experiments", json={"scenario": scenario, "mode": "realtime", "duration_s": seconds,
                                           "overrides": overrides}).json()["id"]
    c.post(f"/api/experiments/{eid}/start").raise_for_status()
    stop = threading.Event()
    gets: list[float] = []
    patches: list[tuple[float, int]] = []
    refused = [0]
    errors = [0]
    frames = [0]
    threads = []
    if load:
        gc = httpx.Client(base_url=url, timeout=30)  # shared by the two GET threads (httpx is thread-safe)
        pc = httpx.Client(base_url=url, timeout=30)
        values = [1.0, 1.1]

        def get() -> None:
            t0 = time.perf_counter()
            try:
                gc.get(f"/api/experiments/{eid}")
            except httpx.HTTPError:  # counted and reported: a connection the server reset
                errors[0] += 1
                return
            gets.append(time.perf_counter() - t0)

        def patch() -> None:
            gain = "Kv" if "teleop" in scenario else "ks"
            r = pc.patch(f"/api/experiments/{eid}/gains", json={gain: values[len(patches) % 2]})
            if r.status_code == 200:
                body = r.json()
                patches.append((body["received_s"] - body["clock_t0_s"], body["applied_tick"]))
            else:
                refused[0] += 1  # those sent as the run ends (409: it ended first)

        def stream() -> None:
            from websockets.sync.client import connect

            with connect(url.replace("http", "ws") + f"/api/experiments/{eid}/stream?rate=30") as ws:
                while not stop.is_set():
                    msg = json.loads(ws.recv(timeout=10))
                    frames[0] += 1
                    if msg["status"] not in ("running", "paused", "created"):
                        return

        threads = [threading.Thread(target=pace, args=(100, stop, get)), threading.Thread(target=pace, args=(100, stop, get)),
                   threading.Thread(target=pace, args=(50, stop, patch)), threading.Thread(target=stream)]
        for t in threads:
            t.start()
    while c.get(f"/api/experiments/{eid}").json()["status"] in ("created", "running", "paused"):
        time.sleep(0.5)
    stop.set()
    for t in threads:
        t.join()
    d = c.get(f"/api/experiments/{eid}").json()
    lat: list[float] = []
    if patches:
        rec = c.get(f"/api/experiments/{eid}/data", params={"format": "json", "signals": "tick,wall"}).json()
        a = np.array(rec["rows"], dtype=float)
        tick, wall = a[:, rec["columns"].index("tick")], a[:, rec["columns"].index("wall")]
        for received, applied in patches:
            i = int(np.searchsorted(tick, applied))
            if i < len(tick) and tick[i] == applied:
                lat.append(wall[i] - received)
    c.delete(f"/api/experiments/{eid}")
    c.close()
    return {"loop": d["loop"], "ticks": d["loop"]["ticks"], "gets": gets, "patch_latency": lat,
            "refused": refused[0], "errors": errors[0], "frames": frames[0], "status": d["status"],
            "reason": d["reason"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--scenario", default="ch7-teleop")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="teletune-bench-"))
    proc, url = start_serve(folder)
    try:
        overrides = {} if "teleop" in args.scenario else {"gains.Kr": 0.5}
        out: dict[str, list[dict]] = {"no clients": [], "load": []}
        for r in range(args.rounds):
            for name in (("no clients", "load") if r % 2 == 0 else ("load", "no clients")):
                out[name].append(run_once(url, args.scenario, args.seconds, name == "load", overrides))
                x = out[name][-1]
                print(f"round {r + 1}/{args.rounds} {name}: {x['status']}, {x['ticks']} ticks, missed "
                      f"{x['loop']['missed_ticks']}, late p99 {x['loop']['wake_late_p99_us']:.1f} us"
                      + (f" ({x['reason']})" if x["reason"] else ""), file=sys.stderr)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
        shutil.rmtree(folder, ignore_errors=True)

    def pooled(runs: list[dict]) -> dict:
        ticks = sum(x["ticks"] for x in runs)
        missed = sum(x["loop"]["missed_ticks"] for x in runs)
        late = float(np.median([x["loop"]["wake_late_p99_us"] for x in runs]))
        gets = np.concatenate([x["gets"] for x in runs]) * 1e3 if any(x["gets"] for x in runs) else np.zeros(0)
        lat = np.concatenate([x["patch_latency"] for x in runs]) * 1e3 if any(x["patch_latency"] for x in runs) else np.zeros(0)
        return {"ticks": ticks, "missed": missed, "missed_rate": missed / max(ticks, 1), "wake_late_p99_us": late,
                "get_p99_ms": float(np.percentile(gets, 99)) if len(gets) else None, "gets": len(gets),
                "patch_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
                "patch_p95_ms": float(np.percentile(lat, 95)) if len(lat) else None, "patches": len(lat),
                "refused": sum(x["refused"] for x in runs), "errors": sum(x["errors"] for x in runs),
                "frames": sum(x["frames"] for x in runs)}

    base, load = pooled(out["no clients"]), pooled(out["load"])
    print(f"{args.rounds} rounds of {args.seconds:g} s per condition, {args.scenario}, realtime over REST")
    print(f"{'condition':<12} {'missed':>8} {'rate':>8} {'x none':>7} {'wake p99 (median of rounds)':>28} {'x none':>7}")
    for name, p in (("no clients", base), ("load", load)):
        print(f"{name:<12} {p['missed']:>8} {100 * p['missed_rate']:>7.3f}% {p['missed_rate'] / max(base['missed_rate'], 1e-12):>7.2f} "
              f"{p['wake_late_p99_us']:>26.1f}us {p['wake_late_p99_us'] / max(base['wake_late_p99_us'], 1e-9):>7.2f}")
    print(f"load: {load['gets']} GETs, p99 {load['get_p99_ms']:.2f} ms ({load['errors']} reset); {load['patches']} PATCHes applied "
          f"({load['refused']} refused), receipt to first tick p50 {load['patch_p50_ms']:.2f} ms, p95 "
          f"{load['patch_p95_ms']:.2f} ms; {load['frames']} websocket frames")
    if args.json:
        print(json.dumps({"no clients": base, "load": load}))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())

"""A gain sweep over REST with plain httpx: one simulate run per value of k_s, the sub-task
gain (3.15) of the Section 3.4 study, and a table of the final errors.

    python examples/gain_sweep.py [--url http://127.0.0.1:8000] [--values 0.5,1,2,4] [--token T]

Start the server first (``teletune serve``). Each run is created with an override, started,
and polled until it ends; the metrics are the keys of ``teletune run --json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import httpx


def run(client: httpx.Client, scenario: str, overrides: dict, duration: float) -> dict:
    r = client.post("/api/experiments", json={"scenario": scenario, "overrides": overrides, "duration_s": duration})
    r.raise_for_status()
    eid = r.json()["id"]
    client.post(f"/api/experiments/{eid}/start").raise_for_status()
    while True:
        d = client.get(f"/api/experiments/{eid}").json()
        if d["status"] in ("finished", "stopped", "failed"):
            return d
        time.sleep(0.2)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--scenario", default="ch3-emk-nullspace")
    ap.add_argument("--values", default="0.5,1,2,4", help="k_s values, comma-separated [1/s]")
    ap.add_argument("--duration", type=float, default=5.0, help="[s] of simulated time per run")
    ap.add_argument("--token", help="the server's bearer token, if it has one")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = ap.parse_args(argv)
    headers = {"Authorization": f"Bearer {args.token}"} if args.token else {}
    rows = []
    with httpx.Client(base_url=args.url, headers=headers, timeout=60) as client:
        for ks in (float(v) for v in args.values.split(",")):
            d = run(client, args.scenario, {"gains.ks": ks}, args.duration)
            m = d["metrics"]
            rows.append({"ks": ks, "status": d["status"], "e_final": m.get("e_final"), "ys_final": m.get("ys_final"),
                         "tau_max": m.get("tau_max"), "id": d["id"]})
    if args.json:
        print(json.dumps(rows))
    else:
        print(f"{'ks [1/s]':>9} {'status':>9} {'e_final [m]':>12} {'|y_s| final':>12} {'tau_max [N m]':>14}")
        for r in rows:
            print(f"{r['ks']:>9g} {r['status']:>9} {r['e_final']:>12.3g} {r['ys_final']:>12.3g} {r['tau_max']:>14.3g}")
    return 0 if all(r["status"] == "finished" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())

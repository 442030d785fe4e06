"""The viser dashboard in headless Chromium against a realtime teleoperation run, in the same run.

    .venv/bin/python benchmarks/dashboard.py [--rounds 3] [--seconds 40] [--scenario ch8-teleop-redundant]

``teletune serve`` (with its dashboard) runs in a process of its own on free loopback ports.
Each round runs the same realtime experiment twice, interleaved (the host's noise drifts):

* *no browsers*: nobody watches;
* *1 browser* and *3 browsers*: Chromium pages show it (3D scene at up to 60 Hz, plots at
  30 Hz); the first one also types a new gain into the ``Kv[1]`` slider's box every half
  second (as fast as the loaded page lets Playwright type).

Printed: missed ticks of each condition and their ratio to none (target for 3 browsers:
within 1.5x); the
telemetry-to-scene latency, from the wake of the newest tick a frame draws to the frame's
hand-over to viser, p50 and p95 (target p95 <= 50 ms); and the slider-to-worker latency, from
the page's own timestamp of the input event of the slider's number box (``Date.now()``, the wall clock to 1 ms; Chromium's
``performance.timeOrigin + performance.now()`` drifts from it by tens of ms) to the deadline of the first tick that uses the new gain (the worker's applied
tick on CLOCK_MONOTONIC, moved to the wall clock by this process's offset between the two),
p50 and p95 (target p95 <= 50 ms). Chromium renders with SwiftShader (no GPU) on the loop's
machine, so the browsers here cost the loop more than on a lab PC with a GPU.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from api_load import start_serve

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-quic",
        # several pages at once: Chromium would otherwise stop rendering the ones behind the front one
        "--disable-renderer-backgrounding", "--disable-backgrounding-occluded-windows",
        "--disable-background-timer-throttling"]
#: ch8's scripted operator held at the start, so the gain changes are the only input
HOLD = {"operator.waypoints": ["start"], "operator.times": [0.0]}


def slider_box(page, label: str):
    lab = page.locator("label").filter(has_text=re.compile("^" + re.escape(label) + r"(\s|$)")).first
    uuid = lab.get_attribute("for", timeout=60000)
    return page.locator(f'[id="{uuid}"]').locator("xpath=..").locator("input.mantine-NumberInput-input")


def run_once(c: httpx.Client, browser, viser_url: str, scenario: str | dict, seconds: float, pages: int) -> dict:
    opened = []
    before = {v["client"] for v in c.get("/api/dashboard").json()["views"]}
    for _ in range(pages):
        p = browser.new_page(viewport={"width": 800, "height": 500})
        p.goto(viser_url)
        p.get_by_role("button", name="Start").wait_for(timeout=60000)
        opened.append(p)
    names = []
    deadline = time.monotonic() + 20
    while len(names) < pages and time.monotonic() < deadline:
        names = [v["client"] for v in c.get("/api/dashboard").json()["views"] if v["client"] not in before]
        time.sleep(0.1)
    eid = c.post("/api/experiments", json={"scenario": scenario, "mode": "realtime", "duration_s": seconds,
                                           "overrides": HOLD}).json()["id"]
    t_start = time.monotonic()
    c.post(f"/api/experiments/{eid}/start").raise_for_status()
    slider: list[float] = []
    server_part: list[float] = []
    if opened:
        page = opened[0]
        # the page's own view of the run: its sliders (Chromium is slow to answer here, see above)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not next(
                v for v in c.get("/api/dashboard").json()["views"] if v["client"] == names[0])["sliders"]:
            time.sleep(0.1)
        slider_box(page, "Kv[1]").wait_for(timeout=60000)
        page.evaluate("document.addEventListener('input', e => { window.__input = Date.now(); }, true)")
        box = slider_box(page, "Kv[1]")
        offset = time.time() - time.monotonic()
        values = ("15.5", "15")
        k = 0
        while c.get(f"/api/experiments/{eid}").json()["status"] == "running" and time.monotonic() - t_start < seconds - 1:
            last = next(v for v in c.get("/api/dashboard").json()["views"] if v["client"] == names[0])
            box.fill(values[k % 2])  # its input event sends the value (no Enter needed)
            t_page = page.evaluate("window.__input") / 1e3
            k += 1
            wait = time.monotonic() + 2.0
            while time.monotonic() < wait:
                v = next(v for v in c.get("/api/dashboard").json()["views"] if v["client"] == names[0])
                if v["gains_applied_tick"] != last["gains_applied_tick"] and v["gains_applied_monotonic_s"]:
                    slider.append(v["gains_applied_monotonic_s"] + offset - t_page)
                    server_part.append(v["gains_applied_monotonic_s"] - v["gains_received_monotonic_s"])
                    break
                time.sleep(0.005)
            time.sleep(0.5)
    while c.get(f"/api/experiments/{eid}").json()["status"] in ("created", "running", "paused"):
        time.sleep(0.25)
    d = c.get(f"/api/experiments/{eid}").json()
    stats = c.get("/api/dashboard", params={"since_s": t_start}).json()
    for p in opened:
        p.close()
    c.delete(f"/api/experiments/{eid}")
    return {"loop": d["loop"], "status": d["status"], "reason": d["reason"], "slider": slider, "server": server_part,
            "scene_p50_ms": stats["latency_p50_ms"], "scene_p95_ms": stats["latency_p95_ms"], "frames": stats["frames"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--scenario", default="ch8-teleop-redundant",
                    help="a built-in teleoperation scenario's id, or a scenario file (e.g. "
                         "examples/scenarios/ch8-omni-panda.toml: the Panda drawn with its meshes)")
    ap.add_argument("--max-pages", type=int, default=3, choices=(1, 3),
                    help="the most browsers of a condition (default 3; 1: no browsers and 1 browser only, e.g. for "
                         "a meshed arm, whose three software-rendered pages starve this 2-core machine)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    scenario: str | dict = args.scenario
    if args.scenario.endswith(".toml"):  # a user's scenario: sent as its model
        import scenarios

        scenario = scenarios.load(args.scenario).model_dump(mode="json")

    folder = Path(tempfile.mkdtemp(prefix="teletune-bench-"))
    proc, url = start_serve(folder)
    conditions = {"no browsers": 0, "1 browser": 1, "3 browsers": 3}
    if args.max_pages == 1:
        del conditions["3 browsers"]
    out: dict[str, list[dict]] = {name: [] for name in conditions}
    try:
        c = httpx.Client(base_url=url, timeout=30)
        viser_url = c.get("/api/health").json()["viser_url"]
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
            for r in range(args.rounds):
                order = list(conditions) if r % 2 == 0 else list(conditions)[::-1]
                for name in order:
                    x = run_once(c, browser, viser_url, scenario, args.seconds, conditions[name])
                    out[name].append(x)
                    print(f"round {r + 1}/{args.rounds} {name}: {x['status']}, {x['loop']['ticks']} ticks, missed "
                          f"{x['loop']['missed_ticks']}" + (f" ({x['reason']})" if x["reason"] else ""), file=sys.stderr)
            browser.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
        shutil.rmtree(folder, ignore_errors=True)

    def pooled(runs: list[dict]) -> dict:
        ticks = sum(x["loop"]["ticks"] for x in runs)
        missed = sum(x["loop"]["missed_ticks"] for x in runs)
        sl = np.concatenate([x["slider"] for x in runs]) * 1e3 if any(x["slider"] for x in runs) else np.zeros(0)
        sv = np.concatenate([x["server"] for x in runs]) * 1e3 if any(x["server"] for x in runs) else np.zeros(0)
        p95 = [x["scene_p95_ms"] for x in runs if x["scene_p95_ms"] is not None]
        p50 = [x["scene_p50_ms"] for x in runs if x["scene_p50_ms"] is not None]
        return {"ticks": ticks, "missed": missed, "missed_rate": missed / max(ticks, 1),
                "scene_p50_ms": float(np.median(p50)) if p50 else None,
                "scene_p95_ms": float(np.median(p95)) if p95 else None,
                "slider_p50_ms": float(np.percentile(sl, 50)) if len(sl) else None,
                "slider_p95_ms": float(np.percentile(sl, 95)) if len(sl) else None, "slider_n": len(sl),
                "server_p50_ms": float(np.percentile(sv, 50)) if len(sv) else None,
                "server_p95_ms": float(np.percentile(sv, 95)) if len(sv) else None}

    res = {name: pooled(runs) for name, runs in out.items()}
    base = res["no browsers"]
    print(f"{args.rounds} rounds of {args.seconds:g} s per condition, {args.scenario}, realtime, sim device")
    print(f"{'condition':<12} {'missed':>8} {'rate':>9} {'x none':>7}  {'scene p50/p95 [ms]':>19}  "
          f"{'slider p50/p95 [ms]':>20}  {'at server p50/p95':>18}")
    def f(a: float | None, b: float | None) -> str:
        return f"{a:.1f} / {b:.1f}" if a is not None and b is not None else "-"

    for name, p in res.items():
        print(f"{name:<12} {p['missed']:>8} {100 * p['missed_rate']:>8.3f}% "
              f"{p['missed_rate'] / max(base['missed_rate'], 1e-12):>7.2f}  {f(p['scene_p50_ms'], p['scene_p95_ms']):>19}  "
              f"{f(p['slider_p50_ms'], p['slider_p95_ms']):>20}  {f(p['server_p50_ms'], p['server_p95_ms']):>18}"
              + (f"  ({p['slider_n']} changes)" if p["slider_n"] else ""))
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())

"""The thesis laws on the arms labs own: the compiled chain (robots.serial) against pinocchio.

For each law on a shipped URDF arm (the examples' scenarios, and the laws they do not cover
built from them), on this machine, in the same run:

* offline: the study's simulated seconds per wall second with the compiled chain (the unit
  loaded first, then timed), against the same law through pinocchio from Python
  (``robot_options.compiled = false``: the NumPy reference and pinocchio's plant, the baseline),
  each over the same simulated time; the ratio is what the compiled chain gains;
* for the teleoperation study (Omni -> Panda) the baseline is the offline simulator's Python
  loop around the compiled law and plants (``sim.teleop.simulate_teleop``), and the compiled run
  the realtime worker's compiled loop run free (``server.realtime.offline``);
* realtime: the law in the realtime worker on the sim device at 1 kHz for ``--seconds``, its
  compute p99 and missed ticks, beside two baselines run just before it for as long: a bare loop
  with the worker's clock and settings doing nothing, and the same loop running a fixed
  compiled workload of 150 us each tick (about the Panda laws' compute), so that the misses the
  host causes are told from the law's.

Targets (issue 26): compute p99 < 300 us at 1 kHz for every law on the Panda (Chapters 5 and 6
need as many joints as task coordinates, n = m: they run on the UR5's 6-D pose), and an offline
Panda study at >= 20x real time.

Run: .venv/bin/python benchmarks/arms.py [--seconds 5] [--json]
(about two minutes with the kernels compiled; the first run compiles them, a few minutes more)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
EX = ROOT / "examples" / "scenarios"
sys.path.insert(0, str(ROOT / "benchmarks"))


def cases() -> list[tuple[str, object]]:
    """(label, scenario model) for every law on a shipped arm."""
    import scenarios

    load = lambda name: scenarios.load(str(EX / f"{name}.toml"))  # noqa: E731
    pose = load("ch3-panda-pose")
    data = pose.model_dump(mode="json", exclude={"trajectory"})
    q0 = list(pose.q0)
    pd = scenarios.parse({**data, "id": "pd-panda", "law": {"type": "joint-pd"}, "gains": {"Kp": 50.0, "Kd": 5.0},
                          "subtasks": [], "trajectory": {"type": "sines", "constants": q0,
                                                         "terms": [[3, 0.2, 1.0, 0.0, 0.0]]}})
    ch4a = scenarios.with_overrides(load("ch4-panda-position"), {"id": "ch4-panda-position-adaptive",
                                                                 "law.adaptive": True})
    ur5 = load("ch5-ur5-robust")
    return [
        ("ch3 EMK, Panda pose", pose),
        ("ch3 adaptive, Panda pose", load("ch3-panda-pose-adaptive")),
        ("ch4 EMK, Panda position", load("ch4-panda-position")),
        ("ch4 adaptive, Panda position", ch4a),
        ("joint PD, Panda", pd),
        ("ch5 robust, UR5 pose", ur5),
        ("ch6 output feedback, UR5 pose", load("ch6-ur5-ofb")),
        ("ch4 EMK, xArm7 position", load("ch4-xarm7-position")),
        ("ch4 EMK, SO-101 position", load("ch4-so101-position")),
        ("ch8 Omni -> Panda (vs Python loop)", load("ch8-omni-panda")),
    ]


def offline(sc, seconds: float, compiled: bool) -> float:
    """Simulated seconds per wall second over ``seconds`` of ``sc``, its unit loaded (or
    compiled) by a first short run, untimed. The baseline (``compiled`` false): the law through
    pinocchio for an arm, the Python loop for a teleoperation (module docstring)."""
    import scenarios
    from server.realtime.offline import simulate_teleop_compiled
    from sim import simulate
    from sim.teleop import simulate_teleop

    over: dict = {"duration": seconds}
    if sc.kind == "arm":
        over["robot_options.compiled"] = compiled
    b = scenarios.build(scenarios.with_overrides(sc, over))
    if sc.kind == "arm":
        kw = b.sim_kwargs()
        run = lambda d: simulate(b.plant, b.law, b.q0, b.qd0, **{**kw, "duration": d})  # noqa: E731
    elif compiled:
        def run(d):
            res = simulate_teleop_compiled(scenarios.with_overrides(sc, {"duration": d}))
            assert res is not None, "the compiled loop does not apply"
            return res
    else:
        run = lambda d: simulate_teleop(b.teleop, b.q0, duration=d)  # noqa: E731
    run(0.01 if compiled else 0.002)
    t0 = time.perf_counter()
    run(seconds)
    return seconds / (time.perf_counter() - t0)


def realtime(sc, seconds: float) -> dict:
    from realtime_loop import run_bare, run_worker

    bare = run_bare(seconds, 1000.0)
    busy = run_bare(seconds, 1000.0, work_us=150.0)
    r = run_worker(seconds, 1000.0, "plain", sc)
    return {"compute_p99_us": float(np.percentile(r["compute_us"], 99)), "missed": int(r["missed"]),
            "missed_bare": int(bare["missed"]), "missed_bare_150us": int(busy["missed"]),
            "compute_p99_bare_150us": float(np.percentile(busy["compute_us"], 99)),
            "compiled_loop": r["compiled_loop"], "error_final": r["error_final"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0, help="realtime seconds per law (default 5)")
    ap.add_argument("--offline", type=float, default=2.0, help="simulated seconds offline (default 2)")
    ap.add_argument("--baseline", type=float, default=0.2, help="simulated seconds through pinocchio (default 0.2)")
    ap.add_argument("--only", default="", help="the rows whose label contains this (default: all)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = {}
    print(f"{'law, arm':<30} {'offline x real time':>20} {'pinocchio':>10} {'gain':>6} {'rt compute p99':>15} "
          f"{'missed':>7} {'bare loop':>10} {'bare+150us':>11}")
    for label, sc in cases():
        if args.only not in label:
            continue
        fast = offline(sc, args.offline, True)
        slow = offline(sc, args.baseline if sc.kind == "arm" else args.offline, False)
        rt = realtime(sc, args.seconds)
        rows[label] = {"offline_x_real_time": fast, "pinocchio_x_real_time": slow, **rt}
        gain = "n/a" if np.isnan(slow) else f"{fast / slow:.0f}x"
        slow_s = "n/a" if np.isnan(slow) else f"{slow:.2f}x"
        print(f"{label:<30} {fast:>19.1f}x {slow_s:>10} {gain:>6} {rt['compute_p99_us']:>12.1f} us {rt['missed']:>7d} "
              f"{rt['missed_bare']:>10d} {rt['missed_bare_150us']:>11d}", flush=True)
    panda = [r for k, r in rows.items() if "Panda" in k]  # the single-arm studies and the Omni -> Panda
    worst = max(r["compute_p99_us"] for r in rows.values())
    print(f"target compute p99 < 300 us at 1 kHz for every law: {'met' if worst < 300 else 'NOT met'} "
          f"(worst {worst:.1f} us)")
    if panda:
        slowest = min(r["offline_x_real_time"] for r in panda)
        print(f"target offline Panda study >= 20x real time: {'met' if slowest >= 20 else 'NOT met'} "
              f"(slowest {slowest:.1f}x)")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()

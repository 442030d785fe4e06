"""The ``teletune`` command line.

* ``teletune robots [--json]``: the available robots.
* ``teletune demo [--robot NAME] [--duration S] [--out DIR] [--json]``: a closed-loop
  simulation (joint PD with gravity compensation through a sequence of poses) that writes its
  time series and figures. It stands in for the dashboard until that exists.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _cmd_robots(args: argparse.Namespace) -> int:
    from robots import available_robots, get_robot

    rows: list[dict] = []
    for name in available_robots():
        if name == "urdf:PATH":
            rows.append({"name": name, "description": "any URDF file through pinocchio"})
            continue
        rows.append(get_robot(name).describe())
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            dims = f"n={r['n']} m={r['m']}" if "n" in r else ""
            print(f"{r['name']:<18} {dims:<9} {r['description']}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from controllers import JointPD
    from robots import RobotError, get_robot
    from sim import SimOptions, SimulationError, simulate
    from teletune.figures import joint_figures

    try:
        robot = get_robot(args.robot)
    except (RobotError, KeyError) as exc:
        print(f"teletune demo: {exc}", file=sys.stderr)
        return 2
    lo, hi = robot.limits.q_min, robot.limits.q_max
    poses = [robot.home, lo + 0.3 * (hi - lo), lo + 0.7 * (hi - lo), robot.home]
    seg = args.duration / len(poses)

    def reference(t: float) -> np.ndarray:
        ref = np.zeros((2, robot.n))
        ref[0] = poses[min(int(t / seg), len(poses) - 1)]
        return ref

    mass_scale = float(np.linalg.eigvalsh(robot.mass(robot.home)).max())
    w = 2 * np.pi * 2.0  # ~2 Hz closed-loop bandwidth, damping ratio ~0.9
    law = JointPD(robot, {"Kp": min(mass_scale * w * w, 1000.0), "Kd": min(1.8 * mass_scale * w, 100.0)})
    bar = tqdm(total=100, desc=f"simulating {robot.name}", unit="%", file=sys.stderr, disable=args.json)
    done = [0]

    def progress(frac: float) -> None:
        k = int(frac * 100)
        bar.update(k - done[0])
        done[0] = k

    t0 = time.perf_counter()
    try:
        res = simulate(robot, law, robot.home, duration=args.duration, dt=1e-3, reference=reference,
                       options=SimOptions(saturate=True), progress=progress)
    except (SimulationError, ValueError) as exc:
        print(f"teletune demo: {exc}", file=sys.stderr)
        return 1
    finally:
        bar.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    files = [res.to_csv(out / "timeseries.csv"), res.to_mat(out / "timeseries.mat")]
    files += joint_figures(res, out, f"{robot.name} PD demo")
    summary = {
        "robot": robot.name, "law": law.name, "steps": len(res.t) - 1,
        "e_joint_final": float(np.linalg.norm(res.diag["e_joint"][-1])),
        "tau_max": float(np.abs(res.tau).max()), "sim_time_s": float(res.t[-1]),
        "wall_time_s": time.perf_counter() - t0, "files": [str(f) for f in files],
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {len(files)} files to {out}/ (figures: joints.png, torques.png, task_path.png)")
        print(f"final joint error {summary['e_joint_final']:.3g} rad, wall time {summary['wall_time_s']:.2f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teletune", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("robots", help="list the available robots")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_robots)
    p = sub.add_parser("demo", help="simulate a PD demo and write its figures")
    p.add_argument("--robot", default="omni")
    p.add_argument("--duration", type=float, default=8.0)
    p.add_argument("--out", default="out/demo")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_demo)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())

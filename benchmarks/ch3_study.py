"""The Chapter 3 study ch3-emk-nullspace: 60 s at 1 kHz, continuous ODE3 (three law
evaluations per step, each with the exact r_a_dot), wall time against real time.

Baselines, each timed on 1 s of the study and scaled to 60 s, in this run:

* the direct NumPy implementation: the law's plain-NumPy ``reference_compute`` (written from
  the thesis's equations) in the Python simulator with the NumPy robot model;
* the same compiled code interpreted (NUMBA_DISABLE_JIT=1, in a child process of this run
  because numba reads that variable at import): element loops in Python, slower still per
  operation than NumPy's vectorised calls but fewer of them.

Run: .venv/bin/python benchmarks/ch3_study.py
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time


def run(duration: float, repeats: int) -> float:
    import scenarios
    from sim import simulate

    b = scenarios.build(scenarios.with_overrides(scenarios.load("ch3-emk-nullspace"), [f"duration={duration}"]))
    simulate(b.robot, b.law, b.q0, b.qd0, **dict(b.sim_kwargs(), duration=0.01))  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = simulate(b.robot, b.law, b.q0, b.qd0, **b.sim_kwargs())
        best = min(best, time.perf_counter() - t0)
    assert res.t[-1] == duration
    return best


def run_numpy(duration: float) -> float:
    """Wall time of the direct NumPy implementation (reference law, Python simulator)."""
    import scenarios
    from sim import simulate

    b = scenarios.build(scenarios.with_overrides(scenarios.load("ch3-emk-nullspace"), [f"duration={duration}"]))
    law = b.law.with_gains({})
    law.compiled = False  # compute() runs reference_compute
    simulate(b.robot, law, b.q0, b.qd0, fast=False, **dict(b.sim_kwargs(), duration=0.01))
    t0 = time.perf_counter()
    res = simulate(b.robot, law, b.q0, b.qd0, fast=False, **b.sim_kwargs())
    assert res.info["engine"] == "python" and res.t[-1] == duration
    return time.perf_counter() - t0


def main() -> None:
    if "--interpreted" in sys.argv:
        print(json.dumps({"wall_1s": run(1.0, 1)}))
        return
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, __file__, "--interpreted"], env=env, capture_output=True, text=True, check=True)
    numpy_60 = 60.0 * json.loads(out.stdout.strip().splitlines()[-1])["wall_1s"]
    direct_60 = 60.0 * run_numpy(1.0)
    compiled = run(60.0, 3)
    print("ch3-emk-nullspace, 60 s at 1 kHz, continuous ODE3 (180,000 law evaluations)")
    print(f"  direct NumPy (reference law, Python simulator, scaled from 1 s): {direct_60:8.1f} s  "
          f"({60 / direct_60:.2f}x real time)")
    print(f"  the compiled code interpreted (scaled from 1 s):                {numpy_60:8.1f} s  "
          f"({60 / numpy_60:.2f}x real time)")
    print(f"  compiled (numba):                                               {compiled:8.3f} s  "
          f"({60 / compiled:.0f}x real time)")
    print(f"  speed-up: {direct_60 / compiled:.0f}x the direct NumPy implementation (target >= 150x: "
          f"{'met' if direct_60 / compiled >= 150 else 'NOT met'}), {numpy_60 / compiled:.0f}x the interpreted code; "
          f"{60 / compiled:.0f}x real time (target >= 150x: {'met' if 60 / compiled >= 150 else 'NOT met'})")


if __name__ == "__main__":
    main()

"""Cost of one plant step (RK4, torque held) per robot: compiled closed form, the same closed
form interpreted (NumPy, NUMBA_DISABLE_JIT=1, the baseline), and pinocchio's ABA from Python.

Run: .venv/bin/python benchmarks/plant_step.py
Prints a table of microseconds per RK4 step (4 forward-dynamics evaluations) and the speed-up
over the NumPy baseline measured in the same run. Not a test: numbers depend on the machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

ROBOTS = ["omni", "omni_2d", "planar_rrr", "planar_nlink"]
URDF_TWIN = {"planar_rrr": "planar_rrr_urdf", "omni": "omni_urdf"}


def _state(robot):
    rng = np.random.default_rng(0)
    return np.concatenate([robot.home, 0.1 * rng.standard_normal(robot.n)])


def closed_form(steps: int) -> dict[str, float]:
    """us per RK4 step through sim.Plant (compiled unless NUMBA_DISABLE_JIT=1)."""
    from robots import get_robot
    from sim import Plant

    out = {}
    for name in ROBOTS:
        r = get_robot(name)
        p = Plant(r)
        y = _state(r)
        tau = np.zeros(r.n)
        p.steps(y.copy(), tau, 1e-4, 2, "rk4")  # warm-up (compilation, caches)
        best = np.inf
        for _ in range(3):
            yy = y.copy()
            t0 = time.perf_counter()
            p.steps(yy, tau, 1e-4, steps, "rk4")
            best = min(best, (time.perf_counter() - t0) / steps)
        out[name] = best * 1e6
    return out


def pinocchio_aba(steps: int) -> dict[str, float]:
    """us per RK4 step with pinocchio's ABA called from a Python RK4 loop."""
    import pinocchio as pin

    from robots import get_robot

    out = {}
    for name, twin in URDF_TWIN.items():
        u = get_robot(twin)
        model, data = u.model, u.data
        y = _state(u)
        n = u.n
        tau = np.zeros(n)

        def f(yy):
            return np.concatenate([yy[n:], pin.aba(model, data, yy[:n], yy[n:], tau)])

        h = 1e-4
        t0 = time.perf_counter()
        for _ in range(steps):
            k1 = f(y)
            k2 = f(y + 0.5 * h * k1)
            k3 = f(y + 0.5 * h * k2)
            k4 = f(y + h * k3)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[name] = (time.perf_counter() - t0) / steps * 1e6
    return out


def main() -> None:
    if "--interpreted" in sys.argv:
        print(json.dumps(closed_form(steps=300)))
        return
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    res = subprocess.run([sys.executable, __file__, "--interpreted"], env=env, capture_output=True, text=True, check=True)
    numpy_us = json.loads(res.stdout.strip().splitlines()[-1])
    numba_us = closed_form(steps=20000)
    pin_us = pinocchio_aba(steps=3000)
    print("Plant step cost: one RK4 step = 4 forward-dynamics evaluations, h = 0.1 ms, torque held")
    print(f"{'robot':<14}{'NumPy closed form':>20}{'numba closed form':>20}{'speed-up':>10}{'pinocchio ABA (py)':>21}")
    for name in ROBOTS:
        pin_col = f"{pin_us[name]:>17.1f} us" if name in pin_us else f"{'-':>20}"
        print(f"{name:<14}{numpy_us[name]:>17.1f} us{numba_us[name]:>17.2f} us{numpy_us[name] / numba_us[name]:>9.0f}x{pin_col}")
    print("pinocchio column: the URDF twins (planar_rrr_urdf, omni_urdf); ABA itself is C++,")
    print("the cost is mostly the Python RK4 loop around it.")


if __name__ == "__main__":
    main()

"""Fixed-step explicit Runge-Kutta integrators: ODE3 (Bogacki-Shampine) and RK4.

ODE3 is what the thesis ran in MATLAB Simulink (fixed step, 3rd order; Simulink's ode3 uses the
Bogacki-Shampine tableau without its embedded error estimate). RK4 is the classical 4th-order
method. Both are written once, here, as Butcher tableaux; the compiled plant integrator in
``sim.plant_kernels`` reads these (numba freezes their values into its compiled code, so this file is
part of the kernel cache's key: the word numba here puts it there, robots/_cache.py).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: name -> (c, A, b): stage times, stage coefficients (lower-triangular), weights
TABLEAUX: dict[str, tuple[Array, Array, Array]] = {
    "ode3": (
        np.array([0.0, 0.5, 0.75]),
        np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.75, 0.0]]),
        np.array([2.0 / 9.0, 1.0 / 3.0, 4.0 / 9.0]),
    ),
    "rk4": (
        np.array([0.0, 0.5, 0.5, 1.0]),
        np.array([[0, 0, 0, 0], [0.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 1.0, 0]], dtype=float),
        np.array([1.0, 2.0, 2.0, 1.0]) / 6.0,
    ),
}
ORDER = {"ode3": 3, "rk4": 4}
METHOD_ID = {"ode3": 0, "rk4": 1}


def check_method(method: str) -> str:
    if method not in TABLEAUX:
        raise ValueError(f"unknown integration method {method!r}; allowed: {', '.join(TABLEAUX)}")
    return method


def rk_step(f: Callable[[float, Array], Array], t: float, y: Array, h: float, method: str = "rk4") -> Array:
    """One fixed step of an explicit Runge-Kutta method. f(t, y) -> dy/dt, shapes (N,)."""
    c, A, b = TABLEAUX[method]
    k: list[Array] = []
    for i in range(len(b)):
        yi = y.copy()
        for j in range(i):
            if A[i, j] != 0.0:
                yi += h * A[i, j] * k[j]
        k.append(f(t + c[i] * h, yi))
    out = y.copy()
    for i, bi in enumerate(b):
        out += h * bi * k[i]
    return out


def integrate(f: Callable[[float, Array], Array], t0: float, y0: Array, h: float, steps: int, method: str = "rk4") -> tuple[Array, Array]:
    """Integrate ``steps`` fixed steps; returns times (steps+1,) and states (steps+1, N)."""
    check_method(method)
    ys = np.empty((steps + 1, len(y0)))
    ys[0] = y0
    y = np.asarray(y0, float).copy()
    for i in range(steps):
        y = rk_step(f, t0 + i * h, y, h, method)
        ys[i + 1] = y
    return np.asarray(t0 + h * np.arange(steps + 1), dtype=np.float64), ys

"""The generated, unrolled kernels equal the generic (complex-step, Christoffel) reference forms,
and the generated files are current."""

import numpy as np
import pytest

from robots import _codegen, get_robot
from sim import HardStops, Plant

from .conftest import random_states

NAMES = ["fk", "jac", "jdot", "mass", "coriolis", "gravity", "potential", "regressor", "vel_regressor"]


@pytest.mark.parametrize("name", ["omni", "omni_2d", "planar_rrr"])
def test_generated_equal_reference(name):
    r = get_robot(name)
    assert r.kernels is not r.reference_kernels
    for q, qd, v, a in random_states(r, 25, seed=21):
        args = {"fk": (q,), "jac": (q,), "jdot": (q, qd), "mass": (q,), "coriolis": (q, qd), "gravity": (q,),
                "potential": (q,), "regressor": (q, qd, v, a), "vel_regressor": (q, qd)}
        for i, kname in enumerate(NAMES):
            fast = r.kernels[i](*args[kname], r.P)
            ref = r.reference_kernels[i](*args[kname], r.P)
            assert np.allclose(fast, ref, rtol=1e-12, atol=1e-15), kname


@pytest.mark.parametrize("name", ["omni", "omni_2d", "planar_rrr", "planar_nlink"])
def test_dispatch_forward_dynamics(name):
    """The compiled forward dynamics, (2.33)-(2.34), as the compiled plant reaches it (the robot's
    id a literal in its unit, loaded from the kernel cache; inside the limits no stop acts),
    equals M^-1 (tau - C qd - g - F_d qd) from the robot's own matrices. (The run-time id form,
    every model compiled in, is not cached and costs ~10 s to compile: tests/test_units.py
    checks that form on D.mass.)"""
    r = get_robot(name).with_friction(np.full(get_robot(name).n, 0.01))
    plant = Plant(r, HardStops(enabled=False))
    assert plant.compiled
    for q, qd, tau, _ in random_states(r, 10, seed=22):
        tau = 0.05 * tau
        qdd = plant.accel(q, qd, tau)
        ref = np.linalg.solve(r.mass(q), tau - r.coriolis(q, qd) @ qd - r.gravity(q) - r.fd * qd)
        assert np.allclose(qdd, ref, rtol=1e-10, atol=1e-12)


def test_generated_files_are_current():
    from pathlib import Path

    folder = Path(_codegen.__file__).parent / "generated"
    for fname, (model, suffix) in _codegen.TARGETS.items():
        assert (folder / fname).read_text() == _codegen.render(model(), suffix), f"run python -m robots._codegen ({fname})"

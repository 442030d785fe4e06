"""The generated, unrolled kernels equal the generic (complex-step, Christoffel) reference forms,
and the generated files are current."""

import numpy as np
import pytest

from robots import _codegen, get_robot
from robots import dispatch as D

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
    r = get_robot(name).with_friction(np.full(get_robot(name).n, 0.01))
    for q, qd, tau, _ in random_states(r, 10, seed=22):
        tau = 0.05 * tau
        qdd = D.forward_dynamics(r.model_id, q, qd, tau, r.P, r.fd)
        ref = np.linalg.solve(r.mass(q), tau - r.coriolis(q, qd) @ qd - r.gravity(q) - r.fd * qd)
        assert np.allclose(qdd, ref, rtol=1e-10, atol=1e-12)


def test_generated_files_are_current():
    from pathlib import Path

    folder = Path(_codegen.__file__).parent / "generated"
    for fname, (model, suffix) in _codegen.TARGETS.items():
        assert (folder / fname).read_text() == _codegen.render(model(), suffix), f"run python -m robots._codegen ({fname})"

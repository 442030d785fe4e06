import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from robots import get_robot

BUILTIN = ["omni", "omni_2d", "planar_rrr", "planar_nlink"]
ALL = [*BUILTIN, "planar_rrr_urdf", "omni_urdf"]


def make(name):
    # a 4-link arm under gravity exercises the gravity basis of the N-link model
    return get_robot(name, n=4, gravity=9.81) if name == "planar_nlink" else get_robot(name)


@pytest.fixture(params=ALL)
def robot(request):
    return make(request.param)


@pytest.fixture(params=BUILTIN)
def builtin(request):
    return make(request.param)


def random_states(robot, count, seed=0, margin=0.05):
    """Configurations inside the limits (a margin from them) and random rates, seeded."""
    rng = np.random.default_rng(seed)
    lo, hi = robot.limits.q_min + margin, robot.limits.q_max - margin
    for _ in range(count):
        yield rng.uniform(lo, hi), rng.standard_normal(robot.n), rng.standard_normal(robot.n), rng.standard_normal(robot.n)


@pytest.fixture(scope="session")
def fake_lib(tmp_path_factory):
    """tests/data/fake_libhd.c built with gcc: a stand-in libHD (the Omni cannot be attached here)."""
    if shutil.which("gcc") is None:
        pytest.fail("gcc is needed to build the stand-in libHD (make test installs it)")
    out = tmp_path_factory.mktemp("hd") / "libHD.so"
    src = Path(__file__).parent / "data" / "fake_libhd.c"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-Wall", "-Werror", "-o", str(out), str(src), "-lpthread"], check=True)
    return str(out)

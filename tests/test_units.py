"""The compiled units (teletune/units.py): generated files current, and each unit compiles only
its own law and robots (the literal dispatch of robots.literal)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from teletune import units

ROOT = Path(__file__).resolve().parent.parent


def test_the_generated_unit_files_are_current():
    for path in units.SPECS:
        assert (ROOT / path).read_text() == units.render(path), f"run python -m teletune.units ({path})"


def test_every_unit_table_covers_every_combination():
    from controllers.generated import units as C
    from server.realtime.generated import units as S
    from sim.generated import units as M

    n_m, n_l = len(units.MODELS), len(units.LAWS)
    assert len(C.LAW_EVAL) == len(M.RUN) == len(S.ARM_TICK) == len(S.RUN_ARM) == n_l * n_m
    assert len(C.PD_EVAL) == len(S.TELEOP_TICK) == len(S.RUN_TELEOP) == n_m * n_m
    assert set(M.PLANT_STEPS) == set(units.MODELS) and (1, 2) in C.LAW_EVAL


CHILD = r"""
import json, sys
import numba.core.event as ev
names = []

class L(ev.Listener):
    def on_start(self, e):
        d = e.data["dispatcher"]
        names.append(f"{d.py_func.__module__}.{d.py_func.__qualname__}")
    def on_end(self, e):
        pass

ev.register("numba:compile", L())
import numpy as np
from robots import get_robot
from sim import HardStops, Plant
r = get_robot("planar_rrr")
p = Plant(r, HardStops())
y = np.concatenate([r.home, np.zeros(3)])
st = p.steps(y, np.array([0.01, 0.0, 0.0]), 1e-3, 10, "rk4")
print(json.dumps({"names": names, "status": list(st), "y": list(y)}))
"""


def test_a_unit_compiles_only_its_own_robot(tmp_path):
    """The planar RRR arm's plant steps, compiled cold in a process of their own (an empty cache):
    its unit compiles the RRR arm's kernels and none of the Omni's or the N-link arm's. (A
    dispatch on a run-time id would compile every model's.)"""
    env = dict(os.environ, TELETUNE_CACHE_DIR=str(tmp_path / "cache"))
    p = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    names = out["names"]
    assert any(n.startswith("robots.generated.rrr.") for n in names), names
    others = [n for n in names if n.startswith(("robots.generated.omni", "robots.omni."))
              or ("planar_nlink" in n and "planar_djac" not in n)]
    assert others == [], others
    assert out["status"] == [0, -1] and np.all(np.isfinite(out["y"])) and out["y"][0] != 0.0


def test_a_dispatch_on_a_run_time_id_still_works_from_python():
    from robots import dispatch as D
    from robots import get_robot

    for name in ("omni", "omni_2d", "planar_rrr"):
        r = get_robot(name)
        np.testing.assert_allclose(D.mass(r.model_id, r.home, r.P), r.mass(r.home), rtol=1e-14)
    with pytest.raises(ValueError, match="unknown model id"):
        D.mass(7, np.zeros(3), get_robot("planar_rrr").P)


def test_the_realtime_loops_release_the_gil():
    """The compiled realtime loops run for a whole experiment: holding the GIL there would starve
    the worker's queue feeder (its events reach the server only at the end) and its lifeline."""
    from server.realtime.generated import units as _units
    loops = [*_units.RUN_ARM.values(), *_units.RUN_TELEOP.values()]
    from teletune.units import LAWS, MODELS

    assert len(loops) == len(LAWS) * len(MODELS) + len(MODELS) ** 2 == 50  # every law on every model, every pair
    assert all(fn.targetoptions.get("nogil") is True for fn in loops)
    assert not any(fn.targetoptions.get("nogil") for fn in _units.ARM_TICK.values())  # the ticks need not


def test_no_compiled_function_calls_with_a_starred_tuple():
    """numba types a call ``f(id, *args)`` with every literal argument made plain (int64): the
    callee is then compiled a second time with run-time ids, every law on every robot compiled
    in (the realtime loops did this: a cold ch3 loop took 273 s instead of 60 s). So no
    function of the compiled modules calls with ``*``."""
    import ast

    found = []
    for pkg in ("robots", "sim", "controllers", "server"):
        for path in sorted((ROOT / pkg).glob("*.py")):
            tree = ast.parse(path.read_text())
            for fn in ast.walk(tree):
                if not isinstance(fn, ast.FunctionDef):
                    continue
                jitted = any("njit" in ast.unparse(d) or "nb.jit" in ast.unparse(d) for d in fn.decorator_list)
                if not jitted:
                    continue
                for call in ast.walk(fn):
                    if isinstance(call, ast.Call) and any(isinstance(a, ast.Starred) for a in call.args):
                        found.append(f"{path.relative_to(ROOT)}:{call.lineno} {ast.unparse(call)[:80]}")
    assert found == []


def test_the_dispatch_runs_interpreted_too():
    """With numba's JIT off (NUMBA_DISABLE_JIT=1: the interpreted baseline of
    benchmarks/ch3_study.py, and a debugger's view of the kernels) a dispatch on a model id runs
    the plain Python of that model's kernel: it raised "compiled code only" before."""
    code = ("import json, numpy as np\n"
            "from robots import dispatch as D, get_robot\n"
            "r = get_robot('planar_rrr')\n"
            "print(json.dumps(D.mass(2, r.home, r.P).tolist()))\n")
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    interpreted = json.loads(p.stdout.strip().splitlines()[-1])
    from robots import dispatch as D
    from robots import get_robot

    r = get_robot("planar_rrr")
    np.testing.assert_allclose(interpreted, D.mass(2, r.home, r.P), rtol=1e-12)  # the compiled code, here

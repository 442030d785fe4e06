"""The teletune command line: its ``main(argv)`` in this process, with its output captured
(a subprocess per call loaded numba and the kernels again each time), and as a user runs it
(a real subprocess) where the process matters: the entry point, signals, the precompile's
processes."""

import contextlib
import io
import json
import os
import re
import subprocess
import sys

import pytest
from scipy.io import loadmat


def teletune(*args, cwd=None):
    """``teletune ARGS`` through :func:`teletune.cli.main` in this process: its exit code (an
    argparse error's SystemExit included) and what it wrote to stdout and stderr."""
    from teletune.cli import main

    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main([str(a) for a in args])
            except SystemExit as exc:
                rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(["teletune", *args], rc, out.getvalue(), err.getvalue())


def teletune_process(*args, cwd=None):
    """``python -m teletune.cli ARGS`` in a subprocess, as a user runs it."""
    return subprocess.run([sys.executable, "-m", "teletune.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


def test_the_command_line_runs_as_a_process_and_answers_a_bad_name():
    p = teletune_process("run", "ch9-nope")
    assert p.returncode == 2 and "ch9-nope" in p.stderr and "ch3-emk" in p.stderr, p.stderr
    p = teletune_process("scenarios", "--json")
    assert p.returncode == 0 and "ch8-teleop-redundant" in {r["id"] for r in json.loads(p.stdout)}, p.stderr


@pytest.mark.parametrize("args, says", [
    (["run", "ch9-nope"], "unknown scenario 'ch9-nope'"),
    (["run", "ch3-emk", "--set", "gains.Kr=abc"], "gains.Kr = 'abc'; allowed: a valid number"),
    (["run", "ch3-emk", "--duration", "-1"], "duration = -1.0"),
    (["run", "ch3-emk", "--set", "gains.Kr=-1"], "gain 'Kr' = -1.0 is not allowed; allowed: a number or a list of 3"),
    (["run", "ch3-emk-nullspace", "--set", "gainz.Kr=1"], "Kr[3]: [0, 1000]"),
])
def test_an_input_error_answers_without_loading_the_kernels(args, says):
    """The scenario's name, the TOML and the types are checked before anything loads the
    compiled kernels or scipy (issue 24: an error in about the time of ``import numpy,
    pydantic``; the time is measured by benchmarks/fresh_clone.py, not here)."""
    code = ("import sys\nfrom teletune.cli import main\nrc = main(sys.argv[1:])\n"
            "print([m for m in ('numba', 'scipy.linalg', 'robots', 'controllers.law_kernels', 'sim.plant_kernels') "
            "if m in sys.modules and type(sys.modules[m]).__name__ != '_LazyModule'], rc)")  # a lazy one: not run
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)
    assert says in p.stderr, p.stderr
    assert p.stdout.split() == ["[]", "2"], p.stdout


def test_scenarios_lists_the_thesis_studies():
    p = teletune("scenarios", "--json")
    assert p.returncode == 0, p.stderr
    ids = {r["id"] for r in json.loads(p.stdout)}
    assert {"ch3-emk", "ch3-emk-nullspace", "ch3-adaptive", "ch3-adaptive-nullspace", "ch4-extended-adaptive"} <= ids


def test_run_json_and_files(tmp_path):
    p = teletune("run", "ch3-emk-nullspace", "--duration", "5", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    for key in ("scenario", "e_final", "e_rms", "e_max", "ys_final", "tau_max", "steps", "sim_time_s", "wall_time_s"):
        assert key in s
    assert s["scenario"] == "ch3-emk-nullspace" and s["steps"] == 5000 and s["sim_time_s"] == pytest.approx(5.0)
    assert s["e_final"] < 1e-3 < s["e_max"]
    assert s["ys_final"] < 0.01
    for f in ("timeseries.csv", "timeseries.mat", "task_error.png", "torques.png", "joints.png", "desired_vs_actual.png", "subtask.png"):
        assert (tmp_path / f).stat().st_size > 1000, f
    mat = loadmat(tmp_path / "timeseries.mat")
    assert mat["q"].shape == (5001, 3)
    header = (tmp_path / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert "q.theta1" in header and "e.0" in header


def _gone(pid, timeout=30.0):
    """True once process ``pid`` has exited (a zombie counts as gone)."""
    import time
    from pathlib import Path

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            return True
        if stat[stat.rindex(")") + 2] in "ZX":
            return True
        time.sleep(0.05)
    return False


def test_without_json_the_figures_are_drawn_after_the_command_returns(tmp_path, monkeypatch):
    """The run returns with its data written while a background process draws; the drawer
    (held here on a file until the test lets it go) writes whole PNGs, then figures.json, and
    exits. With --figures none no figure is drawn."""
    import time

    from teletune import figures as drawing

    go = tmp_path / "go"
    real = drawing.task_figures

    def held(*args, **kwargs):  # in the drawing process, a copy of this one
        while not go.exists():
            time.sleep(0.01)
        return real(*args, **kwargs)

    monkeypatch.setattr(drawing, "task_figures", held)
    out = tmp_path / "out"
    p = teletune("run", "ch3-emk", "--duration", "0.3", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "figures being drawn in the background" in p.stdout and str(out / "figures.json") in p.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["figures"]["state"] == "drawing" and s["figures"]["done"] == str(out / "figures.json")
    assert {os.path.basename(f) for f in s["files"]} == {"timeseries.csv", "timeseries.mat"}  # the data: written
    assert loadmat(out / "timeseries.mat")["q"].shape == (301, 3)
    assert not (out / "figures.json").exists() and not list(out.glob("*.png"))  # the drawer is held
    go.touch()
    assert _gone(s["figures"]["pid"], 60.0)
    done = json.loads((out / "figures.json").read_text())
    assert done["error"] is None
    names = {os.path.basename(f) for f in done["files"]}
    assert {"task_error.png", "torques.png", "joints.png", "desired_vs_actual.png", "task_path.png"} <= names
    assert all(os.path.getsize(f) > 1000 for f in done["files"]) and not list(out.glob("*.part"))

    none = tmp_path / "none"
    p = teletune("run", "ch3-emk", "--duration", "0.3", "--out", str(none), "--figures", "none")
    assert p.returncode == 0 and "figures" not in json.loads((none / "summary.json").read_text())
    assert not list(none.glob("*.png")) and not (none / "figures.json").exists()


def test_a_figure_that_fails_in_the_background_is_reported_in_figures_json(tmp_path, monkeypatch):
    from teletune import figures as drawing

    def broken(*args, **kwargs):
        raise RuntimeError("no ink")

    monkeypatch.setattr(drawing, "task_figures", broken)
    p = teletune("run", "ch3-emk", "--duration", "0.2", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr  # the run and its data are fine
    assert _gone(json.loads((tmp_path / "summary.json").read_text())["figures"]["pid"], 60.0)
    done = json.loads((tmp_path / "figures.json").read_text())
    assert done["files"] == [] and done["error"].startswith("RuntimeError: no ink")
    assert "figures.log" in done["error"] and "no ink" in (tmp_path / "figures.log").read_text()
    assert (tmp_path / "timeseries.csv").stat().st_size > 1000


def test_run_without_subtask_reports_null_ys(tmp_path):
    p = teletune("run", "ch3-emk", "--duration", "1", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout.strip().splitlines()[-1])["ys_final"] is None


def test_bad_gain_lists_valid_gains(tmp_path):
    p = teletune("run", "ch3-emk-nullspace", "--set", "gains.Kq=3", "--out", str(tmp_path))
    assert p.returncode == 2
    for word in ("Kq", "alpha", "Kr", "ks", "Gamma", "[0, 1000]"):
        assert word in p.stderr
    p = teletune("run", "ch3-emk-nullspace", "--set", "gains.Kr=nan", "--out", str(tmp_path))
    assert p.returncode == 2 and "Kr" in p.stderr and "finite" in p.stderr
    p = teletune("run", "ch3-emk-nullspace", "--set", "gainz.Kr=1", "--out", str(tmp_path))
    assert p.returncode == 2 and "valid keys" in p.stderr and "Kr[3]: [0, 1000]" in p.stderr
    assert not (tmp_path / "timeseries.csv").exists()  # nothing written on bad input


def test_unknown_scenario_lists_builtins():
    p = teletune("run", "ch9-nope")
    assert p.returncode == 2 and "ch3-emk-nullspace" in p.stderr
    p = teletune("delay", "ch9-nope")
    assert p.returncode == 2 and "unknown scenario 'ch9-nope'" in p.stderr and "ch7-teleop" in p.stderr
    # answered before the kernels and the models load: nothing of numba, numpy or pydantic imported
    code = ("import sys; from teletune.cli import main; rc = main(['run', 'ch9-nope']); "
            "print([m for m in ('numba', 'numpy', 'pydantic', 'scenarios') if m in sys.modules]); sys.exit(rc)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stdout.strip() == "[]", (p.stdout, p.stderr)


@pytest.mark.parametrize("arg", [["--duration", "nan"], ["--duration", "inf"], ["--rate", "1e999"], ["--duration", "x"]])
def test_a_non_finite_or_non_numeric_option_is_refused_naming_it(arg):
    p = teletune("run", "ch3-emk", *arg)
    assert p.returncode == 2 and f"argument {arg[0]}" in p.stderr and repr(arg[1]) in p.stderr, p.stderr


def test_sampled_mode_defaults_its_rate_and_derives_a_dividing_step(tmp_path):
    p = teletune("run", "ch3-emk-nullspace", "--mode", "sampled", "--duration", "0.1", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    assert "sampled mode without a rate: 1000 Hz" in p.stderr
    assert json.loads(p.stdout.strip().splitlines()[-1])["steps"] == 100
    p = teletune("run", "ch3-emk-nullspace", "--mode", "sampled", "--rate", "4000", "--duration", "0.1",
                 "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    assert "dt = 0.001 s does not divide the sample period 1/rate = 0.00025 s; using dt = 0.00025 s" in p.stderr
    assert json.loads(p.stdout.strip().splitlines()[-1])["steps"] == 400


@pytest.mark.parametrize("extra", [[], ["--realtime"]])
def test_a_run_too_long_to_record_is_refused_up_front(tmp_path, extra):
    p = teletune("run", "ch3-emk-nullspace", "--duration", "1e12", "--out", str(tmp_path), *extra)
    assert p.returncode == 2
    assert "would record 1e+15 samples" in p.stderr and "shorten the duration" in p.stderr
    assert "Traceback" not in p.stderr and p.stderr.endswith("\n")  # the prompt starts on a line of its own
    assert not (tmp_path / "timeseries.csv").exists()


def test_sampled_mode_warns_about_gains(tmp_path):
    """docs/model-notes.md: K_r = 3 at 1 kHz is beyond what the zero-order-hold loop holds (~3.5 > 2)."""
    p = teletune("run", "ch3-emk-nullspace", "--mode", "sampled", "--rate", "1000", "--duration", "0.05",
                 "--out", str(tmp_path), "--json")
    assert "warning: lambda_max(M^-1 K_r) T" in p.stderr
    value = float(p.stderr.split("T = ")[1].split()[0])
    assert 2.5 < value < 4.5
    p2 = teletune("run", "ch3-emk-nullspace", "--mode", "sampled", "--rate", "8000", "--set", "dt=0.000125",
                  "--duration", "0.05", "--out", str(tmp_path), "--json")
    assert "warning" not in p2.stderr and p2.returncode == 0, p2.stderr


def test_demo(tmp_path):
    p = teletune("demo", "--robot", "omni", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert s["e_joint_final"] < 1e-4
    assert (tmp_path / "joints.png").stat().st_size > 1000


def test_run_ch5_reports_gain_conditions(tmp_path):
    p = teletune("run", "ch5-robust", "--duration", "1", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    gc = s["gain_conditions"]
    assert gc["5.22"]["holds"] is True and isinstance(gc["5.23"]["holds"], bool)
    assert "not evaluable" in gc["5.21"]
    assert (tmp_path / "estimates.png").exists()


def test_run_a_users_own_scenario_file(tmp_path):
    """Scenarios are plain TOML: a user's file with a minimum-jerk move runs like a built-in."""
    f = tmp_path / "mine.toml"
    f.write_text("""
id = "my-move"
robot = "planar_rrr"
q0 = [0.0, 1.5, 1.5]
duration = 4.0
[law]
type = "ch3-null-space"
null_space = "3.15"
[gains]
alpha = 5.0
Kr = 3.0
ks = 2.0
[[subtasks]]
type = "joint_target"
joint = 0
target = 0.3
[trajectory]
type = "min_jerk"
waypoints = [[0.01025, 0.1446], [0.03, 0.16]]
times = [0.0, 2.0]
""")
    p = teletune("run", str(f), "--out", str(tmp_path / "out"), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    # seen: e_final 5.5e-7 m, ys_final 2.6e-5 rad
    assert s["scenario"] == "my-move" and s["e_final"] < 5e-6 and s["ys_final"] < 3e-4


def test_run_teleop_json_keys_and_figures(tmp_path):
    p = teletune("run", "ch8-teleop-redundant", "--duration", "12", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    for key in ("xE_final", "xE_rms", "g_final", "f_contact_max", "energy_operator", "energy_environment"):
        assert key in s, key
    assert s["steps"] == 12000 and s["xE_final"] < 1e-3 and s["g_final"] < 1e-4 and s["f_contact_max"] > 1e-4
    assert s["loop"] == "compiled"  # the realtime worker's loop, run free (server/realtime/offline.py)
    for f in ("ee_positions.png", "ee_paths.png", "shape.png", "torques.png", "slave_joints.png", "forces.png",
              "energy.png", "timeseries.csv", "timeseries.mat"):
        assert (tmp_path / f).stat().st_size > 1000, f
    header = (tmp_path / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert "q.slave.theta3" in header and "f_env.1" in header and "E_op" in header


def test_run_teleop_bad_override_names_the_key(tmp_path):
    p = teletune("run", "ch7-teleop", "--set", "channel.delay=-1", "--out", str(tmp_path))
    assert p.returncode == 2 and "delay" in p.stderr and "allowed" in p.stderr
    p = teletune("run", "ch7-teleop", "--set", "gains.Kv=nan", "--out", str(tmp_path))
    assert p.returncode == 2 and "Kv" in p.stderr


def test_run_ch7_without_sim_forces_gives_null_g(tmp_path):
    p = teletune("run", "ch7-teleop", "--duration", "1", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert s["g_final"] is None and s["f_contact_max"] == 0.0 and s["xE_final"] < 1e-12


def test_delay_study_figure(tmp_path):
    p = teletune("delay", "ch7-teleop-offset", "--delays", "0,0.05", "--duration", "8", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert [r["delay_s"] for r in s["runs"]] == [0.0, 0.05]
    assert all(r["bounded"] for r in s["runs"])
    assert s["runs"][1]["xE_final"] > 10 * s["runs"][0]["xE_final"]  # delay leaves a residual
    assert (tmp_path / "delay.png").stat().st_size > 5000


def test_robots_lists_every_robot_with_its_dimensions():
    p = teletune("robots", "--json")
    assert p.returncode == 0, p.stderr
    rows = {r["name"]: r for r in json.loads(p.stdout)}
    assert set(rows) == {"omni", "omni_2d", "planar_rrr", "planar_nlink", "planar_rrr_urdf", "omni_urdf", "urdf:PATH",
                         "panda", "xarm7", "ur5", "so101"}
    dims = {name: (r["n"], r["m"]) for name, r in rows.items() if "n" in r}
    assert dims["omni"] == (3, 3) and dims["omni_2d"] == (2, 2) and dims["planar_rrr"] == (3, 2)
    assert dims["planar_rrr_urdf"] == (3, 2) and dims["omni_urdf"] == (3, 3)
    assert dims["panda"] == (7, 3) and dims["xarm7"] == (7, 3) and dims["ur5"] == (6, 3) and dims["so101"] == (5, 3)
    assert rows["planar_rrr"]["q_min"] == pytest.approx([-3.141592653589793, -2.8, -2.8]) and len(rows["omni"]["phi"]) == 10
    plain = teletune("robots")
    assert plain.returncode == 0, plain.stderr
    lines = {line.split()[0]: line for line in plain.stdout.splitlines() if line.strip()}
    assert set(lines) == set(rows) and "n=3 m=2" in lines["planar_rrr"]


def _columns_of(csv_path):
    with open(csv_path) as fh:
        return fh.readline().strip().split(",")


def test_realtime_run_writes_summary_telemetry_and_stop_reason(tmp_path):
    """teletune run --realtime: the JSON summary is also summary.json; telemetry.f64 holds every
    recorded row (raw float64, the CSV's columns); the stop reason and what realtime means the
    OS granted are reported; the summary's errors are those of the recorded rows."""
    import numpy as np

    p = teletune("run", "ch3-emk-nullspace", "--realtime", "--duration", "0.5", "--miss-limit", "500",
                 "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert json.loads((tmp_path / "summary.json").read_text()) == s
    assert s["stop_reason"] == "duration" and s["faults"] == [] and s["compiled_loop"] is True
    assert s["loop"]["ticks"] + s["loop"]["missed_ticks"] == 500 and s["samples"] == s["loop"]["ticks"]
    osr = s["os_realtime"]
    assert set(osr) == {"sched", "cpu", "timer_slack_ns"}
    assert osr["sched"] == "other" or osr["sched"].startswith("fifo:")
    assert osr["cpu"] is None or isinstance(osr["cpu"], int)
    cols = _columns_of(tmp_path / "timeseries.csv")
    raw = np.fromfile(tmp_path / "telemetry.f64", dtype=np.float64).reshape(-1, len(cols))
    assert raw.shape[0] == s["samples"]
    csv_rows = np.loadtxt(tmp_path / "timeseries.csv", delimiter=",", skiprows=1)
    assert np.array_equal(csv_rows, raw)  # repr() of float64: the CSV loses nothing
    ticks = raw[:, cols.index("tick")]
    assert np.all(np.diff(ticks) >= 1) and ticks[-1] <= 499
    e = [cols.index(f"diag.e.{j}") for j in range(2)]
    assert s["e_final"] == pytest.approx(float(np.linalg.norm(raw[-1, e])), rel=1e-12)
    assert set(s["files"]) == {str(tmp_path / "timeseries.csv"), str(tmp_path / "telemetry.f64")}


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm", "sigterm-group"])
def test_realtime_run_stopped_with_ctrl_c_keeps_its_samples(tmp_path, how):
    """Ctrl-C in a terminal (SIGINT to the whole process group, the worker included), SIGTERM
    to the command, or to its group (as timeout and service managers send it): stop_reason
    "stopped", the samples so far written."""
    import os
    import signal
    import time

    import numpy as np

    proc = subprocess.Popen([sys.executable, "-m", "teletune.cli", "run", "ch3-emk-nullspace", "--realtime",
                             "--duration", "60", "--miss-limit", "100000", "--out", str(tmp_path), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        raw = tmp_path / "telemetry.f64"
        deadline = time.monotonic() + 120
        while (proc.poll() is None and time.monotonic() < deadline
               and (not raw.exists() or raw.stat().st_size < 200 * 8 * 40)):
            time.sleep(0.05)  # the recorder has written a few hundred rows: the loop runs
        assert proc.poll() is None, proc.communicate()  # still running when the signal comes
        if how == "ctrl-c":
            os.killpg(proc.pid, signal.SIGINT)  # its own session: the group is the command and its worker
        elif how == "sigterm-group":
            os.killpg(proc.pid, signal.SIGTERM)
        else:
            os.kill(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, (err[-2000:], out[-2000:])
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stop_reason"] == "stopped"
    assert 100 < s["samples"] < 60000 and s["sim_time_s"] < 59.0
    cols = _columns_of(tmp_path / "timeseries.csv")
    assert np.fromfile(raw, dtype=np.float64).size == s["samples"] * len(cols)


def test_delay_study_with_jitter_and_loss_reports_each_channel(tmp_path):
    p = teletune("delay", "ch7-teleop-offset", "--delays", "0.01,0.03", "--jitter", "0.004", "--loss", "0.2",
                 "--duration", "3", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert s["jitter_s"] == 0.004 and s["loss"] == 0.2
    assert json.loads((tmp_path / "summary.json").read_text()) == s
    for run, delay in zip(s["runs"], (0.01, 0.03), strict=True):
        assert run["bounded"] and run["delay_s"] == delay
        for side in ("to_slave", "to_master"):
            ch = run["channel"][side]  # one packet per 1 ms sample, t = 0 and t = 3 s included
            assert (ch["delay_s"], ch["jitter_s"], ch["loss"]) == (delay, 0.004, 0.2)
            assert ch["sent"] == 3001 and ch["lost"] / ch["sent"] == pytest.approx(0.2, abs=0.03)
            assert delay <= ch["max_age_s"] < delay + 0.004 + 0.05  # at least the delay; loss adds holds
            assert ch["discarded"] > 0  # jitter reorders packets; the overtaken ones are dropped
    assert (tmp_path / "delay.png").stat().st_size > 5000


def test_precompile_in_two_processes_and_its_plan():
    """On the warm cache (make test precompiles first) both stages run in two spawned processes
    and only load; the plan gives each compiled unit one job in its first stage."""
    import scenarios
    from teletune.precompile import _unit, plan

    ids = list(scenarios.available())
    first, rest = plan(ids)
    jobs = first + rest
    assert sorted(jobs) == sorted((k, s) for s in ids for k in ("offline", "loop"))
    units = [_unit(j) for j in first]
    assert len(set(units)) == len(units) and {_unit(j) for j in rest} <= set(units)
    # the realtime teleoperation units first (the largest), one per pair of arms: ch7's Omni
    # pair and ch8's Omni (2-D) with the planar RRR arm
    assert {u[:2] for u in units[:2]} == {("loop", "teleop")}
    assert {u[2:] for u in units if u[:2] == ("loop", "teleop")} == {(0, 0), (1, 2)}
    p = teletune_process("precompile", "--json", "--jobs", "2")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["jobs"] == 2 and out["scenarios"] == len(ids) and out["seconds"] > 0
    p = teletune("precompile", "--jobs", "0")
    assert p.returncode == 2 and "--jobs 0: allowed: 1 or more" in p.stderr


def test_precompile_only_the_jobs_named_and_their_errors(tmp_path):
    """make run's early compile: ``--only loop:ID`` runs that job alone, in this process (its
    progress file says 1 of 1); a bad kind or an unknown scenario is refused naming it."""
    prog = tmp_path / "progress.json"
    p = teletune("precompile", "--only", "loop:ch3-emk", "--only", "offline:ch3-emk", "--json",
                 "--progress-file", str(prog))
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["jobs"] == 1 and out["scenarios"] == 1 and out["omni_servo"] == "not built (--only)"
    state = json.loads(prog.read_text())
    assert state["done"] == state["total"] == 2 and state["finished"] and state["error"] is None
    assert "ch3-emk" in state["last"]
    p = teletune("precompile", "--only", "loops:ch3-emk")
    assert p.returncode == 2 and "--only 'loops:ch3-emk': allowed: loop:ID or offline:ID" in p.stderr
    p = teletune("precompile", "--only", "loop:ch9")
    assert p.returncode == 2 and "unknown scenario 'ch9'" in p.stderr and "ch8-teleop-redundant" in p.stderr


def test_a_realtime_run_on_a_urdf_arm_is_refused_with_what_to_do(tmp_path):
    """A URDF arm without a compiled chain (here the planar RRR's with compiled = false: its law
    the NumPy reference on pinocchio, about 0.5 ms a tick) does not fit in a 20 kHz loop: exit
    code 2 and a message naming the rate that fits and the offline run, not a traceback."""
    p = teletune("run", "ch3-emk", "--set", "robot=planar_rrr_urdf", "--set", "robot_options.compiled=false",
                 "--realtime", "--rate", "20000", "--duration", "0.5", "--out", str(tmp_path))
    rc, err = p.returncode, p.stderr
    assert rc == 2, err
    assert "no compiled tick" in err and "'planar_rrr_urdf'" in err and "without --realtime" in err, err
    assert re.search(r"at most \d+ Hz \(rate_hz, or --rate\)", err), err
    assert "Traceback" not in err

"""The libHD binding (server.realtime.hd) and the omni device, against a stand-in libHD built with gcc.

The PHANToM Omni cannot be attached here; tests/data/fake_libhd.c exports the HD functions
the binding calls and simulates a 3-joint device with a 1 ms scheduler thread, so the ctypes
layer (signatures, handles, error codes, the scheduler callback) is exercised for real."""

import ctypes
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from server.realtime import hd


def test_missing_library_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.delenv("TELETUNE_LIBHD", raising=False)
    with pytest.raises(hd.HDUnavailable, match="OpenHaptics"):
        hd.load(str(tmp_path / "nowhere" / "libHD.so"))


def test_a_library_that_is_not_libhd_is_refused(tmp_path):
    c = tmp_path / "other.c"
    c.write_text("int f(void) { return 1; }\n")
    so = tmp_path / "libother.so"
    subprocess.run(["gcc", "-shared", "-fPIC", "-o", str(so), str(c)], check=True)
    with pytest.raises(hd.HDUnavailable, match="lacks hdInitDevice"):
        hd.load(str(so))


def test_import_does_not_load_the_library(fake_lib):
    """Even with TELETUNE_LIBHD pointing at a library, importing loads nothing (lazy)."""
    import os

    code = "import server.realtime.hd, server.realtime.devices, server.realtime.worker; print(open('/proc/self/maps').read())"
    env = dict(os.environ, TELETUNE_LIBHD=fake_lib)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    assert fake_lib not in p.stdout
    code2 = "import server.realtime.hd as h; h.load(); print(open('/proc/self/maps').read())"
    p2 = subprocess.run([sys.executable, "-c", code2], capture_output=True, text=True, env=env)
    assert fake_lib in p2.stdout  # and load() does find it through the variable


def _until(cond, timeout=5.0, what="the condition"):
    """Poll ``cond`` until it holds (no fixed sleeps: the servo thread runs at its own pace)."""
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"{what} did not happen within {timeout} s")
        time.sleep(1e-3)


@pytest.mark.parametrize("servo", ["c", "python"])
def test_device_round_trip_errors_and_unschedule(fake_lib, tmp_path, monkeypatch, servo):
    """The servo callback in C (the default where gcc is) and in Python (the fallback): state
    in, torque out in mN m, errors latched by name and cleared, unscheduled on close after a
    frame committed zero."""
    log = tmp_path / "hd.log"
    monkeypatch.setenv("FAKE_HD_LOG", str(log))  # read by the stand-in when its scheduler stops
    lib = hd.load(fake_lib)
    raw = ctypes.CDLL(fake_lib)  # the same library: the test hooks
    raw.fake_active_callbacks.restype = ctypes.c_int
    raw.fake_frames.restype = ctypes.c_int
    raw.fake_set_angles((ctypes.c_double * 3)(0.1, 0.2, 0.3))  # at rest where the stand-in starts
    dev = hd.HDDevice(lib, servo=servo)
    assert dev.servo == servo
    buf = (ctypes.c_double * 3)()

    def sent():
        raw.fake_last_torque(buf)
        return list(buf)

    try:
        assert raw.fake_enabled(hd.HD_FORCE_OUTPUT) == 1 and raw.fake_enabled(hd.HD_MAX_FORCE_CLAMPING) == 1
        _until(lambda: dev.callbacks > 10, what="ten servo callbacks")
        q, _ = dev.state()
        assert np.allclose(q, [0.1, 0.2, 0.3], atol=1e-9)  # the fake's joint angles (at rest)
        assert raw.fake_active_callbacks() == 1
        dev.set_torque(np.array([0.01, -0.02, 0.0]))  # N m
        _until(lambda: sent() == [10.0, -20.0, 0.0], what="the torque reaching the device")  # written in mN m
        f0 = raw.fake_frames()
        _until(lambda: raw.fake_frames() > f0 + 20, what="twenty more frames")
        q1, qd1 = dev.state()
        assert qd1[0] > 0 and qd1[1] < 0 and q1[0] > 0.1  # the simulated joints move with the torque
        raw.fake_push_error(0x0203)
        raw.fake_push_error(0x1234)  # a code the binding does not know: named, no KeyError
        _until(lambda: len(dev.latched()) == 2, what="two latched errors")
        assert dev.latched() == ["HD_EXCEEDED_MAX_VELOCITY", "HD_UNKNOWN_0x1234"]
        _until(lambda: sent() == [0.0, 0.0, 0.0], what="the zero torque of a latched fault")
        dev.clear_faults()
        _until(lambda: sent() == [10.0, -20.0, 0.0], what="the torque after the faults are cleared")
    finally:
        dev.close()
    assert raw.fake_active_callbacks() == 0 and raw.fake_scheduler_running() == 0
    last = [float(v) for v in log.read_text().split()]
    assert last[:3] == [0.0, 0.0, 0.0] and last[3] == 20.0  # close() had a frame commit zero before stopping


def test_failed_init_is_caught_by_the_right_invalid_handle(fake_lib):
    lib = hd.load(fake_lib)
    with pytest.raises(hd.HDError) as info:
        hd.HDDevice(lib, "missing")
    assert info.value.name == "HD_DEVICE_FAULT" and "hdInitDevice" in str(info.value)


def teletune(*args, env=None):
    import os

    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "teletune.cli", *args], capture_output=True, text=True, timeout=600, env=e)


def test_cli_omni_without_library_is_a_clear_error_and_sim_still_works(tmp_path):
    p = teletune("run", "ch5-robust", "--realtime", "--device", "omni", "--libhd", str(tmp_path / "libHD.so"),
                 "--duration", "0.2", "--out", str(tmp_path / "a"))
    assert p.returncode == 2 and "OpenHaptics" in p.stderr and "--device sim" in p.stderr
    p = teletune("run", "ch5-robust", "--realtime", "--duration", "0.2", "--miss-limit", "500", "--out", str(tmp_path / "b"),
                 "--json")
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    keys = {"ticks", "rate_hz", "period_p50_us", "period_p99_us", "period_max_us", "wake_late_p50_us",
            "wake_late_p99_us", "compute_p99_us", "missed_ticks", "longest_miss_run"}
    assert keys <= set(s["loop"]) and s["loop"]["ticks"] + s["loop"]["missed_ticks"] == 200
    assert s["e_final"] < 0.01 and s["samples"] == s["loop"]["ticks"]
    assert s["compiled_loop"] is True  # Chapter 5 has a compiled kernel: the compiled loop


@pytest.mark.parametrize("after, duration", [(1500, 3), (300, 1)], ids=["mid-run", "at-start"])
def test_worker_on_the_omni_device_latches_a_device_error(fake_lib, tmp_path, after, duration):
    p = teletune("run", "ch5-robust", "--realtime", "--device", "omni", "--libhd", fake_lib, "--duration", str(duration),
                 "--miss-limit", "500", "--out", str(tmp_path), "--json", env={"FAKE_HD_ERROR_AFTER": str(after)})
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    # HD_COMM_ERROR is a scheduler error: the servo callback ended (HD_CALLBACK_DONE), the run goes on safe
    assert [f["fault"] for f in s["faults"]] == ["device:HD_COMM_ERROR (a scheduler error: the servo loop ended)"]
    assert s["loop"]["ticks"] + s["loop"]["missed_ticks"] == 1000 * duration


def _teleop_on_the_omni(fake_lib, out, wall=None, seconds=4.0):
    """ch7-teleop-offset with the master on the stand-in Omni (held by FAKE_HD_HAND) and
    optionally a wall given to the worker right after the start; the recorded rows."""
    from server.realtime import messages as msg
    from server.realtime.handle import WorkerHandle
    from server.realtime.recorder import Recorder
    from server.realtime.spec import WorkerConfig

    # the Omni's force limit off: it would clip the gravity compensation and the reflected force
    # together at 0.88 N (tested in tests/test_worker.py)
    h = WorkerHandle({"scenario": "ch7-teleop-offset", "duration": seconds, "device": "omni", "miss_run_limit": 100000,
                      "force_limit": False},
                     WorkerConfig(libhd=fake_lib))
    info = h.start()
    rec = Recorder(h.ring, info.columns, out).start()
    if wall is not None:
        h.send(msg.WallAdd(name="w", wall=wall))
    h.wait(seconds + 30)
    h.events()
    data = rec.finish(csv_name=None)
    fin = h.finished
    h.close()
    assert fin is not None and fin.reason == "duration" and not fin.faults, fin
    return data, info.columns


def test_a_wall_the_slave_presses_on_is_felt_on_the_omni(fake_lib, tmp_path, monkeypatch):
    """Chapter 7 with the master on the (stand-in) Omni, held by a hand (a 0.5 N m/rad spring at
    its first pose, FAKE_HD_HAND), and a wall across the slave's way to it. The slave stops on
    the wall, and the torque the Omni is sent carries the wall's force: at rest tau_L = 0
    (7.16), so the law's task forces on the two arms are equal and opposite (7.10), and the
    master is pushed with the force the wall puts on the slave (the hand holds it)."""
    from robots import get_robot

    monkeypatch.setenv("FAKE_HD_HAND", "0.5")
    omni = get_robot("omni")

    def col(rows, cols, name):
        return rows[:, [i for i, c in enumerate(cols) if c == name or c.startswith(name + ".")]]

    # 6 s: alone it is within 0.1 mm in 3 s, but a loaded run, whose Python Omni loop missed more
    # deadlines (it misses about a tenth of them even here, idle), was still at 19 mm at 4 s
    free, cols = _teleop_on_the_omni(fake_lib, tmp_path / "free", seconds=6.0)
    x = col(free, cols, "x")
    xm, xs = x[0, :3], x[0, 3:]
    d0 = np.linalg.norm(xs - xm)
    assert d0 > 0.02  # the slave starts away from the master (7.5 cm: the stand-in's start pose)
    assert col(free, cols, "xE_norm")[-1, 0] < 0.1 * d0, d0  # and without the wall it reaches it
    normal = (xs - xm) / d0  # free space on the slave's side, the wall half-way
    K = 200.0
    wall = {"type": "half_space", "point": list(xm + 0.5 * d0 * normal), "normal": list(normal),
            "stiffness": K, "damping": 2.0}
    # 8 s, and the quietest 0.2 s of the last 4 (the slave's largest speed in it): with the
    # deadlines the Omni's Python tick misses (about a tenth of them here, more under load) the
    # contact can bounce for a while before it settles (16 mm off the wall at 3.2 s in one run)
    walled, cols2 = _teleop_on_the_omni(fake_lib, tmp_path / "wall", wall, seconds=8.0)
    assert cols2 == cols
    xs_all = col(walled, cols, "x")[:, 3:]
    t_all = col(walled, cols, "t")[:, 0]
    speed = np.linalg.norm(np.diff(xs_all, axis=0), axis=1) / np.maximum(np.diff(t_all), 1e-9)  # [m/s]
    starts = range(len(speed) - 4000, len(speed) - 200 + 1, 50)
    s0 = min(starts, key=lambda i: speed[i : i + 200].max())
    # at rest there: under 5 mm/s, so the wall's damping (2 N s/m) adds under 0.01 N to a contact
    # force of about 0.09 N (1-2 mm/s is seen idle and under load: the held torques of missed ticks)
    assert speed[s0 : s0 + 200].max() < 5e-3, speed[s0 : s0 + 200].max()
    end = slice(s0 + 1, s0 + 201)  # the window's rows
    f = col(walled, cols, "f_env")[end].mean(axis=0)
    assert np.linalg.norm(f) > 0.02 and f @ normal > 0.9 * np.linalg.norm(f), (f, normal)  # the wall pushes the slave back
    depth = -(col(walled, cols, "x")[end, 3:].mean(axis=0) - np.array(wall["point"])) @ normal
    assert depth == pytest.approx(np.linalg.norm(f) / K, rel=0.1), (depth, f)  # in by what its stiffness implies
    tau_m = col(walled, cols, "tau")[end, :3].mean(axis=0)  # what the Omni was sent [N m]
    qm = col(walled, cols, "q")[end][-1, :3]
    # the master's task-space force from the law [N], its gravity compensation taken out (the
    # stand-in has no gravity: the hand holds that part)
    F_m = np.linalg.solve(omni.jacobian(qm).T, tau_m - omni.gravity(qm))
    assert np.linalg.norm(F_m - f) < 0.3 * np.linalg.norm(f), (F_m, f)  # 12 % seen
    # the scenario's modelled operator (sinusoidal forces) acts on a simulated master only: the
    # law is not told of a human torque the real device does not get (it was, before)
    assert np.all(col(walled, cols, "tau_op") == 0.0)


@pytest.mark.parametrize("servo", ["c", "python"])
def test_commands_reach_an_omni_worker_and_a_stop_zeroes_the_device_within_10_ms(fake_lib, tmp_path, monkeypatch,
                                                                                  servo):
    """The Omni's tick runs in Python (a few hundred us, longer than the loop's command budget:
    on a slower CPU no command was ever taken). A wall and gain changes sent to an Omni worker
    are applied within a few ticks, and a stop reaches the device within 10 ms: the stand-in's
    last frame that committed a non-zero torque (FAKE_HD_LOG) comes at most 10 ms after the
    request, and the device was last sent zero."""
    from server.realtime import messages as msg
    from server.realtime.handle import WorkerHandle
    from server.realtime.spec import WorkerConfig

    log = tmp_path / "hd.log"
    monkeypatch.setenv("FAKE_HD_LOG", str(log))
    monkeypatch.setenv("FAKE_HD_HAND", "0.5")
    monkeypatch.setenv("TELETUNE_HD_SERVO", servo)
    h = WorkerHandle({"scenario": "ch7-teleop-offset", "duration": 60, "device": "omni", "miss_run_limit": 100000,
                      "force_limit": False}, WorkerConfig(libhd=fake_lib))
    try:
        info = h.start()
        assert info.compiled_loop is False
        tick_col = h.layout.index("tick")

        def newest():
            row = h.reader(None).latest()
            return -1 if row is None else int(row[tick_col])

        _until(lambda: newest() > 200, timeout=30, what="200 ticks")
        seen: list = []

        def applied(seq):
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                seen.extend(h.events())
                for e in seen:
                    if isinstance(e, msg.Applied) and seq in e.seqs:
                        return e
                time.sleep(1e-3)
            raise AssertionError(f"command {seq} was not applied within 10 s: {seen}")

        wall = {"type": "half_space", "point": [0, 0, 0], "normal": [0, 0, 1], "stiffness": 200.0, "damping": 2.0}
        applied(h.send({"type": "gains", "values": {"Kp": 2.0}}))  # the queue's feeder thread starts with the first
        for cmd in (msg.WallAdd(name="w", wall=wall), {"type": "gains", "values": {"Kp": 3.0}}):
            seq = h.send(cmd)
            k = newest()
            # in effect soon after being queued (before the fix: never): a tick, and the queue's own
            # delivery, the parent's feeder thread and a pipe. That delivery is the parent's: 37-38
            # ticks were seen in a full suite run on this 2-core VM (the test process busy), a few
            # when idle, 102 in a clean-clone run with a busy process beside it; 300 ticks bound it
            # on a loaded host (a starved queue, the bug this tests, never applies it at all)
            assert applied(seq).tick - k <= 300
        t_ask = time.monotonic_ns()
        h.send({"type": "stop"})
        assert h.wait(10)
        seen.extend(h.events())
        fin = h.finished
        assert fin is not None and fin.reason == "stopped" and fin.stop_requested_ns >= t_ask, fin
    finally:
        h.close()
    first = log.read_text().splitlines()[0].split()
    committed, last_torque_ns = [float(v) for v in first[:3]], int(first[5])
    assert committed == [0.0, 0.0, 0.0] and last_torque_ns > 0
    late_ms = (last_torque_ns - fin.stop_requested_ns) * 1e-6
    print(f"the device's last non-zero torque frame came {late_ms:.2f} ms after the stop request")
    assert late_ms < 10.0


# -- calibration, frames, per-joint clamps, warm motors, priority, close (issue 16) -------------
def _hooks(fake_lib):
    raw = ctypes.CDLL(fake_lib)
    for name in ("fake_frames", "fake_in_frame", "fake_calibration_updates", "fake_disable_device_calls",
                 "fake_schedule_priority", "fake_enabled", "fake_active_callbacks", "fake_stale_unschedules"):
        getattr(raw, name).restype = ctypes.c_int
    raw.fake_last_style.restype = ctypes.c_uint
    return raw


def _triple(fn):
    buf = (ctypes.c_double * 3)()
    fn(buf)
    return list(buf)


def test_no_torque_goes_out_before_the_device_is_calibrated(fake_lib):
    """Needing manual input (the inkwell): the device stays without force output and is sent
    zero torque in every frame until it reports HD_CALIBRATION_OK; a device that stays so
    past the timeout is refused with the inkwell hint and everything undone. Needing an
    update: hdUpdateCalibration with the style the vendor's sample prefers (auto)."""
    import threading

    lib = hd.load(fake_lib)
    raw = _hooks(fake_lib)
    try:
        raw.fake_set_calibration(hd.HD_CALIBRATION_NEEDS_MANUAL_INPUT, hd.HD_CALIBRATION_INKWELL)
        with pytest.raises(hd.HDNotCalibrated, match=r"HD_CALIBRATION_NEEDS_MANUAL_INPUT.*put the stylus in the inkwell"):
            hd.HDDevice(lib, calibration_timeout=0.2)
        assert raw.fake_active_callbacks() == 0 and raw.fake_scheduler_running() == 0  # undone
        assert raw.fake_enabled(hd.HD_FORCE_OUTPUT) == 0
        # the user puts the stylus in the inkwell while the device waits
        raw.fake_reset_max()
        made: list = []
        th = threading.Thread(target=lambda: made.append(hd.HDDevice(lib, calibration_timeout=10.0)))
        th.start()
        f0 = raw.fake_frames()
        _until(lambda: raw.fake_frames() > f0 + 50, what="fifty frames while uncalibrated")
        assert not made and raw.fake_enabled(hd.HD_FORCE_OUTPUT) == 0
        assert _triple(raw.fake_max_joint_torque) == [0.0, 0.0, 0.0]
        raw.fake_set_calibration(hd.HD_CALIBRATION_OK, hd.HD_CALIBRATION_INKWELL)
        th.join(5)
        dev = made[0]
        try:
            assert dev.calibrated and raw.fake_enabled(hd.HD_FORCE_OUTPUT) == 1
            dev.set_torque(np.array([0.01, 0.0, 0.0]))
            _until(lambda: _triple(raw.fake_max_joint_torque)[0] == 10.0, what="the torque after calibration")
        finally:
            dev.close()
        raw.fake_set_calibration(hd.HD_CALIBRATION_NEEDS_UPDATE, hd.HD_CALIBRATION_INKWELL | hd.HD_CALIBRATION_AUTO)
        dev = hd.HDDevice(lib, calibration_timeout=5.0)
        dev.close()
        assert raw.fake_calibration_updates() == 1 and raw.fake_last_style() == hd.HD_CALIBRATION_AUTO
    finally:
        raw.fake_set_calibration(hd.HD_CALIBRATION_OK, hd.HD_CALIBRATION_INKWELL)


def test_an_exception_inside_the_frame_still_ends_it(fake_lib):
    """The Python callback (the fallback without gcc; the C callback has no exceptions and one
    path through its frame): a torque buffer that breaks inside the frame: the fault is
    latched, the frame ended (no HD_ILLEGAL_BEGIN on the next one), and once mended the next
    frames send torque."""
    lib = hd.load(fake_lib)
    raw = _hooks(fake_lib)
    dev = hd.HDDevice(lib, servo="python")
    good = dev._tbuf
    try:
        dev._tbuf = (ctypes.c_double * 1)()  # index 1 raises IndexError inside the frame
        _until(lambda: any(f.startswith("callback:") for f in dev.latched()), what="the latched callback fault")
        f0 = raw.fake_frames()
        _until(lambda: raw.fake_frames() > f0 + 20, what="twenty more frames")
        assert raw.fake_in_frame() == 0
        assert not any("HD_ILLEGAL_BEGIN" in f or "HD_ILLEGAL_END" in f for f in dev.latched()), dev.latched()
        dev._tbuf = good
        dev.clear_faults()
        dev.set_torque(np.array([0.0, 0.03, 0.0]))
        buf = (ctypes.c_double * 3)()
        _until(lambda: (raw.fake_last_torque(buf), list(buf))[1] == [0.0, 30.0, 0.0], what="torque after the mend")
        assert dev.latched() == []
    finally:
        dev.close()


@pytest.mark.parametrize("servo", ["c", "python"])
def test_joint_torques_are_clamped_per_joint_and_warm_motors_turn_forces_off(fake_lib, servo):
    """The binding clamps each joint to (200, 350, 200) mN m by default (configurable), at
    HD_MAX_SCHEDULER_PRIORITY; HD_WARM_MOTORS turns force output off and latches a named
    fault; hdDisableDevice is left out on close unless asked for."""
    lib = hd.load(fake_lib)
    raw = _hooks(fake_lib)
    buf = (ctypes.c_double * 3)()

    def sent():
        raw.fake_last_torque(buf)
        return list(buf)

    dev = hd.HDDevice(lib, servo=servo)
    calls = raw.fake_disable_device_calls()
    try:
        assert raw.fake_schedule_priority() == hd.HD_MAX_SCHEDULER_PRIORITY
        raw.fake_reset_max()
        dev.set_torque(np.array([1.0, -1.0, 0.1]))  # N m: 1000, -1000, 100 mN m asked
        _until(lambda: sent() == [200.0, -350.0, 100.0], what="the clamped torque")
        f0 = raw.fake_frames()
        _until(lambda: raw.fake_frames() > f0 + 20, what="twenty more frames")
        assert _triple(raw.fake_max_joint_torque) == [200.0, 350.0, 100.0]  # never above the limits
        raw.fake_push_error(hd.HD_WARM_MOTORS)
        _until(lambda: any("HD_WARM_MOTORS" in f for f in dev.latched()), what="the warm-motor fault")
        assert raw.fake_enabled(hd.HD_FORCE_OUTPUT) == 0
        _until(lambda: sent() == [0.0, 0.0, 0.0], what="zero torque")
    finally:
        dev.close()
    assert raw.fake_disable_device_calls() == calls  # left out by default (FireWire Omnis crash)
    dev = hd.HDDevice(lib, torque_limits_mNm=(50.0, 60.0, 70.0), disable_device=True, servo=servo)
    try:
        dev.set_torque(np.array([-1.0, 1.0, -1.0]))
        _until(lambda: sent() == [-50.0, 60.0, -70.0], what="the configured clamp")
    finally:
        dev.close()
    assert raw.fake_disable_device_calls() == calls + 1
    with pytest.raises(ValueError, match=r"torque_limits_mNm = .*three finite limits > 0"):
        hd.HDDevice(lib, torque_limits_mNm=(100.0, float("nan"), 100.0))


# -- the servo callback in C, scheduler errors, motor temperatures, two devices (issue 16) -------
def _hold_the_gil(seconds, hold_s=0.02):
    """A Python thread that holds the GIL for ``hold_s`` at a time (libc's usleep through
    ctypes.PyDLL, which does not release it), again and again for ``seconds``."""
    import threading

    libc = ctypes.PyDLL(None)

    def run():
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            libc.usleep(int(hold_s * 1e6))
            time.sleep(1e-4)  # let the others have the GIL for a moment

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def _periods_while(dev, busy, seconds=1.0):
    n0 = int(dev._s.nperiods)
    th = _hold_the_gil(seconds) if busy else None
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        time.sleep(0.01)
    if th is not None:
        th.join()
    new = int(dev._s.nperiods) - n0
    return dev.periods_us()[-new:] if new else np.zeros(0)


def test_a_python_thread_holding_the_gil_does_not_stall_the_c_servo_callback(fake_lib, monkeypatch):
    """With the stand-in's watchdog armed (a callback call longer than 5 ms turns forces off
    and pushes HD_FORCE_ERROR), a thread that holds the GIL 20 ms at a time for a second: the C
    callback's period p99 stays what it is without the thread, and the watchdog never trips.
    The Python callback, under the same thread, stalls for the GIL and trips it (so this test
    can tell the two apart)."""
    monkeypatch.setenv("FAKE_HD_WATCHDOG_MS", "5")  # read when the stand-in's scheduler starts
    lib = hd.load(fake_lib)
    raw = _hooks(fake_lib)
    raw.fake_watchdog_trips.restype = ctypes.c_int
    raw.fake_set_angles((ctypes.c_double * 3)(0.1, 0.2, 0.3))
    raw.fake_reset_watchdog()
    dev = hd.HDDevice(lib, servo="c")
    try:
        quiet = _periods_while(dev, busy=False)
        busy = _periods_while(dev, busy=True)
        trips = raw.fake_watchdog_trips()
        faults = dev.latched()
    finally:
        dev.close()
    p_quiet, p_busy = np.percentile(quiet, 99), np.percentile(busy, 99)
    print(f"C servo period p99: {p_quiet:.0f} us alone, {p_busy:.0f} us with a thread holding the GIL 20 ms at a time")
    assert len(quiet) > 500 and len(busy) > 500
    assert trips == 0 and faults == [], (trips, faults)
    # a callback that waited for the GIL would see periods of the thread's 20 ms holds (the
    # Python one below: p99 over 15 ms); the C callback's p99 stays under half of that. Not
    # relative to the quiet p99, nor a few ms: on a loaded 2-core host the busy thread also
    # takes a core from the servo thread (loaded clean-clone runs: 1279 us quiet and 2523 us
    # busy; 3463 us quiet and 4030 us busy; no watchdog trip in either)
    assert p_busy < 10_000, (p_quiet, p_busy)
    # the Python callback under the same load
    raw.fake_reset_watchdog()
    dev = hd.HDDevice(lib, servo="python")
    try:
        busy_py = _periods_while(dev, busy=True)
        trips_py = raw.fake_watchdog_trips()
        _until(lambda: any("HD_FORCE_ERROR" in f for f in dev.latched()), what="the watchdog's HD_FORCE_ERROR latched")
    finally:
        dev.close()
    print(f"Python servo period p99 with the same thread: {np.percentile(busy_py, 99):.0f} us, watchdog trips {trips_py}")
    assert trips_py > 0 and np.percentile(busy_py, 99) > 15000


def test_a_scheduler_error_ends_the_callback_and_temperatures_are_read_where_reported(fake_lib):
    """HD_COMM_ERROR (hduIsSchedulerError): the callback returns HD_CALLBACK_DONE, so the
    scheduler drops it, and the fault says the servo loop ended. HD_MOTOR_TEMPERATURE is read
    every 100 frames where the device reports it; a device without it (HD_INVALID_ENUM) is no
    fault, and the binding stops asking."""
    lib = hd.load(fake_lib)
    raw = _hooks(fake_lib)
    raw.fake_set_temperature((ctypes.c_double * 3)(0.31, 0.42, 0.53), 1)
    dev = hd.HDDevice(lib, servo="c")
    try:
        _until(lambda: dev.temperature() is not None, what="a temperature read")
        np.testing.assert_array_equal(dev.temperature(), [0.31, 0.42, 0.53])
        raw.fake_push_error(0x0302)
        _until(lambda: not dev.running, what="the callback ending")
        assert dev.latched() == ["HD_COMM_ERROR (a scheduler error: the servo loop ended)"]
        assert raw.fake_active_callbacks() == 0  # the stand-in's scheduler dropped it on HD_CALLBACK_DONE
        c = dev.callbacks
        time.sleep(0.02)
        assert dev.callbacks == c
    finally:
        stale = raw.fake_stale_unschedules()
        dev.close()
    assert raw.fake_stale_unschedules() == stale  # close does not unschedule what the scheduler already dropped
    raw.fake_set_temperature((ctypes.c_double * 3)(0.0, 0.0, 0.0), 0)
    try:
        dev = hd.HDDevice(lib, servo="c")
        try:
            _until(lambda: dev.callbacks > 250, what="250 callbacks")
            assert dev.temperature() is None and dev.latched() == [] and dev._s.read_temperature == 0
        finally:
            dev.close()
    finally:
        raw.fake_set_temperature((ctypes.c_double * 3)(0.2, 0.3, 0.4), 1)


def test_two_devices_by_name_on_one_scheduler_each_with_its_own_current_device(fake_lib):
    """HDDevices(["Left", "Right"]): two stand-in devices, one scheduler; each callback makes
    its device current before its frame (the stand-in refuses and counts a frame begun on
    another device), each gets its own torque and reports its own angles."""
    lib = hd.load(fake_lib)
    raw = _hooks(fake_lib)
    for name in ("fake_current_mismatches", "fake_device_index", "fake_dev_enabled", "fake_dev_frames"):
        getattr(raw, name).restype = ctypes.c_int
    raw.fake_device_index.argtypes = [ctypes.c_char_p]
    m0 = raw.fake_current_mismatches()
    devs = hd.HDDevices(lib, ["Left", "Right"], servo="c")
    try:
        left, right = raw.fake_device_index(b"Left"), raw.fake_device_index(b"Right")
        assert left >= 0 and right >= 0 and left != right
        raw.fake_dev_set_angles(left, (ctypes.c_double * 3)(0.1, 0.2, 0.3))
        raw.fake_dev_set_angles(right, (ctypes.c_double * 3)(-0.4, 0.5, 0.6))
        assert raw.fake_dev_enabled(left, hd.HD_FORCE_OUTPUT) == 1 and raw.fake_dev_enabled(right, hd.HD_FORCE_OUTPUT) == 1
        f0 = raw.fake_dev_frames(right)
        _until(lambda: raw.fake_dev_frames(right) > f0 + 5, what="frames on the second device")
        np.testing.assert_allclose(devs[0].state()[0], [0.1, 0.2, 0.3], atol=1e-12)
        np.testing.assert_allclose(devs[1].state()[0], [-0.4, 0.5, 0.6], atol=1e-12)
        devs[0].set_torque(np.array([0.01, 0.0, 0.0]))
        devs[1].set_torque(np.array([0.0, -0.02, 0.0]))
        buf = (ctypes.c_double * 3)()

        def sent(i):
            raw.fake_dev_last_torque(i, buf)
            return list(buf)

        _until(lambda: sent(left) == [10.0, 0.0, 0.0] and sent(right) == [0.0, -20.0, 0.0], what="each device's torque")
        assert raw.fake_current_mismatches() == m0 and devs[0].latched() == [] and devs[1].latched() == []
        assert raw.fake_scheduler_running() == 1 and raw.fake_active_callbacks() == 2
    finally:
        devs.close()
    assert raw.fake_scheduler_running() == 0 and raw.fake_active_callbacks() == 0
    assert raw.fake_dev_enabled(left, hd.HD_FORCE_OUTPUT) == 0 and raw.fake_dev_enabled(right, hd.HD_FORCE_OUTPUT) == 0
    assert sent(left) == [0.0, 0.0, 0.0] and sent(right) == [0.0, 0.0, 0.0]  # zero committed before the stop


# -- teletune omni check ----------------------------------------------------------------------
CHECK_ENV = {"FAKE_HD_WANDER": "0.3", "FAKE_HD_WANDER_S": "2.5", "FAKE_HD_POSITION_OFFSET": "12.5,-30,4"}


def test_omni_check_reports_the_offset_the_stand_in_was_built_with_and_the_torque_signs(fake_lib):
    """The stand-in reports HD_CURRENT_POSITION as (2.46) x 1000 plus (12.5, -30, 4) mm while a
    'hand' moves its joints: the check fits that offset (to 0.01 mm, no residual) with the
    angles as reported, and every joint moves with the sign of its test torque."""
    p = teletune("omni", "check", "--libhd", fake_lib, "--seconds", "2", "--torque", "2", "--yes", "--json", env=CHECK_ENV)
    assert p.returncode == 0, p.stdout + p.stderr
    found = json.loads(p.stdout)
    assert found["ok"] and found["calibrated"] and found["servo"] == "c", found
    assert found["best"] == "as reported" and found["theta1_sign"] == "as the model"
    assert found["offset_mm"] == pytest.approx([12.5, -30.0, 4.0], abs=0.01) and found["residual_mm"] < 0.01
    assert min(f["residual_mm"] for k, f in found["fits"].items() if k != "as reported") > 10.0  # the mappings differ
    assert [r["sign"] for r in found["torque_test"]] == ["positive"] * 3
    assert found["motor_temperature"] == pytest.approx([0.2, 0.3, 0.4]) and found["faults"] == []


def test_omni_check_finds_a_flipped_theta1_and_an_uncalibrated_device(fake_lib):
    p = teletune("omni", "check", "--libhd", fake_lib, "--seconds", "2", "--no-torque", env={**CHECK_ENV, "FAKE_HD_FLIP_Q0": "1"})
    assert p.returncode == 1, p.stdout + p.stderr
    assert "best: theta1 negated; theta1 looks flipped" in p.stdout and "PROBLEM: the reported position fits" in p.stdout
    assert "torque test: skipped" in p.stdout
    p = teletune("omni", "check", "--libhd", fake_lib, "--wait", "0.3", "--json", env={"FAKE_HD_CALIBRATION": "0x5002"})
    assert p.returncode == 1, p.stdout + p.stderr
    found = json.loads(p.stdout)
    assert found["calibrated"] is False and found["calibration"] == "HD_CALIBRATION_NEEDS_MANUAL_INPUT"
    assert "put the stylus in the inkwell" in found["problems"][0]
    p = teletune("omni", "check", "--libhd", fake_lib, "--torque", "500")
    assert p.returncode == 2 and "torque_mNm = 500.0: allowed 0 < torque <= 100 mN m" in p.stderr


def test_chapter_7_runs_on_two_stand_in_omnis_each_with_its_own_current_device(fake_lib, tmp_path, monkeypatch):
    """ch7-teleop-offset with ``device = "omni:Left,Right"``: master and slave on two stand-in
    devices on one scheduler, each held by a hand at its own start pose. The slave recorded is
    the Right device (its start angles), the law coordinates the two real arms (x_E shrinks),
    each device had its own frames with no frame on a device that was not current, and both
    were sent zero before the scheduler stopped once. A spec with walls around a real slave,
    or with two names for one arm, is refused naming why."""
    from server.realtime.handle import WorkerHandle
    from server.realtime.recorder import Recorder
    from server.realtime.spec import ExperimentSpec, WorkerConfig

    log = tmp_path / "hd.log"
    for k, v in {"FAKE_HD_HAND": "0.5", "FAKE_HD_LOG": str(log), "FAKE_HD_ANGLES_Left": "0.0,0.26,-0.37",
                 "FAKE_HD_ANGLES_Right": "0.2,0.5,-0.1"}.items():
        monkeypatch.setenv(k, v)
    spec = {"scenario": "ch7-teleop-offset", "duration": 3.0, "device": "omni:Left,Right", "miss_run_limit": 100000,
            "force_limit": False}
    h = WorkerHandle(spec, WorkerConfig(libhd=fake_lib))
    info = h.start()
    rec = Recorder(h.ring, info.columns, tmp_path).start()
    h.wait(40)
    h.events()
    data = rec.finish(csv_name=None)
    fin = h.finished
    h.close()
    assert fin is not None and fin.reason == "duration" and not fin.faults, fin
    cols = info.columns

    def col(name):
        return data[:, [i for i, c in enumerate(cols) if c == name or c.startswith(name + ".")]]

    q = col("q")
    np.testing.assert_allclose(q[0, :3], [0.0, 0.26, -0.37], atol=0.02)  # the Left device, held near its start
    np.testing.assert_allclose(q[0, 3:], [0.2, 0.5, -0.1], atol=0.02)  # the slave is the Right device
    xe = col("xE_norm")[:, 0]
    assert xe[-1] < 0.7 * xe[0], (xe[0], xe[-1])  # the law pulls the two real arms together against the hands
    assert np.all(col("f_env") == 0.0) and np.all(col("tau_op") == 0.0)  # no modelled world acts on real arms
    lines = log.read_text().splitlines()
    right = [ln.split() for ln in lines[1:] if ln.split()[0] in ("Left", "Right")]
    assert sorted(r[0] for r in right) == ["Left", "Right"], lines
    for r in right:
        committed, frames, mismatches = [float(v) for v in r[1:4]], int(r[5]), int(r[6])
        # frames: 3 s at the stand-in's nominal 1 kHz, fewer on a loaded host (its usleep overshoots)
        assert committed == [0.0, 0.0, 0.0] and frames > 1500 and mismatches == 0, r
    with pytest.raises(ValueError, match=r"walls around the slave act on a simulated slave"):
        ExperimentSpec(scenario="ch8-teleop-redundant-100hz", device="omni:Left,Right")
    with pytest.raises(ValueError, match=r"two devices are for a teleoperation scenario"):
        ExperimentSpec(scenario="ch5-robust", device="omni:Left,Right")
    with pytest.raises(ValueError, match=r"device = 'omni:Left,Left': the master and the slave must be two devices"):
        ExperimentSpec(scenario="ch7-teleop", device="omni:Left,Left")
    with pytest.raises(ValueError, match=r"allowed: 'sim', 'omni'"):
        ExperimentSpec(scenario="ch7-teleop", device="omni:../x")

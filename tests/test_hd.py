"""The libHD binding (server.hd) and the omni device, against a stand-in libHD built with gcc.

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

from server import hd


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

    code = "import server.hd, server.devices, server.worker; print(open('/proc/self/maps').read())"
    env = dict(os.environ, TELETUNE_LIBHD=fake_lib)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    assert fake_lib not in p.stdout
    code2 = "import server.hd as h; h.load(); print(open('/proc/self/maps').read())"
    p2 = subprocess.run([sys.executable, "-c", code2], capture_output=True, text=True, env=env)
    assert fake_lib in p2.stdout  # and load() does find it through the variable


def _until(cond, timeout=5.0, what="the condition"):
    """Poll ``cond`` until it holds (no fixed sleeps: the servo thread runs at its own pace)."""
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"{what} did not happen within {timeout} s")
        time.sleep(1e-3)


def test_device_round_trip_errors_and_unschedule(fake_lib, tmp_path, monkeypatch):
    log = tmp_path / "hd.log"
    monkeypatch.setenv("FAKE_HD_LOG", str(log))  # read by the stand-in when its scheduler stops
    lib = hd.load(fake_lib)
    raw = ctypes.CDLL(fake_lib)  # the same library: the test hooks
    raw.fake_active_callbacks.restype = ctypes.c_int
    raw.fake_frames.restype = ctypes.c_int
    dev = hd.HDDevice(lib)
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
        raw.fake_push_error(0x0302)
        raw.fake_push_error(0x1234)  # a code the binding does not know: named, no KeyError
        _until(lambda: len(dev.latched()) == 2, what="two latched errors")
        assert dev.latched() == ["HD_COMM_ERROR", "HD_UNKNOWN_0x1234"]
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


def test_worker_on_the_omni_device_latches_a_device_error(fake_lib, tmp_path):
    p = teletune("run", "ch5-robust", "--realtime", "--device", "omni", "--libhd", fake_lib, "--duration", "1", "--miss-limit", "500",
                 "--out", str(tmp_path), "--json", env={"FAKE_HD_ERROR_AFTER": "300"})
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert [f["fault"] for f in s["faults"]] == ["device:HD_COMM_ERROR"]
    assert s["loop"]["ticks"] + s["loop"]["missed_ticks"] == 1000


def _teleop_on_the_omni(fake_lib, out, wall=None, seconds=4.0):
    """ch7-teleop-offset with the master on the stand-in Omni (held by FAKE_HD_HAND) and
    optionally a wall given to the worker right after the start; the recorded rows."""
    from server import messages as msg
    from server.recorder import Recorder
    from server.spec import WorkerConfig
    from server.worker import WorkerHandle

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

    free, cols = _teleop_on_the_omni(fake_lib, tmp_path / "free")
    x = col(free, cols, "x")
    xm, xs = x[0, :3], x[0, 3:]
    d0 = np.linalg.norm(xs - xm)
    assert d0 > 0.02  # the slave starts away from the master (7.5 cm: the stand-in's start pose)
    assert col(free, cols, "xE_norm")[-1, 0] < 0.1 * d0, d0  # and without the wall it reaches it
    normal = (xs - xm) / d0  # free space on the slave's side, the wall half-way
    K = 200.0
    wall = {"type": "half_space", "point": list(xm + 0.5 * d0 * normal), "normal": list(normal),
            "stiffness": K, "damping": 2.0}
    walled, cols2 = _teleop_on_the_omni(fake_lib, tmp_path / "wall", wall)
    assert cols2 == cols
    end = slice(-200, None)  # the last 0.2 s, at rest
    f = col(walled, cols, "f_env")[end].mean(axis=0)
    assert np.linalg.norm(f) > 0.02 and f @ normal > 0.9 * np.linalg.norm(f), (f, normal)  # the wall pushes the slave back
    depth = -(col(walled, cols, "x")[end, 3:].mean(axis=0) - np.array(wall["point"])) @ normal
    assert depth == pytest.approx(np.linalg.norm(f) / K, rel=0.1), (depth, f)  # in by what its stiffness implies
    tau_m = col(walled, cols, "tau")[end, :3].mean(axis=0)  # what the Omni was sent [N m]
    qm = col(walled, cols, "q")[-1, :3]
    # the master's task-space force from the law [N], its gravity compensation taken out (the
    # stand-in has no gravity: the hand holds that part)
    F_m = np.linalg.solve(omni.jacobian(qm).T, tau_m - omni.gravity(qm))
    assert np.linalg.norm(F_m - f) < 0.3 * np.linalg.norm(f), (F_m, f)  # 12 % seen
    # the scenario's modelled operator (sinusoidal forces) acts on a simulated master only: the
    # law is not told of a human torque the real device does not get (it was, before)
    assert np.all(col(walled, cols, "tau_op") == 0.0)


# -- calibration, frames, per-joint clamps, warm motors, priority, close (issue 16) -------------
def _hooks(fake_lib):
    raw = ctypes.CDLL(fake_lib)
    for name in ("fake_frames", "fake_in_frame", "fake_calibration_updates", "fake_disable_device_calls",
                 "fake_schedule_priority", "fake_enabled", "fake_active_callbacks"):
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
    """A torque buffer that breaks inside the frame: the fault is latched, the frame ended
    (no HD_ILLEGAL_BEGIN on the next one), and once mended the next frames send torque."""
    lib = hd.load(fake_lib)
    raw = _hooks(fake_lib)
    dev = hd.HDDevice(lib)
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


def test_joint_torques_are_clamped_per_joint_and_warm_motors_turn_forces_off(fake_lib):
    """The binding clamps each joint to (200, 350, 200) mN m by default (configurable), at
    HD_MAX_SCHEDULER_PRIORITY; HD_WARM_MOTORS turns force output off and latches a named
    fault; hdDisableDevice is left out on close unless asked for."""
    lib = hd.load(fake_lib)
    raw = _hooks(fake_lib)
    buf = (ctypes.c_double * 3)()

    def sent():
        raw.fake_last_torque(buf)
        return list(buf)

    dev = hd.HDDevice(lib)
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
    dev = hd.HDDevice(lib, torque_limits_mNm=(50.0, 60.0, 70.0), disable_device=True)
    try:
        dev.set_torque(np.array([-1.0, 1.0, -1.0]))
        _until(lambda: sent() == [-50.0, 60.0, -70.0], what="the configured clamp")
    finally:
        dev.close()
    assert raw.fake_disable_device_calls() == calls + 1
    with pytest.raises(ValueError, match=r"torque_limits_mNm = .*three finite limits > 0"):
        hd.HDDevice(lib, torque_limits_mNm=(100.0, float("nan"), 100.0))

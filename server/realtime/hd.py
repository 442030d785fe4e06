"""The PHANToM Omni through libHD: :class:`HDDevice` (one device) and :class:`HDDevices` (several
on one scheduler, Chapter 7's two Omnis), on the binding of :mod:`server.realtime.hd_binding`
(whose names this module hands on: ``hd.load``, ``hd.HDError``, the constants...). What the
binding and the devices guarantee is listed in that module's docstring."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from .hd_binding import (  # noqa: F401  (handed on: server.realtime.hd is the devices' face)
    _D,
    _SERVO_SRC,
    CALIBRATION,
    CALLBACK,
    DONE_SCHEDULER_ERROR,
    DONE_STOPPED,
    ERRORS,
    HD_CALIBRATION_AUTO,
    HD_CALIBRATION_ENCODER_RESET,
    HD_CALIBRATION_INKWELL,
    HD_CALIBRATION_NEEDS_MANUAL_INPUT,
    HD_CALIBRATION_NEEDS_UPDATE,
    HD_CALIBRATION_OK,
    HD_CALIBRATION_STYLE,
    HD_CALLBACK_CONTINUE,
    HD_CALLBACK_DONE,
    HD_CURRENT_JOINT_ANGLES,
    HD_CURRENT_JOINT_TORQUE,
    HD_CURRENT_POSITION,
    HD_DEFAULT_SCHEDULER_PRIORITY,
    HD_FORCE_OUTPUT,
    HD_INVALID_ENUM,
    HD_INVALID_HANDLE,
    HD_MAX_FORCE_CLAMPING,
    HD_MAX_SCHEDULER_PRIORITY,
    HD_MOTOR_TEMPERATURE,
    HD_WARM_MOTORS,
    INKWELL_HINT,
    INSTALL_HINT,
    JOINT_TORQUE_LIMITS_MNM,
    NFAULT,
    NPERIOD,
    SCHEDULER_ERRORS,
    SERVO_FUNCTIONS,
    SIGNATURES,
    TEMPERATURE_EVERY,
    HDError,
    HDErrorInfo,
    HDNotCalibrated,
    HDServoUnavailable,
    HDUnavailable,
    ServoState,
    _address,
    _servo_lib,
    _servo_lock,
    calibration_style,
    error_name,
    load,
    servo_library,
)


class HDDevice:
    """One device: init, a servo callback in the HD scheduler, state in, torque out.

    The callback (HD's servo thread, ~1 kHz) reads the joint angles, differentiates them into
    rates (first-order filter, ``vel_cutoff_hz``), writes the latest torque command clamped to
    ``torque_limits_mNm`` per joint, and drains the error stack; a device error latches as a
    named fault and the torque is zeroed until :meth:`clear_faults`; a scheduler error also
    ends the callback. Until the device reports HD_CALIBRATION_OK (checked in every frame; an
    update is asked for where libHD says so) it sends zero torque, force output stays off, and
    the constructor waits at most ``calibration_timeout`` [s] before it raises
    :class:`HDNotCalibrated` (the steps done so far undone).

    ``servo``: ``"c"`` (the callback in C; :class:`HDServoUnavailable` without gcc),
    ``"python"``, or ``"auto"`` (C where it builds, else Python; :attr:`servo` says which and
    :attr:`servo_note` why); default ``$TELETUNE_HD_SERVO``, else auto. ``start=False``: initialise and schedule only (:class:`HDDevices`
    starts the scheduler once for all its devices).
    """

    def __init__(self, lib: ctypes.CDLL, name: str | None = None, vel_cutoff_hz: float = 50.0,
                 torque_limits_mNm: tuple[float, float, float] = JOINT_TORQUE_LIMITS_MNM,
                 calibration_timeout: float = 10.0, disable_device: bool = False, servo: str | None = None,
                 several: bool = False, start: bool = True):
        servo = servo or os.environ.get("TELETUNE_HD_SERVO") or "auto"
        if servo not in ("auto", "c", "python"):
            raise ValueError(f"servo = {servo!r}; allowed: auto, c, python")
        self.lib, self.name = lib, name
        self.limits_mNm = np.asarray(torque_limits_mNm, float)
        if self.limits_mNm.shape != (3,) or not np.all(np.isfinite(self.limits_mNm)) or np.any(self.limits_mNm <= 0):
            raise ValueError(f"torque_limits_mNm = {torque_limits_mNm!r}: give three finite limits > 0 [mN m]")
        self.servo, self.servo_note = "python", ""
        servo_lib = None
        if servo != "python":
            try:
                servo_lib = servo_library()
                self.servo = "c"
            except HDServoUnavailable as exc:
                if servo == "c":
                    raise
                self.servo_note = str(exc)
        self.handle = lib.hdInitDevice(name.encode() if name else None)
        if self.handle == HD_INVALID_HANDLE:
            info = lib.hdGetError()
            raise HDError(f"hdInitDevice({name or 'default'})", info.errorCode or 0x0300, info.internalErrorCode)
        self._check("hdInitDevice")
        self.disable_device, self.several = disable_device, several
        self._lock = threading.Lock()  # the writers of the command (and the fault list)
        self.faults: list[str] = []
        self._seen = 0  # fault codes of the struct already named in self.faults
        self._buf = (ctypes.c_double * 3)()
        self._pbuf = (ctypes.c_double * 3)()
        self._tbuf = (ctypes.c_double * 3)()
        self._last_state = (np.zeros(3), np.zeros(3))
        styles = ctypes.c_int(0)
        lib.hdGetIntegerv(HD_CALIBRATION_STYLE, ctypes.byref(styles))
        self._check("hdGetIntegerv(HD_CALIBRATION_STYLE)")
        self.calibration_style = calibration_style(styles.value)
        s = self._s = ServoState()
        for field, hd_name in SERVO_FUNCTIONS:
            setattr(s, field, _address(getattr(lib, hd_name)))
        s.handle, s.calibration_style, s.make_current_each, s.read_temperature = self.handle, self.calibration_style, int(several), 1
        s.limits_mNm[:] = self.limits_mNm.tolist()
        s.vel_wc = 2 * np.pi * vel_cutoff_hz
        for i in range(3):
            s.temperature[i] = float("nan")
        # kept: the scheduler holds only C pointers
        self._cb = ctypes.cast(servo_lib.teletune_servo, CALLBACK) if servo_lib is not None else CALLBACK(self._servo_py)
        self._sched: int | None = None
        try:
            self._current()
            lib.hdDisable(HD_FORCE_OUTPUT)  # off until calibrated, whatever an earlier user left on
            lib.hdEnable(HD_MAX_FORCE_CLAMPING)  # the device's own force clamp
            self._check("hdEnable(HD_MAX_FORCE_CLAMPING)")
            self._sched = lib.hdScheduleAsynchronous(self._cb, ctypes.cast(ctypes.byref(s), ctypes.c_void_p),
                                                     HD_MAX_SCHEDULER_PRIORITY)
            self._check("hdScheduleAsynchronous")
            if start:
                lib.hdStartScheduler()
                self._check("hdStartScheduler")
                self.wait_calibrated(calibration_timeout)
                self.enable_forces()
        except BaseException:
            self._undo(stop_scheduler=start)
            raise

    # -- set-up and clean-up --------------------------------------------------------------------
    def _current(self) -> None:
        if self.several:
            self.lib.hdMakeCurrentDevice(self.handle)

    def wait_calibrated(self, timeout: float) -> None:
        """Wait (at most ``timeout`` [s]) until the callback has seen HD_CALIBRATION_OK: the
        drivers' rule, no force before it."""
        t0 = time.monotonic()
        while not self._s.calibrated:
            if time.monotonic() - t0 > timeout:
                raise HDNotCalibrated(self._s.calibration, timeout)
            time.sleep(1e-3)

    def enable_forces(self) -> None:
        self._current()
        self.lib.hdEnable(HD_FORCE_OUTPUT)
        self._check("hdEnable(HD_FORCE_OUTPUT)")

    def _undo(self, stop_scheduler: bool = True) -> None:
        """Undo what the constructor did, in reverse (a failed enable, schedule or start)."""
        lib = self.lib
        if stop_scheduler:
            lib.hdStopScheduler()
        self._current()
        lib.hdDisable(HD_FORCE_OUTPUT)
        if self._sched:
            lib.hdUnschedule(self._sched)
        self._sched = None
        if self.disable_device:
            lib.hdDisableDevice(self.handle)
        while lib.hdGetError().errorCode != 0:  # what the failed steps left on the stack
            pass

    def _check(self, where: str) -> None:
        info = self.lib.hdGetError()
        if info.errorCode != 0:
            raise HDError(where, info.errorCode, info.internalErrorCode)

    # -- the Python servo callback (without gcc): the C callback's steps on the same struct ------
    def _servo_py(self, _data: Any) -> int:
        lib, s = self.lib, self._s
        try:
            if s.stop:
                s.done = DONE_STOPPED
                return HD_CALLBACK_DONE
            t = time.monotonic()
            if s.t_prev > 0:
                s.periods_us[s.nperiods % NPERIOD] = (t - s.t_prev) * 1e6
                s.nperiods += 1
            dt = t - s.t_prev if s.t_prev > 0 else 0.0
            s.t_prev = t
            self._current()
            lib.hdBeginFrame(self.handle)
            try:  # the frame ends in every path: an open frame fails every later one
                lib.hdGetDoublev(HD_CURRENT_JOINT_ANGLES, self._buf)
                lib.hdGetDoublev(HD_CURRENT_POSITION, self._pbuf)
                if not s.calibrated:
                    s.calibration = status = int(lib.hdCheckCalibration())
                    if status == HD_CALIBRATION_NEEDS_UPDATE:
                        lib.hdUpdateCalibration(self.calibration_style)
                        s.updates += 1
                    elif status == HD_CALIBRATION_OK:
                        s.calibrated = 1
                tau = np.zeros(3)
                if s.calibrated and not s.faulted:
                    with self._lock:
                        tau = np.clip(np.array(s.tau_mNm[:3]), -self.limits_mNm, self.limits_mNm)  # per joint
                for i in range(3):
                    self._tbuf[i] = float(tau[i])
                lib.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, self._tbuf)
            finally:
                lib.hdEndFrame(self.handle)
            q = list(self._buf[:3])
            s.state_seq += 1
            a = 1.0 - np.exp(-s.vel_wc * dt) if dt > 0 else 0.0
            for i in range(3):
                if dt > 0:
                    s.qd[i] += a * ((q[i] - s.q[i]) / dt - s.qd[i])
                s.q[i] = q[i]
                s.sent_mNm[i] = self._tbuf[i]
                s.position_mm[i] = self._pbuf[i]
            s.t = t
            s.state_seq += 1
            s.callbacks += 1
            ret = HD_CALLBACK_CONTINUE
            info = lib.hdGetError()
            while info.errorCode != 0:  # drain the error stack
                s.faults[s.nfaults % NFAULT] = info.errorCode
                s.nfaults += 1
                s.faulted = 1
                if info.errorCode == HD_WARM_MOTORS:  # as the vendor's ErrorHandling: forces off
                    lib.hdDisable(HD_FORCE_OUTPUT)
                if info.errorCode in SCHEDULER_ERRORS:
                    ret = HD_CALLBACK_DONE
                info = lib.hdGetError()
            if ret == HD_CALLBACK_DONE:
                s.done = DONE_SCHEDULER_ERROR
            return ret
        except Exception as exc:  # never let an exception cross into C
            with self._lock:
                self.faults.append(f"callback: {exc}")
            s.faulted = 1
            return HD_CALLBACK_CONTINUE

    # -- the worker's side -----------------------------------------------------------------------
    @property
    def callbacks(self) -> int:
        return int(self._s.callbacks)

    @property
    def calibrated(self) -> bool:
        return bool(self._s.calibrated)

    @property
    def calibration(self) -> int:
        return int(self._s.calibration)

    @property
    def updates(self) -> int:
        return int(self._s.updates)

    @property
    def running(self) -> bool:
        """The callback is still scheduled (not ended by a scheduler error or a close)."""
        return self._sched is not None and not self._s.done

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q [rad], qd [rad/s]) of the newest whole servo read (a seqlock read: never torn).
        It never waits for the servo thread: when that is in the middle of a write (it may
        have been preempted there by this realtime thread, which would then spin for ever),
        the previous whole read is returned, at most one servo period old."""
        got = self._seq_read("qd", tries=3)
        if got is not None:
            self._last_state = got
        return self._last_state[0].copy(), self._last_state[1].copy()

    def _seq_read(self, other: str, tries: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(q, the field ``other``) of one whole servo write, or None when ``tries`` reads all met
        a write in progress (the state seqlock's reader)."""
        s = self._s
        for _ in range(tries):
            a = s.state_seq
            if a % 2 == 0:
                q, v = np.array(s.q[:3]), np.array(getattr(s, other)[:3])
                if s.state_seq == a:
                    return q, v
        return None

    def reading(self) -> tuple[np.ndarray, np.ndarray]:
        """(q [rad], HD_CURRENT_POSITION [mm]) of one servo read (for ``teletune omni check``)."""
        got = self._seq_read("position_mm", tries=100)
        if got is None:
            raise RuntimeError("the servo thread did not finish a write within 100 tries")
        return got

    def sent(self) -> np.ndarray:
        """The torque the last frame committed [N m]."""
        return np.array(self._s.sent_mNm[:3]) * 1e-3

    def temperature(self) -> np.ndarray | None:
        """HD_MOTOR_TEMPERATURE as the device reports it (read every 100 frames), or None where
        the device has no such query (or none was read yet)."""
        t = np.array(self._s.temperature[:3])
        return None if np.all(np.isnan(t)) else t

    def periods_us(self) -> np.ndarray:
        """The last (up to 4096) periods of the servo callback [us], oldest first."""
        s = self._s
        n = int(s.nperiods)
        k = min(n, NPERIOD)
        ring = np.array(s.periods_us[:NPERIOD], dtype=float)
        idx = (np.arange(n - k, n) % NPERIOD) if k else np.zeros(0, int)
        return ring[idx]

    def set_torque(self, tau_Nm: np.ndarray) -> None:
        v = (np.asarray(tau_Nm, float) * 1000.0).tolist()
        s = self._s
        with self._lock:
            s.cmd_seq += 1  # odd: the callback keeps the previous command meanwhile
            s.tau_mNm[0], s.tau_mNm[1], s.tau_mNm[2] = v[0], v[1], v[2]
            s.cmd_seq += 1

    def latched(self) -> list[str]:
        s = self._s
        with self._lock:
            n = int(s.nfaults)
            for i in range(max(self._seen, n - NFAULT), n):
                code = int(s.faults[i % NFAULT])
                if code == HD_WARM_MOTORS:
                    name = "HD_WARM_MOTORS: the motors are too warm; force output turned off"
                elif code in SCHEDULER_ERRORS:
                    name = f"{error_name(code)} (a scheduler error: the servo loop ended)"
                else:
                    name = error_name(code)
                self.faults.append(name)
            self._seen = n
            return list(self.faults)

    def clear_faults(self) -> None:
        self.latched()
        with self._lock:
            self.faults.clear()
            self._s.faulted = 0

    def close(self, settle_s: float = 0.01) -> None:
        """Zero the torque and let the servo loop commit it, then stop the scheduler, unschedule
        the callback, turn force output off and release the device. A frame that began before the zero was set may
        still send the old torque, so close waits for two more frames (at most ``settle_s``):
        stopping the scheduler at once could leave the last non-zero torque as the device's
        final command."""
        if self._sched is None:
            return
        self.settle(settle_s)
        self.lib.hdStopScheduler()
        self.release()

    def settle(self, settle_s: float = 0.01) -> None:
        """Zero the torque and wait for two more frames to commit it (at most ``settle_s``)."""
        self.set_torque(np.zeros(3))
        c0, t_end = self.callbacks, time.monotonic() + settle_s
        while self.callbacks < c0 + 2 and time.monotonic() < t_end and self.running:
            time.sleep(2e-4)

    def release(self) -> None:
        """After the scheduler stopped: unschedule, force output off, the device released."""
        if self._sched is None:
            return
        if self._s.done != DONE_SCHEDULER_ERROR:  # a callback that ended itself is no longer scheduled
            self.lib.hdUnschedule(self._sched)
        self._current()
        self.lib.hdDisable(HD_FORCE_OUTPUT)
        if self.disable_device:  # off by default: it crashes FireWire models (sawSensablePhantom)
            self.lib.hdDisableDevice(self.handle)
        self._sched = None


class HDDevices:
    """Several devices on one scheduler (Chapter 7's two Omnis): each opened by name
    (``hdInitDevice("Left")``), each callback making its own device current before its frame,
    the scheduler started once for all, then every device's calibration awaited and its force
    output enabled. A failure undoes every step done so far. Options as :class:`HDDevice`."""

    def __init__(self, lib: ctypes.CDLL, names: Sequence[str | None], calibration_timeout: float = 10.0, **options: Any):
        if not names:
            raise ValueError("give at least one device name")
        self.lib = lib
        several = len(names) > 1
        self.devices: list[HDDevice] = []
        started = False
        try:
            for n in names:
                self.devices.append(HDDevice(lib, n, calibration_timeout=calibration_timeout, several=several,
                                             start=False, **options))
            lib.hdStartScheduler()
            started = True
            info = lib.hdGetError()
            if info.errorCode != 0:
                raise HDError("hdStartScheduler", info.errorCode, info.internalErrorCode)
            for d in self.devices:
                d.wait_calibrated(calibration_timeout)
            for d in self.devices:
                d.enable_forces()
        except BaseException:
            if started:
                lib.hdStopScheduler()
            for d in reversed(self.devices):
                d._undo(stop_scheduler=False)
            raise

    def __getitem__(self, i: int) -> HDDevice:
        return self.devices[i]

    def __len__(self) -> int:
        return len(self.devices)

    def close(self, settle_s: float = 0.01) -> None:
        """Every device's torque zeroed and committed, the scheduler stopped once, each released."""
        live = [d for d in self.devices if d._sched is not None]
        if not live:
            return
        for d in live:
            d.set_torque(np.zeros(3))
        for d in live:
            d.settle(settle_s)
        self.lib.hdStopScheduler()
        for d in live:
            d.release()

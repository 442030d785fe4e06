"""A thin ctypes binding of the OpenHaptics HD API (libHD) for the PHANToM Omni.

Written for this project rather than on ``pyopenhaptics``, whose problems the device layer
must not inherit (issue 5): this binding

* loads libHD lazily, on :func:`load` (never at import), from ``path``, ``$TELETUNE_LIBHD``
  or the system's library path, and says what to install when it is missing;
* declares every signature once (:data:`SIGNATURES`);
* checks the device handle against HD_INVALID_HANDLE (0xFFFFFFFF, not 0);
* names every error code, including ones it does not know (``HD_UNKNOWN_0x....``), instead
  of raising KeyError in the servo callback;
* keeps a reference to the scheduler callback and unschedules it on close;
* waits for the device's calibration before any torque goes out (the drivers' rule: the angles
  of an uncalibrated Omni cannot be trusted), updating it where libHD says it needs an update
  and telling the user to put the stylus in the inkwell where it needs that;
* ends every frame it begins, also when something inside the frame raises (an open frame
  would leave the torque uncommitted and make every later frame fail with HD_ILLEGAL_BEGIN);
* clamps each joint's torque itself (:data:`JOINT_TORQUE_LIMITS_MNM`, the vendor's
  CommandJointTorque sample's limits; nothing shows HD_MAX_FORCE_CLAMPING acting on joint
  torques), and turns force output off on HD_WARM_MOTORS, as the vendor's ErrorHandling does;
* schedules its callback at HD_MAX_SCHEDULER_PRIORITY, as every driver does, and undoes the
  steps done so far when enabling, scheduling or starting fails;
* leaves ``hdDisableDevice`` out on close unless asked (``disable_device=True``):
  sawSensablePhantom compiles it out because it crashes FireWire models, the original Omni.

Constants and prototypes: OpenHaptics 3.x ``hdDefines.h``, ``hdDevice.h``, ``hdScheduler.h``
(``../shared/omni-notes.md`` says where). Still to come (issue 16): a servo callback that does
not need the GIL, two devices, ``teletune omni check``.

Units: OpenHaptics gives joint angles in rad and takes joint torques in mN m; :class:`HDDevice`
converts to and from N m.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
from typing import Any

import numpy as np

HD_INVALID_HANDLE = 0xFFFFFFFF
HD_CALLBACK_DONE, HD_CALLBACK_CONTINUE = 0, 1
HD_CURRENT_JOINT_ANGLES = 0x2100
HD_CURRENT_JOINT_TORQUE = 0x2703
HD_FORCE_OUTPUT = 0x4000
HD_MAX_FORCE_CLAMPING = 0x4001
HD_DEFAULT_SCHEDULER_PRIORITY = 0x7FFF
HD_MAX_SCHEDULER_PRIORITY = 0xFFFF  # USHRT_MAX
HD_CALIBRATION_STYLE = 0x2555
HD_CALIBRATION_OK, HD_CALIBRATION_NEEDS_UPDATE, HD_CALIBRATION_NEEDS_MANUAL_INPUT = 0x5000, 0x5001, 0x5002
HD_CALIBRATION_ENCODER_RESET, HD_CALIBRATION_AUTO, HD_CALIBRATION_INKWELL = 1, 2, 4
HD_WARM_MOTORS = 0x0200
CALIBRATION = {HD_CALIBRATION_OK: "HD_CALIBRATION_OK", HD_CALIBRATION_NEEDS_UPDATE: "HD_CALIBRATION_NEEDS_UPDATE",
               HD_CALIBRATION_NEEDS_MANUAL_INPUT: "HD_CALIBRATION_NEEDS_MANUAL_INPUT"}
#: per-joint torque limits [mN m] the binding clamps to: the vendor's CommandJointTorque sample
JOINT_TORQUE_LIMITS_MNM = (200.0, 350.0, 200.0)
INKWELL_HINT = "put the stylus in the inkwell (the Omni calibrates there), then start again"

ERRORS = {
    0x0000: "HD_SUCCESS", 0x0100: "HD_INVALID_ENUM", 0x0101: "HD_INVALID_VALUE",
    0x0102: "HD_INVALID_OPERATION", 0x0103: "HD_INVALID_INPUT_TYPE", 0x0104: "HD_BAD_HANDLE",
    0x0200: "HD_WARM_MOTORS", 0x0201: "HD_EXCEEDED_MAX_FORCE", 0x0202: "HD_EXCEEDED_MAX_FORCE_IMPULSE",
    0x0203: "HD_EXCEEDED_MAX_VELOCITY", 0x0204: "HD_FORCE_ERROR", 0x0300: "HD_DEVICE_FAULT",
    0x0301: "HD_DEVICE_ALREADY_INITIATED", 0x0302: "HD_COMM_ERROR", 0x0303: "HD_COMM_CONFIG_ERROR",
    0x0304: "HD_TIMER_ERROR", 0x0400: "HD_ILLEGAL_BEGIN", 0x0401: "HD_ILLEGAL_END",
    0x0402: "HD_FRAME_ERROR", 0x0500: "HD_INVALID_PRIORITY", 0x0501: "HD_SCHEDULER_FULL",
    0x0600: "HD_INVALID_LICENSE",
}

INSTALL_HINT = (
    "the OpenHaptics HD library (libHD.so) was not found. Install the OpenHaptics toolkit and "
    "the device driver for the PHANToM Omni (3D Systems), or point TELETUNE_LIBHD (or "
    "--libhd) at libHD.so. The simulated devices (--device sim) need none of this."
)


def error_name(code: int) -> str:
    return ERRORS.get(int(code), f"HD_UNKNOWN_0x{int(code):04X}")


class HDUnavailable(RuntimeError):
    """libHD cannot be loaded; the message says what to install."""


class HDError(RuntimeError):
    """An HD API error, named (``code``, ``name``, ``internal``)."""

    def __init__(self, where: str, code: int, internal: int = 0):
        self.code, self.name, self.internal = int(code), error_name(code), int(internal)
        super().__init__(f"{where}: {self.name} (0x{self.code:04X}, internal {internal})")


class HDNotCalibrated(HDError):
    """The device did not report HD_CALIBRATION_OK in time; the message says what to do."""

    def __init__(self, status: int, waited_s: float):
        RuntimeError.__init__(self, f"the device is not calibrated ({CALIBRATION.get(status, hex(status))} after "
                              f"{waited_s:g} s): {INKWELL_HINT}")
        self.code, self.name, self.internal = int(status), CALIBRATION.get(status, hex(status)), 0


def calibration_style(supported: int) -> int:
    """The style to update with, as the vendor's Calibration sample chooses: auto over inkwell
    over encoder reset."""
    for style in (HD_CALIBRATION_AUTO, HD_CALIBRATION_INKWELL, HD_CALIBRATION_ENCODER_RESET):
        if supported & style:
            return style
    return HD_CALIBRATION_INKWELL


class HDErrorInfo(ctypes.Structure):
    _fields_ = [("errorCode", ctypes.c_uint), ("internalErrorCode", ctypes.c_int), ("hHD", ctypes.c_uint)]


CALLBACK = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p)
_D = ctypes.POINTER(ctypes.c_double)

#: name -> (restype, argtypes), declared once on load
SIGNATURES: dict[str, tuple[Any, list[Any]]] = {
    "hdInitDevice": (ctypes.c_uint, [ctypes.c_char_p]),
    "hdDisableDevice": (None, [ctypes.c_uint]),
    "hdMakeCurrentDevice": (None, [ctypes.c_uint]),
    "hdGetError": (HDErrorInfo, []),
    "hdGetErrorString": (ctypes.c_char_p, [ctypes.c_uint]),
    "hdEnable": (None, [ctypes.c_uint]),
    "hdDisable": (None, [ctypes.c_uint]),
    "hdStartScheduler": (None, []),
    "hdStopScheduler": (None, []),
    "hdScheduleAsynchronous": (ctypes.c_ulong, [CALLBACK, ctypes.c_void_p, ctypes.c_ushort]),
    "hdUnschedule": (None, [ctypes.c_ulong]),
    "hdBeginFrame": (None, [ctypes.c_uint]),
    "hdEndFrame": (None, [ctypes.c_uint]),
    "hdGetDoublev": (None, [ctypes.c_uint, _D]),
    "hdSetDoublev": (None, [ctypes.c_uint, _D]),
    "hdGetIntegerv": (None, [ctypes.c_uint, ctypes.POINTER(ctypes.c_int)]),
    "hdCheckCalibration": (ctypes.c_uint, []),
    "hdUpdateCalibration": (None, [ctypes.c_uint]),
}


def load(path: str | None = None) -> ctypes.CDLL:
    """Load libHD (lazily; see module docstring) and declare its signatures."""
    candidates = [p for p in (path, os.environ.get("TELETUNE_LIBHD")) if p]
    if not candidates:
        found = ctypes.util.find_library("HD")
        candidates = [found] if found else ["libHD.so"]
    errors = []
    for c in candidates:
        try:
            lib = ctypes.CDLL(c)
        except OSError as exc:
            errors.append(f"{c}: {exc}")
            continue
        missing = [name for name in SIGNATURES if not hasattr(lib, name)]
        if missing:
            raise HDUnavailable(f"{c} is not libHD: it lacks {', '.join(missing)}")
        for name, (res, args) in SIGNATURES.items():
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = res, args
        return lib
    raise HDUnavailable(f"{INSTALL_HINT} (tried: {'; '.join(errors)})")


class HDDevice:
    """One device: init, a servo callback in the HD scheduler, state in, torque out.

    The callback (HD's servo thread, ~1 kHz) reads the joint angles, differentiates them into
    rates (first-order filter, ``vel_cutoff_hz``), writes the latest torque command clamped to
    ``torque_limits_mNm`` per joint, and checks the error stack; a device error latches as a
    named fault and the torque is zeroed. Until the device reports HD_CALIBRATION_OK (checked
    in every frame; an update is asked for where libHD says so) it sends zero torque, force
    output stays off, and the constructor waits at most ``calibration_timeout`` [s] before it
    raises :class:`HDNotCalibrated` (the steps done so far undone).
    """

    def __init__(self, lib: ctypes.CDLL, name: str | None = None, vel_cutoff_hz: float = 50.0,
                 torque_limits_mNm: tuple[float, float, float] = JOINT_TORQUE_LIMITS_MNM,
                 calibration_timeout: float = 10.0, disable_device: bool = False):
        import time

        self.lib = lib
        self.limits_mNm = np.asarray(torque_limits_mNm, float)
        if self.limits_mNm.shape != (3,) or not np.all(np.isfinite(self.limits_mNm)) or np.any(self.limits_mNm <= 0):
            raise ValueError(f"torque_limits_mNm = {torque_limits_mNm!r}: give three finite limits > 0 [mN m]")
        self.handle = lib.hdInitDevice(name.encode() if name else None)
        if self.handle == HD_INVALID_HANDLE:
            info = lib.hdGetError()
            raise HDError(f"hdInitDevice({name or 'default'})", info.errorCode or 0x0300, info.internalErrorCode)
        self._check("hdInitDevice")
        self.disable_device = disable_device
        self._lock = threading.Lock()
        self._q = np.zeros(3)
        self._qd = np.zeros(3)
        self._tau_mNm = np.zeros(3)
        self._buf = (ctypes.c_double * 3)()
        self._tbuf = (ctypes.c_double * 3)()
        self._t_last: float | None = None
        self._wc = 2 * np.pi * vel_cutoff_hz
        self.faults: list[str] = []
        self.callbacks = 0
        styles = ctypes.c_int(0)
        lib.hdGetIntegerv(HD_CALIBRATION_STYLE, ctypes.byref(styles))
        self._check("hdGetIntegerv(HD_CALIBRATION_STYLE)")
        self.calibration_style = calibration_style(styles.value)
        self.calibration = 0  # the last hdCheckCalibration(), from the servo callback
        self.calibrated = False
        self.updates = 0  # hdUpdateCalibration calls
        self._cb = CALLBACK(self._servo)  # kept: the scheduler holds only a C pointer
        self._sched: int | None = None
        try:
            lib.hdDisable(HD_FORCE_OUTPUT)  # off until calibrated, whatever an earlier user left on
            lib.hdEnable(HD_MAX_FORCE_CLAMPING)  # the device's own force clamp
            self._check("hdEnable(HD_MAX_FORCE_CLAMPING)")
            self._sched = lib.hdScheduleAsynchronous(self._cb, None, HD_MAX_SCHEDULER_PRIORITY)
            self._check("hdScheduleAsynchronous")
            lib.hdStartScheduler()
            self._check("hdStartScheduler")
            t0 = time.monotonic()
            while not self.calibrated:  # the drivers' rule: no force before HD_CALIBRATION_OK
                if time.monotonic() - t0 > calibration_timeout:
                    raise HDNotCalibrated(self.calibration, calibration_timeout)
                time.sleep(1e-3)
            lib.hdEnable(HD_FORCE_OUTPUT)
            self._check("hdEnable(HD_FORCE_OUTPUT)")
        except BaseException:
            self._undo()
            raise

    def _undo(self) -> None:
        """Undo what the constructor did, in reverse (a failed enable, schedule or start)."""
        lib = self.lib
        lib.hdStopScheduler()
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

    def _servo(self, _data: Any) -> int:
        lib = self.lib
        import time

        try:
            lib.hdBeginFrame(self.handle)
            try:  # the frame ends in every path: an open frame fails every later one
                lib.hdGetDoublev(HD_CURRENT_JOINT_ANGLES, self._buf)
                if not self.calibrated:
                    self.calibration = status = int(lib.hdCheckCalibration())
                    if status == HD_CALIBRATION_NEEDS_UPDATE:
                        lib.hdUpdateCalibration(self.calibration_style)
                        self.updates += 1
                    elif status == HD_CALIBRATION_OK:
                        self.calibrated = True
                with self._lock:
                    tau = self._tau_mNm if (self.calibrated and not self.faults) else np.zeros(3)
                    tau = np.clip(tau, -self.limits_mNm, self.limits_mNm)  # per joint, in the binding
                for i in range(3):
                    self._tbuf[i] = float(tau[i])
                lib.hdSetDoublev(HD_CURRENT_JOINT_TORQUE, self._tbuf)
            finally:
                lib.hdEndFrame(self.handle)
            now = time.monotonic()
            q = np.array(self._buf[:3])
            with self._lock:
                if self._t_last is not None and now > self._t_last:
                    dt = now - self._t_last
                    raw = (q - self._q) / dt
                    a = 1.0 - np.exp(-self._wc * dt)
                    self._qd = self._qd + a * (raw - self._qd)
                self._q, self._t_last = q, now
            self.callbacks += 1
            info = lib.hdGetError()
            while info.errorCode != 0:  # drain the error stack; every code gets a name
                if info.errorCode == HD_WARM_MOTORS:  # as the vendor's ErrorHandling: forces off
                    lib.hdDisable(HD_FORCE_OUTPUT)
                    with self._lock:
                        self.faults.append("HD_WARM_MOTORS: the motors are too warm; force output turned off")
                else:
                    with self._lock:
                        self.faults.append(error_name(info.errorCode))
                info = lib.hdGetError()
        except Exception as exc:  # never let an exception cross into C
            with self._lock:
                self.faults.append(f"callback: {exc}")
        return HD_CALLBACK_CONTINUE

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return self._q.copy(), self._qd.copy()

    def set_torque(self, tau_Nm: np.ndarray) -> None:
        with self._lock:
            self._tau_mNm = np.asarray(tau_Nm, float) * 1000.0

    def latched(self) -> list[str]:
        with self._lock:
            return list(self.faults)

    def clear_faults(self) -> None:
        with self._lock:
            self.faults.clear()

    def close(self, settle_s: float = 0.01) -> None:
        """Zero the torque and let the servo loop commit it, then stop the scheduler, unschedule
        the callback, turn force output off and release the device. A frame that began before the zero was set may
        still send the old torque, so close waits for two more frames (at most ``settle_s``):
        stopping the scheduler at once could leave the last non-zero torque as the device's
        final command."""
        if self._sched is None:
            return
        import time

        self.set_torque(np.zeros(3))
        c0, t_end = self.callbacks, time.monotonic() + settle_s
        while self.callbacks < c0 + 2 and time.monotonic() < t_end:
            time.sleep(2e-4)
        self.lib.hdStopScheduler()
        self.lib.hdUnschedule(self._sched)
        self.lib.hdDisable(HD_FORCE_OUTPUT)
        if self.disable_device:  # off by default: it crashes FireWire models (sawSensablePhantom)
            self.lib.hdDisableDevice(self.handle)
        self._sched = None

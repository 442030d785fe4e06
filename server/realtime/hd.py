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
  sawSensablePhantom compiles it out because it crashes FireWire models, the original Omni;
* runs the servo callback in C (``server/realtime/hd_servo.c``, built with gcc on first use into
  teletune's cache directory): libHD's servo thread then never waits for Python's GIL, which a
  Python callback must take at every call (a stalled servo loop trips the device's watchdog).
  The callback and the worker share one struct (:class:`ServoState`), each direction a
  seqlock; the callback never waits for the worker. Without gcc the callback runs in Python
  (the same steps on the same struct) and the device says so (``servo == "python"``);
* ends the callback with HD_CALLBACK_DONE on a scheduler error (hduIsSchedulerError's codes),
  as the vendor's samples do, latching the error with that said;
* reads HD_MOTOR_TEMPERATURE every 100 frames where the device reports it;
* opens several devices on one scheduler (:class:`HDDevices`, Chapter 7's two Omnis): each by
  name, each callback making its device current before its frame, the scheduler started once.

Constants and prototypes: OpenHaptics 3.x ``hdDefines.h``, ``hdDevice.h``, ``hdScheduler.h``
(``docs/omni.md`` says where). Threads: the seqlock writers rely on x86-64's
store order for the Python side (each ctypes store is one machine store, in program order);
the C side uses acquire/release atomics.

Units: OpenHaptics gives joint angles in rad and takes joint torques in mN m; :class:`HDDevice`
converts to and from N m.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Sequence
from pathlib import Path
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
HD_INVALID_ENUM = 0x0100
HD_MOTOR_TEMPERATURE = 0x2605
HD_CURRENT_POSITION = 0x2050  # [mm], the device's frame
#: hduIsSchedulerError's codes: the servo loop cannot go on (the callback returns HD_CALLBACK_DONE)
SCHEDULER_ERRORS = (0x0302, 0x0303, 0x0304, 0x0500, 0x0501)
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


class HDServoUnavailable(RuntimeError):
    """The C servo callback could not be built (no gcc); the message says what to install."""


class ServoState(ctypes.Structure):
    """``teletune_servo_t`` of ``server/realtime/hd_servo.c``, field for field (its size is checked
    against the library's ``teletune_servo_size()``)."""

    _fields_ = [
        ("begin_frame", ctypes.c_void_p), ("end_frame", ctypes.c_void_p), ("make_current", ctypes.c_void_p),
        ("get_doublev", ctypes.c_void_p), ("set_doublev", ctypes.c_void_p), ("get_error", ctypes.c_void_p),
        ("check_calibration", ctypes.c_void_p), ("update_calibration", ctypes.c_void_p), ("disable", ctypes.c_void_p),
        ("handle", ctypes.c_uint32), ("calibration_style", ctypes.c_uint32), ("make_current_each", ctypes.c_int32),
        ("read_temperature", ctypes.c_int32), ("limits_mNm", ctypes.c_double * 3), ("vel_wc", ctypes.c_double),
        ("cmd_seq", ctypes.c_uint32), ("pad0", ctypes.c_uint32), ("tau_mNm", ctypes.c_double * 3),
        ("state_seq", ctypes.c_uint32), ("pad1", ctypes.c_uint32), ("q", ctypes.c_double * 3), ("qd", ctypes.c_double * 3),
        ("t", ctypes.c_double), ("sent_mNm", ctypes.c_double * 3), ("position_mm", ctypes.c_double * 3),
        ("temperature", ctypes.c_double * 3),
        ("callbacks", ctypes.c_int64), ("calibrated", ctypes.c_int32), ("calibration", ctypes.c_uint32),
        ("updates", ctypes.c_int32), ("faulted", ctypes.c_int32), ("stop", ctypes.c_int32), ("done", ctypes.c_int32),
        ("nfaults", ctypes.c_uint32), ("faults", ctypes.c_uint32 * 16), ("nperiods", ctypes.c_uint32),
        ("periods_us", ctypes.c_float * 4096), ("t_prev", ctypes.c_double), ("last_mNm", ctypes.c_double * 3),
    ]


NFAULT, NPERIOD, TEMPERATURE_EVERY = 16, 4096, 100
#: ServoState.done (hd_servo.c): the callback ended itself on a stop / on a scheduler error
DONE_STOPPED, DONE_SCHEDULER_ERROR = 1, 2
#: ServoState's function fields and the libHD functions whose addresses they hold
SERVO_FUNCTIONS = (("begin_frame", "hdBeginFrame"), ("end_frame", "hdEndFrame"), ("make_current", "hdMakeCurrentDevice"),
                   ("get_doublev", "hdGetDoublev"), ("set_doublev", "hdSetDoublev"), ("get_error", "hdGetError"),
                   ("check_calibration", "hdCheckCalibration"), ("update_calibration", "hdUpdateCalibration"),
                   ("disable", "hdDisable"))
_SERVO_SRC = Path(__file__).with_name("hd_servo.c")
_servo_lock = threading.Lock()
_servo_lib: ctypes.CDLL | None = None


def servo_library(cache_dir: str | os.PathLike[str] | None = None) -> ctypes.CDLL:
    """``server/realtime/hd_servo.c`` built (once per source version) with gcc into the cache directory
    (``$TELETUNE_CACHE_DIR`` or ``~/.cache/teletune``) and loaded; :class:`HDServoUnavailable`
    names what to install when gcc is missing or the build fails."""
    global _servo_lib
    with _servo_lock:
        if _servo_lib is not None and cache_dir is None:
            return _servo_lib
        src = _SERVO_SRC.read_bytes()
        base = Path(cache_dir or os.environ.get("TELETUNE_CACHE_DIR")
                    or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "teletune")
        so = base / f"hd-servo-{hashlib.sha1(src).hexdigest()[:16]}.so"
        if not so.exists():
            gcc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
            if gcc is None:
                raise HDServoUnavailable("gcc (or $CC) is needed to build the Omni's servo callback in C "
                                         "(Debian: apt-get install gcc); without it the callback runs in Python and "
                                         "waits for the interpreter whenever the worker's Python code holds it")
            base.mkdir(parents=True, exist_ok=True)
            tmp = so.with_suffix(f".{os.getpid()}.tmp")
            p = subprocess.run([gcc, "-shared", "-fPIC", "-O2", "-Wall", "-o", str(tmp), str(_SERVO_SRC), "-lm"],
                               capture_output=True, text=True)
            if p.returncode != 0:
                raise HDServoUnavailable(f"building {_SERVO_SRC.name} failed: {p.stderr.strip()[-500:]}")
            os.replace(tmp, so)  # atomic: a concurrent build finds a whole library or none
        lib = ctypes.CDLL(str(so))
        lib.teletune_servo_size.restype = ctypes.c_ulong
        if lib.teletune_servo_size() != ctypes.sizeof(ServoState):
            raise HDServoUnavailable(f"{so.name}: its struct is {lib.teletune_servo_size()} bytes, the binding's "
                                     f"{ctypes.sizeof(ServoState)}")
        if cache_dir is None:
            _servo_lib = lib
        return lib


def _address(fn: Any) -> int:
    return ctypes.cast(fn, ctypes.c_void_p).value or 0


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

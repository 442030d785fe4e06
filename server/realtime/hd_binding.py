"""A thin ctypes binding of the OpenHaptics HD API (libHD) for the PHANToM Omni: the library,
its constants, signatures and errors, and the C servo callback (:mod:`server.realtime.hd` holds
the devices, :class:`~server.realtime.hd.HDDevice` and :class:`~server.realtime.hd.HDDevices`).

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
from pathlib import Path
from typing import Any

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


__all__ = ["CALIBRATION", "CALLBACK", "DONE_SCHEDULER_ERROR", "DONE_STOPPED", "ERRORS", "HD_CALIBRATION_AUTO", "HD_CALIBRATION_ENCODER_RESET", "HD_CALIBRATION_INKWELL", "HD_CALIBRATION_NEEDS_MANUAL_INPUT", "HD_CALIBRATION_NEEDS_UPDATE", "HD_CALIBRATION_OK", "HD_CALIBRATION_STYLE", "HD_CALLBACK_CONTINUE", "HD_CALLBACK_DONE", "HD_CURRENT_JOINT_ANGLES", "HD_CURRENT_JOINT_TORQUE", "HD_CURRENT_POSITION", "HD_DEFAULT_SCHEDULER_PRIORITY", "HD_FORCE_OUTPUT", "HD_INVALID_ENUM", "HD_INVALID_HANDLE", "HD_MAX_FORCE_CLAMPING", "HD_MAX_SCHEDULER_PRIORITY", "HD_MOTOR_TEMPERATURE", "HD_WARM_MOTORS", "INKWELL_HINT", "INSTALL_HINT", "JOINT_TORQUE_LIMITS_MNM", "NFAULT", "NPERIOD", "SCHEDULER_ERRORS", "SERVO_FUNCTIONS", "SIGNATURES", "TEMPERATURE_EVERY", "_D", "_SERVO_SRC", "HDError", "HDErrorInfo", "HDNotCalibrated", "HDServoUnavailable", "HDUnavailable", "ServoState", "_address", "_servo_lib", "_servo_lock", "calibration_style", "error_name", "load", "servo_library"]

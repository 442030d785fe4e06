"""``teletune omni check``: the self-test a user runs with the Omni attached (issue 16).

What it does, in order:

1. Opens the device through libHD (:class:`server.realtime.hd.HDDevice`: calibration awaited, the
   servo callback in C where gcc is) and reports the calibration state; an uncalibrated
   device is reported with the inkwell hint and nothing else is done.
2. Reads the joint angles and HD_CURRENT_POSITION [mm] (the device's frame) at 100 Hz for
   ``seconds`` while the user moves the stylus through its workspace.
3. Compares the model's forward kinematics (2.46), x 1000, with the reported position: for
   the angles as reported, and for the mappings a driver could get wrong (theta_1 negated,
   theta_3 relative to theta_2 either way, and theta_1 negated with each). Each fit is a
   constant offset (the frames' origins differ) and the residual (rms after the offset, mm).
   The best fit names the mapping; "as reported" with a residual of a few mm is what a right
   model and a right binding give.
4. With the user's confirmation (``yes=True`` skips the question, for scripts), applies a
   small torque to each joint in turn, ramped up and down over ``pulse_s`` and clamped by the
   binding, and reports the sign of the joint's motion: a positive torque should move the
   joint positively.

Approximations: the torque test has no gravity compensation (it measures the motion the
pulse adds, against the arm's drift before it; hold the stylus lightly, or rest the arm in
the middle of its workspace); the fit assumes the device frame differs from (2.46)'s only by
a translation, which is what the OpenHaptics frame and the thesis's model suggest (inferred,
not measured: docs/omni.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

#: the joint-angle mappings tried: name -> q_model(q_reported)
MAPPINGS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "as reported": lambda q: q,
    "theta1 negated": lambda q: q * np.array([-1.0, 1.0, 1.0]),
    "theta3 relative (theta3 = q3 + q2)": lambda q: q + np.array([0.0, 0.0, q[1]]),
    "theta3 relative (theta3 = q3 - q2)": lambda q: q - np.array([0.0, 0.0, q[1]]),
    "theta1 negated, theta3 = q3 + q2": lambda q: np.array([-q[0], q[1], q[2] + q[1]]),
    "theta1 negated, theta3 = q3 - q2": lambda q: np.array([-q[0], q[1], q[2] - q[1]]),
}
GOOD_RESIDUAL_MM = 3.0  # what a right mapping leaves (the model's link lengths, the encoders)
MIN_RANGE_RAD = 0.1  # each joint must move at least this much for the fit to tell mappings apart


def fit(qs: np.ndarray, ps: np.ndarray) -> dict[str, dict[str, Any]]:
    """Per mapping: the constant offset [mm] and the rms residual [mm] of the reported
    positions ``ps`` (N, 3) [mm] against 1000 fk(mapping(q)) for the angles ``qs`` (N, 3)."""
    from robots import get_robot

    omni = get_robot("omni")
    out = {}
    for name, mp in MAPPINGS.items():
        x = np.array([1e3 * omni.fk(mp(q)) for q in qs])
        d = ps - x
        off = d.mean(axis=0)
        res = float(np.sqrt(np.mean(np.sum((d - off) ** 2, axis=1))))
        out[name] = {"offset_mm": [round(float(v), 3) for v in off], "residual_mm": round(res, 3)}
    return out


def check(libhd: str | None = None, device: str | None = None, seconds: float = 5.0, torque_mNm: float = 25.0,
          pulse_s: float = 0.5, yes: bool = False, confirm: Callable[[str], bool] | None = None,
          say: Callable[[str], None] = print, calibration_timeout: float = 10.0, settle_s: float = 1.0) -> dict[str, Any]:
    """Run the check (see the module docstring); returns the findings (``ok``: everything as
    expected). ``confirm(question)`` asks before the torque test unless ``yes``; ``say``
    prints progress."""
    from server.realtime import hd
    if not (np.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds = {seconds!r}: give a duration > 0 [s]")
    if not (np.isfinite(torque_mNm) and 0 < torque_mNm <= 100):
        raise ValueError(f"torque_mNm = {torque_mNm!r}: allowed 0 < torque <= 100 mN m")
    lib = hd.load(libhd)
    found: dict[str, Any] = {"device": device or "default"}
    try:
        dev = hd.HDDevice(lib, device, calibration_timeout=calibration_timeout)
    except hd.HDNotCalibrated as exc:
        found.update(calibration=exc.name, calibrated=False, ok=False, problems=[str(exc)])
        return found
    try:
        found.update(calibration=hd.CALIBRATION.get(dev.calibration, hex(dev.calibration)), calibrated=True,
                     servo=dev.servo, servo_note=dev.servo_note or None)
        say(f"calibrated ({found['calibration']}); servo callback in {dev.servo}. Move the stylus through its "
            f"workspace for {seconds:g} s ...")
        qs, ps = [], []
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            q, p = dev.reading()
            qs.append(q)
            ps.append(p)
            time.sleep(0.01)
        qa, pa = np.array(qs), np.array(ps)
        rng = (qa.max(axis=0) - qa.min(axis=0)) if len(qa) else np.zeros(3)
        fits = fit(qa, pa)
        best = min(fits, key=lambda k: fits[k]["residual_mm"])
        problems = []
        moved = bool(np.all(rng >= MIN_RANGE_RAD))
        if not moved:
            problems.append(f"the joints moved {np.round(rng, 3).tolist()} rad: move each by at least {MIN_RANGE_RAD} rad "
                            "for the fit to tell the mappings apart")
        if best != "as reported":
            problems.append(f"the reported position fits the model best with {best!r}: the binding's joint angles "
                            "do not match (2.46) as they come")
        if fits[best]["residual_mm"] > GOOD_RESIDUAL_MM:
            problems.append(f"even the best fit leaves {fits[best]['residual_mm']} mm: the model (link lengths, "
                            "frame) does not match this device")
        found.update(samples=len(qa), joint_range_rad=[round(float(v), 4) for v in rng], fits=fits, best=best,
                     offset_mm=fits[best]["offset_mm"], residual_mm=fits[best]["residual_mm"],
                     theta1_sign="looks flipped" if "theta1 negated" in best else "as the model",
                     theta3=("looks relative to theta2" if "theta3" in best else "absolute, as the model"))
        say(f"fit: {best}, offset {fits[best]['offset_mm']} mm, residual {fits[best]['residual_mm']} mm")
        question = (f"apply a test torque of {torque_mNm:g} mN m, ramped over {pulse_s:g} s, to each joint in turn? "
                    "Hold the stylus lightly. [y/N] ")
        if yes or (confirm is not None and confirm(question)):
            say("let go of the stylus (or hold it still and lightly) ...")
            time.sleep(settle_s)
            found["torque_test"] = [_pulse(dev, j, torque_mNm, pulse_s) for j in range(3)]
            for r in found["torque_test"]:
                say(f"joint {r['joint']}: +{torque_mNm:g} mN m moved it {r['dq_rad']:+.4f} rad ({r['sign']})")
                if r["sign"] == "negative":
                    problems.append(f"a positive torque on joint {r['joint']} moved it negatively: its torque sign is "
                                    "flipped against its angle")
        else:
            found["torque_test"] = "skipped"
        t = dev.temperature()
        found["motor_temperature"] = None if t is None else [round(float(v), 4) for v in t]
        found["faults"] = dev.latched()
        if found["faults"]:
            problems.append(f"device faults: {', '.join(found['faults'])}")
        found["problems"] = problems
        found["ok"] = not problems
    finally:
        dev.close()
    return found


def _pulse(dev: Any, joint: int, torque_mNm: float, pulse_s: float) -> dict[str, Any]:
    """A triangular torque pulse (0 -> torque -> 0 over ``pulse_s``) on one joint; the joint's
    motion over the pulse minus its drift over as long before it [rad]."""
    def hold(seconds: float, profile: Callable[[float], float] | None = None) -> np.ndarray:
        t0 = time.monotonic()
        q0 = dev.state()[0]
        while (t := time.monotonic() - t0) < seconds:
            if profile is not None:
                tau = np.zeros(3)
                tau[joint] = 1e-3 * profile(t)  # [N m]
                dev.set_torque(tau)
            time.sleep(1e-3)
        dev.set_torque(np.zeros(3))
        return dev.state()[0] - q0

    drift = hold(pulse_s)
    moved = hold(pulse_s, lambda t: torque_mNm * (1.0 - abs(2.0 * t / pulse_s - 1.0)))
    time.sleep(0.2)
    dq = float(moved[joint] - drift[joint])
    sign = "no clear motion" if abs(dq) < 2e-3 else ("positive" if dq > 0 else "negative")
    return {"joint": joint + 1, "torque_mNm": torque_mNm, "dq_rad": round(dq, 5), "sign": sign}


def report(found: dict[str, Any]) -> str:
    """The findings as text."""
    lines = [f"device: {found['device']}, calibration: {found.get('calibration')}"]
    if not found.get("calibrated"):
        return "\n".join(lines + found.get("problems", []))
    lines.append(f"servo callback: {found['servo']}" + (f" ({found['servo_note']})" if found.get("servo_note") else ""))
    lines.append(f"{found['samples']} readings; joint ranges {found['joint_range_rad']} rad")
    for name, f in found["fits"].items():
        lines.append(f"  {name:<36} residual {f['residual_mm']:8.3f} mm, offset {f['offset_mm']} mm")
    lines.append(f"best: {found['best']}; theta1 {found['theta1_sign']}, theta3 {found['theta3']}")
    if isinstance(found["torque_test"], list):
        for r in found["torque_test"]:
            lines.append(f"torque test, joint {r['joint']}: {r['dq_rad']:+.4f} rad ({r['sign']})")
    else:
        lines.append("torque test: skipped")
    lines.append(f"motor temperature: {found['motor_temperature']}")
    lines += [f"PROBLEM: {p}" for p in found["problems"]] or ["everything as expected"]
    return "\n".join(lines)


__all__ = ["MAPPINGS", "check", "fit", "report"]

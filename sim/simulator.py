"""The closed-loop simulator: a plant and a law integrated together.

Two modes:

* ``continuous``: the law is evaluated at every solver stage and its internal state z is
  integrated with the plant, state y = [q, qd, z]. This is how the thesis ran its simulations
  (Simulink, fixed-step ODE3 at 1 ms, controller inside the model).
* ``sampled``: the law runs at its own rate 1/T with zero-order hold on the torque; the plant is
  integrated between samples with steps of ``dt`` (T/dt must be an integer). The law's state is
  advanced once per sample, ``z_{k+1} = z_k + T zdot_k`` (forward Euler), as in the realtime
  loop.

Options (:class:`SimOptions`): integration method, torque saturation at the robot's limits,
hard stops, encoder quantisation and seeded measurement noise. Measurement noise is drawn once
per step (continuous) or per sample (sampled) and held; quantisation rounds the measured angle
to the encoder resolution. Velocity is measured directly (plus noise).

Bad input fails early with an error that names the field, the value and what is allowed: an
initial state outside the joint limits (:class:`robots.JointLimitError`), a step that does not
divide the duration, a NaN or inf torque or state (:class:`SimulationError`, naming the time and
the joint, and carrying the samples recorded up to then so nothing is lost).
"""

from __future__ import annotations

import dataclasses
import time as _time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from controllers import Law
from robots import Robot, ShapeError
from robots.base import Vector

from . import plant_kernels as _plant
from .errors import SetupError
from .integrators import TABLEAUX, check_method, rk_step
from .plant import HardStops, Plant
from .result import SimResult

Array = np.ndarray
Reference = Callable[[float], Array]
ExternalTorque = Callable[[float, Array, Array], Array | float]


class SimulationError(RuntimeError):
    """A run that had to stop: names the time, the joint and what went wrong.

    ``result`` holds every sample recorded before the failure.
    """

    def __init__(self, message: str, t: float, joint: str | None = None, result: SimResult | None = None):
        self.t, self.joint, self.result = t, joint, result
        super().__init__(message)


@dataclasses.dataclass(frozen=True)
class SimOptions:
    """Simulation options (SI units).

    method: "ode3" (Bogacki-Shampine, as the thesis) or "rk4".
    saturate: clip the law's torque to +-tau_max (default: the robot's limits).
    stops: joint hard stops as stiff spring-dampers.
    quantization: encoder resolution [rad], a number or one per joint (None: exact angles).
    noise_q, noise_qd: standard deviation of Gaussian measurement noise [rad], [rad/s].
    seed: seed of the noise generator; the same seed reproduces the run exactly.
    record_every: keep one sample in this many steps (continuous) or samples (sampled).
    """

    method: str = "ode3"
    saturate: bool = False
    tau_max: float | Sequence[float] | None = None
    stops: HardStops = dataclasses.field(default_factory=HardStops)
    quantization: float | Sequence[float] | None = None
    noise_q: float = 0.0
    noise_qd: float = 0.0
    seed: int = 0
    record_every: int = 1

    def __post_init__(self) -> None:
        check_method(self.method)
        for name in ("noise_q", "noise_qd"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise SetupError(f"{name} must be finite and >= 0, got {v!r}")
        if not isinstance(self.record_every, int) or self.record_every < 1:
            raise SetupError(f"record_every must be an integer >= 1, got {self.record_every!r}")


def steps_for(duration: float, step: float, what: str = "dt", of: str = "duration") -> int:
    """Number of steps of size ``step`` in ``duration``; an error unless it divides exactly."""
    for name, v in ((of, duration), (what, step)):
        if not isinstance(v, int | float) or not np.isfinite(v) or v <= 0:
            raise SetupError(f"{name} must be a finite number > 0, got {v!r}")
    k = round(duration / step)
    if k < 1 or abs(k * step - duration) > 1e-9 * max(1.0, duration):
        raise SetupError(
            f"{what} = {step!r} s does not divide {of} = {duration!r} s "
            f"({duration / step:.6g} steps); choose a {what} that divides it exactly"
        )
    return k


def memory_limit() -> int:
    """The bytes a run's recording may take: half of this machine's memory (4 GiB if unknown)."""
    import os

    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")) // 2
    except (ValueError, OSError, AttributeError):
        return 4 << 30


def check_recording(samples: int, width: int, what: str) -> None:
    """Refuse up front a run whose recording (samples x width float64) would not fit in memory,
    naming the estimate and the way out, rather than fail with a MemoryError part way."""
    need = 8 * samples * max(width, 1)
    if need > memory_limit():
        raise SetupError(
            f"{what}: the run would record {samples:.3g} samples ({need / 2**30:.3g} GiB, more than the "
            f"{memory_limit() / 2**30:.3g} GiB allowed); shorten the duration, or keep fewer samples "
            f"(options.record_every)"
        )


class _Measurement:
    """Encoder quantisation and seeded Gaussian noise on the measured state."""

    def __init__(self, n: int, opts: SimOptions):
        self.rng = np.random.default_rng(opts.seed)
        q = opts.quantization
        self.quant = None if q is None else np.broadcast_to(np.asarray(q, float), (n,)).copy()
        if self.quant is not None and (np.any(~np.isfinite(self.quant)) or np.any(self.quant <= 0)):
            raise SetupError(f"quantization must be > 0 [rad], got {q!r}")
        self.sq, self.sqd, self.n = opts.noise_q, opts.noise_qd, n
        self.dq = np.zeros(n)
        self.dqd = np.zeros(n)

    def draw(self) -> None:
        if self.sq > 0:
            self.dq = self.sq * self.rng.standard_normal(self.n)
        if self.sqd > 0:
            self.dqd = self.sqd * self.rng.standard_normal(self.n)

    def __call__(self, q: Array, qd: Array) -> tuple[Array, Array]:
        qm = q if self.quant is None else np.round(q / self.quant) * self.quant
        return qm + self.dq, qd + self.dqd


def _first_bad(v: Array) -> int:
    bad = np.flatnonzero(~np.isfinite(v))
    return int(bad[0]) if bad.size else -1


def simulate(
    robot: Robot,
    law: Law,
    q0: Vector,
    qd0: Vector | None = None,
    *,
    duration: float,
    dt: float = 1e-3,
    mode: str = "continuous",
    rate: float | None = None,
    reference: Reference | None = None,
    tau_ext: ExternalTorque | None = None,
    options: SimOptions | None = None,
    z0: Vector | None = None,
    progress: Callable[[float], None] | None = None,
    fast: bool = True,
    environment: Any = None,
) -> SimResult:
    """Simulate ``law`` on ``robot`` from (q0, qd0) for ``duration`` seconds.

    Parameters
    ----------
    robot, law: the plant and the controller (``law.robot`` is the model the law uses; it may
        differ from ``robot``, e.g. for adaptive laws with wrong initial parameters).
    q0, qd0: initial joint positions [rad] (inside the limits) and rates [rad/s], shape (n,).
    duration: [s]; dt: integration step [s], which must divide the duration.
    mode: "continuous" or "sampled"; rate: the law's rate [Hz] in sampled mode
        (1/rate must be a whole number of steps dt).
    reference: t -> array (k, d) of the reference and its derivatives; default: hold q0 for
        joint-space laws; task-space laws need one.
    tau_ext: (t, q, qd) -> external joint torque [N m] (operator, environment), shape (n,).
    options: :class:`SimOptions`. z0: initial law state (default ``law.initial_state()``).
    progress: called with the fraction done, at most ~100 times.
    environment: a :class:`sim.environment.Environment` of ``robot`` (walls (8.25)-(8.26)).
        Unlike ``tau_ext`` it acts at every solver stage in both modes, so in sampled mode
        the wall is not held over a sample; the energy it puts into the arm is
        ``info["energy_environment"]`` [J] and its task force the diagnostic ``f_env``.
    fast: use the compiled loop (``sim._fast``) when the law, the robot and the reference are
        all compiled and no Python-only option (noise, quantisation, tau_ext) is set. The
        result is the same computation; ``info["engine"]`` says which ran.
    """
    opts = options or SimOptions()
    n = robot.n
    if law.robot.n != n:
        raise SetupError(f"law {law.name!r} is for {law.robot.n} joints, the plant has {n}")
    if mode not in ("continuous", "sampled"):
        raise SetupError(f"mode must be 'continuous' or 'sampled', got {mode!r}")
    q0a = robot.check_within_limits(q0)
    qd0a = robot.check_q(np.zeros(n) if qd0 is None else qd0, "qd0")
    if reference is None:
        if law.ref_space != "joint":
            raise SetupError(f"law {law.name!r} tracks a task-space reference; pass reference=")
        hold = np.zeros((law.ref_order + 1, n))
        hold[0] = q0a
        reference = lambda t: hold  # noqa: E731
    z = np.asarray(law.initial_state(q0a, qd0a, reference(0.0)) if z0 is None else z0, float).copy()
    if z.shape != (law.n_z,):
        raise ShapeError(f"z0 must have shape ({law.n_z},), got {z.shape}")
    nsteps = steps_for(duration, dt)
    if mode == "sampled":
        if rate is None:
            raise SetupError("sampled mode needs rate= (the law's rate in Hz)")
        T = steps_for(1.0 / rate if rate > 0 else -1.0, dt, "dt", "the sample period 1/rate")
        sub = T
        nsamples = steps_for(duration, sub * dt, "the sample period 1/rate", "duration")
    kept = (nsamples if mode == "sampled" else nsteps) // opts.record_every + 1
    check_recording(kept, 8 * n + 4 * robot.m + law.n_z + 16, f"duration = {duration!r} s")
    tau_max = np.broadcast_to(
        np.asarray(robot.limits.tau_max if opts.tau_max is None else opts.tau_max, float), (n,)
    )
    plant = Plant(robot, opts.stops)
    meas = _Measurement(n, opts)
    rec = SimResult.recorder(robot, law, opts, mode=mode, dt=dt, rate=rate, engine="python")
    ext = tau_ext or (lambda t, q, qd: 0.0)
    if environment is not None and environment.robot is not robot:
        raise SetupError("environment must be an Environment of the simulated robot")
    W = environment.pack() if environment is not None else np.zeros((0, 12))
    e_acc = np.zeros(2)
    env_on = W.shape[0] > 0

    def env_force(q: Array, qd: Array, update: int) -> tuple[Array, Array, float]:
        """(J^T f, f, f . xdot) of the walls at (q, qd)."""
        J = robot.jacobian(q)
        xd = J @ qd
        f = _plant.elements_force(robot.fk(q), xd, W, update).sum(axis=0)
        return J.T @ f, f, float(f @ xd)

    def fail(msg: str, t: float, joint: int | None) -> SimulationError:
        name = robot.joint_names[joint] if joint is not None and joint >= 0 else None
        where = f" in joint {name!r}" if name else ""
        return SimulationError(f"t = {t:.6g} s: {msg}{where}", t, name, rec.finish(wall))

    def law_torque(t: float, q: Array, qd: Array, zz: Array):
        qm, qdm = meas(q, qd)
        out = law.compute(t, qm, qdm, reference(t), zz)
        tau = np.asarray(out.tau, float)
        j = _first_bad(tau) if tau.shape == (n,) else 0
        if tau.shape != (n,):
            raise fail(f"law returned torque of shape {tau.shape}, expected ({n},)", t, None)
        if j >= 0:
            raise fail(f"law torque is {tau[j]}", t, j)
        applied = np.clip(tau, -tau_max, tau_max) if opts.saturate else tau
        return out, applied

    if _compiled_ok(robot, law, reference, opts, tau_ext, fast) and not env_on:
        # one compiled call: progress is reported at its end (a 60 s study takes ~0.5 s)
        res = _simulate_compiled(
            robot, law, reference, q0a, qd0a, z, plant, opts, tau_max, dt, nsteps,
            mode, sub if mode == "sampled" else 1, rec,
        )
        if progress:
            progress(1.0)
        return res

    def _with_env(out: Any, yy: Array) -> Any:
        if not env_on:
            return out
        _, fe, _ = env_force(yy[:n], yy[n : 2 * n], 0)
        return dataclasses.replace(out, diag={**out.diag, "f_env": fe})

    t0 = _time.perf_counter()
    wall = 0.0
    y = np.concatenate([q0a, qd0a, z])
    every = max(1, (nsteps if mode == "continuous" else nsamples) // 100)

    if mode == "continuous":
        captured: list[Any] = []
        powers: list[float] = []

        def f(t: float, yy: Array) -> Array:
            q, qd, zz = yy[:n], yy[n : 2 * n], yy[2 * n :]
            out, applied = law_torque(t, q, qd, zz)
            first = not captured
            if first:
                captured.append((out, applied))
            tq = applied + ext(t, q, qd)
            if env_on:
                te, _, pw = env_force(q, qd, int(first))
                tq = tq + te
                powers.append(pw)
            qdd = plant.accel(q, qd, tq)
            if _first_bad(qdd) >= 0:
                _raise_plant(q, qd, t)
            return np.concatenate([qd, qdd, np.asarray(out.zdot, float)])

        def _raise_plant(q: Array, qd: Array, t: float) -> None:
            j = max(_first_bad(q), _first_bad(qd))
            if j >= 0:
                raise fail(f"state is not finite (q = {q[j]}, qd = {qd[j]})", t, j)
            raise fail(f"mass matrix is not positive-definite at q = {np.array2string(q, precision=4)}", t, None)

        for i in range(nsteps):
            t = i * dt
            meas.draw()
            captured.clear()
            powers.clear()
            y_new = rk_step(f, t, y, dt, opts.method)
            if env_on:
                e_acc[0] += dt * float(np.dot(TABLEAUX[opts.method][2], powers))
            if i % opts.record_every == 0:
                out, applied = captured[0]
                rec.add(t, y[:n], y[n : 2 * n], y[2 * n :], _with_env(out, y), applied, reference(t))
            j = _first_bad(y_new)
            if j >= 0:
                wall = _time.perf_counter() - t0
                raise fail("state became non-finite", t + dt, j % n if j < 2 * n else None)
            y = y_new
            if progress and i % every == 0:
                progress(i / nsteps)
        t_end = nsteps * dt
        meas.draw()
        out, applied = law_torque(t_end, y[:n], y[n : 2 * n], y[2 * n :])
        rec.add(t_end, y[:n], y[n : 2 * n], y[2 * n :], _with_env(out, y), applied, reference(t_end))
    else:
        Ts = sub * dt
        yp = y[: 2 * n].copy()
        for k in range(nsamples + 1):
            t = k * Ts
            meas.draw()
            out, applied = law_torque(t, yp[:n], yp[n:], z)
            if k % opts.record_every == 0 or k == nsamples:
                rec.add(t, yp[:n], yp[n:], z, _with_env(out, yp), applied, reference(t))
            if k == nsamples:
                break
            zdot = np.asarray(out.zdot, float)
            extk = np.asarray(ext(t, yp[:n], yp[n:]), float) * np.ones(n)
            if env_on:  # walls act at every solver stage, not held over the sample
                status, joint = plant.steps_elements(yp, applied + extk, dt, sub, opts.method, W, e_acc)
            else:
                status, joint = plant.steps(yp, applied + extk, dt, sub, opts.method)
            if status:
                wall = _time.perf_counter() - t0
                raise fail("state became non-finite (or the mass matrix indefinite)", t + status * dt, joint)
            z = z + Ts * zdot
            if progress and k % every == 0:
                progress(k / nsamples)
    wall = _time.perf_counter() - t0
    if progress:
        progress(1.0)
    if environment is not None:
        environment.unpack_armed(W)
        rec.info["energy_environment"] = float(e_acc[0])
    return rec.finish(wall)


def _compiled_ok(robot: Robot, law: Law, reference: Any, opts: SimOptions, tau_ext: Any, fast: bool) -> bool:
    from controllers.kernel import KernelLaw
    from controllers.trajectories import Trajectory

    return (
        fast
        and isinstance(law, KernelLaw)
        and law.kernel_ready
        and isinstance(reference, Trajectory)
        and robot.model_id >= 0
        and law.robot.model_id == robot.model_id
        and tau_ext is None
        and opts.quantization is None
        and opts.noise_q == 0.0
        and opts.noise_qd == 0.0
    )


def _simulate_compiled(robot, law, traj, q0, qd0, z0, plant, opts, tau_max, dt, nsteps, mode, sub, rec) -> SimResult:
    from .generated import units as _units
    from .integrators import METHOD_ID

    t0 = _time.perf_counter()
    y0 = np.concatenate([q0, qd0, z0])
    T, Q, QD, TAU, TAUC, Z, DG, REF, X, status, t_fail, i_fail = _units.RUN[law.law_id, robot.model_id](
        robot.P, plant._fd, law.robot.P, law.G, law.cfg, law.S, law.lim,
        traj.kind, traj.R, y0, float(dt), int(nsteps), METHOD_ID[opts.method], int(mode == "sampled"),
        int(sub), bool(opts.saturate), np.ascontiguousarray(tau_max, float), plant._qmin, plant._qmax,
        plant._stop, law.n_diag, int(opts.record_every),
    )
    wall = _time.perf_counter() - t0
    res = SimResult(
        t=T, q=Q, qd=QD, tau=TAU, tau_cmd=TAUC, z=Z, x=X, ref=REF, diag=law.split_diag(DG),
        info=dict(rec.info, samples=len(T), wall_time_s=wall, engine="compiled"),
        joint_names=tuple(robot.joint_names), task_names=tuple(robot.task_names),
        state_names=tuple(law.state_names()), task_units=tuple(robot.task_units),
    )
    if status:
        n = robot.n
        j = int(i_fail)
        what = "law torque is not finite" if status == 1 else "state became non-finite (or the mass matrix indefinite)"
        joint = robot.joint_names[j % n] if 0 <= j < 2 * n else None
        where = f" in joint {joint!r}" if joint else ""
        raise SimulationError(f"t = {t_fail:.6g} s: {what}{where}", float(t_fail), joint, res)
    return res

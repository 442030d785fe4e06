"""Bilateral teleoperation runs: a master and a slave arm, the passive-decomposition law
(Chapters 7-8), the operator, the environment and the channel between the two sites.

What one sample (period T = 1/rate) does, in order:

1. Each site measures its arm. The external joint torques the law needs, [tau_f1; tau_f2] of
   (7.9), are measured: tau_f1 is the operator's torque on the master (plus virtual fixtures)
   or, with ``observer``, the force observer's estimate M_1 tau_hat_f.1 of (8.21)-(8.24);
   tau_f2 is the environment's J_2^T f_sd (8.26) (plus any joint-torque model, e.g. Section
   7.4's sinusoids).
2. Each site sends (theta, theta-dot, tau_f) over its :class:`sim.channel.Channel`.
3. The master site evaluates the law with its own fresh state and the newest slave packet and
   applies the master part of the torque; the slave site does the same the other way round.
   With an ideal channel both evaluations coincide, and the law is evaluated once: that is the
   thesis's centralised controller. With a delay each site uses a stale copy of the other
   arm, which is what a delayed channel does to this scheme (no wave variables or other delay
   compensation: the thesis gives none).
4. The torques are held (zero-order hold) while both plants are integrated with steps dt.
   Walls (8.25) and the operator's virtual coupling act at every solver stage
   (``sim.plant_kernels.plant_steps_elements``); joint-torque operator models are held over one dt.
5. The observer state advances by forward Euler over T.

Energy (passivity observers, E_obs = integral of f . v, [J]): ``E_op`` is the energy the
operator put into the master, ``E_env`` the energy the environment put into the slave
(negative: the slave did work on the environment), ``E_fix`` the same for the master's virtual
fixtures. Forces from the compiled elements are integrated with the solver's own quadrature;
held joint torques contribute tau . delta-theta exactly.
"""

from __future__ import annotations

import dataclasses
import time as _time
from collections.abc import Callable
from typing import Any

import numpy as np

from controllers.force_observer import ForceObserver
from controllers.passive_decomposition import PassiveDecompositionLaw
from robots.pair import PairRobot

from . import plant_kernels as _plant
from .channel import Channel
from .environment import Environment
from .errors import SetupError
from .operator import VirtualCoupling
from .plant import HardStops, Plant
from .result import SimResult
from .simulator import SimulationError, check_recording, steps_for

Array = np.ndarray
JointForce = Callable[[float, Array, Array], Array]


@dataclasses.dataclass
class Teleop:
    """Everything of one teleoperation run except the initial state.

    pair, law: the arms and the passive-decomposition law on them.
    operator: joint torque of the human on the master, (t, theta_1, theta_1-dot) -> (n1,) [N m]
        (e.g. :class:`sim.operator.SinusoidalForces`), or None.
    coupling: the operator as a :class:`sim.operator.VirtualCoupling` on the master, evaluated
        at every solver stage; ``coupling_target`` (t -> (m,) [m]) moves its target.
    environment: walls around the slave (:class:`sim.environment.Environment` of the slave).
    fixtures: walls around the master (virtual fixtures).
    slave_forces: an extra joint-torque model on the slave (t, theta_2, theta_2-dot) -> (n2,).
    observer: a :class:`controllers.force_observer.ForceObserver` on the master, or None for a
        force sensor (the operator's torque is measured exactly).
    to_slave, to_master: the two directions of the channel (default ideal).
    rate [Hz], dt [s] (1/rate must be a whole number of dt), method (ode3|rk4), saturate (clip
    each arm's torque at its limits), stops (hard stops of both arms).
    plant: the arms simulated, where they differ from the law's models (``pair``), e.g. a slave
        20 % heavier than the law believes; None: the law's pair. What is physical uses the
        plant: the integration, the walls' and the coupling's forces (so the measured external
        torques too), the recorded positions, x_E and the port energies. What the controller
        computes keeps the law's models: the law, the force observer's model (8.22).
    """

    pair: PairRobot
    law: PassiveDecompositionLaw
    operator: JointForce | None = None
    coupling: VirtualCoupling | None = None
    coupling_target: Callable[[float], Array] | None = None
    environment: Environment | None = None
    fixtures: Environment | None = None
    slave_forces: JointForce | None = None
    observer: ForceObserver | None = None
    to_slave: Channel = dataclasses.field(default_factory=Channel)
    to_master: Channel = dataclasses.field(default_factory=Channel)
    rate: float = 1000.0
    dt: float = 1e-3
    method: str = "rk4"
    saturate: bool = False
    stops: HardStops = dataclasses.field(default_factory=HardStops)
    plant: PairRobot | None = None

    def __post_init__(self) -> None:
        if self.law.robot is not self.pair:
            raise SetupError("the law must be built on this pair (law.robot is not pair)")
        if self.plant is not None:
            for side in ("master", "slave"):
                a, b = getattr(self.pair, side), getattr(self.plant, side)
                if type(a) is not type(b) or a.n != b.n or a.m != b.m:
                    raise SetupError(f"plant.{side} must be the law's {side} ({a.name}) with other parameters, "
                                     f"got {b.name}")

    @property
    def arms(self) -> PairRobot:
        """The arms simulated: ``plant``, or the law's pair."""
        return self.plant if self.plant is not None else self.pair
        for name, env, arm in (("environment", self.environment, self.pair.slave),
                               ("fixtures", self.fixtures, self.pair.master)):
            if env is not None and env.robot is not arm:
                raise SetupError(f"{name} must be an Environment of the {'slave' if arm is self.pair.slave else 'master'} arm")
        if self.coupling is not None and self.coupling.robot is not self.pair.master:
            raise SetupError("coupling must be a VirtualCoupling on the master arm")
        if self.observer is not None and self.observer.robot is not self.pair.master:
            raise SetupError("observer must be a ForceObserver on the master arm")


def _elements(env: Environment | None, coupling: VirtualCoupling | None) -> Array:
    rows = [] if env is None else list(env.pack())
    if coupling is not None:
        rows.append(coupling.row())
    return np.ascontiguousarray(np.array(rows, float).reshape(len(rows), _plant.ELEM_COLS))


def element_torque(arm: Any, q: Array, qd: Array, W: Array) -> tuple[Array, Array]:
    """(J^T f (n,), f per port (2, m)) at the current state, without arming walls."""
    if W.shape[0] == 0:
        return np.zeros(arm.n), np.zeros((2, arm.m))
    if arm.model_id >= 0:
        from .generated import units as _units

        tau, f, _ = _units.ELEMENTS_TORQUE[arm.model_id](arm.P, q, qd, W.copy(), 0)
        return tau, f
    J = arm.jacobian(q)
    f = _plant.elements_force(arm.fk(q), J @ qd, W.copy(), 0)
    return J.T @ f.sum(axis=0), f


def measure(setup: Teleop, arms: PairRobot, t: float, q1: Array, d1: Array, q2: Array, d2: Array, W1: Array,
            W2: Array, w: Array, operator: bool = True, slave_forces: bool = True
            ) -> tuple[Array, Array, Array, Array, Array]:
    """Step 1 of a sample, shared by the offline run and the realtime worker's Python tick: the
    external torques the two sites measure at the arms' state.

    ``arms``: the simulated arms (the plant); W1, W2: the master's (fixtures, coupling) and the
    slave's (walls) element rows; ``w``: the force observer's state; ``operator`` and
    ``slave_forces``: whether the scenario's modelled operator and slave forces act (only on a
    simulated arm: a real device's human torque is not measured). Returns (tau_op (n1,) [N m],
    f1 (2, m1) and f2 (2, m2), the element forces per port [N], tau_f1 (n1,): the observer's
    estimate (8.22) or the true operator plus element torque, tau_f2 (n2,) [N m])."""
    n1 = arms.master.n
    tau_op = np.asarray(setup.operator(t, q1, d1), float) if setup.operator and operator else np.zeros(n1)
    te1, f1 = element_torque(arms.master, q1, d1, W1)
    te2, f2 = element_torque(arms.slave, q2, d2, W2)
    obs = setup.observer
    tf1 = obs.estimate(q1, d1, w) if obs is not None else tau_op + te1
    tf2 = te2 + np.asarray(setup.slave_forces(t, q2, d2), float) if setup.slave_forces and slave_forces else te2
    return tau_op, f1, f2, tf1, tf2


def checked_run(setup: Teleop, q0: Array, qd0: Array | None, duration: float) -> tuple[Array, Array, int, int]:
    """What a run of ``setup`` from q0 (qd0, None: at rest) for ``duration`` [s] is refused for,
    raised before it starts (ValueError naming the field): joints outside the limits, a
    duration or dt that is not a whole number of periods, a recording too large for memory.
    Returns (q0, qd0 checked, the number of samples, plant steps per sample)."""
    pair = setup.pair
    q0a = pair.check_within_limits(q0)
    qd0a = pair.check_q(np.zeros(pair.n) if qd0 is None else qd0, "qd0")
    nsamples = steps_for(duration, 1.0 / setup.rate if setup.rate > 0 else -1.0, "the sample period 1/rate", "duration")
    nsub = steps_for(1.0 / setup.rate, setup.dt, "dt", "the sample period 1/rate")
    check_recording(nsamples + 1, 10 * pair.n + 8 * pair.m + 24, f"duration = {duration!r} s")
    return q0a, qd0a, nsamples, nsub


def simulate_teleop(
    setup: Teleop,
    q0: Array,
    qd0: Array | None = None,
    *,
    duration: float,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run ``setup`` from the pair's joints q0 = [theta_1; theta_2] (at rest unless qd0).

    Returns a :class:`sim.SimResult` of the pair (one row per sample): q, qd, tau (applied),
    tau_cmd (the law's), x (both arms' task positions), ref (the [tau_f1; tau_f2] the law used
    at the master site), z (observer state), and diag: ``xE`` (x_1' - x_2 from the true
    states), ``xE_norm``, ``g``, ``f_env`` and ``f_op`` (task forces on slave and master [N]),
    ``tau_op`` (operator torque on the master joints), ``tau_f_hat`` (observer), ``E_op``,
    ``E_env``, ``E_fix`` (cumulative port energies [J]), ``age_to_slave``/``age_to_master``
    (age of the packet in use [s]) and the law's ``Mbar_offdiag`` and ``tau_null``.
    """
    pair, law = setup.pair, setup.law
    n1, n2, n = pair.n1, pair.n2, pair.n
    q0a, qd0a, nsamples, nsub = checked_run(setup, q0, qd0, duration)
    T, dt = 1.0 / setup.rate, setup.dt
    arms = setup.arms  # the simulated arms; the law and the observer keep the law's models (pair)
    plants = (Plant(arms.master, setup.stops), Plant(arms.slave, setup.stops))
    y1 = np.concatenate([q0a[:n1], qd0a[:n1]])
    y2 = np.concatenate([q0a[n1:], qd0a[n1:]])
    W1 = _elements(setup.fixtures, setup.coupling)
    W2 = _elements(setup.environment, None)
    acc1, acc2 = np.zeros(2), np.zeros(2)
    e_joint_op = e_joint_env = 0.0
    obs = setup.observer
    w = obs.initial_state(qd0a[:n1]) if obs is not None else np.zeros(0)
    tau_max = pair.limits.tau_max
    zero1 = np.zeros(n1)
    cols: dict[str, list[Any]] = {k: [] for k in ("t", "q", "qd", "tau", "tau_cmd", "x", "ref", "z")}
    diag: dict[str, list[Any]] = {}
    info = {"robot": pair.name, "law": law.name, "method": setup.method, "mode": "sampled", "dt": dt,
            "rate": setup.rate, "engine": "teleop", "loop": "python"}
    t_wall = _time.perf_counter()
    every = max(1, nsamples // 100)
    sites = Sites(setup, q0a, qd0a)

    def result() -> SimResult:
        k = len(cols["t"])
        st = lambda key, w_: np.array(cols[key], float).reshape(k, w_)  # noqa: E731
        return SimResult(
            t=np.array(cols["t"], float), q=st("q", n), qd=st("qd", n), tau=st("tau", n),
            tau_cmd=st("tau_cmd", n), z=st("z", len(w)), x=st("x", pair.m), ref=st("ref", n),
            diag={key: np.array(v, float) for key, v in diag.items() if len(v) == k},
            info=dict(info, samples=k, wall_time_s=_time.perf_counter() - t_wall,
                      channel={"to_slave": setup.to_slave.describe(), "to_master": setup.to_master.describe()}),
            joint_names=tuple(pair.joint_names), task_names=tuple(pair.task_names),
            state_names=tuple(f"observer.{i}" for i in range(len(w))),
        )

    def fail(msg: str, t: float, arm: Any, j: int) -> SimulationError:
        name = arm.joint_names[j] if j >= 0 else None
        return SimulationError(f"t = {t:.6g} s: {msg}" + (f" in joint {name!r}" if name else ""), t, name, result())

    for k in range(nsamples + 1):
        t = k * T
        if setup.coupling_target is not None and setup.coupling is not None:
            W1[-1, 5 : 5 + pair.master.m] = setup.coupling_target(t)
        q1, d1, q2, d2 = y1[:n1].copy(), y1[n1:].copy(), y2[:n2].copy(), y2[n2:].copy()
        # 1. measurements of the external torques
        tau_op, f1, f2, tf1, tf2 = measure(setup, arms, t, q1, d1, q2, d2, W1, W2, w)
        # 2.-3. channel and the two sites
        try:
            tau_cmd, out_m, age_s, age_m, rtf2 = sites.torque(t, q1, d1, q2, d2, tf1, tf2)
        except (np.linalg.LinAlgError, ZeroDivisionError) as exc:
            raise fail(f"the law failed ({exc})", t, pair, -1) from None
        bad = np.flatnonzero(~np.isfinite(tau_cmd))
        if bad.size:
            raise fail(f"law torque is {tau_cmd[bad[0]]}", t, pair, int(bad[0]))
        tau = np.clip(tau_cmd, -tau_max, tau_max) if setup.saturate else tau_cmd
        qfull = np.concatenate([q1, q2])
        cols["t"].append(t)
        cols["q"].append(qfull)
        cols["qd"].append(np.concatenate([d1, d2]))
        cols["tau"].append(tau)
        cols["tau_cmd"].append(tau_cmd)
        cols["x"].append(arms.fk(qfull))
        cols["ref"].append(np.concatenate([tf1, rtf2]))
        cols["z"].append(w.copy())
        xE = law.task_error(qfull, arms)
        row = {
            "xE": xE, "xE_norm": float(np.linalg.norm(xE)), "g": out_m.diag.get("g", 0.0),
            "f_env": f2[0], "f_op": f1[1], "f_fix": f1[0], "tau_op": tau_op + J1T(arms, q1, f1[1]),
            "E_op": acc1[1] + e_joint_op, "E_env": acc2[0] + e_joint_env, "E_fix": acc1[0],
            "age_to_slave": age_s, "age_to_master": age_m,
            "Mbar_offdiag": out_m.diag["Mbar_offdiag"], "tau_null": out_m.diag["tau_null"],
        }
        if obs is not None:
            row["tau_f_hat"] = tf1
        for key, v in row.items():
            diag.setdefault(key, []).append(np.array(v, float))
        if k == nsamples:
            break
        # 4. plants, torques held over the sample
        for s in range(nsub):
            ts = t + s * dt
            top = np.asarray(setup.operator(ts, y1[:n1], y1[n1:]), float) if setup.operator else zero1
            tsl = np.asarray(setup.slave_forces(ts, y2[:n2], y2[n2:]), float) if setup.slave_forces else np.zeros(n2)
            if setup.coupling_target is not None and setup.coupling is not None:
                W1[-1, 5 : 5 + pair.master.m] = setup.coupling_target(ts)
            q1s, q2s = y1[:n1].copy(), y2[:n2].copy()
            for y, plant, tq, W, acc, arm in ((y1, plants[0], tau[:n1] + top, W1, acc1, arms.master),
                                              (y2, plants[1], tau[n1:] + tsl, W2, acc2, arms.slave)):
                status, j = plant.steps_elements(y, tq, dt, 1, setup.method, W, acc)
                if status:
                    raise fail("state became non-finite (or the mass matrix indefinite)", ts + dt, arm, j)
            e_joint_op += float(top @ (y1[:n1] - q1s))  # held torque: exact work tau . delta-theta
            e_joint_env += float(tsl @ (y2[:n2] - q2s))
        # 5. observer
        if obs is not None:
            w = w + T * obs.derivative(q1, d1, tau[:n1], w)
        if progress and k % every == 0:
            progress(k / nsamples)
    if setup.environment is not None:
        setup.environment.unpack_armed(W2)
    if setup.fixtures is not None:
        setup.fixtures.unpack_armed(W1[: len(setup.fixtures.walls)])
    if progress:
        progress(1.0)
    return result()


class Sites:
    """Steps 2-3 of a sample: both sites send their packets and evaluate the law with the
    other arm's newest packet (one evaluation when both channel directions are ideal).
    Used by :func:`simulate_teleop` and by the realtime worker."""

    def __init__(self, setup: Teleop, q0: Array, qd0: Array):
        n1 = setup.pair.n1
        self.setup = setup
        # before the first packet arrives each site knows the other's initial state (hand-shake)
        self.init_master = (q0[:n1].copy(), qd0[:n1].copy(), np.zeros(n1))
        self.init_slave = (q0[n1:].copy(), qd0[n1:].copy(), np.zeros(setup.pair.n2))

    def torque(self, t: float, q1: Array, d1: Array, q2: Array, d2: Array, tf1: Array, tf2: Array):
        """(tau_cmd (n,), the master site's LawOutput, packet ages to slave / to master [s],
        the tau_f2 the master site used)."""
        st, law, n1 = self.setup, self.setup.law, self.setup.pair.n1
        if st.to_slave.ideal and st.to_master.ideal:  # the thesis's centralised controller
            out = law.compute(t, np.concatenate((q1, q2)), np.concatenate((d1, d2)),
                              np.concatenate((tf1, tf2))[None], np.zeros(0))  # ref: one row (1, n)
            return out.tau, out, 0.0, 0.0, tf2
        st.to_slave.send(t, (q1, d1, tf1))
        st.to_master.send(t, (q2, d2, tf2))
        pk, age_s = st.to_slave.receive(t)
        rq1, rd1, rtf1 = pk if pk is not None else self.init_master
        pk, age_m = st.to_master.receive(t)
        rq2, rd2, rtf2 = pk if pk is not None else self.init_slave
        age_s, age_m = min(age_s, t), min(age_m, t)
        out_m = law.compute(t, np.concatenate([q1, rq2]), np.concatenate([d1, rd2]),
                            np.concatenate([tf1, rtf2])[None], np.zeros(0))
        out_s = law.compute(t, np.concatenate([rq1, q2]), np.concatenate([rd1, d2]),
                            np.concatenate([rtf1, tf2])[None], np.zeros(0))
        return np.concatenate([out_m.tau[:n1], out_s.tau[n1:]]), out_m, age_s, age_m, rtf2


def J1T(pair: PairRobot, q1: Array, f: Array) -> Array:
    """J_1^T f: a task force on the master as joint torque [N m]."""
    return pair.master.jacobian(q1).T @ f


def metrics(res: SimResult) -> dict[str, Any]:
    """The teleoperation keys of the run summary (see ``teletune run --json``)."""
    d = res.diag
    xn = d["xE_norm"]
    g = d.get("g")
    return {
        "xE_final": float(xn[-1]),
        "xE_rms": float(np.sqrt(np.mean(xn**2))),
        "xE_max": float(xn.max()),
        "g_final": float(g[-1]) if g is not None and np.any(g != 0) else None,
        "f_contact_max": float(np.linalg.norm(d["f_env"], axis=1).max()),
        "energy_operator": float(d["E_op"][-1]),
        "energy_environment": float(d["E_env"][-1]),
    }

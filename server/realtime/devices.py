"""Devices the realtime worker drives: a simulated arm, or the PHANToM Omni through libHD.

A device holds the torque it was last given (zero-order hold) and reports its joint state:

* :class:`SimDevice`: any built-in robot. ``read(t)`` integrates the compiled plant from the
  previous read to t [s] with the held torque (the scenario's method, ODE3 or RK4, in equal
  steps of at most ``max_step``, the scenario's dt: as the offline sampled simulator), with
  walls and the operator's coupling acting at every solver stage (``sim.plant_kernels``), so the
  simulation runs in real time, driven by the loop's deadlines.
* :class:`OmniDevice`: the Omni through :mod:`server.realtime.hd`. It needs libHD; without it,
  :func:`open_device` raises :class:`DeviceUnavailable` saying what to install.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robots import Robot
from sim import HardStops, Plant
from sim.integrators import METHOD_ID, check_method

Array = np.ndarray


class DeviceUnavailable(RuntimeError):
    """The device cannot be used on this machine; the message says why and what to install."""


class Device:
    name = "device"

    def __init__(self, robot: Robot):
        self.robot = robot
        self.tau = np.zeros(robot.n)

    def read(self, t: float, t_law: float | None = None) -> tuple[Array, Array]:
        """(q [rad], qd [rad/s]) at time t [s]; ``t_law``: the law time at the span's start (a
        simulated device's modelled world uses it)."""
        raise NotImplementedError

    def write(self, tau: Array) -> None:
        self.tau = np.asarray(tau, float).copy()

    def faults(self) -> list[str]:
        return []

    def clear_faults(self) -> None:
        pass

    def close(self) -> None:
        self.write(np.zeros(self.robot.n))


class SimDevice(Device):
    name = "sim"

    def __init__(self, robot: Robot, q0: Array, qd0: Array | None = None, max_step: float = 1e-3,
                 elements: Array | None = None, stops: HardStops | None = None, method: str = "rk4"):
        super().__init__(robot)
        self.plant = Plant(robot, stops or HardStops())
        self.y = np.concatenate([robot.check_within_limits(q0), np.zeros(robot.n) if qd0 is None else np.asarray(qd0, float)])
        self.t = 0.0
        self.max_step = float(max_step)
        self.method = METHOD_ID[check_method(method)]  # the scenario's integrator (0 ODE3, 1 RK4)
        self.W = np.zeros((0, 12)) if elements is None else np.ascontiguousarray(elements, float)
        self.energy = np.zeros(2)  # [environment, operator] port energies [J]
        # the simulated world around the arm, evaluated at the start of every plant step (as the
        # offline simulator does): a modelled joint torque (t_law, q, qd) -> (n,) [N m] added to
        # the held one, and the virtual coupling's target t_law -> (m,) [m] (the last element row)
        self.external: Any = None
        self.coupling_target: Any = None
        self.work = np.zeros(1)  # [J] the work of ``external``: its held torque . delta-theta, per step
        self.frozen = False
        self._faults: list[str] = []
        self._info = np.full(1, -1, dtype=np.int64)
        self._warm_up()

    def _warm_up(self) -> None:
        """Load the compiled plant and kinematics now (from the kernel cache), not in the first
        ticks of the loop."""
        q = self.y[: self.robot.n]
        self.plant.warm_up()
        self.robot.fk(q)
        self.robot.jacobian(q)
        self.robot.gravity(q)

    def write(self, tau: Array) -> None:
        self.tau = np.ascontiguousarray(tau, dtype=float)

    def kernel_state(self) -> tuple[Any, ...]:
        """Everything the compiled ticks advance or read of this arm, arrays shared (updated in
        place): (model id, P, F_d, state y = [q, qd], the held torque, q_min, q_max, stops,
        element rows W, port energies, work of the modelled torque, max step [s], method id).
        The held torque is made a fresh contiguous array first."""
        r = self.robot
        self.tau = np.ascontiguousarray(self.tau, float).copy()
        fd, qmin, qmax, stop = self.plant.kernel_params()
        return (r.model_id, r.P, fd, self.y, self.tau, qmin, qmax, stop, self.W, self.energy, self.work,
                self.max_step, self.method)

    def read(self, t: float, t_law: float | None = None) -> tuple[Array, Array]:
        """The arm at time t [s], integrated from the previous read with the held torque;
        ``t_law`` [s] is the law time at the start of the span (for ``external`` and
        ``coupling_target``; default: t of the previous read)."""
        n = self.robot.n
        span = t - self.t
        if span > 0 and not self.frozen and (self.external is not None or self.coupling_target is not None):
            self._read_world(span, self.t if t_law is None else t_law)
        elif span > 0 and not self.frozen:
            k = max(1, int(np.ceil(span / self.max_step - 1e-9)))
            if self.plant.advance(self.y, self.tau, span / k, k, self.method, self._info, self.W, self.energy):
                self._faults.append(f"sim_nonfinite:{self.robot.joint_names[int(self._info[0]) % n]}")
        self.t = max(self.t, t)
        return self.y[:n].copy(), self.y[n:].copy()

    def _read_world(self, span: float, t0: float) -> None:
        """``read`` step by step, the modelled world evaluated at each step's start."""
        n, m = self.robot.n, self.robot.m
        k = max(1, int(np.ceil(span / self.max_step - 1e-9)))
        h = span / k
        for s in range(k):
            ts = t0 + s * h
            if self.coupling_target is not None:
                self.W[-1, 5 : 5 + m] = self.coupling_target(ts)
            ext = np.zeros(n) if self.external is None else np.asarray(self.external(ts, self.y[:n], self.y[n:]), float)
            q_before = self.y[:n].copy()
            if self.plant.advance(self.y, self.tau + ext, h, 1, self.method, self._info, self.W, self.energy):
                self._faults.append(f"sim_nonfinite:{self.robot.joint_names[int(self._info[0]) % n]}")
                return
            self.work[0] += float(ext @ (self.y[:n] - q_before))  # held torque: exact work

    def faults(self) -> list[str]:
        return list(self._faults)


class OmniDevice(Device):
    """The Omni (3 joints) through libHD; joint angles as the HD API reports them.

    ``device_name``: the OpenHaptics name (None: the default device). ``hd_device``: one
    device of an :class:`server.realtime.hd.HDDevices` group already open (two Omnis on one scheduler,
    :func:`open_omni_pair`); the group is closed when its last member is."""

    name = "omni"

    def __init__(self, robot: Robot, libhd: str | None = None, device_name: str | None = None,
                 hd_device: Any = None, group: Any = None):
        from . import hd

        super().__init__(robot)
        if robot.n != 3:
            raise DeviceUnavailable(f"the omni device drives a 3-joint Omni model, not {robot.name!r} (n = {robot.n})")
        self.group = group
        if hd_device is not None:
            self.dev = hd_device
            return
        try:
            self.lib = hd.load(libhd)
        except hd.HDUnavailable as exc:
            raise DeviceUnavailable(f"omni: {exc}") from None
        try:
            self.dev = hd.HDDevice(self.lib, device_name)
        except hd.HDError as exc:
            raise DeviceUnavailable(f"omni{':' + device_name if device_name else ''}: {exc}") from None

    def read(self, t: float, t_law: float | None = None) -> tuple[Array, Array]:
        return self.dev.state()

    def write(self, tau: Array) -> None:
        super().write(tau)
        self.dev.set_torque(self.tau)

    def faults(self) -> list[str]:
        return self.dev.latched()

    def clear_faults(self) -> None:
        self.dev.clear_faults()

    def close(self) -> None:
        if self.group is None:
            self.dev.close()
            return
        self.dev.settle()  # zero torque committed now; the scheduler stops with the last member
        self.group["open"].discard(id(self))
        if not self.group["open"]:
            self.group["devices"].close()


def open_omni_pair(names: list[str | None], master: Robot, slave: Robot, libhd: str | None = None) -> tuple[OmniDevice, OmniDevice]:
    """Two Omnis by name on one libHD scheduler (:class:`server.realtime.hd.HDDevices`): the master's
    and the slave's devices."""
    from . import hd

    for r in (master, slave):
        if r.n != 3:
            raise DeviceUnavailable(f"the omni device drives a 3-joint Omni model, not {r.name!r} (n = {r.n})")
    try:
        lib = hd.load(libhd)
    except hd.HDUnavailable as exc:
        raise DeviceUnavailable(f"omni: {exc}") from None
    try:
        devs = hd.HDDevices(lib, names)
    except hd.HDError as exc:
        raise DeviceUnavailable(f"omni:{','.join(n or 'default' for n in names)}: {exc}") from None
    group: dict[str, Any] = {"devices": devs, "open": set()}
    pair = (OmniDevice(master, hd_device=devs[0], group=group), OmniDevice(slave, hd_device=devs[1], group=group))
    group["open"].update(id(d) for d in pair)
    return pair


def open_device(name: str, robot: Robot, q0: Array, libhd: str | None = None, **sim_options: Any) -> Device:
    """The device ``name`` for ``robot``: ``sim`` (``sim_options`` go to :class:`SimDevice`),
    ``omni`` (the default Omni through libHD at ``libhd``) or ``omni:NAME`` (one by name)."""
    from .spec import device_names

    if name == "sim":
        return SimDevice(robot, q0, **sim_options)
    names = (device_names(name) or []) if name == "omni" or name.startswith("omni:") else []
    if len(names) == 1:
        return OmniDevice(robot, libhd, names[0])
    raise DeviceUnavailable(f"device = {name!r}; allowed here: sim, omni, omni:NAME (two names are a teleoperation "
                            f"scenario's master and slave)")

"""Any URDF arm through pinocchio (``pin``), and the URDFs of the built-in arms.

:class:`UrdfRobot` implements the :class:`robots.base.Robot` interface with pinocchio. The task
is the position of one frame (default: the last frame of the model) in the world frame, reduced
to the chosen axes (e.g. ``"xy"`` for a planar arm), or with ``pose=True`` its full pose
(m = 6, below). The methods here are pinocchio's, from Python. An arm whose joints are one chain
of revolute joints (every shipped arm) also has a closed form for compiled code: the kernels of
:mod:`robots.serial` (model id ``SERIAL``), checked against these methods by the tests; any other
runs on the general (Python) path of the simulator, as any arm does with ``compiled=False``.

**Pose task.** x = [p; phi] (6,): p the frame's position in the world frame [m], phi =
log(R_0^T R) [rad] the rotation vector of its orientation R relative to R_0, its orientation at
the home pose. These are minimal coordinates, so the laws' task error e = x_d - x and their
x_d - f(theta) forms apply unchanged. The orientation error phi_d - phi is the difference of two
rotation vectors about R_0, not the rotation vector of R_d R^T; the two agree to first order in
the error, and both vanish exactly when R = R_d (log is one-to-one for |phi| < pi). The
Jacobian is the analytic one: J = [J_v; Jlog(R_0^T R) R^T J_w], with J_v, J_w pinocchio's frame
Jacobian (world-aligned) and Jlog the Jacobian of SO(3)'s log (pinocchio's ``Jlog3``), which
grows without bound as |phi| -> pi: keep the orientation within about 2.5 rad of the home
orientation. dJ/dt of the pose task is a fourth-order central difference of J along
theta-dot (an approximation, about 1e-10 relative here); the position task's is pinocchio's.

Coriolis matrix and regressor use the Christoffel form, as the closed-form robots do (C from
pinocchio's ``computeCoriolisMatrix``, which is that form; the polarization below is kept as its
reference). Since
``h(w) = C(q, w) w`` is the unique quadratic velocity term (RNEA with zero acceleration, minus
gravity) and the Christoffel form is symmetric bilinear (Property 7, (2.43)), polarization gives
``C(q, qd) v = (h(qd + v) - h(qd - v)) / 4`` exactly. The regressor of (2.38) is
``Y(q, qd, v, a) = Y_p(q, 0, a) + (Y_p(q, qd + v, 0) - Y_p(q, qd - v, 0)) / 4`` with pinocchio's
joint-torque regressor Y_p; phi holds pinocchio's 10 dynamic parameters per body
(m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz about the joint frame).

**Link lengths (Chapter 5).** On an arm of revolute joints, each offset along the chain that
moves with a joint (the origin of the next joint in joint i's frame, and the task frame in its
joint's frame) is a length l_k > 0 along a fixed direction u_k: t_k = l_k u_k. The task
frame's position is p = p_1 + sum_k R_k(q) u_k l_k (R_k the rotation of the joint frame that
carries offset k), linear in phi_kin = (l_1, ...), the URDF's norms of those offsets (``kin_names``
``l_<joint>``: the offset from that joint to the next, or to the task frame). So
J(q; phi_kin) qd = W_j(q, qd) phi_kin on the position rows, (2.29), with column k of W_j equal
to w_k x (R_k u_k), w_k = sum_{j <= k} z_j qd_j the angular velocity of that frame. With
``pose`` the orientation rows of J do not depend on the lengths: those rows of W_j are zero,
and (J(q; phi) - J(q; phi')) qd = W_j (phi - phi') still holds, which is what the Chapter 5
update (5.16)-(5.17) uses. The lengths are what a law may estimate; the plant's stay the file's.
"""

from __future__ import annotations

import os
from importlib import resources
from typing import Any

import numpy as np

from .base import Array, Limits, Robot, RobotError, Vector, _c, _finite_vector

SERIAL = 4  # robots.dispatch.SERIAL (not imported: that would load the compiler)

_AXES = {"x": 0, "y": 1, "z": 2}


def builtin_urdf(filename: str) -> str:
    """Path of a URDF shipped with the package (robots/urdf/)."""
    return str(resources.files("robots") / "urdf" / filename)


class UrdfRobot(Robot):
    """A serial arm read from a URDF file with pinocchio."""

    kernels = None

    def __init__(
        self,
        path: str,
        frame: str | None = None,
        axes: str = "xyz",
        fd: Vector | None = None,
        regress_friction: bool | None = None,
        limits: Limits | None = None,
        name: str | None = None,
        lock: tuple[str, ...] = (),
        home: Vector | None = None,
        pose: bool = False,
        up: str = "z",
        phi_dyn: Vector | None = None,
        compiled: bool = True,
        gravity: Vector | None = None,
    ):
        import pinocchio as pin

        self._pin = pin
        if not os.path.isfile(path):
            raise RobotError(f"URDF file not found: {path!r}")
        try:
            self.model = pin.buildModelFromUrdf(path)
        except Exception as exc:  # pinocchio raises ValueError/RuntimeError variants
            # its message may quote the file: name the file and what was expected only
            raise RobotError(f"could not read URDF {path!r}: not a URDF pinocchio can parse "
                             f"({type(exc).__name__})") from None
        #: False: no compiled chain even where the arm has one; everything runs through pinocchio
        #: from Python (the reference the compiled kernels are tested against)
        self.compiled = bool(compiled)
        self.lock = tuple(lock)
        if self.lock:  # joints held at zero and taken out of the model (grippers, fingers)
            names = list(self.model.names)
            missing = [j for j in self.lock if j not in names]
            if missing:
                raise RobotError(f"lock = {missing}: not joints of {path}; joints: {', '.join(names[1:])}")
            self.model = pin.buildReducedModel(self.model, [self.model.getJointId(j) for j in self.lock],
                                               pin.neutral(self.model))
        if self.model.nq != self.model.nv:
            raise RobotError(f"{path}: only revolute/prismatic joints are supported (nq != nv)")
        if gravity is not None:  # (3,) [m/s^2] in the world frame: [0, 0, 0] for an arm whose own
            # controller compensates its weight (the torque commanded is on top of that)
            g = _finite_vector("gravity", gravity, 3, name or os.path.basename(path))
            self.model.gravity = pin.Motion(g, np.zeros(3))
        self.data = self.model.createData()
        self.path = path
        self.name = name or f"urdf:{os.path.basename(path)}"
        self.description = f"URDF arm {os.path.basename(path)} through pinocchio"
        self.urdf_path = path
        self.n = self.model.nq
        if any(c not in _AXES for c in axes) or not axes or len(set(axes)) != len(axes):
            raise RobotError(f"axes must be distinct letters from 'xyz', got {axes!r}")
        self.axes = [_AXES[c] for c in axes]
        self.pose = bool(pose)
        if up not in _AXES:
            raise RobotError(f"up = {up!r}: the world frame's up axis is one of 'x', 'y', 'z'")
        #: the world frame's up axis: "z" by the URDF convention (REP 103); the two built-in URDFs
        #: of the closed-form arms keep those arms' frames (the Omni's device frame, a planar arm's
        #: plane), "y" up
        self.up = up
        if self.pose and axes != "xyz":
            raise RobotError(f"pose = true is the frame's full pose (x, y, z and the rotation vector); axes must be "
                             f"'xyz' with it, got {axes!r}")
        self.m = 6 if self.pose else len(self.axes)
        self.task_names = ("X", "Y", "Z", "RX", "RY", "RZ") if self.pose else tuple(c.upper() for c in axes)
        self.joint_names = tuple(self.model.names[1:])
        frames = [f.name for f in self.model.frames]
        frame = frame or frames[-1]
        if frame not in frames:
            raise RobotError(f"unknown frame {frame!r} in {path}; frames: {', '.join(frames)}")
        self.frame = frame
        self.fid = self.model.getFrameId(frame)
        self.phi_dyn_names = tuple(
            f"{w}_{body}"
            for body in self.joint_names
            for w in ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
        )
        self._chain_lengths()
        if phi_dyn is not None:  # the bodies' inertial parameters changed (a plant unlike its URDF)
            phi = _finite_vector("phi_dyn", phi_dyn, 10 * (self.model.njoints - 1), self.name)
            for i in range(1, self.model.njoints):
                self.model.inertias[i] = pin.Inertia.FromDynamicParameters(phi[10 * (i - 1) : 10 * i])
            self.data = self.model.createData()
        phi_dyn = np.concatenate(
            [self.model.inertias[i].toDynamicParameters() for i in range(1, self.model.njoints)]
        )
        if limits is None:
            lo = np.array(self.model.lowerPositionLimit, float)
            hi = np.array(self.model.upperPositionLimit, float)
            eff = np.array(self.model.effortLimit, float)
            lo = np.where(np.isfinite(lo) & (lo < hi), lo, -np.pi)
            hi = np.where(np.isfinite(hi) & (lo < hi), hi, np.pi)
            eff = np.where(np.isfinite(eff) & (eff > 0), eff, 1.0)
            limits = Limits(q_min=lo, q_max=hi, tau_max=eff)
        if fd is None:
            fd = np.array(self.model.damping, float)
        if regress_friction is None:  # a URDF that declares joint damping: F_d is part of phi (2.38)
            regress_friction = bool(np.any(np.asarray(fd, float) != 0.0))
        super().__init__(phi_dyn, self._l_nominal, fd, regress_friction, limits)
        self._home = None if home is None else _finite_vector("home", home, self.n, self.name)
        #: R_0, the task frame's orientation at the home pose (the pose task's reference)
        self.R0 = np.array(self._placement(self.home).rotation)
        if self.model_id >= 0:
            self.P = self._pack()  # again, now with R_0

    def _extra(self) -> Array:
        """The chain for robots.serial's kernels (its module docstring), then len(phi_kin)."""
        if self.model_id < 0:
            return np.zeros(0)
        from .serial import pack_chain

        chain = pack_chain(self.model, self._chain, self.fid, self._lengths_at, np.array(self.model.gravity.linear),
                           self.pose, self.axes, getattr(self, "R0", np.eye(3)))
        return np.concatenate([chain, [float(len(self.kin_names))]])

    def replace(self, **changes: Any) -> Robot:
        """A copy with some of fd, regress_friction, limits, gravity, the task options or ``phi_dyn`` (the
        bodies' 10 inertial parameters each, pinocchio's order: a plant heavier than its URDF,
        e.g. a batch's ``plant.scale.m_panda_joint7``) changed. The link lengths ``phi_kin``
        are the file's and cannot change."""
        phi_kin = changes.pop("phi_kin", None)
        if phi_kin is not None and (np.shape(phi_kin) != self.phi_kin.shape or not np.allclose(phi_kin, self.phi_kin)):
            raise RobotError(f"{self.name}: a URDF arm's lengths are the file's (phi_kin = {self.phi_kin.tolist()}); "
                             f"a law may estimate them, a plant cannot change them: got phi_kin = {np.asarray(phi_kin).tolist()}")
        kw: dict[str, Any] = dict(
            path=self.path, frame=self.frame, axes="".join("xyz"[i] for i in self.axes),
            fd=self.fd, regress_friction=self.regress_friction, limits=self.limits, name=self.name, lock=self.lock,
            home=self._home, pose=self.pose, up=self.up, compiled=self.compiled,
            gravity=np.array(self.model.gravity.linear),
        )
        kw.update(changes)
        return UrdfRobot(**kw)

    @property
    def task_units(self) -> tuple[str, ...]:
        return ("m", "m", "m", "rad", "rad", "rad") if self.pose else ("m",) * self.m

    @property
    def home(self) -> Array:
        """The arm's home pose when one was given (a shipped arm's, robots.arms), else the
        middle of each joint's range [rad] (n,)."""
        return self._home.copy() if self._home is not None else super().home

    # -- model ------------------------------------------------------------------------------
    def _placement(self, q: Array) -> Any:
        """The task frame's placement in the world frame at q (a pinocchio SE3)."""
        self._pin.framesForwardKinematics(self.model, self.data, _c(q))
        return self.data.oMf[self.fid]

    def fk(self, q: Array) -> Array:
        """The task x (m,): the frame's position [m] on ``axes``, or [p; phi] with ``pose``."""
        M = self._placement(q)
        if not self.pose:
            return np.array(M.translation)[self.axes]
        return np.concatenate([M.translation, self._pin.log3(self.R0.T @ M.rotation)])  # phi = log(R_0^T R)

    def jacobian(self, q: Array, phi_kin: Array | None = None) -> Array:
        """dx/dtheta (m, n); with ``pose`` the analytic Jacobian [J_v; Jlog(R_0^T R) R^T J_w].
        With ``phi_kin`` (the link lengths, module docstring) the position rows are those of an
        arm with those lengths, J_v column j = z_j x (p - p_j) (Chapter 5's J-hat, (5.4))."""
        pin = self._pin
        J = np.array(pin.computeFrameJacobian(self.model, self.data, _c(q), self.fid, pin.LOCAL_WORLD_ALIGNED))
        if phi_kin is not None:
            J[:3] = self._position_jacobian(_finite_vector("phi_kin", phi_kin, len(self.kin_names), self.name), J[3:])
        if not self.pose:
            return J[:3][self.axes]
        R = self.data.oMf[self.fid].rotation  # updated by computeFrameJacobian
        # d phi/dt = Jlog(R_rel) w_body, w_body = R^T w (R_rel = R_0^T R moves as R_rel [w_body]x)
        return np.vstack([J[:3], pin.Jlog3(self.R0.T @ R) @ R.T @ J[3:]])

    # -- link lengths (module docstring) -----------------------------------------------------
    def _chain_lengths(self) -> None:
        """The offsets along the chain from the base to the task frame that move with a joint:
        their joint ids, directions and nominal lengths (``kin_names``, ``_l_nominal``)."""
        m = self.model
        parent = m.frames[self.fid].parentJoint
        chain = []
        j = parent
        while j > 0:
            chain.append(j)
            j = m.parents[j]
        self._chain = chain[::-1]  # joint ids from the base out
        offsets = [(j, np.array(m.jointPlacements[k].translation), m.names[j])
                   for j, k in zip(self._chain[:-1], self._chain[1:], strict=True)]
        offsets.append((parent, np.array(m.frames[self.fid].placement.translation), m.names[parent]))
        revolute = all(m.joints[j].shortname().startswith("JointModelR") for j in self._chain)
        names: list[str] = []
        dirs: list[Array] = []
        lens: list[float] = []
        where: list[int] = []
        #: where each length sits in the compiled chain (robots.serial): the joint id whose
        #: placement it is, or "task" for the task frame's, -> (index in phi_kin, direction)
        self._lengths_at: dict[Any, tuple[int, Array]] = {}
        children: list[Any] = [*self._chain[1:], "task"]
        if revolute and len(self._chain) == self.n:
            for (j, t, name), child in zip(offsets, children, strict=True):
                length = float(np.linalg.norm(t))
                if length > 1e-9:
                    self._lengths_at[child] = (len(names), t / length)
                    names.append(f"l_{name}")
                    dirs.append(t / length)
                    lens.append(length)
                    where.append(j)
        #: one chain of revolute joints from the base, in the model's order: the compiled
        #: kernels of robots.serial run it (robots.dispatch.SERIAL); any other model runs through
        #: pinocchio from Python
        serial = revolute and self._chain == list(range(1, self.n + 1)) and all(
            m.idx_vs[j] == j - 1 and m.parents[j] == j - 1 for j in self._chain)
        self.model_id = SERIAL if serial and self.compiled else -1
        self.kin_names = tuple(names)
        self._l_nominal = np.array(lens, float)
        self._l_dir = np.array(dirs, float).reshape(-1, 3)
        self._l_joint = where  # the joint frame that carries each length

    def _position_jacobian(self, lengths: Array, Jw: Array) -> Array:
        """J_v (3, n) of the arm with link lengths ``lengths`` [m], at the joint placements of the
        last kinematics pass; ``Jw`` (3, n) the joint axes z_j in the world frame (the
        world-aligned Jacobian's angular rows): column j = z_j x (p - p_j)."""
        d = self.data
        p = np.array(d.oMi[self._chain[0]].translation)  # the first joint's origin: no length moves it
        origins = [p.copy()]
        k = 0
        for i, a in enumerate(self._chain):
            R = np.array(d.oMi[a].rotation)
            if k < len(self._l_joint) and self._l_joint[k] == a:
                p = p + R @ (self._l_dir[k] * lengths[k])
                k += 1
            if i + 1 < len(self._chain):
                origins.append(p.copy())
        J = np.zeros((3, self.n))
        for i, j in enumerate(self._chain):
            c = self.model.idx_vs[j]
            J[:, c] = np.cross(Jw[:, c], p - origins[i])
        return J

    def jacobian_lengths(self, q: Array) -> tuple[Array, Array]:
        """J(q; phi_kin) = J_0 + sum_k phi_kin[k] B_k at q: (J_0 (m, n), B (p_kin, m, n)).

        The Jacobian is affine in the link lengths (module docstring): B_k's position rows have
        column j = z_j x (R_k u_k) for every joint j from the base up to the one that carries
        offset k (zero beyond it), and J_0 holds the orientation rows of a pose task (lengths do
        not move them; zero position rows). One kinematics pass for any number of lengths:
        Chapter 5's gain conditions take the largest ||J_hat||_inf over every corner of the
        projection box through it (:meth:`controllers.robust.RobustLaw.gain_conditions`)."""
        pin = self._pin
        J = np.array(pin.computeFrameJacobian(self.model, self.data, _c(q), self.fid, pin.LOCAL_WORLD_ALIGNED))
        Jw = J[3:]
        d = self.data
        B = np.zeros((len(self.kin_names), 6, self.n))
        at = {a: i for i, a in enumerate(self._chain)}
        for k, a in enumerate(self._l_joint):
            v = np.array(d.oMi[a].rotation) @ self._l_dir[k]
            cols = [self.model.idx_vs[j] for j in self._chain[: at[a] + 1]]
            skew = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
            Bk = np.zeros((3, self.n))
            Bk[:, cols] = -skew @ Jw[:, cols]  # z_j x v = -(v x z_j)
            B[k, :3] = Bk
        J0 = np.zeros((6, self.n))
        if not self.pose:
            return J0[:3][self.axes], B[:, :3][:, self.axes]
        R = d.oMf[self.fid].rotation  # updated by computeFrameJacobian
        J0[3:] = pin.Jlog3(self.R0.T @ R) @ R.T @ Jw
        return J0, B

    def joint_origins(self, q: Array) -> tuple[Array, Array]:
        """Each joint's origin p (n, 3) [m] and axis z (n, 3) in the world frame at q, by
        pinocchio (robots.serial.origins_any is the compiled form): the points of the elbow
        sub-task (controllers.subtasks.ElbowAngle). Revolute joints only."""
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, _c(q))
        p = np.empty((self.n, 3))
        z = np.empty((self.n, 3))
        unit = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}
        for jid in range(1, self.model.njoints):
            joint = self.model.joints[jid]
            name = joint.shortname()
            if not name.startswith("JointModelR"):
                raise RobotError(f"{self.name}: joint {self.model.names[jid]!r} is not revolute ({name})")
            axis = np.array(unit[name] if name in unit else joint.extract().axis, float)
            c = self.model.idx_vs[jid]
            M = self.data.oMi[jid]
            p[c] = np.array(M.translation)
            z[c] = np.array(M.rotation) @ (axis / np.linalg.norm(axis))
        return p, z

    def velocity_regressor(self, q: Array, qd: Array) -> Array:
        """W_j(q, qd) (m, p_kin) with W_j phi_kin = the part of J(q) qd linear in the link
        lengths (all of it on the position rows; zero rows for the pose task's orientation),
        (2.29) and the module docstring: column k = w_k x (R_k u_k)."""
        if not self.kin_names:
            raise RobotError(f"{self.name}: no link lengths (an arm of revolute joints from the base to the task "
                             f"frame has them); the Chapter 5 laws need them")
        pin = self._pin
        q, qd = _c(q), _c(_finite_vector("qd", qd, self.n, self.name))
        Jw = np.array(pin.computeFrameJacobian(self.model, self.data, q, self.fid, pin.LOCAL_WORLD_ALIGNED))[3:]
        d = self.data
        W = np.zeros((6 if self.pose else 3, len(self.kin_names)))
        w = np.zeros(3)
        k = 0
        for j in self._chain:
            c = self.model.idx_vs[j]
            w = w + Jw[:, c] * qd[c]  # the angular velocity of joint j's frame
            if k < len(self._l_joint) and self._l_joint[k] == j:  # a joint carries one length at most
                W[:3, k] = np.cross(w, np.array(d.oMi[j].rotation) @ self._l_dir[k])
                k += 1
        return W if self.pose else W[self.axes]

    def jacobian_dot(self, q: Array, qd: Array) -> Array:
        """dJ/dt (m, n) along theta-dot [1/s per column unit]: pinocchio's for the position task,
        a fourth-order central difference of :meth:`jacobian` along theta-dot for the pose task."""
        if self.pose:
            q, qd = _c(q), _c(qd)
            h = 1e-4 / max(1.0, float(np.abs(qd).max(initial=0.0)))
            J = self.jacobian
            return (8.0 * (J(q + h * qd) - J(q - h * qd)) - (J(q + 2 * h * qd) - J(q - 2 * h * qd))) / (12.0 * h)
        pin = self._pin
        pin.computeJointJacobiansTimeVariation(self.model, self.data, _c(q), _c(qd))
        pin.updateFramePlacements(self.model, self.data)
        dJ = pin.getFrameJacobianTimeVariation(self.model, self.data, self.fid, pin.LOCAL_WORLD_ALIGNED)
        return np.array(dJ[:3])[self.axes]

    def mass(self, q: Array) -> Array:
        M = np.array(self._pin.crba(self.model, self.data, _c(q)))
        return np.triu(M) + np.triu(M, 1).T

    def _h(self, q: Array, w: Array) -> Array:
        """C(q, w) w + G(q) (RNEA with zero acceleration)."""
        return np.array(self._pin.rnea(self.model, self.data, q, w, np.zeros(self.n)))

    def coriolis(self, q: Array, qd: Array) -> Array:
        """The Christoffel-form C(q, qd) (n, n): pinocchio's ``computeCoriolisMatrix``, which is
        that form (equal to the polarization below to rounding, tests/test_robots.py) and one
        pass instead of 2n RNEA calls (about 5 us against 55 us on the UR5 here)."""
        return np.array(self._pin.computeCoriolisMatrix(self.model, self.data, _c(q), _c(qd)))

    def coriolis_polarized(self, q: Array, qd: Array) -> Array:
        """C(q, qd) by polarization of h(w) = C(q, w) w (module docstring): column j is
        (h(qd + e_j) - h(qd - e_j)) / 4, from RNEA; the reference :meth:`coriolis` is tested against."""
        q, qd = _c(q), _c(qd)
        C = np.empty((self.n, self.n))
        for j in range(self.n):
            e = np.zeros(self.n)
            e[j] = 1.0
            C[:, j] = 0.25 * (self._h(q, qd + e) - self._h(q, qd - e))
        return C

    def gravity(self, q: Array) -> Array:
        return np.array(self._pin.computeGeneralizedGravity(self.model, self.data, _c(q)))

    def potential(self, q: Array) -> float:
        return float(self._pin.computePotentialEnergy(self.model, self.data, _c(q)))

    def regressor(self, q: Array, qd: Array, v: Array, a: Array) -> Array:
        pin = self._pin
        q, qd, v, a = _c(q), _c(qd), _c(v), _c(a)
        z = np.zeros(self.n)
        Yp = lambda w, acc: np.array(pin.computeJointTorqueRegressor(self.model, self.data, q, w, acc))  # noqa: E731
        Y = Yp(z, a) + 0.25 * (Yp(qd + v, z) - Yp(qd - v, z))
        return np.hstack([Y, np.diag(qd)]) if self.regress_friction else Y

    def forward_dynamics(self, q: Array, qd: Array, tau: Array) -> Array:
        q, qd = _c(q), _c(qd)
        tau = _finite_vector("tau", tau, self.n, self.name) - self.fd * qd
        return np.array(self._pin.aba(self.model, self.data, q, qd, tau))

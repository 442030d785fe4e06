"""Reference trajectories x_d(t) with derivatives, evaluated by compiled code (controllers.traj_kernels).

Calling a trajectory, ``traj(t)``, returns an array (4, m): x_d, dx_d/dt, d2x_d/dt2 and
d3x_d/dt3 [m, m/s, m/s^2, m/s^3]. Laws take the rows they need.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import traj_kernels as _traj


class TrajectoryError(ValueError):
    """A bad trajectory specification: names the field and the value."""


class Trajectory:
    kind: int
    R: np.ndarray
    m: int
    description: str = ""

    def __call__(self, t: float) -> np.ndarray:
        return _traj.traj_eval(self.kind, self.R, float(t))

    def kernel_params(self) -> tuple[int, np.ndarray]:
        """(kind, packed coefficients R) for compiled code (``controllers.traj_kernels.traj_eval``)."""
        return self.kind, np.ascontiguousarray(self.R, float)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} m={self.m} {self.description}>"


class Sines(Trajectory):
    """x_i(t) = c_i + sum_k a_k sin(w_k t + ph_k) (1 - exp(-lam_k t)) (lam_k = 0: no ramp).

    constants: (m,) [m]; terms: (axis, a [m], w [rad/s], ph [rad], lam [1/s]) tuples.
    """

    kind = _traj.SINES

    def __init__(self, constants: Sequence[float], terms: Sequence[Sequence[float]], description: str = ""):
        c = np.asarray(constants, float)
        if c.ndim != 1 or not np.all(np.isfinite(c)):
            raise TrajectoryError(f"constants must be a finite vector, got {constants!r}")
        rows = []
        for i, term in enumerate(terms):
            if len(term) != 5 or not np.all(np.isfinite(np.asarray(term, float))):
                raise TrajectoryError(f"terms[{i}] must be finite (axis, a, w, ph, lam), got {term!r}")
            ax, lam = term[0], term[4]
            if int(ax) != ax or not 0 <= ax < len(c):
                raise TrajectoryError(f"terms[{i}] axis {ax!r} must be an integer in [0, {len(c) - 1}]")
            if lam < 0:
                raise TrajectoryError(f"terms[{i}] lam must be >= 0, got {lam!r}")
            rows.append([float(v) for v in term])
        self.m = len(c)
        self.R = np.concatenate([[self.m, len(rows)], c, np.asarray(rows, float).reshape(-1)])
        self.description = description


    @property
    def constants(self) -> np.ndarray:
        """c (m,) [m]."""
        return self.R[2 : 2 + self.m].copy()

    @property
    def terms(self) -> np.ndarray:
        """(K, 5): the rows (axis, a, w, ph, lam)."""
        return self.R[2 + self.m :].reshape(-1, 5).copy()


def in_plane(planar: Sines, origin: Sequence[float], u: Sequence[float], v: Sequence[float], m: int = 3) -> Sines:
    """A planar trajectory (X, Y) carried into a plane of 3D space: x_d = origin + X u + Y v
    (3,) [m], with u, v (3,) orthonormal (the plane's axes) and origin (3,) [m] where the plane
    trajectory's (0, 0) lands. It stays a sum of ramped sines (each term along each axis of
    space that u or v has a share of), so the compiled trajectory kernel evaluates it. m = 6:
    three zeros follow (a pose task's orientation held at its reference, robots/urdf.py)."""
    if planar.m != 2:
        raise TrajectoryError(f"only a planar trajectory (2 coordinates) can be carried into a plane; this one has {planar.m}")
    o, a, b = (np.asarray(w, float) for w in (origin, u, v))
    for name, w in (("origin", o), ("u", a), ("v", b)):
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise TrajectoryError(f"{name} = {np.asarray(w).tolist()}: allowed: three finite numbers")
    if abs(np.linalg.norm(a) - 1) > 1e-9 or abs(np.linalg.norm(b) - 1) > 1e-9 or abs(a @ b) > 1e-9:
        raise TrajectoryError(f"u = {a.tolist()}, v = {b.tolist()}: allowed: two orthonormal vectors (unit length, "
                              f"u . v = 0, to 1e-9), the plane's axes")
    if m not in (3, 6):
        raise TrajectoryError(f"m = {m}: allowed: 3 (a position) or 6 (a pose)")
    c2 = planar.constants
    c = np.zeros(m)
    c[:3] = o + c2[0] * a + c2[1] * b
    rows = [(k, amp * (a if int(ax) == 0 else b)[k], w, ph, lam)
            for ax, amp, w, ph, lam in planar.terms for k in range(3) if (a if int(ax) == 0 else b)[k] != 0.0]
    return Sines(c.tolist(), rows, f"{planar.description} in the plane origin {o.tolist()}, u {a.tolist()}, v {b.tolist()}")


class PiecewisePolynomial(Trajectory):
    """x_d(t) from polynomial pieces: breaks (K+1,) [s], coefficients (K, deg+1, m), highest
    power first, in powers of (t - break_k). Held constant outside the breaks."""

    kind = _traj.PPOLY

    def __init__(self, breaks: Sequence[float] | np.ndarray, coeffs: np.ndarray, description: str = ""):
        br = np.asarray(breaks, float)
        c = np.asarray(coeffs, float)
        if c.ndim != 3 or br.shape != (c.shape[0] + 1,) or np.any(np.diff(br) <= 0):
            raise TrajectoryError("breaks must increase and have one more entry than coefficient pieces")
        if not (np.all(np.isfinite(br)) and np.all(np.isfinite(c))):
            raise TrajectoryError("breaks and coefficients must be finite")
        self.m = c.shape[2]
        self.R = np.concatenate([[self.m, c.shape[0], c.shape[1] - 1], br, c.reshape(-1)])
        self.description = description


def min_jerk(waypoints: Sequence[Sequence[float]] | Sequence[np.ndarray], times: Sequence[float]) -> PiecewisePolynomial:
    """Minimum-jerk moves through waypoints (m,) at the given times [s], at rest at each one.

    Each segment is x = x0 + (x1 - x0)(10 s^3 - 15 s^4 + 6 s^5), s = (t - t0)/(t1 - t0).
    """
    W = np.asarray(waypoints, float)
    T = np.asarray(times, float)
    if W.ndim != 2 or len(W) < 2 or T.shape != (len(W),):
        raise TrajectoryError("min_jerk needs at least two waypoints (m,) and one time per waypoint")
    if np.any(np.diff(T) <= 0):
        raise TrajectoryError(f"waypoint times must increase, got {list(T)}")
    coeffs = np.zeros((len(W) - 1, 6, W.shape[1]))
    for k in range(len(W) - 1):
        d = T[k + 1] - T[k]
        dx = W[k + 1] - W[k]
        # powers 5..0 of (t - t0)
        coeffs[k, 0] = 6 * dx / d**5
        coeffs[k, 1] = -15 * dx / d**4
        coeffs[k, 2] = 10 * dx / d**3
        coeffs[k, 5] = W[k]
    return PiecewisePolynomial(T, coeffs, "minimum-jerk through waypoints")


def move_to(start: np.ndarray, t0: float, target: Sequence[float] | np.ndarray, duration: float) -> PiecewisePolynomial:
    """A move from a reference's state at t0 [s] to ``target`` (m,), at rest ``duration`` [s]
    later, and held there: the degree-7 polynomial in tau = t - t0 whose value and first three
    derivatives equal ``start`` (4, m) (x_d, its velocity, acceleration and jerk at t0, as a
    trajectory returns them) at tau = 0 and (target, 0, 0, 0) at tau = duration. So a new target
    taken mid-move (a dragged handle) leaves x_d and its derivatives continuous up to the
    third, which the laws of Chapters 3-6 use (r_a-dot takes d3x_d/dt3)."""
    s = np.asarray(start, float)
    x1 = np.asarray(target, float)
    T = float(duration)
    if s.ndim != 2 or s.shape[0] != 4 or x1.shape != (s.shape[1],):
        raise TrajectoryError(f"move_to needs a start (4, m) and a target (m,), got {s.shape} and {x1.shape}")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(x1)) and np.isfinite(T) and T > 0):
        raise TrajectoryError("move_to needs a finite start and target and a duration > 0")
    c = np.zeros((8, s.shape[1]))  # powers 0..7 of tau
    c[0], c[1], c[2], c[3] = s[0], s[1], s[2] / 2.0, s[3] / 6.0
    # the end conditions on the powers 4..7: d^r/dtau^r of sum_k c_k tau^k at T, r = 0..3
    k = range(4, 8)
    A = np.array([[_falling(kk, r) * T ** (kk - r) for kk in k] for r in range(4)])
    head = np.array([[_falling(kk, r) * T ** (kk - r) if kk >= r else 0.0 for kk in range(4)] for r in range(4)])
    rhs = np.vstack([x1, np.zeros((3, len(x1)))]) - head @ c[:4]
    c[4:] = np.linalg.solve(A, rhs)
    return PiecewisePolynomial([t0, t0 + T], c[::-1][None], f"a move to {np.round(x1, 4).tolist()} in {T:g} s")


def _falling(k: int, r: int) -> float:
    """k (k - 1) ... (k - r + 1): the factor of d^r/dtau^r tau^k = falling(k, r) tau^(k - r)."""
    out = 1.0
    for i in range(r):
        out *= k - i
    return out


def read_numeric_csv(path: str | Path, what: str, error: type[ValueError] = ValueError) -> np.ndarray:
    """The rows after the header of a CSV of numbers (``#`` lines skipped), as a 2-D array.

    Raises ``error`` naming the file when it cannot be read or a row is not numbers. ``what``
    names the file's role in the messages (e.g. "trajectory CSV")."""
    path = Path(path)
    rows: list[tuple[int, list[str]]] = []  # (line number, fields)
    try:
        with path.open(newline="") as fh:
            reader = csv.reader(fh)
            for r in reader:
                if r and not r[0].lstrip().startswith("#"):
                    rows.append((reader.line_num, r))
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, csv.Error):
        raise error(f"{path}: not a text CSV file (expected a header, then rows of numbers)") from None
    out = []
    for line, r in rows[1:]:
        try:
            out.append([float(v) for v in r])
        except ValueError:
            # the message names the line and what was expected, never the file's contents (a
            # server must not show a client what a file it was asked to read holds)
            raise error(f"{path}, line {line}: expected numbers in every column") from None
    if len({len(r) for r in out}) > 1:
        raise error(f"{path}: every row after the header must have the same number of columns")
    return np.array(out, float)


def from_csv(path: str | Path) -> PiecewisePolynomial:
    """A cubic spline (scipy, not-a-knot) through samples in a CSV with columns t, x1, ..., xm."""
    from scipy.interpolate import CubicSpline

    path = Path(path)
    data = read_numeric_csv(path, "trajectory CSV", TrajectoryError)
    if data.ndim != 2 or data.shape[0] < 4 or data.shape[1] < 2:
        raise TrajectoryError(f"{path}: need a header and at least 4 rows of t, x1, ...")
    if not np.all(np.isfinite(data)):
        raise TrajectoryError(f"{path}: non-finite values")
    sp = CubicSpline(data[:, 0], data[:, 1:], axis=0)
    coeffs = np.transpose(sp.c, (1, 0, 2))  # (deg+1, K, m) -> (K, deg+1, m)
    return PiecewisePolynomial(sp.x, coeffs, f"cubic spline of {path.name}")


# -- the thesis trajectories ---------------------------------------------------------------
HALF_PI = 0.5 * np.pi


def thesis_3_40() -> Sines:
    """(3.40): X = 0.02 sin(0.1 t), Y = 0.15 - 0.02 cos(0.1 t) [m]."""
    return Sines([0.0, 0.15], [(0, 0.02, 0.1, 0.0, 0.0), (1, -0.02, 0.1, HALF_PI, 0.0)], "(3.40)")


def thesis_4_27() -> Sines:
    """(4.27): X = 0.017 + 0.02 sin(0.1 t)(1 - e^-0.1t), Y = 0.1905 - 0.02 cos(0.1 t)(1 - e^-0.1t)."""
    return Sines([0.017, 0.1905], [(0, 0.02, 0.1, 0.0, 0.1), (1, -0.02, 0.1, HALF_PI, 0.1)], "(4.27)")


def thesis_5_39() -> Sines:
    """(5.39): X = 0.05 (1 - e^-0.05t), Y = -0.01 - 0.02 cos(0.05 t), Z = -0.01 - 0.02 sin(0.05 t) [m]."""
    return Sines(
        [0.0, -0.01, -0.01],
        [(0, 0.05, 0.0, HALF_PI, 0.05), (1, -0.02, 0.05, HALF_PI, 0.0), (2, -0.02, 0.05, 0.0, 0.0)],
        "(5.39)",
    )


def thesis_6_11() -> Sines:
    """(6.11): Y = -0.08 - 0.02 cos(0.1 t), Z = -0.04 + 0.02 sin(0.1 t) [m]."""
    return Sines([-0.08, -0.04], [(0, -0.02, 0.1, HALF_PI, 0.0), (1, 0.02, 0.1, 0.0, 0.0)], "(6.11)")

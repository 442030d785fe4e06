"""Simulation results: the recorded time series, their summary and their files (CSV, .mat)."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

Array = np.ndarray


@dataclasses.dataclass
class SimResult:
    """Recorded samples of one run (N samples).

    t (N,) [s]; q, qd (N, n) [rad], [rad/s]; tau (N, n) applied torque [N m]; tau_cmd (N, n)
    the law's torque before saturation; z (N, n_z) law state; x (N, m) task position [m];
    ref (N, d) the reference value (row 0 of the law's reference); diag: name -> (N, ...) arrays.
    info: robot, law, mode, method, dt, rate, steps, wall_time_s.
    """

    t: Array
    q: Array
    qd: Array
    tau: Array
    tau_cmd: Array
    z: Array
    x: Array
    ref: Array
    diag: dict[str, Array]
    info: dict[str, Any]
    joint_names: tuple[str, ...] = ()
    task_names: tuple[str, ...] = ()
    state_names: tuple[str, ...] = ()
    #: the unit of each task coordinate ("m", or "rad" for a pose task's rotation vector)
    task_units: tuple[str, ...] = ()

    @staticmethod
    def recorder(robot: Any, law: Any, opts: Any, **info: Any) -> _Recorder:
        return _Recorder(robot, law, opts, info)

    def head(self, k: int) -> SimResult:
        """The first ``k`` samples (e.g. a run cut where a stop rule first held)."""
        return dataclasses.replace(
            self, t=self.t[:k], q=self.q[:k], qd=self.qd[:k], tau=self.tau[:k], tau_cmd=self.tau_cmd[:k],
            z=self.z[:k], x=self.x[:k], ref=self.ref[:k], diag={n: v[:k] for n, v in self.diag.items()},
            info=dict(self.info))

    def columns(self) -> dict[str, Array]:
        """Flat named columns (one per scalar signal), in a stable order."""
        cols: dict[str, Array] = {"t": self.t}
        for key, arr, names in (
            ("q", self.q, self.joint_names), ("qd", self.qd, self.joint_names),
            ("tau", self.tau, self.joint_names), ("tau_cmd", self.tau_cmd, self.joint_names),
            ("x", self.x, self.task_names), ("ref", self.ref, None), ("z", self.z, self.state_names),
        ):
            for j in range(arr.shape[1] if arr.ndim == 2 else 0):
                label = names[j] if names and j < len(names) else str(j)
                cols[f"{key}.{label}"] = arr[:, j]
        for key, arr in self.diag.items():
            a = arr.reshape(len(self.t), -1)
            if a.shape[1] == 1:
                cols[key] = a[:, 0]
            else:
                for j in range(a.shape[1]):
                    cols[f"{key}.{j}"] = a[:, j]
        return cols

    def to_csv(self, path: str | Path) -> Path:
        path = Path(path)
        cols = self.columns()
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(list(cols))
            data = np.column_stack(list(cols.values())).astype(float, copy=False)
            # repr of a Python float: the shortest text that reads back to the same double
            fh.writelines(",".join(map(repr, row)) + "\r\n" for row in data.tolist())  # as csv.writer ends lines
        return path

    def to_mat(self, path: str | Path) -> Path:
        from scipy.io import savemat

        path = Path(path)
        d = {
            "t": self.t, "q": self.q, "qd": self.qd, "tau": self.tau, "tau_cmd": self.tau_cmd,
            "z": self.z, "x": self.x, "ref": self.ref,
            "info": json.dumps(self.info, default=str),
        }
        for k, v in self.diag.items():
            d["diag_" + "".join(c if c.isalnum() else "_" for c in k)] = v
        savemat(path, d, do_compression=True)
        return path


class _Recorder:
    """Collects samples during a run; ``finish`` turns them into a :class:`SimResult`."""

    def __init__(self, robot: Any, law: Any, opts: Any, info: dict[str, Any]):
        self.robot, self.law = robot, law
        self.rows: dict[str, list[Any]] = {k: [] for k in ("t", "q", "qd", "z", "tau", "tau_cmd", "x", "ref")}
        self.diag: dict[str, list[Any]] = {}
        self.info = {"robot": robot.name, "law": law.name, "method": opts.method, **info}

    def add(self, t: float, q: Array, qd: Array, z: Array, out: Any, applied: Array, ref: Array) -> None:
        r = self.rows
        r["t"].append(t)
        r["q"].append(np.array(q))
        r["qd"].append(np.array(qd))
        r["z"].append(np.array(z))
        r["tau"].append(np.array(applied))
        r["tau_cmd"].append(np.array(out.tau, float))
        r["x"].append(self.robot.fk(q))
        r["ref"].append(np.array(ref[0], float))
        for k, v in out.diag.items():
            self.diag.setdefault(k, []).append(np.asarray(v, float))

    def finish(self, wall: float) -> SimResult:
        r = self.rows
        n, m = self.robot.n, self.robot.m
        stack = lambda key, w: np.array(r[key], float).reshape(len(r["t"]), w)  # noqa: E731
        diag = {}
        for k, v in self.diag.items():
            if len(v) == len(r["t"]):
                diag[k] = np.array(v, float)
        info = dict(self.info, samples=len(r["t"]), wall_time_s=wall)
        return SimResult(
            t=np.array(r["t"], float), q=stack("q", n), qd=stack("qd", n), tau=stack("tau", n),
            tau_cmd=stack("tau_cmd", n), z=stack("z", self.law.n_z), x=stack("x", m),
            ref=np.array(r["ref"], float).reshape(len(r["t"]), -1) if r["ref"] else np.zeros((0, 0)),
            diag=diag, info=info,
            joint_names=tuple(self.robot.joint_names), task_names=tuple(self.robot.task_names),
            state_names=tuple(self.law.state_names()), task_units=tuple(getattr(self.robot, "task_units", ())),
        )


def run_summary(scenario: str, res: SimResult, wall: float, law: Any = None) -> dict[str, Any]:
    """A single-arm run's summary, the keys of ``teletune run --json``: the task error's final,
    rms and largest norm [m] (a pose task: of its [m] and [rad] coordinates together), the sub-task's final norm (None without sub-tasks), the largest
    torque [N m], the steps, the simulated and wall times [s] and the engine."""
    e = np.atleast_2d(res.diag["e"].T).T if "e" in res.diag else np.zeros((len(res.t), 1))
    en = np.linalg.norm(e, axis=1)
    ys = res.diag.get("ys") if getattr(law, "subtasks", ()) else None
    ys_final = None if ys is None else float(np.linalg.norm(np.atleast_1d(ys[-1])))
    dt = float(res.info.get("dt", 0.0))
    return {
        "scenario": scenario,
        "e_final": float(en[-1]),
        "e_rms": float(np.sqrt(np.mean(en**2))),
        "e_max": float(en.max()),
        "ys_final": ys_final,
        "tau_max": float(np.abs(res.tau).max()),
        "steps": round(res.t[-1] / dt) if dt else len(res.t) - 1,
        "sim_time_s": float(res.t[-1]),
        "wall_time_s": wall,
        "engine": res.info.get("engine"),
    }

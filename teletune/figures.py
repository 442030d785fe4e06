"""PNG figures of a simulation result (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.patches
import matplotlib.pyplot as plt

from sim import SimResult


def _save(fig, path: Path) -> Path:
    """Writes the PNG under a temporary name and renames it: a figure file is whole or absent
    (a background drawer may be read while it works, teletune.figure_job)."""
    fig.tight_layout()
    part = path.with_name(path.name + ".part")
    fig.savefig(part, dpi=110, format="png")
    plt.close(fig)
    os.replace(part, path)
    return path


def _unit(res: SimResult, j: int) -> str:
    """Task coordinate j's unit: "m", or "rad" for a pose task's rotation vector."""
    return res.task_units[j] if j < len(res.task_units) else "m"


def joint_figures(res: SimResult, out: Path, title: str) -> list[Path]:
    """Joint positions, joint torques and the end-effector path; returns the written files."""
    out.mkdir(parents=True, exist_ok=True)
    files = []
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for j, name in enumerate(res.joint_names):
        ax.plot(res.t, res.q[:, j], label=name)
    ax.set(xlabel="time [s]", ylabel="joint position [rad]", title=f"{title}: joint positions")
    ax.grid(alpha=0.3)
    ax.legend()
    files.append(_save(fig, out / "joints.png"))

    fig, ax = plt.subplots(figsize=(7, 3.6))
    for j, name in enumerate(res.joint_names):
        ax.plot(res.t, res.tau[:, j], label=f"tau {name}")
    ax.set(xlabel="time [s]", ylabel="joint torque [N m]", title=f"{title}: applied torques")
    ax.grid(alpha=0.3)
    ax.legend()
    files.append(_save(fig, out / "torques.png"))

    fig, ax = plt.subplots(figsize=(4.8, 4.4))
    a, b = (0, 1) if res.x.shape[1] >= 2 else (0, 0)
    ax.plot(res.x[:, a], res.x[:, b], label="end-effector path")
    ax.plot(res.x[0, a], res.x[0, b], "o", label="start")
    ax.plot(res.x[-1, a], res.x[-1, b], "s", label="end")
    ax.set(xlabel=f"{res.task_names[a]} [{_unit(res, a)}]", ylabel=f"{res.task_names[b]} [{_unit(res, b)}]",
           title=f"{title}: task space")
    ax.axis("equal")
    ax.grid(alpha=0.3)
    ax.legend()
    files.append(_save(fig, out / "task_path.png"))
    return files


def task_figures(res: SimResult, out: Path, title: str, law: object) -> list[Path]:
    """Figures mirroring the thesis's for a task-space study: task errors, torques, joints,
    desired vs actual trajectory, parameter estimates (adaptive laws), sub-task function."""
    out.mkdir(parents=True, exist_ok=True)
    files = joint_figures(res, out, title)
    e = np.atleast_2d(res.diag["e"].T).T
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for j, name in enumerate(res.task_names[: e.shape[1]]):
        ax.plot(res.t, e[:, j] * 1e3, label=f"e_{name} [m{_unit(res, j)}]")
    units = sorted({f"m{_unit(res, j)}" for j in range(e.shape[1])}, reverse=True)
    ax.set(xlabel="time [s]", ylabel=f"task error [{', '.join(units)}]", title=f"{title}: task-space tracking error e(t)")
    ax.grid(alpha=0.3)
    ax.legend()
    files.append(_save(fig, out / "task_error.png"))

    m = res.x.shape[1]
    fig, axs = plt.subplots(m, 1, figsize=(7, 2.2 * m), sharex=True, squeeze=False)
    axes = list(axs[:, 0])
    for j, ax in enumerate(axes):
        ax.plot(res.t, res.ref[:, j], "--", label="desired")
        ax.plot(res.t, res.x[:, j], label="actual")
        ax.set(ylabel=f"{res.task_names[j]} [{_unit(res, j)}]")
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[0].set_title(f"{title}: desired and actual task-space trajectories")
    axes[-1].set_xlabel("time [s]")
    files.append(_save(fig, out / "desired_vs_actual.png"))

    if "ys" in res.diag:
        ys = np.atleast_2d(res.diag["ys"].T).T
        fig, ax = plt.subplots(figsize=(7, 3.2))
        for j in range(ys.shape[1]):
            ax.plot(res.t, ys[:, j], label=f"y_s{j + 1}" if ys.shape[1] > 1 else "y_s")
        ax.set(xlabel="time [s]", ylabel="sub-task function y_s", title=f"{title}: sub-task function")
        ax.grid(alpha=0.3)
        ax.legend()
        files.append(_save(fig, out / "subtask.png"))

    if "e_hat" in res.diag:  # Ch6, Figure 6.2: tracking error against its observer
        eh = np.atleast_2d(res.diag["e_hat"].T).T
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for j, name in enumerate(res.task_names[: eh.shape[1]]):
            ax.plot(res.t, e[:, j] * 1e3, label=f"e_{name}")
            ax.plot(res.t, eh[:, j] * 1e3, "--", label=f"observed e_{name}")
        ax.set(xlabel="time [s]", ylabel="error [mm]", title=f"{title}: tracking error vs observed error")
        ax.grid(alpha=0.3)
        ax.legend()
        files.append(_save(fig, out / "observer.png"))

    if "phi_j_hat" in res.diag:  # Ch5: the link-length estimates (5.16)-(5.18), the model's lengths dashed
        ph = np.atleast_2d(res.diag["phi_j_hat"].T).T
        robot = getattr(law, "robot", None)
        names = tuple(getattr(robot, "kin_names", ())) or tuple(f"phi_j{j + 1}" for j in range(ph.shape[1]))
        nominal = getattr(robot, "phi_kin", None)
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for j in range(ph.shape[1]):
            (line,) = ax.plot(res.t, ph[:, j] * 1e3, label=f"{names[j]} estimate")
            if nominal is not None and len(nominal) == ph.shape[1]:
                ax.axhline(nominal[j] * 1e3, ls="--", lw=0.8, color=line.get_color())
        ax.set(xlabel="time [s]", ylabel="length [mm]",
               title=f"{title}: link-length estimates (dashed: the model's lengths)")
        ax.grid(alpha=0.3)
        ax.legend(ncol=2, fontsize=8)
        files.append(_save(fig, out / "estimates.png"))
    elif res.z.shape[1] > 0 and "e_hat" not in res.diag:
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for j, name in enumerate(res.state_names):
            ax.plot(res.t, res.z[:, j], label=name)
        many = len(res.state_names) > 16  # a 7-DOF arm's 70 inertial parameters: no room for their names
        ax.set(xlabel="time [s]", ylabel="estimate",
               title=f"{title}: parameter estimates" + (f" ({len(res.state_names)}; names in the CSV)" if many else ""))
        ax.grid(alpha=0.3)
        if not many:
            ax.legend(ncol=2, fontsize=8)
        files.append(_save(fig, out / "estimates.png"))
    return files


def teleop_figures(res: SimResult, out: Path, title: str, setup: object) -> list[Path]:
    """Figures mirroring 7.2-7.4 and 8.1-8.6 for a teleoperation run, plus the port energies.

    The master's end-effector is drawn in the slave's frame (through the task mapping), so
    coordinated arms overlap."""
    out.mkdir(parents=True, exist_ok=True)
    pair, law = setup.pair, setup.law  # type: ignore[attr-defined]
    k = pair.master.m
    x1 = law._xoff + res.x[:, :k] @ law._Amap.T
    x2 = res.x[:, k:]
    names = pair.slave.task_names
    files = []
    fig, axs = plt.subplots(k, 1, figsize=(7, 2.2 * k), sharex=True, squeeze=False)
    for j, ax in enumerate(axs[:, 0]):
        ax.plot(res.t, x1[:, j], label="master (mapped)")
        ax.plot(res.t, x2[:, j], "--", label="slave")
        ax.set(ylabel=f"{names[j]} [m]")
        ax.grid(alpha=0.3)
    axs[0, 0].legend()
    axs[0, 0].set_title(f"{title}: end-effector positions (Figures 7.2 / 8.1)")
    axs[-1, 0].set_xlabel("time [s]")
    files.append(_save(fig, out / "ee_positions.png"))

    fig, ax = plt.subplots(figsize=(5.2, 4.6))
    ax.plot(x1[:, 0], x1[:, 1], label="master (mapped)")
    ax.plot(x2[:, 0], x2[:, 1], "--", label="slave")
    ax.plot(x2[0, 0], x2[0, 1], "o", label="start")
    env = getattr(setup, "environment", None)
    for name, w in (env.walls.items() if env is not None else []):
        if hasattr(w, "center"):
            c, h = w.center, w.half
            ax.add_patch(matplotlib.patches.Rectangle((c[0] - h[0], c[1] - h[1]), 2 * h[0], 2 * h[1],
                                                      alpha=0.2, color="grey", label=f"wall {name}"))
    lo = np.minimum(x1.min(axis=0), x2.min(axis=0))
    hi = np.maximum(x1.max(axis=0), x2.max(axis=0))
    pad = 0.15 * float(np.max(hi - lo) + 1e-3)
    ax.set(xlim=(lo[0] - pad, hi[0] + pad), ylim=(lo[1] - pad, hi[1] + pad),
           xlabel=f"{names[0]} [m]", ylabel=f"{names[1]} [m]", title=f"{title}: paths (Figure 8.2)")
    ax.set_aspect("equal", adjustable="box")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    files.append(_save(fig, out / "ee_paths.png"))

    xE = np.atleast_2d(res.diag["xE"].T).T
    fig, ax = plt.subplots(figsize=(7, 3.4))
    for j in range(xE.shape[1]):
        ax.plot(res.t, xE[:, j] * 1e3, label=f"x_E {names[j]}")
    ax.set(xlabel="time [s]", ylabel="x_E [mm]", title=f"{title}: shape system x_E = x_1 - x_2 (Figures 7.3 / 8.3)")
    ax.grid(alpha=0.3)
    ax.legend()
    files.append(_save(fig, out / "shape.png"))

    fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for ax, (lo_j, hi_j, who) in zip(axs, ((0, pair.n1, "master"), (pair.n1, pair.n, "slave")), strict=True):
        for j in range(lo_j, hi_j):
            ax.plot(res.t, res.tau[:, j], label=res.joint_names[j])
        ax.set(ylabel=f"{who} torque [N m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axs[0].set_title(f"{title}: control torques (Figures 7.4 / 8.4)")
    axs[1].set_xlabel("time [s]")
    files.append(_save(fig, out / "torques.png"))

    fig, ax = plt.subplots(figsize=(7, 3.4))
    for j in range(pair.n1, pair.n):
        ax.plot(res.t, res.q[:, j], label=res.joint_names[j])
    ax.set(xlabel="time [s]", ylabel="joint position [rad]", title=f"{title}: slave joints (Figure 8.5)")
    ax.grid(alpha=0.3)
    ax.legend()
    files.append(_save(fig, out / "slave_joints.png"))

    fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for j in range(pair.n1):
        axs[0].plot(res.t, res.diag["tau_op"][:, j], label=f"applied {res.joint_names[j]}")
        if "tau_f_hat" in res.diag:
            axs[0].plot(res.t, res.diag["tau_f_hat"][:, j], "--", label=f"observer {res.joint_names[j]}")
    axs[0].set(ylabel="human torque [N m]", title=f"{title}: human force and its estimate, environment force (Figure 8.6)")
    fe = np.atleast_2d(res.diag["f_env"].T).T
    for j in range(fe.shape[1]):
        axs[1].plot(res.t, fe[:, j], label=f"f_env {names[j]}")
    axs[1].set(xlabel="time [s]", ylabel="environment force [N]")
    for ax in axs:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    files.append(_save(fig, out / "forces.png"))

    fig, ax = plt.subplots(figsize=(7, 3.4))
    ax.plot(res.t, res.diag["E_op"] * 1e3, label="operator -> master")
    ax.plot(res.t, res.diag["E_env"] * 1e3, label="environment -> slave")
    ax.set(xlabel="time [s]", ylabel="energy [mJ]", title=f"{title}: port energies (passivity observers)")
    ax.grid(alpha=0.3)
    ax.legend()
    files.append(_save(fig, out / "energy.png"))
    return files


def delay_figure(runs: list[tuple[str, SimResult]], out: Path, title: str) -> Path:
    """x_E and the operator's port energy for runs over channels with different delays."""
    fig, axs = plt.subplots(2, 1, figsize=(7, 5.4), sharex=True)
    for label, res in runs:
        axs[0].semilogy(res.t, np.maximum(res.diag["xE_norm"], 1e-9) * 1e3, label=label)
        axs[1].plot(res.t, res.diag["E_op"] * 1e3, label=label)
    axs[0].set(ylabel="|x_E| [mm]", title=f"{title}: what channel delay does")
    axs[1].set(xlabel="time [s]", ylabel="operator energy in [mJ]")
    for ax in axs:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    out.mkdir(parents=True, exist_ok=True)
    return _save(fig, out / "delay.png")

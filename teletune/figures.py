"""PNG figures of a simulation result (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from sim import SimResult


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    ax.set(xlabel=f"{res.task_names[a]} [m]", ylabel=f"{res.task_names[b]} [m]", title=f"{title}: task space")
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
        ax.plot(res.t, e[:, j] * 1e3, label=f"e_{name}")
    ax.set(xlabel="time [s]", ylabel="task error [mm]", title=f"{title}: task-space tracking error e(t)")
    ax.grid(alpha=0.3)
    ax.legend()
    files.append(_save(fig, out / "task_error.png"))

    m = res.x.shape[1]
    fig, axs = plt.subplots(m, 1, figsize=(7, 2.2 * m), sharex=True, squeeze=False)
    axes = list(axs[:, 0])
    for j, ax in enumerate(axes):
        ax.plot(res.t, res.ref[:, j], "--", label="desired")
        ax.plot(res.t, res.x[:, j], label="actual")
        ax.set(ylabel=f"{res.task_names[j]} [m]")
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

    if res.z.shape[1] > 0 and "e_hat" not in res.diag:
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for j, name in enumerate(res.state_names):
            ax.plot(res.t, res.z[:, j], label=name)
        ax.set(xlabel="time [s]", ylabel="estimate", title=f"{title}: parameter estimates")
        ax.grid(alpha=0.3)
        ax.legend(ncol=2, fontsize=8)
        files.append(_save(fig, out / "estimates.png"))
    return files

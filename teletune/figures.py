"""PNG figures of a simulation result (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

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

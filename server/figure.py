"""One summary figure (PNG) of a recorded experiment, for the landing page: the task error
(or the coordination error x_E of a teleoperation run), the joint torques and the loop's
missed ticks against time, read from its MCAP recording. Written once per finished
experiment, beside its recording (``summary.png``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import recording

#: the most samples drawn per line (a long run is decimated for the figure only)
POINTS = 4000


def summary_png(path: str | Path, out: str | Path, title: str) -> Path:
    """Draw the figure of the recording at ``path`` into ``out`` (a PNG) and return ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = recording.info(path)
    L = rec.layout
    rows = recording.read_all(path)
    if not len(rows):
        raise ValueError(f"{path}: the recording has no samples")
    rows = rows[:: max(1, len(rows) // POINTS)]
    t = rows[:, L.index("t")]
    err = "diag.e" if "diag.e" in L else ("xE" if "xE" in L else None)
    fig, axes = plt.subplots(3, 1, figsize=(7.0, 6.0), sharex=True, constrained_layout=True)
    if err is not None:
        axes[0].semilogy(t, np.maximum(np.linalg.norm(L.block(rows, err).reshape(len(rows), -1), axis=1), 1e-16))
        axes[0].set_ylabel(f"|{'e' if err == 'diag.e' else 'x_E'}| [m]")
    axes[1].plot(t, L.block(rows, "tau").reshape(len(rows), -1), lw=0.8)
    axes[1].set_ylabel("tau [N m]")
    axes[2].plot(t, rows[:, L.index("missed")], lw=0.8, color="tab:red")
    axes[2].set_ylabel("missed ticks")
    axes[2].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=10)
    out = Path(out)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


__all__ = ["summary_png"]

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
        raise recording.RecordingError(f"{path}: the recording has no samples")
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


def _numeric(rows: list[dict], key: str) -> np.ndarray | None:
    vals = [r.get(key) for r in rows]
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals if v is not None):
        return None
    return np.array([np.nan if v is None else float(v) for v in vals])


def batch_pngs(rows: list[dict], params: list[str], metrics: list[str], folder: str | Path, title: str,
               kind: str) -> list[Path]:
    """One PNG per numeric metric of a batch's results: against the swept parameter (one
    varies), a heat map (a grid over two), or a histogram beside its scatter against each
    parameter (random samples); failed runs as red crosses. ``kind`` is the sweep's type."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ok = np.array([r.get("status") == "finished" for r in rows])
    varied = [k for k in params if (v := _numeric(rows, k)) is not None and len(np.unique(v[np.isfinite(v)])) > 1]
    out = []
    for m in metrics:
        y = _numeric(rows, m)
        if y is None or not np.any(np.isfinite(y)):
            continue
        pos = bool(np.all(y[np.isfinite(y)] > 0))
        if kind == "grid" and len(varied) == 2:
            a, b = (_numeric(rows, k) for k in varied)
            assert a is not None and b is not None
            ua, ub = np.unique(a), np.unique(b)
            Z = np.full((len(ub), len(ua)), np.nan)
            for ai, bi, yi in zip(a, b, y, strict=True):
                Z[np.searchsorted(ub, bi), np.searchsorted(ua, ai)] = np.log10(yi) if pos and yi > 0 else yi
            fig, ax = plt.subplots(figsize=(6.0, 4.5), constrained_layout=True)
            im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(ua)), [f"{v:.3g}" for v in ua])
            ax.set_yticks(range(len(ub)), [f"{v:.3g}" for v in ub])
            ax.set_xlabel(varied[0])
            ax.set_ylabel(varied[1])
            fig.colorbar(im, label=f"log10 {m}" if pos else m)
        elif kind == "random" and varied:
            fig, axes = plt.subplots(1, 1 + len(varied), figsize=(3.2 * (1 + len(varied)), 3.4), constrained_layout=True)
            axes = np.atleast_1d(axes)
            good = y[ok & np.isfinite(y)]
            axes[0].hist(np.log10(good) if pos else good, bins=max(5, min(40, len(good) // 5)))
            axes[0].set_xlabel(f"log10 {m}" if pos else m)
            axes[0].set_ylabel("runs")
            for ax, k in zip(axes[1:], varied, strict=True):
                x = _numeric(rows, k)
                assert x is not None
                ax.scatter(x[ok], y[ok], s=8)
                ax.scatter(x[~ok], np.where(np.isfinite(y[~ok]), y[~ok], np.nanmax(y)), marker="x", color="tab:red", s=20)
                ax.set_xlabel(k)
                ax.set_ylabel(m)
                if pos:
                    ax.set_yscale("log")
        else:
            x = _numeric(rows, varied[0]) if len(varied) == 1 else np.arange(len(rows), dtype=float)
            assert x is not None
            fig, ax = plt.subplots(figsize=(6.0, 4.0), constrained_layout=True)
            order = np.argsort(x)
            ax.plot(x[order][ok[order]], y[order][ok[order]], "o-")
            if np.any(~ok):
                ax.plot(x[~ok], np.where(np.isfinite(y[~ok]), y[~ok], np.nanmax(y)), "x", color="tab:red", label="failed")
                ax.legend()
            ax.set_xlabel(varied[0] if len(varied) == 1 else "run")
            ax.set_ylabel(m)
            if pos:
                ax.set_yscale("log")
        fig.suptitle(f"{title}: {m}", fontsize=10)
        path = folder / f"{m}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        out.append(path)
    return out


__all__ = ["batch_pngs", "summary_png"]

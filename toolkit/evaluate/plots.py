"""PNG plots of an Evaluation (matplotlib, Agg backend, no LaTeX; matplotlib imported lazily).

trajectory_top.png / trajectory_side.png: ground truth vs aligned estimate (x-y, x-z);
translation_error.png: x, y, z error over travelled distance; rotation_error.png: yaw, pitch,
roll error over distance; relative_errors.png: boxplots of translation (%) and yaw per length;
nees.png when the estimate has covariance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toolkit.evaluate.api import Evaluation
from toolkit.io.atomic import atomic_output

PLOT_NAMES = (
    "trajectory_top.png",
    "trajectory_side.png",
    "translation_error.png",
    "rotation_error.png",
    "relative_errors.png",
)


def plot_names(ev: Evaluation) -> list[str]:
    names = [n for n in PLOT_NAMES if n != "relative_errors.png" or ev.relative]
    return names + (["nees.png"] if ev.nees is not None else [])


def pyplot():
    """matplotlib.pyplot on the Agg backend, without LaTeX (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    matplotlib.rcParams["text.usetex"] = False
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: Path, force: bool = True, tight: bool = True) -> Path:
    """The figure as a 110 dpi PNG, written all-or-nothing (tight: cropped to what is drawn), then closed."""
    with atomic_output(path, force=force) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight" if tight else None)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def write_plots(ev: Evaluation, out_dir: str | Path, *, force: bool = False) -> list[Path]:
    """Write the plots into `out_dir`; returns their paths."""
    plt = pyplot()
    out = Path(out_dir)
    gt, es = ev.gt, ev.est_aligned
    d = ev.ate.distance_m
    paths = []
    for name, (i, j, lab) in {"trajectory_top.png": (0, 1, "y"), "trajectory_side.png": (0, 2, "z")}.items():
        fig, ax = plt.subplots(figsize=(6, 5))
        ax.plot(gt.p[:, i], gt.p[:, j], "k-", lw=1.2, label="ground truth")
        ax.plot(es.p[:, i], es.p[:, j], "b-", lw=0.9, label=f"estimate ({ev.alignment.method})")
        ax.plot(gt.p[0, i], gt.p[0, j], "go", ms=5, label="start")
        ax.set_xlabel("x (m)")
        ax.set_ylabel(f"{lab} (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        paths.append(save_png(fig, out / name, force))

    for name, series, labels, unit in (
        ("translation_error.png", ev.ate.trans_vec_m, ("x", "y", "z"), "m"),
        ("rotation_error.png", ev.ate.rpy_deg[:, ::-1], ("yaw", "pitch", "roll"), "deg"),
    ):
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for k, (lab, col) in enumerate(zip(labels, ("r", "g", "b"), strict=True)):
            ax.plot(d, series[:, k], f"{col}-", lw=0.8, label=lab)
        ax.set_xlabel("distance travelled (m)")
        ax.set_ylabel(f"error ({unit})")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        paths.append(save_png(fig, out / name, force))

    if ev.relative:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        labels = [f"{r.length_m:g}" for r in ev.relative]
        for ax, key, ylab in (
            (axes[0], "trans_perc", "translation error (%)"),
            (axes[1], "yaw_deg", "yaw error (deg)"),
        ):
            data = [getattr(r, key) if r.num_samples else np.array([np.nan]) for r in ev.relative]
            ax.boxplot(data, showfliers=False)
            ax.set_xticks(np.arange(1, len(labels) + 1), labels)
            ax.set_xlabel("distance travelled (m)")
            ax.set_ylabel(ylab)
            ax.grid(alpha=0.3)
        paths.append(save_png(fig, out / "relative_errors.png", force))

    if ev.nees is not None:
        n = ev.nees
        t = (n.t_ns - n.t_ns[0]) * 1e-9
        fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
        for ax, series, mean, bounds, dof in (
            (axes[0], n.pos, n.pos_mean, n.pos_bounds, 3),
            (axes[1], n.pose, n.pose_mean, n.pose_bounds, 6),
        ):
            ax.semilogy(t, series, "b-", lw=0.6)
            ax.axhline(mean, color="k", lw=1, label=f"mean {mean:.2f}")
            ax.axhspan(bounds[0], bounds[1], color="g", alpha=0.2, label=f"{n.confidence:.0%} band of the mean")
            ax.set_ylabel(f"NEES ({dof} DoF)")
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=8)
        axes[1].set_xlabel("time (s)")
        paths.append(save_png(fig, out / "nees.png", force))
    return paths

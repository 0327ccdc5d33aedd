"""Plots of a SLAM run (the imperative edge: matplotlib, Agg backend, files only).

- :func:`plot_camera_view`: the camera image with each landmark's predicted pixel and 3-sigma
  search ellipse (the original RT-SLAM 2D view).
- :func:`plot_map_3d`: the map (persistent and active landmarks) and the trajectory, NED.
- :func:`plot_errors`: position error per axis with 3-sigma bounds, attitude error and NEES with
  its 95 % band, SLAM next to INS-only and GPS-only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jvslam.pipeline._foxglove import ellipse_points

__all__ = ["plot_camera_view", "plot_map_3d", "plot_errors"]

# colours that stand out on green/brown fields and grey sky
_STATE_STYLE = {
    1: ("#ffd400", "predicted, not matched"),
    2: ("#00e5ff", "matched, inlier"),
    3: ("#ff1744", "matched, rejected"),
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_camera_view(
    path: str | Path,
    images: list[np.ndarray],
    pixels: list[np.ndarray],
    search_cov: list[np.ndarray],
    state: list[np.ndarray],
    titles: list[str],
    n_sigma: float = 3.0,
) -> Path:
    """Camera images (one panel each) with landmarks: predicted pixel and n-sigma ellipse.

    ``state`` per landmark: 0 inactive (not drawn), 1 predicted but not matched, 2 matched
    inlier, 3 matched but rejected (gate or RANSAC).
    """
    plt = _plt()
    n = len(images)
    cols = min(n, 2)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(7.2 * cols, 5.6 * rows), squeeze=False)
    for k in range(rows * cols):
        ax = axes[k // cols][k % cols]
        ax.axis("off")
        if k >= n:
            continue
        img = images[k]
        ax.imshow(img)
        h, w = img.shape[:2]
        st = np.asarray(state[k])
        px = np.asarray(pixels[k])
        cv = np.asarray(search_cov[k])
        for code, (col, label) in _STATE_STYLE.items():
            sel = np.flatnonzero(st == code)
            sel = sel[np.all(np.isfinite(px[sel]), axis=1)] if sel.size else sel
            if not sel.size:
                continue
            ax.plot(
                px[sel, 0], px[sel, 1], "+", color=col, ms=7, mew=1.5, label=f"{label} ({sel.size})"
            )
            for j in sel:
                if np.all(np.isfinite(cv[j])):
                    e = ellipse_points(px[j], cv[j], n_sigma)
                    e = np.vstack([e, e[:1]])
                    ax.plot(e[:, 0], e[:, 1], "-", color=col, lw=0.8)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(titles[k], fontsize=9)
        ax.legend(loc="lower left", fontsize=7, framealpha=0.7)
    fig.suptitle(
        f"active search: predicted pixels and {n_sigma:g}-sigma search ellipses", fontsize=10
    )
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_map_3d(
    path: str | Path,
    p_est: np.ndarray,
    p_gt: np.ndarray | None,
    map_xyz: np.ndarray,
    active_xyz: np.ndarray | None = None,
    max_range_m: float | None = 2000.0,
) -> Path:
    """3D view (north, east, up) of the trajectory and the landmarks (NED input, metres)."""
    plt = _plt()
    fig = plt.figure(figsize=(13, 6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)

    def keep(x):
        x = np.asarray(x, float).reshape(-1, 3)
        x = x[np.all(np.isfinite(x), axis=1)]
        if max_range_m is not None and len(p_est):
            c = np.mean(p_est, axis=0)
            x = x[np.linalg.norm(x - c, axis=1) < max_range_m]
        return x

    m = keep(map_xyz)
    a = keep(active_xyz) if active_xyz is not None else np.zeros((0, 3))
    for axx in (ax,):
        axx.scatter(m[:, 1], m[:, 0], -m[:, 2], s=2, c="0.55", label=f"persistent map ({len(m)})")
        if len(a):
            axx.scatter(a[:, 1], a[:, 0], -a[:, 2], s=5, c="#ff1744", label=f"active ({len(a)})")
        axx.plot(p_est[:, 1], p_est[:, 0], -p_est[:, 2], "-", color="#00b0ff", lw=1.5, label="SLAM")
        if p_gt is not None:
            axx.plot(p_gt[:, 1], p_gt[:, 0], -p_gt[:, 2], "k--", lw=1, label="ground truth")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_zlabel("up (m)")
    ax.legend(fontsize=7)
    ax.set_title("map and trajectory")
    ax2.scatter(m[:, 1], m[:, 0], s=2, c="0.55", label="persistent map")
    if len(a):
        ax2.scatter(a[:, 1], a[:, 0], s=5, c="#ff1744", label="active")
    ax2.plot(p_est[:, 1], p_est[:, 0], "-", color="#00b0ff", lw=1.5, label="SLAM")
    if p_gt is not None:
        ax2.plot(p_gt[:, 1], p_gt[:, 0], "k--", lw=1, label="ground truth")
    ax2.set_aspect("equal", adjustable="datalim")
    ax2.set_xlabel("east (m)")
    ax2.set_ylabel("north (m)")
    ax2.set_title("top view")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_errors(
    path: str | Path,
    t: np.ndarray,
    err_slam: np.ndarray,
    sd_slam: np.ndarray,
    att_err_slam_deg: np.ndarray,
    *,
    err_ins: np.ndarray | None = None,
    t_gps: np.ndarray | None = None,
    err_gps: np.ndarray | None = None,
    att_err_ins_deg: np.ndarray | None = None,
    t_fc: np.ndarray | None = None,
    att_err_fc_deg: np.ndarray | None = None,
    nees: np.ndarray | None = None,
    nees_band: tuple[float, float] | None = None,
    n_active: np.ndarray | None = None,
) -> Path:
    """Error vs ground truth over time: per-axis position error with the filter's 3-sigma
    bounds, horizontal error of SLAM / INS-only / GPS-only, attitude error, NEES and map size."""
    plt = _plt()
    rows = 4 if nees is not None else 3
    fig, axes = plt.subplots(rows, 1, figsize=(11, 2.7 * rows), sharex=True)
    ax = axes[0]
    for k, (name, col) in enumerate(zip("NED", ("#d50000", "#00a152", "#2962ff"), strict=True)):
        ax.plot(t, err_slam[:, k], color=col, lw=1, label=f"{name} error")
        ax.fill_between(
            t, -3 * sd_slam[:, k], 3 * sd_slam[:, k], color=col, alpha=0.12, label=f"{name} 3-sigma"
        )
    ax.set_ylabel("m")
    ax.set_title("SLAM position error (estimate - truth) and its 3-sigma bounds")
    ax.legend(fontsize=7, ncol=6, loc="upper right")
    ax = axes[1]
    ax.plot(t, np.linalg.norm(err_slam, axis=1), color="#00b0ff", lw=1.3, label="SLAM")
    if err_ins is not None:
        ax.plot(t, np.linalg.norm(err_ins, axis=1), color="#ff6d00", lw=1, label="INS only")
    if err_gps is not None and t_gps is not None:
        ax.plot(t_gps, np.linalg.norm(err_gps, axis=1), ".", ms=2, color="0.4", label="GPS only")
    ax.set_ylabel("m")
    ax.set_title("3D position error (no alignment)")
    ax.legend(fontsize=7, loc="upper right")
    ax = axes[2]
    ax.plot(t, att_err_slam_deg, color="#00b0ff", lw=1.3, label="SLAM")
    if att_err_ins_deg is not None:
        ax.plot(t, att_err_ins_deg, color="#ff6d00", lw=1, label="INS only")
    if att_err_fc_deg is not None and t_fc is not None:
        ax.plot(t_fc, att_err_fc_deg, ".", ms=2, color="0.4", label="flight controller")
    ax.set_ylabel("deg")
    ax.set_title("attitude error angle")
    ax.legend(fontsize=7, loc="upper right")
    if nees is not None:
        ax = axes[3]
        ax.semilogy(t, np.maximum(nees, 1e-3), color="#6200ea", lw=1, label="pose NEES (6 dof)")
        if nees_band is not None:
            ax.axhspan(nees_band[0], nees_band[1], color="#00c853", alpha=0.15, label="95 % band")
        if n_active is not None:
            ax2 = ax.twinx()
            ax2.plot(t, n_active, color="0.5", lw=0.8)
            ax2.set_ylabel("active landmarks", color="0.5")
        ax.set_ylabel("NEES")
        ax.legend(fontsize=7, loc="upper left")
    axes[-1].set_xlabel("t (s, telemetry clock)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path

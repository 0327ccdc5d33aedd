"""Plots of :mod:`jvslam.flow` results (matplotlib, Agg canvas; an edge module: writes PNG
files; moved here from ``jvslam.flow._plots`` so that the flow core does no I/O).

Uses ``matplotlib.figure.Figure`` with an Agg canvas directly, so it never touches pyplot's global
state or the interactive backend.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

PathLike = str | os.PathLike


def _figure(w_in: float, h_in: float):  # noqa: ANN202 - matplotlib types
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: PathLike) -> Path:  # noqa: ANN001
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def plot_flow_field(
    path: PathLike,
    img_rgb: np.ndarray,
    centers: np.ndarray,
    flow: np.ndarray,
    quality: np.ndarray | None = None,
    failed: np.ndarray | None = None,
    scale: float = 3.0,
    title: str = "",
) -> Path:
    """Flow arrows (``scale`` x the flow, px) on top of the image, coloured by quality in [0, 1]
    (red = 0, green = 1); failed windows are drawn as grey crosses. Writes a PNG, returns path."""
    img = np.asarray(img_rgb)
    c = np.asarray(centers, dtype=np.float64)
    f = np.asarray(flow, dtype=np.float64)
    q = np.ones(len(c)) if quality is None else np.clip(np.asarray(quality, np.float64), 0, 1)
    bad = np.zeros(len(c), bool) if failed is None else np.asarray(failed, bool)
    h, w = img.shape[:2]
    zoom = max(1.0, 640.0 / w)
    fig = _figure(w * zoom / 100 + 1.2, h * zoom / 100 + 0.5)
    ax = fig.add_axes((0.02, 0.03, 0.84, 0.9))
    ax.imshow(img, interpolation="nearest")
    ok = ~bad
    qv = ax.quiver(
        c[ok, 0],
        c[ok, 1],
        f[ok, 0] * scale,
        f[ok, 1] * scale,
        q[ok],
        cmap="RdYlGn",
        clim=(0, 1),
        angles="xy",
        scale_units="xy",
        scale=1.0,
        width=0.003,
    )
    if bad.any():
        ax.plot(c[bad, 0], c[bad, 1], "x", color="0.6", ms=3)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    ax.set_title(title or f"flow x{scale:g} (colour: quality)", fontsize=9)
    cax = fig.add_axes((0.88, 0.1, 0.025, 0.75))
    fig.colorbar(qv, cax=cax, label="quality")
    return _save(fig, path)


def plot_depth(
    path: PathLike,
    depth: np.ndarray,
    grid_shape: tuple[int, int],
    valid: np.ndarray | None = None,
    img_rgb: np.ndarray | None = None,
    centers: np.ndarray | None = None,
    label: str = "depth (m)",
    log: bool | None = None,
) -> Path:
    """Per-window depth as an image (rows x cols of the window grid), invalid windows blank;
    next to the frame when ``img_rgb`` is given. Log colour scale when ``log`` or (default)
    when the valid depths span more than a factor 10."""
    from matplotlib.colors import LogNorm, Normalize

    rows, cols = grid_shape
    d = np.asarray(depth, np.float64).reshape(rows, cols)
    v = np.ones_like(d, bool) if valid is None else np.asarray(valid, bool).reshape(rows, cols)
    pos = v & np.isfinite(d) & (d > 0)
    if log is None:
        log = bool(pos.any() and d[pos].max() > 10 * d[pos].min())
    dm = np.ma.masked_array(d, ~v | ~np.isfinite(d) | (d <= 0 if log else False))
    n_ax = 2 if img_rgb is not None else 1
    fig = _figure(5.0 * n_ax + 0.8, 4.2)
    extent = None
    if img_rgb is not None:
        h, w = img_rgb.shape[:2]
        extent = (-0.5, w - 0.5, h - 0.5, -0.5)
        if centers is not None:
            c = np.asarray(centers).reshape(rows, cols, 2)
            sx = (c[0, -1, 0] - c[0, 0, 0]) / max(cols - 1, 1)
            sy = (c[-1, 0, 1] - c[0, 0, 1]) / max(rows - 1, 1)
            extent = (
                c[0, 0, 0] - sx / 2,
                c[0, -1, 0] + sx / 2,
                c[-1, 0, 1] + sy / 2,
                c[0, 0, 1] - sy / 2,
            )
        ax0 = fig.add_subplot(1, 2, 1)
        ax0.imshow(img_rgb)
        ax0.set_axis_off()
        ax0.set_title("frame 0", fontsize=9)
    ax = fig.add_subplot(1, n_ax, n_ax)
    good = dm.compressed()
    if good.size and log:
        norm = LogNorm(vmin=max(good.min(), 1e-6), vmax=max(good.max(), good.min() * 1.01 + 1e-6))
    elif good.size:
        norm = Normalize(vmin=good.min(), vmax=good.max())
    else:
        norm = None
    im = ax.imshow(dm, cmap="viridis_r", norm=norm, extent=extent, interpolation="nearest")
    ax.set_title(label, fontsize=9)
    ax.set_axis_off()
    fig.colorbar(im, ax=ax, shrink=0.8)
    return _save(fig, path)


def plot_error_surface(
    path: PathLike,
    tx: np.ndarray,
    ty: np.ndarray,
    ssd: np.ndarray,
    descent_xy: np.ndarray | None = None,
    truth_xy: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """SSD error surface of one window over a (tx, ty) grid with the descent path on top.

    Args:
        tx: (nx,) translation offsets (px), ty: (ny,) likewise.
        ssd: (ny, nx) SSD at (ty[i], tx[j]).
        descent_xy: optional (S, 2) successive (tx, ty) hypotheses of the search.
        truth_xy: optional (2,) true translation.
    """
    s = np.asarray(ssd, np.float64)
    fig = _figure(6.0, 5.0)
    ax = fig.add_subplot(1, 1, 1)
    txa, tya = np.asarray(tx, np.float64), np.asarray(ty, np.float64)
    im = ax.pcolormesh(txa, tya, s, shading="auto", cmap="magma_r")
    ax.contour(txa, tya, s, levels=12, colors="k", linewidths=0.4, alpha=0.6)
    fig.colorbar(im, ax=ax, label="SSD")
    if descent_xy is not None and len(descent_xy):
        p = np.asarray(descent_xy, np.float64)
        ax.plot(p[:, 0], p[:, 1], "-o", color="tab:cyan", ms=2.5, lw=1.0, label="search path")
        ax.plot(p[0, 0], p[0, 1], "s", color="tab:blue", ms=6, label="start")
        ax.plot(p[-1, 0], p[-1, 1], "*", color="tab:green", ms=10, label="end")
    if truth_xy is not None:
        ax.plot(truth_xy[0], truth_xy[1], "+", color="tab:red", ms=12, mew=2, label="truth")
    imin = np.unravel_index(np.argmin(s), s.shape)
    ax.plot(txa[imin[1]], tya[imin[0]], "x", color="tab:purple", ms=8, mew=2, label="grid min")
    ax.set_xlabel("tx (px)")
    ax.set_ylabel("ty (px)")
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(title or "SSD error surface", fontsize=9)
    return _save(fig, path)


def plot_histograms(
    path: PathLike,
    samples: dict[str, np.ndarray],
    xlabel: str,
    bins: int | np.ndarray = 50,
    title: str = "",
) -> Path:
    """Overlaid histograms of several sample sets (e.g. descent steps per threshold)."""
    fig = _figure(6.5, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for name, x in samples.items():
        ax.hist(np.asarray(x), bins=bins, histtype="step", lw=1.4, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("count")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def window_surface(
    img0_rgb: np.ndarray,
    img1_rgb: np.ndarray,
    result,
    config,
    index: int,  # noqa: ANN001
    half_range: float = 2.0,
    n: int = 41,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]:
    """Data for :func:`plot_error_surface` of finest window ``index`` of a ``FlowResult``.

    The SSD grid (level 0, rotation fixed at the window's result) spans +-``half_range`` px
    around the result; the path is the original descent started from the parent window's
    motion (as the hierarchy starts it), at level 0.

    Returns:
        (tx (n,), ty (n,), ssd (n, n), path (S, 2) visited (tx, ty), title).
    """
    import jax
    import jax.numpy as jnp

    from jvslam.flow._pyramid import to_float_image
    from jvslam.flow._search import descent_path, error_surface
    from jvslam.flow._template import rotation_2d

    p0, p1 = to_float_image(img0_rgb), to_float_image(img1_rgb)
    c = jnp.asarray(result.centers[index])
    base = jnp.array([result.flow[index, 0], result.flow[index, 1], result.alpha[index]])
    rng = (-half_range, half_range)
    ssd, txg, tyg = jax.jit(
        lambda a, b, cc, bb: error_surface(a, b, cc, config.window, bb, rng, rng, n=n)
    )(p0, p1, c, base)
    init = base
    levels = getattr(result, "levels", ())
    rows, cols = getattr(result, "grid_shape", (0, 0))
    if len(levels) >= 2 and rows >= 2:
        par = levels[-2]
        r, col = divmod(index, cols)
        pi = (r // 2) * (cols // 2) + col // 2
        o = c - par.centers[pi]
        t = par.flow[pi] + rotation_2d(par.alpha[pi]) @ o - o
        init = jnp.array([t[0], t[1], par.alpha[pi]])
    path, _s, active = jax.jit(lambda a, b, cc, p: descent_path(a, b, cc, p, config=config))(
        p0, p1, c, init
    )
    act = np.asarray(active, bool)
    pts = np.asarray(path)[: max(int(act.sum()), 1), :2]
    title = (
        f"window {index} at ({float(c[0]):.0f}, {float(c[1]):.0f}) px, SSD over (tx, ty)\n"
        f"alpha {np.degrees(float(base[2])):.2f} deg; descent started from the parent"
    )
    return (np.asarray(txg)[0], np.asarray(tyg)[:, 0], np.asarray(ssd), pts, title)

"""Flow files and densification: Middlebury ``.flo``, per-window ``.npz``, dense from windows.

File I/O lives here (an edge module); the densification itself is plain numpy on small arrays.

Middlebury ``.flo`` layout (http://vision.middlebury.edu/flow/code/flow-code/README.txt):
float32 magic ``202021.25`` (the bytes ``PIEH``), int32 width, int32 height, then
``height * width * 2`` float32 values ``u, v`` interleaved, row-major, little endian. Pixels
with unknown flow have ``|u| > 1e9`` or ``|v| > 1e9``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

FLO_MAGIC = 202021.25
FLO_UNKNOWN_THRESH = 1e9
FLO_UNKNOWN_VALUE = 1e10

PathLike = str | os.PathLike


def read_flo(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a Middlebury ``.flo`` file.

    Returns:
        flow: (H, W, 2) float32, pixels (u right, v down); unknown pixels are set to 0.
        valid: (H, W) bool, False where the file marks the flow as unknown (|u| or |v| > 1e9)
            or the value is not finite.

    Raises:
        ValueError: wrong magic number, implausible size, or truncated file.
    """
    data = Path(path).read_bytes()
    if len(data) < 12:
        raise ValueError(f"{path}: too short for a .flo file ({len(data)} bytes)")
    magic = np.frombuffer(data, "<f4", 1, 0)[0]
    if magic != np.float32(FLO_MAGIC):
        raise ValueError(f"{path}: not a Middlebury .flo file (magic {magic!r}, want 202021.25)")
    w, h = (int(x) for x in np.frombuffer(data, "<i4", 2, 4))
    if not (0 < w < 100_000 and 0 < h < 100_000):
        raise ValueError(f"{path}: implausible size {w}x{h}")
    n = w * h * 2
    if len(data) < 12 + 4 * n:
        raise ValueError(f"{path}: truncated ({len(data)} bytes, need {12 + 4 * n} for {w}x{h})")
    flow = np.frombuffer(data, "<f4", n, 12).reshape(h, w, 2).astype(np.float32)
    valid = np.all(np.isfinite(flow), axis=-1) & np.all(np.abs(flow) <= FLO_UNKNOWN_THRESH, axis=-1)
    flow = np.where(valid[..., None], flow, np.float32(0.0))
    return flow, valid


def write_flo(path: PathLike, flow: np.ndarray, valid: np.ndarray | None = None) -> None:
    """Write (H, W, 2) flow (pixels) as a Middlebury ``.flo``; ``~valid`` pixels become unknown."""
    flow = np.asarray(flow, dtype=np.float32)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow must be (H, W, 2), got {flow.shape}")
    h, w = flow.shape[:2]
    out = flow.copy()
    bad = ~np.all(np.isfinite(out), axis=-1)
    if valid is not None:
        bad |= ~np.asarray(valid, dtype=bool)
    out[bad] = FLO_UNKNOWN_VALUE
    with open(path, "wb") as f:
        f.write(np.array([FLO_MAGIC], "<f4").tobytes())
        f.write(np.array([w, h], "<i4").tobytes())
        f.write(out.astype("<f4").tobytes())


def grid_shape(centers: np.ndarray) -> tuple[int, int]:
    """(rows, cols) of a regular grid of window centres stored row-major (x fastest).

    Raises:
        ValueError: the centres are not a full row-major rectangular grid.
    """
    c = np.asarray(centers, dtype=np.float64)
    xs = np.unique(np.round(c[:, 0], 4))
    ys = np.unique(np.round(c[:, 1], 4))
    if xs.size * ys.size != c.shape[0]:
        raise ValueError(f"{c.shape[0]} centres do not form a {ys.size}x{xs.size} grid")
    g = c.reshape(ys.size, xs.size, 2)
    if not (
        np.allclose(g[:, :, 0], xs[None, :], atol=1e-3)
        and np.allclose(g[:, :, 1], ys[:, None], atol=1e-3)
    ):
        raise ValueError("centres are not stored row-major (x fastest)")
    return int(ys.size), int(xs.size)


def _interp_axis(q: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left node index and fraction for linear interpolation (linear extrapolation outside)."""
    if nodes.size == 1:
        return np.zeros(q.shape, np.int64), np.zeros(q.shape, np.float64)
    i = np.clip(np.searchsorted(nodes, q, side="right") - 1, 0, nodes.size - 2)
    t = (q - nodes[i]) / (nodes[i + 1] - nodes[i])
    return i, t


def densify_grid(
    centers: np.ndarray,
    values: np.ndarray,
    shape_hw: tuple[int, int],
    mask: np.ndarray | None = None,
    extrapolate: bool = True,
) -> np.ndarray:
    """Bilinear interpolation of per-window values over the grid of window centres.

    Args:
        centers: (N, 2) window centres (x, y) px, a row-major regular grid (as the flow core
            returns them); spacing may be non-uniform per axis.
        values: (N, C) or (N,) per-window values (e.g. flow (N, 2)).
        shape_hw: (H, W) of the output image.
        mask: optional (N,) bool; masked-out windows are filled from the weighted average of
            their valid neighbours (normalised bilinear weights) so bad windows don't leak.
        extrapolate: outside the hull of the centres extrapolate linearly (True, exact for
            affine fields) or clamp to the border value (False).

    Returns:
        (H, W, C) or (H, W) float32. An affine field sampled at the centres is reproduced exactly
        (to float rounding) at every pixel when ``extrapolate`` is True and mask is all-valid.
    """
    centers = np.asarray(centers, dtype=np.float64)
    vals = np.asarray(values, dtype=np.float64)
    squeeze = vals.ndim == 1
    if squeeze:
        vals = vals[:, None]
    rows, cols = grid_shape(centers)
    g = vals.reshape(rows, cols, -1)
    xs = centers.reshape(rows, cols, 2)[0, :, 0]
    ys = centers.reshape(rows, cols, 2)[:, 0, 1]
    h, w = shape_hw
    ix, tx = _interp_axis(np.arange(w, dtype=np.float64), xs)
    iy, ty = _interp_axis(np.arange(h, dtype=np.float64), ys)
    if not extrapolate:
        tx, ty = np.clip(tx, 0.0, 1.0), np.clip(ty, 0.0, 1.0)
    ix1 = np.minimum(ix + 1, cols - 1)
    iy1 = np.minimum(iy + 1, rows - 1)
    wts = (
        ((1 - ty)[:, None] * (1 - tx)[None, :], iy[:, None], ix[None, :]),
        ((1 - ty)[:, None] * tx[None, :], iy[:, None], ix1[None, :]),
        (ty[:, None] * (1 - tx)[None, :], iy1[:, None], ix[None, :]),
        (ty[:, None] * tx[None, :], iy1[:, None], ix1[None, :]),
    )
    if mask is None:
        out = sum(wt[..., None] * g[r, c] for wt, r, c in wts)
    else:
        m = np.asarray(mask, dtype=np.float64).reshape(rows, cols)
        num = sum(wt[..., None] * (g * m[..., None])[r, c] for wt, r, c in wts)
        den = sum(wt * m[r, c] for wt, r, c in wts)
        fallback = (g * m[..., None]).sum((0, 1)) / max(m.sum(), 1.0)
        ok = np.abs(den) > 1e-6
        out = np.where(ok[..., None], num / np.where(ok, den, 1.0)[..., None], fallback)
    out = out.astype(np.float32)
    return out[..., 0] if squeeze else out


def sample_dense(field: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """Bilinear sample of a dense (H, W, C) field at (N, 2) sub-pixel points (border-clamped)."""
    f = np.asarray(field, dtype=np.float64)
    p = np.asarray(points_xy, dtype=np.float64)
    h, w = f.shape[:2]
    x = np.clip(p[:, 0], 0, w - 1)
    y = np.clip(p[:, 1], 0, h - 1)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, h - 2)
    tx, ty = (x - x0)[:, None], (y - y0)[:, None]
    f2 = f if f.ndim == 3 else f[..., None]
    out = (
        (1 - ty) * (1 - tx) * f2[y0, x0]
        + (1 - ty) * tx * f2[y0, x0 + 1]
        + ty * (1 - tx) * f2[y0 + 1, x0]
        + ty * tx * f2[y0 + 1, x0 + 1]
    )
    return out if f.ndim == 3 else out[:, 0]


def sample_valid(valid: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    """True where all four bilinear neighbours of each (N, 2) point are valid (and inside)."""
    v = np.asarray(valid, dtype=bool)
    p = np.asarray(points_xy, dtype=np.float64)
    h, w = v.shape
    inside = (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
    x0 = np.clip(np.floor(p[:, 0]).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(p[:, 1]).astype(np.int64), 0, h - 2)
    ok = v[y0, x0] & v[y0, x0 + 1] & v[y0 + 1, x0] & v[y0 + 1, x0 + 1]
    return inside & ok


_NPZ_FIELDS = (
    "centers",
    "flow",
    "alpha",
    "quality",
    "q2",
    "zncc",
    "median_residual",
    "cov",
    "failed",
    "not_converged",
    "determinable",
    "n_steps",
    "ssd",
    "n_valid",
)


def save_flow_npz(path: PathLike, result: Any, **extra: Any) -> None:
    """Save a ``FlowResult`` (per-window centres px, flow px, rotation ``alpha`` rad, quality...)
    to ``.npz``; fields missing from ``result`` are skipped, ``extra`` arrays are added."""
    arrays = {}
    for name in _NPZ_FIELDS:
        if hasattr(result, name) and getattr(result, name) is not None:
            arrays[name] = np.asarray(getattr(result, name))
    arrays.update({k: np.asarray(v) for k, v in extra.items()})
    np.savez_compressed(path, **arrays)


def load_flow_npz(path: PathLike) -> dict[str, np.ndarray]:
    """Load a per-window flow ``.npz`` written by :func:`save_flow_npz` as a dict of arrays."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}

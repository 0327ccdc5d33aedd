"""Timestamped pose trajectories and the TUM / EuRoC trajectory file formats.

A :class:`Trajectory` holds poses ``world_from_body``: ``p`` is the body origin expressed in the
world frame (m), ``q`` the Hamilton ``[w, x, y, z]`` quaternion ``q_world_from_body``. Which world
and which body is up to the file (jvslam writes NED / FRD; TUM RGB-D files use the camera optical
frame in the motion-capture frame); the metrics only need both trajectories in the same convention,
up to the alignment chosen.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from jvslam._quaternion_np import quat_to_rotmat_np


class EvalError(ValueError):
    """Bad input to :mod:`jvslam.eval` (unreadable file, no matching stamps...): one clear line."""


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """Timestamped poses ``world_from_body``.

    Attributes:
        t: (N,) float64 time stamps (s); any epoch, usually increasing.
        p: (N, 3) float64 body origin in the world frame (m).
        q: (N, 4) float64 unit quaternions ``q_world_from_body``, Hamilton ``[w, x, y, z]``
            (normalised on construction; the sign is kept as given).
        name: label for messages and plots (the file name when read from a file).
    """

    t: np.ndarray
    p: np.ndarray
    q: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        p = np.asarray(self.p, dtype=np.float64)
        q = np.asarray(self.q, dtype=np.float64)
        label = self.name or "trajectory"
        n = t.shape[0]
        if p.shape != (n, 3):
            raise EvalError(f"{label}: positions must have shape ({n}, 3), got {p.shape}")
        if q.shape != (n, 4):
            raise EvalError(f"{label}: quaternions must have shape ({n}, 4), got {q.shape}")
        for arr, what in ((t, "time stamp"), (p, "position"), (q, "quaternion")):
            bad = ~np.isfinite(arr.reshape(n, -1)).all(axis=1)
            if bad.any():
                raise EvalError(f"{label}: non-finite {what} at pose {int(np.argmax(bad))}")
        norm = np.linalg.norm(q, axis=1)
        if n and not (norm > 1e-12).all():
            raise EvalError(f"{label}: zero quaternion at pose {int(np.argmax(norm <= 1e-12))}")
        # renormalise, but leave quaternions that are unit to rounding untouched (so that
        # writing and reading back is exact)
        q = np.where(np.abs(norm - 1.0)[:, None] > 4e-16, q / norm[:, None], q) if n else q
        for name, arr in (("t", t), ("p", p), ("q", q)):
            arr = np.array(arr, copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def __repr__(self) -> str:
        span = f", {self.t[0]:.3f}..{self.t[-1]:.3f} s" if len(self) else ""
        return f"Trajectory({self.name!r}, {len(self)} poses{span})"

    @property
    def rotmats(self) -> np.ndarray:
        """(N, 3, 3) ``R_world_from_body``."""
        return quat_to_rotmat_np(self.q)

    @property
    def path_length(self) -> float:
        """Arc length of the positions (m)."""
        return float(np.sum(np.linalg.norm(np.diff(self.p, axis=0), axis=1)))

    @property
    def duration(self) -> float:
        """Last minus first time stamp (s); 0 for fewer than two poses."""
        return float(self.t[-1] - self.t[0]) if len(self) > 1 else 0.0

    def subset(self, idx: np.ndarray | slice) -> Trajectory:
        """The poses at ``idx`` (index array, boolean mask or slice)."""
        return Trajectory(self.t[idx], self.p[idx], self.q[idx], self.name)

    def sorted(self) -> Trajectory:
        """The poses in increasing time order (stable)."""
        return self.subset(np.argsort(self.t, kind="stable"))

    def with_name(self, name: str) -> Trajectory:
        return Trajectory(self.t, self.p, self.q, name)


# --------------------------------------------------------------------------------- reading
def _read_rows(path: Path, min_cols: int, max_cols: int | None, what: str, sep: str | None):
    """Parse a numeric text table: '#' comment lines and blank lines are skipped.

    Returns (rows float64 (M, min_cols...), line numbers (M,), first-column strings)."""
    if not path.exists():
        raise EvalError(f"{path}: no such file")
    if not path.is_file():
        raise EvalError(f"{path}: not a file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise EvalError(f"{path}: not a text file ({e.reason} at byte {e.start})") from None
    rows: list[list[float]] = []
    lines: list[int] = []
    first: list[str] = []
    ncols = None
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("%"):
            continue
        parts = s.split(sep) if sep else s.replace(",", " ").split()
        parts = [x.strip() for x in parts]
        if sep and parts and parts[-1] == "":
            parts = parts[:-1]
        if len(parts) < min_cols or (max_cols is not None and len(parts) > max_cols):
            want = str(min_cols) if max_cols == min_cols else f"at least {min_cols}"
            raise EvalError(f"{path}:{lineno}: expected {want} values ({what}), got {len(parts)}")
        if ncols is None:
            ncols = len(parts)
        try:
            vals = [float(x) for x in parts[:min_cols]]
        except ValueError:
            bad = next(x for x in parts[:min_cols] if not _is_float(x))
            raise EvalError(f"{path}:{lineno}: not a number: {bad!r} ({what})") from None
        if not all(np.isfinite(vals)):
            raise EvalError(f"{path}:{lineno}: non-finite value ({what})")
        if sum(v * v for v in vals[-4:]) < 1e-24:
            raise EvalError(f"{path}:{lineno}: zero quaternion")
        rows.append(vals)
        lines.append(lineno)
        first.append(parts[0])
    if not rows:
        raise EvalError(f"{path}: no poses (only comments or blank lines)")
    return np.asarray(rows, dtype=np.float64), np.asarray(lines), first


def _is_float(x: str) -> bool:
    try:
        float(x)
    except ValueError:
        return False
    return True


def read_tum(path: str | os.PathLike) -> Trajectory:
    """Read a TUM RGB-D trajectory file: one pose per line, ``t tx ty tz qx qy qz qw``.

    ``t`` in seconds, position in metres, quaternion x, y, z, w (scalar *last* in the file;
    returned as ``[w, x, y, z]``). Lines starting with ``#`` are comments. Raises
    :class:`EvalError` naming ``file:line`` for a malformed line.
    """
    path = Path(path)
    m, _, _ = _read_rows(path, 8, 8, "t tx ty tz qx qy qz qw", None)
    return Trajectory(m[:, 0], m[:, 1:4], m[:, [7, 4, 5, 6]], path.name)


def read_euroc(path: str | os.PathLike) -> Trajectory:
    """Read a EuRoC MAV ground-truth / estimate CSV (``state_groundtruth_estimate0/data.csv``).

    Columns ``timestamp [ns], p_RS_R_x, p_RS_R_y, p_RS_R_z [m], q_RS_w, q_RS_x, q_RS_y, q_RS_z``
    (further columns, velocity and biases, are ignored). ``R`` is the world (Vicon / Leica) frame,
    ``S`` the body (IMU) frame, so the pose is ``world_from_body``. Times become seconds as
    ``ns / 1e9`` in float64 (as evo does: ~0.2 us resolution at today's epoch).
    """
    path = Path(path)
    m, _, _ = _read_rows(path, 8, None, "timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z", ",")
    return Trajectory(m[:, 0] / 1e9, m[:, 1:4], m[:, 4:8], _euroc_name(path))


def _euroc_name(path: Path) -> str:
    if path.name == "data.csv" and path.parent.name:
        return f"{path.parent.name}/{path.name}"
    return path.name


def detect_format(path: str | os.PathLike) -> str:
    """``'euroc'`` for a comma-separated file (``.csv`` or commas on the first data line), else
    ``'tum'``."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        return "euroc"
    try:
        with open(path, encoding="utf-8-sig") as f:
            for line in f:
                s = line.strip()
                if s and not s.startswith("#"):
                    return "euroc" if "," in s else "tum"
    except OSError:
        pass
    return "tum"


def read_trajectory(path: str | os.PathLike, fmt: str = "auto") -> Trajectory:
    """Read a trajectory file; ``fmt`` is ``'tum'``, ``'euroc'`` or ``'auto'``
    (:func:`detect_format`)."""
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "tum":
        return read_tum(path)
    if fmt == "euroc":
        return read_euroc(path)
    raise EvalError(f"unknown trajectory format {fmt!r} (tum, euroc or auto)")


# --------------------------------------------------------------------------------- writing
def _fmt(x: float) -> str:
    return repr(float(x))  # shortest string that reads back to the same float64


def write_tum(path: str | os.PathLike, traj: Trajectory, header: str | None = None) -> Path:
    """Write ``traj`` as a TUM trajectory file (``t tx ty tz qx qy qz qw``, full float64
    precision: reading it back gives the same numbers). ``header`` lines are written as
    ``#`` comments. Creates parent folders. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = []
    if header:
        out.extend(f"# {h}" for h in header.splitlines())
    out.append("# timestamp tx ty tz qx qy qz qw")
    q = traj.q
    for i in range(len(traj)):
        vals = (traj.t[i], *traj.p[i], q[i, 1], q[i, 2], q[i, 3], q[i, 0])
        out.append(" ".join(_fmt(v) for v in vals))
    path.write_text("\n".join(out) + "\n")
    return path


def write_euroc(path: str | os.PathLike, traj: Trajectory) -> Path:
    """Write ``traj`` as a EuRoC-style CSV: integer nanosecond stamps (``round(t * 1e9)``),
    position, quaternion w, x, y, z. Creates parent folders. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = [
        "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],"
        "q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"
    ]
    t_ns = np.round(traj.t * 1e9).astype(np.int64)
    for i in range(len(traj)):
        vals = (*traj.p[i], *traj.q[i])
        out.append(f"{int(t_ns[i])}," + ",".join(_fmt(v) for v in vals))
    path.write_text("\n".join(out) + "\n")
    return path

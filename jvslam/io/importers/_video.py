"""Video files (mp4/mov/avi/mkv) as camera ImageStreams with their real frame timestamps.

Frame times come from the container, not from the header frame rate: for MP4/MOV the video
track's sample table (``stts`` decode durations + ``ctts`` composition offsets, read by
:func:`jvslam.io.importers._gpmf.mp4_track_samples`) gives every frame's presentation time
exactly; for other containers OpenCV's ``CAP_PROP_POS_MSEC`` after each ``grab()`` (the
FFmpeg backend reports the decoded frame's PTS). Both are cross-checked when both are
available. A camera that claims 30 fps in the header but delivers ~18 fps with 30-100 ms
intervals is reported (``VideoInfo.rate_mismatch``) and warned about.

PyAV (``av``) was not needed: it would give the same PTS as the MP4 sample table, and OpenCV
already decodes every format its bundled FFmpeg knows.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._dataset import Dataset, DatasetError, ImageStream
from ._summary import use_default_topics

__all__ = ["VideoInfo", "probe_video", "video_image_stream", "import_video"]


@dataclass
class VideoInfo:
    """What a video file claims and what it delivers.

    Attributes:
        path: the file.
        width, height: frame size (pixels).
        n_frames: frames with timestamps.
        header_fps: the container/codec's nominal rate (``CAP_PROP_FPS``).
        measured_fps: (n - 1) / (t_last - t_first) from the frame timestamps.
        t_ns: (n,) int64 presentation times, ns, first frame at 0 (camera clock).
        timestamp_source: "mp4 sample table" or "opencv pos_msec".
        warnings: rate mismatch and timestamp problems, one line each.
    """

    path: str
    width: int
    height: int
    n_frames: int
    header_fps: float
    measured_fps: float
    t_ns: np.ndarray
    timestamp_source: str
    codec: str = ""
    warnings: list[str] = field(default_factory=list)

    @property
    def intervals_ms(self) -> np.ndarray:
        return np.diff(self.t_ns) * 1e-6

    @property
    def rate_mismatch(self) -> bool:
        """Header rate more than 5 % off the measured one, or intervals jittering > 20 %."""
        if self.n_frames < 3 or self.header_fps <= 0:
            return False
        iv = self.intervals_ms
        jitter = float(np.std(iv) / max(np.mean(iv), 1e-9))
        return abs(self.measured_fps / self.header_fps - 1.0) > 0.05 or jitter > 0.2

    def summary(self) -> dict[str, object]:
        iv = self.intervals_ms
        stats = (
            {
                "min": float(iv.min()),
                "median": float(np.median(iv)),
                "mean": float(iv.mean()),
                "max": float(iv.max()),
                "std": float(iv.std()),
            }
            if iv.size
            else {}
        )
        return {
            "path": self.path,
            "width": self.width,
            "height": self.height,
            "frames": self.n_frames,
            "header_fps": self.header_fps,
            "measured_fps": self.measured_fps,
            "interval_ms": stats,
            "rate_mismatch": self.rate_mismatch,
            "timestamp_source": self.timestamp_source,
            "codec": self.codec,
        }


_IMAGE_MAGIC = (
    (b"\x89PNG\r\n\x1a\n", "PNG"),
    (b"\xff\xd8\xff", "JPEG"),
    (b"GIF8", "GIF"),
    (b"BM", "BMP"),
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
)


def _open(path: Path):
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DatasetError(
            f"{path}: OpenCV cannot open this video (unsupported container or "
            "codec, or not a video file)"
        )
    return cap


def _cv2_timestamps(path: Path) -> np.ndarray:
    """PTS of every frame via grab() + CAP_PROP_POS_MSEC (one pass, no colour conversion)."""
    import cv2

    cap = _open(path)
    ts = []
    try:
        while cap.grab():
            ts.append(cap.get(cv2.CAP_PROP_POS_MSEC))
    finally:
        cap.release()
    return np.round(np.asarray(ts, np.float64) * 1e6).astype(np.int64)


def probe_video(path: str | Path, cross_check: bool | None = None) -> VideoInfo:
    """Frame timestamps and header-vs-measured rate of a video file.

    Args:
        path: the video.
        cross_check: also decode the file once with OpenCV and compare its frame count and PTS
            with the MP4 sample table. ``None``: only for MP4s up to 3000 frames (a decode pass
            costs ~1 ms per VGA frame); non-MP4 containers always need that pass.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    with open(path, "rb") as f:
        head = f.read(16)
    webp = head.startswith(b"RIFF") and head[8:12] == b"WEBP"  # (AVI is RIFF....AVI)
    for magic, kind in (*_IMAGE_MAGIC, (head[:4] if webp else b"-", "WebP")):
        if head.startswith(magic):
            raise DatasetError(
                f"{path}: this is a {kind} image, not a video (for a folder of frames with "
                "timestamps use the EuRoC/ASL layout: jvslam import euroc)"
            )
    cap = _open(path)
    header_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    fourcc = int(cap.get(cv2.CAP_PROP_FOURCC))
    cap.release()
    codec = "".join(chr((fourcc >> (8 * k)) & 0xFF) for k in range(4)).strip("\0")
    warnings: list[str] = []
    t_ns = None
    source = "opencv pos_msec"
    if path.suffix.lower() in (".mp4", ".mov", ".m4v", ".3gp"):
        from ._gpmf import mp4_track_samples

        try:
            vids = [t for t in mp4_track_samples(path) if t.handler == "vide"]
        except DatasetError:
            vids = []
        if vids:
            t_ns = np.sort(vids[0].pts_ns())
            source = "mp4 sample table"
    if cross_check is None:
        cross_check = t_ns is None or len(t_ns) <= 3000
    cv_ts = _cv2_timestamps(path) if (t_ns is None or cross_check) else None
    if t_ns is None:
        t_ns = cv_ts
    elif cv_ts is not None:
        if len(cv_ts) != len(t_ns):
            warnings.append(
                f"{path}: container lists {len(t_ns)} frames, OpenCV decodes "
                f"{len(cv_ts)}; using the first {min(len(t_ns), len(cv_ts))}"
            )
            n = min(len(t_ns), len(cv_ts))
            t_ns = t_ns[:n]
        elif len(t_ns) and np.max(np.abs((cv_ts - cv_ts[0]) - (t_ns - t_ns[0]))) > 2_000_000:
            warnings.append(
                f"{path}: OpenCV frame times differ from the MP4 sample table by up "
                f"to {np.max(np.abs(cv_ts - t_ns)) * 1e-6:.1f} ms; using the table"
            )
    if t_ns is None or len(t_ns) == 0:
        raise DatasetError(f"{path}: no decodable video frames")
    if len(t_ns) < 2:
        raise DatasetError(
            f"{path}: only one decodable frame: a still image, not a video (header fps "
            f"{header_fps:g})"
        )
    t_ns = t_ns - t_ns[0]
    if np.any(np.diff(t_ns) <= 0):
        bad = int(np.sum(np.diff(t_ns) <= 0))
        warnings.append(f"{path}: {bad} non-increasing frame timestamps")
    n = len(t_ns)
    measured = float((n - 1) / (t_ns[-1] * 1e-9)) if n > 1 and t_ns[-1] > 0 else 0.0
    info = VideoInfo(
        str(path), width, height, n, header_fps, measured, t_ns, source, codec, warnings
    )
    if info.rate_mismatch:
        iv = info.intervals_ms
        info.warnings.append(
            f"{path}: header says {header_fps:.3f} fps but frames arrive at {measured:.3f} fps "
            f"(intervals {iv.min():.1f}-{iv.max():.1f} ms, median {np.median(iv):.1f} ms): "
            "using the per-frame timestamps, not the header rate"
        )
    return info


class _SequentialReader:
    """Frame loader over one cv2.VideoCapture: sequential reads are O(1); a backwards jump
    reopens the file and a forward jump grabs without converting (frame-exact for any codec)."""

    def __init__(self, path: Path, width: int, height: int):
        self.path, self.width, self.height = path, width, height
        self.cap = None
        self.next = 0
        self.last: tuple[int, np.ndarray] | None = None

    def __call__(self, i: int) -> np.ndarray:
        import cv2

        if self.last is not None and self.last[0] == i:
            return self.last[1]
        if self.cap is None or i < self.next:
            if self.cap is not None:
                self.cap.release()
            self.cap = _open(self.path)
            self.next = 0
        while self.next < i:
            if not self.cap.grab():
                raise DatasetError(f"{self.path}: frame {self.next} cannot be decoded")
            self.next += 1
        ok, bgr = self.cap.read()
        if not ok:
            raise DatasetError(f"{self.path}: frame {i} cannot be decoded")
        self.next = i + 1
        if bgr.ndim == 2:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        self.last = (i, rgb)
        return rgb

    def __getstate__(self):  # picklable (multiprocessing): drop the capture
        d = dict(self.__dict__)
        d["cap"], d["last"], d["next"] = None, None, 0
        return d


def video_image_stream(
    path: str | Path, topic: str = "/camera/image/compressed"
) -> tuple[ImageStream, VideoInfo]:
    """An ImageStream over a video file (lazy, sequential decoding) and its VideoInfo."""
    info = probe_video(path)
    reader = _SequentialReader(Path(path), info.width, info.height)
    enc = f"video/{info.codec.lower() or 'unknown'}"
    return ImageStream(
        info.t_ns, reader, info.width, info.height, enc, topic, "camera_optical"
    ), info


def import_video(
    path: str | Path,
    telemetry: str | Path | None = None,
    columns: dict[str, object] | None = None,
    time_offset_s: float = 0.0,
) -> Dataset:
    """A video file plus (optionally) a flight-controller telemetry CSV as one Dataset.

    Frames are stamped on the camera clock starting at 0; the CSV keeps its own clock. Without
    a common clock the two are aligned only by ``time_offset_s`` (added to the frame times:
    frame i is stamped ``t_video_i + time_offset_s``), to be refined by calibration.
    """
    cam, info = video_image_stream(path)
    if time_offset_s:
        cam.t_ns = cam.t_ns + np.int64(round(time_offset_s * 1e9))
    ds = Dataset(source=str(path))
    ds.images["camera"] = cam
    ds.warnings.extend(info.warnings)
    import json

    ds.metadata["jvslam.import.video"] = json.dumps(info.summary())
    hint = _embedded_telemetry_hint(Path(path))
    if hint:
        ds.warnings.append(hint)
    if telemetry is not None:
        from ._csv import import_telemetry_csv

        tel = import_telemetry_csv(telemetry, columns)
        _check_overlap(cam.t_ns, tel, Path(path), Path(telemetry), time_offset_s)
        ds.streams.update(tel.streams)
        ds.warnings.extend(tel.warnings)
        ds.metadata.update(tel.metadata)
        ds.reference_lla = tel.reference_lla
        ds.source = f"{path} + {telemetry}"
    return use_default_topics(ds)


def _check_overlap(
    t_cam: np.ndarray, tel: Dataset, video: Path, telemetry: Path, offset_s: float
) -> None:
    """The video (after ``time_offset_s``) should overlap the telemetry's time span: frames at
    0..60 s against telemetry at 1.4e18 ns (Unix time) share no clock, and a merged Dataset
    would "last" decades. Saying which offset would line up the starts: a warning (in the
    telemetry's warnings) when they are apart by up to an hour, DatasetError beyond."""
    try:
        t0, t1 = tel.time_range_ns()
    except DatasetError:
        return
    v0, v1 = int(t_cam[0]), int(t_cam[-1])
    overlap = min(v1, t1) - max(v0, t0)
    if overlap > 0:
        return
    need = (t0 - v0) * 1e-9 + offset_s
    msg = (
        f"{video} + {telemetry}: the clocks do not overlap: frames span {v0 * 1e-9:.3f} .. "
        f"{v1 * 1e-9:.3f} s (time offset {offset_s:g} s), telemetry {t0 * 1e-9:.3f} .. "
        f"{t1 * 1e-9:.3f} s; pass --time-offset {need:.3f} (time_offset_s) to start the video "
        "with the telemetry, then refine the offset by calibration, or import them one at a time"
    )
    if -overlap > MAX_CLOCK_GAP_NS:  # different clocks (Unix time vs time since boot / 0)
        raise DatasetError(msg)
    tel.warnings.append(msg)


#: Video and telemetry further apart than this (no overlap) are refused: different clocks.
MAX_CLOCK_GAP_NS = 3600 * 1_000_000_000


def _embedded_telemetry_hint(path: Path) -> str | None:
    """A warning when the video carries camera IMU telemetry that ``import video`` ignores."""
    try:
        import telemetry_parser

        p = telemetry_parser.Parser(str(path))
        n = sum(1 for x in p.normalized_imu() if x.get("gyro") is not None)
    except Exception:  # noqa: BLE001 - most videos have none: telemetry-parser says so by raising
        return None
    if not n:
        return None
    cmd = "import gopro" if str(p.camera).lower() == "gopro" else "import camera"
    return (
        f"{path}: the file carries {p.camera} {p.model} IMU telemetry ({n} samples) that "
        f"'import video' does not read: jvslam {cmd} imports it with the frames"
    )

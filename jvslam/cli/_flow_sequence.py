"""``jvslam flow SEQUENCE``: flow over consecutive frames of a folder, a video or a flight topic.

Frames are decoded on a background thread (OpenCV and the JPEG decoder release the GIL) into a
small queue while the compiled flow of the previous pair runs, so decoding overlaps computation.
"""

from __future__ import annotations

import argparse
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from jvslam.cli import _common
from jvslam.cli._common import CliError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg", ".h264")
FLIGHT_SUFFIXES = (".mcap", ".bag", ".db3")


@dataclass
class FrameSource:
    """Frames of a sequence, selected by index: ``kind`` ("folder", "video", "flight"),
    ``name`` (what error messages call it), ``n`` frames, ``hw`` (H, W), ``t_ns`` per frame
    (None for folders), ``read(indices)`` yielding (index, RGB uint8) in order."""

    kind: str
    name: str
    n: int
    hw: tuple[int, int]
    t_ns: np.ndarray | None
    _reader: object = field(repr=False)

    def read(self, indices: list[int]) -> Iterator[tuple[int, np.ndarray]]:
        return self._reader(indices)  # type: ignore[operator]


def _natural_key(p: Path) -> list:
    import re

    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def _rgb(bgr: np.ndarray) -> np.ndarray:
    import cv2

    if bgr.ndim == 2:
        return cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _folder_source(path: Path) -> FrameSource:
    import cv2

    files = sorted(
        (p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
        key=_natural_key,
    )
    if len(files) < 2:
        raise CliError(f"{path}: needs at least two image files ({', '.join(IMAGE_SUFFIXES)})")
    first = cv2.imread(str(files[0]), cv2.IMREAD_COLOR)
    if first is None:
        raise CliError(f"cannot read image (unknown format or corrupt): {files[0]}")
    hw = first.shape[:2]

    def reader(indices: list[int]) -> Iterator[tuple[int, np.ndarray]]:
        for i in indices:
            bgr = cv2.imread(str(files[i]), cv2.IMREAD_COLOR)
            if bgr is None:
                raise CliError(f"cannot read image (unknown format or corrupt): {files[i]}")
            if bgr.shape[:2] != hw:
                raise CliError(
                    f"{files[i]} is {bgr.shape[1]}x{bgr.shape[0]}, the first frame "
                    f"{files[0].name} is {hw[1]}x{hw[0]}: frames must have one size"
                )
            yield i, _rgb(bgr)

    src = FrameSource("folder", str(path), len(files), hw, None, reader)
    src.files = files  # type: ignore[attr-defined]
    return src


def _video_source(path: Path) -> FrameSource:
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise CliError(f"cannot open video (unknown format or corrupt): {path}")
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or 0.0
    cap.release()
    if n < 2 or w <= 0 or h <= 0:
        raise CliError(f"{path}: a video of at least two frames is needed (found {n})")

    def reader(indices: list[int]) -> Iterator[tuple[int, np.ndarray]]:
        cap = cv2.VideoCapture(str(path))
        try:
            pos = 0
            for i in indices:
                while pos < i:  # skip without decoding
                    if not cap.grab():
                        return  # the container's frame count was optimistic
                    pos += 1
                ok, bgr = cap.read()
                pos += 1
                if not ok:
                    return
                yield i, _rgb(bgr)
        finally:
            cap.release()

    t_ns = None if fps <= 0 else np.round(np.arange(n) / fps * 1e9).astype(np.int64)
    return FrameSource("video", str(path), n, (h, w), t_ns, reader)


def _flight_source(path: Path, camera: str | None, topics: str | None) -> FrameSource:
    import warnings

    from jvslam.io import DatasetError, read_mcap

    topic_map = None
    if topics is not None:
        topic_map = topics
    elif camera is not None and camera.startswith("/"):
        topic_map = {"camera": camera}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = read_mcap(path, topic_map)
    except DatasetError as e:
        raise CliError(str(e)) from None
    if not ds.images:
        raise CliError(f"{path}: no image topic found (use --camera TOPIC or --topics FILE)")
    if camera is None:
        if len(ds.images) > 1:
            have = ", ".join(f"{k} ({s.topic})" for k, s in ds.images.items())
            raise CliError(f"{path}: several cameras ({have}); choose one with --camera")
        name = next(iter(ds.images))
    else:
        match = [k for k, s in ds.images.items() if camera in (k, s.topic)]
        if not match:
            have = ", ".join(f"{k} ({s.topic})" for k, s in ds.images.items())
            raise CliError(f"{path}: no camera topic {camera!r} (have: {have})")
        name = match[0]
    stream = ds.images[name]

    def reader(indices: list[int]) -> Iterator[tuple[int, np.ndarray]]:
        for i in indices:
            try:
                yield i, stream[i]
            except DatasetError as e:
                raise CliError(str(e)) from None

    label = f"{path} {stream.topic or name}"
    return FrameSource(
        "flight", label, len(stream), (stream.height, stream.width), stream.t_ns, reader
    )


def open_source(path: Path, camera: str | None = None, topics: str | None = None) -> FrameSource:
    """A folder of frames, a video file or a flight (.mcap / rosbag2 folder / .bag)."""
    if not path.exists():
        raise CliError(f"not found: {path}")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return _flight_source(path, camera, topics)
        return _folder_source(path)
    suf = path.suffix.lower()
    if suf in FLIGHT_SUFFIXES:
        return _flight_source(path, camera, topics)
    if suf in IMAGE_SUFFIXES:
        raise CliError(f"{path} is one image: give two images (A B) or a sequence")
    return _video_source(path)  # anything else OpenCV may decode (its error if not)


def parse_range(text: str | None, n: int) -> tuple[int, int]:
    """'A:B' (either side optional, negative from the end, B excluded) -> (a, b) in [0, n]."""
    if text is None:
        return 0, n
    parts = text.split(":")
    if len(parts) != 2:
        raise CliError(f"--range must look like A:B (e.g. 100:400 or 50:), got {text!r}")
    try:
        a = int(parts[0]) if parts[0].strip() else 0
        b = int(parts[1]) if parts[1].strip() else n
    except ValueError:
        raise CliError(f"--range must be integer frame indices A:B, got {text!r}") from None
    a, b, _ = slice(a, b).indices(n)
    return a, b


def _prefetch(it: Iterator, depth: int = 4) -> Iterator:
    """Run ``it`` on a thread, ``depth`` items ahead; re-raises its exception here."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def work() -> None:
        try:
            for x in it:
                while not stop.is_set():
                    try:
                        q.put(x, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer
            q.put(e)

    th = threading.Thread(target=work, name="jvslam-frames", daemon=True)
    th.start()
    try:
        while True:
            x = q.get()
            if x is done:
                return
            if isinstance(x, BaseException):
                raise x
            yield x
    finally:
        stop.set()


def _draw_arrows(img_rgb: np.ndarray, centers, flow, failed, scale: float) -> np.ndarray:
    """BGR frame with the flow arrows (magenta, ``scale`` x flow) and failed windows as cyan
    crosses: colours that stand out on green and brown terrain."""
    import cv2

    bgr = cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR)
    thick = max(1, round(min(bgr.shape[:2]) / 480))
    for (x, y), (u, v), bad in zip(centers, flow, failed, strict=True):
        p0 = (round(float(x)), round(float(y)))
        if bad:
            cv2.drawMarker(bgr, p0, (255, 255, 0), cv2.MARKER_TILTED_CROSS, 6, 1)
            continue
        p1 = (round(float(x + scale * u)), round(float(y + scale * v)))
        cv2.arrowedLine(bgr, p0, p1, (255, 0, 255), thick, cv2.LINE_AA, tipLength=0.25)
    cv2.putText(
        bgr, f"arrows {scale:g}x flow", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1
    )
    return bgr


def run_sequence(args: argparse.Namespace, kw: dict) -> int:
    """Flow of every consecutive (selected) pair of a sequence; see ``jvslam flow --help``."""
    from jvslam.cli._flow_cmd import check_image_size, compiled_flow, make_config

    for flag in ("gt", "plot"):
        if getattr(args, flag) is not None:
            raise CliError(f"--{flag} is for an image pair, not for a sequence")
    if args.every < 1:
        raise CliError(f"--every must be >= 1, got {args.every}")
    if args.arrow_scale <= 0:
        raise CliError(f"--arrow-scale must be > 0, got {args.arrow_scale}")
    out_npz = out_dir = None
    if args.out is not None:
        if args.out.suffix.lower() == ".npz":
            out_npz = args.out
        elif args.out.suffix:
            raise CliError(f"--out for a sequence is a folder or one .npz, got {args.out}")
        else:
            out_dir = args.out
    if args.video is not None and args.video.suffix.lower() not in (".mp4", ".avi"):
        raise CliError(f"--video must end in .mp4 (or .avi), got {args.video}")
    src = open_source(Path(args.inputs[0]), args.camera, args.topics)
    a, b = parse_range(args.range, src.n)
    idx = list(range(a, b, args.every))
    if len(idx) < 2:
        raise CliError(
            f"{src.name}: {src.n} frames, range {a}:{b} every {args.every} leaves "
            f"{len(idx)} frame(s); at least two are needed"
        )
    cfg = make_config(kw)
    check_image_size(src.hw, cfg, f"{src.name}: frames")
    for d in (out_dir, None if out_npz is None else out_npz.parent):
        if d is not None:
            d.mkdir(parents=True, exist_ok=True)

    import jax

    flow_fn = compiled_flow(cfg, src.hw, quiet=args.quiet)
    writer = None
    if args.video is not None:
        import cv2

        args.video.parent.mkdir(parents=True, exist_ok=True)
        fps = 10.0
        if src.t_ns is not None and len(idx) > 1:
            dt = float(np.median(np.diff(src.t_ns[idx]))) * 1e-9
            fps = 1.0 / dt if dt > 0 else fps
        codec = "mp4v" if args.video.suffix.lower() == ".mp4" else "MJPG"
        fourcc = cv2.VideoWriter_fourcc(*codec)
        writer = cv2.VideoWriter(str(args.video), fourcc, fps, (src.hw[1], src.hw[0]))
        if not writer.isOpened():
            raise CliError(f"cannot write video {args.video} (no MP4 encoder in this OpenCV?)")

    n_pairs = len(idx) - 1
    store: dict[str, list] = {k: [] for k in ("flow", "alpha", "quality", "failed", "cov")}
    pair_idx: list[tuple[int, int]] = []
    compute_s: list[float] = []
    centers = None
    prev = None
    n_decoded = 0
    t_start = time.perf_counter()
    frames = _prefetch(src.read(idx))
    bar = _common.progress_bar(total=n_pairs, desc="flow", disable=args.quiet)
    try:
        for i, img in frames:
            n_decoded += 1
            if prev is None:
                prev = (i, img)
                continue
            i0, img0 = prev
            t0 = time.perf_counter()
            res = flow_fn(img0, img)
            jax.block_until_ready(res.flow)
            compute_s.append(time.perf_counter() - t0)
            if centers is None:
                centers = np.asarray(res.centers)
            flow = np.asarray(res.flow)
            failed = np.asarray(res.failed, bool)
            store["flow"].append(flow)
            store["alpha"].append(np.asarray(res.alpha))
            store["quality"].append(np.asarray(res.quality))
            store["failed"].append(failed)
            store["cov"].append(np.asarray(res.cov))
            pair_idx.append((i0, i))
            if out_dir is not None:
                _write_pair_file(out_dir, args.per_pair, i0, i, res, centers, src.hw)
            if writer is not None:
                writer.write(_draw_arrows(img0, centers, flow, failed, args.arrow_scale))
            bar.update(1)
            prev = (i, img)
    except KeyboardInterrupt:
        _common.info(f"interrupted after {len(pair_idx)} pairs")
    finally:
        frames.close()
        bar.close()
        if writer is not None:
            writer.release()
    wall = time.perf_counter() - t_start
    if not pair_idx:
        raise CliError(f"{src.name}: could not decode two frames")
    flows = np.stack(store["flow"])
    failed_all = np.stack(store["failed"])
    mag = np.linalg.norm(flows, axis=-1)
    summary: dict = {
        "source": src.name,
        "kind": src.kind,
        "n_frames": src.n,
        "range": [a, b],
        "every": args.every,
        "size": [int(src.hw[1]), int(src.hw[0])],
        "pairs": len(pair_idx),
        "frames_decoded": n_decoded,
        "windows_per_pair": int(flows.shape[1]),
        "wall_s": wall,
        "pairs_per_s": len(pair_idx) / wall if wall > 0 else 0.0,
        "compute_ms_median": float(np.median(compute_s) * 1e3),
        "compile_s": flow_fn.seconds,
        "compile_source": flow_fn.source,
        "mean_flow_magnitude_px": float(mag[~failed_all].mean()) if (~failed_all).any() else None,
        "median_flow_magnitude_px": float(np.median(mag[~failed_all]))
        if (~failed_all).any()
        else None,
        "failed_fraction": float(failed_all.mean()),
        "mean_quality": float(np.mean(store["quality"])),
        "interrupted": len(pair_idx) < n_pairs,
    }
    if out_npz is not None:
        extra = {}
        if src.t_ns is not None:
            pi = np.asarray(pair_idx)
            extra["t_ns"] = src.t_ns[pi]
        np.savez_compressed(
            out_npz,
            centers=centers,
            pairs=np.asarray(pair_idx, np.int64),
            image_size=np.array(src.hw[::-1]),
            **{k: np.stack(v) for k, v in store.items()},
            **extra,
        )
        summary["out"] = str(out_npz)
    if out_dir is not None:
        summary["out"] = str(out_dir)
    if args.video is not None:
        summary["video"] = str(args.video)
    if args.json:
        _common.emit_json(summary)
    else:
        print(
            f"{summary['pairs']} pairs of {src.name} ({summary['size'][0]}x{summary['size'][1]}, "
            f"{summary['windows_per_pair']} windows): {summary['pairs_per_s']:.1f} pairs/s "
            f"({summary['compute_ms_median']:.1f} ms flow per pair), median |flow| "
            f"{summary['median_flow_magnitude_px'] or 0.0:.2f} px, "
            f"{100 * summary['failed_fraction']:.1f} % windows failed"
        )
        for k in ("out", "video"):
            if k in summary:
                print(f"{k}: {summary[k]}")
    return 130 if summary["interrupted"] else 0


def _write_pair_file(out_dir: Path, kind: str, i0: int, i1: int, res, centers, hw) -> None:  # noqa: ANN001
    from jvslam.flow import densify_grid, save_flow_npz, write_flo

    stem = out_dir / f"flow_{i0:06d}_{i1:06d}"
    if kind == "flo":
        failed = np.asarray(res.failed, bool)
        dense = densify_grid(centers, np.asarray(res.flow), hw, mask=~failed)
        write_flo(stem.with_suffix(".flo"), dense)
    else:
        save_flow_npz(stem.with_suffix(".npz"), res, image_size=np.array(hw[::-1]))

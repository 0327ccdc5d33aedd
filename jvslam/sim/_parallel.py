"""Render and JPEG-encode the frames of one simulated flight in worker processes.

The renderer is numpy + cv2 with many medium-size operations: two render *threads* share the
GIL and keep only ~1.5 of 2 cores busy, so ``write_simulated_flight`` renders in 2 worker
processes instead (``"spawn"`` start method: the parent has initialised JAX, and forking a
process with live XLA threads can deadlock). Each worker builds the camera from the same
``SimConfig`` (with the parent's JAX x64 setting, so the ray grid is the same), receives the
scene from the parent (generated once, 16 MB), and turns exposure jobs (sub-frame poses, gain,
noise offset) into JPEG bytes with exactly the calls ``Simulation.render`` makes, so frame i is
bit-identical to the parent's render. Frames are delivered in order from a bounded window of
jobs in flight.

``JVSLAM_SIM_WORKERS`` (or the ``workers`` argument) = ``auto`` (default: processes for flights
of at least ``MIN_PROCESS_FLIGHT_S`` on >= 2 cores, else threads), ``threads`` or
``processes``.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import queue
import sys
import traceback
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

__all__ = ["MIN_PROCESS_FLIGHT_S", "ProcessRenderer", "choose_mode"]

log = logging.getLogger(__name__)

ENV_VAR = "JVSLAM_SIM_WORKERS"
MIN_PROCESS_FLIGHT_S = 10.0
"""Shorter flights render on threads in ``auto`` mode: starting the worker processes (~2 s
CPU each: interpreter, JAX import, ray grid) does not pay for itself there."""
_IN_FLIGHT = 64  # jobs queued ahead of the writer (JPEG results: ~27 kB each, 1.7 MB)
_POLL_S = 0.5
_STALL_S = 300.0  # a frame takes ~50 ms: this long without one means a worker hangs
_MODES = ("auto", "threads", "processes")

Job = tuple[np.ndarray, np.ndarray, float, int]
"""(q_ned_from_cam (S, 4), p_cam_in_ned (S, 3) m, gain, noise_offset) of one exposure."""


def choose_mode(duration_s: float, workers: str | None = None) -> tuple[str, str]:
    """("threads" | "processes", reason) for a flight of ``duration_s`` seconds; ``workers``
    (else ``$JVSLAM_SIM_WORKERS``, else "auto") forces one of them."""
    req = workers if workers is not None else os.environ.get(ENV_VAR, "") or "auto"
    req = req.strip().lower()
    if req not in _MODES:
        raise ValueError(f"{ENV_VAR} / workers must be one of {_MODES}, got {req!r}")
    if req != "auto":
        return req, f"forced by {'workers=' if workers is not None else ENV_VAR + '='}{req}"
    ncpu = os.cpu_count() or 1
    if ncpu < 2:
        return "threads", f"only {ncpu} CPU"
    if duration_s < MIN_PROCESS_FLIGHT_S:
        return "threads", (
            f"{duration_s:g} s flight < {MIN_PROCESS_FLIGHT_S:g} s: process start-up does not pay"
        )
    return "processes", f"{duration_s:g} s flight on {ncpu} CPUs"


def _worker_main(
    cfg_json: str,
    x64: bool,
    jpeg_quality: int | None,
    parent_pid: int,
    setup_q: Any,
    tasks: Any,
    results: Any,
) -> None:
    """Worker process: camera + ray grid, then the scene from ``setup_q``, then jobs
    ``(i, Job)`` from ``tasks`` -> ``(i, jpeg bytes (rgb uint8 array when ``jpeg_quality``
    is None) | None, error text | None)``."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us (terminate)
    try:
        import cv2

        cv2.setNumThreads(1)  # 2 processes on 2 cores: no OpenCV worker threads
        import json

        import jax

        jax.config.update("jax_enable_x64", bool(x64))
        from ..io._ros2 import encode_image
        from ._config import SimConfig
        from ._flight import make_camera
        from ._scene import camera_rays, prepare_renderer, render_exposure, supersampled_camera

        cfg = SimConfig.from_dict(json.loads(cfg_json))
        camera = make_camera(cfg)
        camera_rays(supersampled_camera(camera, cfg.supersample))  # while the parent builds
        scene = setup_q.get()
        prepare_renderer(scene, camera, cfg.supersample)
    except BaseException:  # noqa: BLE001
        results.put((-1, None, traceback.format_exc()))
        return
    while True:
        try:
            task = tasks.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent_pid:  # parent gone: do not linger
                return
            continue
        if task is None:
            return
        i, (p, q, gain, offset) = task
        try:
            rgb, _ = render_exposure(
                scene, camera, p, q, None, gain, cfg.pixel_noise, offset, cfg.supersample
            )
            out = rgb if jpeg_quality is None else encode_image(rgb, "jpeg", jpeg_quality)
            results.put((i, out, None))
        except Exception:  # noqa: BLE001
            results.put((i, None, traceback.format_exc()))


@contextlib.contextmanager
def _main_not_reimported() -> Iterator[None]:
    """Hide ``__main__``'s file and spec while processes start: "spawn" children would
    re-import the main module (running an unguarded script's top level again, which could
    write the flight a second time); the workers need only ``jvslam.sim._parallel``."""
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__dict__["__spec__"] = None
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)


class WorkerError(RuntimeError):
    """A worker process failed or died."""


class ProcessRenderer:
    """``workers`` spawned processes rendering + JPEG-encoding the frames of one flight.

    Use as a context manager (workers are terminated on exit, also on errors / Ctrl-C):
    construct it early (the workers import and build their ray grid meanwhile), ``start(scene,
    n_frames, job)`` once the scene exists, then ``jpeg(i)`` for i = 0, 1, ... (any order
    works; sequential access keeps ``in_flight`` jobs queued ahead). ``jpeg_quality=None``:
    ``jpeg(i)`` returns the (H, W, 3) uint8 RGB frame instead of JPEG bytes.
    """

    def __init__(
        self,
        cfg_json: str,
        jpeg_quality: int | None,
        workers: int = 2,
        method: str = "spawn",
        in_flight: int = _IN_FLIGHT,
    ) -> None:
        import jax

        ctx = mp.get_context(method)
        self._setup = ctx.Queue()
        self._tasks = ctx.Queue()
        self._results = ctx.Queue()
        self._in_flight = max(1, int(in_flight))
        self._n = 0
        self._job: Callable[[int], Job] | None = None
        self._submitted: set[int] = set()
        self._next = 0  # next frame index to submit in sequential order
        self._done: dict[int, bytes] = {}
        self._procs = []
        self._closed = False
        args = (
            cfg_json,
            bool(jax.config.jax_enable_x64),
            None if jpeg_quality is None else int(jpeg_quality),
            os.getpid(),
            self._setup,
            self._tasks,
            self._results,
        )
        try:
            with _main_not_reimported():
                for _ in range(max(1, int(workers))):
                    p = ctx.Process(target=_worker_main, args=args, daemon=True)
                    p.start()
                    self._procs.append(p)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> ProcessRenderer:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(terminate=exc_type is not None)

    def start(self, scene: Any, n_frames: int, job: Callable[[int], Job]) -> None:
        """Send the scene to every worker and queue the first jobs; ``job(i)`` gives frame
        i's exposure."""
        self._n = int(n_frames)
        self._job = job
        for _ in self._procs:
            self._setup.put(scene)
        self._fill(0)

    def _submit(self, i: int) -> None:
        assert self._job is not None
        self._tasks.put((i, self._job(i)))
        self._submitted.add(i)

    def _fill(self, i: int) -> None:
        self._next = max(self._next, i)
        while self._next < min(i + self._in_flight, self._n):
            if self._next not in self._submitted:
                self._submit(self._next)
            self._next += 1

    def jpeg(self, i: int) -> Any:
        """JPEG bytes of frame i (blocks until a worker has rendered it); WorkerError when a
        worker failed or died."""
        if self._job is None:
            raise RuntimeError("ProcessRenderer.start() was not called")
        if i not in self._submitted and i not in self._done:
            self._submit(i)
        self._fill(i + 1)
        waited = 0.0
        while i not in self._done:
            try:
                j, data, err = self._results.get(timeout=_POLL_S)
            except queue.Empty:
                dead = [p for p in self._procs if not p.is_alive()]
                if dead:
                    raise WorkerError(
                        f"render worker exited (exit code {dead[0].exitcode})"
                    ) from None
                waited += _POLL_S
                if waited > _STALL_S:
                    raise WorkerError(f"no frame from the workers in {_STALL_S:g} s") from None
                continue
            waited = 0.0
            if err is not None:
                where = "start-up" if j < 0 else f"frame {j}"
                raise WorkerError(f"render worker failed ({where}):\n{err}")
            self._done[j] = data
        self._submitted.discard(i)
        for k in [k for k in self._done if k < i]:  # frames skipped by the caller
            del self._done[k]
            self._submitted.discard(k)  # asked for later: rendered again
        return self._done.pop(i)

    def close(self, terminate: bool = False) -> None:
        """Stop the workers (sentinels, then terminate whatever still runs; ``terminate``: at
        once, for errors and Ctrl-C, without waiting for queued jobs); idempotent."""
        if self._closed:
            return
        self._closed = True
        procs, self._procs = self._procs, []
        for q in (self._tasks, self._setup):
            q.cancel_join_thread()  # never block on undelivered jobs
        for p in procs:
            if terminate and p.is_alive():
                p.terminate()
            elif p.is_alive():
                try:
                    self._tasks.put(None)
                except (OSError, ValueError):
                    pass
        for p in procs:
            p.join(timeout=2.0)
            if p.is_alive():
                p.terminate()
                p.join(timeout=2.0)
            if p.is_alive():
                p.kill()
                p.join()
        for q in (self._tasks, self._setup, self._results):
            q.close()

"""Process-parallel rendering of simulated flights (jvslam.sim._parallel): worker frames are
bit-identical to Simulation.render, the process and thread paths write the same MCAP, and
the workers never outlive their pool."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import small_sim_config

from jvslam.io._dataset import CameraInfo, Dataset, ImageStream
from jvslam.io._mcap import read_mcap, write_mcap
from jvslam.io._ros2 import encode_image
from jvslam.sim import Simulation, write_simulated_flight
from jvslam.sim._flight import frame_count
from jvslam.sim._parallel import (
    ENV_VAR,
    MIN_PROCESS_FLIGHT_S,
    ProcessRenderer,
    WorkerError,
    choose_mode,
)

small = small_sim_config


def test_choose_mode(monkeypatch):
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert choose_mode(MIN_PROCESS_FLIGHT_S - 1)[0] == "threads"
    long = choose_mode(60.0)[0]
    assert long == ("processes" if (__import__("os").cpu_count() or 1) >= 2 else "threads")
    assert choose_mode(1.0, "processes")[0] == "processes"
    assert choose_mode(60.0, "threads")[0] == "threads"
    monkeypatch.setenv(ENV_VAR, "Processes")
    assert choose_mode(1.0)[0] == "processes"
    assert choose_mode(1.0, "threads")[0] == "threads"  # the argument wins
    monkeypatch.setenv(ENV_VAR, "gpu")
    with pytest.raises(ValueError, match=ENV_VAR):
        choose_mode(60.0)


def test_frame_count():
    cfg = small(duration_s=3.0)
    assert frame_count(cfg) == Simulation(cfg).t_frames.shape[0]


@pytest.mark.slow  # two worker processes (jax import, scene, renders): ~10 s on 2 idle cores
def test_worker_frames_bit_identical_and_errors():
    """Raw worker frames == Simulation.render(i) (random access and in order, with noise and
    motion blur); a failing job raises WorkerError; close() leaves no live process."""
    cfg = small(duration_s=2.0, motion_blur_subframes=3)
    sim = Simulation(cfg)
    n = sim.t_frames.shape[0]
    bad = n - 1

    def job(i):
        p, q, g, o = sim._job(i)
        return (p, q[:, :2], g, o) if i == bad else (p, q, g, o)  # wrong quaternion shape

    with ProcessRenderer(cfg.to_json(), None, in_flight=3) as pool:
        procs = list(pool._procs)
        assert len(procs) == 2
        pool.start(sim.scene, n, job)
        for i in [0, 1, 2, 7, 3, 4]:
            np.testing.assert_array_equal(pool.jpeg(i), sim.render(i)[0], err_msg=f"frame {i}")
        with pytest.raises(WorkerError, match=f"frame {bad}"):
            pool.jpeg(bad)
    assert all(not p.is_alive() for p in procs)
    sim.close()


@pytest.mark.slow  # renders and writes a flight twice (processes and threads)
def test_process_and_thread_paths_write_the_same_file(tmp_path):
    cfg = small(duration_s=3.0)
    a = write_simulated_flight(cfg, tmp_path / "p.mcap", workers="processes")
    b = write_simulated_flight(cfg, tmp_path / "t.mcap", workers="threads")
    assert a.read_bytes() == b.read_bytes()
    back = read_mcap(a)
    sim = Simulation(cfg)
    cam = back.images["camera"]
    assert len(cam) == sim.t_frames.shape[0]
    for i in (0, len(cam) // 2, len(cam) - 1):  # the JPEG of the exact render, copied
        ref = encode_image(sim.render(i)[0], "jpeg", cfg.jpeg_quality)
        assert cam.loader.compressed(i) == ("jpeg", ref)
    sim.close()


def test_write_mcap_copies_pre_encoded_frames(tmp_path):
    """A loader with ``compressed(i)`` supplies the JPEG bytes write_mcap stores; others are
    encoded from ``loader(i)``."""
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    # encoded at another quality than write_mcap's: copied bytes are recognisable
    enc = [encode_image(f, "jpeg", 40) for f in frames]

    class Loader:
        def compressed(self, i):
            return ("jpeg", enc[i]) if i != 1 else None  # None: write_mcap encodes

        def __call__(self, i):
            return frames[i]

    t = np.array([1, 2, 3], np.int64) * 50_000_000
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    ds = Dataset(
        streams={},
        images={"camera": ImageStream(t, Loader(), 64, 48, "rgb8")},
        camera_info={"camera": CameraInfo(64, 48, K, np.zeros(5), "plumb_bob")},
    )
    path = write_mcap(ds, tmp_path / "e.mcap", jpeg_quality=95)
    cam = read_mcap(path).images["camera"]
    assert cam.loader.compressed(0) == ("jpeg", enc[0])
    assert cam.loader.compressed(2) == ("jpeg", enc[2])
    assert cam.loader.compressed(1) == ("jpeg", encode_image(frames[1], "jpeg", 95))

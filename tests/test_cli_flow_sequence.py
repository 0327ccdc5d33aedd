"""`jvslam flow` over sequences (folder, video, flight topic) and argument checks before any
compilation. Frames are crops of one random texture moving by whole pixels, so the true flow is
exact: (-2, -1) px per frame step."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from jvslam import _cache

H, W, LEVELS = 96, 128, 2  # small frames and few levels: one short compilation per module
STEP = (2, 1)  # crop origin moves +2 px in x, +1 px in y per frame -> flow (-2, -1) px


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("flowseq")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(_cache.ENV_DIR, str(root / "cache"))  # shared: the flow compiles once here
        mp.delenv(_cache.ENV_OFF, raising=False)
        rng = np.random.default_rng(3)
        big = rng.uniform(0, 255, (H + 40, W + 60, 3)).astype(np.float32)
        big = cv2.GaussianBlur(big, (0, 0), 1.8)
        big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        frames = [
            big[10 + k * STEP[1] : 10 + k * STEP[1] + H, 10 + k * STEP[0] : 10 + k * STEP[0] + W]
            for k in range(6)
        ]
        folder = root / "frames"
        folder.mkdir()
        for k, f in enumerate(frames):  # natural sort: f2 before f10
            cv2.imwrite(str(folder / f"f{k if k < 5 else 10}.png"), f[:, :, ::-1])
        yield root, folder, [np.ascontiguousarray(f) for f in frames]


def _main(argv, capsys):
    from jvslam.cli import main

    rc = main(argv)
    out = capsys.readouterr()
    return rc, out


def test_folder_sequence_npz_per_pair_and_video(env, capsys):
    root, folder, _ = env
    rc, out = _main(
        ["flow", str(folder), "--levels", str(LEVELS), "--out", str(root / "run.npz"),
         "--video", str(root / "arrows.mp4"), "--json"],
        capsys,
    )
    assert rc == 0, out.err
    s = json.loads(out.out)
    assert s["kind"] == "folder" and s["pairs"] == 5 and s["size"] == [W, H]
    assert s["pairs_per_s"] > 0 and "compiling flow for 128x96" in out.err
    z = np.load(root / "run.npz")
    assert z["flow"].shape == (5, 4 ** (LEVELS - 1), 2)
    np.testing.assert_array_equal(z["pairs"], [[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]])
    ok = ~z["failed"]
    assert ok.mean() > 0.9
    np.testing.assert_allclose(np.median(z["flow"][ok], axis=0), [-STEP[0], -STEP[1]], atol=0.1)
    cap = cv2.VideoCapture(str(root / "arrows.mp4"))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert n == 5
    # second run: the compiled flow comes from the cache; per-pair .flo files, every 2nd frame
    rc, out = _main(
        ["flow", str(folder), "--levels", str(LEVELS), "--every", "2", "--out",
         str(root / "pairs"), "--per-pair", "flo", "--json"],
        capsys,
    )
    assert rc == 0, out.err
    s = json.loads(out.out)
    assert s["compile_source"] == "cache" and "loaded from cache" in out.err
    files = sorted(p.name for p in (root / "pairs").glob("*.flo"))
    assert files == ["flow_000000_000002.flo", "flow_000002_000004.flo"]
    from jvslam.flow import read_flo

    dense, valid = read_flo(root / "pairs" / files[0])
    assert dense.shape == (H, W, 2)
    np.testing.assert_allclose(np.median(dense[valid], 0), [-2 * STEP[0], -2 * STEP[1]], atol=0.2)


def test_flight_camera_topic_with_range(env, capsys):
    from jvslam.io import Dataset, ImageStream, write_mcap

    root, _, frames = env
    t_ns = np.arange(len(frames), dtype=np.int64) * 55_000_000
    stream = ImageStream(t_ns, lambda i: frames[i], W, H, topic="/cam/front")
    path = write_mcap(
        Dataset(images={"camera": stream}), root / "f.mcap", image_format="png",
        topic_map={"camera": "/cam/front"},
    )
    rc, out = _main(
        ["flow", str(path), "--camera", "/cam/front", "--range", "1:5", "--levels", str(LEVELS),
         "--out", str(root / "flight.npz"), "--json"],
        capsys,
    )
    assert rc == 0, out.err
    s = json.loads(out.out)
    assert s["kind"] == "flight" and s["pairs"] == 3 and s["range"] == [1, 5]
    z = np.load(root / "flight.npz")
    np.testing.assert_array_equal(z["t_ns"][:, 0], t_ns[1:4])
    ok = ~z["failed"]
    np.testing.assert_allclose(np.median(z["flow"][ok], axis=0), [-STEP[0], -STEP[1]], atol=0.1)
    rc, out = _main(["flow", str(path), "--camera", "/nope"], capsys)
    assert rc == 2 and "/cam/front" in out.err  # names the topics the file has


def test_bad_arguments_rejected_before_compiling(env, capsys, monkeypatch, tmp_path):
    root, folder, _ = env

    def no_compile(*a, **k):
        raise AssertionError("compiled before validating the arguments")

    monkeypatch.setattr(_cache, "compile_cached", no_compile)
    a = str(folder / "f0.png")
    cases = [
        (["flow", a, a, "--fine-window", "26"], "26x19"),
        (["flow", a, a, "--fine-window", "1x9"], "2x2"),
        (["flow", a, a, "--strategy", "magic"], "--strategy"),
        (["flow", a, a, "--levels", "0"], "--levels"),
        (["flow", a, a, "--levels", "9"], "n_levels <= "),
        (["flow", a, a, "--range", "1:3"], "sequences"),
        (["flow", str(folder), "--every", "0"], "--every"),
        (["flow", str(folder), "--range", "4:5"], "at least two"),
        (["flow", str(folder), "--range", "x"], "A:B"),
        (["flow", str(folder), "--out", str(tmp_path / "o.flo")], "folder or one .npz"),
        (["flow", str(tmp_path / "missing")], "not found"),
        (["flow", a], "one image"),
        (["flow", a, a, a], "two images"),
    ]
    for argv, msg in cases:
        rc, out = _main(argv, capsys)
        assert rc == 2 and msg in out.err, (argv, out.err)
        assert "Traceback" not in out.err

"""Outputs of a SLAM run: the Foxglove MCAP decodes back to what was written; plots render."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from jvslam.pipeline._foxglove import FoxgloveFrame, ellipse_points, write_foxglove_mcap


def _frames(n=5, L=7, seed=0):
    rng = np.random.default_rng(seed)
    for i in range(n):
        st = rng.integers(0, 4, L)
        yield FoxgloveFrame(
            t_ns=1_000_000_000 + i * 50_000_000,
            p_body_ned=rng.normal(size=3),
            q_ned_from_body=np.array([1.0, 0.0, 0.0, 0.0]),
            p_gt_ned=rng.normal(size=3),
            q_gt=np.array([0.0, 1.0, 0.0, 0.0]),
            landmarks_ned=rng.normal(size=(L, 3)) * 50,
            landmark_state=st,
            pixels=rng.uniform(0, 400, (L, 2)),
            search_cov=np.tile(np.diag([4.0, 9.0]), (L, 1, 1)),
            image=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
            map_ned=rng.normal(size=(20, 3)),
        )


def test_ellipse_points_lie_on_the_n_sigma_contour():
    cov = np.array([[9.0, 2.0], [2.0, 4.0]])
    c = np.array([100.0, 50.0])
    pts = ellipse_points(c, cov, n_sigma=3.0, n=40)
    d = pts - c
    m = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(m, 9.0, rtol=1e-9)


def test_foxglove_mcap_round_trip(tmp_path):
    from mcap.reader import make_reader

    frames = list(_frames())
    path = tmp_path / "run.mcap"
    counts = write_foxglove_mcap(path, iter(frames), R_cam_from_body=np.eye(3))
    assert counts["/slam/pose"] == 5 and counts["/camera/image"] == 5
    seen = {}
    with open(path, "rb") as fh:
        r = make_reader(fh)
        for schema, channel, msg in r.iter_messages():
            seen.setdefault(channel.topic, []).append(
                (schema.name, json.loads(msg.data), msg.log_time)
            )
    assert seen["/slam/pose"][0][0] == "foxglove.PoseInFrame"
    # pose: quaternion reordered to x, y, z, w
    pose = seen["/slam/pose"][2][1]["pose"]
    np.testing.assert_allclose(
        [pose["position"][k] for k in "xyz"], frames[2].p_body_ned, rtol=0, atol=1e-12
    )
    assert seen["/truth/pose"][0][1]["pose"]["orientation"] == {
        "x": 1.0,
        "y": 0.0,
        "z": 0.0,
        "w": 0.0,
    }
    # point cloud bytes decode to the active landmarks, in order
    name, cloud, t = seen["/slam/landmarks"][3]
    assert name == "foxglove.PointCloud" and t == frames[3].t_ns
    rec = np.frombuffer(
        base64.b64decode(cloud["data"]), dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)]
    )
    act = frames[3].landmark_state > 0
    np.testing.assert_allclose(rec["xyz"], frames[3].landmarks_ned[act].astype(np.float32))
    # one circle and one ellipse per drawn landmark
    ann = seen["/camera/annotations"][1][1]
    assert len(ann["circles"]) == int(np.sum(frames[1].landmark_state > 0))
    assert len(ann["points"]) == len(ann["circles"])
    # the image decodes
    import cv2

    img = cv2.imdecode(
        np.frombuffer(base64.b64decode(seen["/camera/image"][0][1]["data"]), np.uint8), 1
    )
    assert img.shape == (48, 64, 3)
    # map at most once per second of log time
    assert len(seen["/slam/map"]) == 1


def test_plots_render(tmp_path):
    pytest.importorskip("matplotlib")
    from jvslam.pipeline._plots import plot_camera_view, plot_errors, plot_map_3d

    fr = list(_frames(2))
    p = plot_camera_view(
        tmp_path / "cam.png",
        [f.image for f in fr],
        [f.pixels for f in fr],
        [f.search_cov for f in fr],
        [f.landmark_state for f in fr],
        ["a", "b"],
    )
    assert p.stat().st_size > 1000
    t = np.linspace(0, 10, 50)
    e = np.random.default_rng(1).normal(size=(50, 3))
    p = plot_errors(
        tmp_path / "err.png",
        t,
        e,
        np.ones((50, 3)),
        np.abs(e[:, 0]),
        err_ins=2 * e,
        t_gps=t,
        err_gps=3 * e,
        nees=np.abs(e[:, 1]) * 6,
        nees_band=(1.2, 14.4),
        n_active=np.arange(50),
    )
    assert p.stat().st_size > 1000
    traj = np.cumsum(e, axis=0)
    p = plot_map_3d(tmp_path / "map.png", traj, traj + 1, e * 20, e[:5] * 10)
    assert p.stat().st_size > 1000

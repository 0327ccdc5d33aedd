"""The demo's figures: ins.png (INS vs GPS vs flight controller, 3-sigma legend) and flow.png
(arrow scale, failed windows, error-vs-ground-truth panel), from synthetic tracks (no flight)."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np


def test_demo_plots_write_both_figures(tmp_path):
    from jvslam.cli._demo_cmd import _plots

    rng = np.random.default_rng(0)
    n = 200
    t = np.linspace(0.0, 20.0, n)
    p_gt = np.stack([10 * np.cos(t / 5), 10 * np.sin(t / 5), -30 + 0 * t], -1)
    gps_ok = np.arange(n) % 4 == 0
    att_ok = np.arange(n) % 2 == 0
    tracks = {
        "t": t,
        "p_gt": p_gt,
        "p_ins": p_gt + rng.normal(0, 0.5, (n, 3)),
        "p_gps": p_gt + rng.normal(0, 2.0, (n, 3)),
        "gps_ok": gps_ok,
        "sd": np.full((n, 3), 0.6),
        "att_err": np.abs(rng.normal(0, 1.0, n)),
        "att_err_fc": np.abs(rng.normal(0, 2.0, int(att_ok.sum()))),
        "att_ok": att_ok,
    }
    img = np.zeros((120, 160, 3), np.uint8)
    img[..., 1] = 120  # green field
    ys, xs = np.mgrid[7.5:120:15, 10:160:20]
    centers = np.stack([xs.ravel(), ys.ravel()], -1)
    flow = np.tile([2.0, -1.0], (len(centers), 1))
    failed = np.zeros(len(centers), bool)
    failed[:3] = True
    res = SimpleNamespace(centers=centers, flow=flow, failed=failed)
    gt = flow + rng.normal(0, 0.2, flow.shape)
    has_gt = np.ones(len(centers), bool)
    has_gt[-8:] = False  # sky
    paths = _plots(tmp_path, tracks, (img, res, 5, gt, has_gt))
    assert [p.rsplit("/", 1)[-1] for p in paths] == ["ins.png", "flow.png"]
    for p in paths:
        im = cv2.imread(p)
        assert im is not None and im.shape[0] > 300 and im.std() > 10

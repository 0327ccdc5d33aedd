"""Why the GoPro clip does not calibrate (issue 11 real data / issue 12): in-camera stabilisation.

``jvslam calibrate flight`` on the GoPro MAX clip in ``../shared/data/video-imu`` finds no time
offset that explains the camera rotation (best normalised residual ~1.8, < 0.01 typical). This
measures why. For every consecutive frame pair it compares the camera rotation measured from
the video (the calibration's stage 1: flow + epipolar rotation fit,
``jvslam.calibration.camera_rotations``) with three predictions through the camera-as-body
mount (camera z = body forward):

* ``gyro``: the gyro integrated between the two frame times (the body's rotation);
* ``CORI``: GoPro's own camera-orientation quaternions at the two frames (same body rotation);
* ``CORI x IORI``: the camera orientation composed with GoPro's *image* orientation (IORI,
  the rotation of the stabilised image relative to the camera body), i.e. the rotation the
  stabilised video really shows, in either composition order.

If the video were not stabilised, ``gyro`` / ``CORI`` would match it to the flow's noise; the
clip's IORI is far from identity (median 2 deg, up to 19 deg), and the prediction that
composes it is the one that matches. The lens is a nominal equidistant fisheye (focal from a
118 deg horizontal field of view, ``--fx`` to change it); the comparison is of rotation angles
between predictions, so a focal error scales all of them alike.

    nice -n 10 .venv/bin/python experiments/gopro_stabilization.py [--max-frames 120]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

SHARED = Path(
    os.environ.get("JVSLAM_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)
CLIP = SHARED / "video-imu" / "gopro-max-heromode" / "max-heromode.mp4"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clip", type=Path, default=CLIP)
    ap.add_argument("--fx", type=float, default=412.0, help="equidistant focal (px)")
    ap.add_argument("--max-frames", type=int, default=120)
    a = ap.parse_args()
    if not a.clip.exists():
        raise SystemExit(f"GoPro clip not found: {a.clip} (set JVSLAM_SHARED_DATA)")

    from scipy.spatial.transform import Rotation

    from jvslam.calibration._body_rotation import make_body_rates, relative_rotation
    from jvslam.calibration._flight import camera_rotations
    from jvslam.io.importers import gopro_quat_to_frd, import_gopro
    from jvslam.models import Camera

    ds = import_gopro(a.clip, frames=True)
    images = ds.images["camera"]
    w, h = images.width, images.height
    K = np.array([[a.fx, 0, (w - 1) / 2], [0, a.fx, (h - 1) / 2], [0, 0, 1.0]])
    cam = Camera.from_opencv(K, np.zeros(4), w, h, "fisheye")
    R_cb = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # camera-as-body
    idx = np.arange(min(len(images), a.max_frames))
    t_ref = int(images.t_ns[0])
    rot = camera_rotations(images, cam, t_ref, idx)
    phi_cam = np.asarray(rot.phi)  # Log(R_c(k-1)_from_c(k))
    ok = ~np.asarray(rot.low_texture)

    def per_frame(stream: str, key: str, raw: bool) -> Rotation:
        s = ds.streams[stream]
        q = np.asarray(s[key], float)
        t = (np.asarray(s.t_ns) - t_ref) * 1e-9
        if raw:  # GoPro (w, X, Z, Y) -> FRD, as the importer does for CORI
            q = gopro_quat_to_frd(q)
        R = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
        tf = (images.t_ns[idx] - t_ref) * 1e-9
        j = np.clip(np.searchsorted(t, tf - 1e-4), 0, len(t) - 1)  # the frame's own sample
        return Rotation.from_matrix(R[j])

    cori = per_frame("camera_orientation", "q_ref_from_body", raw=False)
    iori = per_frame("image_orientation", "q_raw", raw=True)

    # gyro integrated between frame times (body rates, FRD): the flight calibration's own
    # piecewise-linear integration
    imu = ds.streams["imu"]
    tg = (np.asarray(imu.t_ns) - t_ref) * 1e-9
    rates = make_body_rates(tg, np.asarray(imu["gyro"], float))
    tf = (images.t_ns[idx] - t_ref) * 1e-9
    phi_body = np.asarray(relative_rotation(rates, tf[:-1], tf[1:]))
    def to_cam(r_body: Rotation) -> np.ndarray:
        return (Rotation.from_matrix(R_cb) * r_body * Rotation.from_matrix(R_cb.T)).as_rotvec()

    preds = {
        "gyro": np.stack([to_cam(Rotation.from_rotvec(v)) for v in phi_body]),
        "CORI": np.stack([to_cam(cori[k].inv() * cori[k + 1]) for k in range(len(tf) - 1)]),
    }
    img_a = cori * iori
    img_b = cori * iori.inv()
    preds["CORI x IORI"] = np.stack(
        [to_cam(img_a[k].inv() * img_a[k + 1]) for k in range(len(tf) - 1)]
    )
    preds["CORI x IORI^-1"] = np.stack(
        [to_cam(img_b[k].inv() * img_b[k + 1]) for k in range(len(tf) - 1)]
    )
    ang = lambda v: np.degrees(np.linalg.norm(v, axis=-1))  # noqa: E731
    print(
        f"{a.clip.name}: {len(idx)} frames, {int(ok.sum())} textured pairs, nominal "
        f"equidistant fx = {a.fx:g} px"
    )
    print(
        f"IORI angle from identity (deg): median {np.median(iori.magnitude()) * 57.3:.2f}, "
        f"max {np.max(iori.magnitude()) * 57.3:.2f}"
    )
    print(f"measured camera rotation per pair (deg): median {np.median(ang(phi_cam[ok])):.3f}")
    print(
        "\n| prediction | median rotation (deg) | RMS error vs video (deg) | "
        "median error (deg) | error / video rotation |"
    )
    print("|---|---|---|---|---|")
    for name, p in preds.items():
        e = ang(phi_cam[ok] - p[ok])
        print(
            f"| {name} | {np.median(ang(p[ok])):.3f} | {np.sqrt(np.mean(e**2)):.3f} | "
            f"{np.median(e):.3f} | {np.median(e) / np.median(ang(phi_cam[ok])):.2f} |"
        )


if __name__ == "__main__":
    main()

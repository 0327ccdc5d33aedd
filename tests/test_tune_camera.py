"""jvslam.tune.InsCameraModel: the camera-rotation term on the INS replay.

References: scipy rotations for the predicted camera rotation and the Gaussian log-likelihood
per pair (numpy), computed from the INS replay's own attitudes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jvslam.tune import (
    InsCameraFlight,
    InsCameraModel,
    InsModel,
    camera_pairs_for_steps,
    ins_param_set,
    prepare_ins_flight,
    put_batch,
    stack_camera_flights,
)


def test_camera_pairs_for_steps_maps_pairs_to_consecutive_frames():
    # steps hold frames 3, 4, 5, 7 (6 dropped); pairs end at frames 1..7
    fi = np.array([3, 4, 5, 7])
    ends = np.arange(1, 8)
    phi = np.arange(21, dtype=float).reshape(7, 3)
    cov = np.tile(np.eye(3), (7, 1, 1)) * np.arange(1, 8)[:, None, None]
    valid = np.ones(7, bool)
    valid[3] = False  # the pair ending at frame 4
    p, c, ok = camera_pairs_for_steps(fi, ends, phi, cov, valid)
    assert ok.tolist() == [False, False, True, False]  # 4: invalid pair; 7: frame 6 missing
    np.testing.assert_array_equal(p[2], phi[4])  # pair ending at frame 5
    assert c[2, 0, 0] == 5.0


def _q_wxyz_to_rot(q):
    q = np.asarray(q)
    return Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], -1))


@pytest.mark.slow
def test_camera_term_equals_numpy_likelihood():
    """InsCameraModel's log-likelihood minus InsModel's equals the Gaussian log-likelihood of
    the pairs against R_cb Log(R_post(k-1)^T R_prior(k)) computed with scipy; padding steps
    and invalid pairs contribute nothing."""
    from jvslam.sim import SimConfig, simulate_flight

    ds = simulate_flight(SimConfig(duration_s=3.0, seed=4))
    ins = prepare_ins_flight(ds, settle_s=0.5)
    S = len(ins.t_cam)
    rng = np.random.default_rng(0)
    phi = 0.01 * rng.standard_normal((S, 3))
    A = rng.standard_normal((S, 3, 3)) * 1e-3
    cov = A @ np.swapaxes(A, 1, 2) + 1e-6 * np.eye(3)
    ok = np.ones(S, bool)
    ok[0] = ok[5] = False
    fl = InsCameraFlight(ins, phi, np.linalg.inv(cov), ok, np.asarray(1.0))
    batch = stack_camera_flights([fl], 16)
    R_cb = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    ps = ins_param_set(calibration={"t_offset_cam_to_imu": float(ins.offset0),
                                    "R_cam_from_body": R_cb})
    with jax.enable_x64(True):
        one = jax.tree.map(lambda a: a[0], put_batch(batch))
        vals = ps.from_unconstrained(jnp.asarray(ps.to_unconstrained()))
        model = InsCameraModel(chunk=16)
        out = jax.jit(model)(vals, one)
        base, q_prior = jax.jit(lambda v, f: InsModel(chunk=16).replay(v, f, True))(vals, one.ins)
    d = np.asarray(out.log_likelihood - base.log_likelihood)
    q_post = np.asarray(base.q)
    n = batch.phi.shape[1]
    ref = np.zeros(n)
    for k in range(1, S):
        if not ok[k]:
            continue
        Rb = (_q_wxyz_to_rot(q_post[k - 1]).inv() * _q_wxyz_to_rot(np.asarray(q_prior)[k])).as_matrix()
        pred = Rotation.from_matrix(R_cb @ Rb @ R_cb.T).as_rotvec()
        r = phi[k] - pred
        ref[k] = -0.5 * r @ np.linalg.solve(cov[k], r) - 0.5 * np.log(np.linalg.det(2 * np.pi * cov[k]))
    np.testing.assert_allclose(d, ref, rtol=1e-9, atol=1e-9)
    assert np.all(d[S:] == 0) and d[5] == 0 and d[0] == 0

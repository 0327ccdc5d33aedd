"""jvslam.tune: parameters, guarded losses, gradients through whole replays, the tuner, sharding.

References: an independent numpy Kalman filter + scipy maximum likelihood for the 1-D
random-walk model; central finite differences for every INS parameter's gradient (float64).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam.tune import (
    InsModel,
    Loss,
    Param,
    ParamSet,
    RandomWalkFlight,
    RandomWalkModel,
    evaluate,
    ins_param_set,
    make_objective,
    noise_from_values,
    prepare_ins_flight,
    put_batch,
    stack_flights,
    tune,
    values_from_noise,
    write_tuned_toml,
)

Q_TRUE, R_TRUE = 0.3, 0.8
RW_PARAMS = (
    Param("sigma_process", "log", "u/sqrt(s)", 1e-4, 1e3),
    Param("sigma_measurement", "log", "u", 1e-4, 1e3),
)


def rw_flight(seed: int, S: int = 400, q: float = Q_TRUE, r: float = R_TRUE) -> RandomWalkFlight:
    rng = np.random.default_rng(seed)
    dt = np.full(S, 0.1)
    x = np.cumsum(rng.standard_normal(S) * q * np.sqrt(dt))
    z = x + rng.standard_normal(S) * r
    one = np.ones(S, bool)
    return RandomWalkFlight(z, dt, one, x, np.asarray(0.0), np.asarray(4.0), one, np.asarray(1.0))


def rw_nll_numpy(log_q: float, log_r: float, flights) -> float:
    """Independent reference: scalar Kalman filter NLL per step in plain numpy."""
    q, r = np.exp(2 * log_q), np.exp(2 * log_r)
    total, n = 0.0, 0
    for f in flights:
        x, P = float(f.x0), float(f.P0)
        for z, dt in zip(f.z, f.dt, strict=True):
            P += q * dt
            S = P + r
            e = z - x
            total += 0.5 * (e * e / S + np.log(2 * np.pi * S))
            K = P / S
            x += K * e
            P *= 1 - K
            n += 1
    return total / n


def test_param_set_round_trip_bounds_and_prior():
    ps = ins_param_set({"sigma_gps_h": 0.25}, tune=["sigma_gps_h", "sigma_baro"],
                       calibration={"t_offset_cam_to_imu": 0.2}, prior_sigma={"sigma_baro": 1.0})
    assert ps.size == 2 and ps.frozen >= {"sigma_gyro", "t_offset_cam_to_imu"}
    u = ps.to_unconstrained()
    np.testing.assert_allclose(u, np.log([0.25, 0.5]))
    assert ins_param_set(tune=["t_offset_cam_to_imu"], calibration={
        "t_offset_cam_to_imu": 0.2}).to_unconstrained()[0] == pytest.approx(200.0)  # ms units
    vals = ps.natural(u)
    assert vals["sigma_gps_h"] == pytest.approx(0.25) and vals["t_offset_cam_to_imu"] == 0.2
    with jax.enable_x64(True):
        # projection: NaN -> initial, out of bounds -> clipped
        up = np.asarray(ps.project(jnp.array([np.nan, 1e6])))
        np.testing.assert_allclose(up, [np.log(0.25), np.log(100.0)])
        assert float(ps.prior_penalty(jnp.asarray(u) + jnp.array([0.0, 2.0]))) == pytest.approx(2.0)
    # InsNoise round trip through the log values
    noise = noise_from_values({k: jnp.log(jnp.asarray(v)) for k, v in ps.natural(u).items()})
    back = values_from_noise(noise)
    assert back["sigma_gps_h"] == pytest.approx(0.25) and back["sigma_accel"] == pytest.approx(2e-2)
    # so3: tangent at R0, value R0 exp(u)
    from scipy.spatial.transform import Rotation

    R0 = Rotation.from_euler("xyz", [10, -20, 5], degrees=True).as_matrix()
    rs = ParamSet((Param("R_cam_from_body", "so3", "rad", 0.0, 0.5),), {"R_cam_from_body": R0})
    R1 = R0 @ Rotation.from_rotvec([0.01, -0.02, 0.03]).as_matrix()
    u1 = rs.to_unconstrained({"R_cam_from_body": R1})
    np.testing.assert_allclose(u1, [0.01, -0.02, 0.03], atol=1e-12)
    np.testing.assert_allclose(rs.natural(u1)["R_cam_from_body"], R1, atol=1e-12)
    with pytest.raises(ValueError, match="unknown parameters"):
        ins_param_set({"sigma_nope": 1.0})
    with pytest.raises(ValueError, match="positive"):
        ins_param_set({"sigma_gps_h": -1.0})


def test_random_walk_objective_equals_numpy_kalman_filter():
    flights = [rw_flight(s, S=150) for s in range(2)] + [rw_flight(7, S=90)]  # unequal lengths
    ps = ParamSet(RW_PARAMS, {"sigma_process": 0.5, "sigma_measurement": 0.6})
    v, m = evaluate(flights, ps, model=RandomWalkModel(chunk=32), loss="nll")
    ref = rw_nll_numpy(np.log(0.5), np.log(0.6), flights)
    assert v == pytest.approx(ref, rel=1e-12)
    assert m["n_steps"] == 390  # padding steps contribute nothing


def test_tuning_1d_filter_recovers_its_noise():
    """Tuning the exact Kalman filter's two noise levels by NLL from 10x wrong values reaches the
    maximum-likelihood estimate (scipy on the numpy reference filter) and the truth within 25 %."""
    from scipy.optimize import minimize

    flights = [rw_flight(s) for s in range(4)]
    ps = ParamSet(RW_PARAMS, {"sigma_process": 10 * Q_TRUE, "sigma_measurement": R_TRUE / 10})
    res = tune(flights, ps, model=RandomWalkModel(), loss="nll", max_iterations=250,
               learning_rate=0.1, patience=30, progress=False)
    mle = minimize(lambda x: rw_nll_numpy(x[0], x[1], flights), np.log([0.5, 0.5]),
                   method="Nelder-Mead", options={"xatol": 1e-6, "fatol": 1e-10}).x
    got = np.log([res.values["sigma_process"], res.values["sigma_measurement"]])
    np.testing.assert_allclose(got, mle, atol=0.03)  # within 3 % of the MLE
    assert abs(res.values["sigma_process"] / Q_TRUE - 1) < 0.25
    assert abs(res.values["sigma_measurement"] / R_TRUE - 1) < 0.25
    assert res.train_metrics["nll_per_step"] < res.initial_train_metrics["nll_per_step"]


def test_step_reduction_on_plateau_converges_where_a_constant_step_oscillates():
    """With a step of 1.0 in log units Adam circles the 1-D filter's maximum-likelihood estimate;
    the plain patience rule (max_decays=0) stops there, the reduce-on-plateau rule goes back to
    the best iterate with half the step each time and ends within 1 % of scipy's MLE."""
    from scipy.optimize import minimize

    flights = [rw_flight(s) for s in range(4)]
    ps = ParamSet(RW_PARAMS, {"sigma_process": 10 * Q_TRUE, "sigma_measurement": R_TRUE / 10})
    mle = minimize(lambda x: rw_nll_numpy(x[0], x[1], flights), np.log([0.5, 0.5]),
                   method="Nelder-Mead", options={"xatol": 1e-7, "fatol": 1e-12}).x
    with jax.enable_x64(True):
        obj = make_objective(RandomWalkModel(), ps, Loss.named("nll"))
    kw = dict(model=RandomWalkModel(), loss="nll", max_iterations=300, learning_rate=1.0,
              max_step=1.0, patience=6, progress=False, objective=obj)
    plain = tune(flights, ps, max_decays=0, **kw)
    decayed = tune(flights, ps, max_decays=6, lr_decay=0.5, **kw)
    assert plain.stopped == "patience" and decayed.stopped == "converged"

    def err(res):
        return np.max(np.abs(np.log([res.values["sigma_process"],
                                     res.values["sigma_measurement"]]) - mle))

    assert err(decayed) < 0.01 and err(decayed) < err(plain) / 3
    lrs = [h["learning_rate"] for h in decayed.history]
    assert lrs[0] == 1.0 and min(lrs) == pytest.approx(1.0 / 64)
    assert np.all(np.diff(lrs) <= 0)
    # each reduction restarts Adam at the best iterate so far: its first step from there is
    # sign(g) * step per coordinate
    restarts = [i for i, h in enumerate(decayed.history) if h["restart"]]
    assert len(restarts) == 6
    for i in restarts:
        best = min(decayed.history[:i], key=lambda r: r["loss"])
        d = np.abs(np.log([decayed.history[i]["values"][k] / best["values"][k]
                           for k in ("sigma_process", "sigma_measurement")]))
        np.testing.assert_allclose(d, decayed.history[i]["learning_rate"], rtol=1e-4)
    assert decayed.train_metrics["nll_per_step"] <= plain.train_metrics["nll_per_step"] + 1e-12
    with pytest.raises(ValueError, match="lr_decay"):
        tune(flights, ps, lr_decay=1.5, **kw)


def test_no_nan_in_params_or_grads_with_adversarial_inputs():
    f = rw_flight(1, S=64)
    z = np.array(f.z)
    z[::5] = np.nan
    z[3] = np.inf
    z[7] = 1e300
    bad = f._replace(z=z, x_true=np.where(np.arange(64) % 9 == 0, np.nan, f.x_true))
    for init in ({"sigma_process": 1e-4, "sigma_measurement": 1e3},
                 {"sigma_process": 1e3, "sigma_measurement": 1e-4}):
        ps = ParamSet(RW_PARAMS, init)
        with jax.enable_x64(True):
            _, vg = make_objective(RandomWalkModel(chunk=16), ps, Loss(nll=1, position=1, nees=1))
            batch = put_batch(stack_flights([bad], 16))
            for u in (ps.to_unconstrained(), np.array([np.nan, np.inf]), np.array([-1e9, 1e9])):
                v, m, g, ok = vg(jnp.asarray(u, jnp.float64), batch)
                assert np.isfinite(float(v)) and np.all(np.isfinite(np.asarray(g)))
                assert all(np.isfinite(float(x)) for x in m.values())
        res = tune([bad], ps, model=RandomWalkModel(chunk=16), loss=Loss(nll=1, position=1),
                   max_iterations=8, learning_rate=1.0, progress=False)
        assert all(np.isfinite(v) for v in res.values.values())
        assert all(np.isfinite(h["grad_norm"]) for h in res.history)


def test_forward_mode_gradient_equals_reverse_mode_and_stays_finite():
    """make_objective(mode="forward") (one vmapped jvp per coordinate) gives the reverse-mode
    value, metrics and gradient; on adversarial data (NaN / huge measurements), where reverse
    mode's masked NaN branches poison the gradient (ok False, zeroed), forward mode's gradient
    stays finite and equals central differences of the guarded objective."""
    from jvslam.tune import gradient_mode_for

    f = rw_flight(3, S=96)
    z = np.array(f.z)
    z[::7] = np.nan
    z[5] = 1e300
    ps = ParamSet(RW_PARAMS, {"sigma_process": 0.3, "sigma_measurement": 2.0})
    loss = Loss(nll=1, position=1, nees=1)
    assert gradient_mode_for(RandomWalkModel(), ps) == "reverse"
    with pytest.raises(ValueError, match="gradient mode"):
        gradient_mode_for(RandomWalkModel(), ps, "sideways")
    with jax.enable_x64(True):
        val, vg_r = make_objective(RandomWalkModel(chunk=16), ps, loss, mode="reverse")
        _, vg_f = make_objective(RandomWalkModel(chunk=16), ps, loss, mode="forward")
        for fl in (f, f._replace(z=z)):
            batch = put_batch(stack_flights([fl, rw_flight(4, S=80)], 16))
            for u in (ps.to_unconstrained(), np.array([-3.0, 2.0])):
                u = jnp.asarray(u, jnp.float64)
                r, fw = vg_r(u, batch), vg_f(u, batch)
                assert float(fw[0]) == pytest.approx(float(r[0]), rel=1e-12)
                for k in r[1]:
                    assert float(fw[1][k]) == pytest.approx(float(r[1][k]), rel=1e-12)
                assert bool(fw[3]) and np.all(np.isfinite(np.asarray(fw[2])))
                if bool(r[3]):
                    np.testing.assert_allclose(np.asarray(fw[2]), np.asarray(r[2]), rtol=1e-9)
                eps = 1e-6
                fd = [(float(val(u + e, batch)[0]) - float(val(u - e, batch)[0])) / (2 * eps)
                      for e in eps * np.eye(2)]
                np.testing.assert_allclose(np.asarray(fw[2]), fd, rtol=1e-5)


@pytest.fixture(scope="module")
def ins_flight():
    from jvslam.sim import SimConfig, simulate_flight

    ds = simulate_flight(SimConfig(duration_s=11.5, seed=2))
    return prepare_ins_flight(ds, settle_s=2.0)


@pytest.mark.slow
def test_ins_gradient_matches_finite_differences_and_tunes(ins_flight, tmp_path):
    """Every INS parameter's gradient of NLL + position + attitude + NEES through a ~200-frame
    replay (remat chunks of 50) equals central differences within 1e-3 relative; a few tuning
    iterations with the same compiled objective lower it; the TOML is the SlamConfig form."""
    import tomllib

    fl = ins_flight
    assert len(fl.t_cam) >= 200
    ps = ins_param_set(calibration={"t_offset_cam_to_imu": float(fl.offset0)})
    ps = ps.replace(frozen=frozenset())
    loss = Loss(nll=1.0, position=1.0, attitude=1.0, nees=1.0)
    model = InsModel(chunk=50)
    with jax.enable_x64(True):
        val, vg = make_objective(model, ps, loss)
        batch = put_batch(stack_flights([fl], 50))
        u = jnp.asarray(ps.to_unconstrained())
        _, _, g, ok = vg(u, batch)
        assert bool(ok)
        g = np.asarray(g)
        for i, p in enumerate(ps.free):
            # the objective is piecewise smooth in the time offset: IMU slot dts are
            # clip(min(end, t_k) - max(start, t_k - dt_frame)), with a kink wherever a frame time
            # crosses a hold-segment boundary (5 ms apart at 200 Hz; ~2 of them lie within
            # 1e-5 s of some frame time in 200 steps, which broke a 1e-5 s step): the offset's
            # u is in ms, so eps = 1e-5 is 10 ns (passed at 1e-7 s before the ms scale)
            eps = 1e-5
            e = jnp.zeros_like(u).at[i].set(eps)
            fd = (float(val(u + e, batch)[0]) - float(val(u - e, batch)[0])) / (2 * eps)
            # a parameter the loss hardly sees has a tiny gradient whose relative FD error is
            # noise: relative to max(|fd|, 1e-3 max |g|)
            tol = 1e-3 * max(abs(fd), 1e-3 * np.max(np.abs(g)))
            assert abs(g[i] - fd) <= tol, (p.name, g[i], fd)
    res = tune([fl], ps, model=model, loss=loss, max_iterations=4, learning_rate=0.05,
               progress=False, objective=(val, vg))
    assert res.best_iteration > 0 and min(h["loss"] for h in res.history) < res.history[0]["loss"]
    path = write_tuned_toml(res, tmp_path / "tuned.toml")
    text = path.read_text()
    data = tomllib.loads(text)
    assert data["slam"]["ins_sigma_gps_h"] == pytest.approx(res.values["sigma_gps_h"])
    assert data["calibration"]["t_offset_cam_to_imu"] == pytest.approx(
        res.values["t_offset_cam_to_imu"])
    try:
        from jvslam.filters import SlamConfig
    except ImportError:
        return
    cfg = SlamConfig.from_toml(path)
    assert cfg.ins_sigma_baro == pytest.approx(res.values["sigma_baro"])


_SHARD_SCRIPT = textwrap.dedent(
    """
    import os, sys, json
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, os.getcwd())
    from tests.test_tune import rw_flight, RW_PARAMS
    from jvslam.tune import ParamSet, RandomWalkModel, make_objective, put_batch, stack_flights, Loss
    import jax.numpy as jnp
    assert len(jax.devices()) == 2, jax.devices()
    ps = ParamSet(RW_PARAMS, {"sigma_process": 0.5, "sigma_measurement": 0.6})
    flights = [rw_flight(s, S=100 + 10 * s) for s in range(3)]
    _, vg = make_objective(RandomWalkModel(chunk=32), ps, Loss(nll=1.0, position=1.0))
    u = jnp.asarray(ps.to_unconstrained())
    out = {}
    for name, devs in (("one", jax.devices()[:1]), ("two", jax.devices())):
        batch = put_batch(stack_flights(flights, 32, len(devs)), devs)
        v, m, g, ok = vg(u, batch)
        out[name] = [float(v)] + np.asarray(g).tolist()
        leaf = batch.z
        out[name + "_shards"] = len(leaf.sharding.device_set)
    print(json.dumps(out))
    """
)


def test_sharded_over_two_cpu_devices_equals_one_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    env["JAX_PLATFORMS"] = "cpu"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-c", _SHARD_SCRIPT], cwd=root, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    import json

    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["one_shards"] == 1 and out["two_shards"] == 2
    np.testing.assert_allclose(out["two"], out["one"], rtol=1e-12)


def test_cli_tune_help_and_bad_arguments(tmp_path, capsys):
    from jvslam.cli import main

    with pytest.raises(SystemExit) as e:
        main(["tune", "--help"])
    assert e.value.code == 0
    assert main(["tune", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "t.toml")]) == 2
    assert main(["tune", "x.mcap", "--out", str(tmp_path / "t.toml"), "--params", "nope"]) == 2
    capsys.readouterr()  # the help text names the flags too
    for flag, value, what in (("--lr-decay", "1.0", "--lr-decay"), ("--lr-decay", "0", "--lr-decay"),
                              ("--max-decays", "-1", "--max-decays")):
        assert main(["tune", "x.mcap", "--out", str(tmp_path / "t.toml"), flag, value]) == 2
        assert what in capsys.readouterr().err


def test_cli_tune_slam_arguments_are_checked_before_any_work(tmp_path, capsys):
    from jvslam.cli import main

    out = str(tmp_path / "t.toml")
    # --calibration / --config belong to --filter slam
    assert main(["tune", "x.mcap", "--out", out, "--calibration", "truth"]) == 2
    assert "--filter slam" in capsys.readouterr().err
    # the SLAM's own parameters are known with --filter slam only; sigma_attitude is not
    # read while the FC attitude error is a state (the default)
    assert main(["tune", "x.mcap", "--out", out, "--params", "sigma_pixel"]) == 2
    assert "sigma_pixel" in capsys.readouterr().err
    assert main(["tune", "x.mcap", "--out", out, "--filter", "slam",
                 "--params", "sigma_attitude"]) == 2
    assert "unknown ['sigma_attitude']" in capsys.readouterr().err
    assert main(["tune", "x.mcap", "--out", out, "--filter", "slam",
                 "--config", str(tmp_path / "none.toml")]) == 2
    assert "no such file" in capsys.readouterr().err
    # valid SLAM arguments reach the file check
    assert main(["tune", str(tmp_path / "missing.mcap"), "--out", out, "--filter", "slam",
                 "--params", "sigma_pixel,sigma_gps_h,R_cam_from_body"]) == 2
    assert "file not found" in capsys.readouterr().err


def test_slam_param_set_reads_what_the_slam_reads_and_maps_back_to_its_config():
    from jvslam.filters import SlamConfig
    from jvslam.tune import SlamModel, slam_param_set
    from jvslam.tune._params import slam_config_from_values

    cfg = SlamConfig(pixel_sigma=1.5, ins_sigma_gps_h=0.4)
    pset = slam_param_set(cfg, tune=["sigma_pixel", "sigma_gps_h"])
    assert set(pset.names) <= set(SlamModel(cfg).param_names)
    assert "sigma_attitude" not in pset.names  # the FC attitude error state's white part
    assert pset.initial["sigma_pixel"] == 1.5 and pset.initial["sigma_gps_h"] == 0.4
    assert pset.size == 2
    from jvslam.tune import gradient_mode_for

    assert gradient_mode_for(SlamModel(cfg), pset) == "forward"  # few parameters
    wide = slam_param_set(cfg, tune=list(SlamModel(cfg).param_names),
                          calibration={"R_cam_from_body": np.eye(3), "t_offset_cam_to_imu": 0.0})
    from jvslam.tune._params import slam_noise_names

    # noise levels + sigma_pixel + time offset + 3 rotation coordinates
    assert wide.size == len(slam_noise_names(cfg)) + 5
    assert gradient_mode_for(SlamModel(cfg), wide) == "reverse"
    plain = SlamConfig(fc_attitude_error_state=False)
    assert "sigma_attitude" in slam_param_set(plain).names
    assert "sigma_attitude" in SlamModel(plain).param_names
    back = slam_config_from_values({"sigma_pixel": 0.7, "sigma_gps_h": 0.3}, cfg)
    assert back.pixel_sigma == 0.7 and back.ins_sigma_gps_h == 0.3
    with pytest.raises(ValueError, match="unknown calibration"):
        slam_param_set(cfg, calibration={"sigma_pixel": 1.0})

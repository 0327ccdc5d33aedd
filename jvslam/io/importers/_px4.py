"""PX4 ULog (.ulg) -> Dataset, via pyulog.

Topics read (multi-instance 0), old and new PX4 message layouts:

- ``imu``: ``sensor_combined`` gyro_rad, accelerometer_m_s2 (already SI, body FRD).
- ``mag``: ``vehicle_magnetometer`` magnetometer_ga, or the old ``sensor_combined`` fields;
  gauss -> tesla (x 1e-4).
- ``baro``: ``vehicle_air_data`` baro_pressure_pa, baro_temp_celcius (-> K); old logs have only
  ``sensor_combined.baro_alt_meter``: pressure from the ISA standard atmosphere.
- ``gps`` / ``gps_vel``: ``vehicle_gps_position`` or ``sensor_gps``: lat/lon as 1e-7 deg
  integers or ``latitude_deg`` doubles (-> rad), alt in mm or ``altitude_msl_m``, ellipsoid
  altitude when logged (geoid_sep = h - h_msl), eph/epv (m, 1 sigma), vel_n/e/d_m_s.
- ``fc_attitude``: ``vehicle_attitude`` q[0..3] (Hamilton w-first, NED from FRD, as is).
- ``fc_position`` / ``fc_velocity``: ``vehicle_local_position`` x, y, z / vx, vy, vz (NED);
  ref_lat/ref_lon/ref_alt -> ``Dataset.reference_lla``.

ULog timestamps are µs since boot (uint64) -> int64 ns; ``*_timestamp_relative`` fields of the
old sensor_combined are added (value 0x7fffffff = invalid, dropped).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .._dataset import Dataset, DatasetError, Stream
from ._summary import reference_from_first_fix, use_default_topics

__all__ = ["import_px4_ulog", "px4_topics_to_dataset"]

_REL_INVALID = 2147483647


def _vec(d: dict[str, np.ndarray], base: str, n: int = 3) -> np.ndarray | None:
    names = [f"{base}[{k}]" for k in range(n)]
    if not all(k in d for k in names):
        return None
    return np.stack([np.asarray(d[k], np.float64) for k in names], axis=1)


def _isa_pressure(alt_m: np.ndarray) -> np.ndarray:
    """ISA standard-atmosphere pressure (Pa) at a barometric altitude (m), troposphere."""
    return 101325.0 * (1.0 - 2.25577e-5 * alt_m) ** 5.25588


def _changed(t_ns: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Mask of samples whose timestamp differs from the previous one (drops repeated rows)."""
    m = np.ones(len(t_ns), bool)
    m[1:] = np.diff(t_ns) != 0
    return m


def import_px4_ulog(path: str | Path, instance: int = 0) -> Dataset:
    """Import a PX4 ULog into SI streams (see module table). Times: µs since boot -> ns."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        from pyulog import ULog

        ulog = ULog(str(path))
    except Exception as e:  # pyulog raises bare Exceptions on bad headers
        raise DatasetError(f"{path}: not a readable ULog file ({type(e).__name__}: {e})") from e
    topics: dict[str, dict[str, np.ndarray]] = {}
    for d in ulog.data_list:
        if d.multi_id == instance and d.name not in topics:
            topics[d.name] = d.data
    ds = px4_topics_to_dataset(topics, str(path))
    meta = json.loads(ds.metadata["jvslam.import.px4"])
    meta.update(
        {
            "sys_name": ulog.msg_info_dict.get("sys_name", ""),
            "ver_hw": ulog.msg_info_dict.get("ver_hw", ""),
            "ver_sw": ulog.msg_info_dict.get("ver_sw", ""),
            "start_timestamp_us": int(ulog.start_timestamp),
        }
    )
    ds.metadata["jvslam.import.px4"] = json.dumps(meta)
    return use_default_topics(ds)


def px4_topics_to_dataset(
    topics: dict[str, dict[str, np.ndarray]], source: str = "ulog"
) -> Dataset:
    """The conversion behind :func:`import_px4_ulog`: topic name -> {field: array} (pyulog's
    ``data`` dicts, one instance) to a Dataset. Raises DatasetError if nothing is usable."""
    path = source
    ds = Dataset(source=str(path))
    used: dict[str, str] = {}

    def tns(d: dict[str, np.ndarray], rel: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(d["timestamp"], np.int64)
        ok = np.ones(len(t), bool)
        if rel and rel in d:
            r = np.asarray(d[rel], np.int64)
            ok = r != _REL_INVALID
            t = t + np.where(ok, r, 0)
        return t * 1000, ok

    sc = topics.get("sensor_combined")
    if sc is not None:
        t, ok = tns(sc, "accelerometer_timestamp_relative")
        a, w = _vec(sc, "accelerometer_m_s2"), _vec(sc, "gyro_rad")
        if a is not None and w is not None:
            tg, _ = tns(sc)  # gyro at 'timestamp'; accel relative is ~0 in practice
            ds.streams["imu"] = Stream(
                "imu", tg[ok], {"accel": a[ok], "gyro": w[ok]}, "/fmu/sensor_combined", "base_link"
            )
            used["imu"] = "sensor_combined"
    sa, sg = topics.get("sensor_accel"), topics.get("sensor_gyro")
    if "imu" not in ds.streams and sa is not None and sg is not None:
        # newer firmware: raw sensor topics (x, y, z; timestamp_sample when logged)
        def t_sample(d: dict[str, np.ndarray]) -> np.ndarray:
            k = "timestamp_sample" if "timestamp_sample" in d else "timestamp"
            return np.asarray(d[k], np.int64) * 1000

        tg = t_sample(sg)
        ta = t_sample(sa)
        w = np.stack([np.asarray(sg[k], np.float64) for k in "xyz"], axis=1)
        acc = np.stack([np.asarray(sa[k], np.float64) for k in "xyz"], axis=1)
        inside = (tg >= ta[0]) & (tg <= ta[-1])
        a_on_g = np.stack([np.interp(tg[inside], ta, acc[:, k]) for k in range(3)], axis=1)
        ds.streams["imu"] = Stream(
            "imu", tg[inside], {"accel": a_on_g, "gyro": w[inside]}, "/fmu/sensor_gyro", "base_link"
        )
        used["imu"] = "sensor_gyro + sensor_accel (accel interpolated to gyro times)"
    vm = topics.get("vehicle_magnetometer")
    if vm is not None and _vec(vm, "magnetometer_ga") is not None:
        t, _ = tns(vm)
        ds.streams["mag"] = Stream(
            "mag",
            t,
            {"field": _vec(vm, "magnetometer_ga") * 1e-4},
            "/fmu/vehicle_magnetometer",
            "base_link",
        )
        used["mag"] = "vehicle_magnetometer"
    elif sc is not None and _vec(sc, "magnetometer_ga") is not None:
        t, ok = tns(sc, "magnetometer_timestamp_relative")
        m = ok & _changed(t, None)
        ds.streams["mag"] = Stream(
            "mag",
            t[m],
            {"field": _vec(sc, "magnetometer_ga")[m] * 1e-4},
            "/fmu/sensor_combined",
            "base_link",
        )
        used["mag"] = "sensor_combined.magnetometer_ga"
    ad = topics.get("vehicle_air_data")
    if ad is not None and "baro_pressure_pa" in ad:
        t, _ = tns(ad)
        f = {"pressure": np.asarray(ad["baro_pressure_pa"], np.float64)}
        if "baro_temp_celcius" in ad:
            f["temperature"] = np.asarray(ad["baro_temp_celcius"], np.float64) + 273.15
        if "baro_alt_meter" in ad:
            f["alt_baro"] = np.asarray(ad["baro_alt_meter"], np.float64)
        ds.streams["baro"] = Stream("baro", t, f, "/fmu/vehicle_air_data")
        used["baro"] = "vehicle_air_data"
    elif sc is not None and "baro_alt_meter" in sc:
        t, ok = tns(sc, "baro_timestamp_relative")
        m = ok & _changed(t, None)
        alt = np.asarray(sc["baro_alt_meter"], np.float64)[m]
        f = {"pressure": _isa_pressure(alt), "alt_baro": alt}
        if "baro_temp_celcius" in sc:
            f["temperature"] = np.asarray(sc["baro_temp_celcius"], np.float64)[m] + 273.15
        ds.streams["baro"] = Stream("baro", t[m], f, "/fmu/sensor_combined")
        used["baro"] = "sensor_combined.baro_alt_meter"
        if m.any():
            ds.warnings.append(
                f"{path}: this PX4 version logs only baro_alt_meter: 'pressure' "
                "is reconstructed with the ISA standard atmosphere (1013.25 hPa, "
                "15 C)"
            )
    gp = topics.get("vehicle_gps_position", topics.get("sensor_gps"))
    if gp is not None:
        gname = "vehicle_gps_position" if "vehicle_gps_position" in topics else "sensor_gps"
        t, _ = tns(gp)
        if "latitude_deg" in gp:
            lat = np.radians(np.asarray(gp["latitude_deg"], np.float64))
            lon = np.radians(np.asarray(gp["longitude_deg"], np.float64))
        else:
            lat = np.radians(np.asarray(gp["lat"], np.float64) * 1e-7)
            lon = np.radians(np.asarray(gp["lon"], np.float64) * 1e-7)
        if "altitude_ellipsoid_m" in gp:
            h = np.asarray(gp["altitude_ellipsoid_m"], np.float64)
            h_msl = np.asarray(gp["altitude_msl_m"], np.float64)
        elif "alt_ellipsoid" in gp:
            h = np.asarray(gp["alt_ellipsoid"], np.float64) * 1e-3
            h_msl = np.asarray(gp["alt"], np.float64) * 1e-3
        else:
            h_msl = np.asarray(gp["alt"], np.float64) * 1e-3
            h = h_msl
            ds.warnings.append(f"{path}: {gname} has no ellipsoid altitude: geoid_sep = 0")
        eph = np.asarray(gp.get("eph", np.full(len(t), 5.0)), np.float64)
        epv = np.asarray(gp.get("epv", np.full(len(t), 7.5)), np.float64)
        cov = np.zeros((len(t), 3, 3))
        cov[:, 0, 0] = cov[:, 1, 1] = eph**2
        cov[:, 2, 2] = epv**2
        fix = np.asarray(gp.get("fix_type", np.full(len(t), 3)), np.int64)
        ds.streams["gps"] = Stream(
            "gps",
            t,
            {
                "lat": lat,
                "lon": lon,
                "h": h,
                "geoid_sep": h - h_msl,
                "pos_cov": cov,
                "fix": np.where(fix >= 2, 0, -1).astype(np.int64),
            },
            f"/fmu/{gname}",
            "gps",
        )
        used["gps"] = gname
        if all(k in gp for k in ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")):
            v = np.stack(
                [np.asarray(gp[k], np.float64) for k in ("vel_n_m_s", "vel_e_m_s", "vel_d_m_s")],
                axis=1,
            )
            ds.streams["gps_vel"] = Stream("gps_vel", t, {"v_ned": v}, f"/fmu/{gname}/vel")
            used["gps_vel"] = gname
    va = topics.get("vehicle_attitude")
    if va is not None and _vec(va, "q", 4) is not None:
        t, _ = tns(va)
        q = _vec(va, "q", 4)
        nq = np.linalg.norm(q, axis=1, keepdims=True)
        ok = nq[:, 0] > 0.5
        ds.streams["fc_attitude"] = Stream(
            "fc_attitude",
            t[ok],
            {"q_ned_from_body": q[ok] / nq[ok]},
            "/fmu/vehicle_attitude",
            "base_link",
        )
        used["fc_attitude"] = "vehicle_attitude"
    lp = topics.get("vehicle_local_position")
    if lp is not None and all(k in lp for k in ("x", "y", "z")):
        t, _ = tns(lp)
        p = np.stack([np.asarray(lp[k], np.float64) for k in "xyz"], axis=1)
        ok = np.all(np.isfinite(p), axis=1)
        ds.streams["fc_position"] = Stream(
            "fc_position", t[ok], {"p_ned": p[ok]}, "/fmu/vehicle_local_position"
        )
        used["fc_position"] = "vehicle_local_position"
        if all(k in lp for k in ("vx", "vy", "vz")):
            v = np.stack([np.asarray(lp[k], np.float64) for k in ("vx", "vy", "vz")], axis=1)
            ok = np.all(np.isfinite(v), axis=1)
            ds.streams["fc_velocity"] = Stream(
                "fc_velocity", t[ok], {"v_ned": v[ok]}, "/fmu/vehicle_local_position/vel"
            )
            used["fc_velocity"] = "vehicle_local_position"
        if all(k in lp for k in ("ref_lat", "ref_lon", "ref_alt")):
            lat0, lon0, alt0 = (
                float(np.asarray(lp[k])[-1]) for k in ("ref_lat", "ref_lon", "ref_alt")
            )
            if np.isfinite(lat0) and (lat0 != 0 or lon0 != 0):
                ds.reference_lla = (np.radians(lat0), np.radians(lon0), alt0)
    if ds.reference_lla is not None:
        ds.metadata["jvslam.reference_lla.source"] = "vehicle_local_position ref_lat/lon/alt"
    for name in list(ds.streams):
        st = ds.streams[name]
        if len(st) == 0:
            del ds.streams[name]
            used.pop(name, None)
            ds.warnings.append(f"{path}: {name}: no valid samples in the log, dropped")
        elif np.any(np.diff(st.t_ns) < 0):
            ds.streams[name] = st.select(np.argsort(st.t_ns, kind="stable"))
    if not ds.streams:
        have = sorted(topics)
        raise DatasetError(
            f"{path}: none of sensor_combined, vehicle_attitude, "
            f"vehicle_gps_position, vehicle_air_data, vehicle_local_position "
            f"found (topics: {have})"
        )
    ds.metadata["jvslam.import.px4"] = json.dumps({"topics_used": used, "topics": sorted(topics)})
    reference_from_first_fix(ds)  # when the log has no local-position origin
    return ds

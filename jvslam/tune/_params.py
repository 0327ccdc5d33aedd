"""Tunable parameters: a declarative set mapping an unconstrained vector to filter settings.

Each :class:`Param` has a natural value (what the filters and the TOML file use: a standard
deviation in its unit, a correlation time in s, an offset in s, a rotation matrix) and an
unconstrained coordinate ``u`` the optimiser moves freely (dynamax ``ParameterProperties``):

- ``"log"``: ``value = exp(u)`` for positive scales (noise stds, correlation times, focal);
- ``"identity"``: ``value = scale * u`` (the camera time offset, s; scale 1 ms);
- ``"so3"``: ``value = R0 @ exp(u^)``, ``u`` (3,) a tangent vector at the initial rotation
  ``R0`` (right perturbation; 0 at the start, far from the pi singularity of the chart).

Bounds are on the natural value and are enforced by projecting ``u`` after each step (so the
optimiser never leaves them); an optional Gaussian prior on ``u`` (mean ``prior_mean``, std
``prior_sigma``, e.g. ``log 10`` = "within a factor 10") adds ``0.5 ((u - m) / s)^2`` to the
loss. A frozen parameter keeps its initial value and is not part of the vector.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array
Transform = Literal["log", "identity", "so3"]

__all__ = [
    "Param",
    "ParamSet",
    "INS_PARAMS",
    "CALIBRATION_PARAMS",
    "SLAM_PARAMS",
    "ins_param_set",
    "slam_param_set",
    "noise_from_values",
    "values_from_noise",
    "slam_config_from_values",
]


@dataclasses.dataclass(frozen=True)
class Param:
    """One tunable quantity.

    Attributes:
        name: the :class:`jvslam.filters.SlamConfig` field without the ``ins_`` prefix for INS
            noise (``sigma_gps_h``), or a calibration name (``t_offset_cam_to_imu``,
            ``R_cam_from_body``, ``focal_scale``).
        transform: ``"log"``, ``"identity"`` or ``"so3"`` (module docstring).
        unit: unit of the natural value (for docs and reports).
        lower, upper: bounds on the natural value (``"so3"``: on the tangent norm, rad).
        doc: one sentence.
        scale: ``identity`` only: ``value = scale * u``, so that one optimiser unit is a
            sensible move (1 ms for the time offset, not 1 s).
    """

    name: str
    transform: Transform
    unit: str
    lower: float
    upper: float
    doc: str = ""
    scale: float = 1.0

    @property
    def size(self) -> int:
        return 3 if self.transform == "so3" else 1


def _p(name: str, unit: str, lower: float, upper: float, doc: str) -> Param:
    return Param(name, "log", unit, lower, upper, doc)


#: The INS noise levels (:class:`jvslam.filters.InsNoise`; SlamConfig ``ins_<name>`` fields).
INS_PARAMS: tuple[Param, ...] = (
    _p("sigma_accel", "m/s^2/sqrt(Hz)", 1e-6, 10.0, "accelerometer white-noise density"),
    _p("sigma_gyro", "rad/s/sqrt(Hz)", 1e-7, 1.0, "gyroscope white-noise density"),
    _p("sigma_accel_bias", "m/s^3/sqrt(Hz)", 1e-8, 1.0, "accelerometer bias random walk"),
    _p("sigma_gyro_bias", "rad/s^2/sqrt(Hz)", 1e-9, 1e-1, "gyroscope bias random walk"),
    _p("sigma_gps_h", "m", 1e-3, 100.0, "white part of the GPS horizontal position error"),
    _p("sigma_gps_v", "m", 1e-3, 100.0, "white part of the GPS vertical position error"),
    _p("sigma_gps_bias_h", "m", 1e-3, 1e3, "steady-state std of the correlated GPS error (h)"),
    _p("sigma_gps_bias_v", "m", 1e-3, 1e3, "steady-state std of the correlated GPS error (v)"),
    _p("tau_gps_bias", "s", 0.1, 1e5, "correlation time of the GPS error"),
    _p("sigma_gps_vel", "m/s", 1e-4, 100.0, "GPS velocity std, north and east"),
    _p("sigma_gps_vel_v", "m/s", 1e-4, 100.0, "GPS velocity std, down"),
    _p("sigma_attitude", "rad", 1e-5, 1.0, "flight-controller attitude std per axis"),
    _p("sigma_baro", "m", 1e-3, 100.0, "barometric altitude std"),
    _p("sigma_baro_bias", "m/sqrt(s)", 1e-6, 10.0, "barometer bias random walk"),
)

#: Calibration values (used by filters that see the camera; the INS uses the time offset only
#: through the IMU integration intervals and the aiding samples' ages).
CALIBRATION_PARAMS: tuple[Param, ...] = (
    Param("t_offset_cam_to_imu", "identity", "s", -2.0, 2.0, "t_imu = t_cam + offset", 1e-3),
    Param("R_cam_from_body", "so3", "rad", 0.0, 0.5, "camera mount rotation (tangent at R0)"),
    Param("focal_scale", "log", "1", 0.5, 2.0, "factor on fx and fy"),
)

#: Values only the EKF-SLAM reads (:class:`jvslam.tune.SlamModel`; SlamConfig field in brackets).
SLAM_PARAMS: tuple[Param, ...] = (
    _p("sigma_pixel", "px", 0.05, 20.0, "std of a matched landmark pixel (pixel_sigma)"),
)
_SLAM_FIELDS = {"sigma_pixel": "pixel_sigma"}

_ALL = {p.name: p for p in INS_PARAMS + CALIBRATION_PARAMS + SLAM_PARAMS}
_INS_NAMES = tuple(p.name for p in INS_PARAMS)


def _so3_exp_np(phi: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(phi, np.float64)).as_matrix()


def _so3_exp(phi: Array) -> Array:
    from jvslam.models import so3_exp

    return so3_exp(phi)


@dataclasses.dataclass(frozen=True, eq=False)
class ParamSet:
    """An ordered set of parameters, their initial (natural) values, priors and frozen subset.

    ``vector = to_unconstrained(values)`` holds the free parameters only, in ``names`` order
    (``so3`` ones take 3 slots); ``from_unconstrained(u)`` gives every value (frozen ones at
    their initial value) as a dict of jnp arrays, traceable and differentiable.

    Attributes:
        params: the :class:`Param` of every value the filter receives.
        initial: name -> natural initial value (float, or (3, 3) for ``so3``).
        frozen: names held at their initial value.
        prior_sigma: name -> std of a Gaussian prior on ``u`` (around ``prior_mean`` or the
            initial ``u``); absent = no prior.
        prior_mean: name -> natural value the prior is centred on.
    """

    params: tuple[Param, ...]
    initial: Mapping[str, Any]
    frozen: frozenset[str] = frozenset()
    prior_sigma: Mapping[str, float] = dataclasses.field(default_factory=dict)
    prior_mean: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [p.name for p in self.params]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate parameter names in {names}")
        for group, what in ((self.frozen, "frozen"), (self.prior_sigma, "prior")):
            unknown = sorted(set(group) - set(names))
            if unknown:
                raise ValueError(f"{what}: unknown parameters {unknown}; known: {names}")
        missing = sorted(set(names) - set(self.initial))
        if missing:
            raise ValueError(f"no initial value for {missing}")
        for p in self.params:
            v = self.initial[p.name]
            if p.transform == "so3":
                R = np.asarray(v, np.float64)
                if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
                    raise ValueError(f"{p.name}: initial value must be a 3x3 rotation")
            elif not np.isfinite(float(v)) or (p.transform == "log" and float(v) <= 0):
                raise ValueError(f"{p.name} = {v!r}: must be finite and positive")
        for k, s in self.prior_sigma.items():
            if not float(s) > 0:
                raise ValueError(f"prior std of {k} must be > 0, got {s}")

    # ---------------------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.params)

    @property
    def free(self) -> tuple[Param, ...]:
        return tuple(p for p in self.params if p.name not in self.frozen)

    @property
    def size(self) -> int:
        """Length of the unconstrained vector."""
        return sum(p.size for p in self.free)

    def _u_of(self, p: Param, value: Any) -> np.ndarray:
        if p.transform == "log":
            return np.array([math.log(float(value))])
        if p.transform == "identity":
            return np.array([float(value) / p.scale])
        R0 = np.asarray(self.initial[p.name], np.float64)
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(R0.T @ np.asarray(value, np.float64)).as_rotvec()

    def to_unconstrained(self, values: Mapping[str, Any] | None = None) -> np.ndarray:
        """(size,) float64 ``u`` of ``values`` (default: the initial values), free params only."""
        values = dict(self.initial) | dict(values or {})
        parts = [self._u_of(p, values[p.name]) for p in self.free]
        return np.concatenate(parts) if parts else np.zeros(0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) on ``u`` (so3 slots: +-upper per component, a box around R0)."""
        lo, hi = [], []
        for p in self.free:
            if p.transform == "log":
                lo.append([math.log(p.lower)])
                hi.append([math.log(p.upper)])
            elif p.transform == "identity":
                lo.append([p.lower / p.scale])
                hi.append([p.upper / p.scale])
            else:
                lo.append([-p.upper] * 3)
                hi.append([p.upper] * 3)
        if not lo:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(lo), np.concatenate(hi)

    def project(self, u: Array) -> Array:
        """``u`` clipped to the bounds, non-finite entries replaced by the initial ``u``."""
        lo, hi = self.bounds()
        u0 = jnp.asarray(self.to_unconstrained(), u.dtype)
        u = jnp.where(jnp.isfinite(u), u, u0)
        return jnp.clip(u, jnp.asarray(lo, u.dtype), jnp.asarray(hi, u.dtype))

    def from_unconstrained(self, u: Array) -> dict[str, Array]:
        """Every natural value (jnp; frozen ones at their initial value) from ``u``."""
        out: dict[str, Array] = {}
        dtype = u.dtype
        i = 0
        for p in self.params:
            if p.name in self.frozen:
                out[p.name] = jnp.asarray(self.initial[p.name], dtype)
                continue
            ui = u[i : i + p.size]
            i += p.size
            if p.transform == "log":
                out[p.name] = jnp.exp(ui[0])
            elif p.transform == "identity":
                out[p.name] = ui[0] * p.scale
            else:
                R0 = jnp.asarray(self.initial[p.name], dtype)
                out[p.name] = R0 @ _so3_exp(ui)
        return out

    def prior_penalty(self, u: Array) -> Array:
        """``sum 0.5 ((u - m) / s)^2`` over the free parameters with a prior (0 if none)."""
        total = jnp.zeros((), u.dtype)
        i = 0
        for p in self.free:
            if p.name in self.prior_sigma:
                m = self._u_of(p, self.prior_mean.get(p.name, self.initial[p.name]))
                d = (u[i : i + p.size] - jnp.asarray(m, u.dtype)) / float(self.prior_sigma[p.name])
                total = total + 0.5 * jnp.sum(d * d)
            i += p.size
        return total

    def natural(self, u: Array | np.ndarray) -> dict[str, Any]:
        """Python floats / nested lists of :meth:`from_unconstrained` (for reports and TOML)."""
        with jax.enable_x64(True):
            vals = self.from_unconstrained(jnp.asarray(np.asarray(u, np.float64)))
        out = {}
        for k, v in vals.items():
            a = np.asarray(v, np.float64)
            out[k] = float(a) if a.ndim == 0 else a.tolist()
        return out

    def replace(self, **kw: Any) -> ParamSet:
        return dataclasses.replace(self, **kw)

    def with_values(self, values: Mapping[str, Any]) -> ParamSet:
        """The same set with new initial values (e.g. the tuned ones, to tune further)."""
        return dataclasses.replace(self, initial=dict(self.initial) | dict(values))


def ins_param_set(
    initial: Mapping[str, Any] | None = None,
    tune: Iterable[str] | None = None,
    calibration: Mapping[str, Any] | None = None,
    prior_sigma: Mapping[str, float] | None = None,
) -> ParamSet:
    """Every INS noise parameter (+ optional calibration values), initial values from the
    :class:`jvslam.filters.InsNoise` defaults (= the SlamConfig ``ins_*`` defaults) overridden
    by ``initial``.

    ``tune``: the names to tune (the others frozen); ``None`` tunes every INS noise parameter.
    ``calibration``: calibration name -> initial value, adding those parameters (frozen unless
    named in ``tune``).
    """
    from jvslam.filters import InsNoise

    init: dict[str, Any] = dict(values_from_noise(InsNoise()))
    return _param_set(INS_PARAMS, init, _INS_NAMES, initial, tune, calibration, prior_sigma)


def _param_set(
    base: Sequence[Param],
    init: dict[str, Any],
    default_tune: Iterable[str],
    initial: Mapping[str, Any] | None,
    tune: Iterable[str] | None,
    calibration: Mapping[str, Any] | None,
    prior_sigma: Mapping[str, float] | None,
) -> ParamSet:
    """``base`` parameters (initial values ``init``) + calibration values, overridden by
    ``initial``, ``tune`` (default ``default_tune``) free, the rest frozen."""
    params = list(base)
    for k, v in (calibration or {}).items():
        if k not in _ALL or _ALL[k] not in CALIBRATION_PARAMS:
            known = [p.name for p in CALIBRATION_PARAMS]
            raise ValueError(f"unknown calibration parameter {k!r}; known: {known}")
        params.append(_ALL[k])
        init[k] = v
    unknown = sorted(set(initial or {}) - set(init))
    if unknown:
        raise ValueError(f"unknown parameters {unknown}; known: {sorted(init)}")
    init |= dict(initial or {})
    names = [p.name for p in params]
    tune_set = set(default_tune) if tune is None else set(tune)
    bad = sorted(tune_set - set(names))
    if bad:
        raise ValueError(f"cannot tune {bad}: not parameters of this set {names}")
    if not tune_set:
        raise ValueError("nothing to tune: give at least one parameter")
    return ParamSet(tuple(params), init, frozenset(set(names) - tune_set), dict(prior_sigma or {}))


def slam_noise_names(config) -> tuple[str, ...]:
    """The INS noise levels the EKF-SLAM of ``config`` reads: all but ``sigma_attitude`` when
    the FC attitude error is a state (its white part is then ``fc_att_white_sigma``) or the
    attitude is not fused."""
    skip = config.fc_attitude_error_state or not config.use_attitude
    return tuple(n for n in _INS_NAMES if not (skip and n == "sigma_attitude"))


def slam_param_set(
    config=None,
    initial: Mapping[str, Any] | None = None,
    tune: Iterable[str] | None = None,
    calibration: Mapping[str, Any] | None = None,
    prior_sigma: Mapping[str, float] | None = None,
) -> ParamSet:
    """The INS noise levels the SLAM reads (:func:`slam_noise_names`) and ``sigma_pixel``
    (+ optional calibration values) for
    :class:`jvslam.tune.SlamModel`, initial values from ``config`` (a
    :class:`jvslam.filters.SlamConfig`: its ``ins_*`` fields and ``pixel_sigma``; default
    SlamConfig()) overridden by ``initial``. ``tune``: the names to tune (None: every INS
    noise and ``sigma_pixel``); ``calibration`` as in :func:`ins_param_set`."""
    from jvslam.filters import SlamConfig

    cfg = SlamConfig() if config is None else config
    ins = tuple(p for p in INS_PARAMS if p.name in slam_noise_names(cfg))
    init: dict[str, Any] = {
        k: v for k, v in values_from_noise(cfg.ins_noise()).items() if k in slam_noise_names(cfg)
    }
    init["sigma_pixel"] = float(cfg.pixel_sigma)
    default = slam_noise_names(cfg) + ("sigma_pixel",)
    return _param_set(ins + SLAM_PARAMS, init, default, initial, tune, calibration, prior_sigma)


def noise_from_values(log_values: Mapping[str, Array], gate_scale: float = 4.0):
    """:class:`jvslam.filters.InsNoise` from name -> log natural value (traceable)."""
    import equinox as eqx

    from jvslam.filters import InsNoise
    from jvslam.models import InertialModel

    motion = InertialModel()
    motion = eqx.tree_at(
        lambda m: (
            m.log_sigma_accel,
            m.log_sigma_gyro,
            m.log_sigma_accel_bias,
            m.log_sigma_gyro_bias,
        ),
        motion,
        tuple(log_values[k] for k in _INS_NAMES[:4]),
    )
    noise = InsNoise(motion, gate_scale=gate_scale)
    fields = [f"log_{k}" for k in _INS_NAMES[4:]]
    return eqx.tree_at(
        lambda z: tuple(getattr(z, f) for f in fields),
        noise,
        tuple(log_values[k] for k in _INS_NAMES[4:]),
    )


def values_from_noise(noise) -> dict[str, float]:
    """name -> natural value of every INS noise parameter of an :class:`InsNoise`."""
    out = {}
    for k in _INS_NAMES[:4]:
        out[k] = float(np.exp(np.asarray(getattr(noise.motion, f"log_{k}"))))
    for k in _INS_NAMES[4:]:
        out[k] = float(np.exp(np.asarray(getattr(noise, f"log_{k}"))))
    return out


def slam_config_from_values(values: Mapping[str, Any], base=None):
    """A :class:`jvslam.filters.SlamConfig` with the ``ins_*`` fields (and ``pixel_sigma`` from
    ``sigma_pixel``) set from ``values``
    (other fields from ``base``, default SlamConfig()). Calibration values are not SlamConfig
    fields; they are returned by the tuner separately."""
    from jvslam.filters import SlamConfig

    base = SlamConfig() if base is None else base
    kw = {f"ins_{k}": float(v) for k, v in values.items() if k in _INS_NAMES}
    kw |= {_SLAM_FIELDS[k]: float(v) for k, v in values.items() if k in _SLAM_FIELDS}
    return base.replace(**kw)


def param_table(
    params: Sequence[Param] = INS_PARAMS + CALIBRATION_PARAMS + SLAM_PARAMS,
) -> str:
    """Markdown table of the parameters (docs)."""
    rows = ["| name | transform | unit | bounds | meaning |", "|---|---|---|---|---|"]
    for p in params:
        rows.append(f"| {p.name} | {p.transform} | {p.unit} | {p.lower:g}..{p.upper:g} | {p.doc} |")
    return "\n".join(rows)

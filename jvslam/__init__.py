"""jvslam: differentiable visual-inertial state estimation for small UAVs, in JAX.

Subpackages: ``jvslam.models`` (pure camera, distortion, rotation, geodesy, motion, landmark and
measurement models), ``jvslam.flow`` (hierarchical RGB template-matching optical flow),
``jvslam.io`` (MCAP / ROS 2 datasets, importers, replay), ``jvslam.sim`` (simulated UAV flight).
Conventions (frames, quaternions, units, time offset sign): ``docs/conventions.md``.
"""

__version__ = "0.1.0"

# Compiled-code cache helpers, loaded on first use (see jvslam/_cache.py and `jvslam cache`).
_LAZY_CACHE = (
    "cache_clear",
    "cache_dir",
    "cache_info",
    "compile_cached",
    "enable_compilation_cache",
    "report_compiles",
)


def __getattr__(name: str):
    if name in _LAZY_CACHE:
        from jvslam import _cache

        return getattr(_cache, name)
    raise AttributeError(f"module 'jvslam' has no attribute {name!r}")

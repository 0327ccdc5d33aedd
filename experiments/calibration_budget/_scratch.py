"""Scratch folder of the calibration-budget diagnostics: ``$JVSLAM_CALIB_SCRATCH``, else
``<jvslam cache>/calibration_budget`` (``jvslam._cache.cache_dir``; was /tmp/cal)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def scratch_dir() -> Path:
    env = os.environ.get("JVSLAM_CALIB_SCRATCH")
    if env:
        d = Path(env).expanduser()
    else:
        from jvslam._cache import cache_dir

        d = cache_dir() / "calibration_budget"
    d.mkdir(parents=True, exist_ok=True)
    return d


SCRATCH = scratch_dir()

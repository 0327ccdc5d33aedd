"""Single-threaded BLAS/LAPACK for the filter's float64 linear algebra.

JAX's CPU float64 Cholesky, triangular solves and eigendecompositions call LAPACK from SciPy's
OpenBLAS, which starts one thread per core. On a loaded machine (more runnable threads than
cores) its threads spin-wait: a 128x128 float64 Cholesky took 219 ms with the default threads
and 0.9 ms with one thread, in the same run at load ~20 on 2 cores (float32, which takes
another path, 0.2 ms). The filters' matrices are small; one thread is always right for them.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
from collections.abc import Iterator

__all__ = ["single_threaded_blas"]

_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)
_GETTERS = tuple(s.replace("set_num_threads", "get_num_threads") for s in _SETTERS)


def _openblas_libs() -> list[str]:
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line.lower()}
    except OSError:
        return []
    return sorted(p for p in paths if p.startswith("/"))


def _handles():
    out = []
    for p in _openblas_libs():
        try:
            lib = ctypes.CDLL(p)
        except OSError:
            continue
        for s, g in zip(_SETTERS, _GETTERS, strict=True):
            if hasattr(lib, s):
                get = getattr(lib, g, None)
                out.append((getattr(lib, s), get))
                break
    return out


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the block with OpenBLAS limited to one thread (libraries already loaded, and via
    ``OPENBLAS_NUM_THREADS`` for those loaded inside the block); restores the previous counts."""
    old_env = os.environ.get("OPENBLAS_NUM_THREADS")
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    handles = _handles()
    previous = []
    for set_, get in handles:
        n = int(get()) if get is not None else None
        previous.append(n)
        set_(1)
    try:
        yield
    finally:
        for (set_, _), n in zip(handles, previous, strict=True):
            if n is not None and n > 0:
                set_(n)
        if old_env is None:
            os.environ.pop("OPENBLAS_NUM_THREADS", None)
        else:
            os.environ["OPENBLAS_NUM_THREADS"] = old_env

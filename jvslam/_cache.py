"""Compiled-code caches: JAX's persistent XLA cache and saved executables, under one folder.

The folder is ``$JVSLAM_CACHE_DIR``, else ``$XDG_CACHE_HOME/jvslam``, else ``~/.cache/jvslam``:

- ``xla/``: JAX's own persistent compilation cache (``jax_compilation_cache_dir``), used by every
  ``jax.jit`` once :func:`enable_compilation_cache` has run (the ``jvslam`` commands call it).
  A hit skips XLA's compilation but not the Python tracing and lowering in front of it (~2 s for
  the flow hierarchy).
- ``aot/``: whole executables saved by :func:`compile_cached` (``jax.experimental.
  serialize_executable``), keyed by the function's name, its static settings, the argument
  shapes and dtypes, the jax/jaxlib versions, the CPU and a hash of jvslam's own source, so a
  second ``jvslam flow`` on images of the same size skips tracing, lowering and compiling.
  Loading an executable unpickles it: only ever point the cache at your own folder.
- ``default-flight-*.mcap``: the demo's simulated flight.

The compiled-code folders are bounded by ``$JVSLAM_CACHE_MAX_MB`` (default 2048 MB, split
evenly; least recently used entries go first). ``JVSLAM_NO_COMPILE_CACHE=1`` switches both
compiled caches off. ``jvslam cache info`` / ``jvslam cache clear`` inspect and empty them.

This module imports JAX only inside the functions that need it (``import jvslam`` stays fast).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ENV_DIR = "JVSLAM_CACHE_DIR"
ENV_MAX_MB = "JVSLAM_CACHE_MAX_MB"
ENV_OFF = "JVSLAM_NO_COMPILE_CACHE"
DEFAULT_MAX_MB = 2048
_AOT_SUFFIX = ".jaxexe"
_FORMAT = 1  # bump when the saved-executable layout changes

_enabled_dir: Path | None = None
_fingerprint: str | None = None


def cache_dir() -> Path:
    """The jvslam cache folder (not created)."""
    env = os.environ.get(ENV_DIR)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jvslam"


def cache_max_bytes() -> int:
    """Size bound of the compiled-code folders together, bytes (``$JVSLAM_CACHE_MAX_MB``)."""
    raw = os.environ.get(ENV_MAX_MB, "")
    try:
        mb = float(raw) if raw else float(DEFAULT_MAX_MB)
    except ValueError:
        raise ValueError(f"${ENV_MAX_MB} must be a number of megabytes, got {raw!r}") from None
    return max(int(mb * 1e6), 0)


def compile_cache_disabled() -> bool:
    """True when ``$JVSLAM_NO_COMPILE_CACHE`` is set to something other than 0 / empty."""
    return os.environ.get(ENV_OFF, "").strip().lower() not in ("", "0", "false", "no")


def xla_dir() -> Path:
    return cache_dir() / "xla"


def aot_dir() -> Path:
    return cache_dir() / "aot"


def enable_compilation_cache(min_compile_time_s: float = 0.0) -> Path | None:
    """Point JAX's persistent compilation cache at ``cache_dir()/xla`` (idempotent).

    Every later ``jax.jit`` compilation that takes at least ``min_compile_time_s`` is stored and
    reused by the next process. The default 0 stores all: the demo's ~140 small eager-op
    compilations cost 47 s at load 20 (each one 0.3-1 s), a few seconds when idle. Returns the
    folder, or None when switched off (``$JVSLAM_NO_COMPILE_CACHE``) or when the folder cannot
    be created.
    """
    global _enabled_dir
    if compile_cache_disabled():
        return None
    d = xla_dir()
    if _enabled_dir == d:
        return d
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"jvslam: compilation cache off ({d}: {e.strerror})", file=sys.stderr)
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)  # no size threshold
    # JAX's own bound (jax_compilation_cache_max_size) needs the filelock package: bound the
    # folder here instead, once per process, least recently written entries first
    _evict(d, cache_max_bytes() // 2, pattern="*")
    try:  # JAX decides once per process whether the cache is on; re-decide with the new dir
        from jax._src import compilation_cache as _cc

        _cc.reset_cache()
    except Exception:  # noqa: BLE001 - private API; only matters if something compiled before
        pass
    _enabled_dir = d
    return d


def _source_hash(packages: tuple[str, ...] | None = None, extra: tuple[str, ...] = ()) -> str:
    """sha256 over jvslam's own .py files (a changed function must not load a stale binary):
    the top-level modules plus the subpackages ``packages`` (all of jvslam when None) and the
    ``extra`` files (e.g. the file defining the compiled function)."""
    import hashlib

    root = Path(__file__).resolve().parent
    if packages is None:
        files = sorted(root.rglob("*.py"))
    else:
        files = sorted(root.glob("*.py"))
        for pkg in packages:
            files += sorted((root / pkg).rglob("*.py"))
    files += [Path(f) for f in extra]
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode())
        try:
            h.update(p.read_bytes())
        except OSError:
            pass
    return h.hexdigest()


def _cpu_flags() -> str:
    import hashlib

    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return hashlib.sha256(line.encode()).hexdigest()[:16]
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def environment_fingerprint() -> str:
    """What a saved executable depends on besides its function and arguments."""
    import hashlib

    global _fingerprint
    if _fingerprint is None:
        import jax
        import jaxlib

        dev = jax.devices()[0]
        parts = (
            _FORMAT,
            jax.__version__,
            jaxlib.__version__,
            dev.platform,
            getattr(dev, "device_kind", ""),
            len(jax.devices()),
            _cpu_flags(),
            os.environ.get("XLA_FLAGS", ""),
        )
        _fingerprint = hashlib.sha256(repr(parts).encode()).hexdigest()
    import jax

    # flags that change what a trace produces (read on every call: tests flip x64)
    flags = (
        jax.config.jax_enable_x64,
        str(jax.config.jax_default_matmul_precision),
        jax.config.jax_numpy_rank_promotion,
    )
    return hashlib.sha256(repr((_fingerprint, flags)).encode()).hexdigest()


def _spec(x: Any) -> tuple:
    import numpy as np

    if hasattr(x, "shape") and hasattr(x, "dtype"):
        return ("a", tuple(int(s) for s in x.shape), str(np.dtype(x.dtype)))
    if isinstance(x, bool | int | float | complex):
        return ("py", type(x).__name__)
    raise TypeError(f"compile_cached: unsupported leaf {type(x).__name__}")


def _evict(
    folder: Path, max_bytes: int, keep: Path | None = None, pattern: str = "*" + _AOT_SUFFIX
) -> None:
    """Delete the least recently used entries until ``folder`` holds at most ``max_bytes``."""
    try:
        files = [(p.stat().st_mtime, p.stat().st_size, p) for p in folder.glob(pattern)]
    except OSError:
        return
    total = sum(s for _, s, _ in files)
    for _, size, p in sorted(files):
        if total <= max_bytes:
            break
        if p == keep:
            continue
        try:
            p.unlink()
            total -= size
        except OSError:
            pass


class CachedCall:
    """A compiled function of a fixed pytree of array arguments (see :func:`compile_cached`).

    Attributes: ``source`` ("cache" when loaded from ``aot/``, "compiled" otherwise);
    ``seconds``: time spent loading or compiling; ``path``: the saved executable, if any.
    """

    def __init__(self, compiled, in_treedef, out_treedef, source: str, seconds: float, path):
        self._compiled = compiled
        self._in_treedef = in_treedef
        self._out_treedef = out_treedef
        self.source = source
        self.seconds = seconds
        self.path = path

    def __call__(self, *args: Any) -> Any:
        import jax

        leaves, treedef = jax.tree.flatten(args)
        if treedef != self._in_treedef:
            raise TypeError(f"argument structure changed: {treedef} != {self._in_treedef}")
        return jax.tree.unflatten(self._out_treedef, self._compiled(*leaves))


def compile_cached(
    name: str,
    fn: Callable[..., Any],
    args: tuple,
    static: Any = (),
    label: str | None = None,
    log: Callable[[str], None] | None = None,
    packages: tuple[str, ...] | None = None,
) -> CachedCall:
    """Compile ``fn(*args)`` once per machine and reuse the executable in later processes.

    Args:
        name: a stable name of the computation (part of the file name).
        fn: the function; everything it closes over that changes the computation must be in
            ``static`` (e.g. a ``FlowConfig``: its ``repr`` goes into the key).
        args: example arguments (arrays or ``jax.ShapeDtypeStruct`` leaves, any pytree); only
            shapes and dtypes matter.
        static: settings baked into the computation (hashed by ``repr``).
        label: human description for ``log`` ("flow for 640x480").
        log: called with one line before a compilation and one after it (or after a load).
        packages: the jvslam subpackages ``fn`` runs code of (e.g. ``("flow",)``): their
            source, jvslam's top-level modules and the file defining ``fn`` are hashed into the
            key (default: all of jvslam, so any edit anywhere recompiles).

    Returns a :class:`CachedCall` taking arguments of the same structure, shapes and dtypes.
    Falls back to a plain compilation (not saved) when the cache is off or saving fails.
    """
    import hashlib
    import pickle

    import jax

    label = label or name
    say = log or (lambda _m: None)
    leaves, in_treedef = jax.tree.flatten(args)
    specs = [_spec(x) for x in leaves]
    import inspect

    try:
        fn_file = (inspect.getsourcefile(fn) or "",)
    except TypeError:
        fn_file = ()
    src = _source_hash(packages, fn_file)
    key = hashlib.sha256(
        repr((name, repr(static), str(in_treedef), specs, environment_fingerprint(), src)).encode()
    ).hexdigest()[:32]
    use_disk = not compile_cache_disabled()
    path = aot_dir() / f"{name}-{key}{_AOT_SUFFIX}"
    t0 = time.perf_counter()
    if use_disk and path.is_file():
        try:
            from jax.experimental.serialize_executable import deserialize_and_load

            with open(path, "rb") as f:
                blob, exe_in, exe_out, out_skeleton = pickle.load(f)
            compiled = deserialize_and_load(blob, exe_in, exe_out)
            os.utime(path)  # least recently used eviction reads mtime
            dt = time.perf_counter() - t0
            say(f"{label}: loaded from cache ({dt:.1f} s)")
            return CachedCall(
                compiled, in_treedef, jax.tree.structure(out_skeleton), "cache", dt, path
            )
        except Exception as e:  # noqa: BLE001 - a bad entry must never stop the run
            say(f"{label}: cached executable unusable ({type(e).__name__}), recompiling")
            try:
                path.unlink()
            except OSError:
                pass
    enable_compilation_cache()
    say(f"compiling {label} (first use)...")
    holder: dict[str, Any] = {}

    def flat_fn(*flat):
        out = fn(*jax.tree.unflatten(in_treedef, list(flat)))
        holder["skeleton"] = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), out)
        return jax.tree.leaves(out)

    flat_fn.__name__ = flat_fn.__qualname__ = name  # XLA module "jit_<name>" in logs
    abstract = [
        jax.ShapeDtypeStruct(s[1], s[2]) if s[0] == "a" else x
        for s, x in zip(specs, leaves, strict=True)
    ]
    lowered = jax.jit(flat_fn).lower(*abstract)
    compiled = _fresh_compile(lowered) if use_disk else lowered.compile()
    dt = time.perf_counter() - t0
    say(f"compiled {label} in {dt:.1f} s")
    out_treedef = jax.tree.structure(holder["skeleton"])
    saved = None
    if use_disk:
        try:
            from jax.experimental.serialize_executable import serialize

            blob, exe_in, exe_out = serialize(compiled)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            with open(tmp, "wb") as f:
                pickle.dump((blob, exe_in, exe_out, holder["skeleton"]), f, protocol=5)
            if not _loads_and_runs(tmp, abstract):
                raise RuntimeError("the saved executable does not run when loaded")
            tmp.replace(path)
            saved = path
            _evict(path.parent, cache_max_bytes() // 2, keep=path)
        except Exception as e:  # noqa: BLE001 - saving is an optimisation only
            say(f"{label}: not saved to the cache ({type(e).__name__}: {e})")
            try:
                tmp.unlink(missing_ok=True)
            except (OSError, UnboundLocalError):
                pass
    return CachedCall(compiled, in_treedef, out_treedef, "compiled", dt, saved)


def _fresh_compile(lowered):  # noqa: ANN001, ANN202 - jax.stages types
    """``lowered.compile()`` bypassing JAX's persistent cache: an executable that JAX loaded from
    its cache re-serialises without its compiled functions on CPU (jaxlib 0.10: "Function
    ... not found" when the reloaded copy runs), so saved executables must be fresh."""
    try:
        from jax._src import compilation_cache as cc

        mutex = cc._cache_initialized_mutex
        with mutex:
            saved = (cc._cache_checked, cc._cache_used)
            cc._cache_checked, cc._cache_used = True, False
    except (ImportError, AttributeError):  # private API moved: _loads_and_runs still checks
        return lowered.compile()
    try:
        return lowered.compile()
    finally:
        with mutex:
            cc._cache_checked, cc._cache_used = saved


def _loads_and_runs(path: Path, abstract: list) -> bool:
    """Load a saved executable and run it once on zeros (catches unloadable binaries)."""
    import pickle

    import jax
    import numpy as np
    from jax.experimental.serialize_executable import deserialize_and_load

    try:
        with open(path, "rb") as f:
            blob, exe_in, exe_out, _ = pickle.load(f)
        exe = deserialize_and_load(blob, exe_in, exe_out)
        zeros = [
            np.zeros(a.shape, a.dtype) if isinstance(a, jax.ShapeDtypeStruct) else a
            for a in abstract
        ]
        jax.block_until_ready(exe(*zeros))
        return True
    except Exception:  # noqa: BLE001
        return False


@contextmanager
def report_compiles(log: Callable[[str], None], min_s: float = 0.5) -> Iterator[dict]:
    """Report every XLA compilation of at least ``min_s`` seconds while the block runs.

    Lines look like ``compiled jit__run in 12.3 s`` or ``loaded jit__run from the XLA cache in
    0.4 s``. The yielded dict counts all compilations: ``n``, ``seconds``, ``n_cached``,
    ``n_small`` / ``small_s`` (the ones below ``min_s``, not printed one by one).
    """
    from jax import monitoring

    backend_event = "/jax/core/compile/backend_compile_duration"
    stats = {"n": 0, "seconds": 0.0, "n_cached": 0, "n_small": 0, "small_s": 0.0}
    hit = {"flag": False}

    def on_event(event: str, **_kw: Any) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            hit["flag"] = True

    def on_duration(event: str, duration: float, **kw: Any) -> None:
        if event != backend_event:
            return
        cached, hit["flag"] = hit["flag"], False
        stats["n"] += 1
        stats["seconds"] += duration
        stats["n_cached"] += int(cached)
        if duration < min_s:
            stats["n_small"] += 1
            stats["small_s"] += duration
            return
        name = kw.get("fun_name", "?")
        if cached:
            log(f"loaded {name} from the XLA cache in {duration:.1f} s")
        else:
            log(f"compiled {name} in {duration:.1f} s")

    monitoring.register_event_listener(on_event)
    monitoring.register_event_duration_secs_listener(on_duration)
    try:
        yield stats
    finally:
        monitoring.unregister_event_listener(on_event)
        monitoring.unregister_event_duration_listener(on_duration)


def _folder_stats(folder: Path) -> dict:
    n = size = 0
    if folder.is_dir():
        for p in folder.rglob("*"):
            if p.is_file():
                n += 1
                size += p.stat().st_size
    return {"path": str(folder), "files": n, "bytes": size}


def cache_info() -> dict:
    """Sizes of the cache parts: ``xla``, ``aot``, ``flights`` and the bound."""
    d = cache_dir()
    flights = sorted(d.glob("default-flight-*.mcap")) if d.is_dir() else []
    return {
        "dir": str(d),
        "enabled": not compile_cache_disabled(),
        "max_bytes": cache_max_bytes(),
        "xla": _folder_stats(xla_dir()),
        "aot": _folder_stats(aot_dir()),
        "flights": {
            "files": len(flights),
            "bytes": sum(p.stat().st_size for p in flights),
            "paths": [str(p) for p in flights],
        },
    }


def cache_clear(flights: bool = False) -> dict:
    """Delete the compiled code (and the demo's flights when ``flights``); returns counts."""
    import shutil

    removed = {"files": 0, "bytes": 0}
    for folder in (xla_dir(), aot_dir()):
        st = _folder_stats(folder)
        if folder.is_dir():
            shutil.rmtree(folder, ignore_errors=True)
        removed["files"] += st["files"]
        removed["bytes"] += st["bytes"]
    if flights and cache_dir().is_dir():
        for p in cache_dir().glob("default-flight-*.mcap*"):
            try:
                removed["bytes"] += p.stat().st_size
                p.unlink()
                removed["files"] += 1
            except OSError:
                pass
    global _enabled_dir
    _enabled_dir = None
    return removed

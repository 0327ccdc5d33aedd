"""The compiled-code cache (jvslam._cache), `jvslam cache`, and the fast start of the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jvslam import _cache


@pytest.fixture
def cache_env(tmp_path, monkeypatch):
    monkeypatch.setenv(_cache.ENV_DIR, str(tmp_path / "cache"))
    monkeypatch.delenv(_cache.ENV_OFF, raising=False)
    monkeypatch.delenv(_cache.ENV_MAX_MB, raising=False)
    return tmp_path / "cache"


def _fn(x, y):
    return {"s": jnp.sin(x) @ y, "n": jnp.linalg.norm(y, axis=0)}


def test_compile_cached_saves_loads_and_matches_jit(cache_env):
    x = np.linspace(0.0, 1.0, 12).reshape(3, 4)
    y = np.arange(20.0).reshape(4, 5)
    lines = []
    first = _cache.compile_cached("t_fn", _fn, (x, y), static="v1", log=lines.append)
    assert first.source == "compiled" and first.path is not None and first.path.is_file()
    assert lines[0].startswith("compiling t_fn") and lines[1].startswith("compiled t_fn in")
    again = _cache.compile_cached("t_fn", _fn, (x, y), static="v1", log=lines.append)
    assert again.source == "cache" and "loaded from cache" in lines[-1]
    ref = jax.jit(_fn)(x, y)
    for call in (first, again):
        out = call(2 * x, y + 1)  # new values, same shapes
        ref = jax.jit(_fn)(2 * x, y + 1)
        np.testing.assert_array_equal(np.asarray(out["s"]), np.asarray(ref["s"]))
        np.testing.assert_array_equal(np.asarray(out["n"]), np.asarray(ref["n"]))
    # another static setting or another shape is another entry, never a stale one
    other = _cache.compile_cached("t_fn", _fn, (x, y), static="v2")
    assert other.source == "compiled" and other.path != first.path
    bigger = _cache.compile_cached("t_fn", _fn, (np.zeros((3, 6)), np.zeros((6, 5))), static="v1")
    assert bigger.source == "compiled"
    assert len(list((cache_env / "aot").glob("*.jaxexe"))) == 3
    with pytest.raises(TypeError):
        first((x,), y)  # another argument structure


def test_compile_cached_size_bound_evicts_oldest(cache_env, monkeypatch):
    x = np.zeros((2, 3))
    a = _cache.compile_cached("t_a", _fn, (x, np.zeros((3, 2))))
    size = a.path.stat().st_size
    # bound: the aot half holds ~1.5 entries -> the older one goes when a second is saved
    monkeypatch.setenv(_cache.ENV_MAX_MB, str(3 * size / 1e6))
    b = _cache.compile_cached("t_b", _fn, (x, np.zeros((3, 4))))
    assert b.path.is_file() and not a.path.exists()


def test_cache_disabled_compiles_without_saving(cache_env, monkeypatch):
    monkeypatch.setenv(_cache.ENV_OFF, "1")
    c = _cache.compile_cached("t_off", _fn, (np.zeros((2, 2)), np.zeros((2, 2))))
    assert c.source == "compiled" and c.path is None and not (cache_env / "aot").exists()
    assert _cache.enable_compilation_cache() is None


def test_report_compiles_counts_compilations():
    lines = []
    with _cache.report_compiles(lines.append, min_s=0.0) as stats:
        jax.jit(lambda v: jnp.cumsum(v) * 3.5)(np.arange(7.0)).block_until_ready()
    assert stats["n"] >= 1 and stats["seconds"] > 0
    assert any(line.startswith(("compiled jit", "loaded jit")) for line in lines)


def test_cli_cache_info_and_clear(cache_env, capsys):
    from jvslam.cli import main

    _cache.compile_cached("t_cli", _fn, (np.zeros((2, 2)), np.zeros((2, 2))))
    (cache_env / "default-flight-v0-seed1-5s.mcap").write_bytes(b"x" * 10)
    assert main(["cache", "info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["dir"] == str(cache_env) and info["aot"]["files"] == 1
    assert info["flights"]["files"] == 1
    assert main(["cache", "clear"]) == 0
    assert "removed" in capsys.readouterr().out
    assert not (cache_env / "aot").exists()
    assert (cache_env / "default-flight-v0-seed1-5s.mcap").exists()  # flights kept
    assert main(["cache", "clear", "--flights", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["flights"]["files"] == 0 and out["removed"]["files"] == 1


_NO_JAX = """
import sys
import jvslam
assert "jax" not in sys.modules, "import jvslam imported jax"
from jvslam.cli import main
try:
    main(["--help"])
except SystemExit:
    pass
for cmd in ("flow", "demo", "cache", "replay", "simulate"):
    try:
        main([cmd, "--help"])
    except SystemExit:
        pass
bad = [m for m in ("jax", "jaxlib", "cv2", "matplotlib", "equinox") if m in sys.modules]
print("HEAVY", bad)
"""


def test_help_imports_no_jax():
    """`jvslam --help` and every subcommand's --help stay fast: no JAX, OpenCV or matplotlib."""
    r = subprocess.run(
        [sys.executable, "-c", _NO_JAX], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    assert "HEAVY []" in r.stdout, r.stdout


_SECOND_PROCESS = """
import numpy as np, jax.numpy as jnp
from jvslam import compile_cached
# packages=(): key on jvslam's top-level modules only (others may edit subpackages meanwhile)
c = compile_cached("t_proc", lambda a: jnp.cumsum(jnp.sin(a)), (np.zeros(64, np.float32),),
                   log=print, packages=())
print("SOURCE", c.source, float(c(np.ones(64, np.float32))[-1]))
"""


def test_second_process_loads_the_executable(cache_env):
    """What the cache is for: a new process skips tracing and compiling."""
    outs = []
    for _ in range(2):
        r = subprocess.run(
            [sys.executable, "-c", _SECOND_PROCESS], capture_output=True, text=True, timeout=300
        )
        assert r.returncode == 0, r.stderr
        outs.append(r.stdout)
    assert "SOURCE compiled" in outs[0] and "SOURCE cache" in outs[1], outs
    assert "loaded from cache" in outs[1]
    v = [float(o.split()[-1]) for o in outs]
    assert v[0] == v[1] == pytest.approx(64 * np.sin(1.0), rel=1e-6)

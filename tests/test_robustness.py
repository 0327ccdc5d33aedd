"""Regression tests for data that was lost or distorted on real / damaged files (issue 13).

Each test cuts, corrupts or writes a small file and checks the property the fix restores.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from jvslam.io import Dataset, Stream, read_mcap, write_mcap

T0 = 1_700_000_000_000_000_000


def _imu_dataset(n: int = 4000, seed: int = 0) -> Dataset:
    rng = np.random.default_rng(seed)
    t = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    return Dataset(
        {
            "imu": Stream("imu", t, {"accel": rng.normal(size=(n, 3)), "gyro": rng.normal(size=(n, 3))}),
            "mag": Stream("mag", t[::4], {"field": rng.normal(size=(n // 4, 3)) * 5e-5}),
        },
        source="test",
    )


def _chunks(path: Path) -> list:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


def _read_quiet(path: Path, **kw) -> Dataset:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_mcap(path, **kw)


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_flipped_byte_in_first_chunk_loses_only_that_chunk(tmp_path: Path, compression: str):
    """Schemas/channels live in the first chunk that uses them; the summary repeats them."""
    ds = _imu_dataset()
    p = write_mcap(ds, tmp_path / "x.mcap", chunk_size=16384, compression=compression)
    ci = _chunks(p)
    assert len(ci) >= 8
    data = bytearray(p.read_bytes())
    c0 = ci[0]
    data[c0.chunk_start_offset + c0.chunk_length - 100] ^= 0xFF  # inside chunk 1's records
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    r = _read_quiet(bad)
    assert any("corrupt" in w for w in r.warnings)
    # every message outside chunk 1 survives, bit for bit
    full = _read_quiet(p)
    for name in ("imu", "mag"):
        got, ref = r.streams[name], full.streams[name]
        assert 0.8 * len(ref) < len(got) < len(ref)
        j = np.searchsorted(ref.t_ns, got.t_ns)
        np.testing.assert_array_equal(ref.t_ns[j], got.t_ns)
        for k in ref.fields:
            np.testing.assert_array_equal(ref[k][j], got[k])
    # the loss is reported against the statistics record
    lost = sum(len(full.streams[n]) - len(r.streams[n]) for n in full.streams)
    msg = [w for w in r.warnings if "statistics record" in w]
    assert msg and f"({lost} lost to damage)" in msg[0]


def test_messages_of_undefined_channels_are_counted(tmp_path: Path):
    """Without a readable summary, a damaged first chunk orphans later messages: say how many."""
    ds = _imu_dataset()
    p = write_mcap(ds, tmp_path / "x.mcap", chunk_size=16384, compression="none")
    ci = _chunks(p)
    data = bytearray(p.read_bytes())
    data[ci[0].chunk_start_offset + ci[0].chunk_length - 100] ^= 0xFF
    data = data[: ci[-1].chunk_start_offset + ci[-1].chunk_length]  # no summary, no footer
    bad = tmp_path / "nosummary.mcap"
    bad.write_bytes(bytes(data))
    r = _read_quiet(bad)
    full = _read_quiet(p)
    n_read = sum(len(s) for s in r.streams.values())
    msg = [w for w in r.warnings if "channel's definition was not found" in w]
    assert msg
    n_dropped = int(msg[0].split(": ")[1].split(" ")[0])
    n_chunk0 = sum(int(np.sum(s.t_ns <= ci[0].message_end_time)) for s in full.streams.values())
    assert n_read + n_dropped + n_chunk0 == sum(len(s) for s in full.streams.values())

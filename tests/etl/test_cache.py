"""The stage cache's writer: per-frame arrays streamed to disk, hashed as they are written."""

from __future__ import annotations

import hashlib
import io

import numpy as np
import pytest

from flowkit.etl.cache import StageCache, file_sha256


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


@pytest.mark.parametrize("frame_shape, dtype", [((), np.int32), ((6, 5), np.float32), ((6, 5), np.bool_),
                                                ((4, 3), np.uint8), ((0, 3), np.float32)])
def test_frame_file_equals_np_save_of_the_stacked_frames(tmp_path, frame_shape, dtype):
    rng = np.random.default_rng(0)
    frames = [rng.random(frame_shape) * 100 for _ in range(4)]  # float64: cast on assignment like a memmap
    frames[2] = np.asfortranarray(frames[2]) if frames[2].ndim == 2 else frames[2]
    writer = StageCache(tmp_path).writer("ep", "st")
    arr = writer.open_frames("a", 4, frame_shape, np.dtype(dtype))
    for t, f in enumerate(frames):
        arr[t] = f
    entry = writer.commit({"key": "k"})
    expected = np.stack([np.asarray(f).astype(dtype) for f in frames]) if frame_shape != (0, 3) else np.zeros((4, 0, 3), dtype)
    path = entry.path / "a.npy"
    assert path.read_bytes() == _npy_bytes(expected)
    info = entry.manifest["arrays"]["a"]
    assert info["sha256"] == file_sha256(path) == hashlib.sha256(_npy_bytes(expected)).hexdigest()
    assert info["shape"] == list(expected.shape) and info["dtype"] == str(np.dtype(dtype))
    np.testing.assert_array_equal(entry.load("a"), expected)


def test_frame_file_refuses_out_of_order_and_incomplete_writes(tmp_path):
    writer = StageCache(tmp_path).writer("ep", "st")
    arr = writer.open_frames("a", 3, (2,), np.dtype(np.float32))
    arr[0] = np.zeros(2)
    with pytest.raises(IndexError, match="in order"):
        arr[2] = np.zeros(2)
    with pytest.raises(ValueError, match="1 of 3 frames"):
        writer.commit({"key": "k"})
    writer.abort()
    assert not any(tmp_path.rglob("*.npy"))

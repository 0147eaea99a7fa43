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


def _write_chunked(root, frames, dtype=np.float32):
    writer = StageCache(root).writer("ep", "st")
    arr = writer.open_frames("img", len(frames), frames[0].shape, np.dtype(dtype))
    for t, f in enumerate(frames):
        arr[t] = f
    return writer.commit({"key": "k"})


def test_image_sized_frames_are_compressed_chunks_that_read_like_the_array(tmp_path):
    """Issue 13 §5: image-sized per-frame arrays are stored as zstd chunks (.fkz) and read back exactly,
    lazily, with numpy's indexing on the first axis."""
    from flowkit.etl.cache import CHUNK_FRAMES, COMPRESS_MIN_FRAME_ELEMENTS, ChunkedArray, load_array

    rng = np.random.default_rng(1)
    T, H, W = 2 * CHUNK_FRAMES + 3, 64, 80  # two full chunks and a short one
    assert H * W >= COMPRESS_MIN_FRAME_ELEMENTS
    ref = np.full((T, H, W), np.nan, np.float32)  # disparity-like: NaN outside a region, 1/16 px inside
    ref[:, 20:40, 30:60] = np.round(rng.uniform(10, 60, (T, 20, 30)) * 16) / 16
    entry = _write_chunked(tmp_path, [f.astype(np.float64) for f in ref])  # cast on assignment
    info = entry.manifest["arrays"]["img"]
    assert info["file"] == "img.fkz" and info["shape"] == [T, H, W] and info["bytes"] < ref.nbytes / 4
    a = entry.load("img")
    assert isinstance(a, ChunkedArray) and a.shape == ref.shape and a.dtype == ref.dtype and len(a) == T
    same = lambda x, y: np.testing.assert_array_equal(np.asarray(x), y)  # NaN == NaN here
    same(a, ref)
    same(a[5], ref[5])
    same(a[-1, 25], ref[-1, 25])
    same(a[3:T:4, 30], ref[3:T:4, 30])
    idx_t, idx_v = np.array([[1, T - 1], [0, -2]]), np.array([[20, 21], [22, 39]])
    same(a[idx_t, idx_v, 33], ref[idx_t, idx_v, 33])
    same(a[np.arange(T) % 3 == 0], ref[np.arange(T) % 3 == 0])
    assert not a[2].flags.writeable  # read-only like the memory map it replaces
    with pytest.raises(IndexError):
        a[T]
    same(entry.load("img", mmap=False), ref)
    same(load_array(entry.path / "img"), ref)  # by stem: whichever file the array has
    # the bytes depend only on the frames: a second write (a resumed run) is byte-identical
    again = _write_chunked(tmp_path / "again", list(ref))
    assert (again.path / "img.fkz").read_bytes() == (entry.path / "img.fkz").read_bytes()
    assert again.manifest["arrays"]["img"]["sha256"] == info["sha256"] == file_sha256(entry.path / "img.fkz")


def test_a_damaged_chunked_file_is_a_cache_miss_or_a_clear_error(tmp_path):
    from flowkit.errors import CacheError
    from flowkit.etl.cache import ChunkedArray

    entry = _write_chunked(tmp_path, [np.ones((64, 80), np.float32) * t for t in range(3)])
    p = entry.path / "img.fkz"
    clean = p.read_bytes()
    data = bytearray(clean)
    data[20] ^= 0xFF  # inside the header
    p.write_bytes(bytes(data))
    got, why = StageCache(tmp_path).lookup("ep", "st", "k")
    assert got is None and "corrupt" in why
    with pytest.raises(CacheError, match="img.fkz: unreadable chunked-array header"):
        ChunkedArray(p)
    p.write_bytes(clean[:-6])  # truncated: the index is gone
    with pytest.raises(CacheError, match="img.fkz: truncated chunked array"):
        ChunkedArray(p)

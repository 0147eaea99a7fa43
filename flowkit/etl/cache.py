"""On-disk cache of stage outputs: layout, keys, atomic writes, verification and locking.

Layout (documented in docs/cache.md and schemas/cache_manifest.schema.json)::

    CACHE/
      .lock                          # held by the running `flowkit extract`
      run.json                       # the resolved pipeline of the last run
      episodes/<episode>/<stage>/    # one entry per stage and episode
          manifest.json              # written last: key, config, inputs' keys, array files and sha256
          <array>.npy                # one file per output array, or
          <array>.fkz                # image-sized per-frame arrays: zstd-compressed chunks of frames

Read an array with :func:`load_array` (either file kind; ``.fkz`` loads as a lazy :class:`ChunkedArray`).

An entry is valid only when its manifest exists, names the expected key and every array file has the
recorded size and sha256. Entries are written into a hidden temporary folder beside the final one and
renamed into place, so a run killed at any moment leaves either the old entry, the new entry or none.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import os
import shutil
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flowkit.errors import CacheError, LockError

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "flowkit.stage_manifest"

COMPRESS_MIN_FRAME_ELEMENTS = 4096
"""Per-frame arrays with at least this many elements per frame (images: disparity, depth, masks, rectified
frames) are stored zstd-compressed in chunks of frames (``.fkz``); smaller ones stay ``.npy``. At 640x480
this brings the default pipeline's cache from 3.4 MB to ~0.03 MB per frame (docs/benchmarks.md)."""
CHUNK_FRAMES = 8
"""Frames per compressed chunk: the unit a reader decompresses."""
ZSTD_LEVEL = 3
"""zstd level of the chunks (3: zstd's default; level 1 was barely faster here, 9 three times slower)."""
_FKZ_MAGIC, _FKZ_INDEX = b"FKZ\x01", b"FKZI"


def stable_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace variation: the text that cache keys hash."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"not JSON-serialisable: {type(v).__name__}")


def stage_key(*, stage: str, impl: str, version: str, config: Mapping[str, Any], inputs: Mapping[str, str]) -> str:
    """Cache key: sha256 over the stage's identity, version, config and the keys of its inputs."""
    payload = {"stage": stage, "impl": impl, "version": version, "config": dict(config), "inputs": dict(inputs)}
    return hashlib.sha256(stable_json(payload).encode()).hexdigest()


def file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    """sha256 hex digest of a file, read in 4 MiB chunks (every call reads the file)."""
    return _sha256_uncached(path, chunk)


_SHA_MEMO: dict[tuple[str, int, int], str] = {}


def file_sha256_memo(path: Path) -> str:
    """:func:`file_sha256` memoised per process by (path, size, mtime), for the side files that key a stage
    (a learned model's checkpoint of hundreds of MB is in every episode's key): read once per run, not once
    per episode. Not for verifying the cache, which must re-read."""
    st = os.stat(path)
    memo_key = (str(Path(path).resolve()), st.st_size, st.st_mtime_ns)
    if memo_key not in _SHA_MEMO:
        if len(_SHA_MEMO) > 256:
            _SHA_MEMO.clear()
        _SHA_MEMO[memo_key] = _sha256_uncached(path, 1 << 22)
    return _SHA_MEMO[memo_key]


def _sha256_uncached(path: Path, chunk: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    """fsync a directory (makes renames inside it durable); a no-op where the OS refuses."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@dataclass(frozen=True)
class CacheEntry:
    """A valid cache entry: its folder and manifest."""

    path: Path
    manifest: dict[str, Any]

    @property
    def key(self) -> str:
        return self.manifest["key"]

    def load(self, name: str, *, mmap: bool = True) -> np.ndarray:
        """One output array: memory-mapped read-only (``.npy``) or a lazy :class:`ChunkedArray` (``.fkz``)
        by default; an in-memory array with ``mmap=False``."""
        info = self.manifest.get("arrays", {}).get(name, {})
        return load_array(self.path / info.get("file", f"{name}.npy"), lazy=mmap)

    def load_all(self, *, mmap: bool = True) -> dict[str, np.ndarray]:
        """Every output array of the entry."""
        return {name: self.load(name, mmap=mmap) for name in self.manifest["arrays"]}

    @property
    def meta(self) -> dict[str, Any]:
        return self.manifest.get("meta", {})


class FrameFile:
    """A ``.npy`` file of ``(num_frames, *frame_shape)`` written one frame at a time, in order.

    Each frame is appended to the file and to a running sha256 as it arrives, so committing the entry
    neither reads the file back to hash it nor pays a memory map's page faults; the file is
    byte-identical to ``np.save`` of the stacked frames. ``file[t] = frame`` assigns like a numpy array
    (cast to ``dtype``, broadcast to ``frame_shape``); frames must come as ``t = 0, 1, ...``.
    """

    def __init__(self, path: Path, num_frames: int, frame_shape: tuple[int, ...], dtype: np.dtype):
        self.path = path
        self.shape = (int(num_frames), *frame_shape)
        self.dtype = dtype
        self.frame_shape = frame_shape
        self._next = 0
        self._hash = hashlib.sha256()
        self._f = open(path, "wb")
        header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": self.shape}
        buf = io.BytesIO()
        try:
            np.lib.format.write_array_header_1_0(buf, header)
        except ValueError:  # header too long for format 1.0: numpy's own fallback
            buf = io.BytesIO()
            np.lib.format.write_array_header_2_0(buf, header)
        self._write(buf.getvalue())

    def _write(self, data: bytes | memoryview) -> None:
        self._f.write(data)
        self._hash.update(data)

    def __setitem__(self, t: int, frame: Any) -> None:
        if t != self._next:
            raise IndexError(f"{self.path.name}: frame {t} written after frame {self._next - 1}; frames go in order")
        if t >= self.shape[0]:
            raise IndexError(f"{self.path.name}: frame {t} is beyond the {self.shape[0]} frames declared")
        a = np.asarray(frame)
        if a.dtype != self.dtype or a.shape != self.frame_shape or not a.flags.c_contiguous:
            out = np.empty(self.frame_shape, self.dtype)
            out[...] = a  # numpy's assignment rules, as for a memory-mapped array
            a = out
        if a.nbytes:
            self._write(memoryview(a).cast("B"))
        self._next += 1

    def close(self) -> str:
        """Close the file after the last frame; returns its sha256 hex digest."""
        if self._next != self.shape[0]:
            raise ValueError(f"{self.path.name}: {self._next} of {self.shape[0]} frames written")
        self._f.close()
        return self._hash.hexdigest()

    def discard(self) -> None:
        self._f.close()


class ChunkedFrameFile:
    """A ``.fkz`` file of ``(num_frames, *frame_shape)``: frames written in order, zstd-compressed in chunks.

    The same interface as :class:`FrameFile`. Layout: ``FKZ\\x01``, a little-endian u32 header length and the
    JSON header (dtype, shape, chunk_frames, codec, level), then one zstd frame per chunk of
    :data:`CHUNK_FRAMES` frames (C order), then the index: ``n_chunks + 1`` u64 byte offsets, u64 ``n_chunks``
    and ``FKZI``. The bytes depend only on the frames (same zstd level and version), so a resumed run writes
    the same file.
    """

    def __init__(self, path: Path, num_frames: int, frame_shape: tuple[int, ...], dtype: np.dtype):
        import zstandard

        self.path = path
        self.shape = (int(num_frames), *frame_shape)
        self.dtype = np.dtype(dtype)
        self.frame_shape = frame_shape
        self._next = 0
        self._hash = hashlib.sha256()
        self._z = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        self._chunk = np.empty((min(CHUNK_FRAMES, max(1, self.shape[0])), *frame_shape), self.dtype)
        self._in_chunk = 0
        self._offsets: list[int] = []
        self._pos = 0
        self._f = open(path, "wb")  # noqa: SIM115 - written frame by frame until close(), like FrameFile
        header = json.dumps({"dtype": np.lib.format.dtype_to_descr(self.dtype), "shape": list(self.shape),
                             "chunk_frames": CHUNK_FRAMES, "codec": "zstd", "level": ZSTD_LEVEL},
                            sort_keys=True).encode()
        self._write(_FKZ_MAGIC + len(header).to_bytes(4, "little") + header)

    def _write(self, data: bytes | memoryview) -> None:
        self._f.write(data)
        self._hash.update(data)
        self._pos += len(data)

    def _flush_chunk(self) -> None:
        if self._in_chunk:
            self._offsets.append(self._pos)
            self._write(self._z.compress(memoryview(np.ascontiguousarray(self._chunk[: self._in_chunk])).cast("B")))
            self._in_chunk = 0

    def __setitem__(self, t: int, frame: Any) -> None:
        if t != self._next:
            raise IndexError(f"{self.path.name}: frame {t} written after frame {self._next - 1}; frames go in order")
        if t >= self.shape[0]:
            raise IndexError(f"{self.path.name}: frame {t} is beyond the {self.shape[0]} frames declared")
        self._chunk[self._in_chunk] = frame  # numpy's assignment rules, as for a memory-mapped array
        self._in_chunk += 1
        self._next += 1
        if self._in_chunk == len(self._chunk):
            self._flush_chunk()

    def close(self) -> str:
        """Write the last chunk and the index, close; returns the file's sha256 hex digest."""
        if self._next != self.shape[0]:
            raise ValueError(f"{self.path.name}: {self._next} of {self.shape[0]} frames written")
        self._flush_chunk()
        offsets = [*self._offsets, self._pos]
        self._write(np.asarray(offsets, "<u8").tobytes() + len(self._offsets).to_bytes(8, "little") + _FKZ_INDEX)
        self._f.close()
        return self._hash.hexdigest()

    def discard(self) -> None:
        self._f.close()


class ChunkedArray:
    """A read-only, lazily decompressed ``(T, ...)`` array stored as ``.fkz`` (:class:`ChunkedFrameFile`).

    Indexing on the first axis decompresses only the chunks it touches (the last one is kept), so stages
    that read frame by frame pay one decompression per chunk; ``np.asarray(a)`` decompresses everything.
    Supports ``a[t]``, ``a[t, ...]``, slices, integer arrays and boolean masks on the first axis, ``len``,
    ``shape``, ``dtype``, ``ndim``. Frames are read-only views, like a read-only memory map.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        with open(self.path, "rb") as f:
            head = f.read(8)
            if len(head) < 8 or head[:4] != _FKZ_MAGIC:
                raise CacheError(f"{self.path}: not a flowkit chunked array (bad magic); delete the cache entry")
            try:
                header = json.loads(f.read(int.from_bytes(head[4:8], "little")))
            except (ValueError, UnicodeDecodeError):
                raise CacheError(f"{self.path}: unreadable chunked-array header; delete the cache entry") from None
            f.seek(-12, os.SEEK_END)
            tail = f.read(12)
            if tail[8:] != _FKZ_INDEX:
                raise CacheError(f"{self.path}: truncated chunked array (no index); delete the cache entry")
            n = int.from_bytes(tail[:8], "little")
            f.seek(-12 - 8 * (n + 1), os.SEEK_END)
            self._offsets = np.frombuffer(f.read(8 * (n + 1)), "<u8").astype(np.int64)
        self.dtype = np.dtype(np.lib.format.descr_to_dtype(header["dtype"]))
        self.shape = tuple(int(v) for v in header["shape"])
        self._chunk_frames = int(header["chunk_frames"])
        self._cached: tuple[int, np.ndarray] | None = None

    ndim = property(lambda self: len(self.shape))
    size = property(lambda self: int(np.prod(self.shape)))
    nbytes = property(lambda self: self.size * self.dtype.itemsize)

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"ChunkedArray({self.path.name}, shape={self.shape}, dtype={self.dtype})"

    def _chunk(self, c: int) -> np.ndarray:
        if self._cached is not None and self._cached[0] == c:
            return self._cached[1]
        import zstandard

        with open(self.path, "rb") as f:
            f.seek(int(self._offsets[c]))
            raw = f.read(int(self._offsets[c + 1] - self._offsets[c]))
        frames = min(self._chunk_frames, self.shape[0] - c * self._chunk_frames)
        data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=frames * self.nbytes // max(self.shape[0], 1))
        arr = np.frombuffer(data, self.dtype).reshape(frames, *self.shape[1:])
        self._cached = (c, arr)
        return arr

    def _frame(self, t: int) -> np.ndarray:
        return self._chunk(t // self._chunk_frames)[t % self._chunk_frames]

    def _frames(self, ts: np.ndarray) -> np.ndarray:
        out = np.empty((len(ts), *self.shape[1:]), self.dtype)
        for i, t in enumerate(ts):
            out[i] = self._frame(int(t))
        out.flags.writeable = False
        return out

    def __getitem__(self, key: Any) -> Any:
        key = key if isinstance(key, tuple) else (key,)
        if not key or key[0] is Ellipsis:
            return np.asarray(self)[key]
        first, rest = key[0], key[1:]
        n = self.shape[0]
        if isinstance(first, (int, np.integer)):
            t = int(first) + (n if int(first) < 0 else 0)
            if not 0 <= t < n:
                raise IndexError(f"index {int(first)} is out of bounds for axis 0 with size {n}")
            frame = self._frame(t)
            return frame[rest] if rest else frame
        if isinstance(first, slice):
            return self._frames(np.arange(n)[first])[(slice(None), *rest)]
        idx = np.asarray(first)
        if idx.dtype == bool:
            return self._frames(np.flatnonzero(idx))[(slice(None), *rest)]
        idx = np.where(idx < 0, idx + n, idx)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"index out of bounds for axis 0 with size {n}")
        uniq, inv = np.unique(idx, return_inverse=True)
        return self._frames(uniq)[(inv.reshape(idx.shape), *rest)]

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        out = self._frames(np.arange(self.shape[0])) if self.shape[0] else np.empty(self.shape, self.dtype)
        return out if dtype is None else out.astype(dtype)


def load_array(path: Path | str, *, lazy: bool = True) -> np.ndarray | ChunkedArray:
    """A cached array by file (``x.npy`` or ``x.fkz``) or by stem (``.../disparity/disparity_px``).

    ``.npy`` is memory-mapped read-only when ``lazy``; ``.fkz`` is a :class:`ChunkedArray` when ``lazy``,
    else both are loaded into memory.
    """
    path = Path(path)
    if path.suffix not in (".npy", ".fkz"):
        fkz, npy = path.with_name(path.name + ".fkz"), path.with_name(path.name + ".npy")
        path = fkz if fkz.exists() else npy
    if path.suffix == ".fkz":
        arr = ChunkedArray(path)
        return arr if lazy else np.asarray(arr)
    return np.load(path, mmap_mode="r" if lazy else None, allow_pickle=False)


class EntryWriter:
    """Writes one stage entry into a temporary folder and commits it atomically.

    Use :meth:`open_frames` for per-frame arrays (``(T, ...)``, written frame by frame) and :meth:`put` for
    whole arrays, then :meth:`commit`. Anything not committed is removed by :meth:`abort` or by the next
    run's :meth:`StageCache.clean_stale`.
    """

    def __init__(self, final: Path):
        self.final = final
        self.tmp = final.parent / f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.tmp.mkdir(parents=True, exist_ok=False)
        self._arrays: dict[str, np.ndarray | FrameFile | ChunkedFrameFile] = {}

    def open_frames(self, name: str, num_frames: int, frame_shape: tuple[int, ...],
                    dtype: np.dtype) -> FrameFile | ChunkedFrameFile:
        """A ``(num_frames, *frame_shape)`` array written frame by frame in order: ``name.fkz`` (compressed
        chunks) for image-sized frames (:data:`COMPRESS_MIN_FRAME_ELEMENTS`), ``name.npy`` otherwise.

        ``writer.open_frames(...)[t] = frame`` for ``t = 0, 1, ...``; see :class:`FrameFile`.
        """
        if name in self._arrays:
            raise ValueError(f"array {name!r} written twice")
        frame_shape = tuple(int(v) for v in frame_shape)
        if int(np.prod(frame_shape)) >= COMPRESS_MIN_FRAME_ELEMENTS:
            arr = ChunkedFrameFile(self.tmp / f"{name}.fkz", num_frames, frame_shape, np.dtype(dtype))
        else:
            arr = FrameFile(self.tmp / f"{name}.npy", num_frames, frame_shape, np.dtype(dtype))
        self._arrays[name] = arr
        return arr

    def put(self, name: str, array: np.ndarray) -> None:
        """Write a whole array as ``name.npy``."""
        if name in self._arrays:
            raise ValueError(f"array {name!r} written twice")
        array = np.ascontiguousarray(array)
        if array.dtype == object:
            raise TypeError(f"array {name!r} has dtype object; stages must return numeric arrays")
        with open(self.tmp / f"{name}.npy", "wb") as f:
            np.lib.format.write_array(f, array, allow_pickle=False)
        self._arrays[name] = array

    def commit(self, manifest: dict[str, Any]) -> CacheEntry:
        """Flush arrays, write the manifest last, and rename the folder into place."""
        files = {}
        for name, arr in self._arrays.items():
            streamed = isinstance(arr, (FrameFile, ChunkedFrameFile))
            path = arr.path if streamed else self.tmp / f"{name}.npy"
            digest = arr.close() if streamed else None
            _fsync_file(path)
            files[name] = {
                "file": path.name,
                "dtype": str(arr.dtype),
                "shape": list(arr.shape),
                "bytes": path.stat().st_size,
                "sha256": digest or file_sha256(path),
            }
        self._arrays.clear()
        manifest = {"format": MANIFEST_FORMAT, "version": 1, **manifest, "arrays": files}
        mpath = self.tmp / MANIFEST
        mpath.write_text(json.dumps(manifest, sort_keys=True, indent=1, default=_json_default) + "\n")
        _fsync_file(mpath)
        fsync_dir(self.tmp)
        old = None
        if self.final.exists():
            old = self.final.parent / f".{self.final.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(self.final, old)
        os.rename(self.tmp, self.final)
        fsync_dir(self.final.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return CacheEntry(self.final, manifest)

    def abort(self) -> None:
        """Remove the temporary folder."""
        for arr in self._arrays.values():
            if isinstance(arr, (FrameFile, ChunkedFrameFile)):
                arr.discard()
        self._arrays.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)


class StageCache:
    """The cache of one extraction output: ``root/episodes/<episode>/<stage>/``."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def entry_dir(self, episode: str, stage: str) -> Path:
        return self.root / "episodes" / episode / stage

    def writer(self, episode: str, stage: str) -> EntryWriter:
        return EntryWriter(self.entry_dir(episode, stage))

    def lookup(self, episode: str, stage: str, key: str | None = None, *, verify: str = "full") -> tuple[CacheEntry | None, str | None]:
        """The valid entry of ``stage`` for ``episode`` (with ``key`` when given), or None and why not.

        ``verify``: ``"full"`` checks every file's sha256, ``"size"`` only sizes and the manifest.
        A reason is returned for entries that exist but are corrupt or partial (the runner warns).
        """
        d = self.entry_dir(episode, stage)
        mpath = d / MANIFEST
        if not d.exists():
            return None, None
        if not mpath.exists():
            return None, f"cache entry {d} has no manifest (partial write); recomputing"
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            return None, f"cache entry {d} has an unreadable manifest ({exc}); recomputing"
        if manifest.get("format") != MANIFEST_FORMAT:
            return None, f"cache entry {d} has an unknown manifest format; recomputing"
        if key is not None and manifest.get("key") != key:
            return None, None  # stale: config or inputs changed; not a corruption
        for name, info in manifest.get("arrays", {}).items():
            p = d / info["file"]
            if not p.exists() or p.stat().st_size != info["bytes"]:
                return None, f"cache entry {d}: {info['file']} is missing or truncated; recomputing"
            if verify == "full" and file_sha256(p) != info["sha256"]:
                return None, f"cache entry {d}: {info['file']} is corrupt (sha256 mismatch); recomputing"
        return CacheEntry(d, manifest), None

    def episode_bytes(self, episode: str) -> int:
        """Bytes the cache holds for ``episode`` (every stage entry's files)."""
        d = self.root / "episodes" / episode
        return sum(p.stat().st_size for p in d.rglob("*") if p.is_file()) if d.exists() else 0

    def clean_stale(self, episode: str) -> None:
        """Remove temporary and superseded folders left by killed runs (call with the lock held)."""
        d = self.root / "episodes" / episode
        if not d.exists():
            return
        for p in d.iterdir():
            if p.name.startswith(".") and (".tmp-" in p.name or ".old-" in p.name):
                shutil.rmtree(p, ignore_errors=True)


class RunLock:
    """An exclusive, non-blocking ``flock`` on a lock file; released when the process dies."""

    def __init__(self, path: Path, what: str):
        self.path = Path(path)
        self.what = what
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
            finally:
                os.close(fd)
            raise LockError(
                f"{self.what} is in use by another flowkit process (pid {holder}, lock {self.path}); "
                "wait for it to finish, or use another --out/--cache"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

"""On-disk cache of stage outputs: layout, keys, atomic writes, verification and locking.

Layout (documented in docs/cache.md and schemas/cache_manifest.schema.json)::

    CACHE/
      .lock                          # held by the running `flowkit extract`
      run.json                       # the resolved pipeline of the last run
      episodes/<episode>/<stage>/    # one entry per stage and episode
          manifest.json              # written last: key, config, inputs' keys, array files and sha256
          <array>.npy                # one file per output array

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

from flowkit.errors import LockError

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "flowkit.stage_manifest"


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
    """sha256 hex digest of a file, read in 4 MiB chunks."""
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
        """One output array, memory-mapped read-only by default."""
        return np.load(self.path / f"{name}.npy", mmap_mode="r" if mmap else None, allow_pickle=False)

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
        self._arrays: dict[str, np.ndarray | FrameFile] = {}

    def open_frames(self, name: str, num_frames: int, frame_shape: tuple[int, ...], dtype: np.dtype) -> FrameFile:
        """A ``(num_frames, *frame_shape)`` array stored as ``name.npy``, written frame by frame in order.

        ``writer.open_frames(...)[t] = frame`` for ``t = 0, 1, ...``; see :class:`FrameFile`.
        """
        if name in self._arrays:
            raise ValueError(f"array {name!r} written twice")
        arr = FrameFile(self.tmp / f"{name}.npy", num_frames, tuple(frame_shape), np.dtype(dtype))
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
            path = self.tmp / f"{name}.npy"
            digest = arr.close() if isinstance(arr, FrameFile) else None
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
            if isinstance(arr, FrameFile):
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

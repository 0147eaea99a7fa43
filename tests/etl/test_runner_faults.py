"""Faults around the extraction runner: a killed parent's workers, one bad episode among good ones."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, already dead but not reaped by its new parent, counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state not in ("Z", "X")


def _wait_for(cond, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.1)
    return cond()


@pytest.mark.skipif(sys.platform == "win32", reason="kill -9 semantics")
def test_workers_die_with_a_killed_parent(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    parent = subprocess.Popen([sys.executable, "-m", "tests.etl.pool_child", str(tmp_path)], cwd=REPO, env=env)
    try:
        assert _wait_for(lambda: len(list(tmp_path.glob("worker-*.pid"))) == 2 and (tmp_path / "manager.pid").exists(),
                         60), "the pool never started two computing workers"
        children = [int(p.read_text()) for p in tmp_path.glob("*.pid")]
        assert len(children) == 3 and all(_alive(pid) for pid in children)
        parent.send_signal(signal.SIGKILL)  # kill -9: no atexit, no executor shutdown
        parent.wait(10)
        assert _wait_for(lambda: not any(_alive(pid) for pid in children), 5.0), (
            f"workers/manager still running 5 s after their parent was killed: "
            f"{[pid for pid in children if _alive(pid)]}")
    finally:
        parent.kill()
        for p in tmp_path.glob("*.pid"):
            try:
                os.kill(int(p.read_text()), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass


def test_broken_and_empty_episode_folders_are_reported_and_the_rest_run(episodes: Path, tmp_path: Path) -> None:
    from flowkit.etl.runner import ExtractOptions, extract

    (episodes / "ep_c" / "left").mkdir(parents=True)  # empty left/ and right/: used to stop the whole folder
    (episodes / "ep_c" / "right").mkdir()
    (episodes / "ep_d").mkdir()  # an empty episode folder: used to be skipped without a word
    report = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "out", workers=1,
                                    until="rectify", threads=1))
    status = {e.episode: (e.ok, e.error) for e in report.episodes}
    assert list(status) == ["ep_a", "ep_b", "ep_c", "ep_d"]
    assert status["ep_a"] == (True, None) and status["ep_b"] == (True, None)
    assert not status["ep_c"][0] and "left/ and right/ hold no" in status["ep_c"][1]
    assert not status["ep_d"][0] and "empty episode folder" in status["ep_d"][1]
    assert not report.ok and [e.episode for e in report.failed] == ["ep_c", "ep_d"]


def test_os_errors_name_the_file_and_the_fix(tmp_path: Path) -> None:
    import errno

    from flowkit.etl.runner import os_error_message

    full = OSError(errno.ENOSPC, "No space left on device")  # np.save into a full disk gives no file name
    msg = os_error_message(full, tmp_path / "ds.flowkit-cache", "the stage cache")
    assert msg == (f"cannot write or read the stage cache {tmp_path / 'ds.flowkit-cache'}: No space left on device; "
                   "free disk space there, or put the stage cache on another disk (--cache FOLDER)")
    ro = OSError(errno.EROFS, "Read-only file system", str(tmp_path / "ds" / "meta" / "info.json"))
    assert os_error_message(ro, tmp_path / "ds", "the dataset") == (
        f"cannot write or read {tmp_path / 'ds' / 'meta' / 'info.json'}: Read-only file system; the file system is "
        "read-only: put the dataset somewhere writable (--out FOLDER)")
    gone = OSError(errno.EIO, "Input/output error", str(tmp_path / "ep" / "left.mp4"))
    assert os_error_message(gone, tmp_path / "cache", "the recording") == (
        f"cannot write or read {tmp_path / 'ep' / 'left.mp4'}: Input/output error; check the path, its permissions "
        "and the free disk space")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_cache_is_an_input_error(episodes: Path, tmp_path: Path) -> None:
    from flowkit.errors import InputError
    from flowkit.etl.runner import ExtractOptions, extract

    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(InputError, match=r"cannot write or read .*locked.*Permission denied; check its permissions"):
            extract(ExtractOptions(pipeline="stereo", input=episodes, out=locked / "ds", workers=1, until="rectify"))
    finally:
        locked.chmod(0o700)


def test_a_full_disk_in_a_stage_names_the_cache(episodes: Path, tmp_path: Path, monkeypatch) -> None:
    """A stage whose cache write hits ENOSPC fails that episode with the cache folder named, no traceback."""
    import errno

    from flowkit.etl import cache
    from flowkit.etl.runner import ExtractOptions, extract

    def full(self, name, array):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(cache.EntryWriter, "put", full)
    report = extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", workers=1, threads=1))
    errors = [e.error for e in report.episodes]
    assert not report.ok and all(e is not None and "No space left on device; free disk space there" in e
                                 and str(tmp_path / "ds.flowkit-cache") in e and "Traceback" not in e for e in errors), errors


def test_read_only_file_system_is_an_input_error_naming_the_file(episodes: Path, tmp_path: Path, monkeypatch) -> None:
    """The same as the test above where the tests run as root (which writes through chmod)."""
    import errno

    from flowkit.errors import InputError
    from flowkit.etl import runner

    def read_only(self):
        raise OSError(errno.EROFS, "Read-only file system", str(self.path))

    monkeypatch.setattr(runner.RunLock, "__enter__", read_only)
    with pytest.raises(InputError, match=r"ds.flowkit-cache/.lock: Read-only file system; the file system is read-only: "
                                         r"put the stage cache somewhere writable \(--cache FOLDER\)"):
        runner.extract(runner.ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", until="rectify"))


def _children(pid: int) -> list[int]:
    """Live processes whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] not in ("Z", "X"):
            out.append(int(stat.parent.name))
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_kill_9_of_flowkit_extract_leaves_no_worker(tmp_path: Path) -> None:
    """The reported case: `kill -9` of `flowkit extract --workers 2` left 2-4 workers computing for minutes."""
    from flowkit.testing.synthetic import SyntheticStereoSpec, write_frame_dir_episode

    spec = SyntheticStereoSpec(width=320, height=240, num_frames=60, fx_px=250.0)
    for i in range(3):
        write_frame_dir_episode(tmp_path / "in" / f"ep{i}", SyntheticStereoSpec(**{**spec.__dict__, "seed": i}))
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-c", "from flowkit.cli.main import app; app()", "extract", str(tmp_path / "in"),
           "--out", str(tmp_path / "ds"), "--pipeline", "stereo", "--workers", "2", "--threads", "1"]
    parent = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        # the manager and two workers, all computing (a worker writes its first cache entry once it runs)
        assert _wait_for(lambda: len(_children(parent.pid)) >= 3 and any((tmp_path / "ds.flowkit-cache" / "episodes").glob(
            "*/rectify*")), 60), "the extraction never started its workers"
        workers = _children(parent.pid)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        assert _wait_for(lambda: not any(_alive(pid) for pid in workers), 5.0), (
            f"still running 5 s after kill -9 of flowkit extract: {[pid for pid in workers if _alive(pid)]}")
    finally:
        parent.kill()
        for pid in workers:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


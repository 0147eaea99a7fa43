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

"""``flowkit extract --executor ray``: episodes as Ray tasks on a two-node cluster started in the test (a
head and a second node on this machine, one CPU each), byte-identical to the local executor; clear errors
for an unreachable ``--address``, a missing Ray and a task whose worker dies."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flowkit.errors import ConfigError, PluginUnavailableError
from flowkit.etl.runner import EpisodeResult, ExtractOptions, extract

from .conftest import tree_bytes

ray = pytest.importorskip("ray")

EPISODES = ("needle_pickup_dvrk_00000", "needle_pickup_dvrk_00001")


@pytest.fixture(scope="module")
def cluster():
    """A Ray head (1 CPU) and a second node (1 CPU) on this machine; every Ray process is stopped after
    the module, also when a test failed (``Cluster.shutdown`` ends the processes it started)."""
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        c.add_node(num_cpus=1)
        c.wait_for_nodes()
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> Path:
    """Two 160x120 needle_pickup recordings of 8 frames (the smallest the default pipeline's e2e tests use)."""
    from flowkit.sim.record import RecordConfig, record

    videos = tmp_path_factory.mktemp("ray") / "videos"
    record(RecordConfig(task="needle_pickup", robot="dvrk", episodes=2, out=videos, seed=0,
                        resolution=(160, 120), max_frames=8))
    return videos


class _Recorder:
    """A progress sink (the interface the CLI's rich bars implement) that keeps what it was told."""

    def __init__(self):
        self.updates: list[tuple[str, str, int, int]] = []
        self.done: list[str] = []

    def start(self, episodes, stages):
        pass

    def update(self, episode, stage, done, total):
        self.updates.append((episode, stage, done, total))

    def episode_done(self, result):
        self.done.append(result.episode)


def test_ray_executor_on_two_nodes_is_byte_identical_to_local(cluster, recordings, tmp_path):
    local = extract(ExtractOptions(input=recordings, out=tmp_path / "local", threads=1))
    assert local.ok, [e.error for e in local.episodes]
    progress = _Recorder()
    remote = extract(ExtractOptions(input=recordings, out=tmp_path / "ray", threads=1, executor="ray",
                                    ray_address=cluster.address), progress=progress)
    assert remote.ok, [e.error for e in remote.episodes]
    assert [e.episode for e in remote.episodes] == list(EPISODES)
    assert [e.path for e in remote.episodes] == [e.path for e in local.episodes]
    assert all(s.status == "computed" for e in remote.episodes for s in e.stages)
    # the dataset: every file, written in input order by the same writer
    assert remote.dataset is not None and remote.dataset.written == EPISODES
    a, b = tree_bytes(tmp_path / "local"), tree_bytes(tmp_path / "ray")
    assert sorted(a) == sorted(b) and any(k.endswith(".parquet") for k in a) and any(k.endswith(".mp4") for k in a)
    assert [k for k in a if a[k] != b[k]] == []
    # the stage cache the tasks wrote on the (here: local) shared filesystem
    ca, cb = tree_bytes(local.cache_dir), tree_bytes(remote.cache_dir)
    assert sorted(ca) == sorted(cb) and len([k for k in ca if k.endswith("manifest.json")]) >= 2 * 8
    assert [k for k in ca if ca[k] != cb[k]] == []
    # stage progress came back from the tasks, and each episode was reported once
    assert sorted(progress.done) == list(EPISODES)
    assert {(ep, st) for ep, st, _, _ in progress.updates} >= {(ep, "disparity") for ep in EPISODES}
    assert not ray.is_initialized()  # the run disconnected from the cluster it joined


def test_a_task_whose_worker_dies_is_that_episodes_failure(cluster):
    import os

    from flowkit.etl.executors import gather
    from flowkit.io.source import EpisodeSpec

    ray.init(address=cluster.address)
    try:
        @ray.remote(max_retries=0)
        def killed_worker():
            os._exit(1)

        @ray.remote
        def fine(spec):
            return EpisodeResult(episode=spec.name, path="elsewhere", ok=True)

        specs = [EpisodeSpec(name=n, path=Path(f"/rec/{n}"), kind="frame_dirs",
                             files=(Path(f"/rec/{n}/left/000000.png"),)) for n in ("ep1", "ep2")]
        progress = _Recorder()
        results = gather(ray, {killed_worker.remote(): specs[0], fine.remote(specs[1]): specs[1]}, specs, progress)
    finally:
        ray.shutdown()
    assert [r.episode for r in results] == ["ep1", "ep2"] and sorted(progress.done) == ["ep1", "ep2"]
    assert not results[0].ok and results[0].path == "/rec/ep1"
    assert "ray task failed" in results[0].error and "ray status" in results[0].error
    assert results[1].ok and results[1].path == "/rec/ep2"  # reported where the driver found it


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_address_is_a_clear_error(episodes, tmp_path):
    from flowkit.cli.main import app

    address = f"127.0.0.1:{_free_port()}"
    opts = ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", executor="ray", ray_address=address)
    with pytest.raises(ConfigError, match=rf"--address {address}.*ray start --head.*ray status"):
        extract(opts)
    assert not ray.is_initialized()
    r = CliRunner().invoke(app, ["extract", str(episodes), "--out", str(tmp_path / "ds"), "--pipeline", "stereo",
                                 "--executor", "ray", "--address", address])
    assert r.exit_code == 2, r.output
    assert address in r.output and "ray start --head" in r.output
    with pytest.raises(ConfigError, match="--executor must be one of local, ray"):
        ExtractOptions(input=episodes, out=tmp_path / "ds", executor="dask")
    with pytest.raises(ConfigError, match="--address 'auto' is for --executor ray"):
        ExtractOptions(input=episodes, out=tmp_path / "ds", ray_address="auto")


def test_missing_ray_is_a_clear_error(episodes, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    with pytest.raises(PluginUnavailableError, match=r"pip install 'ray\[default\]'.*--executor local"):
        extract(ExtractOptions(pipeline="stereo", input=episodes, out=tmp_path / "ds", executor="ray"))

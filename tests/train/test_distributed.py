"""DDP under ``torchrun``: two CPU processes on gloo against one process with the same global batch.

One ``torchrun --nproc_per_node 2`` launch runs this file as its worker (``python tests/train/test_distributed.py
DATASET OUT REPORT``): each rank trains three runs (an uninterrupted one, one stopped after ``STOP`` steps, and
its resume) and writes a JSON report (its losses and every file-system write it made under OUT, recorded by an
audit hook) outside OUT. The tests compare the reports with a single-process run made in the pytest process.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch.distributed
from conftest import tiny_train_config
from safetensors.torch import load_file

from flowkit.train import AugmentConfig, DataConfig, train

REPO = Path(__file__).resolve().parents[2]
WORLD = 2
GLOBAL_BATCH = 8  # one process: batch_size 8; two processes: batch_size 4 each
STEPS, STOP = 8, 4  # 48 training frames: 6 steps an epoch, so the runs cross an epoch boundary
# The tolerance is measured, not guessed. Two ranks and one process differ only in float summation order (DDP
# averages two half-batch gradients where one process sums the whole batch; the loss normalisation and the
# reported loss go through gloo's all-reduce): max |diff| over the 8 steps was 9.5e-7 here, 4 float32 ulps at a
# loss of ~3. 1e-4 leaves 100x for other CPUs / BLAS kernels and is still 100x below what real DDP bugs change,
# measured by patching the trainer: per-rank noise/augmentation streams move the curve by up to 1.4, each rank
# normalising Eq. 8 by its own weight (not the global batch's) by 0.0097 at step 1 and up to 0.36 later.
LOSS_ATOL = 1e-4


def _config(dataset: Path, out: Path, batch_size: int, **changes):
    """8 steps with validation and a checkpoint at steps 4 and 8; rotation and patch masking on."""
    return tiny_train_config(
        dataset, out, steps=STEPS, batch_size=batch_size, checkpoint_every=STOP, eval_every=STEPS, log_every=2,
        augment=AugmentConfig(rotation="z", mask_patches=True, num_patches=8, mask_prob=0.5),
        data=DataConfig(val_fraction=0.25, max_val_samples=4), eval_samples=1, eval_euler_steps=2, **changes,
    )


WRITE_EVENTS = frozenset({"os.mkdir", "os.rename", "os.remove", "os.rmdir", "shutil.rmtree", "os.truncate",
                          "os.symlink", "os.link", "os.chmod", "os.utime"})


def _record_writes(root: Path, events: list) -> None:
    """Append (event, path) for every write this process makes under ``root`` (open for writing, mkdir,
    rename/replace, remove, rmtree, ...). Writers in C/Rust (torch.save, safetensors) write into folders made
    by ``os.mkdir`` and are published by ``os.replace``, so they are seen through those."""
    root_s = str(root.resolve())

    def hook(event: str, args: tuple) -> None:
        if event == "open":
            path, mode, flags = args
            writing = (isinstance(mode, str) and any(c in mode for c in "wax+")) or (
                isinstance(flags, int) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT))
        elif event in WRITE_EVENTS:
            path, writing = args[0], True
        else:
            return
        if writing and isinstance(path, (str, os.PathLike)) and os.path.abspath(path).startswith(root_s):
            events.append([event, str(path)])

    sys.addaudithook(hook)


def _worker(dataset: Path, out: Path, report_dir: Path) -> None:
    """One rank of the torchrun launch: three runs, then ``report_dir/rank{RANK}.json``.

    The process group is made here, once: ``train`` uses a group its caller made and leaves it alone (gloo
    can hang re-creating the default group in one process, its store keys reused).
    """
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    writes: list = []
    _record_writes(out, writes)
    b = GLOBAL_BATCH // world
    torch.distributed.init_process_group("gloo")
    full = train(_config(dataset, out / "full", b))
    assert torch.distributed.is_initialized()  # train() did not destroy the caller's group
    part = train(_config(dataset, out / "part", b, stop_after_steps=STOP))
    rest = train(_config(dataset, out / "part", b, resume=True))
    torch.distributed.destroy_process_group()
    report = {"rank": rank, "world": world, "writes": writes, "full": full.losses, "part": part.losses,
              "rest": rest.losses, "part_step": part.step, "rest_first": rest.losses[0][0],
              "checkpoint": str(rest.checkpoint)}
    (report_dir / f"rank{rank}.json").write_text(json.dumps(report))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _weights(path: Path) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in load_file(str(path)).items()}


def _launch(synth_ds, tmp_path_factory, launcher: str):
    """A two-process launch with ``torchrun`` or ``accelerate launch``: (output folder, rank reports by rank)."""
    if not (torch.distributed.is_available() and torch.distributed.is_gloo_available()):
        pytest.skip("torch.distributed with the gloo backend is not available in this torch build")
    root = tmp_path_factory.mktemp(f"ddp-{launcher}")
    out, reports = root / "out", root / "reports"
    reports.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_PORT")}
    env.update(OMP_NUM_THREADS="1", CUDA_VISIBLE_DEVICES="", PYTHONPATH=str(REPO))
    args = [__file__, str(synth_ds), str(out), str(reports)]
    if launcher == "torchrun":
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(WORLD), "--master_addr",
               "127.0.0.1", "--master_port", str(_free_port()), *args]
    else:  # accelerate's multi-process launcher (torch.distributed.run inside); gloo on a CPU-only host
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", str(WORLD),
               "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
               "--main_process_port", str(_free_port()), *args]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)  # its own process group: a hung launch is killed whole
    try:
        log, _ = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        log, _ = proc.communicate()
        pytest.fail(f"{launcher} launch did not finish in 240 s:\n" + log[-4000:])
    assert proc.returncode == 0, log[-4000:]
    return out, {r["rank"]: r for r in (json.loads(p.read_text()) for p in sorted(reports.glob("rank*.json")))}


@pytest.fixture(scope="module")
def ddp(synth_ds, tmp_path_factory):
    """The torchrun launch: (output folder, rank reports by rank)."""
    return _launch(synth_ds, tmp_path_factory, "torchrun")


def test_accelerate_launch_gives_the_torchrun_run(ddp, synth_ds, tmp_path_factory):
    """``accelerate launch`` (issue 16 §3) runs the same train(cfg): the same global-batch losses as torchrun's
    ranks, and only its rank 0 writes."""
    pytest.importorskip("accelerate")
    _, torchrun_reports = ddp
    _, reports = _launch(synth_ds, tmp_path_factory, "accelerate")
    assert sorted(reports) == [0, 1] and all(r["world"] == WORLD for r in reports.values())
    ref = np.array([v for _, v in torchrun_reports[0]["full"]])
    for r in reports.values():
        assert np.abs(np.array([v for _, v in r["full"]]) - ref).max() < LOSS_ATOL
    assert reports[1]["writes"] == [] and reports[0]["writes"]


def test_two_processes_match_one_process_with_the_same_global_batch(ddp, synth_ds, tmp_path):
    out, reports = ddp
    assert sorted(reports) == [0, 1] and all(r["world"] == WORLD for r in reports.values())
    one = train(_config(synth_ds, tmp_path / "one", GLOBAL_BATCH))
    ref = np.array([v for _, v in one.losses])
    for r in reports.values():  # every rank reports the global batch's loss, not its shard's
        assert [s for s, _ in r["full"]] == list(range(1, STEPS + 1))
        two = np.array([v for _, v in r["full"]])
        diff = np.abs(two - ref).max()
        print(f"rank {r['rank']}: max |loss(2 processes) - loss(1 process)| = {diff:.3g}")
        assert diff < LOSS_ATOL, (two, ref)
    # not a vacuous bound: the losses move by far more than the tolerance from step to step
    assert np.abs(np.diff(ref)).max() > 100 * LOSS_ATOL
    w1, w2 = _weights(one.checkpoint / "model.safetensors"), _weights(out / "full/run/checkpoints/step_000008/model.safetensors")
    assert w1.keys() == w2.keys()
    weight_diff = max(float(np.abs(w1[k] - w2[k]).max()) for k in w1)
    print(f"max |weight(2 processes) - weight(1 process)| = {weight_diff:.3g}")
    assert weight_diff < 1e-4  # measured 1.2e-7; an Adam step moves a weight by up to lr = 1e-3


def test_only_rank_0_writes(ddp):
    out, reports = ddp
    assert reports[1]["writes"] == []
    written = {Path(p).relative_to(out).parts[:2] for _, p in reports[0]["writes"]}
    assert {("full", "run"), ("part", "run")} <= written  # the hook saw rank 0's writes, so it would see rank 1's
    run = out / "full/run"
    assert sorted(p.name for p in run.iterdir()) == ["checkpoints", "config.yaml", "metrics.csv", "normalization.json"]
    assert (run / "checkpoints/latest").read_text().strip() == "step_000008"
    metrics = (run / "metrics.csv").read_text().splitlines()
    assert len(metrics) == 1 + STEPS // 2  # one header, one row per log_every = 2 steps: one writer
    assert all(r["checkpoint"] == str(out / "part/run/checkpoints/step_000008") for r in reports.values())


def test_resume_under_ddp_continues_the_uninterrupted_run(ddp):
    out, reports = ddp
    for r in reports.values():
        assert r["part_step"] == STOP and r["rest_first"] == STOP + 1
        assert r["part"] + r["rest"] == r["full"]  # same data order, noise and optimizer state: equal losses
    for f in ("model.safetensors", "ema.safetensors"):
        a = _weights(out / "full/run/checkpoints/step_000008" / f)
        b = _weights(out / "part/run/checkpoints/step_000008" / f)
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


if __name__ == "__main__":  # a torchrun worker (see the module docstring)
    _worker(Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]))

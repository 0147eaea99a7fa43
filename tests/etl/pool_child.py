"""A parent process for the orphaned-worker test: starts the extraction's worker pool and its progress
manager, lets each worker write its pid into a folder and compute (sleep), and waits to be killed.

Usage: ``python -m tests.etl.pool_child PID_DIR``. Writes ``manager.pid`` and ``worker-<pid>.pid``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from pathlib import Path


def busy_worker(pid_dir: str) -> None:
    """Announce this worker's pid, then compute for far longer than the test waits."""
    path = Path(pid_dir) / f"worker-{os.getpid()}.pid"
    path.write_text(str(os.getpid()))
    time.sleep(120)


def main(pid_dir: str) -> None:
    from flowkit.etl.runner import _manager, worker_pool

    ctx = mp.get_context("spawn")
    manager = _manager(ctx)
    (Path(pid_dir) / "manager.pid").write_text(str(manager._process.pid))
    pool = worker_pool(2, 1, ctx)
    futures = [pool.submit(busy_worker, pid_dir) for _ in range(2)]
    for f in futures:
        f.result()  # never returns: the test kills this process first


if __name__ == "__main__":
    main(sys.argv[1])

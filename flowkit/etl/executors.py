"""Episode executors beyond this machine: ``flowkit extract --executor ray`` runs episodes as Ray tasks.

The runner (:mod:`flowkit.etl.runner`) still owns the run: it holds the cache lock, writes
``pipeline.resolved.json``, and hands every finished episode to the same dataset writer as the local
executor (:class:`~flowkit.etl.runner._OverlappedWriter`, in input order), so the dataset and the stage
cache are byte-identical to a local run. Only :func:`run_episode` moves: each episode is one Ray task
that reads the recording and writes its cache entries where the driver will read them back.

That is why the stage cache folder (``--cache``, default ``<out>.flowkit-cache``) and the recordings must
be on a filesystem every node mounts at the same path (NFS, a cluster filesystem): the paths are sent to
the workers as they are, made absolute on the driver, never copied. See ``docs/cache.md`` for a
multi-machine run. Ray is imported only here, and only when ``--executor ray`` is asked for.
"""

from __future__ import annotations

import dataclasses
import os
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

from flowkit.errors import ConfigError, PluginUnavailableError

EXECUTORS = ("local", "ray")
"""Values of ``ExtractOptions.executor`` / ``flowkit extract --executor``."""

POLL_S = 0.1
"""How long the driver waits for a finished task before draining the progress queue again."""

CONNECT_TIMEOUT_S = 5.0
"""How long to try a TCP connection to ``--address host:port`` before calling it unreachable."""

_FIX = ("start a cluster with `ray start --head` on the head node (and `ray start --address <head>:6379` on "
        "each worker), check it with `ray status`, then pass --address <head>:6379 (or --address auto on a node "
        "of the cluster); leave --address out to start a Ray instance on this machine")


def import_ray() -> Any:
    """The ``ray`` module, or a :class:`PluginUnavailableError` that says how to install it."""
    try:
        import ray
    except ModuleNotFoundError as exc:
        if exc.name != "ray":
            raise
        raise PluginUnavailableError(
            "--executor ray needs Ray, which is not installed in this environment; install it with "
            "`pip install 'ray[default]'` (on the driver and every node of the cluster), or use --executor local"
        ) from None
    return ray


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Raise :class:`ConfigError` naming ``address`` and the fix when its ``host:port`` refuses a TCP
    connection: ``ray.init`` would otherwise retry for about a minute before a vague error.
    ``auto`` and ``ray://`` client addresses are left to Ray."""
    if address == "auto" or "://" in address:
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"--address {address!r} is not host:port (e.g. 10.0.0.1:6379) or 'auto'; {_FIX}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise ConfigError(f"cannot connect to the Ray cluster at --address {address} "
                          f"({exc.strerror or exc}); {_FIX}") from None


def _connect(ray: Any, address: str | None) -> bool:
    """Connect this process to the cluster at ``address`` (None: start a local Ray instance). True when
    this call initialised Ray (and the caller must shut it down)."""
    if ray.is_initialized():
        return False
    if address is not None:
        check_reachable(address)
    try:
        if address is None:
            ray.init(include_dashboard=False, log_to_driver=True)
        else:
            ray.init(address=address, log_to_driver=True)
    except (ConnectionError, TimeoutError, RuntimeError) as exc:
        where = "an existing Ray cluster (--address auto)" if address == "auto" else f"--address {address}"
        raise ConfigError(f"cannot connect to {where}: {str(exc).splitlines()[0][:200].rstrip('.')}; {_FIX}") from None
    return True


def _ray_task(spec, raw: dict[str, Any], opts, threads: int, progress_queue) -> Any:
    """One episode on a Ray worker: the local executor's worker body (:func:`runner._run_in_worker`)."""
    from flowkit.etl.runner import _run_in_worker, _worker_init

    _worker_init(threads)
    return _run_in_worker(spec, raw, opts, progress_queue)


def _absolute(spec):
    """``spec`` with absolute paths: a Ray worker does not share the driver's working directory."""
    return dataclasses.replace(spec, path=Path(os.path.abspath(spec.path)),
                               files=tuple(Path(os.path.abspath(f)) for f in spec.files))


def extract_ray(specs, pipeline, opts, progress: Any = None,
                on_result: Callable[[Any], None] | None = None) -> list[Any]:
    """Run :func:`flowkit.etl.runner.run_episode` for every spec as a Ray task; results in input order.

    ``opts.ray_address``: ``"auto"`` (the cluster this node belongs to), ``"host:port"`` (its head), or
    None (start a Ray instance on this machine for this run). Each task asks for ``opts.threads`` CPUs
    (default 1) and uses that many OpenCV/OpenMP threads. Stage progress comes back through a
    ``ray.util.queue.Queue``; ``progress.episode_done`` and ``on_result`` (the dataset writer) are called
    in this process as each episode finishes. A task whose worker or node died (after Ray's retries of
    system failures) is that episode's failure, as a killed worker process is for the local executor.
    """
    from flowkit.etl.runner import _pipeline_raw

    ray = import_ray()
    started = _connect(ray, opts.ray_address)
    try:
        from ray.util.queue import Queue

        threads = opts.threads or 1
        remote_opts = dataclasses.replace(
            opts, input=Path(os.path.abspath(opts.input)), cache=Path(os.path.abspath(opts.cache_dir)),
            calibration=Path(os.path.abspath(opts.calibration)) if opts.calibration is not None else None)
        raw = {"raw": _pipeline_raw(pipeline), "source": pipeline.source}
        queue = Queue(actor_options={"num_cpus": 0})
        task = ray.remote(_ray_task).options(num_cpus=threads, scheduling_strategy="SPREAD")
        refs = {task.remote(_absolute(s), raw, remote_opts, threads, queue): s for s in specs}
        try:
            return gather(ray, refs, specs, progress, on_result, queue)
        except BaseException:  # e.g. Ctrl-C: stop this run's tasks, also on a cluster that outlives it
            for ref in refs:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()


def gather(ray: Any, refs: dict[Any, Any], specs, progress: Any = None,
           on_result: Callable[[Any], None] | None = None, queue: Any = None) -> list[Any]:
    """Wait for the task ``refs`` (object ref -> episode spec), forwarding stage progress from ``queue``,
    and return one :class:`~flowkit.etl.runner.EpisodeResult` per spec in input order; a task that
    raised or died becomes a failed result naming the reason."""
    from ray.util.queue import Empty

    from flowkit.etl.runner import EpisodeResult

    def drain() -> None:
        if queue is None:
            return
        while not queue.empty():
            try:
                ep, st, d, n = queue.get_nowait()
            except Empty:
                return
            if progress is not None:
                progress.update(ep, st, d, n)

    results: list[EpisodeResult] = []
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1, timeout=POLL_S)
        drain()
        for ref in done:
            spec = refs[ref]
            try:
                res = ray.get(ref)
                res.path = str(spec.path)  # as the local executor reports it (the task saw it made absolute)
            except ray.exceptions.RayError as exc:  # the worker or its node died, or the task could not run
                res = EpisodeResult(episode=spec.name, path=str(spec.path), ok=False,
                                    error=f"ray task failed: {_reason(exc)} (a worker or node was lost, or ran "
                                          "out of memory: check `ray status`)")
            results.append(res)
            if progress is not None:
                progress.episode_done(res)
            if on_result is not None:
                on_result(res)
    drain()
    order = {s.name: i for i, s in enumerate(specs)}
    results.sort(key=lambda r: order[r.episode])
    return results


def _reason(exc: BaseException) -> str:
    """The last line of a Ray error (its cause, e.g. ``WorkerCrashedError: ...``), without terminal colours."""
    import re

    lines = [ln.strip() for ln in re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[-1][:300] if lines else ''}"

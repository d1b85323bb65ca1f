"""Where the runs of ``sldmpc compare`` and ``sldmpc sweep`` execute: a local process pool or a Ray cluster.

A backend maps a picklable, top-level function over tasks and yields ``(index, result)`` as each run finishes
(so callers write partial results as they arrive); the order of the results never depends on the backend, and
every run is seeded by its task, so the same tasks give the same results on either backend.

* :class:`LocalBackend` (default): ``workers`` spawned processes (1: in this process, serially). A worker
  process that dies (killed, out of memory) breaks the pool; the runs that had not finished are resubmitted to
  a fresh pool, up to ``retries`` times.
* :class:`RayBackend` (``--backend ray``; the ``cluster`` extra, ``pip install -e ".[cluster]"``): joins the
  cluster at ``address`` (``ray://host:10001`` or ``auto``), or starts a local instance with ``num_cpus``.
  Each run is one Ray task with one CPU; Ray re-executes a task whose worker died (``max_retries``).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterator, Sequence

from formation_env import report

__all__ = ["BACKENDS", "LocalBackend", "RayBackend", "make_backend"]

BACKENDS = ("local", "ray")
SINGLE_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _single_thread() -> None:
    os.environ.update({v: "1" for v in SINGLE_THREAD_VARS})
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:  # PPO is optional
        pass


def _pool_worker() -> None:
    """Initializer of a local pool worker: single-threaded, and deaf to Ctrl-C, which the terminal sends to the
    whole process group: the parent stops the workers itself, so a worker prints no traceback of its own."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _single_thread()


class LocalBackend:
    """A local process pool (see the module docstring)."""

    name = "local"

    def __init__(self, workers: int = 1, retries: int = 2) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        self.workers, self.retries = workers, retries
        self.resubmitted = 0

    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        if self.workers == 1:
            for i, t in enumerate(tasks):
                report.check_interrupt()
                yield i, fn(t)
            return
        todo = list(range(len(tasks)))
        saved = {v: os.environ.get(v) for v in SINGLE_THREAD_VARS}
        os.environ.update({v: "1" for v in SINGLE_THREAD_VARS})   # inherited by the spawned workers
        try:
            for attempt in range(self.retries + 1):
                ctx = multiprocessing.get_context("spawn")  # fork after torch/OpenMP initialisation can deadlock
                done: set[int] = set()
                pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_pool_worker)
                try:
                    futures = {pool.submit(fn, tasks[i]): i for i in todo}
                    for fut in as_completed(futures):
                        report.check_interrupt()
                        i = futures[fut]
                        res = fut.result()
                        done.add(i)
                        yield i, res
                    pool.shutdown()
                    return
                except BrokenProcessPool:
                    _stop(pool)
                    if attempt == self.retries:
                        raise
                    todo = [i for i in todo if i not in done]
                    self.resubmitted += len(todo)
                except BaseException:
                    # Ctrl-C, a failed run, or the caller stopped iterating: end the workers now rather than
                    # wait for every queued run (what leaving the pool's `with` block would do)
                    _stop(pool)
                    raise
        finally:
            for v, val in saved.items():
                if val is None:
                    os.environ.pop(v, None)
                else:
                    os.environ[v] = val

    def describe(self) -> str:
        return "serial, in-process" if self.workers == 1 else f"local process pool, {self.workers} workers"


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued runs of ``pool`` and terminate its worker processes."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=5)


class RayBackend:
    """Runs on Ray (see the module docstring)."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, max_retries: int = 3) -> None:
        try:
            import ray
        except ImportError:
            raise ValueError("--backend ray needs Ray: pip install -e \".[cluster]\" (ray[default], pinned)") from None
        self._ray = ray
        self.address, self.max_retries = address, max_retries
        if not ray.is_initialized():
            env = {"env_vars": {v: "1" for v in SINGLE_THREAD_VARS}}
            if address:
                ray.init(address=address, runtime_env=env, log_to_driver=False)
            else:
                ray.init(num_cpus=num_cpus, runtime_env=env, include_dashboard=False, log_to_driver=False)
        self._remote = {}

    def map(self, fn: Callable[[Any], Any], tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        ray = self._ray
        remote = self._remote.get(fn)
        if remote is None:
            remote = self._remote[fn] = ray.remote(num_cpus=1, max_retries=self.max_retries)(_call).options()
        refs = {remote.remote(fn, t): i for i, t in enumerate(tasks)}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            report.check_interrupt()
            for r in ready:
                yield refs[r], ray.get(r)

    def describe(self) -> str:
        res = self._ray.cluster_resources()
        return f"Ray ({self.address or 'local instance'}, {int(res.get('CPU', 0))} CPUs)"


def _call(fn, task):
    _single_thread()
    return fn(task)


def make_backend(name: str = "local", *, workers: int = 1, address: str | None = None):
    """The backend called ``name`` ("local" or "ray"); ``workers`` is the local pool size or the CPUs of a
    local Ray instance (ignored when joining a cluster at ``address``)."""
    if name == "local":
        if address:
            raise ValueError("--address needs --backend ray")
        return LocalBackend(workers)
    if name == "ray":
        return RayBackend(address, num_cpus=workers)
    raise ValueError(f"unknown backend {name!r}; backends are {', '.join(BACKENDS)}")

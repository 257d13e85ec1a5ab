"""Scale-out of batch evaluations: in-process, a local process pool (default) or Dask.

Monte Carlo, the (epsilon, c0) grid and the Pareto re-evaluation all reduce to one job:
exact step metrics of many (gain row K, plant parameters p) pairs. That job is cut into
:class:`MetricsTask` chunks of a fixed size (so the split, and therefore every number, does
not depend on the number of workers), each chunk is evaluated by :func:`run_metrics_task`
and the results are put back in order.

CasADi functions cannot be pickled, so a task carries only picklable data (numpy arrays and
the frozen :class:`~tuner.sim.closed_loop.SimulationSpec`); each worker process builds, and
compiles once, the closed loop it needs from the spec (cached per process).

Executors:

* :class:`SerialExecutor`: in this process;
* :class:`LocalPoolExecutor`: a ``concurrent.futures`` process pool (``spawn`` start
  method, safe with threaded libraries), one worker per core by default;
* :class:`DaskExecutor`: a Dask ``distributed`` cluster (``--scheduler ADDRESS``); Dask is
  optional and imported only here. Workers need cltune installed.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.errors import ConfigError, SolverError
from plant.validation import whole
from tuner.progress import counting, shows_bars
from tuner.sim.closed_loop import SimulationSpec, batch_backend, simulate_metrics
from tuner.sim.metrics import METRIC_NAMES

__all__ = [
    "DEFAULT_TASK_SIZE",
    "DaskExecutor",
    "Executor",
    "LocalPoolExecutor",
    "MetricsTask",
    "SerialExecutor",
    "default_workers",
    "evaluate_metrics",
    "make_executor",
    "process_pool",
    "run_metrics_task",
    "stop_workers",
    "stream_chunks",
]

DEFAULT_TASK_SIZE = 500
"""Scenarios per task: large enough that the per-task overhead (pickling, scheduling) is
small against ~0.4 ms per 4 s scenario, small enough that 10,000 scenarios keep 2 workers
busy to the end."""

Progress = Callable[[str], None]
_BUILD_LOCK = threading.Lock()  # CasADi function construction is not thread-safe


@dataclass(frozen=True)
class MetricsTask:
    """A picklable chunk of work: exact metrics of rows (K[i], P[i]) under ``spec``.

    Attributes
    ----------
    K : ndarray, (n, 4)
        Gain rows [V/rad, V/rad, V s/rad, V s/rad].
    P : ndarray, (n, 11)
        Plant parameter vectors, SI.
    spec : SimulationSpec
    jit : bool
        Use the compiled closed loop where a C compiler works.
    """

    K: np.ndarray
    P: np.ndarray
    spec: SimulationSpec
    jit: bool = True


def run_metrics_task(task: MetricsTask) -> np.ndarray:
    """Evaluate one task (in any process): metrics array (n, len(METRIC_NAMES))."""
    with _BUILD_LOCK:
        backend = batch_backend(task.spec, task.jit)
    if backend == "compiled C":  # ctypes calls with private work arrays: thread-safe
        return simulate_metrics(task.K, task.P, task.spec, jit=True)
    with _BUILD_LOCK:  # CasADi's virtual machine: one thread at a time
        return simulate_metrics(task.K, task.P, task.spec, jit=False)


def default_workers() -> int:
    """Worker processes by default: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class Executor:
    """Runs a picklable function over picklable items, results in the items' order."""

    name = "executor"
    workers = 1

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[Any], progress: Progress | None = None
    ) -> list[Any]:
        """``[fn(x) for x in items]``, possibly elsewhere; ``progress`` after each result."""
        raise NotImplementedError

    def imap(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        """``fn(x) for x in items`` as a stream in the items' order, with at most
        :meth:`window` items submitted (:meth:`_submit`) and not yet consumed (memory
        bounded whatever the number of items)."""
        pending: collections.deque[Any] = collections.deque()
        for item in items:
            pending.append(self._submit(fn, item))
            if len(pending) >= self.window():
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()

    def _submit(self, fn: Callable[[Any], Any], item: Any) -> Any:
        """Start ``fn(item)`` elsewhere; a future (``.result()``) of it."""
        raise NotImplementedError

    def window(self) -> int:
        """Items in flight at most in :meth:`imap`: two per worker (one running, one queued)."""
        return 2 * max(1, self.workers)

    def close(self) -> None:
        """Release workers or connections (idempotent)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> str:
        """One line for reports: kind and number of workers."""
        return f"{self.name} ({self.workers} worker{'s' if self.workers != 1 else ''})"


def _report(progress: Progress | None, k: int, n: int) -> None:
    if progress is not None:
        progress(f"  {k}/{n} tasks done")


class SerialExecutor(Executor):
    """Everything in this process, one item after the other."""

    name = "in-process"
    workers = 1

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[Any], progress: Progress | None = None
    ) -> list[Any]:
        out = []
        for k, item in enumerate(items, 1):
            out.append(fn(item))
            _report(progress, k, len(items))
        return out

    def imap(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        return (fn(item) for item in items)


def _warm_worker() -> None:
    """Pool initializer: import the simulation stack before the first task arrives."""
    import tuner.sim.closed_loop  # noqa: F401


def stop_workers(pool: ProcessPoolExecutor) -> None:
    """Shut ``pool`` down at once: pending work cancelled, running workers terminated (after
    Ctrl-C or a stop signal the command must end within 100 ms, not when the current tasks
    are done). Python before 3.14 has no public call for it, hence ``_processes``."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.kill()  # a forked worker inherits the handler that SIGTERM would raise


@contextlib.contextmanager
def process_pool(**kwargs: Any) -> Iterator[ProcessPoolExecutor]:
    """``with ProcessPoolExecutor(**kwargs) as pool``, but an interruption (Ctrl-C, a stop
    signal: a BaseException that is not an Exception) stops the workers at once
    (:func:`stop_workers`) instead of waiting for their tasks."""
    pool = ProcessPoolExecutor(**kwargs)
    try:
        yield pool
    except BaseException as exc:
        if isinstance(exc, Exception):
            pool.shutdown(wait=True, cancel_futures=True)
        else:
            stop_workers(pool)
        raise
    pool.shutdown(wait=True)


_BROKEN_POOL = (
    "local process pool: a worker process died (out of memory, or a script that starts "
    "cltune work at import time: guard it with if __name__ == '__main__':); retry with "
    "workers = 1"
)


class LocalPoolExecutor(Executor):
    """A local process pool (``spawn``), started on first use and reused until closed."""

    name = "local process pool"

    def __init__(self, workers: int | None = None) -> None:
        workers = default_workers() if workers is None else workers
        self.workers = whole("workers", workers, lo=1)
        self._pool: ProcessPoolExecutor | None = None

    def _ensure(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_warm_worker,
            )
        return self._pool

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[Any], progress: Progress | None = None
    ) -> list[Any]:
        if len(items) <= 1:  # starting processes would cost more than the work
            return SerialExecutor().map(fn, items, progress)
        out = []
        with self._guarded():
            futures = [self._ensure().submit(fn, item) for item in items]
            for k, fut in enumerate(futures, 1):
                out.append(fut.result())
                _report(progress, k, len(items))
        return out

    def imap(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        if len(items) <= 1:
            yield from SerialExecutor().imap(fn, items)
            return
        with self._guarded():
            yield from super().imap(fn, items)

    @contextlib.contextmanager
    def _guarded(self) -> Iterator[None]:
        """Ctrl-C or a stop signal stops the workers at once (:func:`stop_workers`, no waiting
        for their tasks); a dead worker becomes one clear SolverError."""
        try:
            yield
        except KeyboardInterrupt:  # Ctrl-C or a stop signal: do not wait for the workers
            if self._pool is not None:
                stop_workers(self._pool)
                self._pool = None
            raise
        except BrokenProcessPool:
            self.close()
            raise SolverError(_BROKEN_POOL) from None

    def _submit(self, fn: Callable[[Any], Any], item: Any) -> Any:
        return self._ensure().submit(fn, item)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor(Executor):
    """A Dask ``distributed`` cluster, by scheduler address or an existing client.

    Only the client is closed on :meth:`close`; the cluster belongs to whoever started it.
    """

    name = "dask"

    def __init__(
        self, address: str | None = None, *, client: Any = None, timeout: float = 10.0
    ) -> None:
        if client is None:
            try:
                from distributed import Client
            except ImportError:
                raise ConfigError(
                    "scheduler: needs Dask's distributed scheduler, which is not "
                    "installed; pip install 'dask[distributed]' (or run without a scheduler)"
                ) from None
            if not isinstance(address, str) or not address.strip():
                raise ConfigError(f"scheduler: expected an address, got {address!r}")
            try:
                client = Client(address, timeout=timeout)
            except (OSError, TimeoutError) as exc:
                raise ConfigError(
                    f"scheduler: cannot connect to {address!r} ({exc}); is a dask "
                    "scheduler running there?"
                ) from None
            self._owns_client = True
        else:
            self._owns_client = False
        self.client = client
        info = client.scheduler_info()
        self.workers = max(1, sum(int(w.get("nthreads", 1)) for w in info["workers"].values()))
        self.address = address or str(client.scheduler.address)

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[Any], progress: Progress | None = None
    ) -> list[Any]:
        futures = self.client.map(fn, list(items), pure=False)
        out = []
        for k, fut in enumerate(futures, 1):
            out.append(fut.result())
            _report(progress, k, len(items))
        return out

    def _submit(self, fn: Callable[[Any], Any], item: Any) -> Any:
        return self.client.submit(fn, item, pure=False)

    def close(self) -> None:
        if self._owns_client and self.client is not None:
            self.client.close()
            self.client = None

    def describe(self) -> str:
        return f"dask at {self.address} ({self.workers} worker threads)"


def make_executor(workers: int | None = None, scheduler: str | None = None) -> Executor:
    """The executor for ``--workers`` / ``--scheduler``: Dask if an address is given, else
    a local pool (``workers`` > 1, default one per core) or in-process (``workers`` = 1)."""
    if scheduler is not None:
        return DaskExecutor(scheduler)
    if workers is not None:
        whole("workers", workers, lo=1)
    n = default_workers() if workers is None else workers
    return SerialExecutor() if n == 1 else LocalPoolExecutor(n)


def evaluate_metrics(
    K: np.ndarray,
    P: np.ndarray,
    spec: SimulationSpec,
    *,
    executor: Executor | None = None,
    jit: bool = True,
    task_size: int = DEFAULT_TASK_SIZE,
    progress: Progress | None = None,
) -> np.ndarray:
    """Exact metrics of rows (K[i], P[i]), shape (n, len(METRIC_NAMES)), on ``executor``.

    Parameters
    ----------
    K : ndarray, (4,) or (n, 4)
    P : ndarray, (n, 11)
    spec : SimulationSpec
    executor : Executor, optional
        Default: in this process.
    task_size : int
        Rows per task. The split depends only on n and this, never on the executor, and
        each row is computed independently, so every executor returns the same numbers.
    """
    P = np.atleast_2d(np.asarray(P, dtype=float))
    if P.ndim != 2 or P.shape[1] != 11 or P.shape[0] == 0:
        raise ConfigError(f"P: expected parameter rows of shape (n >= 1, 11), got {P.shape}")
    n = P.shape[0]
    K = np.asarray(K, dtype=float)
    K = np.array(np.broadcast_to(K, (n, 4)) if K.shape == (4,) else K)
    if K.shape != (n, 4):
        raise ConfigError(f"K: expected (4,) or ({n}, 4), got {K.shape}")
    whole("task_size", task_size, lo=1)
    tasks = [
        MetricsTask(K=K[s : s + task_size], P=P[s : s + task_size], spec=spec, jit=jit)
        for s in range(0, n, task_size)
    ]
    results = (executor or SerialExecutor()).map(run_metrics_task, tasks, progress)
    out = np.vstack(results)
    if out.shape != (n, len(METRIC_NAMES)):  # pragma: no cover - a broken worker
        raise ConfigError(f"executor returned {out.shape}, expected {(n, len(METRIC_NAMES))}")
    return out


def stream_chunks(
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    sizes: Sequence[int],
    *,
    executor: Executor | None = None,
    progress: Progress = lambda _: None,
    desc: str = "chunks",
) -> Iterator[Any]:
    """``fn(task)`` of every task on ``executor`` (default: in this process), streamed in the
    tasks' order (:meth:`Executor.imap`: at most a window of results held), one bar of
    ``sum(sizes)`` units (:func:`tuner.progress.counting`) advanced by ``sizes[i]`` when
    chunk i is in. The caller reduces the results in that order, so the outcome depends
    only on the tasks (how the work is cut), never on the executor."""
    if len(sizes) != len(tasks):  # pragma: no cover - a caller's bug
        raise ConfigError(f"sizes: expected {len(tasks)} entries, got {len(sizes)}")
    ex = executor or SerialExecutor()
    with counting(progress, int(sum(sizes)), desc) as advance:
        for k, (size, result) in enumerate(zip(sizes, ex.imap(fn, tasks), strict=True), 1):
            advance(int(size))
            if not shows_bars(progress):
                _report(progress, k, len(tasks))
            yield result

"""Where offline points run: one interface over a local process pool and a Dask cluster.

``flexarm sweep`` and the jitter map's Monte-Carlo hand their points (picklable specs and a
module-level function, :func:`flexarm_observer.boundary.run_point`) to an executor's ``map``,
which returns the results in input order and reports each one as it finishes. Locally that is
a :class:`concurrent.futures.ProcessPoolExecutor` (each point in a worker process, the workers
reused so each builds a case's controller design once); with ``--scheduler tcp://HOST:PORT``
it is a :class:`dask.distributed.Client` of that scheduler, so a large map runs on a cluster
unchanged.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any, Protocol


class PointExecutor(Protocol):
    """What the sweep needs from an executor."""

    #: points that run at once (the k of the k-section refinement)
    workers: int

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any],
            on_done: Callable[[int, Any], None] | None = None) -> list[Any]:
        """``[fn(x) for x in items]``, run remotely; ``on_done(index, result)`` as each ends."""
        ...

    def close(self) -> None:
        ...


def _worker_init() -> None:
    # one BLAS thread per worker: the points are the parallelism
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


class LocalExecutor:
    """A pool of ``jobs`` local worker processes (started on first use)."""

    def __init__(self, jobs: int = 1):
        if jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.workers = int(jobs)
        self._pool = None

    def _get(self):
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            # forkserver: the workers start from a clean process, not a copy of this one
            context = multiprocessing.get_context("forkserver")
            context.set_forkserver_preload(["flexarm_observer.boundary"])
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=context,
                                             initializer=_worker_init)
        return self._pool

    def map(self, fn, items, on_done=None):
        from concurrent.futures import as_completed

        items = list(items)
        if not items:
            return []
        pool = self._get()
        futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
        results: list[Any] = [None] * len(items)
        for future in as_completed(futures):
            index = futures[future]
            results[index] = future.result()
            if on_done is not None:
                on_done(index, results[index])
        return results

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class DaskExecutor:
    """The workers of a Dask distributed scheduler (``tcp://HOST:PORT``) or of a ``Client``."""

    def __init__(self, scheduler: Any):
        from dask.distributed import Client

        self._own = not isinstance(scheduler, Client)
        self.client = Client(scheduler) if self._own else scheduler
        threads = self.client.nthreads()
        self.workers = max(1, sum(threads.values()))

    def map(self, fn, items, on_done=None):
        from dask.distributed import as_completed

        items = list(items)
        if not items:
            return []
        # pure=False: equal specs (Monte-Carlo with one seed twice) still run each time
        futures = self.client.map(fn, items, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        results: list[Any] = [None] * len(items)
        for future in as_completed(futures):
            i = index[future.key]
            results[i] = future.result()
            if on_done is not None:
                on_done(i, results[i])
        return results

    def close(self) -> None:
        if self._own:
            self.client.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_executor(jobs: int = 1, scheduler: str | None = None) -> LocalExecutor | DaskExecutor:
    """A :class:`DaskExecutor` when ``scheduler`` is given, else a :class:`LocalExecutor`."""
    if scheduler:
        if not scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
            raise ValueError(f"--scheduler must be an address like tcp://HOST:PORT, "
                             f"got {scheduler!r}")
        return DaskExecutor(scheduler)
    return LocalExecutor(jobs)


__all__ = ["DaskExecutor", "LocalExecutor", "PointExecutor", "make_executor"]

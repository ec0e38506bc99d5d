"""Executors: a local process pool and Dask distributed, behind one small interface.

``submit(batch) -> future``, ``wait_any(futures, timeout) -> done futures``,
``result(future) -> list of result dicts`` (raises :class:`PoolBroken` when the worker
process died), ``cancel(futures)`` and ``close()``. A batch is a list of picklable
payloads (runner.worker); workers run ``runner.worker.run_batch`` and keep their
imported registry between batches.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from runner.worker import init_worker, run_batch


class PoolBroken(Exception):
    """The worker process running a batch died (killed, crashed, out of memory)."""


class Executor(Protocol):
    def submit(self, batch: list[dict]) -> Any: ...
    def wait_any(self, futures: list[Any], timeout: float) -> list[Any]: ...
    def result(self, future: Any) -> list[dict]: ...
    def cancel(self, futures: list[Any]) -> None: ...
    def close(self) -> None: ...


class LocalExecutor:
    """``concurrent.futures.ProcessPoolExecutor`` with ``jobs`` workers (forkserver start).

    forkserver: workers never inherit the main process's threads (the live display)
    or its open files; a broken pool (a worker died) is replaced on the next submit. Each
    worker ends itself when this process is gone (killed without clean-up:
    :func:`runner.worker.init_worker`).
    """

    def __init__(self, jobs: int, registry_spec: str, sys_path: list[str]):
        self.jobs, self.registry_spec, self.sys_path = jobs, registry_spec, list(sys_path)
        self._pool: cf.ProcessPoolExecutor | None = None

    def _ensure(self) -> cf.ProcessPoolExecutor:
        if self._pool is None:
            ctx = multiprocessing.get_context("forkserver")
            # the fork server imports these once; every worker forked from it starts warm
            ctx.set_forkserver_preload(["__main__", "runner.worker", self.registry_spec.partition(":")[0]])
            self._pool = cf.ProcessPoolExecutor(
                max_workers=self.jobs, mp_context=ctx,
                initializer=init_worker, initargs=(self.registry_spec, self.sys_path, os.getpid()))
        return self._pool

    def submit(self, batch: list[dict]) -> cf.Future:
        try:
            return self._ensure().submit(run_batch, batch)
        except BrokenProcessPool:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
            return self._ensure().submit(run_batch, batch)

    def wait_any(self, futures: list[cf.Future], timeout: float) -> list[cf.Future]:
        done, _ = cf.wait(futures, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return list(done)

    def result(self, future: cf.Future) -> list[dict]:
        try:
            return future.result()
        except BrokenProcessPool as exc:
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
                self._pool = None
            raise PoolBroken(str(exc) or "a worker process terminated abruptly") from None

    def cancel(self, futures: list[cf.Future]) -> None:
        for f in futures:
            f.cancel()
        if self._pool is not None:
            procs = list(getattr(self._pool, "_processes", {}).values())
            self._pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:  # running steps leave no record: stopping them is safe
                p.terminate()
            self._pool = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


def _registry_plugin(registry_spec: str, sys_path: list[str]):
    """A Dask worker plugin that imports the project's registry when a worker starts, in
    the worker's main thread (its event loop's), before any task runs."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class ImportRegistry(WorkerPlugin):
        # Dask runs tasks in a thread of its own. A native library first loaded there can
        # corrupt the heap at the process's exit: pymeshlab imported in a thread beside
        # open3d or scipy.sparse.linalg makes glibc abort the worker as it closes
        # ("malloc_consolidate(): unaligned fastbin chunk detected", signal 6), reproduced
        # outside Dask with two imports in a threading.Thread. Loaded in the main thread
        # first, they do not.
        name = "clothcap-runner-registry"

        def setup(self, worker) -> None:
            init_worker(registry_spec, sys_path)

    return ImportRegistry()


class DaskExecutor:
    """Dask distributed: ``address`` of a running scheduler, or a LocalCluster on loopback.

    The cache folder must be a path every worker sees (a shared filesystem), and the
    workers must be able to import the project (the payload's ``sys_path`` is added).
    Each worker imports the project's registry as it starts, in its main thread
    (:func:`_registry_plugin`).
    """

    def __init__(self, jobs: int, address: str | None, registry_spec: str | None = None,
                 sys_path: list[str] | None = None):
        import logging

        from distributed import Client, LocalCluster

        # distributed's INFO lines (worker start and stop, connections) would outnumber the run's own
        logging.getLogger("distributed").setLevel(logging.WARNING)

        self._cluster = None
        if address:
            self._client = Client(address)
        else:
            # The scheduler always serves HTTP (health routes; the dashboard when bokeh is
            # installed), on 8787 unless told otherwise, None included: a second run on the
            # machine, or a notebook's cluster, then makes distributed warn "Port 8787 is
            # already in use". Any free loopback port instead.
            self._cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True,
                                         host="127.0.0.1", dashboard_address="127.0.0.1:0")
            self._client = Client(self._cluster)
        if registry_spec is not None:
            self._client.register_plugin(_registry_plugin(registry_spec, list(sys_path or [])))

    def submit(self, batch: list[dict]) -> Any:
        return self._client.submit(run_batch, batch, pure=False)

    def wait_any(self, futures: list[Any], timeout: float) -> list[Any]:
        from distributed import wait
        from distributed.client import TimeoutError as DaskTimeout

        try:
            done, _ = wait(futures, timeout=timeout, return_when="FIRST_COMPLETED")
        except (DaskTimeout, TimeoutError):
            return []
        return list(done)

    def result(self, future: Any) -> list[dict]:
        from distributed import KilledWorker

        try:
            return future.result()
        except KilledWorker as exc:
            raise PoolBroken(f"dask worker died running this batch ({exc})") from None

    def cancel(self, futures: list[Any]) -> None:
        self._client.cancel(futures)

    def close(self) -> None:
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()

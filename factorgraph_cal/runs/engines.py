"""Where many independent jobs run: a ``concurrent.futures.Executor``, local or Dask.

``batch`` and ``montecarlo`` are written against ``Executor`` only (``submit`` and
``concurrent.futures.as_completed``), so any executor serves:

* ``local`` (default): a ``ProcessPoolExecutor`` of ``jobs`` processes, started with
  ``spawn`` (no fork of a process that holds GTSAM, BLAS or Dask threads), with one BLAS
  thread each (as Dask's workers have);
* ``dask``: ``dask.distributed``'s ``Client.get_executor()``, on the scheduler at
  ``scheduler`` (``tcp://HOST:PORT``), or, without one, on a ``LocalCluster`` that this
  process starts and stops: ``jobs`` worker *processes* of one thread each
  (``processes=True``: each job in its own interpreter, as on a real cluster, and no
  two jobs share a process's warning filters or GTSAM state).

Jobs get paths, seeds and small dicts, never big arrays: a Dask worker reads the
session itself, so with a remote scheduler the session and output paths must be
the same on every worker (a shared file system).
"""

from __future__ import annotations

import importlib
import logging
import multiprocessing
import os
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from contextlib import contextmanager

ENGINES = ("local", "dask")


class EngineError(ValueError):
    """The engine cannot be started as asked (names the option and why)."""


def default_jobs() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def validate(engine: str, jobs: int | None, scheduler: str | None) -> None:
    """Raise EngineError for engine options that cannot work (before any job is started)."""
    if engine not in ENGINES:
        raise EngineError(f"--engine: expected one of {', '.join(ENGINES)}, got {engine!r}")
    if jobs is not None and jobs < 1:
        raise EngineError(f"--jobs: expected a number of workers >= 1, got {jobs}")
    if scheduler and engine != "dask":
        raise EngineError("--scheduler needs --engine dask")
    if engine == "dask":
        try:  # dask is an optional extra, and heavy: imported here (and only for it) to check it is there
            importlib.import_module("distributed")
        except ImportError:
            raise EngineError("--engine dask needs dask.distributed, an optional extra: "
                              "pip install 'factorgraph_cal[dask]'") from None


@contextmanager
def executor(engine: str = "local", jobs: int | None = None, scheduler: str | None = None, say=None):
    """``with executor(...) as ex:`` an Executor; on leaving, pending jobs are cancelled and
    everything this call started (processes, a LocalCluster) is shut down."""
    say = say or (lambda m: None)
    validate(engine, jobs, scheduler)
    if engine == "local":
        n = jobs or default_jobs()
        say(f"engine local: {n} worker process{'es' if n > 1 else ''}")
        with _single_threaded_blas():
            ex = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"))
            try:
                yield ex
            except BaseException:
                # interrupted: cancel what is pending and end the workers now (a job already handed
                # to a worker would otherwise run on after this process is gone); outputs are
                # atomic, and the staging a killed job leaves is removed by the next run
                workers = list((getattr(ex, "_processes", None) or {}).values())
                ex.shutdown(wait=False, cancel_futures=True)
                for w in workers:
                    w.terminate()
                raise
            ex.shutdown(wait=True)
        return
    with _dask_executor(jobs, scheduler, say) as ex:
        yield ex


# As Dask's nanny does for its workers (distributed.nanny.pre-spawn-environ): one BLAS thread per
# job process. N jobs on N cores need no more, and the two engines then compute bit for bit alike
# (a multi-threaded BLAS sums in another order: results differing in the last digit).
_BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def _single_threaded_blas():
    """Children spawned inside see one BLAS thread (read when they load BLAS); this process is unchanged."""
    saved = {k: os.environ.get(k) for k in _BLAS_THREAD_VARIABLES}
    os.environ.update({k: "1" for k in _BLAS_THREAD_VARIABLES})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextmanager
def _dask_executor(jobs, scheduler, say):
    try:  # dask is an optional extra, and heavy: loaded only for --engine dask
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise EngineError("--engine dask needs dask.distributed, an optional extra: "
                          "pip install 'factorgraph_cal[dask]'") from None
    cluster = None
    if scheduler:
        if jobs:
            say(f"engine dask: --jobs {jobs} ignored: the workers of {scheduler} decide")
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise EngineError(f"--scheduler {scheduler}: cannot connect to a Dask scheduler there: {exc}") from None
        say(f"engine dask: scheduler {scheduler}, {len(client.scheduler_info().get('workers', {}))} workers")
    else:
        n = jobs or default_jobs()
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR)
        client = Client(cluster)
        say(f"engine dask: LocalCluster of {n} worker process{'es' if n > 1 else ''}")
    try:
        # pure=False: every submission is its own task (jobs write files; none may be deduplicated)
        ex = client.get_executor(pure=False)
        try:
            yield ex
        finally:
            ex.shutdown(wait=False)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_jobs(ex: Executor, fn, jobs: list[tuple], on_done=None) -> list:
    """Submit ``fn(*args)`` for every ``args`` in ``jobs`` and collect the results in job order.

    ``on_done(index, result)`` is called as each finishes. A job that raises in a way the
    job itself did not catch (a worker that died, a task the cluster gave up on) yields
    ``{"status": "failed", "error": ...}`` in its place instead of ending the others.
    """
    futures = {ex.submit(fn, *args): k for k, args in enumerate(jobs)}
    results = [None] * len(jobs)
    for fut in as_completed(futures):
        k = futures[fut]
        try:
            res = fut.result()
        except Exception as exc:  # the job's own errors are caught inside it; this is the engine's
            res = {"status": "failed", "error": f"the worker failed: {type(exc).__name__}: {exc}"}
        results[k] = res
        if on_done is not None:
            on_done(k, res)
    return results

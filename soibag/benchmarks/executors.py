"""Where the benchmarks' trials run: in this process, on a process pool, on a Dask cluster.

Every benchmark that runs independent trials (:func:`~soibag.benchmarks.run_table2`,
:func:`~soibag.benchmarks.population.run_population`,
:func:`~soibag.benchmarks.robustness.run_robustness`,
:func:`~soibag.benchmarks.obstacles.run_obstacles`) takes any
:class:`concurrent.futures.Executor` and hands its trials to :func:`run_jobs`.  Each trial
is a pure function of its arguments, so the outcomes do not depend on the executor.

:func:`run_jobs` keeps going past a trial that raises — in this process or in a worker —
and reports that trial as failed with its error (the benchmark decides how: a result
whose outcome is :data:`RAISED`), so one bad trial does not cost the others.  Only an
executor that is itself broken (a process pool whose worker died,
:class:`concurrent.futures.BrokenExecutor`) ends the run, after every trial that did
finish was handed over.

:func:`dask_executor` is a Dask cluster's executor (the ``scale`` extra): a running
scheduler's, or a :class:`distributed.LocalCluster` of worker processes on 127.0.0.1.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import traceback
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from soibag._validate import check_int, check_positive

__all__ = ["RAISED", "dask_executor", "error_text", "run_jobs"]

logger = logging.getLogger(__name__)

R = TypeVar("R")

#: The outcome of a trial that raised instead of running to a verdict.
RAISED = "raised"


def error_text(exc: BaseException) -> str:
    """``"TypeName: message"`` of an exception, as a failed trial's reason.

    Parameters
    ----------
    exc : BaseException
        The exception (raised here, or in a worker and carried back by the executor).

    Returns
    -------
    str
    """
    return f"{type(exc).__name__}: {exc}"


def _traceback(exc: BaseException) -> str:
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__, limit=6))


def run_jobs(
    fn: Callable[..., R],
    jobs: Sequence[tuple[Any, ...]],
    executor: concurrent.futures.Executor | None,
    on_error: Callable[[int, BaseException, str], R],
) -> Iterator[tuple[int, R]]:
    """Run ``fn(*job)`` for every job; yield ``(index, result)`` as each finishes.

    Parameters
    ----------
    fn : callable
        The trial, a top-level function (a worker process or a cluster pickles it).
    jobs : sequence of tuple
        The arguments of each call.
    executor : concurrent.futures.Executor or None
        Where the calls run; ``None``: one after another in this process, in order.
    on_error : callable
        ``on_error(index, exception, traceback_text)`` makes the result of a job that
        raised (an ``Exception``, here or in a worker, or a cancelled future).

    Yields
    ------
    tuple of (int, result)
        The job's index and its result, in the order the jobs finish.

    Raises
    ------
    concurrent.futures.BrokenExecutor
        The executor broke (a process pool's worker died): raised after every job that
        finished was yielded.
    """
    if executor is None:
        for i, job in enumerate(jobs):
            try:
                result = fn(*job)
            except Exception as exc:  # the trial failed: report it, run the others
                logger.warning("job %d raised %s", i, error_text(exc))
                result = on_error(i, exc, _traceback(exc))
            yield i, result
        return
    futures = {executor.submit(fn, *job): i for i, job in enumerate(jobs)}
    broken: BaseException | None = None
    for fut in concurrent.futures.as_completed(futures):
        i = futures[fut]
        err: BaseException | None
        if fut.cancelled():
            err = concurrent.futures.CancelledError(f"job {i} was cancelled by the executor")
        else:
            err = fut.exception()
        if err is None:
            yield i, fut.result()
        elif isinstance(err, concurrent.futures.BrokenExecutor):
            # a dead pool fails every pending job alike: hand over those that finished,
            # then raise
            broken = broken or err
        elif isinstance(err, Exception):
            logger.warning("job %d raised %s in the executor", i, error_text(err))
            yield i, on_error(i, err, _traceback(err))
        else:  # KeyboardInterrupt, SystemExit carried back: not a trial's failure
            raise err
    if broken is not None:
        raise broken


@contextlib.contextmanager
def dask_executor(
    scheduler: str | None = None,
    *,
    workers: int | None = None,
    processes: bool = True,
    timeout: float = 30.0,
) -> Iterator[concurrent.futures.Executor]:
    """A Dask cluster's :class:`concurrent.futures.Executor` (the ``scale`` extra).

    Parameters
    ----------
    scheduler : str, optional
        Address of a running Dask scheduler (``"tcp://host:8786"``); its workers must
        have soibag installed.  Default: start a :class:`distributed.LocalCluster` here,
        listening on 127.0.0.1 only (TCP, free ports), without a dashboard, closed on
        exit.
    workers : int, optional
        Workers of the local cluster, one thread each (default 2); not with
        ``scheduler`` (a running cluster has its own).
    processes : bool, optional
        Local workers as processes (default) or as threads of this process.
    timeout : float, optional
        Seconds to wait for the cluster to start or the scheduler to answer.

    Yields
    ------
    concurrent.futures.Executor
        ``Client.get_executor()``; the client (and a local cluster) close on exit.

    Raises
    ------
    ValueError
        ``workers`` below 1, or given with ``scheduler``; ``timeout`` not positive.
    ImportError
        ``distributed`` is not installed (the message names the extra).
    OSError
        No scheduler answers at ``scheduler`` within ``timeout``.
    """
    if scheduler is not None and workers is not None:
        raise ValueError("workers cannot be given with scheduler: a running cluster has its own")
    n_workers = check_int(2 if workers is None else workers, "workers", minimum=1)
    timeout = check_positive(timeout, "timeout")
    try:
        import distributed  # the scale extra: imported only when a cluster is used
    except ImportError as exc:
        raise ImportError(
            "a Dask executor needs dask.distributed: pip install 'soibag[scale]'"
        ) from exc
    dd: Any = distributed  # untyped
    cluster: Any = None
    with contextlib.ExitStack() as stack:
        if scheduler is None:
            cluster = stack.enter_context(
                dd.LocalCluster(
                    n_workers=n_workers,
                    threads_per_worker=1,
                    processes=processes,
                    host="127.0.0.1",
                    protocol="tcp://",  # also for threads (not Dask's in-process default)
                    dashboard_address=None,
                    # no dashboard; Dask's own health page on a free loopback port
                    scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                )
            )
            logger.info(
                "Dask LocalCluster of %d workers at %s", n_workers, cluster.scheduler_address
            )
        client = stack.enter_context(
            dd.Client(cluster if cluster is not None else scheduler, timeout=timeout)
        )
        # pure=False: every submission is its own task, even of equal arguments
        yield client.get_executor(pure=False)

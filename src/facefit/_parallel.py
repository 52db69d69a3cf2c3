"""Independent per-scan work on several cores: forked worker processes.

libigl's closest-point queries, which most of a scan's automatic alignment is made of, hold
the GIL, so threads do not overlap them; forked processes do, and inherit the loaded model,
scans and their indices without pickling them. Each task returns a small answer (a pose).

Workers ignore Ctrl-C (the parent handles it and stops them), send their log records back
to the parent (which emits them through its own handlers, so a progress display is never
written to from two processes) and start with the parent's BLAS thread limit.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TypeVar

from facefit.errors import InvalidInputError

__all__ = ["available_cores", "fork_map", "resolve_jobs"]

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

#: What the workers run: ``(func, items)``, set just before they are forked.
_PENDING: tuple[Callable, Sequence] | None = None


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def resolve_jobs(jobs: int | None, tasks: int) -> int:
    """Worker processes for ``tasks`` independent tasks: ``jobs`` (``None``: one per
    available core), never more than the tasks; 1 means in this process.

    Raises
    ------
    InvalidInputError
        If ``jobs`` is not a positive integer or ``None``.
    """
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise InvalidInputError(f"jobs must be a positive integer or None, got {jobs!r}")
    wanted = available_cores() if jobs is None else jobs
    return max(1, min(wanted, tasks))


class _Records(logging.Handler):
    """Keeps a worker's log records, made picklable, for the parent to emit."""

    def __init__(self) -> None:
        super().__init__(logging.NOTSET)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.exc_info:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        record.msg, record.args, record.exc_info = record.getMessage(), None, None
        self.records.append(record)


_HANDLER: _Records | None = None


def _start_worker() -> None:
    global _HANDLER
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for logger in [logging.getLogger(), *logging.Logger.manager.loggerDict.values()]:
        if isinstance(logger, logging.Logger):
            logger.handlers.clear()
    _HANDLER = _Records()
    logging.getLogger().addHandler(_HANDLER)


def _run(i: int):
    func, items = _PENDING
    try:
        return func(items[i]), _HANDLER.records
    finally:
        _HANDLER.records = []


def fork_map(func: Callable[[T], R], items: Sequence[T], *, jobs: int | None = None,
             done: Callable[[int], None] | None = None) -> list[R]:
    """``[func(item) for item in items]``, spread over forked worker processes.

    Runs in this process when one job suffices (``jobs`` 1, one item, one core), where
    the OS cannot fork, or in a daemonic process (which may not start others). A worker's
    exception is raised here, as if ``func`` had raised it (the first one in item order); a
    worker that dies (killed, out of memory) makes the remaining items run here instead,
    with a warning.

    Parameters
    ----------
    func : callable
        Called with one item; its result must be picklable (it is sent back), ``func``
        itself need not be (workers inherit it).
    items : sequence
        The tasks.
    jobs : int, optional
        Worker processes; default one per available core (see :func:`resolve_jobs`).
    done : callable, optional
        ``done(n)`` after each finished item, ``n`` items finished so far (for progress).

    Returns
    -------
    list
        The results, in the order of ``items``.
    """
    global _PENDING
    items = list(items)
    n_jobs = resolve_jobs(jobs, len(items))
    if (n_jobs == 1 or "fork" not in multiprocessing.get_all_start_methods()
            or multiprocessing.current_process().daemon):  # daemons may not have children
        return _in_process(func, items, done, start=0, results=[])
    _PENDING = (func, items)
    results: list = [None] * len(items)
    finished = 0
    executor = ProcessPoolExecutor(n_jobs, mp_context=multiprocessing.get_context("fork"),
                                   initializer=_start_worker)
    try:
        futures = [executor.submit(_run, i) for i in range(len(items))]
        for i, future in enumerate(futures):
            results[i], records = future.result()
            for record in records:
                logging.getLogger(record.name).handle(record)
            finished += 1
            if done:
                done(finished)
    except BrokenProcessPool:
        _stop(executor)
        log.warning("a worker process died; running the remaining %d tasks here",
                    len(items) - finished)
        return _in_process(func, items, done, start=finished, results=results[:finished])
    except BaseException:
        _stop(executor)
        raise
    finally:
        _PENDING = None
    executor.shutdown(wait=True)
    return results


def _in_process(func, items, done, *, start: int, results: list) -> list:
    for i in range(start, len(items)):
        results.append(func(items[i]))
        if done:
            done(i + 1)
    return results


def _stop(executor: ProcessPoolExecutor) -> None:
    """Shut the pool down now: after an error or Ctrl-C its workers (which ignore SIGINT)
    would otherwise finish their current task and the queued ones first."""
    for process in list((getattr(executor, "_processes", None) or {}).values()):
        if process.is_alive():
            process.terminate()
    executor.shutdown(wait=True, cancel_futures=True)

"""Independent per-scan work on several cores: forked worker processes.

libigl's closest-point queries, which most of a scan's automatic alignment and of every
outer iteration's correspondences are made of, hold the GIL, so threads do not overlap
them; forked processes do, and inherit the loaded model, scans and their indices without
pickling them. Tasks send small arrays (a pose, a scan's correspondences) back.

Workers ignore Ctrl-C (the parent handles it and stops them), send their log records back
to the parent (which emits them through its own handlers, so a progress display is never
written to from two processes) and start with the parent's BLAS thread limit.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TypeVar

from facefit.errors import InvalidInputError

__all__ = ["ForkedPool", "available_cores", "default_jobs", "fork_map", "resolve_jobs"]

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")

#: What each pool's workers run, by pool token; set before the pool forks its workers.
_FUNCS: dict[int, Callable] = {}
_TOKENS = itertools.count()


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


#: Environment variable with the default number of worker processes (e.g. 1 to keep all
#: work in one process under a scheduler that counts processes).
JOBS_VARIABLE = "FACEFIT_JOBS"


def default_jobs() -> int:
    """Worker processes when none are asked for: ``$FACEFIT_JOBS``, else one per core.

    Raises
    ------
    InvalidInputError
        If ``FACEFIT_JOBS`` is set to anything but a positive integer.
    """
    value = os.environ.get(JOBS_VARIABLE, "").strip()
    if not value:
        return available_cores()
    if not value.isdigit() or int(value) < 1:
        raise InvalidInputError(f"{JOBS_VARIABLE} must be a positive integer, got {value!r}")
    return int(value)


def resolve_jobs(jobs: int | None, tasks: int) -> int:
    """Worker processes for ``tasks`` independent tasks: ``jobs`` (``None``:
    :func:`default_jobs`), never more than the tasks; 1 means in this process.

    Raises
    ------
    InvalidInputError
        If ``jobs`` is not a positive integer or ``None``.
    """
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise InvalidInputError(f"jobs must be a positive integer or None, got {jobs!r}")
    wanted = default_jobs() if jobs is None else jobs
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


def _run(token: int, payload):
    try:
        return _FUNCS[token](payload), _HANDLER.records
    finally:
        _HANDLER.records = []


def _nothing(_) -> None:
    return None


def _can_fork() -> bool:
    # Linux only: on macOS, fork is unsafe with the system's frameworks (Python's default
    # there is spawn), and Windows has none; daemonic processes may not have children
    return (sys.platform.startswith("linux")
            and "fork" in multiprocessing.get_all_start_methods()
            and not multiprocessing.current_process().daemon)


class ForkedPool:
    """Worker processes forked when the pool opens, that run ``func(payload)`` for the
    payloads of every :meth:`map`: ``func`` and whatever it uses are inherited as they are
    at that moment (so open the pool once the shared state is ready); payloads and results
    travel pickled, so keep them to small arrays.

    With ``jobs`` 1, off Linux (macOS's frameworks do not survive a fork; Windows cannot
    fork), or in a daemonic process (which may not start others), :meth:`map` runs
    ``func`` in this process. Use as a context manager.

    Parameters
    ----------
    func : callable
        Called with one payload (in a worker); its result must be picklable.
    jobs : int, optional
        Worker processes; default ``$FACEFIT_JOBS`` or one per available core, never
        more than ``tasks`` (see :func:`resolve_jobs`).
    tasks : int, optional
        Payloads per :meth:`map` (more workers would idle).
    """

    def __init__(self, func: Callable, jobs: int | None = None, *,
                 tasks: int | None = None) -> None:
        self.func = func
        self.jobs = resolve_jobs(jobs, available_cores() if tasks is None else tasks)
        self._executor: ProcessPoolExecutor | None = None
        if self.jobs > 1 and _can_fork():
            self._token = next(_TOKENS)
            _FUNCS[self._token] = func
            self._executor = ProcessPoolExecutor(
                self.jobs, mp_context=multiprocessing.get_context("fork"),
                initializer=_start_worker)
            try:  # a fork start method starts every worker at the first task: now
                self._executor.submit(_nothing, None).result()
            except (OSError, BrokenProcessPool) as exc:  # e.g. a process limit
                self.close()
                log.warning("could not start worker processes (%s); working in one", exc)
            finally:
                del _FUNCS[self._token]

    def map(self, payloads: Sequence, *, done: Callable[[int], None] | None = None,
            meanwhile: Callable[[], object] | None = None) -> list:
        """``[func(p) for p in payloads]``, in the workers, results in order.

        A worker's exception is raised here (the first one in payload order). A worker
        that dies (killed, out of memory) makes this and every later call run here, with a
        warning. ``done(n)`` is called after each finished payload, ``n`` so far.
        ``meanwhile()`` is called once, here, once the payloads are handed out (before
        they run when they run here): this process's own work, done while the workers do
        theirs; it may set up what they must not inherit (they were forked before).
        """
        payloads = list(payloads)
        results: list = []
        if self._executor is not None:
            try:
                futures = [self._executor.submit(_run, self._token, p) for p in payloads]
                if meanwhile:
                    meanwhile, parent_work = None, meanwhile
                    parent_work()
                for future in futures:
                    result, records = future.result()
                    for record in records:
                        logging.getLogger(record.name).handle(record)
                    results.append(result)
                    if done:
                        done(len(results))
            except BrokenProcessPool:
                self.close()
                log.warning("a worker process died; running the remaining %d tasks here",
                            len(payloads) - len(results))
            except BaseException as exc:
                # a task's error leaves the workers sound: let them finish their current
                # tasks (terminating a worker while the executor talks to it can hang its
                # shutdown for good); Ctrl-C stops them at once
                self.close(terminate=not isinstance(exc, Exception))
                raise
        if meanwhile:
            meanwhile()
        for payload in payloads[len(results):]:
            results.append(self.func(payload))
            if done:
                done(len(results))
        return results

    def close(self, *, terminate: bool = False) -> None:
        """Stop the workers once their current tasks end (queued ones are cancelled), or
        with ``terminate`` at once, those busy with a task too (they ignore Ctrl-C)."""
        executor, self._executor = self._executor, None
        if executor is None:
            return
        if terminate:
            for process in list((getattr(executor, "_processes", None) or {}).values()):
                if process.is_alive():
                    process.terminate()
        executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> ForkedPool:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        self.close(terminate=exc_type is not None and not issubclass(exc_type, Exception))


def fork_map(func: Callable[[T], R], items: Sequence[T], *, jobs: int | None = None,
             done: Callable[[int], None] | None = None,
             meanwhile: Callable[[], object] | None = None) -> list[R]:
    """``[func(item) for item in items]``, spread over forked worker processes.

    Runs in this process when one job suffices (``jobs`` 1, one item, one core), off
    Linux, or in a daemonic process (see :class:`ForkedPool`). A worker's exception is
    raised here, as if ``func`` had raised it (the first one in item order); a worker that
    dies (killed, out of memory) makes the remaining items run here instead, with a
    warning.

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
    meanwhile : callable, optional
        Called once in this process while the workers run (see :meth:`ForkedPool.map`).

    Returns
    -------
    list
        The results, in the order of ``items``.
    """
    items = list(items)
    with ForkedPool(lambda i: func(items[i]), jobs, tasks=len(items)) as pool:
        return pool.map(range(len(items)), done=done, meanwhile=meanwhile)

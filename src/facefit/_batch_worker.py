"""Preloaded by the worker processes of :func:`facefit.batch.local_cluster` (Dask's
``preload``): a worker ignores SIGINT, so that Ctrl-C in a terminal, which reaches the
whole process group, stops the batch through its client (which cancels the tasks and
closes the cluster) instead of interrupting workers mid-task with tracebacks of their own.
"""

from __future__ import annotations

import contextlib
import signal
import threading


def dask_setup(worker) -> None:
    """Called by Dask when the worker starts (in the worker process)."""
    if threading.current_thread() is threading.main_thread():
        with contextlib.suppress(ValueError, OSError):
            signal.signal(signal.SIGINT, signal.SIG_IGN)

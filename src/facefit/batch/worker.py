"""What runs on a Dask worker: one person's personalisation, written into its folder.

Also the worker set-up of :func:`facefit.batch.local_cluster` (Dask's ``preload``,
:func:`dask_setup`): a worker ignores SIGINT, so that Ctrl-C in a terminal, which reaches
the whole process group, stops the batch through its client (which cancels the tasks and
closes the cluster) instead of interrupting workers mid-task with tracebacks of their own.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import hashlib
import logging
import os
import resource
import signal
import socket
import sys
import threading
import time
import uuid
from pathlib import Path

from facefit._atomic import TEMP_TAG, check_output_folder
from facefit.batch.index import write_thumbnail
from facefit.batch.manifest import Person
from facefit.errors import FacefitError, FittingError

log = logging.getLogger(__name__)

#: Files of a person folder that are the same for every person (plotly.js, 4.8 MB):
#: :func:`share_identical_files` makes them hard links to one copy.
SHAREABLE = ("plotly.min.js",)


def dask_setup(worker) -> None:
    """Called by Dask when a worker of :func:`facefit.batch.local_cluster` starts (in the
    worker process)."""
    if threading.current_thread() is threading.main_thread():
        with contextlib.suppress(ValueError, OSError):
            signal.signal(signal.SIGINT, signal.SIG_IGN)


@functools.lru_cache(maxsize=1)
def _warn_about_malloc_settings() -> None:
    if os.environ.get("MALLOC_TRIM_THRESHOLD_"):
        log.warning("MALLOC_TRIM_THRESHOLD_=%s in this worker's environment (Dask's nanny "
                    "sets it by default): every large numpy temporary becomes a fresh mmap "
                    "and each person costs 15-40 %% more CPU; start the workers with "
                    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_: null "
                    "(README, 'Many people at once')",
                    os.environ["MALLOC_TRIM_THRESHOLD_"])


def share_identical_files(folder: Path, shared: Path) -> list[str]:
    """Make the :data:`SHAREABLE` files of ``folder`` hard links to one copy in ``shared``.

    The copy is named by its content (``plotly.min-<sha256 prefix>.js``), so that people
    written by different plotly versions never share a file. The first person's file
    becomes the copy; later people's files are replaced (atomically, by an identical file)
    with links to it. Each person folder stays exactly what ``facefit personalize -o``
    writes: a link is an ordinary file with the same bytes, and copying or moving the
    folder copies them. Where the file system has no hard links (or the copy has as many
    as it can hold) the file simply stays a copy of its own.

    Parameters
    ----------
    folder : Path
        A finished person folder.
    shared : Path
        The folder of the copies (created when missing).

    Returns
    -------
    list of str
        Names (in ``shared``) of the copies ``folder``'s files are now linked to.
    """
    used = []
    for name in SHAREABLE:
        file = folder / name
        try:
            data = file.read_bytes()
        except OSError:
            continue
        stem, _, suffix = name.rpartition(".")
        copy = shared / f"{stem}-{hashlib.sha256(data).hexdigest()[:16]}.{suffix}"
        try:
            shared.mkdir(exist_ok=True)
            if not _same_bytes(copy, data):
                _link_onto(file, copy, shared)  # the first person (or a damaged copy)
            elif not os.path.samefile(copy, file):
                _link_onto(copy, file, shared)
        except OSError as exc:
            if exc.errno == errno.EMLINK:  # the copy holds all the links it can: a new one
                with contextlib.suppress(OSError):
                    _link_onto(file, copy, shared)
            else:
                log.debug("%s stays a copy of its own: %s", file, exc)
                continue
        used.append(copy.name)
    return used


def _same_bytes(path: Path, data: bytes) -> bool:
    try:
        return path.stat().st_size == len(data) and path.read_bytes() == data
    except OSError:
        return False


def _link_onto(source: Path, target: Path, scratch: Path) -> None:
    """Replace ``target`` by a hard link to ``source`` in one rename (so that no moment
    lacks ``target``), the link made first under a temporary name in ``scratch`` (the
    shared folder: a killed worker leaves no stray file in a person folder)."""
    tmp = scratch / f".{target.name}.{TEMP_TAG}{uuid.uuid4().hex[:12]}"
    os.link(source, tmp)
    try:
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


@functools.lru_cache(maxsize=2)
def cached_model(name: str):
    """The model ``name`` (built-in name or file), loaded once per process: a worker loads
    it for its first person and reuses it for the others."""
    from facefit.models import load_model

    return load_model(name)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB).

    Linux: ``VmHWM`` of ``/proc/self/status``, the peak of this process image
    (``ru_maxrss`` would also count the process that spawned it, which a worker started by
    fork and exec inherits); elsewhere ``ru_maxrss`` (kB on Linux, bytes on macOS).
    """
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024.0 / (1024.0 if sys.platform == "darwin" else 1.0)


def personalize_person(person: Person, folder: str, *, model: str = "default",
                       overwrite: bool = False, strict: bool = False,
                       options: dict | None = None, shared: str | None = None,
                       thumbnail: str | None = None) -> dict:
    """Personalise one person into ``folder`` as ``facefit personalize -o folder`` does.

    This is the task each Dask worker runs. Errors about the input (and any other
    exception) are returned, not raised, so they are recorded and not retried. ``strict``:
    a personalisation with warnings (implausible fits) fails and writes nothing.
    ``shared``: a folder where the files every person has alike are kept once
    (:func:`share_identical_files`); ``thumbnail``: where to write the person's thumbnail
    (:func:`facefit.batch.index.write_thumbnail`; on the worker, so that the client never
    reads the reports).

    Returns
    -------
    dict
        ``status`` ("done" or "failed"), ``error``, ``seconds`` (wall), ``cpu_seconds``
        (this process's CPU time meanwhile), ``peak_rss_mb`` (this worker process's peak so
        far), ``worker`` (host:pid), ``shared`` (the names in ``shared`` that files of
        ``folder`` are linked to), ``thumbnail`` (whether it was written).
    """
    from threadpoolctl import threadpool_limits

    from facefit._options import check_subdivision
    from facefit.fitting.personalize import personalize
    from facefit.fitting.personalize_options import PersonalizeOptions
    from facefit.output.personalization import write_personalization
    from facefit.output.personalization_report import attach_landmarks

    _warn_about_malloc_settings()
    started, cpu = time.perf_counter(), time.process_time()
    options = dict(options or {})
    status, error, linked, pictured = "done", "", [], False
    try:
        opts = PersonalizeOptions.from_kwargs(**options)
        target = check_output_folder(folder, marker="report.json", overwrite=overwrite)
        face_model = cached_model(model)
        check_subdivision(face_model, opts.subdivide)
        marks = list(person.landmarks) if person.landmarks is not None else None
        with threadpool_limits(limits=1):
            # one process per person: the batch already keeps every core busy
            result = personalize(face_model, list(person.scans), marks, units=person.units,
                                 neutral=person.neutral, jobs=1, **options)
            if strict and result.warnings:
                raise FittingError(f"strict: {len(result.warnings)} implausible fit(s), "
                                   f"nothing written; first: {result.warnings[0]}")
            attach_landmarks(result, marks)
            write_personalization(result, target)
        if shared is not None:
            linked = share_identical_files(target, Path(shared))
        if thumbnail is not None:
            pictured = write_thumbnail(target / "report.html", Path(thumbnail))
    except FacefitError as exc:
        status, error = "failed", str(exc)
    except Exception as exc:  # a bug or a resource problem: recorded, the batch goes on
        log.exception("personalising %s failed", person.name)
        status, error = "failed", f"{type(exc).__name__}: {exc}"
    return {"status": status, "error": error, "seconds": time.perf_counter() - started,
            "cpu_seconds": time.process_time() - cpu, "peak_rss_mb": peak_rss_mb(),
            "worker": f"{socket.gethostname()}:{os.getpid()}", "shared": linked,
            "thumbnail": pictured}


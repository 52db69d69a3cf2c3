"""Running a batch: the Dask cluster, one task per person, retries, resumption."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import uuid
from collections.abc import Callable, Sequence
from os import PathLike
from pathlib import Path

from facefit._atomic import (
    TEMP_TAG,
    _terminate_as_exception,
    check_output_folder,
    remove_stale_temporaries,
)
from facefit.batch.index import TABLE_COLUMNS, BatchFolder, now, status_counts
from facefit.batch.manifest import (
    BATCH_CSV,
    BATCH_JSON,
    INDEX_HTML,
    SHARED_FILES,
    THUMBNAILS,
    Person,
    read_batch_manifest,
)
from facefit.batch.reports import finished_report, headline_metrics, options_record, read_report
from facefit.batch.worker import cached_model, personalize_person
from facefit.errors import FacefitError, InvalidInputError

log = logging.getLogger(__name__)

#: Environment of the worker processes of a local cluster: one thread for BLAS, OpenMP
#: (CHOLMOD) and libigl, so that N workers use N cores.
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                     "MKL_NUM_THREADS": "1", "IGL_NUM_THREADS": "1"}
#: Dask settings of a local cluster. The scheduler gives each worker one task at a time and
#: reports a task whose worker died at once (``personalize_many`` counts and retries it).
#: The rest makes a worker run a fit at the CPU cost of ``facefit personalize``
#: (measured, ``benchmarks/bench_batch.py``):
#:
#: - no ``MALLOC_TRIM_THRESHOLD_`` in the workers' environment (Dask's nanny sets 65536):
#:   setting it turns off glibc's adaptive mmap threshold, so every numpy temporary over
#:   128 kB became a fresh ``mmap`` (10x the page faults, +15-20 % CPU per person);
#: - no statistical profiler (it samples the task's stack every 10 ms) and a system
#:   monitor every 2 s without disk counters and event-loop health checks every 200 ms
#:   (a worker idles at 0.9 % of a core instead of 3.5 %); these only feed the dashboard.
LOCAL_CLUSTER_CONFIG = {
    "distributed.scheduler.allowed-failures": 0,
    "distributed.scheduler.worker-saturation": 1.0,
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.system-monitor.interval": "2s",
    "distributed.admin.system-monitor.disk": False,
    "distributed.admin.tick.interval": "200ms",
}


def _missing_dask() -> FacefitError:
    return FacefitError("facefit batch needs Dask: pip install 'facefit[batch]' "
                        "(dask[distributed])")


@contextlib.contextmanager
def local_cluster(workers: int | None = None):
    """A ``distributed.Client`` on a new ``LocalCluster`` as ``facefit batch`` starts it.

    ``workers`` processes (default: the CPU count) of one thread each, with BLAS, OpenMP and
    libigl pinned to one thread (:data:`SINGLE_THREAD_ENV`), ignoring SIGINT (Ctrl-C stops
    the batch through its client, see :func:`facefit.batch.worker.dask_setup`), with the
    settings of :data:`LOCAL_CLUSTER_CONFIG`. Closed (workers stopped) on exit.

    Yields
    ------
    distributed.Client
    """
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError:
        raise _missing_dask() from None
    with dask.config.set(LOCAL_CLUSTER_CONFIG):
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                               processes=True, dashboard_address=":0",
                               env=dict(SINGLE_THREAD_ENV), preload=["facefit.batch.worker"])
        try:
            client = Client(cluster)
        except BaseException:
            cluster.close()
            raise
        try:
            yield client
        finally:
            with contextlib.suppress(Exception):
                client.close()
            with contextlib.suppress(Exception):
                cluster.close()


@contextlib.contextmanager
def _client(client, *, workers: int):
    """The client to run on: the one given, one connected to an address, or a new
    :func:`local_cluster` (closed after)."""
    if client is not None and not isinstance(client, str):
        yield client
        return
    if client is None or client == "local":
        with local_cluster(workers) as local:
            yield local
        return
    try:
        from distributed import Client
    except ImportError:
        raise _missing_dask() from None
    try:
        connected = Client(client, timeout="20s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise FacefitError(f"cannot reach the Dask scheduler at {client}: {exc}") from None
    try:
        yield connected
    finally:
        connected.close()


def _empty_row(name: str, status: str = "pending") -> dict:
    row = dict.fromkeys(TABLE_COLUMNS)
    row.update(person=name, status=status, error="", attempts=0)
    return row


def _previous_rows(out: Path) -> dict[str, dict]:
    try:
        data = json.loads((out / BATCH_JSON).read_text(encoding="utf-8"))
        return {r["person"]: r for r in data["people"] if isinstance(r, dict)}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


#: ``progress(counts)`` with ``done, skipped, failed, running, pending, total`` people.
BatchProgress = Callable[[dict], None]


def personalize_many(manifest: str | PathLike | Sequence[Person], out: str | PathLike,
                     client=None, *, model: str = "default", units: str = "auto",
                     neutral: str | None = "auto", workers: int | None = None,
                     retries: int = 2, overwrite: bool = False, strict: bool = False,
                     progress: BatchProgress | None = None, **options) -> list[dict]:
    """Personalise every person of ``manifest`` into ``out/<person>/``, one Dask task each.

    Parameters
    ----------
    manifest : path or sequence of Person
        A CSV (columns :data:`MANIFEST_COLUMNS`, one row per scan), a folder of person
        folders (scans plus optional ``<scan>.lmk68.txt``), or :class:`Person` entries.
    out : path
        The batch folder: ``out/<person>/`` as ``facefit personalize`` writes it, plus
        ``batch.json``, ``batch.csv``, ``index.html`` and ``thumbnails/``. Workers write
        the person folders, so on a cluster it must be a path they share.
    client : distributed.Client or str, optional
        Where to run: ``None`` or ``"local"`` starts a ``LocalCluster`` of ``workers``
        single-threaded processes; a scheduler address (``"tcp://host:8786"``) or a
        ``Client`` uses that cluster, whose workers must read the scans at their paths.
    model : str
        Built-in model name or model file (the same for every person).
    units, neutral
        Defaults for people whose manifest rows give none (see :func:`facefit.personalize`).
    workers : int, optional
        Worker processes of a local cluster (default: the CPU count, at most one per person
        to do).
    retries : int
        Times a person's task is resubmitted after its worker died (on an existing cluster,
        on top of the scheduler's own ``distributed.scheduler.allowed-failures``).
    overwrite : bool
        Also write into an ``out`` (and person folders) that facefit did not create; only
        facefit's files are replaced.
    strict : bool
        A person whose fits look implausible (warnings) fails and gets no folder.
    progress : callable, optional
        ``progress(counts)`` while the batch runs (see :data:`BatchProgress`).
    **options
        Fields of :class:`facefit.fitting.personalize_options.PersonalizeOptions`, for everyone.

    Returns
    -------
    list of dict
        One row per person in manifest order, keyed by :data:`TABLE_COLUMNS`: ``status``
        is ``done``, ``skipped`` (finished by an earlier run), ``failed`` (``error`` says
        why) or ``interrupted``.

    Raises
    ------
    FacefitError
        Bad manifest, options, model or output folder (before any task runs).
    KeyboardInterrupt
        After cancelling the tasks and writing ``batch.json``: rerun to resume.
    """
    from facefit._options import check_subdivision
    from facefit.fitting.personalize_options import PersonalizeOptions

    opts = PersonalizeOptions.from_kwargs(**options)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise InvalidInputError(f"retries must be an integer >= 0, got {retries!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise InvalidInputError(f"workers must be an integer >= 1, got {workers!r}")
    people = read_batch_manifest(manifest, units=units, neutral=neutral)
    out = check_output_folder(out, marker=BATCH_JSON, overwrite=overwrite)
    face_model = cached_model(str(model))
    check_subdivision(face_model, opts.subdivide)
    if client is None or client == "local":
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise _missing_dask() from None

    previous = _previous_rows(out)
    rows = {p.name: _empty_row(p.name) for p in people}
    todo: list[Person] = []
    for person in people:
        report = finished_report(out / person.name, person, model_name=face_model.name,
                                 options=options, strict=strict)
        if report is None:
            todo.append(person)
            continue
        row = rows[person.name]
        row.update(headline_metrics(report), status="skipped")
        old = previous.get(person.name, {})
        for key in ("seconds", "cpu_seconds", "attempts", "peak_rss_mb", "worker"):
            row[key] = old.get(key, row[key])
    log.info("batch of %d people: %d finished earlier, %d to do", len(people),
             len(people) - len(todo), len(todo))
    header = {"facefit_batch": 1,
              "manifest": str(manifest) if isinstance(manifest, str | PathLike) else None,
              "model": str(model), "options": options_record(options), "strict": strict,
              "started": now()}

    def table() -> list[dict]:
        return [rows[p.name] for p in people]

    def prepare() -> BatchFolder:
        """OUT with its manifest, thumbnails of the finished people and the batch files."""
        out.mkdir(parents=True, exist_ok=True)
        folder = BatchFolder(out, header)
        folder.record(files=[BATCH_JSON, BATCH_CSV, INDEX_HTML],
                      dirs=[p.name for p in people])
        for person in people:
            if rows[person.name]["status"] != "skipped":
                continue
            if (out / THUMBNAILS / f"{person.name}.png").is_file():
                folder.thumbnails.add(person.name)
            else:
                folder.thumbnail(person.name)
        folder.write(table(), finished=not todo)
        return folder

    if not todo:
        prepare()
        if progress is not None:
            progress(_progress_counts(rows, running=0))
        return table()
    n_workers = workers or max(1, min(os.cpu_count() or 1, len(todo)))
    folder = None
    try:
        # the cluster first: an unreachable scheduler leaves no output behind
        with _terminate_as_exception(), _client(client, workers=n_workers) as dask_client:
            folder = prepare()
            _run(dask_client, todo, rows, folder, table, model=str(model),
                 overwrite=overwrite, strict=strict, options=options, retries=retries,
                 progress=progress)
    except BaseException:
        # The cluster is closed now. A person whose worker committed its folder just as
        # the batch stopped (before its result reached here) is done, not interrupted.
        if folder is not None:
            for person in todo:
                row = rows[person.name]
                if row["status"] != "interrupted":
                    continue
                report = finished_report(out / person.name, person, model_name=face_model.name,
                                         options=options, strict=strict)
                if report is not None:
                    row.update(headline_metrics(report), status="done")
            folder.write(table(), finished=False)
        raise
    finally:
        # after a local cluster is closed its killed workers' temporary folders can go
        if out.is_dir():
            _remove_temporaries(out, todo)
    return table()


def _progress_counts(rows: dict[str, dict], *, running: int) -> dict:
    counts = status_counts(list(rows.values()))
    return {"done": counts["done"], "skipped": counts["skipped"], "failed": counts["failed"],
            "running": running, "pending": counts["pending"] - running,
            "total": len(rows)}


def _run(client, todo: list[Person], rows: dict, folder: BatchFolder, table,
         *, model: str, overwrite: bool, strict: bool, options: dict, retries: int,
         progress: BatchProgress | None) -> None:
    """Submit one task per person, collect them, retry those whose worker died."""
    from distributed import wait

    out = folder.out
    tag = uuid.uuid4().hex[:8]
    futures: dict = {}  # future -> person

    def submit(person: Person) -> None:
        row = rows[person.name]
        row["attempts"] += 1
        key = f"personalize-{person.name}-{tag}-{row['attempts']}"
        future = client.submit(personalize_person, person, str(out / person.name),
                               model=model, overwrite=overwrite, strict=strict,
                               options=options, shared=str(out / SHARED_FILES),
                               thumbnail=str(out / THUMBNAILS / f"{person.name}.png"),
                               key=key, pure=False)
        futures[future] = person

    def running() -> int:
        try:
            busy = {k for keys in client.processing().values() for k in keys}
        except Exception:  # the scheduler is busy or gone: only the bar suffers
            return 0
        return sum(1 for f in futures if f.key in busy)

    for person in todo:
        submit(person)
    try:
        while futures:
            try:
                finished = wait(list(futures), timeout=0.5, return_when="FIRST_COMPLETED").done
            except TimeoutError:
                finished = ()
            for future in finished:
                person = futures.pop(future)
                row = rows[person.name]
                try:
                    outcome = future.result()
                    future.release()  # the scheduler may forget it
                except Exception as exc:  # the worker died or the task was lost
                    if row["attempts"] <= retries:
                        log.warning("%s: %s (attempt %d); retrying", person.name,
                                    _describe(exc), row["attempts"])
                        submit(person)
                        continue
                    outcome = {"status": "failed", "error": f"gave up after {row['attempts']} "
                                                            f"attempt(s): {_describe(exc)}"}
                row.update({k: v for k, v in outcome.items() if k in row})
                if outcome.get("shared"):
                    folder.record(files=[f"{SHARED_FILES}/{n}" for n in outcome["shared"]],
                                  dirs=[SHARED_FILES])
                if row["status"] == "done":
                    report = read_report(out / person.name)
                    if report is not None:
                        row.update(headline_metrics(report))
                    if outcome.get("thumbnail"):
                        folder.add_thumbnail(person.name)
                    else:  # the worker made none: try here
                        folder.thumbnail(person.name)
                    log.info("%s: done in %.1f s", person.name, row["seconds"])
                else:
                    log.warning("%s: failed (the error is in batch.csv)", person.name)
                folder.write(table(), finished=not futures)
            if progress is not None:
                progress(_progress_counts(rows, running=running()))
    except BaseException:
        # Ctrl-C, SIGTERM, a lost scheduler: stop the tasks, record where the batch stands.
        with contextlib.suppress(Exception):
            client.cancel(list(futures))
        for person in futures.values():
            rows[person.name]["status"] = "interrupted"
        folder.write(table(), finished=False)
        raise


def _remove_temporaries(out: Path, people: list[Person]) -> None:
    """Temporary folders of workers that were killed (their process is gone), and the
    temporary links a killed worker left in ``OUT/.facefit-shared``."""
    for person in people:
        remove_stale_temporaries(out / person.name)
        remove_stale_temporaries(out / THUMBNAILS / f"{person.name}.png")
    for link in (out / SHARED_FILES).glob(f".*.{TEMP_TAG}*"):
        with contextlib.suppress(OSError):
            if link.is_file() and not link.is_symlink():
                link.unlink()
    leftover = [p.name for p in out.glob(f".*.{TEMP_TAG}*")]
    if leftover:
        log.debug("temporary folders still in use: %s", ", ".join(leftover))


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__

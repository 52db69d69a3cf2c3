"""Personalise many people at once on Dask distributed, resumably (``facefit batch``).

One task per person runs :func:`facefit.personalize` on a Dask worker and writes
``OUT/<person>/`` with :func:`facefit.output.personalization.write_personalization`,
exactly as ``facefit personalize -o OUT/<person>`` does, and the person's thumbnail
``OUT/thumbnails/<person>.png`` (:mod:`facefit.batch.worker`). The client keeps
``OUT/batch.json``, ``OUT/batch.csv`` (one row per person: status, error, time, headline
metrics) and ``OUT/index.html`` (every report with its thumbnail) up to date as people
finish (:mod:`facefit.batch.index`); it reads no person's report but ``report.json``.

The manifest is either a CSV with the columns of :data:`MANIFEST_COLUMNS` (one row per
scan; relative paths are relative to the CSV's folder) or a folder of person folders,
each holding that person's scans and optionally ``<scan>.lmk68.txt``
(:mod:`facefit.batch.manifest`).

Safety and resumption (:mod:`facefit.batch.run`):

- a person whose folder is complete (its manifest lists ``report.json``, every file it
  lists is there, ``report.json`` is valid and names the same scans, model and options) is
  skipped (:func:`finished_report`);
- a person whose task raises records the error and does not stop the others; a task
  whose worker died (killed, out of memory) is resubmitted up to ``retries`` times;
- each person folder is assembled under a temporary name and renamed at the end
  (:func:`facefit._atomic.atomic_path`), so an interrupted batch leaves no half-written
  person folder; the temporary folders of killed workers are removed when the batch ends
  and by the next run;
- ``OUT`` itself is refused by the rules of :func:`facefit._atomic.check_output_folder`
  and lists what facefit wrote there in its ``.facefit-manifest.json``;
- the files every person folder has alike (``plotly.min.js``) are hard links to one copy
  in ``OUT/.facefit-shared/`` where the file system allows
  (:func:`facefit.batch.worker.share_identical_files`).

Dask is an optional dependency: ``pip install facefit[batch]``.
"""

from facefit.batch.index import TABLE_COLUMNS, THUMBNAIL_WIDTH, render_index, write_thumbnail
from facefit.batch.manifest import (
    BATCH_CSV,
    BATCH_JSON,
    INDEX_HTML,
    MANIFEST_COLUMNS,
    SHARED_FILES,
    THUMBNAILS,
    Person,
    read_batch_manifest,
)
from facefit.batch.reports import finished_report, headline_metrics
from facefit.batch.run import SINGLE_THREAD_ENV, BatchProgress, local_cluster, personalize_many
from facefit.batch.worker import peak_rss_mb, personalize_person, share_identical_files

__all__ = [
    "BATCH_CSV", "BATCH_JSON", "INDEX_HTML", "MANIFEST_COLUMNS", "SHARED_FILES",
    "SINGLE_THREAD_ENV", "TABLE_COLUMNS", "THUMBNAILS", "THUMBNAIL_WIDTH", "BatchProgress",
    "Person", "finished_report", "headline_metrics", "local_cluster", "peak_rss_mb",
    "personalize_many", "personalize_person", "read_batch_manifest", "render_index",
    "share_identical_files", "write_thumbnail",
]

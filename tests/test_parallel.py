"""Per-scan work on forked worker processes (facefit._parallel)."""

from __future__ import annotations

import logging
import os

import numpy as np
import pytest

from facefit._parallel import ForkedPool, fork_map, resolve_jobs
from facefit.errors import FileFormatError, InvalidInputError

PARENT = os.getpid()


class Unpicklable:
    """Workers inherit what ``func`` uses: this is never sent to them."""

    def __init__(self, scale):
        self.scale = scale
        self.handle = lambda x: x  # lambdas do not pickle

    def __reduce__(self):
        raise TypeError("not picklable")


def test_results_come_back_in_order_from_other_processes():
    state = Unpicklable(3.0)
    items = list(range(7))
    results = fork_map(lambda i: (os.getpid(), state.scale * np.full(2, i)), items, jobs=2)
    assert [r[1].tolist() for r in results] == [[3.0 * i] * 2 for i in items]
    assert PARENT not in {r[0] for r in results}  # the work ran in worker processes


def test_one_job_or_one_item_runs_here():
    assert fork_map(lambda i: os.getpid(), [0, 1], jobs=1) == [PARENT, PARENT]
    assert fork_map(lambda i: os.getpid(), [0], jobs=4) == [PARENT]
    assert fork_map(lambda i: i, [], jobs=2) == []


def test_a_worker_error_is_raised_here_with_its_file_and_problem():
    def load(i):
        if i == 2:
            raise FileFormatError(f"scan{i}.ply", "truncated")
        return i

    with pytest.raises(FileFormatError, match=r"^scan2\.ply: truncated$") as caught:
        fork_map(load, range(4), jobs=2)
    assert (caught.value.path, caught.value.problem) == ("scan2.ply", "truncated")


def test_a_worker_error_lets_the_other_workers_finish_their_tasks(tmp_path):
    # Terminating the workers on a task's error could hang the executor's shutdown for good
    # (1 run in 8 of a personalisation with an empty scan among good ones); they are left to
    # finish what they are doing instead. Item 1 is still running when item 0 fails.
    import time

    def work(i):
        if i == 0:
            raise FileFormatError("scan0.ply", "empty")
        time.sleep(0.3)
        (tmp_path / f"done{i}").touch()
        return i

    with pytest.raises(FileFormatError, match=r"scan0\.ply"):
        fork_map(work, range(2), jobs=2)
    assert (tmp_path / "done1").exists()


def test_the_parent_works_meanwhile_while_the_workers_run(tmp_path):
    # The workers wait for a file that only the parent's own work writes: the two overlap.
    import time

    def work(i):
        for _ in range(200):
            if (tmp_path / "parent").exists():
                return os.getpid(), i
            time.sleep(0.01)
        raise TimeoutError("the parent's work did not run while the workers ran")

    calls = []

    def meanwhile():
        calls.append(os.getpid())
        (tmp_path / "parent").touch()

    results = fork_map(work, range(3), jobs=2, meanwhile=meanwhile)
    assert calls == [PARENT]
    assert [i for _, i in results] == [0, 1, 2]
    assert PARENT not in {pid for pid, _ in results}


def test_the_parent_works_meanwhile_once_when_all_runs_here():
    order = []
    fork_map(order.append, [0, 1], jobs=1, meanwhile=lambda: order.append("parent"))
    assert order == ["parent", 0, 1]
    fork_map(order.append, [], jobs=2, meanwhile=lambda: order.append("again"))
    assert order[-1] == "again"


def test_an_error_of_the_parents_own_work_is_raised(tmp_path):
    def meanwhile():
        raise FileFormatError("scan1.ply", "unreadable")

    with pytest.raises(FileFormatError, match=r"scan1\.ply"):
        fork_map(lambda i: i, range(2), jobs=2, meanwhile=meanwhile)


def test_worker_log_records_reach_this_process(caplog):
    logger = logging.getLogger("facefit.test_parallel")

    def work(i):
        logger.info("item %d in %s", i, "worker" if os.getpid() != PARENT else "parent")
        return i

    with caplog.at_level(logging.INFO, logger="facefit.test_parallel"):
        fork_map(work, range(3), jobs=2)
    assert [r.getMessage() for r in caplog.records] == [f"item {i} in worker" for i in range(3)]


def test_a_dead_worker_makes_the_rest_run_here(caplog):
    def fragile(i):
        if i == 1 and os.getpid() != PARENT:
            os._exit(9)  # as if killed for memory
        return i * i

    done = []
    with caplog.at_level(logging.WARNING, logger="facefit._parallel"):
        assert fork_map(fragile, range(4), jobs=2, done=done.append) == [0, 1, 4, 9]
    assert "worker process died" in caplog.text
    assert done == [1, 2, 3, 4]


@pytest.mark.parametrize("jobs", [0, -1, 1.5, True, "2"])
def test_jobs_must_be_a_positive_integer(jobs):
    with pytest.raises(InvalidInputError, match="jobs must be a positive integer"):
        resolve_jobs(jobs, 3)


def test_jobs_are_capped_by_the_tasks():
    assert resolve_jobs(8, 3) == 3
    assert resolve_jobs(None, 1) == 1
    assert 1 <= resolve_jobs(None, 100) <= os.cpu_count()


def test_a_pool_keeps_its_workers_and_what_they_inherited():
    table = {"offset": 10.0}
    pool = ForkedPool(lambda x: (os.getpid(), table["offset"] + x), 2, tasks=4)
    with pool:
        table["offset"] = -1.0  # after the fork: the workers keep what they inherited
        first = pool.map([1.0, 2.0, 3.0, 4.0])
        second = pool.map(np.arange(4.0))
    assert [r[1] for r in first] == [11.0, 12.0, 13.0, 14.0]
    assert [r[1] for r in second] == [10.0, 11.0, 12.0, 13.0]
    workers = {r[0] for r in first + second}
    assert PARENT not in workers and len(workers) <= 2  # the same two processes throughout
    assert pool.map([5.0]) == [(PARENT, 4.0)]  # closed: runs here, with this process's state


def test_a_pool_of_one_job_runs_here():
    with ForkedPool(lambda x: os.getpid(), 1) as pool:
        assert pool.map([0, 1]) == [PARENT, PARENT]


def test_workers_that_cannot_start_leave_the_work_here(monkeypatch, caplog):
    import facefit._parallel as parallel

    class NoForks(parallel.ProcessPoolExecutor):
        def submit(self, *args, **kwargs):
            raise OSError("Resource temporarily unavailable")

    monkeypatch.setattr(parallel, "ProcessPoolExecutor", NoForks)
    with caplog.at_level(logging.WARNING, logger="facefit._parallel"):
        assert fork_map(lambda i: (os.getpid(), i), range(3), jobs=2) == [
            (PARENT, 0), (PARENT, 1), (PARENT, 2)]
    assert "could not start worker processes" in caplog.text


def test_the_environment_sets_the_default_jobs(monkeypatch):
    monkeypatch.setenv("FACEFIT_JOBS", "1")
    assert resolve_jobs(None, 8) == 1
    assert fork_map(lambda i: os.getpid(), [0, 1]) == [PARENT, PARENT]
    monkeypatch.setenv("FACEFIT_JOBS", "3")
    assert resolve_jobs(None, 8) == 3
    assert resolve_jobs(2, 8) == 2  # an explicit number wins


@pytest.mark.parametrize("value", ["0", "-2", "two", "1.5"])
def test_a_bad_environment_value_is_refused_naming_the_variable(monkeypatch, value):
    monkeypatch.setenv("FACEFIT_JOBS", value)
    with pytest.raises(InvalidInputError, match=f"FACEFIT_JOBS must be a positive integer, "
                                                f"got '{value}'"):
        resolve_jobs(None, 4)

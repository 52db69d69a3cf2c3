"""facefit batch / facefit.personalize_many on a real Dask LocalCluster (2 workers).

The bench people are personalised on two scans each with landmarks; tests about the
orchestration use few iterations and no subdivision (``FAST``), the comparison with
``facefit personalize`` uses the command's own defaults with ``--subdivide 0``.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from facefit.cli import app

if os.environ.get("FACEFIT_REQUIRE_BATCH"):
    import distributed  # noqa: F401  (CI: must be installed)
else:
    pytest.importorskip("distributed", reason="facefit[batch] (dask[distributed]) not installed")

from facefit._atomic import MANIFEST, TEMP_TAG, read_manifest
from facefit.batch import (
    SHARED_FILES,
    Person,
    finished_report,
    local_cluster,
    personalize_many,
    read_batch_manifest,
    share_identical_files,
)

FAST = {"pass1_iterations": 2, "unanchored_iterations": 2, "pass2_iterations": 1,
        "subdivide": 0}
#: (folder, scans) of the bench people used here; every scan has a .lmk68.txt.
PEOPLE = {"p011": ("bench/person011_0", ("neutral", "smile")),
          "d021": ("bench_default/dperson021_0", ("neutral", "brows"))}


def write_csv(path: Path, data: Path, people=PEOPLE, extra_rows=(), neutral=None) -> Path:
    """A manifest of ``people`` (``neutral``: person -> the neutral column's value)."""
    rows = [("person", "scan", "landmarks", "neutral")]
    for name, (folder, scans) in people.items():
        for scan in scans:
            rows.append((name, str(data / folder / f"{scan}.ply"),
                         str(data / folder / f"{scan}.lmk68.txt"),
                         (neutral or {}).get(name, "")))
    rows.extend(row + ("",) * (4 - len(row)) for row in extra_rows)
    with path.open("w", newline="") as handle:
        csv.writer(handle).writerows(rows)
    return path


def leftovers(out: Path) -> list[str]:
    return [p.name for p in out.rglob(f"*{TEMP_TAG}*")]


@pytest.fixture(scope="module")
def client():
    with local_cluster(2) as c:
        yield c


@pytest.fixture(scope="module")
def first_batch(shared_data, client, tmp_path_factory):
    """Two bench people and one whose scan is a truncated PLY, FAST options."""
    tmp = tmp_path_factory.mktemp("batch")
    broken = tmp / "broken.ply"
    broken.write_bytes((shared_data / "bench/person011_1/neutral.ply").read_bytes()[:4000])
    manifest = write_csv(tmp / "people.csv", shared_data, extra_rows=[("bad", "broken.ply", "")])
    out = tmp / "out"
    rows = personalize_many(manifest, out, client, **FAST)
    return manifest, out, rows


def test_batch_completes_and_records_the_failing_person(first_batch):
    _, out, rows = first_batch
    by_name = {r["person"]: r for r in rows}
    assert [r["person"] for r in rows] == ["p011", "d021", "bad"]
    for name in PEOPLE:
        row = by_name[name]
        assert row["status"] == "done" and row["error"] == "" and row["attempts"] == 1
        assert row["scans"] == 2 and row["peak_rss_mb"] > 50
        assert 0 < row["cpu_seconds"] < 1.5 * row["seconds"]  # one thread per worker
        # a generic fit is worse than the personalised one on the same scans
        assert 0 < row["personalized_rms_mm"] < row["generic_rms_mm"] < 10
        report = json.loads((out / name / "report.json").read_text())
        assert [Path(s["path"]).name for s in report["scans"]] == ["neutral.ply",
                                                                    PEOPLE[name][1][1] + ".ply"]
        assert (out / "thumbnails" / f"{name}.png").stat().st_size > 1000
        assert f"thumbnails/{name}.png" in read_manifest(out)["files"]  # (by the worker)
    bad = by_name["bad"]
    assert bad["status"] == "failed" and "broken.ply" in bad["error"]
    assert "truncated" in bad["error"]
    assert not (out / "bad").exists()  # no partial output for the failed person
    assert leftovers(out) == []
    with (out / "batch.csv").open() as handle:
        table = list(csv.DictReader(handle))
    assert [(t["person"], t["status"]) for t in table] == [("p011", "done"), ("d021", "done"),
                                                          ("bad", "failed")]
    assert float(table[0]["personalized_rms_mm"]) == pytest.approx(
        by_name["p011"]["personalized_rms_mm"], rel=1e-5)
    batch = json.loads((out / "batch.json").read_text())
    assert batch["finished"] and batch["counts"]["done"] == 2 and batch["counts"]["failed"] == 1
    index = (out / "index.html").read_text()
    for name in PEOPLE:
        assert f'href="{name}/report.html"' in index
        assert f'src="thumbnails/{name}.png"' in index
    assert 'href="bad/report.html"' not in index


def test_people_share_one_copy_of_plotly_js(first_batch):
    """Every person folder has its own plotly.min.js, the bytes personalize writes, as hard
    links to one copy in OUT/.facefit-shared (listed in OUT's manifest)."""
    from plotly.offline import get_plotlyjs

    _, out, _ = first_batch
    files = [out / name / "plotly.min.js" for name in PEOPLE]
    (copy,) = (out / SHARED_FILES).iterdir()
    assert copy.name.startswith("plotly.min-") and copy.suffix == ".js"
    for file in files:
        assert file.read_bytes() == get_plotlyjs().encode("utf-8")
        assert os.path.samefile(file, copy)
        assert "plotly.min.js" in read_manifest(file.parent)["files"]
    assert copy.stat().st_nlink == 1 + len(files)
    listed = read_manifest(out)
    assert f"{SHARED_FILES}/{copy.name}" in listed["files"] and SHARED_FILES in listed["dirs"]


def test_rerun_skips_finished_people_without_a_cluster(first_batch, shared_data, tmp_path):
    _, out, _ = first_batch
    before = {p: (out / p / "personalized.npz").stat().st_mtime_ns for p in PEOPLE}
    # Without the failed person nothing is left to do: the (unreachable) scheduler is
    # never contacted.
    ok_manifest = write_csv(tmp_path / "ok.csv", shared_data)
    rows = personalize_many(ok_manifest, out, "tcp://127.0.0.1:9", **FAST)
    assert [(r["person"], r["status"]) for r in rows] == [("p011", "skipped"),
                                                          ("d021", "skipped")]
    assert rows[0]["seconds"] > 0  # carried over from the first run's batch.json
    assert {p: (out / p / "personalized.npz").stat().st_mtime_ns for p in PEOPLE} == before


def test_rerun_retries_failed_and_redoes_changed_people(first_batch, client):
    manifest, out, _ = first_batch
    rows = personalize_many(manifest, out, client, **FAST)
    assert [r["status"] for r in rows] == ["skipped", "skipped", "failed"]
    report = out / "d021" / "report.json"
    report.write_text(report.read_text()[:100])  # damaged: d021 is not finished any more
    person = read_batch_manifest(manifest)[1]
    assert finished_report(out / "d021", person, model_name="default", options=FAST) is None
    rows = personalize_many(manifest, out, client, **FAST)
    assert [r["status"] for r in rows] == ["skipped", "done", "failed"]
    assert finished_report(out / "d021", person, model_name="default", options=FAST)
    # other options: not the same personalisation, so it is done again
    assert finished_report(out / "d021", person, model_name="default",
                           options=dict(FAST, pass2_iterations=2)) is None


def kill_worker_running(client, person: str, *, after: float) -> tuple[threading.Thread, list]:
    """A started thread that SIGKILLs the worker process running ``person``'s task
    ``after`` seconds into it (as an out-of-memory killer would); the pid goes in the list."""
    killed: list[int] = []

    def watch():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            for address, keys in client.processing().items():
                if any(f"-{person}-" in str(k) for k in keys):
                    time.sleep(after)
                    pid = client.run(os.getpid, workers=[address])[address]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
            time.sleep(0.05)

    thread = threading.Thread(target=watch)
    thread.start()
    return thread, killed


def test_killed_worker_is_retried(shared_data, client, tmp_path):
    folder, scans = PEOPLE["p011"]
    person = Person("p011", scans=tuple(str(shared_data / folder / f"{s}.ply") for s in scans),
                    landmarks=tuple(str(shared_data / folder / f"{s}.lmk68.txt")
                                    for s in scans))
    out = tmp_path / "out"
    killer, killed = kill_worker_running(client, "p011", after=1.0)  # well into the fit
    rows = personalize_many([person], out, client, retries=2, **FAST)
    killer.join()
    assert killed, "the task never ran"
    (row,) = rows
    assert row["status"] == "done" and row["attempts"] == 2, row
    assert str(killed[0]) not in row["worker"]
    assert finished_report(out / "p011", person, model_name="default", options=FAST)
    assert leftovers(out) == []


def test_no_retries_records_the_lost_worker(shared_data, client, tmp_path):
    """With --retries 0 a killed worker's person is reported failed, the others go on."""
    manifest = write_csv(tmp_path / "m.csv", shared_data)
    out = tmp_path / "out"
    killer, killed = kill_worker_running(client, "d021", after=0.0)
    rows = personalize_many(manifest, out, client, retries=0, **FAST)
    killer.join()
    assert killed
    assert rows[0]["status"] == "done"
    assert rows[1]["status"] == "failed" and "KilledWorker" in rows[1]["error"]
    assert not (out / "d021").exists() and leftovers(out) == []


def _person_folder(folder: Path, js: bytes) -> Path:
    folder.mkdir(parents=True)
    (folder / "plotly.min.js").write_bytes(js)
    (folder / "report.json").write_text("{}")
    return folder


def test_share_identical_files_links_and_falls_back_to_copies(tmp_path, monkeypatch):
    js = b"/* plotly */" * 1000
    shared = tmp_path / SHARED_FILES
    a, b, c = (_person_folder(tmp_path / n, js) for n in "abc")
    names = share_identical_files(a, shared)
    assert names == share_identical_files(b, shared) and len(names) == 1
    assert os.path.samefile(a / "plotly.min.js", b / "plotly.min.js")
    assert (shared / names[0]).stat().st_nlink == 3
    assert [p.name for p in shared.iterdir()] == names  # no temporary left
    # another plotly version: its own copy, never mixed up with the first
    other = _person_folder(tmp_path / "d", js + b"2")
    assert share_identical_files(other, shared) != names
    assert (other / "plotly.min.js").read_bytes() == js + b"2"
    # replacing one person's file (as facefit personalize -o rewriting the folder does,
    # by a rename) leaves the others' bytes alone
    (a / "new.js").write_bytes(b"changed")
    os.replace(a / "new.js", a / "plotly.min.js")
    assert (b / "plotly.min.js").read_bytes() == js
    # no hard links on this file system: the file stays a copy of its own, same bytes

    def no_links(*args, **kwargs):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_links)
    assert share_identical_files(c, shared) == []
    assert (c / "plotly.min.js").read_bytes() == js
    assert (c / "plotly.min.js").stat().st_nlink == 1
    assert sorted(p.name for p in c.iterdir()) == ["plotly.min.js", "report.json"]


def _arrays(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _numbers(value, prefix=""):
    """Flattened numbers of a report.json tree, without timings."""
    if isinstance(value, dict):
        for k, v in value.items():
            if k != "timings_s":
                yield from _numbers(v, f"{prefix}/{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _numbers(v, f"{prefix}/{i}")
    elif isinstance(value, int | float) and not isinstance(value, bool):
        yield prefix, float(value)
    else:
        yield prefix, value


def test_cli_batch_writes_what_personalize_writes(shared_data, tmp_path):
    """facefit batch (its own 2-worker LocalCluster) and facefit personalize, same options;
    the manifest's neutral column is personalize's --neutral."""
    manifest = write_csv(tmp_path / "people.csv", shared_data, neutral={"p011": "none"})
    runner = CliRunner()
    batch = runner.invoke(app, ["batch", str(manifest), "-o", str(tmp_path / "batch"),
                                "--workers", "2", "--subdivide", "0"])
    assert batch.exit_code == 0, batch.output
    assert "2 people: 2 done" in batch.output
    folder, scans = PEOPLE["p011"]
    args = [str(shared_data / folder / f"{s}.ply") for s in scans]
    for s in scans:
        args += ["--landmarks", str(shared_data / folder / f"{s}.lmk68.txt")]
    single = runner.invoke(app, ["personalize", *args, "-o", str(tmp_path / "single"),
                                 "--subdivide", "0", "--neutral", "none"])
    assert single.exit_code == 0, single.output
    a, b = tmp_path / "batch" / "p011", tmp_path / "single"
    files = sorted(p.relative_to(a).as_posix() for p in a.rglob("*"))
    assert files == sorted(p.relative_to(b).as_posix() for p in b.rglob("*"))
    assert MANIFEST in files
    for name in ("plotly.min.js", MANIFEST):  # (report.html holds the timings)
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    for name in ("personalized.npz", "identity.npz"):
        x, y = _arrays(a / name), _arrays(b / name)
        assert x.keys() == y.keys()
        for key in x:
            if x[key].dtype.kind == "f":
                np.testing.assert_allclose(x[key], y[key], rtol=0, atol=1e-9, err_msg=key)
            else:
                np.testing.assert_array_equal(x[key], y[key], err_msg=key)
    for ply in sorted((a / "fits").glob("*.ply")):
        mx = trimesh.load(ply, process=False)
        my = trimesh.load(b / "fits" / ply.name, process=False)
        np.testing.assert_allclose(mx.vertices, my.vertices, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(mx.faces, my.faces)
    rx = dict(_numbers(json.loads((a / "report.json").read_text())))
    ry = dict(_numbers(json.loads((b / "report.json").read_text())))
    assert not any(k.endswith("/designated_neutral") and v for k, v in rx.items())
    assert rx.keys() == ry.keys()
    for key, value in rx.items():
        if isinstance(value, float):
            assert value == pytest.approx(ry[key], rel=0, abs=1e-9), key
        else:
            assert value == ry[key], key


def test_ctrl_c_stops_cleanly_and_rerun_resumes(shared_data, tmp_path):
    """SIGINT to the command's process group (as a terminal's Ctrl-C) while the second of
    three people runs on one worker: exit 130, finished people kept, no half-written
    folder, and the rerun does the rest."""
    people = dict(PEOPLE, p011b=PEOPLE["p011"])
    manifest = write_csv(tmp_path / "people.csv", shared_data, people=people)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "facefit.cli", "batch", str(manifest), "-o", str(out),
           "--workers", "1", "--subdivide", "0"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if json.loads((out / "batch.json").read_text())["counts"]["done"] >= 1:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.1)
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, stdout + stderr
    assert "rerun the same command to resume" in stderr
    assert "Traceback" not in stderr
    table = json.loads((out / "batch.json").read_text())
    status = {r["person"]: r["status"] for r in table["people"]}
    assert status["p011"] == "done" and "interrupted" in status.values()
    for name, state in status.items():
        # a person folder is there whole (report.json valid) or not at all
        if state == "interrupted":
            assert not (out / name).exists()
    assert leftovers(out) == []
    rows = personalize_many(manifest, out, workers=2, subdivide=0)
    assert rows[0]["status"] == "skipped"
    assert all(r["status"] in ("skipped", "done") for r in rows)


def test_manifest_folder_and_errors(tmp_path, shared_data):
    people = tmp_path / "people"
    for name, (folder, scans) in PEOPLE.items():
        (people / name).mkdir(parents=True)
        for s in scans:
            for suffix in (".ply", ".lmk68.txt"):
                (people / name / f"{s}{suffix}").symlink_to(shared_data / folder / f"{s}{suffix}")
    (people / "d021" / "brows.lmk68.txt").unlink()  # optional
    (people / "d021" / "notes.json").write_text("{}")  # not a scan
    got = read_batch_manifest(people, units="mm")
    assert [p.name for p in got] == ["d021", "p011"]
    assert [Path(s).name for s in got[0].scans] == ["brows.ply", "neutral.ply"]
    assert got[0].landmarks[0] is None and got[0].landmarks[1].endswith("neutral.lmk68.txt")
    assert got[0].units == "mm" and got[0].neutral == "auto"

    def error(text: str) -> str:
        path = tmp_path / "m.csv"
        path.write_text(text)
        with pytest.raises(Exception) as info:
            read_batch_manifest(path)
        return str(info.value)

    assert "unknown column(s) 'expression'" in error("person,scan,expression\na,x.ply,1\n")
    assert "missing column(s) scan" in error("person,landmarks\na,x.txt\n")
    assert "line 3" in error("person,scan,units\na,x.ply,mm\na,y.ply,m\n")
    assert "line 2" in error("person,scan\n../up,x.ply\n")
    assert "lists no scans" in error("person,scan\n,\n")
    assert "units must be one of" in error("person,scan,units\na,x.ply,inch\n")
    # relative paths are relative to the CSV; per-person neutral and units
    path = tmp_path / "m.csv"
    path.write_text("person,scan,landmarks,neutral,units\n"
                    "a,s/one.ply,s/one.lmk68.txt,,\na,s/two.ply,,two,cm\n")
    (a,) = read_batch_manifest(path)
    assert a.scans == (str(tmp_path / "s/one.ply"), str(tmp_path / "s/two.ply"))
    assert a.landmarks == (str(tmp_path / "s/one.lmk68.txt"), None)
    assert (a.neutral, a.units) == ("two", "cm")


def test_cli_bad_input_is_one_line_and_no_output(tmp_path):
    runner = CliRunner()
    out = tmp_path / "out"
    for argv, expected in [
        (["batch", str(tmp_path / "missing.csv"), "-o", str(out)], "no such manifest"),
        (["batch", str(tmp_path), "-o", str(out), "--workers", "0"], "--workers must be"),
        (["batch", str(tmp_path), "-o", str(out), "--units", "inch"], "--units must be"),
        (["batch", str(tmp_path), "-o", str(out), "--retries", "-1"], "--retries must be"),
    ]:
        result = runner.invoke(app, argv)
        assert result.exit_code == 1, result.output
        assert expected in result.output and "Traceback" not in result.output
        assert len(result.output.strip().splitlines()) == 1, result.output
        assert not out.exists()

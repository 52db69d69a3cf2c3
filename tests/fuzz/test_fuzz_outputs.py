"""Fault injection: output paths, re-used output folders, signals during the write phase,
names read from files, and the remaining reproductions of issue 12.

The user's files must survive every case: facefit only removes files it wrote (listed in
the folder's ``.facefit-manifest.json``), refuses ``.``, ``/``, ``$HOME`` and folders or
files it did not create unless ``--overwrite``, and leaves no temporary folder behind.
"""

from __future__ import annotations

import json
import os
import signal
import textwrap

import numpy as np
import pytest
import trimesh
from _fuzz_helpers import (
    assert_process_refused,
    assert_refused,
    assert_unchanged,
    curves_csv,
    invoke,
    run_subprocess,
    snapshot,
    tiny_model,
)

from facefit._atomic import MANIFEST, OWNER_FILE, TEMP_TAG

pytestmark = pytest.mark.reliability

ANIMATE_FORMATS = {"glb": ("out.glb", []), "gltf": ("out.gltf", []),
                   "obj-seq": ("seq", ["--format", "obj-seq"]),
                   "ply-seq": ("seq", ["--format", "ply-seq"])}


@pytest.fixture
def user_folder(tmp_path):
    """``tmp_path/work`` holding the user's own files (and the inputs)."""
    work = tmp_path / "work"
    (work / "photos").mkdir(parents=True)
    (work / "photos" / "a.jpg").write_bytes(b"\xff\xd8 a photo")
    (work / "thesis.txt").write_text("do not delete")
    tiny_model().save(work / "m.npz")
    curves_csv(work / "c.csv", np.array([[0.1, 0.2, 0.3, 0.4], [0.5, 0.6, 0.7, 0.8]]))
    return work


def animate(work, output, fmt_args=(), *extra, env=None):
    return invoke(["animate", "-m", work / "m.npz", "-w", work / "c.csv", "-o", output,
                   *fmt_args, *extra], cwd=work, env=env)


# ------------------------------------------------------------------ refusals
@pytest.mark.parametrize("fmt", ["obj-seq", "ply-seq"])
@pytest.mark.parametrize("target", [".", "..", "/", "$HOME", "photos", "thesis.txt",
                                    "thesis.txt/seq"])
def test_sequence_output_refused(user_folder, fmt, target):
    home = user_folder / "photos"
    output = {"$HOME": home}.get(target, target)
    before = snapshot(user_folder.parent)
    result = animate(user_folder, output, ANIMATE_FORMATS[fmt][1], env={"HOME": str(home)})
    assert_refused(result, str(output) if target != "$HOME" else "photos")
    assert_unchanged(user_folder.parent, before)


@pytest.mark.parametrize("case", ["user_file", "folder_named_glb", "bin_folder", "user_bin",
                                  "parent_is_file", "symlink_to_folder"])
def test_gltf_output_refused(user_folder, case):
    output = user_folder / "out.gltf"
    if case == "user_file":
        output = user_folder / "thesis.txt.glb"
        output.write_text("mine")
    elif case == "folder_named_glb":
        output = user_folder / "out.glb"
        output.mkdir()
        (output / "keep").write_text("x")
    elif case == "bin_folder":
        (user_folder / "out.bin").mkdir()
        (user_folder / "out.bin" / "keep").write_text("x")
    elif case == "user_bin":
        (user_folder / "out.bin").write_bytes(b"my buffer")
    elif case == "parent_is_file":
        output = user_folder / "thesis.txt" / "out.glb"
    elif case == "symlink_to_folder":
        output = user_folder / "link.glb"
        output.symlink_to(user_folder / "photos")
    before = snapshot(user_folder)
    result = animate(user_folder, output)
    assert_refused(result)
    assert_unchanged(user_folder, before)


@pytest.mark.parametrize("command", ["personalize", "track", "demo"])
@pytest.mark.parametrize("target", [".", "/", "$HOME", "photos", "thesis.txt",
                                    "thesis.txt/out"])
def test_fit_output_refused_before_the_fit(user_folder, fuzz_inputs, command, target):
    """Checked before any model or scan is loaded, so these fail in milliseconds."""
    home = user_folder / "photos"
    output = {"$HOME": home}.get(target, target)
    args = {"personalize": ["personalize", fuzz_inputs["face"]],
            "track": ["track", fuzz_inputs["face"], "--model", "default"],
            "demo": ["demo", "--quick"]}[command]
    before = snapshot(user_folder.parent)
    result = invoke([*args, "-o", output], cwd=user_folder, env={"HOME": str(home)})
    assert_refused(result)
    assert_unchanged(user_folder.parent, before)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores folder permissions")
def test_read_only_location_refused_before_the_fit(user_folder, fuzz_inputs):
    locked = user_folder / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        result = invoke(["personalize", fuzz_inputs["face"], "-o", locked / "out"])
        assert_refused(result, "cannot write")
    finally:
        locked.chmod(0o755)


@pytest.mark.parametrize("entries", [["../thesis.txt"], ["/etc/hostname"],
                                     ["frame_00000.obj", "../../x"], "not a list"])
def test_forged_manifest_proves_nothing(user_folder, entries):
    """A manifest naming paths outside its folder is not facefit's: the folder is refused
    and nothing outside (or inside) it is touched."""
    seq = user_folder / "seq"
    seq.mkdir()
    (seq / "notes.txt").write_text("mine")
    (seq / MANIFEST).write_text(json.dumps({"facefit_output": 1, "files": entries}))
    before = snapshot(user_folder)
    result = animate(user_folder, seq, ["--format", "obj-seq"])
    assert_refused(result, "seq")
    assert_unchanged(user_folder, before)


def test_other_kind_of_facefit_output_refused(user_folder):
    seq = user_folder / "seq"
    seq.mkdir()
    (seq / "coefficients.csv").write_text("frame\n")
    (seq / MANIFEST).write_text(json.dumps({"facefit_output": 1,
                                            "files": ["coefficients.csv"]}))
    before = snapshot(user_folder)
    assert_refused(animate(user_folder, seq, ["--format", "ply-seq"]), "another kind")
    assert_unchanged(user_folder, before)


# ------------------------------------------------------------------ re-use
@pytest.mark.parametrize("fmt", ["obj-seq", "ply-seq"])
def test_reused_sequence_folder_keeps_user_files(user_folder, fmt):
    seq = user_folder / "seq"
    curves_csv(user_folder / "c.csv", np.full((3, 4), 0.5))
    assert animate(user_folder, seq, ["--format", fmt]).exit_code == 0
    (seq / "my_notes.txt").write_text("mine")
    (seq / "sub").mkdir()
    (seq / "sub" / "x.bin").write_bytes(b"mine too")
    curves_csv(user_folder / "c.csv", np.full((2, 4), 0.25))  # one frame fewer
    result = animate(user_folder, seq, ["--format", fmt])
    assert result.exit_code == 0, result.output
    suffix = fmt.split("-")[0]
    assert sorted(p.name for p in seq.iterdir()) == sorted(
        [MANIFEST, "my_notes.txt", "sub", "sequence.json", f"frame_00000.{suffix}",
         f"frame_00001.{suffix}"])  # the stale third frame (facefit's) is gone
    assert (seq / "sub" / "x.bin").read_bytes() == b"mine too"
    manifest = json.loads((seq / MANIFEST).read_text())
    assert "my_notes.txt" not in manifest["files"]


def test_overwrite_writes_into_a_user_folder_and_removes_nothing(user_folder):
    photos = user_folder / "photos"
    (photos / "frame_00000.obj").write_text("the user's own frame")
    result = animate(user_folder, photos, ["--format", "obj-seq"], "--overwrite")
    assert result.exit_code == 0, result.output
    assert (photos / "a.jpg").read_bytes() == b"\xff\xd8 a photo"
    assert (photos / "frame_00000.obj").read_text().startswith("v ")  # replaced, as asked
    assert (photos / "sequence.json").is_file()
    # a second run without --overwrite is now allowed (facefit wrote a manifest) and still
    # keeps the photo
    assert animate(user_folder, photos, ["--format", "obj-seq"]).exit_code == 0
    assert (photos / "a.jpg").is_file()


def test_gltf_rerun_replaces_its_own_pair(user_folder):
    output = user_folder / "out.gltf"
    assert animate(user_folder, output).exit_code == 0
    before = (user_folder / "out.bin").stat().st_mtime_ns
    result = animate(user_folder, output)
    assert result.exit_code == 0, result.output
    assert (user_folder / "out.bin").stat().st_mtime_ns != before


# ------------------------------------------------------------------ signals
SIGNAL_SNIPPET = textwrap.dedent("""
    import os, signal, sys
    from facefit.animation import sequences
    from facefit.cli import app
    original = sequences._ply_bytes
    calls = []
    def killing(*args):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), getattr(signal, sys.argv[1]))
        return original(*args)
    sequences._ply_bytes = killing
    app(sys.argv[2:])
""")


def _temporaries(folder):
    return [p for p in folder.iterdir() if TEMP_TAG in p.name]


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_signal_during_write_leaves_nothing(user_folder, sig):
    before = snapshot(user_folder)
    proc = run_subprocess([sig, "animate", "-m", user_folder / "m.npz", "-w",
                           user_folder / "c.csv", "-o", user_folder / "seq", "--format",
                           "ply-seq"], code=SIGNAL_SNIPPET, cwd=user_folder)
    assert proc.returncode in (128 + signal.SIGTERM, 130, 1), proc.stderr
    assert "Traceback" not in proc.stderr or sig == "SIGINT"
    assert not _temporaries(user_folder)
    assert_unchanged(user_folder, before)


def test_sigkill_leftover_is_removed_by_the_next_run(user_folder):
    proc = run_subprocess(["SIGKILL", "animate", "-m", user_folder / "m.npz", "-w",
                           user_folder / "c.csv", "-o", user_folder / "seq", "--format",
                           "ply-seq"], code=SIGNAL_SNIPPET, cwd=user_folder)
    assert proc.returncode == -signal.SIGKILL
    left = _temporaries(user_folder)
    assert len(left) == 1 and (left[0] / OWNER_FILE).is_file()
    # a look-alike that facefit cannot prove is its own (no owner file / a live process)
    foreign = user_folder / f".seq.{TEMP_TAG}foreign"
    foreign.mkdir()
    (foreign / "seq").write_text("not facefit's")
    alive = user_folder / f".seq.{TEMP_TAG}alive"
    alive.mkdir()
    (alive / OWNER_FILE).write_text(json.dumps({"facefit_tmp": 1, "pid": os.getpid(),
                                                "host": os.uname().nodename}))
    result = animate(user_folder, user_folder / "seq", ["--format", "ply-seq"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in _temporaries(user_folder)) == sorted([foreign.name,
                                                                        alive.name])
    assert (user_folder / "seq" / "sequence.json").is_file()


def test_sigterm_inside_atomic_folder_write(tmp_path):
    code = textwrap.dedent("""
        import os, signal, sys
        from pathlib import Path
        from facefit._atomic import atomic_path
        with atomic_path(Path(sys.argv[1]) / "out") as tmp:
            (tmp / "fits").mkdir(parents=True)
            (tmp / "personalized.npz").write_bytes(b"half")
            os.kill(os.getpid(), signal.SIGTERM)
    """)
    proc = run_subprocess([tmp_path], code=code)
    assert proc.returncode == 128 + signal.SIGTERM, proc.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("moment", ["creating", "removing"])
def test_ctrl_c_while_the_temporary_folder_is_made_or_removed_leaves_nothing(tmp_path,
                                                                            moment):
    # a Ctrl-C that landed inside the temporary folder's own bookkeeping (found by the
    # batch's Ctrl-C test under load: `.batch.json.facefit-tmp-*` left behind)
    code = textwrap.dedent("""
        import os, shutil, signal, sys, tempfile
        from pathlib import Path
        from facefit._atomic import atomic_path
        moment = sys.argv[2]
        real_mkdtemp, real_rmtree = tempfile.mkdtemp, shutil.rmtree
        def mkdtemp(*args, **kwargs):
            made = real_mkdtemp(*args, **kwargs)
            if moment == "creating":
                os.kill(os.getpid(), signal.SIGINT)  # after the folder exists
            return made
        def rmtree(path, *args, **kwargs):
            if moment == "removing":
                os.kill(os.getpid(), signal.SIGINT)  # before it is gone
            return real_rmtree(path, *args, **kwargs)
        tempfile.mkdtemp, shutil.rmtree = mkdtemp, rmtree
        try:
            with atomic_path(Path(sys.argv[1]) / "batch.json") as tmp:
                tmp.write_text("{}")
        except KeyboardInterrupt:
            sys.exit(130)
    """)
    proc = run_subprocess([tmp_path, moment], code=code)
    assert proc.returncode == 130, proc.stderr
    # interrupted while removing, the write itself had finished and stays
    assert [p.name for p in tmp_path.iterdir()] == ([] if moment == "creating"
                                                     else ["batch.json"])


# ------------------------------------------------------------------ names from files
def test_names_read_from_files_never_become_paths(tmp_path):
    """Model name, expression names and frame labels with '../' and '/' stay text."""
    work = tmp_path / "work"
    work.mkdir()
    names = ["../../evil", "/tmp/evil2", "..", "a/b"]
    tiny_model(names, metadata={"name": "../../../escape"}).save(work / "m.npz")
    path = curves_csv(work / "c.csv", np.array([[0.2, 0.4, 0.6, 0.8]]), names=names)
    text = path.read_text().replace("f000,", "../../frame,")
    path.write_text(text)
    before = snapshot(tmp_path)
    for fmt, args in (("seq", ["--format", "obj-seq"]), ("out.glb", [])):
        result = invoke(["animate", "-m", work / "m.npz", "-w", path, "-o", work / fmt,
                         *args], cwd=work)
        assert result.exit_code == 0, result.output
    assert_unchanged(tmp_path, before, allowed=("work/seq", "work/out.glb"))
    assert sorted(p.name for p in (work / "seq").iterdir()) == [
        MANIFEST, "frame_00000.obj", "sequence.json"]


# ------------------------------------------------------------------ issue reproductions
def test_issue_animate_obj_seq_into_photos(user_folder):
    before = snapshot(user_folder)
    assert_refused(animate(user_folder, "photos/", ["--format", "obj-seq"]), "photos")
    assert_unchanged(user_folder, before)


def test_issue_gltf_never_deletes_bin_folder(user_folder):
    (user_folder / "scene.bin").mkdir()
    (user_folder / "scene.bin" / "mine.txt").write_text("x")
    before = snapshot(user_folder)
    assert_refused(animate(user_folder, "scene.gltf"), "scene.bin")
    assert_unchanged(user_folder, before)


def test_issue_personalize_into_cwd(user_folder, fuzz_inputs):
    before = snapshot(user_folder)
    assert_refused(invoke(["personalize", fuzz_inputs["face"], "-o", "."], cwd=user_folder),
                   "current folder")
    assert_unchanged(user_folder, before)


def test_issue_ply_seq_into_cwd(user_folder):
    before = snapshot(user_folder)
    assert_refused(animate(user_folder, ".", ["--format", "ply-seq"]), "current folder")
    assert_unchanged(user_folder, before)


def test_issue_malicious_pickle_segfault(tmp_path):
    class Crafted:
        def __reduce__(self):
            return (np.ndarray, ((10, 3), np.dtype("O"), b"A" * 240))

    import pickle

    path = tmp_path / "g.pkl"
    path.write_bytes(pickle.dumps({"v_template": Crafted(), "shapedirs": Crafted(),
                                   "f": Crafted()}, protocol=2))
    assert_process_refused(run_subprocess(["info", path]), "g.pkl")


GARBAGE = {
    "sphere": lambda: trimesh.creation.icosphere(subdivisions=4, radius=100.0),
    "cube": lambda: trimesh.creation.box(extents=(180.0, 180.0, 180.0)).subdivide().subdivide(),
    "plane": lambda: trimesh.Trimesh(*_grid(200.0)),
    "triangle": lambda: trimesh.Trimesh([[0, 0, 0], [150.0, 0, 0], [0, 150.0, 0]], [[0, 1, 2]]),
}


def _grid(size, n=40):
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    v = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    f = np.r_[np.c_[i, i + 1, i + n], np.c_[i + 1, i + n + 1, i + n]]
    return v, f


@pytest.mark.parametrize("shape", sorted(GARBAGE))
def test_issue_garbage_is_not_personalised(tmp_path, shape):
    path = tmp_path / f"{shape}.ply"
    GARBAGE[shape]().export(path)
    before = snapshot(tmp_path)
    result = invoke(["personalize", path, "-o", tmp_path / "out", "--subdivide", "0"])
    assert_refused(result, f"{shape}.ply")
    assert_unchanged(tmp_path, before)


def test_issue_track_rejects_a_sphere(tmp_path):
    path = tmp_path / "sphere.ply"
    GARBAGE["sphere"]().export(path)
    before = snapshot(tmp_path)
    result = invoke(["track", path, "--model", "default", "-o", tmp_path / "out"])
    assert_refused(result, "sphere.ply")
    assert_unchanged(tmp_path, before)

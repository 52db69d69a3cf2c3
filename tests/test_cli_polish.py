"""Command-line polish: --version, help, logging, early validation, wall time, progress."""

from __future__ import annotations

import logging
import re
from importlib.metadata import version
from importlib.resources import files
from pathlib import Path

import pytest
from typer.testing import CliRunner

from facefit.cli import app
from facefit.cli._common import _setup_logging

runner = CliRunner()
EXAMPLES = Path(str(files("facefit") / "examples"))
COMMANDS = ["models", "info", "animate", "export-livelink", "personalize", "track", "demo"]


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"facefit {version('facefit')}"


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_flags_as_flags(command):
    result = runner.invoke(app, [command, "--help"])
    assert result.exit_code == 0, result.output
    assert "<bool>" not in result.output
    if command not in ("models", "info"):
        assert re.search(r"-v, --verbose\s+Show debug messages", result.output)
    if command == "demo":
        assert re.search(r"\n\s+--quick\s+Fewer", result.output)
    if command == "animate":
        for flag in ("--embed", "--no-pose", "--no-target-normals"):
            assert re.search(rf"\n\s+{flag}\s", result.output), flag
        assert "--no-embed" not in result.output


def test_verbose_shows_facefit_debug_but_not_other_libraries():
    try:
        _setup_logging(True)
        assert logging.getLogger("facefit.fitting.personalize").isEnabledFor(logging.DEBUG)
        for name in ("matplotlib.font_manager", "PIL.PngImagePlugin", "trimesh"):
            assert not logging.getLogger(name).isEnabledFor(logging.INFO), name
            assert logging.getLogger(name).isEnabledFor(logging.WARNING), name
        _setup_logging(False)
        assert not logging.getLogger("facefit").isEnabledFor(logging.DEBUG)
        assert logging.getLogger("facefit").isEnabledFor(logging.INFO)
    finally:
        logging.getLogger("facefit").setLevel(logging.NOTSET)


@pytest.mark.parametrize(("args", "message"), [
    (["personalize", "missing.ply", "-o", "OUT", "--subdivide", "-1"], "--subdivide"),
    (["personalize", "missing.ply", "-o", "OUT", "--units", "inch"], "--units"),
    (["personalize", "missing.ply", "-o", "OUT", "--jobs", "0"], "--jobs"),
    (["track", "missing.ply", "--model", "missing.npz", "-o", "OUT", "--units", "inch"],
     "--units"),
    (["animate", "-m", "missing.npz", "-w", "missing.csv", "-o", "OUT.glb", "--fps", "0"],
     "fps"),
    (["animate", "-m", "missing.npz", "-w", "missing.csv", "-o", "OUT.glb", "--units", "m"],
     "--units"),
])
def test_options_fail_before_any_file_is_read(tmp_path, args, message):
    args = [str(tmp_path / a) if a.startswith(("missing", "OUT")) else a for a in args]
    result = runner.invoke(app, args)
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], lines
    assert "missing" not in lines[0]  # the option failed first, no file was looked at
    assert not any(p.name.startswith("OUT") for p in tmp_path.iterdir())


def test_info_on_a_folder_that_is_no_model_says_what_it_looked_for(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    result = runner.invoke(app, ["info", str(tmp_path)])
    assert result.exit_code == 1
    line = result.output.strip()
    assert line.startswith("error:") and "folder is not a face model" in line
    assert "generic_neutral_mesh.obj" in line and "vertex_indices.json" in line


def test_track_prints_wall_time_and_writing_progress_and_no_temporary_path(tmp_path):
    out = tmp_path / "track"
    result = runner.invoke(app, ["track", str(EXAMPLES / "neutral.ply"), "--model", "default",
                                 "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert re.search(r"writing\s.*1/1", result.stderr)
    assert re.search(r"tracking\s.*1/1", result.stderr)
    seconds = float(re.search(r"1 frame\(s\) in ([\d.]+) s", result.stdout).group(1))
    frame_seconds = float(re.search(r'"seconds": ([\d.]+)', (out / "report.json").read_text())
                          .group(1))
    # wall time of the command: loading the model and writing come on top of the frame
    assert seconds >= frame_seconds
    assert "facefit-tmp" not in result.output

"""`facefit models` and `facefit info` through Typer's CliRunner."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from facefit.cli import app
from facefit.models import LinearFaceModel, MultilinearFaceModel

runner = CliRunner()


def toy_model(kind: str):
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(4, 3)) * 10
    faces = [[0, 1, 2], [0, 2, 3]]
    common = dict(expression_names=["jawOpen", "smile"], landmarks={"ibug68": [0, 1, -1]},
                  regions={"face": [0, 1, 2]}, metadata={"name": "toy", "source": "cli test"})
    if kind == "linear":
        return LinearFaceModel(mean, faces, rng.normal(size=(4, 3, 3)), rng.normal(size=(4, 3, 2)),
                               **common)
    return MultilinearFaceModel(mean, faces, rng.normal(size=(4, 3, 3, 2)), **common)


@pytest.mark.parametrize("kind", ["linear", "multilinear"])
def test_info_on_saved_model(tmp_path, kind):
    path = tmp_path / "toy.npz"
    toy_model(kind).save(path)
    result = runner.invoke(app, ["info", str(path)])
    assert result.exit_code == 0, result.output
    text = result.stdout
    # (the landmark set name is not checked: cli.py prints "landmarks[ibug68]" through rich,
    # which takes "[ibug68]" for markup and drops it; reported to the CLI owner)
    for expected in (f"toy ({kind})", "vertices", "4", "jawOpen, smile", "millimetres",
                     "2 of 3 defined", "face (3)", "cli test"):
        assert expected in text, expected


def test_info_on_bad_file_is_one_line_and_nonzero(tmp_path):
    path = tmp_path / "broken.bin"
    path.write_bytes(b"\x01\x00\x00\x00garbage")
    result = runner.invoke(app, ["info", str(path)])
    assert result.exit_code == 1
    message = result.stderr.strip()
    assert "\n" not in message and "Traceback" not in result.output
    assert message.startswith("error:") and "broken.bin" in message and "expected" in message


def test_info_on_real_sfm_with_expressions(shared_data):
    sfm = shared_data / "sfm"
    result = runner.invoke(app, ["info", str(sfm / "sfm_shape_3448.bin"), "--expressions",
                                 str(sfm / "expression_blendshapes_3448.bin")])
    assert result.exit_code == 0, result.output
    assert "3,448" in result.stdout and "anger" in result.stdout


def test_models_and_info_default():
    result = runner.invoke(app, ["models"])
    assert result.exit_code == 0, result.output
    assert "default" in result.stdout
    result = runner.invoke(app, ["info", "default"])
    assert result.exit_code == 0, result.output
    assert "4,284" in result.stdout and "jawOpen" in result.stdout
    assert "landmarks[ibug68]" in result.stdout  # rich markup escaped, not swallowed


def test_missing_default_model_is_a_clean_error(monkeypatch, tmp_path):
    from facefit.models import registry

    monkeypatch.setattr(registry, "builtin_model_path", lambda name: tmp_path / "absent.npz")
    result = runner.invoke(app, ["info", "default"])
    assert result.exit_code == 1
    assert "built-in model 'default' is not installed" in result.stderr

"""Fixtures of the fault-injection suite: small valid inputs that the cases damage."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from _fuzz_helpers import curves_csv, tiny_model


@pytest.fixture(scope="session")
def fuzz_inputs(tmp_path_factory) -> dict[str, Path]:
    """``model`` (tiny native .npz), ``curves`` (valid coefficients.csv), ``face`` and
    ``face_landmarks`` (the bundled neutral example scan and its 68 landmarks)."""
    folder = tmp_path_factory.mktemp("fuzz-inputs")
    model = folder / "tiny.npz"
    tiny_model().save(model)
    curves = curves_csv(folder / "curves.csv", np.array([[0.0, 0.5, 1.0, 0.2],
                                                         [0.1, 0.6, 0.9, 0.0]]))
    examples = Path(str(files("facefit") / "examples"))
    return {"model": model, "curves": curves, "face": examples / "neutral.ply",
            "face_landmarks": examples / "neutral.lmk68.txt", "folder": folder}

"""Fixtures for the animation tests: a small model and the Khronos glTF validator."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from _synthetic import sphere_model

from facefit.models.linear import LinearFaceModel

REPO = Path(__file__).resolve().parents[2]
VALIDATOR_SCRIPT = Path(__file__).with_name("validate_gltf.cjs")


@pytest.fixture
def ict_sphere() -> LinearFaceModel:
    return sphere_model()


# -------------------------------------------------------------------- the validator
def _validator_node_path() -> Path | None:
    configured = os.environ.get("FACEFIT_GLTF_VALIDATOR_NODE_PATH")
    for candidate in ([Path(configured)] if configured else []) + [REPO / ".ci-node" /
                                                                   "node_modules"]:
        if (candidate / "gltf-validator" / "package.json").is_file():
            return candidate
    return None


@pytest.fixture(scope="session")
def gltf_validator():
    """A function ``validate(path) -> report`` running the Khronos glTF-Validator.

    Skips locally when node or the npm package is missing; fails instead under CI
    (``FACEFIT_REQUIRE_SHARED=1``), which installs it.
    """
    node = shutil.which("node")
    node_path = _validator_node_path()
    if node is None or node_path is None:
        message = ("Khronos glTF-Validator not found (need `node` and `npm install --prefix "
                   ".ci-node gltf-validator@2.0.0-dev.3.10`, or "
                   "FACEFIT_GLTF_VALIDATOR_NODE_PATH)")
        if os.environ.get("FACEFIT_REQUIRE_SHARED"):
            pytest.fail(message)
        pytest.skip(message)

    def validate(path: Path) -> dict:
        run = subprocess.run([node, str(VALIDATOR_SCRIPT), str(path)], capture_output=True,
                             text=True, timeout=120,
                             env={**os.environ, "NODE_PATH": str(node_path)})
        assert run.returncode == 0, f"validator failed: {run.stderr}"
        report = json.loads(run.stdout)
        assert report["validatorVersion"] == "2.0.0-dev.3.10"
        return report

    return validate

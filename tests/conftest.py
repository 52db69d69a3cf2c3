"""Shared fixtures: where the shared test data lives.

Tests that need ``../shared/data`` use the ``shared_data`` fixture. Locally they skip with a
reason when the folder is absent; CI sets ``FACEFIT_REQUIRE_SHARED=1`` so that a missing
folder fails instead of silently skipping.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_root() -> Path:
    return Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``<shared>/data``; skips (or fails under CI) when it is not there."""
    data = shared_root() / "data"
    if not data.is_dir():
        message = f"shared test data not found at {data} (set FACEFIT_SHARED)"
        if os.environ.get("FACEFIT_REQUIRE_SHARED"):
            pytest.fail(message)
        pytest.skip(message)
    return data

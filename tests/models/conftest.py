"""Small synthetic models shared by the model-layer tests."""

from __future__ import annotations

import numpy as np
import pytest

from facefit.models import CoefficientPrior, LinearFaceModel, MultilinearFaceModel


def grid_mesh(nx: int = 5, ny: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A bumpy ``nx × ny`` vertex grid in mm and its ``2 (nx-1)(ny-1)`` triangles."""
    x, y = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="xy")
    vertices = np.stack([10 * x.ravel(), 10 * y.ravel(), np.sin(x.ravel()) * np.cos(y.ravel())], 1)
    ids = np.arange(nx * ny).reshape(ny, nx)
    a, b = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel()
    c, d = ids[1:, 1:].ravel(), ids[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, faces


def model_extras(n: int) -> dict:
    return dict(
        landmarks={"ibug68": np.r_[np.arange(5), -1], "few": np.array([0, n - 1])},
        regions={"face": np.arange(0, n, 2), "lips": np.array([1, 2, 6, 7])},
        metadata={"name": "toy", "source": "unit test", "nested": {"a": [1, 2.5]}},
    )


@pytest.fixture
def linear_model() -> LinearFaceModel:
    rng = np.random.default_rng(1)
    mean, faces = grid_mesh()
    n = len(mean)
    return LinearFaceModel(
        mean, faces, rng.normal(size=(n, 3, 4)), rng.normal(size=(n, 3, 3)),
        expression_names=["jawOpen", "smile", "blink"],
        identity_prior=CoefficientPrior.gaussian([3.0, 2.0, 1.0, 0.5]),
        identity=rng.normal(size=4), **model_extras(n),
    )


@pytest.fixture
def multilinear_model() -> MultilinearFaceModel:
    rng = np.random.default_rng(2)
    mean, faces = grid_mesh()
    n = len(mean)
    return MultilinearFaceModel(
        mean, faces, rng.normal(size=(n, 3, 4, 3)),
        expression_names=["jawOpen", "smile", "blink"],
        neutral_expression=[1.0, 0.2, -0.3], identity=rng.normal(size=4), **model_extras(n),
    )


@pytest.fixture(params=["linear", "multilinear"])
def any_model(request, linear_model, multilinear_model):
    return linear_model if request.param == "linear" else multilinear_model


@pytest.fixture
def grid():
    """The :func:`grid_mesh` function, for tests that build their own models."""
    return grid_mesh

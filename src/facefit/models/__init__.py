"""Face model classes and loaders.

``load_model(name_or_path, **options)`` is the one entry point: it accepts a built-in name
(``"default"``) or a path to any supported format and returns a :class:`FaceModel`.
"""

from facefit.models.base import FaceModel
from facefit.models.coefficients import CoefficientPrior
from facefit.models.linear import LinearFaceModel
from facefit.models.multilinear import MultilinearFaceModel, hosvd_model
from facefit.models.registry import BUILTIN_MODELS, load_model

__all__ = [
    "BUILTIN_MODELS",
    "CoefficientPrior",
    "FaceModel",
    "LinearFaceModel",
    "MultilinearFaceModel",
    "hosvd_model",
    "load_model",
]

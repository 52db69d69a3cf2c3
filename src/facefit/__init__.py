"""facefit: personalise statistical 3D face models to real scans, then track and animate.

Public API::

    import facefit
    model = facefit.load_model("default")
    result = facefit.personalize(model, ["neutral.ply", "smile.ply"])
    result.model.save("me.npz")
    frames = facefit.track(result.model, ["frame0001.ply", ...])
    video = facefit.track_video(result.model, "take.mp4")   # facefit[video]
"""

from typing import TYPE_CHECKING

from facefit.errors import FacefitError, FileFormatError, FittingError, InvalidInputError

if TYPE_CHECKING:
    from facefit.models import FaceModel, LinearFaceModel, MultilinearFaceModel, load_model

__version__ = "0.1.0"

__all__ = [
    "FaceModel",
    "FacefitError",
    "FileFormatError",
    "FittingError",
    "InvalidInputError",
    "LinearFaceModel",
    "MultilinearFaceModel",
    "__version__",
    "load_model",
    "personalize",
    "personalize_many",
    "track",
    "track_video",
]


#: Names that import numpy (the models) or the fitting stack on first use, so that
#: ``import facefit`` and ``facefit --help`` stay fast.
_MODELS = ("FaceModel", "LinearFaceModel", "MultilinearFaceModel", "load_model")


def __getattr__(name: str):
    # The fitting stack imports libigl and the sparse solvers; keep `import facefit` light.
    if name in _MODELS or name == "models":
        import facefit.models as models

        return models if name == "models" else getattr(models, name)
    if name == "personalize":
        from facefit.fitting.personalize import personalize

        return personalize
    if name == "personalize_many":  # Dask batches (facefit[batch])
        from facefit.batch import personalize_many

        return personalize_many
    if name == "track":
        from facefit.fitting.tracking import track

        return track
    if name == "track_video":  # MediaPipe and PyAV: facefit[video]
        from facefit.fitting.video import track_video

        return track_video
    raise AttributeError(f"module 'facefit' has no attribute {name!r}")

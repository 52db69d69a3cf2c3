"""Find the right loader for a model name or file."""

from __future__ import annotations

from importlib import resources
from os import PathLike
from pathlib import Path

from facefit.errors import FileFormatError, InvalidInputError
from facefit.models.base import FaceModel

#: Built-in model names and the package data file each one loads.
BUILTIN_MODELS: dict[str, str] = {
    "default": "default_model.npz",
}


def builtin_model_path(name: str) -> Path:
    """Path of the packaged file for built-in model ``name``."""
    return Path(str(resources.files("facefit.models") / "data" / BUILTIN_MODELS[name]))


def load_model(name_or_path: str | PathLike, **options) -> FaceModel:
    """Load a face model by built-in name or from a file or folder.

    Parameters
    ----------
    name_or_path
        ``"default"`` (the embedded CC0 MakeHuman model), or a path to: a facefit native
        ``.npz``; an ICT-FaceKit folder; an eos/Surrey ``.bin``; a FLAME ``.pkl``/``.npz``;
        a BFM 2017 ``.h5``; a FaceWarehouse core tensor ``.bin``.
    **options
        Loader options, e.g. ``expressions=PATH`` for the Surrey model's blendshapes file,
        ``expression_names=[...]`` for an ICT folder.

    Raises
    ------
    FileFormatError
        When the file does not exist, has an unknown format or is damaged.
    """
    from facefit.models import formats
    from facefit.models.native import is_native, load_native

    if isinstance(name_or_path, str) and name_or_path in BUILTIN_MODELS:
        _no_options(name_or_path, options)
        path = builtin_model_path(name_or_path)
        if not path.is_file():
            raise FileFormatError(path, f"built-in model {name_or_path!r} is not installed "
                                        "(its package data file is missing)")
        return load_native(path)
    path = Path(name_or_path)
    if not path.exists():
        known = ", ".join(sorted(BUILTIN_MODELS))
        raise FileFormatError(path, f"no such file or folder (built-in models: {known})")
    if path.is_dir():
        return formats.call_loader(formats.ict.load_ict, path, options)
    if is_native(path):
        _no_options(path, options)
        return load_native(path)
    return formats.load_by_sniffing(path, **options)


def _no_options(what, options: dict) -> None:
    """facefit's own models take no loader options; say so instead of ignoring them."""
    if options:
        raise InvalidInputError(f"{what} is a facefit model, which takes no loader options; "
                                f"got {sorted(options)}")

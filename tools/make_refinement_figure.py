"""Make ``docs/identity_refinement.png``: where pass 1's identity slid a person's face.

Usage::

    python tools/make_refinement_figure.py [-o docs/identity_refinement.png]

Personalises the shared exact bench's dperson021_0 (``<shared>/data/bench_default``; set
``FACEFIT_SHARED`` if it is not ``../shared``) without landmarks, once without the identity
refinement and once with it. Each run's fit of the neutral scan is coloured by the distance
of every model vertex from its true position (mm; grey outside the scored face region), drawn
on the true neutral face in the model frame. Without the refinement, a 2 mm dent beside the
right eye is imitated by sliding the eye's outer corner.
"""

from __future__ import annotations

import argparse
import io
import json
import os
from pathlib import Path

import numpy as np
from PIL import Image

from facefit.fitting.personalize import personalize
from facefit.geometry.transforms import Similarity
from facefit.models import load_model
from facefit.output.html import error_heatmap

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve()
TRAIN = ("neutral", "open", "smile", "brows")
VMAX_MM = 3.0


def vertex_errors(result, truth: dict, face: np.ndarray) -> np.ndarray:
    """``(N,)`` distance (mm) of each coarse vertex of the neutral fit from its truth; NaN
    outside ``face``."""
    fit = result.fits[0]
    fitted = fit.pose.apply(fit.personalized_vertices)[: len(truth["vertices"])]
    errors = np.full(len(fitted), np.nan)
    errors[face] = np.linalg.norm(fitted - truth["vertices"], axis=1)[face]
    return errors


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path,
                        default=REPO / "docs" / "identity_refinement.png")
    args = parser.parse_args(argv)
    person = SHARED / "data" / "bench_default" / "dperson021_0"
    if not person.is_dir():
        raise SystemExit(f"{person}: not found (set FACEFIT_SHARED)")
    model = load_model("default")
    truth = np.load(person / "neutral.truth.npz")
    face = truth["face"]
    pose = json.loads((person / "neutral.json").read_text())
    to_model = Similarity(1.0, np.asarray(pose["rotation"]),
                          np.asarray(pose["translation_mm"])).inverse()
    rest = to_model.apply(truth["vertices"])
    pictures = []
    for iterations, title in ((0, "without the identity refinement"),
                              (10, "with the identity refinement")):
        result = personalize(model, [person / f"{s}.ply" for s in TRAIN],
                             refinement_iterations=iterations)
        errors = vertex_errors(result, truth, face)
        median = np.nanmedian(errors)
        p95 = np.nanpercentile(errors, 95)
        print(f"{title}: vertex error median {median:.2f}, p95 {p95:.2f} mm")
        pictures.append(error_heatmap(rest, model.faces, errors, vmax_mm=VMAX_MM,
                                      views=("front",), title=title,
                                      label="distance from the true vertex (mm)"))
    images = [Image.open(io.BytesIO(p.png)).convert("RGB") for p in pictures]
    width = sum(i.width for i in images)
    canvas = Image.new("RGB", (width, max(i.height for i in images)), "white")
    x = 0
    for image in images:
        canvas.paste(image, (x, 0))
        x += image.width
    args.output.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(args.output, optimize=True)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()

"""Options of :func:`facefit.fitting.personalize.personalize` (one home: the CLI, the batch
runner and the passes all read them from here)."""

from __future__ import annotations

import dataclasses

from facefit._options import KeywordOptions
from facefit.fitting.correspondences import DEFAULT_EXCLUDED_REGIONS
from facefit.fitting.priors import DEFAULT_FROZEN_EXPRESSIONS

__all__ = ["PersonalizeOptions"]


@dataclasses.dataclass(frozen=True)
class PersonalizeOptions(KeywordOptions):
    """Options of :func:`personalize`; every default works on the bench data untuned.

    Attributes
    ----------
    pass1_iterations, pass2_iterations : int
        Outer iterations (correspondences + IRLS refresh) of each pass.
    unanchored_iterations : int
        Pass-1 iterations, instead of ``pass1_iterations``, when a scan has no landmarks:
        without an anchor the face settles into place more slowly (measured on the exact
        bench without landmarks: vertex error 0.80 / 0.63 / 0.60 mm after 10 / 20 / 30
        iterations; with landmarks 10 already gives what 30 does).
    subdivide : int
        Midpoint-subdivision levels applied to the model before pass 2, so ``U*`` can hold
        detail finer than the model mesh. The personalised model has the finer mesh.
    data_weight : float
        λ, per mm² of squared distance and per model vertex.
    regularizer_weight : float
        γ, the weight of the Charbonnier Laplacian detail term.
    charbonnier_epsilon : float
        ε of ``Φ(x) = sqrt(‖x‖² + ε²)`` in mm of detail deviation: below it the penalty is
        quadratic (smooth), above it grows linearly (creases and wrinkles stay sharp).
    identity_prior_weight, expression_prior_weight : float
        Weights of ``Σ (θ_i/σ_i)²`` and of ``Σ ψ_j²`` (plus ``(ψ_j/σ_j)²`` where the model
        gives a σ for expressions).
    offset_weight : float
        μ, the weight of ``‖U*‖²``: keeps ``U*`` at zero where no scan asks for it.
    coverage_weight : float
        Weight of the scan-to-model term, per unit of scan area relative to the model-to-scan
        term: scan points pull their closest point on the model's face and mouth interior,
        which closes the model's parted lips on closed-mouth scans and keeps the fit from
        falling short of the scan. 0 switches it off.
    landmark_weight : float
        Weight of each landmark pair, relative to one model vertex's data term, at the start
        of pass 1; it decays to ``landmark_floor`` times that by the end of pass 1 and
        stays there through pass 2 (landmarks guide, geometry decides, but a weak anchor
        keeps the features where the annotation puts them). Jaw-contour landmarks count
        :data:`CONTOUR_LANDMARK_WEIGHT` as much.
    landmark_floor : float
        See ``landmark_weight``.
    max_distance : tuple of float
        Correspondence distance threshold (mm) at the first and the last iteration of each
        pass, interpolated geometrically; pairs farther apart are outliers (hair,
        shoulders, other objects).
    median_factor : float
        The threshold never falls below this multiple of the median distance, so a poor
        start does not reject every pair.
    max_angle_deg : float
        Pairs whose normals disagree by more are dropped.
    exclude_regions : tuple of str
        Model regions without data correspondences.
    expression_sparsity : float
        ``ℓ`` of the L1 prior ``ℓ Σ_j ψ_kj`` on blendshape weights, per model vertex of the
        data term: a unit is used only where it explains enough of a scan, so a neutral
        face is not "explained" by a dozen small activations (:mod:`facefit.fitting.priors`).
    frozen_expressions : tuple of str
        Expression units held at 0 (fnmatch patterns); by default gaze, which moves no skin
        a scan shows.
    fit_scale : bool
        Estimate a scale per scan besides the rigid pose. Off by default: scans and model
        are in millimetres, the identity carries the person's size, and a free scale would
        trade with it (1 % of scale is 1 mm at the chin).
    pass2_identity : bool
        Let pass 2 refine ``θ`` together with ``U*``. Off by default: wherever ``U*`` can
        stand in for an identity mode along the normals, the identity prior then shrinks
        ``θ`` and ``U*`` takes over, which keeps the surface but slides the face along it
        (features leave their true places); with ``θ`` from pass 1, ``U*`` holds only the
        detail the model cannot express.
    robust_scale : (float, float)
        Scale (mm) of the Cauchy weights ``1 / (1 + (d/c)²)`` on the plane pairs of pass 1,
        annealed from the first to the second value: a person's bumps and dents are detail
        for ``U*``, not evidence for the identity.
    expression_correctives : bool
        Give the personalised model the person's own expression shapes: what pass 2 still
        misses on each expression scan is distributed onto the units that scan used
        (:mod:`facefit.fitting.correctives`; linear models). The training scans' weights
        stay as fitted.
    auto_landmarks : bool
        Detect landmarks on every scan given without any (MediaPipe's face mesh on a
        rendering of the aligned scan, :mod:`facefit.video.scan_landmarks`; needs the
        ``[video]`` extra, and is skipped without it). They check pass 1: when a scan's
        fitted lips lie far from them (a mouth closed over an open one), pass 1 runs again,
        guided by them (:mod:`facefit.fitting.guidance`). Their distances from the final
        fit are in each scan's metrics.
    auto_landmark_weight : float
        Weight of each automatic landmark pair (about 300 per scan, each robustly
        down-weighted when far off) relative to one model vertex's data term at the start
        of a guided pass 1; it decays to 0 by its end, so the geometry alone decides the
        fit.
    refinement_iterations : int
        Iterations of the identity refinement after pass 1 (0 skips it): ``θ``, ``ψ_k`` and
        the poses again on the coarse model, jointly with a smooth ``U*`` that is then
        dropped. A person's bumps and dents are otherwise fitted by the identity, which
        bends the face's features along the surface to imitate them (on the exact bench,
        a 2 mm dent beside an eye moved its corner 2.5 mm); here ``U*`` takes them.
    refinement_regularizer, refinement_offset_weight : float
        γ and μ of the refinement's ``U*``: smoother (larger γ) than pass 2's, which must
        hold fine detail, and free enough (small μ) to take the bumps.
    refinement_landmark_weight : float
        Landmark weight of the refinement, relative to ``landmark_weight``.
    """

    pass1_iterations: int = 10
    unanchored_iterations: int = 25
    pass2_iterations: int = 6
    subdivide: int = 1
    data_weight: float = 1.0
    regularizer_weight: float = 0.5
    charbonnier_epsilon: float = 0.05
    identity_prior_weight: float = 1.0
    expression_prior_weight: float = 1.0
    offset_weight: float = 1e-3
    coverage_weight: float = 1.0
    landmark_weight: float = 20.0
    landmark_floor: float = 0.05
    max_distance: tuple[float, float] = (30.0, 3.0)
    median_factor: float = 3.0
    max_angle_deg: float = 60.0
    exclude_regions: tuple[str, ...] = DEFAULT_EXCLUDED_REGIONS
    expression_sparsity: float = 1.0
    frozen_expressions: tuple[str, ...] = DEFAULT_FROZEN_EXPRESSIONS
    fit_scale: bool = False
    pass2_identity: bool = False
    robust_scale: tuple[float, float] = (3.0, 0.5)
    expression_correctives: bool = True
    auto_landmarks: bool = True
    auto_landmark_weight: float = 2.0
    refinement_iterations: int = 10
    refinement_regularizer: float = 2.0
    refinement_offset_weight: float = 0.03
    refinement_landmark_weight: float = 0.1

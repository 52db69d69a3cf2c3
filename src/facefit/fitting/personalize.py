"""Personalisation: the paper's two-pass fit of one person over K scans.

``personalize(model, scans)`` finds one identity ``θ``, one expression ``ψ_k`` and one
rigid pose per scan, and per-vertex offsets ``U*`` (along the normals) shared by all scans,
minimising

    E = λ Σ_k E_d(M_k) + γ Σ_k Φ(L U*) + priors,   M_k = M(θ, ψ_k) + U*

in two passes: (1) over ``θ, ψ_1..ψ_K`` and the poses with ``U* = 0``, then refined
jointly with a smooth ``U*`` that takes the person's bumps and dents (and is dropped), so
the identity does not slide the features along the surface to imitate them; (2) over
``ψ_1..ψ_K``, ``U*`` and the poses with that refined ``θ`` (``pass2_identity`` frees it), on
a subdivided model so ``U*`` can hold detail finer than the model mesh. Each outer
iteration refreshes the correspondences (model to scan as point-to-plane rows, plus the
scan-to-model pull that closes gaps the model has, such as parted lips, and the landmark
anchor) and takes the exact joint Gauss–Newton step of :mod:`facefit.fitting.joint` in the
coefficients and every pose; pass 2 first solves ``U*`` on the same correspondences
(:func:`facefit.fitting.joint.normal_offset_step`). After pass 2, what the fit still misses
on each expression scan becomes the person's own correction of the units that scan used
(:mod:`facefit.fitting.correctives`). The semantic priors are those of
:mod:`facefit.fitting.priors`; the plausibility checks those of :mod:`facefit.fitting.checks`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from os import PathLike

import numpy as np

from facefit._parallel import fork_map, resolve_jobs
from facefit._runtime import with_fitting_runtime
from facefit.errors import InvalidInputError
from facefit.fitting.checks import check_face_overlap, check_face_shape
from facefit.fitting.correctives import with_expression_correctives
from facefit.fitting.frame_fit import FrameFitter, FrameSettings
from facefit.fitting.guidance import (
    automatic_landmark_detector,
    automatic_landmark_metrics,
    automatic_landmark_warning,
    guided_retry,
)
from facefit.fitting.initialization import (
    doubtful_alignment_warning,
    judged_start,
    landmark_pose,
    realign_stragglers,
)
from facefit.fitting.inputs import (
    as_scan,
    full_landmarks,
    landmark_pairs,
    neutral_index,
    read_scan_input,
)
from facefit.fitting.landmark_embedding import LandmarkEmbedding, with_annotated_landmarks
from facefit.fitting.metrics import (
    distance_summary,
    fit_to_scan_distances,
    scan_to_fit_distances,
)
from facefit.fitting.passes import PassFitter, ProgressCallback, ScanState, refined_identity
from facefit.fitting.personalize_options import PersonalizeOptions
from facefit.fitting.scan_fits import ScanFit, score_fit
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

#: How far the fit may move a scan's pose scale from its initial alignment (a factor).
SCALE_FREEDOM = 1.25


@dataclasses.dataclass
class PersonalizationResult:
    """What :func:`personalize` returns.

    Attributes
    ----------
    model : FaceModel
        The personalised model: mean ``S + U*``, same bases, identity ``θ`` stored as its
        default identity, ``ibug68`` landmarks moved to where given annotations put them
        (:attr:`landmark_embedding`). Save it with ``result.model.save(path)``.
    identity_model : FaceModel
        The identity fit of pass 1 and the refinement, without ``U*`` (the generic model
        with that ``θ`` as default).
    identity : (n_id,)
        ``θ`` of pass 2.
    expressions : (K, n_ex)
    poses : list of Similarity
        Model frame → scan frame, one per scan.
    offsets : (N', 3)
        ``U*`` (mm).
    fits : list of ScanFit
    timings : dict
        Seconds per stage.
    options : PersonalizeOptions
    history : list of dict
        One record per outer iteration (pass, threshold, median distances, energy).
    warnings : list of str
        Every scan's warnings (see :attr:`ScanFit.warnings`).
    neutral : int or None
        Index of the scan held at ``ψ = 0`` (the designated neutral), if any.
    landmark_embedding : LandmarkEmbedding or None
        How the models' ``ibug68`` landmarks moved to the given annotations
        (:mod:`facefit.fitting.landmark_embedding`); None without landmarks.
    """

    model: FaceModel
    identity_model: FaceModel
    identity: np.ndarray
    expressions: np.ndarray
    poses: list[Similarity]
    offsets: np.ndarray
    fits: list[ScanFit]
    timings: dict
    options: PersonalizeOptions
    history: list[dict] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)
    neutral: int | None = None
    landmark_embedding: LandmarkEmbedding | None = None


def _frame_settings(options: PersonalizeOptions) -> FrameSettings:
    """What the frame fit that judges alignment candidates takes of the options."""
    return FrameSettings(exclude_regions=options.exclude_regions,
                         frozen_expressions=options.frozen_expressions,
                         expression_sparsity=options.expression_sparsity,
                         fit_scale=options.fit_scale)


def _check_overlap(model: FaceModel, fitter: PassFitter) -> None:
    """Raise when, after pass 1, a scan covers too little of the model's face."""
    face = _face_candidates(model, fitter.candidates)
    for state in fitter.states:
        covered = float(np.mean(state.last.weights[face] > 0))
        median = float(np.median(state.last.distance[state.last.weights > 0]))
        log.debug("%s: pass 1 covers %.0f%% of the face at a median of %.2f mm", state.name,
                  100 * covered, median)
        check_face_overlap(str(state.scan.path or state.name), state.scan.units, covered,
                           median)


def _face_candidates(model: FaceModel, candidates: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: unmasked vertices of the model's face region (all when it has none)."""
    face = np.zeros(model.n_vertices, dtype=bool)
    face[model.regions.get("face", np.arange(model.n_vertices))] = True
    return face & candidates


@with_fitting_runtime
def personalize(model: FaceModel | str | PathLike, scans: Sequence[Scan | str | PathLike],
                landmarks: Sequence | None = None, *, units: str = "auto",
                neutral: int | str | PathLike | None = "auto",
                progress: ProgressCallback | None = None, jobs: int | None = None,
                **options) -> PersonalizationResult:
    """Personalise ``model`` to K scans of one person (two-pass fit).

    Parameters
    ----------
    model : FaceModel or str or path
        The statistical model, or anything :func:`facefit.load_model` accepts.
    scans : sequence of Scan or path
        K ≥ 1 scans of one person in any expressions, poses and units.
    landmarks : sequence, optional
        Per scan: ``None``, a landmark file (``.txt``/``.npy``/``.pp``) or an ``(L, 3)``
        array in that scan's frame and units (68 iBUG or the inner 51 rows). Scans without
        landmarks are aligned automatically.
    units : {"auto", "mm", "cm", "m"}
        Units of scan files given as paths.
    neutral : "auto", int, str, path or None
        The scan that shows the person's neutral face, whose expression weights are then
        held at 0 (capture protocols always include one, and it anchors what "no
        expression" means for every other scan): its index, its file (or name), ``"auto"``
        for the scan whose name contains "neutral" (none when no name does, or when several
        do), or ``None``.
    progress : callable, optional
        ``progress(stage, done, total)`` after every outer iteration.
    jobs : int, optional
        Processes for the work that is independent per scan (the automatic alignment of
        scans without landmarks, every outer iteration's correspondences, the correctives'
        residual fields, the final metrics): default
        ``$FACEFIT_JOBS``, else one per available core; 1 keeps all work in this process
        (a batch that already runs one person per core).
    **options
        Fields of :class:`PersonalizeOptions`.

    Returns
    -------
    PersonalizationResult
    """
    from facefit.models import load_model

    opts = PersonalizeOptions.from_kwargs(**options)
    resolve_jobs(jobs, 1)  # a bad `jobs` or $FACEFIT_JOBS fails before any work
    if not isinstance(model, FaceModel):
        model = load_model(model)
    scans = list(scans)
    if not scans:
        raise InvalidInputError("personalize needs at least one scan, got none")
    if landmarks is not None and len(landmarks) != len(scans):
        raise InvalidInputError(f"got {len(landmarks)} landmark entries for {len(scans)} scans; "
                                f"give one per scan (None where a scan has none)")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    # the files are read and cleaned on every core; their indices are built here (libigl's
    # trees do not pickle)
    if not all(isinstance(source, Scan) for source in scans):
        scans = fork_map(lambda source: as_scan(source, units), scans, jobs=jobs)
    inputs = [read_scan_input(source, None if landmarks is None else landmarks[k], model,
                              units=units, position=k) for k, source in enumerate(scans)]
    neutral_k = neutral_index(neutral, [i.scan for i in inputs], [i.name for i in inputs])
    timings["load"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    unmarked = [item for item in inputs if item.landmarks is None]
    settings = _frame_settings(opts)

    def aligned(n: int) -> None:  # scans with landmarks are aligned at once
        if progress:
            progress("align", len(inputs) - len(unmarked) + n, len(inputs))

    aligned(0)
    # each scan's search is independent and mostly libigl queries, which hold the GIL;
    # MediaPipe loads here meanwhile, never in a forked worker: a process forked from one
    # that has run it crashes when it runs it again (glibc: "unaligned tcache chunk")
    detect = automatic_landmark_detector(model, opts.auto_landmarks and bool(unmarked))
    searched = iter(fork_map(lambda item: judged_start(FrameFitter(model, settings), item),
                             unmarked, jobs=jobs, done=aligned,
                             meanwhile=detect.prepare if detect else None))
    doubtful: dict[int, str] = {}   # scan → the warning its alignment earned
    states = []
    for k, item in enumerate(inputs):
        state = ScanState(item.name, item.scan, item.index, None, None, None, None,
                          model.expression_vector(), neutral=k == neutral_k)
        if item.landmarks is not None:
            state.landmarks, state.landmark_ids, state.landmark_weights = landmark_pairs(
                model, item.landmarks)
            state.pose = landmark_pose(model, item.landmarks, with_scale=opts.fit_scale)
        else:
            start = next(searched)
            state.pose = start.pose
            warning = doubtful_alignment_warning(str(item.scan.path or item.name), start)
            if warning:
                doubtful[k] = warning
            state.auto_landmarks = detect(item.scan, state.pose) if detect else None
        # the fit may correct the initial scale, not shrink the model onto a patch of the scan
        state.scale_bounds = (state.pose.scale / SCALE_FREEDOM, state.pose.scale * SCALE_FREEDOM)
        states.append(state)
    timings["align"] = time.perf_counter() - t0

    # Pass 1: identity and expressions on the generic model.
    t0 = time.perf_counter()
    fitter = PassFitter(model, states, opts, progress)
    fitter.jobs = jobs
    anchored = all(s.landmarks is not None for s in states)
    n1 = opts.pass1_iterations if anchored else opts.unanchored_iterations

    def landmark_schedule(it: int) -> float:
        return opts.landmark_weight * max(opts.landmark_floor, 1.0 - it / max(n1 - 1, 1))

    starts = [s.pose for s in states]
    identity, _ = fitter.run(model.identity_vector(), None, iterations=n1,
                             landmark_schedule=landmark_schedule, label="pass 1")
    identity = guided_retry(fitter, identity, starts, iterations=n1,
                            landmark_schedule=landmark_schedule,
                            weight=opts.auto_landmark_weight)
    if realign_stragglers(model, states, identity, fitter.candidates,
                          _frame_settings(opts), scale_freedom=SCALE_FREEDOM):
        identity, _ = fitter.run(identity, None, iterations=n1,
                                 landmark_schedule=landmark_schedule,
                                 label="pass 1 (realigned)")
    _check_overlap(model, fitter)
    check_face_shape(model, identity, ", ".join(str(s.scan.path or s.name) for s in states))
    timings["pass1"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    refinement_history: list[dict] = []
    if opts.refinement_iterations:
        identity, refinement_history = refined_identity(model, states, identity, opts,
                                                        progress=progress, jobs=jobs)
    identity_1 = identity.copy()
    generic = [(s.pose, s.expression.copy(), model.instance(identity, s.expression))
               for s in states]
    timings["refinement"] = time.perf_counter() - t0

    # Pass 2: jointly with the shared offsets U*, on the (subdivided) model.
    t0 = time.perf_counter()
    fitter2 = PassFitter(model, states, opts, progress, subdivide=opts.subdivide)
    fitter2.jobs = jobs
    fine = fitter2.model
    resolution = fine.n_vertices / model.n_vertices
    fitter2.fixed_identity = not opts.pass2_identity
    fitter2.robust = False
    # U* along the normals of the person's fitted neutral (see normal_offset_step)
    fitter2.directions = vertex_normals(fitter2.instance(identity, model.expression_vector(),
                                                         None), fine.faces)
    identity, normal_offsets = fitter2.run(identity, np.zeros(fine.n_vertices),
                                           iterations=opts.pass2_iterations,
                                           landmark_schedule=lambda it: resolution
                                           * opts.landmark_weight * opts.landmark_floor,
                                           label="pass 2")
    offsets = fitter2._offsets(normal_offsets)
    if opts.expression_correctives:
        fine = with_expression_correctives(
            fine, fitter2, identity, normal_offsets,
            landmark_weight=resolution * opts.landmark_weight * opts.landmark_floor)
    timings["pass2"] = time.perf_counter() - t0

    personalized = fine.with_mean(fine.mean + offsets, identity=identity, metadata={
        "name": f"{model.name}-personalized", "personalized_from": model.name,
        "scans": [s.name for s in states]})
    identity_model = model.with_mean(model.mean, identity=identity_1, metadata={
        "name": f"{model.name}-identity", "identity_fit_of": model.name,
        "scans": [s.name for s in states]})

    t0 = time.perf_counter()
    fits = []
    warnings: list[str] = []
    face = _face_candidates(model, fitter.candidates)
    instances = [fine.instance(identity, s.expression) + offsets for s in states]

    def distances(k: int) -> tuple[np.ndarray, np.ndarray, dict, dict]:
        """Scan k's per-vertex fit → scan distances of both fits and their scan → fit
        summaries (a scan's are independent of the others': computed on every core)."""
        state, (g_pose, _, g_vertices) = states[k], generic[k]
        g_fit, p_fit = g_pose.apply(g_vertices), state.pose.apply(instances[k])  # scan frame
        return (fit_to_scan_distances(state.index, g_fit, fitter.candidates),
                fit_to_scan_distances(state.index, p_fit, fitter2.candidates),
                distance_summary(scan_to_fit_distances(state.scan, g_fit, model.faces)),
                distance_summary(scan_to_fit_distances(state.scan, p_fit, fine.faces)))

    def measured_one(n: int) -> None:
        if progress:
            progress("metrics", n, len(states))

    measured_one(0)
    measured = fork_map(distances, range(len(states)), jobs=jobs, done=measured_one)
    for k, (state, (g_pose, g_expr, g_vertices)) in enumerate(zip(states, generic,
                                                                    strict=True)):
        given = inputs[k].landmarks
        fit = ScanFit(state.name, state.scan, state.pose, state.expression.copy(), g_pose,
                      g_expr, g_vertices, instances[k],
                      landmarks=None if given is None else full_landmarks(given))
        score_fit(fit, *measured[k], n_model=model.n_vertices, face=face,
                  landmark_ids=model.landmarks.get("ibug68"))
        if state.auto_landmarks is not None:
            fit.metrics["automatic_landmarks"] = automatic_landmark_metrics(
                model, instances[k], state.pose, state.auto_landmarks)
            warning = automatic_landmark_warning(str(state.scan.path or state.name),
                                                 fit.metrics["automatic_landmarks"])
            fit.warnings.extend([warning] if warning else [])
        fit.warnings.extend([doubtful[k]] if k in doubtful else [])
        for message in fit.warnings:
            log.warning("%s", message)
        warnings.extend(fit.warnings)
        fits.append(fit)
    # the models' landmarks where this person's annotations are (their own convention)
    given = [fit.landmarks for fit in fits]
    personalized, embedding = with_annotated_landmarks(
        personalized, [f.pose.apply(f.personalized_vertices) for f in fits], given)
    identity_model, _ = with_annotated_landmarks(
        identity_model, [f.generic_pose.apply(f.generic_vertices) for f in fits], given)
    timings["metrics"] = time.perf_counter() - t0
    return PersonalizationResult(
        model=personalized, identity_model=identity_model, identity=identity,
        expressions=np.stack([s.expression for s in states]),
        poses=[s.pose for s in states], offsets=offsets, fits=fits, timings=timings,
        options=opts, history=fitter.history + refinement_history + fitter2.history,
        warnings=warnings, neutral=neutral_k, landmark_embedding=embedding)

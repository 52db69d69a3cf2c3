"""Pose and expression of one video frame from its 2D landmarks, through a pinhole camera.

:class:`PinholeCamera` (the camera convention of :mod:`facefit.fitting.video`) and
:class:`LandmarkFitter`: with the identity fixed, a robust (Huber, by IRLS) Gauss–Newton
fit of the rotation, the translation and the expression weights to the reprojection error
of the model points that correspond to the detector's landmarks, under the expression
priors of :mod:`facefit.fitting.priors` and temporal terms towards the previous frame;
each step an exact bounded quadratic solve. :func:`estimate_identity` fits one identity
to a few key frames of a video the same way.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg as la
from scipy.spatial.transform import Rotation

from facefit.errors import FacefitError
from facefit.fitting.bounded_qp import solve_bounded_quadratic
from facefit.fitting.priors import (
    exclusive_pairs,
    exclusive_pins,
    expression_sparsity,
    frozen_mask,
)
from facefit.geometry.transforms import umeyama
from facefit.models.base import FaceModel
from facefit.video.correspondence import LandmarkCorrespondence

if TYPE_CHECKING:
    from facefit.fitting.video import VideoOptions

log = logging.getLogger(__name__)


#: Horizontal field of view (degrees) assumed when neither ``focal`` nor ``fov_deg`` is
#: given: a phone's or webcam's main camera is 60–70°; clips cropped around the face are
#: narrower.
DEFAULT_FOV_DEG = 50.0


@dataclasses.dataclass(frozen=True)
class PinholeCamera:
    """Pinhole camera: focal length and principal point in pixels (see the module)."""

    width: int
    height: int
    focal: float

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float) -> PinholeCamera:
        """Camera whose horizontal field of view is ``fov_deg``."""
        return cls(width, height, width / 2.0 / math.tan(math.radians(fov_deg) / 2.0))

    @property
    def center(self) -> np.ndarray:
        return np.array([self.width / 2.0, self.height / 2.0])

    @property
    def fov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / 2.0 / self.focal))

    def project(self, points: np.ndarray) -> np.ndarray:
        """``(..., 2)`` pixels of camera-frame points ``(..., 3)`` (mm, in front: ``z < 0``)."""
        depth = -points[..., 2]
        return np.stack([self.width / 2.0 + self.focal * points[..., 0] / depth,
                         self.height / 2.0 - self.focal * points[..., 1] / depth], axis=-1)

    def jacobian(self, points: np.ndarray) -> np.ndarray:
        """``(L, 2, 3)`` derivative of :meth:`project` at ``points (L, 3)``."""
        depth = -points[:, 2]
        f = self.focal / depth
        j = np.zeros((len(points), 2, 3))
        j[:, 0, 0] = f
        j[:, 0, 2] = f * points[:, 0] / depth
        j[:, 1, 1] = -f
        j[:, 1, 2] = -f * points[:, 1] / depth
        return j


@dataclasses.dataclass
class FrameState:
    """Pose (``rotvec``, ``translation`` mm: model → camera) and active expression weights."""

    rotvec: np.ndarray
    translation: np.ndarray
    psi: np.ndarray

    def copy(self) -> FrameState:
        return FrameState(self.rotvec.copy(), self.translation.copy(), self.psi.copy())


def _skew(v: np.ndarray) -> np.ndarray:
    """``(L, 3, 3)`` cross-product matrices of ``v (L, 3)``."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1),
                     np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], axis=1)


class LandmarkFitter:
    """Fits pose and expression of one frame to 2D landmarks with the identity fixed.

    Parameters
    ----------
    model : FaceModel
    correspondence : LandmarkCorrespondence
    camera : PinholeCamera
    options : VideoOptions
    identity : (n_id,), optional
        Defaults to the model's own.
    """

    def __init__(self, model: FaceModel, correspondence: LandmarkCorrespondence,
                 camera: PinholeCamera, options: VideoOptions, identity=None):
        self.model = model
        self.corr = correspondence
        self.camera = camera
        self.options = options
        self.identity = model.identity_vector(identity)
        names = model.expression_names
        frozen = frozen_mask(names, options.frozen_expressions)
        self.active = np.flatnonzero(~frozen)
        lower = model.expression_prior.lower[self.active]
        upper = model.expression_prior.upper[self.active]
        self.lower, self.upper = lower, upper
        n = len(correspondence)
        self.sparsity = expression_sparsity(model, options.expression_sparsity * n)[self.active]
        self.ridge = options.expression_prior_weight * n
        self.temporal = options.temporal_weight * n
        self.pose_temporal = options.pose_temporal_weight * n
        sub_names = [names[i] for i in self.active]
        self.pairs = exclusive_pairs(sub_names)
        self.offsets = np.zeros((n, 3))
        self.set_identity(self.identity)

    def set_identity(self, identity: np.ndarray) -> None:
        """Recompute the landmark points of the neutral face and the expression basis."""
        self.identity = np.asarray(identity, dtype=np.float64)
        vertex_ids = np.unique(self.corr.vertex_ids)
        local = np.searchsorted(vertex_ids, self.corr.vertex_ids)
        sub = dataclasses.replace(self.corr, vertex_ids=local)
        full = self.model.instance(self.identity)
        self.neutral = sub.points(full[vertex_ids]) + self.offsets  # (L, 3)
        jac = self.model.expression_jacobian(self.identity)[vertex_ids][:, :, self.active]
        self.basis = sub.points(jac)  # (L, 3, n_a)
        self._vertex_ids, self._local = vertex_ids, sub

    def identity_basis(self) -> np.ndarray:
        """``(L, 3, n_id)`` identity Jacobian of the landmark points (linear models)."""
        jac = self.model.identity_jacobian(self.identity)[self._vertex_ids]
        return self._local.points(jac)

    def full_expression(self, psi: np.ndarray) -> np.ndarray:
        out = np.zeros(self.model.n_expression)
        out[self.active] = psi
        return out

    def points(self, state: FrameState) -> np.ndarray:
        """``(L, 3)`` camera-frame landmark points."""
        x = self.neutral + self.basis @ state.psi
        return x @ Rotation.from_rotvec(state.rotvec).as_matrix().T + state.translation

    def residuals(self, state: FrameState, observed: np.ndarray) -> np.ndarray:
        """``(L,)`` reprojection error in pixels per landmark."""
        return np.linalg.norm(self.camera.project(self.points(state)) - observed, axis=1)

    def initial_state(self, detected: np.ndarray) -> FrameState:
        """A start from the detector's 3D points ``(L, 3)`` (px, ``z`` relative depth):
        Procrustes of the neutral model points onto them gives the rotation and the
        pixels per millimetre, hence the depth."""
        cam = np.column_stack([detected[:, 0] - self.camera.width / 2.0,
                               self.camera.height / 2.0 - detected[:, 1], -detected[:, 2]])
        weights = self.corr.weights
        fit = umeyama(self.neutral, cam, weights)
        depth = self.camera.focal / fit.scale
        centre = (weights @ self.neutral) / weights.sum()
        image_centre = fit.apply(centre[None])[0]
        translation = np.array([image_centre[0] * depth / self.camera.focal,
                                image_centre[1] * depth / self.camera.focal, -depth])
        translation -= fit.rotation @ centre
        return FrameState(Rotation.from_matrix(fit.rotation).as_rotvec(), translation,
                          np.zeros(len(self.active)))

    def fit(self, observed: np.ndarray, start: FrameState, previous: FrameState | None,
            iterations: int) -> tuple[FrameState, np.ndarray]:
        """Gauss–Newton from ``start``; returns the state and ``(L,)`` errors in pixels.

        ``previous`` (the last frame's state) adds the temporal terms; ``None`` for a frame
        that starts afresh.
        """
        state = start.copy()
        n_a = len(self.active)
        w_base = self.corr.weights
        delta = self.options.huber_px
        pins = np.zeros(n_a, bool)
        for _ in range(iterations):
            rot = Rotation.from_rotvec(state.rotvec)
            r_mat = rot.as_matrix()
            x = self.neutral + self.basis @ state.psi
            rx = x @ r_mat.T
            cam = rx + state.translation
            if np.any(cam[:, 2] >= -1.0):
                break  # behind the camera: keep the last good state
            proj = self.camera.project(cam)
            res = proj - observed  # (L, 2)
            err = np.linalg.norm(res, axis=1)
            w = w_base * np.where(err > delta, delta / np.maximum(err, 1e-12), 1.0)
            jp = self.camera.jacobian(cam)  # (L, 2, 3)
            d_cam = np.concatenate([-_skew(rx), np.broadcast_to(np.eye(3), (len(x), 3, 3)),
                                    np.einsum("ij,ljk->lik", r_mat, self.basis)], axis=2)
            jac = np.einsum("lij,ljk->lik", jp, d_cam).reshape(-1, 6 + n_a)
            wr = np.repeat(w, 2)
            h = jac.T @ (jac * wr[:, None])
            g = -(jac.T @ (wr * res.reshape(-1)))
            # priors on ψ (gradient at the current point, exact quadratic terms)
            psi = state.psi
            hp = np.full(n_a, 2.0 * self.ridge)
            g[6:] -= 2.0 * self.ridge * psi + self.sparsity
            if previous is not None:
                hp += 2.0 * self.temporal
                g[6:] -= 2.0 * self.temporal * (psi - previous.psi)
                dw = (rot * Rotation.from_rotvec(previous.rotvec).inv()).as_rotvec()
                k_rot = self.pose_temporal * 1e4
                h[:3, :3] += 2.0 * k_rot * np.eye(3)
                g[:3] -= 2.0 * k_rot * dw
                h[3:6, 3:6] += 2.0 * self.pose_temporal * np.eye(3)
                g[3:6] -= 2.0 * self.pose_temporal * (state.translation - previous.translation)
            h[6:, 6:] += np.diag(hp)
            h[:6, :6] += 1e-6 * np.trace(h[:6, :6]) / 6.0 * np.eye(6)  # keeps it definite
            lower = np.concatenate([np.full(6, -np.inf), self.lower - psi])
            upper = np.concatenate([np.full(6, np.inf), np.where(pins, 0.0, self.upper) - psi])
            try:
                step = solve_bounded_quadratic(h, g, lower, upper)
            except FacefitError:
                break
            state = FrameState((Rotation.from_rotvec(step[:3]) * rot).as_rotvec(),
                               state.translation + step[3:6],
                               np.clip(psi + step[6:], self.lower, self.upper))
            if len(self.pairs):
                pins = exclusive_pins(state.psi[None], self.pairs)[0]
                state.psi[pins] = 0.0
        return state, self.residuals(state, observed)


def key_frames(fitted: list[int], count: int) -> list[int]:
    """At most ``count`` evenly spaced entries of ``fitted`` (frame indices, in order)."""
    if len(fitted) <= count:
        return list(fitted)
    picks = np.linspace(0, len(fitted) - 1, count).round().astype(int)
    return [fitted[i] for i in np.unique(picks)]


def estimate_identity(fitter: LandmarkFitter, observations: dict[int, np.ndarray],
                      detected: dict[int, np.ndarray], keys: list[int], *,
                      rounds: int = 4, identity: bool = True) -> np.ndarray:
    """One identity for the person from key frames: alternately refit each key frame's pose
    and expression, then take the exact Gauss–Newton step in the identity (its N(0, 1)
    prior weighted by ``identity_prior_weight``; skipped when ``identity`` is False) and,
    with ``calibrate_landmarks``, in the per-landmark offsets (independent 3 × 3 solves),
    for ``rounds`` rounds.

    Returns
    -------
    (n_id,) the identity coefficients; ``fitter`` is left set to them and the offsets.
    """
    opts = fitter.options
    theta = fitter.identity.copy()
    n_id = len(theta)
    states = {k: fitter.fit(observations[k], fitter.initial_state(detected[k]), None,
                            opts.initial_iterations)[0] for k in keys}
    prior = opts.identity_prior_weight * len(fitter.corr) * len(keys)
    id_basis = fitter.identity_basis() if identity else None  # linear models: constant
    n_l = len(fitter.corr)
    for _ in range(rounds):
        h = prior * np.eye(n_id)
        g = -prior * theta
        h_off = np.zeros((n_l, 3, 3))
        g_off = np.zeros((n_l, 3))
        for k in keys:
            state = states[k]
            r_mat = Rotation.from_rotvec(state.rotvec).as_matrix()
            cam = fitter.points(state)
            res = fitter.camera.project(cam) - observations[k]
            err = np.linalg.norm(res, axis=1)
            w = fitter.corr.weights * np.where(err > opts.huber_px,
                                               opts.huber_px / np.maximum(err, 1e-12), 1.0)
            jp = np.einsum("lij,jk->lik", fitter.camera.jacobian(cam), r_mat)  # (L, 2, 3)
            h_off += np.einsum("l,lij,lik->ljk", w, jp, jp)
            g_off -= np.einsum("l,lij,li->lj", w, jp, res)
            if identity:
                jac = np.einsum("lij,ljn->lin", jp, id_basis).reshape(-1, n_id)
                wr = np.repeat(w, 2)
                h += jac.T @ (jac * wr[:, None])
                g -= jac.T @ (wr * res.reshape(-1))
        if identity:
            theta = theta + la.solve(h, g, assume_a="pos")
        if opts.calibrate_landmarks:
            ridge = opts.landmark_offset_weight * len(keys)
            h_off += ridge * np.eye(3)
            g_off -= ridge * fitter.offsets
            fitter.offsets = fitter.offsets + np.linalg.solve(h_off, g_off[..., None])[..., 0]
        fitter.set_identity(theta)
        if identity and not fitter.model.has_constant_jacobians:
            id_basis = fitter.identity_basis()
        states = {k: fitter.fit(observations[k], states[k], None, opts.iterations)[0]
                  for k in keys}
    return theta

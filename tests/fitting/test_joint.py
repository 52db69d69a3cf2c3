"""The joint point-to-plane Gauss–Newton step over coefficients and rigid poses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _synthetic import bilinear_samples, face_model

from facefit.fitting.energies import detail_operator
from facefit.fitting.joint import (
    JointPriors,
    ScanData,
    joint_energy,
    joint_gradient,
    joint_hessian,
    joint_step,
    normal_offset_step,
)
from facefit.fitting.solver import CoefficientBounds, Jacobians
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.subdivision import repeated_midpoint_subdivision
from facefit.geometry.transforms import Similarity
from facefit.geometry.transforms import similarity_increment as pose_increment
from facefit.models.multilinear import hosvd_model


@pytest.fixture(scope="module")
def model():
    return face_model()


def priors_of(model, *, sparsity=0.0):
    n_id, n_ex = model.n_identity, model.n_expression
    bounds = CoefficientBounds(np.full(n_id, 0.5), np.full(n_ex, 0.01), np.full(n_id, -np.inf),
                               np.full(n_id, np.inf), np.zeros(n_ex), np.ones(n_ex))
    return JointPriors(bounds, np.full(n_ex, sparsity))


def scan_data(model, jac, identity, psi, target, rng, *, motion=None):
    """Half the vertices as plane pairs on the target surface, a few as point pairs."""
    m = model.instance(identity, psi)
    if motion is not None:
        m = motion.apply(m)
    n = len(m)
    plane = rng.random(n) < 0.5
    point = ~plane & (rng.random(n) < 0.1)
    normals = vertex_normals(target, model.faces)
    return ScanData(instance=m, jacobians=jac, point_weights=point * 1.0, point_targets=target,
                    plane_weights=plane * 2.0, plane_normals=normals, plane_points=target,
                    centre=model.mean.mean(axis=0))


def test_gradient_matches_finite_differences(model):
    rng = np.random.default_rng(0)
    jac = Jacobians(model.identity_jacobian(), model.expression_jacobian())
    identity = rng.normal(size=model.n_identity)
    expressions = rng.uniform(0.1, 0.6, size=(2, model.n_expression))
    targets = [model.instance(rng.normal(size=model.n_identity), e) for e in expressions]
    scans = [scan_data(model, jac, identity, e, t, rng) for e, t in zip(expressions, targets,
                                                                      strict=True)]
    priors = priors_of(model, sparsity=0.3)
    n_id, n_ex = model.n_identity, model.n_expression
    x0 = np.concatenate([identity, expressions.ravel(), np.zeros(12)])

    def energy(x):
        theta, psi = x[:n_id], x[n_id: n_id + 2 * n_ex].reshape(2, n_ex)
        moved = [pose_increment(x[n_id + 2 * n_ex + 6 * k: n_id + 2 * n_ex + 6 * (k + 1)],
                                s.centre).apply(model.instance(theta, psi[k]))
                 for k, s in enumerate(scans)]
        return joint_energy(scans, priors, theta, psi, instances=moved)

    h = 1e-6
    numeric = np.array([(energy(x0 + h * e) - energy(x0 - h * e)) / (2 * h)
                        for e in np.eye(len(x0))])
    analytic = 2 * joint_gradient(scans, priors, identity, expressions)  # the half gradient
    np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-5 * np.abs(numeric).max())


def test_steps_recover_coefficients_and_poses_from_a_surface(model):
    # The targets are the true surface only (plane pairs slide freely along it): the joint
    # steps must still find the true coefficients and the small motion between the frames.
    rng = np.random.default_rng(1)
    jac = Jacobians(model.identity_jacobian(), model.expression_jacobian())
    truth_id = rng.normal(scale=0.7, size=model.n_identity)
    truth_ex = np.array([[0.5, 0.0, 0.3, 0.0], [0.0, 0.7, 0.0, 0.2]])
    truth_motion = [Similarity.from_rotvec(1.0, [0.02, -0.03, 0.01], [1.5, -1.0, 0.5]),
                    Similarity.from_rotvec(1.0, [-0.01, 0.02, 0.03], [-1.0, 0.5, 2.0])]
    targets = [m.inverse().apply(model.instance(truth_id, e))
               for m, e in zip(truth_motion, truth_ex, strict=True)]
    identity, expressions = np.zeros(model.n_identity), np.zeros((2, model.n_expression))
    motions = [Similarity.identity(), Similarity.identity()]
    n_id, n_ex = model.n_identity, model.n_expression
    # negligible priors: exact data must give the exact answer
    priors = JointPriors(CoefficientBounds(np.full(n_id, 1e-9), np.full(n_ex, 1e-9),
                                           np.full(n_id, -np.inf), np.full(n_id, np.inf),
                                           np.zeros(n_ex), np.ones(n_ex)), np.zeros(n_ex))
    for _ in range(8):
        scans = [scan_data(model, jac, identity, e, t, np.random.default_rng(2), motion=m)
                 for e, t, m in zip(expressions, targets, motions, strict=True)]
        step = joint_step(scans, priors, identity, expressions, motions)
        identity, expressions = step.identity, step.expressions
        motions = [t.compose(m) for t, m in zip(step.motions, motions, strict=True)]
    np.testing.assert_allclose(identity, truth_id, atol=1e-3)
    np.testing.assert_allclose(expressions, truth_ex, atol=1e-3)
    for fitted, true in zip(motions, truth_motion, strict=True):
        # the fit moves the model onto the targets: the inverse of the frames' motion
        np.testing.assert_allclose(fitted.inverse().matrix, true.matrix, atol=1e-4)


def test_normal_offsets_take_detail_along_the_normals(model):
    rng = np.random.default_rng(3)
    jac = Jacobians(model.identity_jacobian(), model.expression_jacobian())
    directions = vertex_normals(model.mean, model.faces)
    detail = np.exp(-np.sum((model.mean - model.mean[np.argmax(model.mean[:, 2])]) ** 2, 1)
                    / (2 * 15.0**2))            # a 1 mm bump on the nose, along the normals
    target = model.mean + detail[:, None] * directions
    scan = scan_data(model, jac, np.zeros(model.n_identity), np.zeros(model.n_expression),
                     target, rng)
    operator = detail_operator(model.mean, model.faces)
    s = normal_offset_step([scan], operator, directions, np.zeros(len(model.mean)),
                           regularizer_weights=np.full(len(model.mean), 0.01),
                           offset_weight=1e-4)
    seen = scan.plane_weights > 0
    # recovered where the scan's planes see the bump (weak regulariser: a few % short)
    assert np.abs(s - detail)[seen].max() < 0.05
    assert s.shape == (len(model.mean),)


def test_lifted_jacobians_give_the_subdivided_models_step(model):
    """Products formed on the coarse mesh and lifted equal those of the explicit fine model."""
    fine = model.subdivided(1)
    lift, faces = repeated_midpoint_subdivision(model.faces, model.n_vertices, 1)
    np.testing.assert_array_equal(faces, fine.faces)
    explicit = Jacobians(fine.identity_jacobian(), fine.expression_jacobian())
    lifted = Jacobians(model.identity_jacobian(), model.expression_jacobian(), lift)
    rng = np.random.default_rng(4)
    identity = rng.normal(size=model.n_identity)
    expressions = rng.uniform(0.1, 0.6, size=(2, model.n_expression))
    targets = [fine.instance(rng.normal(size=model.n_identity), e) for e in expressions]
    priors = priors_of(model, sparsity=0.3)
    results = []
    for jac in (explicit, lifted):
        # the same seed: the same plane and point pairs for both
        scans = [scan_data(fine, jac, identity, e, t, np.random.default_rng(5))
                 for e, t in zip(expressions, targets, strict=True)]
        results.append((joint_hessian(scans, priors),
                        joint_gradient(scans, priors, identity, expressions)))
    np.testing.assert_allclose(lifted.apply(identity, expressions[0]),
                               fine.instance(identity, expressions[0]) - fine.mean, atol=1e-9)
    for explicit_result, lifted_result in zip(*results, strict=True):
        # float32 Gram products (see Jacobians.single): ~1e-6 relative to the largest entry
        scale = np.abs(explicit_result).max()
        np.testing.assert_allclose(lifted_result, explicit_result, atol=1e-5 * scale)


@pytest.fixture(scope="module")
def multilinear():
    """A HOSVD model of a truly bilinear data tensor, two scans of one person, priors."""
    base = face_model(subdivisions=3)
    rng = np.random.default_rng(4)
    model = hosvd_model(bilinear_samples(base, rng), base.faces, ranks=(5, 4))  # exact
    ids = np.array(model.metadata["training_identity_coefficients"])
    exs = np.array(model.metadata["training_expression_coefficients"])
    theta = ids[2] + 0.3 * rng.normal(size=5) * model.identity_prior.sigma
    psis = np.stack([exs[0], exs[3] + 0.3 * rng.normal(size=4) * model.expression_prior.sigma])
    targets = [model.instance(theta, psi) for psi in psis]
    # personalize's prior scale (weight / σ²), here 1e-2: enough to make the bilinear gauge
    # direction (cθ, ψ/c) definite, far too weak to move the fit.
    bounds = CoefficientBounds(1e-2 / model.identity_prior.sigma**2,
                               1e-2 / model.expression_prior.sigma**2, np.full(5, -np.inf),
                               np.full(5, np.inf), np.full(4, -np.inf), np.full(4, np.inf))
    return model, targets, bounds


def test_multilinear_block_steps_never_raise_the_energy(multilinear):
    # What personalisation does for a bilinear model: alternately pin ψ and θ through
    # CoefficientBounds.pinned. With one block fixed the instance is exactly linear in the
    # other, so each step minimises the energy of the free block (and the small pose
    # increments) and the true energy cannot rise; a joint step overshoots here.
    model, targets, bounds = multilinear
    identity = model.identity.copy()
    expressions = np.stack([model.neutral_expression] * 2)
    poses = [Similarity.identity(), Similarity.identity()]

    def energy():
        value = float(np.sum(bounds.identity_precision * identity**2)
                      + np.sum(bounds.expression_precision * expressions**2))
        for pose, psi, target in zip(poses, expressions, targets, strict=True):
            value += float(np.sum((pose.apply(model.instance(identity, psi)) - target) ** 2))
        return value

    def error():
        return max(np.abs(pose.apply(model.instance(identity, psi)) - target).max()
                   for pose, psi, target in zip(poses, expressions, targets, strict=True))

    start, energies = error(), [energy()]
    n = model.n_vertices
    for it in range(40):
        scans = [ScanData(instance=model.instance(identity, psi),
                          jacobians=Jacobians(model.identity_jacobian(identity, psi),
                                              model.expression_jacobian(identity, psi)),
                          point_weights=np.ones(n), point_targets=pose.inverse().apply(target),
                          plane_weights=np.zeros(n), plane_normals=np.zeros((n, 3)),
                          plane_points=np.zeros((n, 3)), centre=model.mean.mean(axis=0))
                 for pose, psi, target in zip(poses, expressions, targets, strict=True)]
        stacked = np.concatenate([identity, expressions.ravel()])
        pin = np.zeros(stacked.size, dtype=bool)
        pin[len(identity):] = it % 2 == 0
        pin[:len(identity)] = it % 2 == 1
        priors = JointPriors(dataclasses.replace(bounds, pinned=np.where(pin, stacked, np.nan)),
                             np.zeros(model.n_expression))
        step = joint_step(scans, priors, identity, expressions, poses)
        identity, expressions = step.identity, step.expressions
        poses = [p.compose(m) for p, m in zip(poses, step.motions, strict=True)]
        energies.append(energy())
    # the pose increments are linearised rotations: second order in steps of ~1e-3 rad
    assert np.all(np.diff(energies) <= 1e-6 * energies[0])
    assert energies[-1] < 1e-3 * energies[0]
    assert error() < 1e-2 * start


def test_a_pinned_identity_gives_the_same_step_from_the_expression_columns(model):
    """With every θ pinned (pass 2), the Hessian skips the identity columns of the plane
    rows; the step equals that of the full Hessian with θ held by its bounds instead."""
    fine = model.subdivided(1)
    lift, _ = repeated_midpoint_subdivision(model.faces, model.n_vertices, 1)
    jac = Jacobians(model.identity_jacobian(), model.expression_jacobian(), lift)
    rng = np.random.default_rng(6)
    identity = rng.normal(size=model.n_identity)
    expressions = rng.uniform(0.1, 0.6, size=(2, model.n_expression))
    targets = [fine.instance(identity, e + rng.normal(scale=0.1, size=e.shape))
               for e in expressions]
    scans = [scan_data(fine, jac, identity, e, t, np.random.default_rng(7))
             for e, t in zip(expressions, targets, strict=True)]
    poses = [Similarity.identity()] * 2
    base = priors_of(model, sparsity=0.3)
    n_id = model.n_identity
    pinned = np.full(n_id + expressions.size, np.nan)
    pinned[:n_id] = identity
    fast = dataclasses.replace(base, bounds=dataclasses.replace(base.bounds, pinned=pinned))
    held = dataclasses.replace(base, bounds=dataclasses.replace(
        base.bounds, identity_lower=identity.copy(), identity_upper=identity.copy()))
    a = joint_step(scans, fast, identity, expressions, poses)
    b = joint_step(scans, held, identity, expressions, poses)
    np.testing.assert_array_equal(a.identity, identity)
    # float32 Grams on both sides, in a different grouping: ~1e-6 relative
    np.testing.assert_allclose(a.expressions, b.expressions, atol=1e-5)
    for m, n in zip(a.motions, b.motions, strict=True):
        np.testing.assert_allclose(m.matrix, n.matrix, atol=1e-6)
    assert np.abs(a.expressions - expressions).max() > 0.01   # the step did move ψ

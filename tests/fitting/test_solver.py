"""Gauss–Newton / IRLS steps: gradients, exact minimisers, bounds, Schur vs alternation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg as la
from _fitting_helpers import bilinear_samples, face_model, person_detail
from scipy.optimize import lsq_linear

from facefit.fitting.energies import charbonnier_weights, detail_operator
from facefit.fitting.solver import (
    CoefficientBounds,
    Jacobians,
    ScanTerms,
    alternate_coefficients_and_offsets,
    coefficient_energy_gradient,
    coefficient_gradient,
    coefficient_hessian,
    quadratic_energy,
    solve_bounded_quadratic,
    solve_coefficients,
    solve_coefficients_and_offsets,
)
from facefit.models.multilinear import hosvd_model

EXPRESSIONS = np.array([[0.0, 0.0, 0.0, 0.0], [0.7, 0.0, 0.3, 0.0], [0.0, 0.8, 0.0, 0.5]])
MU = 1e-3  # personalize's default offset weight


@pytest.fixture(scope="module")
def model():
    return face_model(subdivisions=3)


def make_problem(model, seed: int = 0, bounded: bool = True, noise: float = 0.1,
                 expressions: np.ndarray = EXPRESSIONS):
    """Three scans' linearised terms with the weights personalize uses (λ = 1, γ/2 · ω).

    Targets are a person the model cannot reach exactly (smooth detail + noise), 20 % of the
    data weights are zero (rejected pairs), and the IRLS weights span 0.25/Φ for detail
    residuals around ε = 0.05 mm, i.e. up to 5.
    """
    rng = np.random.default_rng(seed)
    op = detail_operator(model.mean, model.faces)
    jac = Jacobians(model.identity_basis, model.expression_basis)
    theta = rng.normal(size=model.n_identity)
    detail = person_detail(model, 3.0)
    terms = []
    for psi in expressions:
        target = model.instance(theta, psi) + detail + rng.normal(scale=noise,
                                                                  size=model.mean.shape)
        weights = (rng.random(model.n_vertices) > 0.2).astype(float)
        residual = rng.normal(scale=0.05, size=model.mean.shape)
        reg = 0.25 * charbonnier_weights(residual, 0.05)
        terms.append(ScanTerms(model.mean.copy(), jac, target, weights, reg))
    n_id, n_ex = model.n_identity, model.n_expression
    lower, upper = (np.zeros(n_ex), np.ones(n_ex)) if bounded else (
        np.full(n_ex, -np.inf), np.full(n_ex, np.inf))
    bounds = CoefficientBounds(np.ones(n_id), np.full(n_ex, 1e-2), np.full(n_id, -np.inf),
                               np.full(n_id, np.inf), lower, upper)
    return terms, op, bounds


def flat(identity, expressions):
    return np.concatenate([identity, np.ravel(expressions)])


def unflat(x, n_id, n_scans):
    return x[:n_id], x[n_id:].reshape(n_scans, -1)


def energy_of(terms, op, model, bounds, x, offsets=None, mu=0.0):
    identity, expressions = unflat(x, model.n_identity, len(terms))
    return quadratic_energy(terms, op, model.mean, bounds, identity, expressions, offsets, mu)


def numeric_gradient(f, x, h):
    return np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(len(x))])


def test_energy_gradient_and_hessian_match_finite_differences(model):
    terms, op, bounds = make_problem(model)
    rng = np.random.default_rng(1)
    x = rng.normal(scale=0.5, size=model.n_identity + 3 * model.n_expression)
    offsets = rng.normal(scale=0.3, size=model.mean.shape)

    def energy(v):
        return energy_of(terms, op, model, bounds, v, offsets)

    identity, expressions = unflat(x, model.n_identity, 3)
    half_gradient = coefficient_energy_gradient(terms, op, model.mean, bounds, identity,
                                                expressions, offsets)
    # The energy is quadratic: central differences are exact up to rounding (E ≈ 1e3, h = 1e-3).
    np.testing.assert_allclose(2 * half_gradient, numeric_gradient(energy, x, 1e-3),
                               rtol=1e-6, atol=1e-6 * np.abs(half_gradient).max())
    # The normal equations: ½∇E(a) = H a − g, with H from float32 Gram products (≈1e-6).
    hessian = coefficient_hessian(terms, op, bounds)
    rhs = coefficient_gradient(terms, op, model.mean, offsets)
    np.testing.assert_allclose(hessian @ x - rhs, half_gradient,
                               atol=1e-5 * np.abs(rhs).max())
    columns = np.array([numeric_gradient(lambda v: energy(v), x + 1e-2 * e, 1e-3)
                        for e in np.eye(len(x))[:4]])
    second = (columns - numeric_gradient(energy, x, 1e-3)) / 1e-2  # rows of ∇²E = 2H
    np.testing.assert_allclose(second, 2 * hessian[:4], atol=1e-4 * np.abs(hessian).max())


def test_exact_unbounded_solve_has_zero_gradient(model):
    terms, op, bounds = make_problem(model, bounded=False)
    identity, expressions = solve_coefficients(terms, op, model.mean, bounds)
    gradient = coefficient_energy_gradient(terms, op, model.mean, bounds, identity, expressions)
    scale = np.abs(coefficient_gradient(terms, op, model.mean)).max()
    # float32 Gram products leave ~1e-6 of the right-hand side's size.
    assert np.abs(gradient).max() < 1e-5 * scale


def random_spd(rng, n):
    a = rng.normal(size=(n + 5, n)) @ np.diag(rng.uniform(0.05, 5.0, size=n))
    a[:, n // 2:] += 2.0 * rng.normal(size=(n + 5, 1))  # strongly correlated columns
    return a.T @ a + 1e-4 * np.eye(n)


def bvls(hessian, gradient, lower, upper):
    """The same problem as a bounded least-squares one: ½xᵀHx − gᵀx = ½‖Rx − R⁻ᵀg‖² + c."""
    r = la.cholesky(hessian)
    b = la.solve_triangular(r, gradient, trans="T")
    return lsq_linear(r, b, bounds=(lower, upper), method="bvls", tol=1e-14,
                      lsq_solver="exact").x


def objective(hessian, gradient, x):
    return 0.5 * x @ hessian @ x - gradient @ x


@pytest.mark.parametrize("guess", [False, True], ids=["cold", "random-guess"])
@pytest.mark.parametrize("max_iterations", [50, 1], ids=["pdas", "primal-fallback"])
@pytest.mark.parametrize("seed", range(12))
def test_bounded_quadratic_matches_bvls_and_satisfies_kkt(seed, max_iterations, guess):
    """Against scipy's BVLS; max_iterations=1 stops the primal-dual active-set method at
    once, so its fallback (the primal active-set method) must reach the optimum alone. A
    first guess of the active set (here a random, mostly wrong one) changes nothing."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 60))
    hessian = random_spd(rng, n)
    gradient = rng.normal(scale=20.0, size=n)
    lower = np.where(rng.random(n) < 0.7, rng.uniform(-1.0, 0.0, n), -np.inf)
    upper = np.where(rng.random(n) < 0.7, rng.uniform(0.0, 1.0, n), np.inf)
    active = (rng.random(n) < 0.3, rng.random(n) < 0.3) if guess else None
    x = solve_bounded_quadratic(hessian, gradient, lower, upper, max_iterations=max_iterations,
                                active=active)
    reference = bvls(hessian, gradient, lower, upper)
    f, f_ref = objective(hessian, gradient, x), objective(hessian, gradient, reference)
    assert f <= f_ref + 1e-9 * abs(f_ref)
    assert np.all(x >= lower) and np.all(x <= upper)
    # KKT: zero gradient on free variables, pointing out of the box on active ones.
    grad = hessian @ x - gradient
    tol = 1e-8 * np.abs(gradient).max()
    at_lower, at_upper = x <= lower + 1e-12, x >= upper - 1e-12
    free = ~(at_lower | at_upper)
    assert np.all(np.abs(grad[free]) < tol)
    assert np.all(grad[at_lower] > -tol) and np.all(grad[at_upper] < tol)
    assert (at_lower | at_upper).any()  # the bounds matter in every case drawn


def test_bounded_quadratic_all_free_and_all_clamped():
    rng = np.random.default_rng(7)
    hessian = random_spd(rng, 10)
    gradient = rng.normal(size=10)
    free = solve_bounded_quadratic(hessian, gradient, np.full(10, -np.inf), np.full(10, np.inf))
    np.testing.assert_allclose(free, np.linalg.solve(hessian, gradient), rtol=1e-9)
    lower, upper = np.zeros(10), np.ones(10)
    # KKT of x = 0 needs Hx − g = −g ≥ 0; of x = 1 needs H1 − g ≤ 0.
    np.testing.assert_array_equal(
        solve_bounded_quadratic(hessian, -np.abs(gradient) - 1.0, lower, upper), lower)
    np.testing.assert_array_equal(
        solve_bounded_quadratic(hessian, hessian @ upper + 1.0, lower, upper), upper)
    mixed = np.where(np.arange(10) < 5, -np.abs(gradient) - 1e3, np.abs(gradient) + 1e3)
    np.testing.assert_array_equal(solve_bounded_quadratic(hessian, mixed, lower, upper),
                                  (np.arange(10) >= 5).astype(float))


def offsets_gradient(terms, op, mean, identity, expressions, offsets, mu):
    """Half the gradient (N, 3) of quadratic_energy with respect to U*."""
    grad = mu * offsets
    for t, psi in zip(terms, expressions, strict=True):
        m = t.offset + t.jacobians.apply(identity, psi) + offsets
        grad = grad + t.weights[:, None] * (m - t.targets)
        grad = grad + op.T @ (t.regularizer_weights[:, None] * (op @ (m - mean)))
    return grad


@pytest.mark.parametrize("bounded", [False, True])
def test_schur_solution_minimises_the_pass2_energy(model, bounded):
    # Scan 2's true weights leave [0, 1] (U* is shared, it cannot absorb them): bounds bind.
    outside = EXPRESSIONS + np.array([[0, 0, 0, 0], [0, 0, 0, 0], [-0.6, 0.7, 0, 0]])
    terms, op, bounds = make_problem(model, bounded=bounded, expressions=outside)
    identity, expressions, offsets = solve_coefficients_and_offsets(
        terms, op, model.mean, bounds, offset_weight=MU)
    x = flat(identity, expressions)
    e0 = energy_of(terms, op, model, bounds, x, offsets, MU)
    _, lower, upper = bounds.stacked(3)
    if bounded:
        assert np.any((x <= lower + 1e-12) | (x >= upper - 1e-12))  # a bound is active
    # Stationary in U* (unbounded) and in the free coefficients.
    g_u = offsets_gradient(terms, op, model.mean, identity, expressions, offsets, MU)
    scale = np.abs(offsets_gradient(terms, op, model.mean, identity, expressions,
                                    np.zeros_like(offsets), MU)).max()
    assert np.abs(g_u).max() < 1e-6 * scale
    g_a = coefficient_energy_gradient(terms, op, model.mean, bounds, identity, expressions,
                                      offsets)
    free = (x > lower + 1e-12) & (x < upper - 1e-12)
    assert np.abs(g_a[free]).max() < 1e-4 * np.abs(coefficient_gradient(
        terms, op, model.mean)).max()
    # No feasible perturbation lowers it (the minimiser of a convex problem).
    rng = np.random.default_rng(2)
    for step in (1e-1, 1e-3):
        for _ in range(10):
            dx = rng.normal(size=x.size) * step
            du = rng.normal(size=offsets.shape) * step
            x2 = np.clip(x + dx, lower, upper)
            assert energy_of(terms, op, model, bounds, x2, offsets + du, MU) >= e0 * (1 - 1e-9)


def alternation_run(model, sweeps: int):
    """Energies and solutions of the pass-2 alternation, one sweep per call as personalize."""
    terms, op, bounds = make_problem(model)
    hessian = coefficient_hessian(terms, op, bounds)
    offsets = np.zeros_like(model.mean)
    identity, expressions = solve_coefficients(terms, op, model.mean, bounds, offsets=offsets)
    energies = [quadratic_energy(terms, op, model.mean, bounds, identity, expressions, offsets,
                                 MU)]
    for _ in range(sweeps):
        identity, expressions, offsets = alternate_coefficients_and_offsets(
            terms, op, model.mean, bounds, offsets, offset_weight=MU, hessian=hessian,
            identity=identity, expressions=expressions)
        energies.append(quadratic_energy(terms, op, model.mean, bounds, identity, expressions,
                                         offsets, MU))
    exact = solve_coefficients_and_offsets(terms, op, model.mean, bounds, offset_weight=MU)
    e_exact = quadratic_energy(terms, op, model.mean, bounds, *exact, MU)
    return np.array(energies), e_exact, (identity, expressions, offsets), exact


def instances(model, identity, expressions, offsets):
    return np.stack([model.instance(identity, psi) + offsets for psi in expressions])


def test_alternation_is_monotone_and_reaches_the_schur_geometry(model):
    energies, e_exact, alternated, exact = alternation_run(model, sweeps=8)
    # Each half-step minimises the same convex quadratic exactly: never an increase (up to
    # float32 Gram rounding, ~1e-7 relative), and never below the joint minimum.
    assert np.all(np.diff(energies) <= 1e-7 * energies[0])
    assert np.all(energies >= e_exact * (1 - 1e-7))
    assert energies[-1] < energies[0]
    # After the 8 sweeps pass 2 takes, the fitted surfaces and the θ/U* split equal the exact
    # joint minimiser's (the 0.1 mm noise level of the targets is 100 times larger).
    diff = np.linalg.norm(instances(model, *alternated) - instances(model, *exact), axis=2)
    assert diff.max() < 1e-3
    # U* and θ sit in a valley that only the weak priors shape: equal to 0.01 mm / 0.01.
    np.testing.assert_allclose(alternated[2], exact[2], atol=1e-2)
    np.testing.assert_allclose(alternated[0], exact[0], atol=1e-2)


def test_alternation_energy_reaches_the_schur_energy(model):
    """What justifies alternation in pass 2: a few sweeps (with their gauge step) reach the
    exact joint minimum. Without the gauge step the θ/ψ ↔ U* split converged at ≈0.993 per
    sweep here (still 6e-4 above the minimum after 200 sweeps)."""
    energies, e_exact, _, _ = alternation_run(model, sweeps=4)
    assert np.all(np.diff(energies) <= 1e-7 * energies[0])
    gaps = (energies - e_exact) / e_exact
    assert abs(gaps[-1]) <= 1e-6  # measured: 7e-8 after 2 sweeps, -3.6e-9 (float32 Schur) after 3
    assert gaps[0] > 1e-4  # pass 1's point is far from it: the sweeps did the work


def test_stale_hessian_iterations_converge_to_the_exact_solution(model):
    terms, op, bounds = make_problem(model)
    exact = flat(*solve_coefficients(terms, op, model.mean, bounds))
    rng = np.random.default_rng(3)
    # The Hessian of an earlier outer iteration: weights changed by up to ±30 %.
    stale_terms = [ScanTerms(t.offset, t.jacobians, t.targets,
                             t.weights * rng.uniform(0.7, 1.3, t.weights.shape),
                             t.regularizer_weights * rng.uniform(0.7, 1.3, t.weights.shape))
                   for t in terms]
    stale = coefficient_hessian(stale_terms, op, bounds)
    identity = np.zeros(model.n_identity)
    expressions = np.zeros((3, model.n_expression))
    _, lower, upper = bounds.stacked(3)
    errors = []
    for _ in range(25):
        identity, expressions = solve_coefficients(terms, op, model.mean, bounds, hessian=stale,
                                                   identity=identity, expressions=expressions)
        errors.append(np.abs(flat(identity, expressions) - exact).max())
    x = flat(identity, expressions)
    gradient = coefficient_energy_gradient(terms, op, model.mean, bounds, identity, expressions)
    free = (x > lower) & (x < upper)
    assert (~free).any()  # bounds are active, so the step's active set is exercised too
    # The fixed point is the float64 minimiser: its exact gradient vanishes on free variables.
    scale = np.abs(coefficient_gradient(terms, op, model.mean)).max()
    assert np.abs(gradient[free]).max() < 1e-10 * scale
    # The one-shot solve uses a float32 Hessian: equal to ~1e-4 of the coefficients' size.
    assert errors[-1] < 1e-4 * np.abs(exact).max()
    assert errors[3] < 1e-2 * errors[0]  # fast linear convergence, not a lucky last step


@pytest.fixture(scope="module")
def multilinear():
    """A HOSVD model of a truly bilinear data tensor, its targets and the truth."""
    base = face_model(subdivisions=3)
    rng = np.random.default_rng(4)
    samples = bilinear_samples(base, rng)
    model = hosvd_model(samples, base.faces, ranks=(5, 4))  # full ranks: exact
    ids = np.array(model.metadata["training_identity_coefficients"])
    exs = np.array(model.metadata["training_expression_coefficients"])
    theta = ids[2] + 0.3 * rng.normal(size=5) * model.identity_prior.sigma
    psis_true = np.stack([exs[0], exs[3] + 0.3 * rng.normal(size=4) * model.expression_prior.sigma])
    targets = [model.instance(theta, psi) for psi in psis_true]
    # personalize's prior scale (weight / σ²), here 1e-2: enough to make the bilinear gauge
    # direction (cθ, ψ/c) definite, far too weak to move the fit.
    bounds = CoefficientBounds(1e-2 / model.identity_prior.sigma**2,
                               1e-2 / model.expression_prior.sigma**2, np.full(5, -np.inf),
                               np.full(5, np.inf), np.full(4, -np.inf), np.full(4, np.inf))
    return model, detail_operator(model.mean, model.faces), targets, bounds


def multilinear_terms(model, op, targets, identity, expressions):
    terms = []
    for psi, target in zip(expressions, targets, strict=True):
        jac = Jacobians(model.identity_jacobian(identity, psi),
                        model.expression_jacobian(identity, psi))
        m0 = model.instance(identity, psi)
        terms.append(ScanTerms(m0 - jac.identity @ identity - jac.expression @ psi, jac, target,
                               np.ones(model.n_vertices), np.full(model.n_vertices, 1e-3)))
    return terms


def true_energy(model, op, targets, bounds, identity, expressions):
    """The nonlinear energy that the linearised ScanTerms approximate."""
    energy = float(np.sum(bounds.identity_precision * identity**2)
                   + np.sum(bounds.expression_precision * expressions**2))
    for psi, target in zip(expressions, targets, strict=True):
        m = model.instance(identity, psi)
        energy += float(np.sum((m - target) ** 2) + 1e-3 * np.sum((op @ (m - model.mean)) ** 2))
    return energy


def test_multilinear_linearisation_is_first_order_exact(multilinear):
    model, op, targets, bounds = multilinear
    identity = model.identity + 0.1
    expressions = np.stack([model.neutral_expression] * 2) - 0.05
    terms = multilinear_terms(model, op, targets, identity, expressions)
    x = flat(identity, expressions)
    rng = np.random.default_rng(5)
    d = rng.normal(size=x.size)

    def gap(t):
        th, ex = unflat(x + t * d, 5, 2)
        return abs(quadratic_energy(terms, op, model.mean, bounds, th, ex)
                   - true_energy(model, op, targets, bounds, th, ex))

    assert gap(0.0) < 1e-9 * true_energy(model, op, targets, bounds, identity, expressions)
    # Bilinear model: the linearisation error is exactly second order (plus third from ‖·‖²).
    assert gap(1e-3) / gap(5e-4) == pytest.approx(4.0, rel=0.05)
    numeric = numeric_gradient(lambda v: true_energy(model, op, targets, bounds,
                                                     *unflat(v, 5, 2)), x, 1e-5)
    half = coefficient_energy_gradient(terms, op, model.mean, bounds, identity, expressions)
    np.testing.assert_allclose(2 * half, numeric, rtol=1e-5, atol=1e-6 * np.abs(numeric).max())


def block_terms(model, op, targets, identity, expressions, free: str):
    """Exact linear terms in one block (θ or every ψ_k), the other block frozen.

    The frozen block's Jacobian is zeroed (its coefficient is then solved to 0 and ignored)
    and its contribution stays in the offset.
    """
    terms = []
    for psi, target in zip(expressions, targets, strict=True):
        j_id = model.identity_jacobian(identity, psi)
        j_ex = model.expression_jacobian(identity, psi)
        m0 = model.instance(identity, psi)
        if free == "identity":
            offset, j_ex = m0 - j_id @ identity, np.zeros_like(j_ex)
        else:
            offset, j_id = m0 - j_ex @ psi, np.zeros_like(j_id)
        terms.append(ScanTerms(offset, Jacobians(j_id, j_ex), target,
                               np.ones(model.n_vertices), np.full(model.n_vertices, 1e-3)))
    return terms


def test_multilinear_block_gauss_newton_converges(multilinear):
    """θ with every ψ_k fixed, then every ψ_k with θ fixed: the model is linear in each
    block, so each step is the exact block minimiser and the true energy can only go down."""
    model, op, targets, bounds = multilinear
    identity = model.identity.copy()
    expressions = np.stack([model.neutral_expression] * 2)

    def error():
        return max(np.abs(model.instance(identity, psi) - t).max()
                   for psi, t in zip(expressions, targets, strict=True))

    start = error()
    energies = [true_energy(model, op, targets, bounds, identity, expressions)]
    for _ in range(30):
        identity, _ = solve_coefficients(
            block_terms(model, op, targets, identity, expressions, "identity"), op,
            model.mean, bounds)
        energies.append(true_energy(model, op, targets, bounds, identity, expressions))
        _, expressions = solve_coefficients(
            block_terms(model, op, targets, identity, expressions, "expression"), op,
            model.mean, bounds)
        energies.append(true_energy(model, op, targets, bounds, identity, expressions))
    # float32 Gram products: the block minimiser is exact to ~1e-7 of the energy.
    assert np.all(np.diff(energies) <= 1e-7 * energies[0])
    assert energies[-1] < 1e-3 * energies[0]
    assert error() < 1e-2 * start


def test_multilinear_block_steps_never_increase_the_energy(multilinear):
    # What personalisation does for a bilinear model: alternately pin ψ and θ through
    # CoefficientBounds.pinned. With one block fixed the instance is exactly linear in the
    # other, so each step is an exact minimisation and the true energy cannot rise (a joint
    # Gauss-Newton step overshoots here: 15.7 → 25 → 47 mm).
    model, op, targets, bounds = multilinear
    identity = model.identity.copy()
    expressions = np.stack([model.neutral_expression] * 2)
    energies = [true_energy(model, op, targets, bounds, identity, expressions)]
    for step in range(12):
        terms = multilinear_terms(model, op, targets, identity, expressions)
        stacked = np.concatenate([identity, expressions.ravel()])
        pin = np.zeros(stacked.size, dtype=bool)
        pin[len(identity):] = step % 2 == 0
        pin[:len(identity)] = step % 2 == 1
        pinned = dataclasses.replace(bounds, pinned=np.where(pin, stacked, np.nan))
        identity, expressions = solve_coefficients(terms, op, model.mean, pinned)
        energies.append(true_energy(model, op, targets, bounds, identity, expressions))
    # 1e-9 relative: the float32 Gram products of the Hessian, nothing else
    assert np.all(np.diff(energies) <= 1e-9 * energies[0])
    assert energies[-1] < 0.5 * energies[0]


def test_lifted_jacobians_give_the_subdivided_models_normal_equations(model):
    """Products formed on the coarse mesh and lifted equal those of the explicit fine model."""
    from facefit.geometry.subdivision import repeated_midpoint_subdivision

    fine = model.subdivided(1)
    lift, faces = repeated_midpoint_subdivision(model.faces, model.n_vertices, 1)
    np.testing.assert_array_equal(faces, fine.faces)
    explicit_terms, op, bounds = make_problem(fine)
    lifted = Jacobians(model.identity_basis, model.expression_basis, lift)
    lifted_terms = [dataclasses.replace(t, jacobians=lifted) for t in explicit_terms]
    identity = np.linspace(-0.5, 0.5, model.n_identity)
    expressions = np.full((len(explicit_terms), model.n_expression), 0.3)
    offsets = np.random.default_rng(2).normal(scale=0.2, size=fine.mean.shape)
    results = [(coefficient_hessian(t, op, bounds),
                coefficient_energy_gradient(t, op, fine.mean, bounds, identity, expressions,
                                            offsets),
                t[0].jacobians.basis_gram)
               for t in (explicit_terms, lifted_terms)]
    for explicit, lifted_result in zip(*results, strict=True):
        # float32 Gram products (see Jacobians.single): ~1e-6 relative to the largest entry
        scale = np.abs(explicit).max()
        np.testing.assert_allclose(lifted_result, explicit, atol=1e-5 * scale)
    np.testing.assert_allclose(lifted.apply(identity, expressions[0]),
                               fine.instance(identity, expressions[0]) - fine.mean, atol=1e-9)

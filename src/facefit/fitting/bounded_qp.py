"""The exact bounded dense solve of the Gauss–Newton steps.

Box bounds on coefficients (blendshape weights in ``[0, 1]``, units pinned to a value) are
handled exactly on the small dense system of a step by a primal–dual active-set method,
with a monotone primal active-set fallback.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.linalg as la

from facefit.errors import FittingError

log = logging.getLogger(__name__)


def solve_bounded_quadratic(hessian: np.ndarray, gradient: np.ndarray, lower: np.ndarray,
                            upper: np.ndarray, *, max_iterations: int = 50,
                            active: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Exact minimiser of ``½ aᵀ H a − gᵀ a`` subject to ``lower ≤ a ≤ upper``.

    The primal–dual active-set method (Hintermüller, Ito & Kunisch 2002): guess which
    variables sit on a bound from the current point and multipliers, solve for the free
    ones with the others clamped, repeat until the guess no longer changes, at which point
    the KKT conditions hold exactly. It usually needs a handful of dense solves, and one or
    two from a good first guess.

    Parameters
    ----------
    hessian : (P, P) symmetric positive definite
    gradient : (P,)
    lower, upper : (P,)
        Bounds (``∓inf`` where unbounded).
    active : ((P,) bool, (P,) bool), optional
        First guess of the variables at their lower and upper bounds (e.g. those at a bound
        before this step); the solution does not depend on it, only the work does.
    """
    n = len(gradient)

    def solve_free(free: np.ndarray, x: np.ndarray) -> np.ndarray:
        x = x.copy()
        rhs = gradient[free] - hessian[np.ix_(free, ~free)] @ x[~free]
        try:
            factor = la.cho_factor(hessian[np.ix_(free, free)], check_finite=False)
        except la.LinAlgError:
            raise FittingError("the normal equations are singular; check that the scans "
                               "overlap the model and that the priors are positive") from None
        x[free] = la.cho_solve(factor, rhs, check_finite=False)
        return x

    def clamped_solve(at_lower, at_upper, x):
        x = solve_free(~(at_lower | at_upper), np.where(at_lower, lower,
                                                        np.where(at_upper, upper, x)))
        multiplier = hessian @ x - gradient
        multiplier[~(at_lower | at_upper)] = 0.0
        return x, multiplier

    if active is None:
        x = solve_free(np.ones(n, bool), np.zeros(n))
        if np.all(x >= lower) and np.all(x <= upper):
            return x
        multiplier = np.zeros(n)
        at_lower = at_upper = np.zeros(n, bool)
        checked = False  # the all-free guess was just rejected; no fixed point to test yet
    else:
        at_lower = np.isfinite(lower) & np.asarray(active[0], bool)
        at_upper = np.isfinite(upper) & np.asarray(active[1], bool) & ~at_lower
        x, multiplier = clamped_solve(at_lower, at_upper, np.zeros(n))
        checked = True
    # c only balances primal and dual units; the method's fixed point does not depend on it
    c = float(np.mean(np.diag(hessian)))
    for _ in range(max_iterations):
        new_lower = np.isfinite(lower) & (multiplier + c * (lower - x) > 0)
        new_upper = np.isfinite(upper) & (multiplier + c * (upper - x) < 0) & ~new_lower
        if checked and np.array_equal(new_lower, at_lower) and np.array_equal(new_upper,
                                                                              at_upper):
            break
        at_lower, at_upper, checked = new_lower, new_upper, True
        x, multiplier = clamped_solve(at_lower, at_upper, x)
    else:
        # PDAS can cycle on problems far from an M-matrix; finish with the monotone
        # primal active-set method from the point reached.
        return _primal_active_set(hessian, gradient, lower, upper, np.clip(x, lower, upper),
                                  solve_free)
    return np.clip(x, lower, upper)


def _primal_active_set(hessian, gradient, lower, upper, x, solve_free,
                       max_iterations: int = 500) -> np.ndarray:
    """Primal active-set iterations from a feasible ``x`` (monotone, slower than PDAS)."""
    bounded = np.isfinite(lower) | np.isfinite(upper)
    at_lower = bounded & (x <= lower)
    at_upper = bounded & (x >= upper)
    bold = True
    for _ in range(max_iterations):
        free = ~(at_lower | at_upper)
        direction = solve_free(free, x) - x
        with np.errstate(divide="ignore", invalid="ignore"):
            to_upper = np.where(direction > 0, (upper - x) / direction, np.inf)
            to_lower = np.where(direction < 0, (lower - x) / direction, np.inf)
        limits = np.where(free, np.minimum(to_upper, to_lower), np.inf)
        alpha = min(1.0, float(limits.min()))
        x = np.clip(x + alpha * direction, lower, upper)
        if alpha < 1.0:
            blocking = free & (limits <= alpha + 1e-12)
            at_upper = at_upper | (blocking & (direction > 0))
            at_lower = at_lower | (blocking & (direction < 0))
            bold = alpha > 1e-12
            continue
        grad = hessian @ x - gradient
        release = (at_lower & (grad < -1e-10)) | (at_upper & (grad > 1e-10))
        if not release.any():
            return x
        if not bold:
            # a bold release just led nowhere (a released variable was pushed straight
            # back by the others): release only the worst, which must move inwards
            release = np.arange(len(x)) == int(np.argmax(np.abs(grad) * release))
        # Otherwise release every bound whose multiplier has the wrong sign at once: the
        # minimiser over the larger free set lies downhill from x, so the energy keeps
        # falling, at far fewer solves than one release per step (from ψ = 0, with every
        # blendshape weight at its bound, that would be hundreds).
        at_lower &= ~release
        at_upper &= ~release
        bold = True
    log.warning("bounded solve stopped after %d active-set iterations", max_iterations)
    return x


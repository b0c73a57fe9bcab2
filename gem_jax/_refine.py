"""Nonlinear estimates on the GEM manifold: refinement and the constrained 17-point
estimate, solved with optimistix in the gauge-free chart of :mod:`gem_jax._manifold`."""

from typing import Literal

import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float

from ._errors import RESULTS, check_array, check_lines_pair, maybe_throw
from ._gem import gem_matrix, translation_frame
from ._linear import condition, is_central, linear_17pt
from ._manifold import pose_retract
from ._plucker import line_points_near_each_other
from ._solution import PoseEstimate, nan_if, prepare_lines, stop_gradient_tree

Cost = Literal["algebraic", "geometric"]
Solver = Literal["gauss_newton", "levenberg_marquardt"]
Method = Literal["linear", "constrained", "refined"]


def _tolerances(dtype):
    # float32: (1e-5, 1e-7) was measured to stall (max steps on 98% of 1 px problems).
    return (1e-9, 1e-12) if jnp.dtype(dtype) == jnp.float64 else (1e-4, 1e-6)


def make_solver(solver: Solver, dtype):
    """The optimistix solver: Gauss-Newton or Levenberg-Marquardt, both with QR on the
    N×6 Jacobian (optimistix's default; ``lx.Normal(lx.Cholesky())`` on the 6×6 normal
    equations was measured 17× slower under ``jax.vmap`` with jax 0.8)."""
    rtol, atol = _tolerances(dtype)
    if solver == "gauss_newton":
        return optx.GaussNewton(rtol, atol)
    if solver == "levenberg_marquardt":
        return optx.LevenbergMarquardt(rtol, atol)
    raise ValueError(
        f"`solver` must be 'gauss_newton' or 'levenberg_marquardt', got {solver!r}."
    )


def algebraic_residuals(R, t, lines1, lines2):
    """``l2ᵀ 𝓔(R, t) l1`` (N,), computed without forming 𝓔."""
    d1, m1, d2, m2 = lines1[:, :3], lines1[:, 3:], lines2[:, :3], lines2[:, 3:]
    Rd1 = d1 @ R.T
    return jnp.sum(d2 * (jnp.cross(t, Rd1) + m1 @ R.T), -1) + jnp.sum(m2 * Rd1, -1)


def geometric_residuals(R, t, lines1, lines2, p1, p2):
    """First-order (Sampson) bearing error of the generalized epipolar constraint (rad).

    The noise model: each line's direction ``d`` is perturbed in its tangent plane
    while the line pivots about a point ``p`` on it (``p1``, ``p2``: where the two rays
    nearly meet when overlaid; the camera centre for locally central data). With
    ``m = p × d``, the residual is ``d2ᵀ F d1`` with
    ``F = [t]× R + R [p1]× − [p2]× R``, and its Sampson error is
    ``d2ᵀ F d1 / ‖(P1 Fᵀ d2, P2 F d1)‖`` with ``P = I − d dᵀ`` — the distance (in
    radians of bearing) to the nearest pair of rays that satisfies the constraint, to
    first order. Cheap and closed form; at 1 px of an 800 px camera it is within a
    fraction of a percent of the exact angular error.
    """
    d1, m1, d2, m2 = lines1[:, :3], lines1[:, 3:], lines2[:, :3], lines2[:, 3:]
    Rd1 = d1 @ R.T
    Rtd2 = d2 @ R
    Fd1 = jnp.cross(t, Rd1) + m1 @ R.T - jnp.cross(p2, Rd1)
    # Fᵀ d2 = Rᵀ [t]×ᵀ d2 − [p1]× Rᵀ d2 + Rᵀ (p2 × d2)
    Ftd2 = (jnp.cross(d2, t) + jnp.cross(p2, d2)) @ R - jnp.cross(p1, Rtd2)
    num = jnp.sum(d2 * Fd1, -1)
    g1 = Ftd2 - d1 * jnp.sum(d1 * Ftd2, -1, keepdims=True)
    g2 = Fd1 - d2 * jnp.sum(d2 * Fd1, -1, keepdims=True)
    den2 = jnp.sum(g1 * g1, -1) + jnp.sum(g2 * g2, -1)
    tiny = jnp.finfo(num.dtype).tiny
    return num / jnp.sqrt(den2 + tiny)


def _residual_fn(cost: Cost):
    def fn(xi, args):
        l1, l2, sw, p1, p2, R0, t0, G0, gauge = args
        R, t = pose_retract(R0, t0, G0, xi)
        if cost == "algebraic":
            r = algebraic_residuals(R, t, l1, l2)
        else:
            r = geometric_residuals(R, t, l1, l2, p1, p2)
        # For central data the scale of t is a gauge: pin its first-order change.
        return jnp.concatenate([sw * r, gauge * xi[:1]])

    return fn


_RESIDUALS = {c: _residual_fn(c) for c in ("algebraic", "geometric")}


def _solve(l1, l2, w, R0, t0, *, cost, solver, max_steps, central):
    """Minimize the cost over the chart at ``(R0, t0)``; returns (R, t, result, steps,
    cost value)."""
    if cost not in _RESIDUALS:
        raise ValueError(f"`cost` must be 'algebraic' or 'geometric', got {cost!r}.")
    dtype = l1.dtype
    p1, p2 = line_points_near_each_other(l1, l2)
    G0, _ = translation_frame(t0)
    R0, t0, G0 = stop_gradient_tree((R0, t0, G0))
    gauge = jnp.where(central, 1.0, 0.0).astype(dtype)
    args = (l1, l2, jnp.sqrt(w), p1, p2, R0, t0, G0, gauge)
    fn = _RESIDUALS[cost]
    sol = optx.least_squares(
        fn, make_solver(solver, dtype), jnp.zeros(6, dtype), args=args,
        max_steps=max_steps, throw=False,
    )
    R, t = pose_retract(R0, t0, G0, sol.value)
    r = fn(sol.value, args)
    return R, t, RESULTS.promote(sol.result), sol.stats["num_steps"], jnp.sum(r * r)


def _finish(R, t, code, ok, central, steps, cost, throw):
    finite = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    code = RESULTS.where(ok & ~finite, RESULTS.nonfinite_estimate, code)
    bad = ~ok
    out = PoseEstimate(
        nan_if(bad, R), nan_if(bad, t), code, nan_if(bad, gem_matrix(R, t)), ~central,
        jnp.asarray(steps), nan_if(bad, cost),
    )
    return maybe_throw(out, code, throw)


def refine(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    R0: Float[Array, "3 3"],
    t0: Float[Array, "3"],
    weights: Float[Array, " n"] | None = None,
    *,
    cost: Cost = "geometric",
    solver: Solver = "gauss_newton",
    max_steps: int = 30,
    throw: bool = True,
) -> PoseEstimate:
    """Refine the pose ``(R0, t0)`` (``X2 = R X1 + t``) on the (σ+, Γ, Δ) manifold.

    Minimizes ``Σ w_i r_i²`` over the gauge-free 6-dimensional chart at the start
    (``t = t0 + Γ0 xi_t``, ``R = R0 exp(xi_R)``, see :func:`gem_jax.retract`) with
    optimistix Gauss-Newton (default) or
    Levenberg-Marquardt. Costs: ``"algebraic"``, ``r_i = l2ᵀ 𝓔 l1`` in the input
    coordinates; ``"geometric"``, the first-order bearing error of
    :func:`geometric_residuals` (radians; the recommended cost).

    Differentiable: ``jax.grad``/``jax.jacfwd`` of the result with respect to the lines
    use the implicit function theorem at the solution (optimistix ``ImplicitAdjoint``),
    meaningful when ``result`` is successful. The start gets no gradient.
    For central data (scale unobservable) the first-order change of ``‖t‖`` is
    pinned, so ``‖t‖`` stays close to ``‖t0‖``. Needs ``N ≥ 6``.
    """
    lines1, lines2, weights = check_lines_pair(lines1, lines2, weights, min_count=6)
    dtype = lines1.dtype
    R0 = check_array(R0, "R0", (3, 3)).astype(dtype)
    t0 = check_array(t0, "t0", (3,)).astype(dtype)
    l1, l2, w, ok, code = prepare_lines(lines1, lines2, weights, R0, t0)
    R0 = jnp.where(ok, R0, jnp.eye(3, dtype=dtype))
    t0 = jnp.where(ok, t0, 0.0)
    central = is_central(l1, l2)
    R, t, res, steps, c = _solve(
        l1, l2, w, R0, t0, cost=cost, solver=solver, max_steps=max_steps, central=central
    )
    code = RESULTS.where(ok, res, code)
    return _finish(R, t, code, ok, central, steps, c, throw)


def _constrained_from_linear(l1, l2, w, lin, central, *, max_steps):
    cond = condition(l1, l2)
    Rc, tc = cond.pose_to_conditioned(lin.R, lin.t)
    R, t, res, steps, c = _solve(
        cond.lines(l1), cond.lines(l2), w, Rc, tc, cost="algebraic",
        solver="gauss_newton", max_steps=max_steps, central=central,
    )
    R, t = cond.pose_from_conditioned(R, t)
    return R, t, res, steps, c


def constrained_17pt(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    weights: Float[Array, " n"] | None = None,
    *,
    max_steps: int = 30,
    throw: bool = True,
) -> PoseEstimate:
    """The GEM-constrained linear estimate.

    Minimizes the linear 17-point objective ``Σ w_i (l2ᵀ 𝓔 l1)²`` — on the same
    conditioned lines as :func:`linear_17pt` — over true GEMs only, i.e. over the
    (σ+, Γ, Δ) manifold (Theorem 3), by Gauss-Newton from the linear estimate. On a
    GEM the objective needs no normalization (the R blocks fix the scale).

    Projecting the linear 6×6 onto the nearest GEM (:func:`gem_jax.project_to_gem`)
    instead was measured to make the estimate less accurate than the unconstrained
    one (``experiments/projection_start.py``), so it is not used.
    """
    lines1, lines2, weights = check_lines_pair(lines1, lines2, weights)
    lin = linear_17pt(lines1, lines2, weights, throw=False)
    l1, l2, w, ok, code = prepare_lines(lines1, lines2, weights)
    lin_ok = lin.result == RESULTS.successful
    R0 = jnp.where(lin_ok, lin.R, jnp.eye(3, dtype=l1.dtype))
    t0 = jnp.where(lin_ok, lin.t, 0.0)
    central = ~lin.scale_observable
    lin = PoseEstimate(R0, t0, lin.result, lin.matrix, lin.scale_observable, lin.steps, lin.cost)
    R, t, res, steps, c = _constrained_from_linear(l1, l2, w, lin, central, max_steps=max_steps)
    code = RESULTS.where(lin_ok, res, lin.result)
    return _finish(R, t, code, ok, central, steps, c, throw)


def estimate_relative_pose(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    weights: Float[Array, " n"] | None = None,
    *,
    method: Method = "refined",
    cost: Cost = "geometric",
    solver: Solver = "gauss_newton",
    max_steps: int = 30,
    throw: bool = True,
) -> PoseEstimate:
    """Relative pose from ``N ≥ 17`` line correspondences (``X2 = R X1 + t``).

    ``method``: ``"linear"`` (:func:`linear_17pt`), ``"constrained"``
    (:func:`constrained_17pt`) or ``"refined"`` (default: the constrained estimate
    refined by :func:`refine` with ``cost`` and ``solver``). The first failing stage's
    result code is returned; with ``throw=True`` it raises, with ``throw=False`` it is
    returned (per problem under ``jax.vmap``).
    """
    if method not in ("linear", "constrained", "refined"):
        raise ValueError(
            f"`method` must be 'linear', 'constrained' or 'refined', got {method!r}."
        )
    if method == "linear":
        return linear_17pt(lines1, lines2, weights, throw=throw)
    con = constrained_17pt(lines1, lines2, weights, max_steps=max_steps, throw=False)
    if method == "constrained":
        return maybe_throw(con, con.result, throw)
    con_ok = con.result == RESULTS.successful
    R0 = jnp.where(con_ok, con.R, jnp.eye(3, dtype=con.R.dtype))
    t0 = jnp.where(con_ok, con.t, 0.0)
    ref = refine(lines1, lines2, R0, t0, weights, cost=cost, solver=solver,
                 max_steps=max_steps, throw=False)
    code = RESULTS.where(con_ok, ref.result, con.result)
    ref = PoseEstimate(ref.R, ref.t, code, ref.matrix, ref.scale_observable,
                       ref.steps, ref.cost)
    return maybe_throw(ref, code, throw)

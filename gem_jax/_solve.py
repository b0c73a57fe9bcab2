"""The nonlinear solve of a cost over the pose, in the gauge-free chart of
``gem_jax._manifold``: the built-in solvers (``gem_jax._lsq.minimize_pose`` on the
6×6 normal equations of ``gem_jax._costs``) or any optimistix least-squares solver
(on the N residuals, the geometric cost's Jacobian from its closed-form JVP,
``gem_jax._costs.residual_fn``)."""

from typing import Literal

import jax
import jax.numpy as jnp
import optimistix as optx

from ._costs import (
    COST_IN_CHART, RESIDUALS, algebraic_normal_eq, baseline_moments, geometric_normal_eq,
    moment_form, pivots,
)
from ._errors import RESULTS
from ._estimate import stop_gradient_tree
from ._gem import translation_frame
from ._lineax import optimistix_gauss_newton, without_lapack
from ._linalg import spd_solve
from ._lsq import at_solution, minimize_pose
from ._manifold import pose_retract

Solver = (Literal["gauss_newton", "levenberg_marquardt", "optimistix"]
          | optx.AbstractLeastSquaresSolver)


def is_builtin(solver: Solver) -> bool:
    """True for the built-in solvers (by name), False for an optimistix solver."""
    if isinstance(solver, optx.AbstractLeastSquaresSolver):
        return False
    if isinstance(solver, str) and solver in ("gauss_newton", "levenberg_marquardt"):
        return True
    if isinstance(solver, str) and solver == "optimistix":
        return False
    raise ValueError(
        "`solver` must be 'gauss_newton', 'levenberg_marquardt', 'optimistix' or an "
        f"optimistix least-squares solver, got {solver!r}."
    )


def _solve_optimistix(l1, l2, w, p1, p2, R0, t0, *, cost, solver, max_steps, central):
    """The optimistix path: residuals, autodiff Jacobian, ``ImplicitAdjoint``."""
    dtype = l1.dtype
    if isinstance(solver, str):  # "optimistix"
        solver = optimistix_gauss_newton(dtype)
    G0, _ = translation_frame(t0)
    R0, t0, G0 = stop_gradient_tree((R0, t0, G0))
    gauge = jnp.where(central, 1.0, 0.0).astype(dtype)
    args = (l1, l2, jnp.sqrt(w), p1, p2, R0, t0, G0, gauge)
    fn = RESIDUALS[cost]
    sol = optx.least_squares(
        fn, without_lapack(solver), jnp.zeros(6, dtype), args=args,
        max_steps=max_steps, throw=False,
    )
    R, t = pose_retract(R0, t0, G0, sol.value)
    # Gauss-Newton-type solvers keep the residuals at the accepted point they return.
    info = getattr(sol.state, "f_info", None)
    r = getattr(info, "residual", None)
    r = fn(sol.value, args) if r is None else r
    return R, t, RESULTS.promote(sol.result), sol.stats["num_steps"], jnp.sum(r * r)


def solve(l1, l2, w, R0, t0, *, cost, solver, max_steps, central, P=None, origins=None,
          loss="squared", s2=None):
    """Minimize the cost from ``(R0, t0)``; returns (R, t, result, steps, cost value,
    normal): ``normal = (cost, H, Γ)``, the built-in solver's last Gauss-Newton matrix
    of the geometric cost and its chart axes, else None. ``loss``, ``s2``: the robust
    loss of the geometric cost and its squared scale (``gem_jax._losses``;
    built-in solvers only).
    ``P``: the ``gem_jax._costs.moment_form`` of the lines, when the caller has
    it (algebraic cost);
    ``origins``: the rays' camera centres (geometric cost, see
    ``gem_jax._costs.pivots``); ``cost="normalized"``: the algebraic cost over
    the mean squared pivot baseline (built-in solvers only)."""
    p1, p2 = pivots(l1, l2, origins)
    if not is_builtin(solver):
        out = _solve_optimistix(l1, l2, w, p1, p2, R0, t0, cost=cost, solver=solver,
                                max_steps=max_steps, central=central)
        return _check_scale(*out) + (None,)
    dtype = l1.dtype
    sl1, sl2, sw_, sp1, sp2, R0, t0 = stop_gradient_tree((l1, l2, w, p1, p2, R0, t0))
    G0, _ = translation_frame(t0)
    gauge = jnp.where(central, 1.0, 0.0).astype(dtype)
    if cost == "geometric":
        data = (sl1[:, :3], sl2[:, :3], sp1, sp2, jnp.sqrt(sw_))
        normal_eq = geometric_normal_eq(data, G0, loss,
                                        None if s2 is None else jax.lax.stop_gradient(s2))
    else:
        moments = baseline_moments(sp1, sp2, sw_) if cost == "normalized" else None
        P = None if P is None else jax.lax.stop_gradient(P)
        normal_eq = algebraic_normal_eq(moment_form(sl1, sl2, sw_, P), G0, moments)
    R, t, c, steps, converged, H = minimize_pose(
        normal_eq, R0, t0, G0, max_steps=max_steps,
        damped=solver == "levenberg_marquardt", gauge=gauge,
        # The geometric cost only: in the constrained stage's flat valleys (a nearly
        # central rig) the extrapolation also sped the scale's runaway (5 against 2
        # scale_diverged of 8 in tests/test_estimators.py).
        extrapolate=cost == "geometric",
    )
    s2_ = jnp.ones((), dtype) if loss == "squared" else s2
    theta = (l1, l2, w, gauge, p1, p2, s2_)
    if loss != "squared":
        R, t = _newton_polish(COST_IN_CHART[cost, loss], R, t, G0, theta)
    R, t = at_solution(COST_IN_CHART[cost, loss], R, t, G0, theta)
    res = RESULTS.where(converged, RESULTS.successful, RESULTS.nonlinear_max_steps_reached)
    normal = (c, H, G0) if cost == "geometric" else None
    return _check_scale(R, t, res, steps, c) + (normal,)


def _newton_polish(fn, R, t, Gamma, theta):
    """One Newton step on the objective ``fn`` (``gem_jax._costs.cost_in_chart``)
    with its exact Hessian, taken where it is a small step (< 1e-6 in the chart). The
    reweighted iterations of a robust loss converge only linearly, and stop near the
    minimum at a point that jumps with the data as the step count changes; from there
    one Newton step lands within rounding of it, as least squares' Gauss-Newton does by
    itself, so that the implicit-function derivative is that of the minimum
    (``docs/design.md``, "The final refinement and its loss")."""
    theta = jax.lax.stop_gradient(theta)
    xi0 = jnp.zeros(6, t.dtype)
    g = jax.grad(fn)(xi0, R, t, Gamma, theta)
    H = jax.hessian(fn)(xi0, R, t, Gamma, theta)
    dxi = -spd_solve(H, g[:, None])[:, 0]
    take = jnp.all(jnp.isfinite(dxi)) & (jnp.linalg.norm(dxi) < 1e-6)
    return pose_retract(R, t, Gamma, jnp.where(take, dxi, 0.0))


# In the conditioned coordinates the solvers work in (lines at unit RMS distance from
# their meeting point), a translation this long means the cost decreased along the
# scale of t without bound (docs/design.md, "The constrained objective's
# normalization"); a legitimate 1000 m baseline over a 5 m scene is ~200 here.
_MAX_CONDITIONED_T = 1e6


def scale_ran_off(t):
    """True for a finite translation ``t`` (conditioned coordinates) beyond
    ``_MAX_CONDITIONED_T``."""
    return ~(jnp.linalg.norm(t) <= _MAX_CONDITIONED_T) & jnp.all(jnp.isfinite(t))


def _check_scale(R, t, res, steps, c):
    return R, t, RESULTS.where(scale_ran_off(t), RESULTS.scale_diverged, res), steps, c

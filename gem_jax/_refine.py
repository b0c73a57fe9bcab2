"""Nonlinear estimates on the GEM manifold: refinement and the constrained 17-point
estimate, in the gauge-free chart of :mod:`gem_jax._manifold`.

The default solvers (:func:`gem_jax._lsq.minimize_pose`) take the 6×6 normal
equations of each cost in closed form; any optimistix least-squares solver can be
passed instead (``solver=optx.LevenbergMarquardt(rtol, atol)``), which then works on
the N residuals with autodiff Jacobians, more slowly.
"""

from typing import Literal

import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float

from . import _vec as V
from ._errors import RESULTS, check_array, check_lines_pair, maybe_throw
from ._gem import gem_matrix, translation_frame
from ._linear import design_matrix, is_central, linear_core, pose_vector
from ._lsq import at_solution, minimize_pose
from ._manifold import pose_retract
from ._plucker import line_points_near_each_other
from ._solution import PoseEstimate, nan_if, prepare_lines, stop_gradient_tree

Cost = Literal["algebraic", "geometric"]
Solver = Literal["gauss_newton", "levenberg_marquardt"] | optx.AbstractLeastSquaresSolver
Method = Literal["linear", "constrained", "refined"]


def _is_builtin(solver: Solver) -> bool:
    """True for the built-in solvers (by name), False for an optimistix solver."""
    if isinstance(solver, optx.AbstractLeastSquaresSolver):
        return False
    if solver in ("gauss_newton", "levenberg_marquardt"):
        return True
    raise ValueError(
        "`solver` must be 'gauss_newton', 'levenberg_marquardt' or an optimistix "
        f"least-squares solver, got {solver!r}."
    )


def algebraic_residuals(R, t, lines1, lines2):
    """``l2ᵀ 𝓔(R, t) l1`` (N,), computed without forming 𝓔."""
    d1, m1, d2, m2 = (V.cols(x) for x in (lines1[:, :3], lines1[:, 3:], lines2[:, :3], lines2[:, 3:]))
    Rd1 = V.mv(R, d1)
    return V.dot(d2, V.add(V.cross(V.const(t), Rd1), V.mv(R, m1))) + V.dot(m2, Rd1)


def _sampson(R, t, d1, d2, p1, p2, jacobian):
    """Sampson residuals (tuple-vector inputs, see :mod:`gem_jax._vec`) and, if asked,
    their derivatives with respect to ``(δt, ω)`` with ``t → t + δt`` and
    ``R → exp([ω]×) R`` (world-frame rotation), as six (N,) arrays.

    With ``a = R d1``, ``u = R p1`` and the pivot baseline ``q = t + u − p2``: the
    constraint is ``num = q · (a × d2)`` (coplanarity), and because ``a · (d2 × q)``
    and ``d2 · (q × a)`` both equal ``num`` the Sampson denominator collapses to
    ``den² = ‖q × d2‖² + ‖q × a‖² − 2 num² = 2‖q‖² − (q·d2)² − (q·a)² − 2 num²``.
    """
    a, u = V.mv(R, d1), V.mv(R, p1)
    q = V.add(V.const(t), u, V.scale(-1.0, p2))
    c = V.cross(a, d2)
    num, qd, qa = V.dot(q, c), V.dot(q, d2), V.dot(q, a)
    den2 = 2 * V.dot(q, q) - qd * qd - qa * qa - 2 * num * num
    tiny = jnp.finfo(num.dtype).tiny
    inv = jax.lax.rsqrt(den2 + tiny)
    r = num * inv
    if not jacobian:
        return r
    # dr = dnum / den − num d(den²) / (2 den³)
    h = 0.5 * num * inv**3
    g_t = V.add(V.scale(inv + 4 * num * h, c), V.scale(-4 * h, q),
                V.scale(2 * qd * h, d2), V.scale(2 * qa * h, a))
    k = V.add(V.scale(inv + 4 * num * h, V.cross(d2, q)), V.scale(2 * qa * h, q))
    g_w = V.add(V.cross(u, g_t), V.cross(a, k))
    return r, g_t + g_w


def geometric_residuals(R, t, lines1, lines2, p1, p2):
    """First-order (Sampson) bearing error of the generalized epipolar constraint (rad).

    The noise model: each line's direction ``d`` is perturbed in its tangent plane
    while the line pivots about a point ``p`` on it (``p1``, ``p2`` (N, 3): points on
    ``lines1``, ``lines2``, e.g. where the two rays nearly meet when overlaid: the
    camera centre for locally central data; the moments are then ``p × d``). The
    residual is ``d2ᵀ F d1`` with ``F = [t]× R + R [p1]× − [p2]× R``, and its Sampson
    error is ``d2ᵀ F d1 / ‖(P1 Fᵀ d2, P2 F d1)‖`` with ``P = I − d dᵀ``: the distance
    (in radians of bearing) to the nearest pair of rays that satisfies the constraint,
    to first order. Closed form (see :func:`_sampson`); at 1 px of an 800 px camera it
    is within a fraction of a percent of the exact angular error.
    """
    return _sampson(R, t, V.cols(lines1[:, :3]), V.cols(lines2[:, :3]), V.cols(p1),
                    V.cols(p2), False)


def _chart_transform(R, Gamma):
    """``T`` (6, 6) taking chart steps ``(ξ_t, ξ_R)`` to ``(δt, ω) = (Γ ξ_t, R ξ_R)``."""
    Z = jnp.zeros((3, 3), R.dtype)
    return jnp.block([[Gamma, Z], [Z, R]])


def _geometric_normal_eq(data, Gamma):
    d1, d2, p1, p2, sw = data

    def normal_eq(R, t):
        r, J = _sampson(R, t, d1, d2, p1, p2, True)
        M = jnp.stack([x * sw for x in J] + [r * sw])
        MM = M @ M.T
        T = _chart_transform(R, Gamma)
        return MM[6, 6], T.T @ MM[:6, :6] @ T, T.T @ MM[:6, 6]

    return normal_eq


def _algebraic_normal_eq(P, Gamma):
    """``xᵀ P x`` with ``x = pose_vector(R, t)``: N-independent iterations."""

    def normal_eq(R, t):
        x_of = lambda xi: pose_vector(*pose_retract(R, t, Gamma, xi))
        xi0 = jnp.zeros(6, t.dtype)
        x, J = x_of(xi0), jax.jacfwd(x_of)(xi0)
        PJ = P @ J
        return x @ P @ x, J.T @ PJ, PJ.T @ x

    return normal_eq


def _moment_matrix(l1, l2, w):
    A = design_matrix(l1, l2)
    return (A * w[:, None]).T @ A


def _residuals(cost: Cost, R, t, l1, l2, p1, p2):
    if cost == "algebraic":
        return algebraic_residuals(R, t, l1, l2)
    return geometric_residuals(R, t, l1, l2, p1, p2)


def _cost_in_chart(cost: Cost):
    """The objective in the chart at ``(R, t)`` as a differentiable function of the
    data, for the implicit-function derivative (:func:`gem_jax._lsq.at_solution`)."""

    def fn(xi, R, t, Gamma, theta):
        l1, l2, w, gauge = theta
        p1, p2 = line_points_near_each_other(l1, l2)  # unused by "algebraic"
        r = _residuals(cost, *pose_retract(R, t, Gamma, xi), l1, l2, p1, p2)
        return 0.5 * jnp.sum(w * r * r) + 0.5 * gauge * xi[0] ** 2

    return fn


_COST_IN_CHART = {c: _cost_in_chart(c) for c in ("algebraic", "geometric")}


def _residual_fn(cost: Cost):
    def fn(xi, args):
        l1, l2, sw, p1, p2, R0, t0, G0, gauge = args
        r = _residuals(cost, *pose_retract(R0, t0, G0, xi), l1, l2, p1, p2)
        # For central data the scale of t is a gauge: pin its first-order change.
        return jnp.concatenate([sw * r, gauge * xi[:1]])

    return fn


_RESIDUALS = {c: _residual_fn(c) for c in ("algebraic", "geometric")}


def _check_cost(cost):
    if cost not in _RESIDUALS:
        raise ValueError(f"`cost` must be 'algebraic' or 'geometric', got {cost!r}.")


def _solve_optimistix(l1, l2, w, R0, t0, *, cost, solver, max_steps, central):
    """The optimistix path: residuals, autodiff Jacobian, ``ImplicitAdjoint``."""
    dtype = l1.dtype
    p1, p2 = line_points_near_each_other(l1, l2)
    G0, _ = translation_frame(t0)
    R0, t0, G0 = stop_gradient_tree((R0, t0, G0))
    gauge = jnp.where(central, 1.0, 0.0).astype(dtype)
    args = (l1, l2, jnp.sqrt(w), p1, p2, R0, t0, G0, gauge)
    fn = _RESIDUALS[cost]
    sol = optx.least_squares(
        fn, solver, jnp.zeros(6, dtype), args=args,
        max_steps=max_steps, throw=False,
    )
    R, t = pose_retract(R0, t0, G0, sol.value)
    r = fn(sol.value, args)
    return R, t, RESULTS.promote(sol.result), sol.stats["num_steps"], jnp.sum(r * r)


def _solve(l1, l2, w, R0, t0, *, cost, solver, max_steps, central, P=None):
    """Minimize the cost from ``(R0, t0)``; returns (R, t, result, steps, cost value).
    ``P``: the moment matrix of the lines, when the caller has it (algebraic cost)."""
    _check_cost(cost)
    if not _is_builtin(solver):
        return _solve_optimistix(l1, l2, w, R0, t0, cost=cost, solver=solver,
                                 max_steps=max_steps, central=central)
    dtype = l1.dtype
    data = stop_gradient_tree((l1, l2, w, R0, t0))
    sl1, sl2, sw_, R0, t0 = data
    G0, _ = translation_frame(t0)
    gauge = jnp.where(central, 1.0, 0.0).astype(dtype)
    if cost == "geometric":
        p1, p2 = line_points_near_each_other(sl1, sl2)
        cols = (V.cols(sl1[:, :3]), V.cols(sl2[:, :3]), V.cols(p1), V.cols(p2))
        normal_eq = _geometric_normal_eq(cols + (jnp.sqrt(sw_),), G0)
    else:
        P = _moment_matrix(sl1, sl2, sw_) if P is None else jax.lax.stop_gradient(P)
        normal_eq = _algebraic_normal_eq(P, G0)
    R, t, c, steps, converged = minimize_pose(
        normal_eq, R0, t0, G0, max_steps=max_steps,
        damped=solver == "levenberg_marquardt", gauge=gauge,
    )
    R, t = at_solution(_COST_IN_CHART[cost], R, t, G0, (l1, l2, w, gauge))
    res = RESULTS.where(converged, RESULTS.successful, RESULTS.nonlinear_max_steps_reached)
    return R, t, res, steps, c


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

    Minimizes ``Σ w_i r_i²`` over the gauge-free 6-dimensional chart
    (``t = t_k + Γ0 ξ_t``, ``R = R_k exp(ξ_R)``, see :func:`gem_jax.retract`),
    re-centred at each iterate. Costs: ``"algebraic"``, ``r_i = l2ᵀ 𝓔 l1`` in the input
    coordinates (iterations cost O(1) in N: the cost is ``xᵀ P x`` with the 18×18
    moment matrix ``P``); ``"geometric"``, the first-order bearing error of
    :func:`geometric_residuals` (radians; the recommended cost).

    ``solver``: ``"gauss_newton"`` (default) or ``"levenberg_marquardt"``, both on the
    closed-form 6×6 normal equations, converged when a step moves ``R`` by less than
    1e-8 rad and ``t`` by less than 1e-8 (1 + ‖t‖), or changes the cost by less than
    1e-10 of its value (2e-5 and 1e-5 in float32); or any optimistix
    least-squares solver instance (e.g. ``optx.LevenbergMarquardt(1e-9, 1e-12)``), run
    by ``optx.least_squares`` on the N residuals. ``result`` is
    ``nonlinear_max_steps_reached`` when ``max_steps`` steps did not converge.

    Differentiable: ``jax.grad``/``jax.jacfwd`` of the result with respect to the lines
    and weights use the implicit function theorem at the solution (exact Hessian of the
    cost), meaningful when ``result`` is successful. The start gets no gradient.
    For central data (scale unobservable) the change of ``‖t‖`` along ``t̂0`` is
    pinned, so ``‖t‖`` stays close to ``‖t0‖``. Needs ``N ≥ 6``.
    """
    lines1, lines2, weights = check_lines_pair(lines1, lines2, weights, min_count=6)
    _check_cost(cost)
    dtype = lines1.dtype
    R0 = check_array(R0, "R0", (3, 3)).astype(dtype)
    t0 = check_array(t0, "t0", (3,)).astype(dtype)
    l1, l2, w, ok, code = prepare_lines(lines1, lines2, weights, R0, t0)
    out = _refine_core(l1, l2, w, ok, code, is_central(l1, l2), R0, t0, cost=cost,
                       solver=solver, max_steps=max_steps)
    return maybe_throw(out, out.result, throw)


def _refine_core(l1, l2, w, ok, code, central, R0, t0, *, cost, solver, max_steps):
    dtype = l1.dtype
    R0 = jnp.where(ok, R0, jnp.eye(3, dtype=dtype))
    t0 = jnp.where(ok, t0, 0.0)
    R, t, res, steps, c = _solve(
        l1, l2, w, R0, t0, cost=cost, solver=solver, max_steps=max_steps, central=central
    )
    code = RESULTS.where(ok, res, code)
    return _finish(R, t, code, ok, central, steps, c, False)


def _constrained_core(l1, l2, w, ok, central, lin, system, *, max_steps):
    """The constrained estimate from the linear one and its :class:`LinearSystem`."""
    dtype = l1.dtype
    lin_ok = lin.result == RESULTS.successful
    R0 = jnp.where(lin_ok, lin.R, jnp.eye(3, dtype=dtype))
    t0 = jnp.where(lin_ok, lin.t, 0.0)
    cond = system.cond
    Rc, tc = cond.pose_to_conditioned(R0, t0)
    R, t, res, steps, c = _solve(
        system.lines1, system.lines2, w, Rc, tc, cost="algebraic",
        solver="gauss_newton", max_steps=max_steps, central=central, P=system.P,
    )
    R, t = cond.pose_from_conditioned(R, t)
    code = RESULTS.where(lin_ok, res, lin.result)
    # Residuals on conditioned lines are k times those on the input lines.
    return _finish(R, t, code, ok, central, steps, c / cond.k**2, False)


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
    GEM the objective needs no normalization (the R blocks fix the scale). The
    objective is ``xᵀ P x`` with the linear system's 18×18 moment matrix, so the
    iterations cost nothing per correspondence. ``cost`` is reported in the input
    coordinates.

    Projecting the linear 6×6 onto the nearest GEM (:func:`gem_jax.project_to_gem`)
    instead was measured to make the estimate less accurate than the unconstrained
    one (``experiments/projection_start.py``), so it is not used.
    """
    lines1, lines2, weights = check_lines_pair(lines1, lines2, weights)
    l1, l2, w, ok, code = prepare_lines(lines1, lines2, weights)
    central = is_central(l1, l2)
    lin, system = linear_core(l1, l2, w, ok, code, central)
    out = _constrained_core(l1, l2, w, ok, central, lin, system, max_steps=max_steps)
    return maybe_throw(out, out.result, throw)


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
    refined by :func:`refine` with ``cost`` and ``solver``). The input is checked and
    prepared once for all stages. The first failing stage's result code is returned;
    with ``throw=True`` it raises, with ``throw=False`` it is returned (per problem
    under ``jax.vmap``).
    """
    if method not in ("linear", "constrained", "refined"):
        raise ValueError(
            f"`method` must be 'linear', 'constrained' or 'refined', got {method!r}."
        )
    _check_cost(cost)
    lines1, lines2, weights = check_lines_pair(lines1, lines2, weights)
    l1, l2, w, ok, code = prepare_lines(lines1, lines2, weights)
    central = is_central(l1, l2)
    lin, system = linear_core(l1, l2, w, ok, code, central)
    if method == "linear":
        return maybe_throw(lin, lin.result, throw)
    con = _constrained_core(l1, l2, w, ok, central, lin, system, max_steps=max_steps)
    if method == "constrained":
        return maybe_throw(con, con.result, throw)
    # A constrained estimate that merely ran out of steps is still a good start; the
    # refined estimate's own result then decides.
    con_ok = (con.result == RESULTS.successful) | (
        con.result == RESULTS.nonlinear_max_steps_reached)
    R0 = jnp.where(con_ok, con.R, jnp.eye(3, dtype=l1.dtype))
    t0 = jnp.where(con_ok, con.t, 0.0)
    ref = _refine_core(l1, l2, w, ok, code, central, R0, t0, cost=cost, solver=solver,
                       max_steps=max_steps)
    code = RESULTS.where(con_ok, ref.result, con.result)
    ref = PoseEstimate(ref.R, ref.t, code, ref.matrix, ref.scale_observable,
                       ref.steps, ref.cost)
    return maybe_throw(ref, code, throw)

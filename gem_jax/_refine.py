"""Refinement of a pose on the GEM manifold, in the gauge-free chart of
:mod:`gem_jax._manifold`, and the solver glue that the constrained estimate shares.

The default solvers (:func:`gem_jax._lsq.minimize_pose`) take the 6×6 normal
equations of each cost in closed form (:mod:`gem_jax._costs`); any optimistix
least-squares solver can be passed instead (``solver=optx.LevenbergMarquardt(rtol,
atol)``), which then works on the N residuals (the geometric cost's Jacobian from its
closed-form JVP, :func:`gem_jax._costs.residual_fn`), a little more slowly.
"""

import math
from typing import Literal

import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float

from . import _columns as V
from ._jit import filter_jit
from ._costs import (
    COST_IN_CHART, RESIDUALS, algebraic_normal_eq, baseline_moments, behind,
    check_cost, check_origins, geometric_normal_eq, moment_form, pivots, residuals,
    robust_loss,
)
from ._errors import RESULTS, check_array, check_lines_pair, maybe_throw
from ._gem import gem_matrix, translation_frame
from ._lineax import optimistix_gauss_newton, without_lapack
from ._linear import condition, is_central
from ._lsq import at_solution, minimize_pose
from ._manifold import pose_retract
from ._linalg import rounding_floor, spd_solve
from ._estimate import (
    PoseEstimate, nan_if, no_estimate, prepare_lines, stop_gradient_tree,
)

Cost = Literal["algebraic", "geometric"]
Loss = Literal["squared", "huber", "cauchy", "tls"]
Solver = (Literal["gauss_newton", "levenberg_marquardt", "optimistix"]
          | optx.AbstractLeastSquaresSolver)


def _is_builtin(solver: Solver) -> bool:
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
    loss of the geometric cost and its squared scale (:func:`gem_jax._costs.robust_loss`;
    built-in solvers only).
    ``P``: the :func:`gem_jax._costs.moment_form` of the lines, when the caller has
    it (algebraic cost);
    ``origins``: the rays' camera centres (geometric cost, see
    :func:`gem_jax._costs.pivots`); ``cost="normalized"``: the algebraic cost over
    the mean squared pivot baseline (built-in solvers only)."""
    p1, p2 = pivots(l1, l2, origins)
    if not _is_builtin(solver):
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
    """One Newton step on the objective ``fn`` (:func:`gem_jax._costs.cost_in_chart`)
    with its exact Hessian, taken where it is a small step (< 1e-6 in the chart). The
    reweighted iterations of a robust loss converge only linearly, and stop within
    ~1e-8 of the minimum at a point that jumps with the data as the step count
    changes; from there one Newton step lands within rounding of it (measured: the
    implicit-function derivative of a Cauchy refinement then matches central finite
    differences to 4e-10 relative at a step of 1e-7, against 5e-4 without), as least
    squares' Gauss-Newton does by itself."""
    theta = jax.lax.stop_gradient(theta)
    xi0 = jnp.zeros(6, t.dtype)
    g = jax.grad(fn)(xi0, R, t, Gamma, theta)
    H = jax.hessian(fn)(xi0, R, t, Gamma, theta)
    dxi = -spd_solve(H, g[:, None])[:, 0]
    take = jnp.all(jnp.isfinite(dxi)) & (jnp.linalg.norm(dxi) < 1e-6)
    return pose_retract(R, t, Gamma, jnp.where(take, dxi, 0.0))


# In the conditioned coordinates the solvers work in (lines at unit RMS distance from
# their meeting point), a translation this long means the cost decreased along the
# scale of t without bound: measured on 1 of 1000 problems at 4-5 px in the default
# sweep (the constrained estimate's ‖t‖ 1e9-1e10 m against ~1 m, from a linear start
# with ‖t‖ 0.02-0.06); a legitimate 1000 m baseline over a 5 m scene is ~200 here.
_MAX_CONDITIONED_T = 1e6


def scale_ran_off(t):
    """True for a finite translation ``t`` (conditioned coordinates) beyond
    ``_MAX_CONDITIONED_T``."""
    return ~(jnp.linalg.norm(t) <= _MAX_CONDITIONED_T) & jnp.all(jnp.isfinite(t))


def _check_scale(R, t, res, steps, c):
    return R, t, RESULTS.where(scale_ran_off(t), RESULTS.scale_diverged, res), steps, c


def finish(R, t, code, ok, central, steps, cost, observable=None):
    """The :class:`PoseEstimate`, NaN where the input was bad (``~ok``);
    ``observable`` (default ``~central``): its ``scale_observable``."""
    finite = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    code = RESULTS.where(ok & ~finite, RESULTS.nonfinite_estimate, code)
    bad = ~ok | no_estimate(code)
    observable = ~central if observable is None else observable
    return PoseEstimate(
        nan_if(bad, R), nan_if(bad, t), code, nan_if(bad, gem_matrix(R, t)), observable,
        jnp.asarray(steps), nan_if(bad, cost),
    )


# A converged metric pose is contradicted where more than half of the weight meets
# behind a camera at a crossing angle of more than this many RMS errors of the fit.
# Measured at the pipeline's poses (origins given): right poses (< 2° off) at most
# 0.005 of the weight in the fuzz's noisy configurations (1,024 problems each, at 10
# RMS errors), and with ‖t‖ = 100 m against a 6 m scene (4,096 problems each) 0.03
# with mixed rays, 0.13 with locally central ones (0.40 at 10 RMS errors); the wrong
# local minima of that family (success codes 18-180° off) 0.9-1.0 on about half of
# them, whichever margin of 10-30. Without origins (the cameras' stand-ins) no right
# pose of 1,024 each of ten configurations was flagged (docs/reliability.md).
CONTRADICTED_PARALLAX = 20.0


def direction_only(R, t, res, l1, l2, w, central, origins=None, normal=None, cost=None):
    """Where the data determine the rotation and the direction of ``t`` but not the
    metric scale: returns ``(R, t, res, flagged, own)``, with ``t`` the unit direction
    (sign by cheirality), ``R`` the rotation or its twisted pair (below) and ``res``
    successful where ``flagged``, all unchanged
    elsewhere (conditioned coordinates); ``own``: flagged only for the third reason
    below, where the estimate's own ``t`` (input coordinates) gives the direction:
    on 199 such problems with points 200-400 m away its direction was 2.2° from the
    truth (median; 23 more than 5°) against 2.6° (29) for the conditioned ``t``, the
    motion of the lines' meeting point, which differs from it by ``(R − I) m``.
    Flagged:

    - a runaway scale (``res`` is ``scale_diverged``). Measured on a rig 1 mm wide
      (1,024 problems, 1 px): the runaway's rotation as accurate as the converged
      ones' (median 0.023° against 0.025°);
    - a converged metric pose that most rays contradict while its reversal does not:
      more than half of the weight triangulates behind a camera at ``(R, t)``, less
      than a tenth at ``(R, −t)``. On the same nearly central rig 288 of 735
      successes had ``t`` within 0.1° of ``−t_true`` (metric scale ~0.5 m): the
      Sampson error of a nearly central rig hardly tells ``t`` from ``−t``, and the
      least-squares scale from the rig's millimetre offsets takes its sign from the
      noise. At the true pose at most 17 % of the rays were behind (512 problems
      each of nine configurations, with and without origins; 17 % with points
      200-400 m away, ≤ 1 % at 10 px, 9 % at zero translation). A pose
      that is wrong in more than the sign of ``t`` (many rays behind at both signs)
      is left as it is;
    - a converged metric pose whose length of ``t`` the data leave open
      (:func:`scale_spread`): the cost is flat along ``t̂``, or the standard error of
      ``‖t‖`` exceeds both ``‖t‖`` and the unit of the conditioned coordinates (about
      the rig's size, so that a translation near zero, known to be near zero, is not
      flagged). Measured (128 problems each, 1 px unless said): largest ratio of the
      standard error to ``max(‖t‖, 1)`` 0.037 (default), 0.13 (17 points), 0.41
      (10 px), 0.03 (zero translation), 0.004 (cross-camera), 0.034 (float32); the
      flagged ones (points 200-400 m away, a 1 mm rig, a rig that hardly rotates) had
      ``‖t‖`` off by a median 41-230 %. Noise-free locally central rays of a rig
      that only translates leave the cost flat along ``t̂`` (unflagged, they give
      metric successes with ``‖t‖`` 1e5 times too long). With noise that case mostly
      still gives a metric ``t`` that is too short (the noise fixes a spurious scale
      that the local spread cannot see).

    Sign: the one with the smaller weighted count of rays meeting behind their camera
    centres (:func:`gem_jax._costs.behind`, no parallax margin; without ``origins``
    behind the points of the lines nearest the lines' meeting point). No gradient
    flows through the flagged branch.

    With ``cost`` (the geometric cost at ``(R, t)``, the sum of the weighted squared
    errors in radians), also returns ``res`` ``rays_behind`` for a
    metric pose that is not flagged but that the rays contradict: more than half of
    the weight meets behind a camera at a crossing angle (sine) above
    ``CONTRADICTED_PARALLAX`` RMS errors ``σ̂ = (cost / (Σw − 6))^½``, where the sign
    of a depth is not noise (the cameras' stand-ins as above where ``origins`` is
    None). Such poses are wrong local minima (measured 18-180° off with ‖t‖ = 100 m
    against a 6 m scene, and without origins 74-180° off for a rig at rest), and at
    the sign of ``t`` too: those that the reversal of ``t`` explains are flagged
    above."""
    runaway = res == RESULTS.scale_diverged
    # Without the camera centres, each line's point nearest the conditioned origin
    # (the lines' meeting point, inside the rig) stands in for its camera: the points
    # where a pair's lines come closest would be the scene point itself for a
    # cross-camera pair at zero motion, with no depth to sign.
    centres = (jnp.zeros(3, l1.dtype),) * 2 if origins is None else origins
    p1, p2 = jax.lax.stop_gradient(pivots(l1, l2, centres))
    cols = (V.cols(l1[:, :3]), V.cols(l2[:, :3]), V.cols(p1), V.cols(p2))
    R_, t_ = jax.lax.stop_gradient((R, jnp.where(jnp.all(t == 0), jnp.ones_like(t), t)))
    total = jnp.sum(w)
    check = cost is not None
    sigma = (jnp.sqrt(jax.lax.stop_gradient(cost) / jnp.maximum(total - 6.0, 1.0))
             if check else 0.0)
    count = lambda RR, tt, m: jnp.sum(jnp.where(behind(RR, tt, *cols, m), w, 0.0))
    # The twisted pair: (H R, ±t) with H the half turn about t̂ fits a (nearly) central
    # rig's epipolar constraints as well as (R, ±t) (the E-block changes sign only);
    # the depths' signs tell them apart. One pass: (R, ±t) and (H R, ±t) without a
    # margin, and (R, t) with the parallax margin.
    unit = t_ / jnp.linalg.norm(t_)
    H = 2.0 * jnp.outer(unit, unit) - jnp.eye(3, dtype=unit.dtype)
    margins = jnp.stack([0.0, 0.0, 0.0, 0.0, CONTRADICTED_PARALLAX * sigma]).astype(t_.dtype)
    n_plus, n_minus, n_H, n_Hm, n_far = jax.vmap(count)(
        jnp.stack([R_, R_, H @ R_, H @ R_, R_]), jnp.stack([t_, -t_, t_, -t_, t_]), margins)
    metric = (res == RESULTS.successful) & ~central
    wrong_sign = metric & (n_plus > 0.5 * total) & (n_minus < 0.1 * total)
    # The cost's pivots: the centres where given (as above), else where the lines meet.
    q1, q2 = (p1, p2) if origins is not None else jax.lax.stop_gradient(
        pivots(l1, l2, None))
    spread, flat = scale_spread(R_, t_, (cols[0], cols[1], V.cols(q1), V.cols(q2)), w,
                                jax.lax.stop_gradient(normal))
    weak = metric & (flat | (spread > jnp.maximum(jnp.linalg.norm(t_), 1.0)))
    flagged = runaway | wrong_sign | weak
    # A direction-only rotation that puts most rays behind at both signs while its
    # twist puts few there is the twist of the pose.
    twist = flagged & (jnp.minimum(n_plus, n_minus) > 0.5 * total) & (
        jnp.minimum(n_H, n_Hm) < 0.1 * total)
    R_out = jnp.where(twist, H @ R_, R)
    unit = jnp.where(jnp.where(twist, n_Hm < n_H, n_minus < n_plus), -unit, unit)
    res = RESULTS.where(flagged, RESULTS.successful, res)
    if check:
        contradicted = metric & ~flagged & (n_far > 0.5 * total)
        res = RESULTS.where(contradicted, RESULTS.rays_behind, res)
    return (R_out, jnp.where(flagged, unit, t), res, flagged,
            weak & ~runaway & ~wrong_sign & ~twist)


def scale_spread(R, t, cols, w, normal=None):
    """How well the data fix the length of ``t`` at the pose ``(R, t)`` (conditioned
    coordinates), from the Gauss-Newton normal equations ``H`` of the geometric cost
    (``cols``: :func:`gem_jax._costs.geometric_normal_eq`'s data without the weights)
    in the chart whose first axis is ``t̂``. Returns ``(spread, flat)``: ``spread`` the
    standard error of ``‖t‖``, ``σ̂ / √S`` with ``S`` the Schur complement of the
    other five chart directions in ``H`` and ``σ̂² = cost / (n − 6)`` over the ``n``
    weighted rows (``inf`` where ``S ≤ 0``); ``flat``, ``S`` at most ``10 ε`` times
    the curvature across ``t̂`` (the mean of the two other translation axes): the
    cost does not change with the length of ``t``, as for locally central rays of a
    rig that only translates. Measured: 1e-17-1.6e-16 of it there (float64,
    noise-free), ~1e-8 at a rotation of 1e-3 rad; over 8192 default float32
    problems at least 2.9e-6 (``10 ε`` = 1.2e-6 in float32). ``normal``: ``(cost,
    H, Γ0)`` of the solver at ``(R, t)`` in chart axes ``Γ0`` (saves a pass over the
    data: measured 59 µs of a 322 µs refinement per problem, one device)."""
    dtype = t.dtype
    G, _ = translation_frame(t)
    if normal is None:
        cost, H, _ = geometric_normal_eq(cols + (jnp.sqrt(w),), G)(R, t)
    else:  # the solver's own H at (R, t), turned from its chart axes G0 to G
        cost, H, G0 = normal
        T = jnp.eye(6, dtype=dtype).at[:3, :3].set(G0.T @ G)
        H = T.T @ H @ T
    h = H[1:, 0]
    Hr = H[1:, 1:]
    Hr = Hr + jnp.diag(rounding_floor(jnp.diagonal(Hr)))
    schur = H[0, 0] - h @ spd_solve(Hr, h[:, None])[:, 0]
    n = jnp.sum(w > 0).astype(dtype)
    var = cost / jnp.maximum(n - 6.0, 1.0)
    spread = jnp.where(schur > 0, jnp.sqrt(var / jnp.where(schur > 0, schur, 1.0)), jnp.inf)
    flat = schur <= 10 * jnp.finfo(dtype).eps * 0.5 * (H[1, 1] + H[2, 2])
    return spread, flat


def check_input(lines1, lines2, weights, origins1, origins2, *, min_count=17):
    """Shape checks and input preparation shared by the estimators: returns
    ``(l1, l2, w, ok, code, origins)`` (see :func:`gem_jax._estimate.prepare_lines`)."""
    lines1, lines2, weights = check_lines_pair(lines1, lines2, weights, min_count=min_count)
    origins = check_origins(origins1, origins2, lines1.shape[0])
    extra = () if origins is None else tuple(o.astype(lines1.dtype) for o in origins)
    l1, l2, w, ok, code = prepare_lines(lines1, lines2, weights, *extra)
    if origins is not None:
        pad = (w == 0)[:, None]
        origins = tuple(jnp.where(ok & ~pad, o, 0.0) for o in extra)
    return l1, l2, w, ok, code, origins


@filter_jit
def refine(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    R0: Float[Array, "3 3"],
    t0: Float[Array, "3"],
    weights: Float[Array, " n"] | None = None,
    *,
    origins1: Float[Array, "n 3"] | None = None,
    origins2: Float[Array, "n 3"] | None = None,
    cost: Cost = "geometric",
    loss: Loss = "squared",
    loss_scale: float | Float[Array, ""] | None = None,
    solver: Solver = "gauss_newton",
    max_steps: int = 30,
    throw: bool = True,
) -> PoseEstimate:
    """Refine the pose ``(R0, t0)`` (``X2 = R X1 + t``) on the (σ+, Γ, Δ) manifold.

    Minimizes ``Σ w_i ρ(r_i²)`` (``ρ(r²) = r²`` by default) over the gauge-free
    6-dimensional chart
    (``t = t_k + Γ0 ξ_t``, ``R = R_k exp(ξ_R)``, see :func:`gem_jax.retract`),
    re-centred at each iterate. Costs: ``"algebraic"``, ``r_i = l2ᵀ 𝓔 l1`` in the input
    coordinates (iterations cost O(1) in N: the cost is ``xᵀ P x`` with the 18×18
    moment matrix ``P``); ``"geometric"``, the first-order bearing error of
    :func:`geometric_residuals` (radians; the recommended cost).

    ``loss`` (geometric cost, built-in solvers): ``"squared"`` (default, least
    squares), or a robust loss of scale ``s = loss_scale`` (radians, like the
    residuals), so that wrong matches among the correspondences pull the pose less:
    ``"huber"`` (``r²`` up to ``s``, ``2 s |r| − s²`` beyond), ``"cauchy"``
    (``s² log(1 + r²/s²)``) or ``"tls"`` (truncated least squares, ``min(r², s²)``),
    PoseLib's and Ceres' losses of those names. Solved by iteratively reweighted
    Gauss-Newton: each step solves the same 6×6 normal equations with the weights
    ``w ρ'(r²)`` of the current pose (O(N) per step, as for least squares), then one
    Newton step with the exact Hessian of the robust cost (the reweighting converges
    only linearly). ``cost`` in the result is then ``Σ w ρ(r²)``. Truncated least
    squares needs a start within ``loss_scale`` of most correspondences: where fewer
    than 6 end within it the result is ``RESULTS.too_few_inliers``. A traced
    ``loss_scale`` that is not positive and finite gives ``RESULTS.bad_threshold``.

    ``origins1``, ``origins2`` (N, 3): the centre of each ray's camera in its rig frame
    (``gem_jax.rays_from_rig`` returns them). The geometric cost then pivots each ray
    about its own camera centre, the maximum-likelihood noise model for bearings.
    Without them each pair pivots about the points where its two lines come closest:
    exact for locally central correspondences (the same camera in both frames), less
    accurate for cross-camera ones.

    ``solver``: ``"gauss_newton"`` (default) or ``"levenberg_marquardt"``, both on the
    closed-form 6×6 normal equations, converged when a step moves ``R`` by less than
    1e-8 rad and ``t`` by less than 1e-8 (1 + ‖t‖), or changes the cost by less than
    1e-10 of its value (2e-5 and 1e-5 in float32); ``"optimistix"``, optimistix's
    Gauss-Newton on the N residuals (Jacobians by ``jax.linearize``, of the closed-form
    derivatives for the geometric cost), the normal-equations step
    and tolerances set for this chart (:func:`gem_jax.optimistix_gauss_newton`); or any
    optimistix least-squares solver instance (e.g. ``optx.LevenbergMarquardt(1e-9,
    1e-12)``), run by ``optx.least_squares`` on the N residuals, its QR steps replaced
    by the same LAPACK-free normal equations. ``result`` is
    ``nonlinear_max_steps_reached`` when ``max_steps`` steps did not converge.

    Where the data do not determine the metric scale of ``t`` (the iterations run off
    along it, or converge to a pose that has most rays meeting behind the cameras
    while ``−t`` has fewer: a nearly central rig), the result is the rotation and the
    unit direction of ``t`` with the sign that puts fewer rays behind, a success code
    and ``scale_observable`` False; ``cost`` is then the cost of that pose, and no
    gradient flows through it. Where that rotation puts most rays behind at both signs
    while its twisted pair ``H R`` (``H`` the half turn about ``t̂``, the same
    E-block up to sign) puts few there, ``H R`` is returned. With the geometric cost,
    a converged metric pose where most rays, crossing at more than 20
    RMS errors, meet behind a camera is ``rays_behind`` (NaN): a wrong local minimum,
    e.g. the twisted pair of a rig far from its scene (:func:`direction_only`).

    Differentiable: ``jax.grad``/``jax.jacfwd`` of the result with respect to the lines,
    weights, origins and ``loss_scale`` use the implicit function theorem at the
    solution (exact Hessian of the cost, robust loss included), meaningful when
    ``result`` is successful. The start gets no gradient. For central data (scale unobservable) the change of ``‖t‖`` along
    ``t̂0`` is pinned, so ``‖t‖`` stays close to ``‖t0‖``. Needs ``N ≥ 6``.
    """
    l1, l2, w, ok, code, origins = check_input(lines1, lines2, weights, origins1,
                                               origins2, min_count=6)
    check_cost(cost, loss)
    builtin = _is_builtin(solver)
    dtype = l1.dtype
    s2 = None
    if loss != "squared":
        if not builtin:
            raise ValueError(f"`loss={loss!r}` needs a built-in `solver` ('gauss_newton' or "
                             f"'levenberg_marquardt'), got {solver!r}.")
        s2, scale_ok = check_loss_scale(loss_scale, dtype)
        code = RESULTS.where(ok & ~scale_ok, RESULTS.bad_threshold, code)
        ok = ok & scale_ok
    R0 = check_array(R0, "R0", (3, 3)).astype(dtype)
    t0 = check_array(t0, "t0", (3,)).astype(dtype)
    start_ok = jnp.all(jnp.isfinite(R0)) & jnp.all(jnp.isfinite(t0))
    code = RESULTS.where(ok & ~start_ok, RESULTS.nonfinite_input, code)
    ok = ok & start_ok
    out = refine_core(l1, l2, w, ok, code, is_central(l1, l2), R0, t0, cost=cost,
                      solver=solver, max_steps=max_steps, origins=origins, loss=loss, s2=s2)
    return maybe_throw(out, out.result, throw)


def check_loss_scale(loss_scale, dtype):
    """``(s², ok)`` of a robust loss's scale (radians): ``ValueError`` where it is
    missing or a non-positive Python number; ``ok`` False where a traced one is not
    positive and finite (``s²`` is then 1)."""
    if loss_scale is None:
        raise ValueError("`loss_scale` (radians) is needed with a robust `loss`.")
    if isinstance(loss_scale, (int, float)) and not (
            math.isfinite(loss_scale) and loss_scale > 0):
        raise ValueError(f"`loss_scale` must be a positive number of radians, got "
                         f"{loss_scale!r}.")
    s = check_array(loss_scale, "loss_scale", ()).astype(dtype)
    scale_ok = jnp.isfinite(s) & (s > 0)
    return jnp.where(scale_ok, s, 1.0) ** 2, scale_ok


def refine_core(l1, l2, w, ok, code, central, R0, t0, *, cost, solver, max_steps,
                origins=None, cond=None, keep_direction=True, loss="squared", s2=None):
    """:func:`refine` on prepared input; not thrown. The cost is minimized in the
    conditioned coordinates ``cond`` (:func:`gem_jax._linear.condition` of the lines
    unless given), so that the iterations and their convergence tests do not depend
    on the origin or the unit of length of the input: the geometric cost (radians)
    is the same there, the algebraic one is ``k`` times larger per residual.
    ``keep_direction``: where the metric scale is not determined (a runaway, or a
    pose that the rays' cheirality contradicts) the rotation and the unit direction
    of ``t`` are returned, with ``scale_observable`` False (:func:`direction_only`).
    ``loss``, ``s2``: the robust loss of the geometric cost (:func:`solve`)."""
    dtype = l1.dtype
    R0 = jnp.where(ok, R0, jnp.eye(3, dtype=dtype))
    t0 = jnp.where(ok, t0, 0.0)
    cond = condition(l1, l2, w) if cond is None else cond
    corigins = None if origins is None else tuple(cond.points(o) for o in origins)
    Rc, tc = cond.pose_to_conditioned(R0, t0)
    cl1, cl2 = cond.lines(l1), cond.lines(l2)
    R, tc, res, steps, c, normal = solve(
        cl1, cl2, w, Rc, tc, cost=cost, solver=solver,
        max_steps=max_steps, central=central, origins=corigins, loss=loss, s2=s2,
    )
    _, t = cond.pose_from_conditioned(R, tc)
    if loss == "tls":  # fewer than 6 residuals within the scale: nothing is fitted
        r = residuals(cost, R, tc, cl1, cl2, *pivots(cl1, cl2, corigins))
        inside = jnp.sum((w > 0) & (r * r < s2))
        res = RESULTS.where(inside < 6, RESULTS.too_few_inliers, res)
    observable = ~central
    if keep_direction:
        # The direction of the translation of the lines' meeting point (the
        # conditioned origin) as its length grows without bound; no gradient there.
        R, tdir, res, flagged, own = direction_only(
            R, tc, res, cl1, cl2, w, central, corigins, normal,
            c if cost == "geometric" else None)
        R = jnp.where(flagged, jax.lax.stop_gradient(R), R)
        own = own & jnp.any(t != 0)
        t_ = jax.lax.stop_gradient(jnp.where(own, t, 1.0))
        t = jnp.where(flagged, jnp.where(own, t_ / jnp.linalg.norm(t_), tdir), t)
        # Its cost, evaluated where solve evaluated its own (the same pivots).
        r = residuals(cost, R, cond.pose_to_conditioned(R, t)[1], cl1, cl2,
                      *pivots(cl1, cl2, corigins))
        rho = robust_loss(loss, r * r, s2)[0]
        c = jnp.where(flagged, jax.lax.stop_gradient(jnp.sum(w * rho)), c)
        observable = observable & ~flagged
    c = c / cond.k**2 if cost == "algebraic" else c
    code = RESULTS.where(ok, res, code)
    return finish(R, t, code, ok, central, steps, c, observable)

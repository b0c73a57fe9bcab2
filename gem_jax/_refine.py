"""Refinement of a pose on the GEM manifold, in the gauge-free chart of
``gem_jax._manifold``, and the solver glue that the constrained estimate shares.

The default solvers (``gem_jax._lsq.minimize_pose``) take the 6×6 normal
equations of each cost in closed form (``gem_jax._costs``); any optimistix
least-squares solver can be passed instead (``solver=optx.LevenbergMarquardt(rtol,
atol)``), which then works on the N residuals (the geometric cost's Jacobian from its
closed-form JVP, ``gem_jax._costs.residual_fn``), a little more slowly.
"""

import math
from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._conditioning import condition, is_central
from ._costs import check_cost, pivots, residuals
from ._errors import RESULTS, check_array, maybe_throw
from ._estimate import PoseEstimate, check_input, finish
from ._jit import filter_jit
from ._losses import LossName, get_loss
from ._scale import direction_only
from ._solve import Solver, is_builtin, solve

Cost = Literal["algebraic", "geometric"]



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
    loss: LossName = "squared",
    loss_scale: float | Float[Array, ""] | None = None,
    solver: Solver = "gauss_newton",
    max_steps: int = 30,
    throw: bool = True,
) -> PoseEstimate:
    """Refine a pose ``(R0, t0)`` on the GEM manifold: Gauss-Newton on the geometric
    (or algebraic) cost of the correspondences.

    Minimizes ``Σ w_i ρ(r_i²)`` (``ρ(r²) = r²`` by default) over the gauge-free
    6-dimensional chart of the paper's (σ+, Γ, Δ) parametrization (Theorem 3),
    ``t = t_k + Γ_k ξ_t``, ``R = R_k exp(ξ_R)`` ([`gem_jax.pose_retract`][]),
    re-centred at each iterate, in conditioned coordinates (the lines' meeting point at
    the origin, their RMS distance from it 1), so that the iterations do not depend on
    the input's origin or unit of length. Poses map frame 1 to frame 2,
    ``X2 = R X1 + t``. The residuals ``r_i``:

    - ``"geometric"`` (recommended): the first-order (Sampson) bearing error of
      [`gem_jax.geometric_residuals`][], in radians, each ray pivoting about its camera
      centre given in `origins1`, `origins2` (the maximum-likelihood noise model for
      bearings);
    - ``"algebraic"``: ``l2ᵀ 𝓔 l1`` (the paper's eq. 2) in the input coordinates
      (length); an iteration costs nothing per correspondence (``xᵀ P x`` with the
      18×18 moment matrix ``P``).

    A robust `loss` is solved by iteratively reweighted Gauss-Newton (the same 6×6
    normal equations with the weights ``w ρ'(r²)`` of the current pose), then one Newton
    step with the exact Hessian of the robust cost, as the reweighting converges only
    linearly.

    Where the data do not determine the metric scale of ``t`` (the iterations run off
    along it; or converge to a pose that has most rays meeting behind the cameras while
    ``−t`` has fewer, a nearly central rig; or leave ``‖t‖`` open, the cost flat along
    ``t̂`` or its standard error above both ``‖t‖`` and the rig's size), the result is
    the rotation and the unit direction of ``t``, with the sign that puts fewer rays
    behind, a success code and ``scale_observable`` False. Where that rotation puts
    most rays behind at both signs while its twisted pair ``H R`` (``H`` the half turn
    about ``t̂``, the same E-block up to sign) puts few there, ``H R`` is returned. The
    design notes ("Scale observability and direction-only results") give the tests.

    **Arguments:**

    - `lines1`: (N, 6) float Plücker lines ``(d, m)``, ``m = c × d``, in frame 1,
      ``N ≥ 6``, any unit of length (``t`` in it); ``d`` need not be unit.
    - `lines2`: (N, 6) float, the corresponding lines in frame 2, the same unit.
    - `R0`: (3, 3) float, the starting rotation (frame 1 to frame 2), e.g. an
      estimator's ``R``.
    - `t0`: (3,) float, the starting translation, in the lines' unit.
    - `weights`: (N,) float, non-negative per-correspondence weights (default ones);
      weight 0 marks padding.
    - `origins1`, `origins2`: (N, 3) float, each ray's camera centre in its rig frame
      ([`gem_jax.rays_from_rig`][] returns them), both or neither. The geometric cost
      then pivots each ray about its own camera centre, and the rays' cheirality signs
      a direction-only ``t``. Without them each pair pivots about the points where its
      two lines come closest ([`gem_jax.pivots`][]): exact for locally central
      correspondences (the same camera in both frames), less accurate for cross-camera
      ones.
    - `cost`: ``"geometric"`` (default) or ``"algebraic"``, as above.
    - `loss`: ``"squared"`` (default, least squares) or a robust loss of scale
      ``s = loss_scale`` (geometric cost and built-in solvers only), PoseLib's and
      Ceres' losses of those names: ``"huber"`` (``r²`` up to ``s``, ``2 s |r| − s²``
      beyond), ``"cauchy"`` (``s² log(1 + r²/s²)``) or ``"tls"`` (truncated least
      squares, ``min(r², s²)``, which needs a start within ``s`` of most
      correspondences).
    - `loss_scale`: the robust loss's scale ``s`` in radians, like the residuals
      (``px / f`` for a pinhole camera of focal length ``f``), a positive float or a
      scalar array (traced or not); needed with a robust `loss`, unused with
      ``"squared"``.
    - `solver`: ``"gauss_newton"`` (default) or ``"levenberg_marquardt"``, both on the
      closed-form 6×6 normal equations, converged when a step moves ``R`` by less than
      1e-8 rad and ``t`` by less than 1e-8 (1 + ‖t‖) in conditioned units, or changes
      the cost by less than 1e-10 of its value (2e-5 and 1e-5 in float32);
      ``"optimistix"``, optimistix's Gauss-Newton on the N residuals with the
      tolerances of [`gem_jax.optimistix_gauss_newton`][]; or any optimistix
      least-squares solver instance (e.g. ``optx.LevenbergMarquardt(1e-9, 1e-12)``),
      run by ``optx.least_squares`` on the N residuals, its QR steps replaced by
      LAPACK-free normal equations.
    - `max_steps`: int, the most iterations (default 30).
    - `throw`: ``True`` (default) raises ``equinox.EquinoxRuntimeError`` with the
      code's message where ``result`` is not ``successful``; ``False`` returns the
      code (per problem under ``jax.vmap``).

    **Returns:**

    A [`gem_jax.PoseEstimate`][]: ``R``, ``t`` the refined pose (or the rotation and
    the unit direction of ``t``, as above); ``matrix`` ``gem_matrix(R, t)``;
    ``scale_observable`` False for central data (``‖t‖`` then stays close to
    ``‖t0‖``) and for direction-only results; ``steps`` the iterations; ``cost``
    ``Σ w ρ(r²)`` at the returned pose (rad² for the geometric cost, length² in the
    input coordinates for the algebraic one).

    ``ValueError`` where `lines1` or `lines2` is not an (N, 6) floating-point array,
    their N differ or ``N < 6``; where `weights` is not (N,), `R0` not (3, 3), `t0`
    not (3,) (floating-point), or only one of `origins1`, `origins2` is given or either
    is not (N, 3); for an unknown `cost`, `loss` or `solver`; for a robust `loss` with
    ``cost="algebraic"`` or an optimistix solver; for a missing `loss_scale` with a
    robust `loss`, or a non-positive or non-finite Python number. Result codes
    ([`gem_jax.RESULTS`][]): ``nonfinite_input`` (NaN or inf in the lines, weights,
    origins or start), ``degenerate_lines``; ``bad_threshold`` (a `loss_scale` array,
    traced or not, that is not positive and finite); ``nonlinear_max_steps_reached`` where
    `max_steps` steps did not converge (the pose is the last iterate);
    ``too_few_inliers`` (``loss="tls"``: fewer than 6 correspondences end within
    `loss_scale`); ``rays_behind`` (geometric cost: a converged metric pose where most
    rays, crossing at more than 20 RMS errors, meet behind a camera, a wrong local
    minimum such as the twisted pair of a rig far from its scene);
    ``nonfinite_estimate``; with an optimistix solver also its own failure codes.
    Every failure but ``nonlinear_max_steps_reached`` comes with a NaN pose.

    Differentiable: ``jax.grad`` and ``jax.jacfwd`` of the result with respect to the
    lines, weights, origins and `loss_scale` use the implicit function theorem at the
    solution (the exact Hessian of the cost, robust loss included), meaningful where
    ``result`` is successful. The start gets no gradient, nor does a direction-only
    result.
    """
    l1, l2, w, ok, code, origins = check_input(lines1, lines2, weights, origins1,
                                               origins2, min_count=6)
    check_cost(cost, loss)
    builtin = is_builtin(solver)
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
    """[`gem_jax.refine`][] on prepared input; not thrown. The cost is minimized in the
    conditioned coordinates ``cond`` (``gem_jax._conditioning.condition`` of the lines
    unless given), so that the iterations and their convergence tests do not depend
    on the origin or the unit of length of the input: the geometric cost (radians)
    is the same there, the algebraic one is ``k`` times larger per residual.
    ``keep_direction``: where the metric scale is not determined (a runaway, or a
    pose that the rays' cheirality contradicts) the rotation and the unit direction
    of ``t`` are returned, with ``scale_observable`` False (``direction_only``).
    ``loss``, ``s2``: the robust loss of the geometric cost (``solve``)."""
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
        rho = get_loss(loss).loss(r * r, s2)
        c = jnp.where(flagged, jax.lax.stop_gradient(jnp.sum(w * rho)), c)
        observable = observable & ~flagged
    c = c / cond.k**2 if cost == "algebraic" else c
    code = RESULTS.where(ok, res, code)
    return finish(R, t, code, ok, central, steps, c, observable)

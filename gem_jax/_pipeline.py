"""The whole estimate from correspondences: linear, constrained, refined."""

from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._jit import filter_jit
from ._constrained import constrained_solve
from ._costs import check_cost, geometric_residuals, pivots
from ._errors import RESULTS, maybe_throw
from ._gem import gem_matrix
from ._conditioning import is_central
from ._linear import linear_core
from ._estimate import check_input, finish
from ._refine import Cost, refine_core
from ._solve import Solver, is_builtin
from ._rotation_only import REST_RATIO, about_meeting_point, crossing_errors2, fit_rotation
from ._so3 import rotation_angle
from ._estimate import PoseEstimate, nan_if, no_estimate

Method = Literal["linear", "constrained", "refined"]


def pipeline_core(l1, l2, w, ok, code, central, *, method, cost, solver, max_steps,
                  origins=None):
    """[`gem_jax.estimate_relative_pose`][] on prepared input; not thrown."""
    lin, system = linear_core(l1, l2, w, ok, code, central)
    if method == "linear":
        return lin
    con_raw = constrained_solve(l1, l2, w, ok, central, lin, system, max_steps=max_steps)
    con = finish(*con_raw)
    if method == "constrained":
        return con
    # A constrained estimate that merely ran out of steps is still a good start, and so
    # is one whose scale ran off (its last iterate: the refinement then either finds
    # the scale or returns the direction of t). The refined estimate's own result
    # then decides.
    con_ok = (con.result == RESULTS.successful) | (
        con.result == RESULTS.nonlinear_max_steps_reached) | (
        con.result == RESULTS.scale_diverged)
    R0 = jnp.where(con_ok, con_raw[0], jnp.eye(3, dtype=l1.dtype))
    t0 = jnp.where(con_ok, con_raw[1], 0.0)
    if cost == "geometric":  # the refinement's errors, for the two tests of rest
        corigins = None if origins is None else tuple(system.cond.points(o) for o in origins)
        errors2 = _squared_errors(system, corigins)
    if origins is not None and cost == "geometric":
        R0, t0, rest = _start_at_rest_if_cheaper(R0, t0, w, errors2, corigins)
        con_ok = con_ok | rest  # the refinement did not start from the constrained one
    ref = refine_core(l1, l2, w, ok, code, central, R0, t0, cost=cost, solver=solver,
                      max_steps=max_steps, origins=origins, cond=system.cond)
    if cost == "geometric":
        ref = _at_rest_if_stalled(ref, w, central, system, errors2)
    code = RESULTS.where(con_ok, ref.result, con.result)
    bad = no_estimate(code)
    return PoseEstimate(nan_if(bad, ref.R), nan_if(bad, ref.t), code,
                        nan_if(bad, ref.matrix), ref.scale_observable, ref.steps,
                        nan_if(bad, ref.cost))


# Cross-camera pairs (origins apart) that the start at rest needs: as many as the pose
# has degrees of freedom.
_MIN_CROSS_PAIRS = 6


def _start_at_rest_if_cheaper(R0, t0, w, errors2, corigins):
    """The refinement's start: ``(R0, t0)`` (the constrained estimate), or the pose at
    rest ``(I, 0)`` where its geometric cost is lower.

    Near and at rest (``R ≈ I``, ``t ≈ 0``) the GEM is close to ``(E, R) = (0, I)``,
    which the linear stage's elimination of ``R`` (``‖e‖ = 1``) cannot express: its
    estimate, and the constrained one from it, are then degrees off, and the
    refinement from them alone can end up to 180° off with success codes
    (``docs/reliability.md``). So the pose at rest is a second start, judged by the
    same cost (pivoted about the same camera centres) where at least six pairs are
    cross-camera (their two origins apart): a locally central pair's pivot baseline
    vanishes at rest, and with it its Sampson error, so on locally central rays
    alone ``(I, 0)`` costs nothing whatever the motion. Two Sampson passes
    (``errors2``: ``_squared_errors``, about the conditioned camera centres
    ``corigins``). Returns ``(R, t, rest)``."""
    dtype = t0.dtype
    co1, co2 = corigins
    cost = lambda R, t: jnp.sum(w * errors2(R, t))
    eye, zero = jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype)
    apart = jnp.linalg.norm(co1 - co2, axis=-1) > jnp.sqrt(jnp.finfo(dtype).eps)
    cross = jnp.sum((w > 0) & apart)
    at_rest = cost(eye, zero)
    # (A NaN cost at the constrained start also picks the pose at rest.)
    rest = (cross >= _MIN_CROSS_PAIRS) & jnp.isfinite(at_rest) & ~(cost(R0, t0) <= at_rest)
    return jnp.where(rest, eye, R0), jnp.where(rest, zero, t0), rest


def _squared_errors(system, corigins):
    """The squared geometric errors (N,) of the prepared lines as a function of the
    pose ``(R, t)`` (input frames), evaluated in the conditioned coordinates where the
    refinement evaluates them: pivoted about the conditioned camera centres
    ``corigins`` where given."""
    cond = system.cond
    p1, p2 = pivots(system.lines1, system.lines2, corigins)
    return lambda R, t: geometric_residuals(
        R, cond.pose_to_conditioned(R, t)[1], system.lines1, system.lines2, p1, p2) ** 2


# The last iterate of a refinement out of steps counts as at rest when it moves the
# lines' meeting point by at most this share of their RMS distance from it (about the
# rig's size) and turns by at most this many radians from the rotation fit to the
# bearings: stalled iterates at rest sit a median ~2e-4 from both, moving rigs' far
# beyond, wrong matches' wander (docs/design.md, "At rest").
_REST_ITERATE = 1e-2


def _at_rest_if_stalled(ref, w, central, system, errors2):
    """The refined estimate ``ref``, or where it ran out of steps at rest, the rig at
    rest: ``R`` fit to the bearings alone (``gem_jax._rotation_only.fit_rotation``) about
    the lines' meeting point (``t = c − R c`` for the conditioning centre ``c``, which
    is the meeting point: the same pose whatever the origin; ``t ≈ 0`` for a rig near
    it), with a success code.

    Locally central rays of a rig at rest have no baseline, their Sampson errors turn
    with the direction of a vanishing one, and Gauss-Newton may not settle within its
    steps, while the rotation fit to the bearings is as accurate. At rest means: the
    last iterate itself nearly at rest (``_REST_ITERATE``), and the rays without
    parallax beyond the noise, the rotation-only cost (crossing angles,
    ``gem_jax._rotation_only.crossing_errors2``) at most ``REST_RATIO`` times the
    Sampson cost of the last iterate (2 in expectation at rest; a parallax above the
    noise adds to the first only). Without the first, rows of wrong matches, whose
    iterates wander as far in both costs, pass the second (``docs/reliability.md``).
    The cost is then the sum of the crossing errors' squares; the rest is metric for a
    rig (``scale_observable``), not for central data (no translation seen).
    ``errors2``: ``_squared_errors`` of the refinement's pivots."""
    dtype = ref.t.dtype
    cond = system.cond
    stalled = ref.result == RESULTS.nonlinear_max_steps_reached
    R = jnp.where(stalled, ref.R, jnp.eye(3, dtype=dtype))
    t = jnp.where(stalled, ref.t, 0.0)
    e2_moving = errors2(R, t)
    d1, d2 = system.lines1[:, :3], system.lines2[:, :3]
    R_rest = fit_rotation(R, d1, d2, w)
    e2 = crossing_errors2(R_rest, d1, d2)
    Rs, tcs = jax.lax.stop_gradient((R.T @ R_rest, cond.pose_to_conditioned(R, t)[1]))
    near = (jnp.linalg.norm(tcs) <= _REST_ITERATE) & (rotation_angle(Rs) <= _REST_ITERATE)
    rest = stalled & near & (jnp.sum(w * e2) <= REST_RATIO * jnp.sum(w * e2_moving)
                             + jnp.finfo(dtype).eps * jnp.sum(w))
    rest = jax.lax.stop_gradient(rest)
    R_rest, t_rest = about_meeting_point(cond, R_rest)
    R, t = jnp.where(rest, R_rest, ref.R), jnp.where(rest, t_rest, ref.t)
    return PoseEstimate(R, t, RESULTS.where(rest, RESULTS.successful, ref.result),
                        jnp.where(rest, gem_matrix(R, t), ref.matrix),
                        ref.scale_observable | (rest & ~central), ref.steps,
                        jnp.where(rest, jnp.sum(w * e2), ref.cost))


def check_method(method):
    if method not in ("linear", "constrained", "refined"):
        raise ValueError(
            f"`method` must be 'linear', 'constrained' or 'refined', got {method!r}."
        )


@filter_jit
def estimate_relative_pose(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    weights: Float[Array, " n"] | None = None,
    *,
    origins1: Float[Array, "n 3"] | None = None,
    origins2: Float[Array, "n 3"] | None = None,
    method: Method = "refined",
    cost: Cost = "geometric",
    solver: Solver = "gauss_newton",
    max_steps: int = 30,
    throw: bool = True,
) -> PoseEstimate:
    """Relative pose ``X2 = R X1 + t`` from ``N ≥ 17`` correspondences, all right: the
    linear estimate, constrained, then refined.

    The stages are [`gem_jax.linear_17pt`][], [`gem_jax.constrained_17pt`][] (the
    normalized objective) from it, and [`gem_jax.refine`][] from that, with `cost` and
    `solver`; the input is checked and prepared once for all of them, and the first
    failing stage's result code is returned. Poses map frame 1 to frame 2. With origins
    and the geometric cost the refinement starts from the pose at rest ``(I, 0)``
    instead of the constrained estimate where that costs less and at least six pairs
    are cross-camera (their two origins apart): the linear stage cannot express a rig
    that does not move. Where the refinement (geometric cost) runs out of steps on rays
    without parallax beyond the noise (locally central rays of a rig at rest, whose
    Sampson errors then measure nothing), the rig is at rest: ``R`` is fit to the
    bearings alone and turns the rig about the lines' meeting point (``t ≈ 0``), with a
    success code. The design notes ("Scale observability and direction-only results",
    "At rest") give the tests. Every correspondence is assumed right: with wrong
    matches use [`gem_jax.estimate_relative_pose_robust`][].

    **Arguments:**

    - `lines1`: (N, 6) float Plücker lines ``(d, m)``, ``m = c × d``, in frame 1,
      ``N ≥ 17``, any unit of length (``t`` comes back in it); ``d`` need not be unit.
    - `lines2`: (N, 6) float, the corresponding lines in frame 2, the same unit.
    - `weights`: (N,) float, non-negative per-correspondence weights (default ones);
      weight 0 marks padding, so that ragged problems share one shape under
      ``jax.vmap``.
    - `origins1`, `origins2`: (N, 3) float, each ray's camera centre in its rig frame
      ([`gem_jax.rays_from_rig`][]), both or neither; used by the geometric cost (see
      [`gem_jax.refine`][]; without them each pair pivots about the points where its
      lines come closest) and for the start at rest; unused by the algebraic cost.
    - `method`: ``"linear"``, ``"constrained"`` or ``"refined"`` (default): the stage
      whose estimate is returned.
    - `cost`: the refinement's cost, ``"geometric"`` (default, radians) or
      ``"algebraic"`` ([`gem_jax.refine`][]).
    - `solver`: the refinement's solver, ``"gauss_newton"`` (default),
      ``"levenberg_marquardt"``, ``"optimistix"`` or an optimistix least-squares solver
      ([`gem_jax.refine`][]); the constrained stage always runs the built-in
      Gauss-Newton.
    - `max_steps`: int, the most iterations of each nonlinear stage (default 30).
    - `throw`: ``True`` (default) raises ``equinox.EquinoxRuntimeError`` with the
      code's message where ``result`` is not ``successful``; ``False`` returns the
      code (per problem under ``jax.vmap``).

    **Returns:**

    A [`gem_jax.PoseEstimate`][], that of the stage `method` names (see there); for
    ``"refined"``: ``R``, ``t`` the refined pose, or where the data do not determine
    the metric scale the rotation and the unit direction of ``t`` with
    ``scale_observable`` False; ``steps`` and ``cost`` the refinement's, at rest
    ``cost`` the sum of the squared crossing errors of the bearings (rad²).

    ``ValueError`` for a bad `method`, `cost` or `solver`, and where `lines1` or
    `lines2` is not an (N, 6) floating-point array, their N differ or ``N < 17``,
    `weights` is not (N,), or only one of `origins1`, `origins2` is given or either is
    not (N, 3). Result codes ([`gem_jax.RESULTS`][]): those of the stages. A failure
    of the linear stage (``nonfinite_input``, ``degenerate_lines``, ``rank_deficient``,
    ``nonfinite_estimate``) or of the constrained one ends the pipeline; for
    ``"refined"`` a constrained estimate out of steps or with a runaway scale still
    starts the refinement, whose code (``nonlinear_max_steps_reached``,
    ``rays_behind``, ...) is returned. Every failure but
    ``nonlinear_max_steps_reached`` comes with a NaN pose.

    Differentiable as its last stage (implicit function theorem at the optimum for
    ``"constrained"`` and ``"refined"``).
    """
    check_method(method)
    check_cost(cost)
    is_builtin(solver)
    l1, l2, w, ok, code, origins = check_input(lines1, lines2, weights, origins1, origins2)
    out = pipeline_core(l1, l2, w, ok, code, is_central(l1, l2), method=method,
                        cost=cost, solver=solver, max_steps=max_steps, origins=origins)
    return maybe_throw(out, out.result, throw)

"""The whole estimate from correspondences: linear, constrained, refined."""

from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._jit import filter_jit
from ._constrained import constrained_solve
from ._costs import behind, check_cost, geometric_residuals, pivots
from ._errors import RESULTS, maybe_throw
from ._gem import gem_matrix
from ._conditioning import is_central
from ._linalg import eigh
from ._linear import linear_core
from ._estimate import check_input, finish
from ._refine import Cost, refine_core
from ._solve import Solver, is_builtin
from ._robust.hypotheses import poses_from_essential
from ._robust.sampler import groups
from ._rotation_only import REST_RATIO, about_meeting_point, crossing_errors2, fit_rotation
from ._so3 import frame_from_direction, rotation_angle, skew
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
    corigins = None if origins is None else tuple(system.cond.points(o) for o in origins)
    # The conditioned lines' pivots, of the refinement's errors and of the fallback.
    cpivots = pivots(system.lines1, system.lines2, corigins) if cost == "geometric" else None
    # A rank-deficient linear system: the start from the minimal solvers, where the
    # data determine the pose.
    need = ok & ~central & (lin.result == RESULTS.rank_deficient)
    Rm, tm, minimal = _minimal_fallback(need, system, w, corigins, cpivots)
    R0, t0 = jnp.where(minimal, Rm, R0), jnp.where(minimal, tm, t0)
    con_ok = con_ok | minimal
    if cost == "geometric":  # the refinement's errors, for the two tests of rest
        errors2 = _squared_errors(system, cpivots)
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


def _minimal_fallback(need, system, w, corigins, cpivots=None):
    """``_minimal_start`` where ``need`` (a bool scalar), else ``(I, 0, False)``,
    computed only where some problem needs it: a ``lax.cond`` on one problem, and under
    ``jax.vmap`` (which would turn that into a select running both branches for every
    problem) one ``lax.cond`` on whether any problem of the batch needs it
    (``_minimal_if``)."""
    # What the start reads, and only that; no derivative: the refinement's is taken
    # at its optimum.
    inputs = jax.lax.stop_gradient((system.cond, system.lines1, system.lines2, w,
                                    corigins if cpivots is None else None, cpivots))
    return _minimal_if(need, inputs)


def _no_start(inputs):
    """``(I, 0, False)``: no start, for ``_minimal_fallback``'s ``inputs``."""
    dtype = inputs[1].dtype
    return jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype), jnp.zeros((), bool)


@jax.custom_batching.custom_vmap
def _minimal_if(need, inputs):
    return jax.lax.cond(need, lambda a: _minimal_start(*a), _no_start, inputs)


@_minimal_if.def_vmap
def _minimal_if_vmap(axis_size, in_batched, need, inputs):
    """The batched ``_minimal_if``: the start of every problem of the batch where any
    of them needs it (kept where it does), nothing otherwise."""
    need = need if in_batched[0] else jnp.broadcast_to(need, (axis_size,))
    inputs = jax.tree_util.tree_map(
        lambda x, b: x if b else jnp.broadcast_to(x, (axis_size, *x.shape)), inputs,
        in_batched[1])

    def run(a):
        R, t, found = jax.vmap(lambda a: _minimal_start(*a))(a)
        return R, t, found & need

    out = jax.lax.cond(jnp.any(need), run, jax.vmap(_no_start), inputs)
    return out, (True, True, True)


def _minimal_start(cond, cl1, cl2, w, corigins, cpivots=None):
    """A start for the refinement where the linear system is rank-deficient although
    the data determine the pose: ``(R, t, found)`` in the input frames, a function of
    the data alone (no key, no threshold: every correspondence is assumed right).
    ``cond``: the conditioning (``gem_jax._conditioning.Conditioning``) of the lines
    ``cl1``, ``cl2`` (N, 6), with weights ``w`` (N,); ``corigins``: the conditioned
    camera centres or None; ``cpivots``: the lines' pivots where already computed.

    The rays of one camera pair (one camera of frame 1 and one of frame 2, through
    centres ``a`` and ``c``; a locally central camera is one) give at most 8
    independent rows of the linear system, so it is rank-deficient where one pair
    holds more rays than the others make up for (11 or 12 of 17 on one camera). That
    pair alone is a central two-view problem, ``d2ᵀ [b]× R d1 = 0`` with its baseline
    ``b = R a + t − c``, which its rays determine: its essential matrix is the least
    eigenvector of their 8-point system; of its two rotations and two directions of
    ``b`` (``gem_jax._robust.hypotheses.poses_from_essential``) the one that puts most
    of those rays in front of both cameras is kept (the twisted pair fits the GEM too,
    for a rig that only translates every correspondence); and the length of ``b``
    solves the linear least squares of the other pairs' GEM residuals, which are
    linear in ``t`` (a unit length where they do not fix it: the refinement then
    returns the direction of ``t``). The pairs are grouped as in the robust estimator
    (``gem_jax._robust.sampler.groups``, by the pivots: the camera centres, or the
    points where the two lines of a locally central pair meet), the largest one used.

    ``found`` is False where that pair's rays do not fix its essential matrix (fewer
    than 8 independent ones), where the pose is not finite, and where the pattern of
    pairs admits another pose that fits every constraint exactly. A pose that takes a
    pair's centre ``a`` to ``c`` zeroes its baseline, so its constraints hold whatever
    its rays; the other rays' residuals are then linear in the rotation
    (``_fixed_pivot_rows``). Such poses form a family of three dimensions for the
    largest pair (turns about its centre), and of one for the two largest where their
    centres are as far apart in both frames (turns about the line through them,
    which also keep in place every pair on that line); the pose is not determined
    where the other rays constrain the family by at most three independent equations
    (rank of their rows) or by at most one: e.g. locally central rays all but one of
    which come from two cameras (a turn that fits them all besides the true pose), an
    axial rig, or a single ray repeated."""
    n, dtype = cl1.shape[0], cl1.dtype
    eps = jnp.finfo(dtype).eps
    p1, p2 = pivots(cl1, cl2, corigins) if cpivots is None else cpivots
    order, start, size, _, n_valid = groups(p1, p2, w > 0)
    # Everything in the sorted order (one gather), the pairs contiguous.
    X = jnp.concatenate([cl1, cl2, p1, p2, w[:, None]], 1)[order]
    cl1, cl2, p1, p2, w = X[:, :6], X[:, 6:12], X[:, 12:15], X[:, 15:18], X[:, 18]
    pos = jnp.arange(n)
    # The two largest camera pairs, by their first positions, and their centres.
    gsize = jnp.where((pos == start) & (pos < n_valid), size, 0)
    g1 = jnp.argmax(gsize)
    g2 = jnp.argmax(jnp.where(pos == g1, -1, gsize))
    member = (pos >= g1) & (pos < g1 + gsize[g1])
    a1, c1, a2, c2 = X[jnp.stack([g1, g2]), 12:18].reshape(4, 3)
    d1, d2 = cl1[:, :3], cl2[:, :3]
    # The largest pair's 8-point system; poses that keep one or two pairs in place.
    q = (d2[:, :, None] * d1[:, None, :]).reshape(n, 9)
    G = _fixed_pivot_rows(cl1, cl2, a1, c1)
    Q8, GG = jnp.einsum("kni,kn,knj->kij", jnp.stack([q, G]), jnp.stack([w * member, w]),
                        jnp.stack([q, G]))
    u, v = a2 - a1, c2 - c1
    nu, nv = jnp.linalg.norm(u), jnp.linalg.norm(v)
    far = jnp.sqrt(eps) * (1.0 + jnp.max(jnp.abs(jnp.concatenate([p1, p2]))))
    line = (nu > far) & (jnp.abs(nu - nv) <= far)  # a pose takes a2 to c2 too
    ua, uc = u / jnp.where(line, nu, 1.0), v / jnp.where(line, nv, 1.0)
    Fa, Fc = jax.vmap(frame_from_direction)(jnp.stack([ua, uc]))
    R0 = Fc @ Fa.T  # takes ua to uc
    P = jnp.outer(uc, uc)
    B = jnp.stack([(P @ R0).reshape(9), ((jnp.eye(3, dtype=dtype) - P) @ R0).reshape(9),
                   (skew(uc) @ R0).reshape(9)], 1)  # vec Q(θ) = B (1, cos θ, sin θ)
    lam, vec = jax.vmap(eigh)(jnp.stack([Q8, GG, jnp.pad(B.T @ GG @ B, ((0, 6), (0, 6)))]))
    E = vec[0][:, 0].reshape(3, 3)
    # Of E's two rotations and two directions of b, the one that puts most of the
    # pair's rays in front of both cameras (the twisted pair fits the GEM too: for a
    # rig that only translates it fits every correspondence).
    Rs, b = poses_from_essential(E)
    Rs, bs = jnp.concatenate([Rs, Rs]), jnp.stack([b, b, -b, -b])
    front = jax.vmap(lambda R, b: jnp.sum(member & ~behind(R, c1 - R @ a1 + b, d1, d2, p1, p2,
                                                           0.0)))(Rs, bs)
    k = jnp.argmax(front)
    R, b = Rs[k], bs[k]
    # t = t0 + s b, s by least squares of the other pairs' GEM residuals, which are
    # linear in t (1 where they do not fix it: the scale is then open).
    t0 = c1 - R @ a1
    g = jnp.cross(d1 @ R.T, d2)
    h = jnp.sum(d2 * (cl1[:, 3:] @ R.T), -1) + jnp.sum(cl2[:, 3:] * (d1 @ R.T), -1)
    wo = jnp.where(member, 0.0, w)
    gb, r0 = g @ b, g @ t0 + h
    den = jnp.sum(wo * gb * gb)
    sure = den > eps * jnp.sum(wo * r0 * r0)
    t = t0 + jnp.where(sure, -jnp.sum(wo * gb * r0) / jnp.where(sure, den, 1.0), 1.0) * b
    tol = 10 * eps**0.75
    fixed = lam[0, 1] > tol * jnp.trace(Q8)  # one essential matrix
    # Of three dimensions, held by three independent rays at most; of one, by one.
    open_ = (lam[1, 5] <= tol * jnp.sum(w)) | (line & (lam[2, 7] <= tol * jnp.sum(w)))
    found = fixed & ~open_ & jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    R, t = cond.pose_from_conditioned(R, t)
    return R, t, found


def _fixed_pivot_rows(l1, l2, a, b):
    """The residuals of the GEM constraint (N,) for the poses ``(Q, b − Q a)`` that
    take the point ``a`` of frame 1 to ``b`` of frame 2, as a linear function of
    ``Q``: rows (N, 9) with residual ``rows @ vec(Q)`` (row-major ``vec``).
    ``E = [b]× Q − Q [a]×`` gives ``d2ᵀ Q m1' + m2'ᵀ Q d1`` with the moments about
    ``a`` and ``b``, ``m1' = m1 − a × d1``, ``m2' = m2 − b × d2``: zero for the rays
    through ``a`` and ``b``, whose baseline such a pose makes vanish."""
    d1, d2 = l1[:, :3], l2[:, :3]
    m1 = l1[:, 3:] - jnp.cross(a[None], d1)
    m2 = l2[:, 3:] - jnp.cross(b[None], d2)
    return (m2[:, :, None] * d1[:, None, :] + d2[:, :, None] * m1[:, None, :]).reshape(-1, 9)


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


def _squared_errors(system, cpivots):
    """The squared geometric errors (N,) of the prepared lines as a function of the
    pose ``(R, t)`` (input frames), evaluated in the conditioned coordinates where the
    refinement evaluates them: pivoted about ``cpivots``, the conditioned lines'
    pivots (``gem_jax.pivots``, about the conditioned camera centres where given)."""
    cond = system.cond
    p1, p2 = cpivots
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

    Where the linear system is rank-deficient (one camera pair holding more rays than
    its at most 8 independent equations count for, e.g. 11 or 12 of 17 rays on one
    camera) but the data determine the pose, ``"refined"`` starts the refinement from
    the minimal solvers instead: the essential matrix of the largest camera pair (by
    the origins, or for locally central rays by the points where the two lines meet),
    its rotation and baseline direction chosen by cheirality, the baseline's length by
    least squares of the other pairs' constraints. That start is a deterministic
    function of the data (no key, no threshold), computed only for the problems that
    need it (also under ``jax.vmap``, where a batch without such a problem skips it).
    Where the pattern of camera pairs admits a second exact pose (all rays but at most
    one on two cameras or on one line of cameras, all but at most three on one camera,
    with locally central rays), the result stays ``rank_deficient``. ``"linear"`` and
    ``"constrained"`` return their stage's estimate as it is: ``rank_deficient`` there.
    The design notes ("The minimal start") give the reasons.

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
    ``nonfinite_estimate``) or of the constrained one ends the pipeline, except that
    for ``"refined"`` a ``rank_deficient`` linear stage with a start from the minimal
    solvers (above) goes on to the refinement, and a constrained estimate out of steps
    or with a runaway scale still starts it; the refinement's code
    (``nonlinear_max_steps_reached``, ``rays_behind``, ...) is then returned. Every
    failure but ``nonlinear_max_steps_reached`` comes with a NaN pose.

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

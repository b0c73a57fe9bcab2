"""The costs of a pose on line correspondences: the algebraic residual of the GEM
constraint and the first-order (Sampson) bearing error, with their 6×6 normal
equations in the gauge-free chart ([`gem_jax.pose_retract`][]).

A ray is a line *and* a pivot: the point about which its direction is perturbed by
noise, its camera centre. Where the caller gives the camera centres (``origins1``,
``origins2``) they are the pivots; otherwise the points where the two lines of a pair
come closest stand in for them ([`gem_jax.pivots`][]).
"""

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Float

from . import _columns as V
from ._gem import design_matrix, pose_vector
from ._manifold import pose_retract
from ._plucker import line_points_near_each_other
from ._linalg import factored, qr_r, rsqrt
from ._losses import LOSSES, get_loss
from ._so3 import vee


def algebraic_residuals(
    R: Float[Array, "3 3"], t: Float[Array, "3"],
    lines1: Float[Array, "n 6"], lines2: Float[Array, "n 6"],
) -> Float[Array, " n"]:
    """The algebraic residuals ``l2ᵀ 𝓔(R, t) l1`` of the generalized epipolar
    constraint at a pose.

    The paper's eq. 2 with ``𝓔 = [[[t]× R, R], [R, 0]]``, computed without forming
    ``𝓔``: ``d2ᵀ [t]× R d1 + d2ᵀ R m1 + m2ᵀ R d1``, zero where the line ``l2`` meets
    ``l1`` moved into frame 2 (``X2 = R X1 + t``). The cost of
    ``refine(..., cost="algebraic")`` and, summed in squares, of the linear stage
    ([`gem_jax.linear_17pt`][]).

    **Arguments:**

    - `R`: (3, 3) float, the rotation from frame 1 to frame 2.
    - `t`: (3,) float, the translation, in the lines' unit of length.
    - `lines1`: (N, 6) float Plücker lines ``(d, m)``, ``m = c × d``, in frame 1.
    - `lines2`: (N, 6) float, the corresponding lines in frame 2.

    **Returns:**

    (N,) float residuals, in units of length for unit directions (the lines are used
    as given, not normalized). No checks: shapes must match.
    """
    d1, m1, d2, m2 = (V.cols(x) for x in (lines1[:, :3], lines1[:, 3:], lines2[:, :3], lines2[:, 3:]))
    Rd1 = V.mv(R, d1)
    return V.dot(d2, V.add(V.cross(V.const(t), Rd1), V.mv(R, m1))) + V.dot(m2, Rd1)


def _coplanarity(R, t, d1, d2, p1, p2):
    """Ray 1 in frame 2 (direction ``a = R d1``, pivot ``R p1 + t``; ``u = R p1``) and
    the baseline ``q = t + u − p2`` from pivot 2 to it; returns ``(d2, a, u, q)``, on
    (N, 3) arrays or, where ``d1`` is one, on tuple-vectors (``gem_jax._columns``)."""
    if isinstance(d1, tuple):
        a, u = V.mv(R, d1), V.mv(R, p1)
        return d2, a, u, V.add(V.const(t), u, V.scale(-1.0, p2))
    a, u = d1 @ R.T, p1 @ R.T
    return d2, a, u, t[None, :] + u - p2


def _dot(x, y):
    """Rowwise dot products of (N, 3) arrays or of tuple-vectors."""
    return V.dot(x, y) if isinstance(x, tuple) else jnp.sum(x * y, -1)


def _cross(x, y):
    return V.cross(x, y) if isinstance(x, tuple) else jnp.cross(x, y)


def _behind(a, d2, qd, qa, min_parallax):
    c = _dot(a, d2)
    crossing = 1.0 - c * c > min_parallax * min_parallax
    return crossing & ((c * qd - qa < 0) | (qd - c * qa < 0))


def behind(R, t, d1, d2, p1, p2, min_parallax):
    """Cheirality: ``True`` (N,) where the two rays, triangulated at ``(R, t)`` (the
    closest points ``p2 + λ2 d2`` and ``R (p1 + λ1 d1) + t``), meet behind either
    pivot (``λ1 < 0`` or ``λ2 < 0``) although they cross at an angle whose sine
    exceeds ``min_parallax``. Below that angle the sign of a depth is noise (distant
    points, zero baseline) and nothing is claimed. Meaningful where the pivots are the
    camera centres (the ``origins``). With ``c = a · d2``, ``(1 − c²) λ1 = c (q·d2) −
    q·a`` and ``(1 − c²) λ2 = q·d2 − c (q·a)`` (``a``, ``q``: ``sampson``)."""
    d2, a, _, q = _coplanarity(R, t, d1, d2, p1, p2)
    return _behind(a, d2, _dot(q, d2), _dot(q, a), min_parallax)


def sampson(R, t, d1, d2, p1, p2, jacobian, min_parallax=None):
    """Sampson residuals (N,) and, if asked, their derivatives (N, 6) with respect to
    ``(δt, ω)`` with ``t → t + δt`` and ``R → exp([ω]×) R`` (world-frame rotation);
    the directions and pivots ``d1``, ``d2``, ``p1``, ``p2`` as (N, 3) arrays or as
    tuple-vectors (``gem_jax._columns``). With ``min_parallax`` (and no Jacobian) the
    residuals and ``behind``, from the same intermediate products.

    With ``a = R d1``, ``u = R p1`` and the pivot baseline ``q = t + u − p2``: the
    constraint is ``num = q · (a × d2)`` (coplanarity), and because ``a · (d2 × q)``
    and ``d2 · (q × a)`` both equal ``num`` the Sampson denominator collapses to
    ``den² = ‖q × d2‖² + ‖q × a‖² − 2 num² = 2‖q‖² − (q·d2)² − (q·a)² − 2 num²``.

    The residuals alone are computed in the form of ``d1`` (tuple-vectors: one
    elementwise kernel, the faster form for the robust estimator's many scores), the
    derivatives on (N, 3) arrays (``R`` applied as a product, the faster form there
    with [`gem_jax.COMPILER_OPTIONS`][]; ``docs/design.md``, "Dots where they replace
    kernels").
    """
    if jacobian:
        d1, d2, p1, p2 = (jnp.stack(x, -1) if isinstance(x, tuple) else x
                          for x in (d1, d2, p1, p2))
    d2, a, u, q = _coplanarity(R, t, d1, d2, p1, p2)
    c = _cross(a, d2)
    if isinstance(q, tuple):
        num, qd, qa, qq = _dot(q, c), _dot(q, d2), _dot(q, a), _dot(q, q)
    else:  # the four rowwise dots as one reduction (one kernel)
        num, qd, qa, qq = jnp.sum(q[:, None, :] * jnp.stack([c, d2, a, q], 1), -1).T
    den2 = 2 * qq - qd * qd - qa * qa - 2 * num * num
    # A pair whose pivot baseline vanishes (q = 0: a locally central pair at zero
    # motion) constrains nothing and its residual is 0/0: the floor ε makes it 0
    # with a finite derivative, and leaves every baseline above ~√ε (the estimators
    # call this in conditioned units) unchanged.
    inv = rsqrt(den2 + jnp.finfo(num.dtype).eps)
    r = num * inv
    if not jacobian:
        return r if min_parallax is None else (r, _behind(a, d2, qd, qa, min_parallax))
    # dr = dnum / den − num d(den²) / (2 den³)
    h = 0.5 * num * inv**3
    col = lambda x: x[:, None]
    g_t = col(inv + 4 * num * h) * c - col(4 * h) * q + col(2 * qd * h) * d2 + col(2 * qa * h) * a
    k = col(inv + 4 * num * h) * jnp.cross(d2, q) + col(2 * qa * h) * q
    g_w = jnp.cross(u, g_t) + jnp.cross(a, k)
    return r, jnp.concatenate([g_t, g_w], -1)


def geometric_residuals(
    R: Float[Array, "3 3"], t: Float[Array, "3"],
    lines1: Float[Array, "n 6"], lines2: Float[Array, "n 6"],
    p1: Float[Array, "n 3"], p2: Float[Array, "n 3"],
) -> Float[Array, " n"]:
    """The geometric residuals: the first-order (Sampson) bearing error of the
    generalized epipolar constraint, in radians.

    The noise model: each line's direction ``d`` is perturbed in its tangent plane
    while the line pivots about a point ``p`` on it, its camera centre. With
    ``a = R d1`` and the pivot baseline ``q = t + R p1 − p2`` (``X2 = R X1 + t``), the
    constraint is the coplanarity ``num = q · (a × d2)`` (equivalently ``d2ᵀ F d1``
    with ``F = [t]× R + R [p1]× − [p2]× R``: eq. 2 for the moments ``p × d``), and the
    residual is its Sampson error ``num / √(2‖q‖² − (q·d2)² − (q·a)² − 2 num²)``: the
    distance, in radians of bearing, to the nearest pair of rays that satisfies the
    constraint, to first order. A pair whose pivot baseline vanishes (``q = 0``)
    constrains nothing and gives 0. The cost of [`gem_jax.refine`][]
    (``cost="geometric"``) and the inlier test of
    [`gem_jax.estimate_relative_pose_robust`][]; the design notes ("The
    maximum-likelihood floor and the pivot") derive it.

    **Arguments:**

    - `R`: (3, 3) float, the rotation from frame 1 to frame 2.
    - `t`: (3,) float, the translation, in the unit of the pivots.
    - `lines1`: (N, 6) float lines in frame 1 with unit directions; only the
      directions ``d1`` are read (the pivots place the lines).
    - `lines2`: (N, 6) float, the corresponding lines in frame 2, unit directions.
    - `p1`: (N, 3) float, a point on each line of `lines1` about which it pivots: its
      camera centre, as [`gem_jax.pivots`][] returns it.
    - `p2`: (N, 3) float, the same for `lines2`.

    **Returns:**

    (N,) float residuals in radians (signed). No checks: shapes must match.
    """
    return sampson(R, t, lines1[:, :3], lines2[:, :3], p1, p2, False)


def _foot(lines, c):
    """The point (N, 3) of each (unit-direction) line nearest to ``c``, one point (3,)
    or one per line (N, 3)."""
    d, m = lines[:, :3], lines[:, 3:]
    f = jnp.cross(d, m)
    return f + d * jnp.sum((jnp.broadcast_to(c, f.shape) - f) * d, -1, keepdims=True)


def pivots(lines1, lines2, origins=None):
    """The pivots of the geometric cost: the points about which each pair's rays turn
    under bearing noise.

    With the camera centres, each moved onto its line (a no-op for a centre that lies
    on it); without them, the points where the two lines of each pair come closest
    when overlaid in one frame (their foot points where they are nearly parallel).
    The latter is the camera centre for locally central correspondences (the same
    camera in both frames) but not for cross-camera ones, whose cost is then pivoted
    about the wrong points: pass the origins where they are known.

    **Arguments:**

    - `lines1`: (N, 6) float Plücker lines ``(d, m)`` in frame 1, unit directions.
    - `lines2`: (N, 6) float, the corresponding lines in frame 2, unit directions.
    - `origins`: ``(origins1, origins2)``, each (N, 3) float, the rays' camera centres
      in their rig frames ([`gem_jax.rays_from_rig`][]), or None (default).

    **Returns:**

    ``(p1, p2)``, each (N, 3) float: points on `lines1` and `lines2`, the `p1`, `p2`
    of [`gem_jax.geometric_residuals`][].
    """
    if origins is None:
        return line_points_near_each_other(lines1, lines2)
    p = jax.vmap(_foot)(jnp.stack([lines1, lines2]), jnp.stack(origins))  # both at once
    return p[0], p[1]


def chart_transform(R, Gamma):
    """``T`` (6, 6) taking chart steps ``(ξ_t, ξ_R)`` to ``(δt, ω) = (Γ ξ_t, R ξ_R)``."""
    Z = jnp.zeros((3, 3), R.dtype)
    return jnp.block([[Gamma, Z], [Z, R]])


def geometric_normal_eq(data, Gamma, loss="squared", s2=None):
    """``(R, t) -> (cost, H, g)`` of the weighted Sampson cost in the chart at
    ``(R, t)``; ``data = (d1, d2, p1, p2, sqrt(w))``, the first four (N, 3) arrays or
    tuple-vectors (``sampson``). With a
    robust ``loss`` (``gem_jax._losses``, scale ``√s2`` in radians) the cost is
    ``Σ w ρ(r²)`` and ``(H, g)`` the normal equations of iteratively reweighted
    least squares, the weights ``w ρ'(r²)`` taken at ``(R, t)``: ``g`` is then the
    exact gradient of half the cost, so that its fixed points are the robust cost's
    stationary points."""
    d1, d2, p1, p2, sw = data

    def normal_eq(R, t):
        r, J = sampson(R, t, d1, d2, p1, p2, True)
        s, cost = sw, None
        if loss != "squared":
            rho = get_loss(loss)
            r2 = r * r
            s, cost = sw * jnp.sqrt(rho.weight(r2, s2)), jnp.sum(sw * sw * rho.loss(r2, s2))
        M = jnp.concatenate([J, r[:, None]], -1) * s[:, None]  # (N, 7)
        MM = M.T @ M
        T = chart_transform(R, Gamma)
        return (MM[6, 6] if cost is None else cost), T.T @ MM[:6, :6] @ T, T.T @ MM[:6, 6]

    return normal_eq


def baseline_moments(p1, p2, w):
    """Weighted moments ``(s, m1, m2, C)`` of the pivots (N, 3) for
    ``mean_baseline2``: ``s = mean(‖p1‖² + ‖p2‖²)``, ``m1``, ``m2`` the mean pivots,
    ``C = mean(p1 p2ᵀ)``."""
    wn = w / jnp.sum(w)
    s = jnp.sum(wn * (jnp.sum(p1 * p1, -1) + jnp.sum(p2 * p2, -1)))
    return s, wn @ p1, wn @ p2, (p1 * wn[:, None]).T @ p2


def mean_baseline2(R, t, moments):
    """``mean ‖t + R p1 − p2‖²`` over the correspondences, from ``baseline_moments``:
    the squared length of each pair's pivot baseline (``q`` of ``sampson``), which
    for locally central pairs is the baseline of their camera between the frames,
    ``t + R c − c``. Zero exactly at the spurious ``(I, 0)`` of locally central data."""
    s, m1, m2, C = moments
    return t @ t + 2 * t @ (jnp.sum(R * m1[None, :], -1) - m2) + s - 2 * jnp.sum(R * C.T)


def _rsqrt_pos(x):
    return rsqrt(jnp.maximum(x, jnp.finfo(x.dtype).tiny))


def algebraic_normal_eq(M, Gamma, moments=None):
    """The algebraic objective ``xᵀ P x`` with ``x = pose_vector(R, t)``, divided by
    ``mean_baseline2(R, t, moments)`` when ``moments`` are given (the normalized
    objective), as its 6×6 normal equations: N-independent iterations. ``M``: the
    ``moment_form`` of the lines, ``P`` itself (float64) or a factor ``F`` with
    ``FᵀF = P`` (float32), for which the objective is the sum of squares ``‖F x‖²``:
    in float32 ``xᵀ P x`` loses digits to cancellation and the iterations do not
    settle (``docs/reliability.md``, "float32 against float64")."""

    def vec(R, t):
        x = pose_vector(R, t)
        return x if moments is None else x * _rsqrt_pos(mean_baseline2(R, t, moments))

    def normal_eq(R, t):
        x_of = lambda xi: vec(*pose_retract(R, t, Gamma, xi))
        xi0 = jnp.zeros(6, t.dtype)
        x, J = x_of(xi0), jax.jacfwd(x_of)(xi0)
        if factored(M.dtype):
            y, FJ = M @ x, M @ J
            return y @ y, FJ.T @ FJ, FJ.T @ y
        PJ = M @ J
        return x @ M @ x, J.T @ PJ, PJ.T @ x

    return normal_eq


def moment_form(l1, l2, w, P=None):
    """What ``algebraic_normal_eq`` takes: the moment matrix ``P = Σ w a aᵀ`` over
    the rows ``a`` of ``gem_jax._gem.design_matrix`` in float64, and in float32
    an ``F`` with ``FᵀF = P`` from a QR factorization of the weighted rows
    (``gem_jax._linalg.qr_r``; dearer than forming ``P``, which float64 does not
    need); ``P``: that form, when the caller has it (the linear stage's
    ``gem_jax._linear.LinearSystem``)."""
    if P is not None:
        return P
    if factored(l1.dtype):
        return qr_r(design_matrix(l1, l2) * jnp.sqrt(w)[:, None])
    A = design_matrix(l1, l2)
    return (A * w[:, None]).T @ A


def residuals(cost, R, t, l1, l2, p1, p2):
    """The residuals of ``cost`` (``"algebraic"`` ignores the pivots)."""
    if cost == "algebraic":
        return algebraic_residuals(R, t, l1, l2)
    return geometric_residuals(R, t, l1, l2, p1, p2)


def cost_in_chart(cost, loss="squared"):
    """The objective in the chart at ``(R, t)`` as a differentiable function of the
    data ``theta = (l1, l2, w, gauge, p1, p2, s2)``, for the implicit-function
    derivative (``gem_jax._lsq.at_solution``): ``½ Σ w ρ(r²)`` with the robust
    ``loss`` at scale ``√s2`` (``gem_jax._losses``), the exact objective, so that the
    derivative is that of its minimizer (the reweighting's weights are not held)."""

    def fn(xi, R, t, Gamma, theta):
        l1, l2, w, gauge, p1, p2, s2 = theta
        Rx, tx = pose_retract(R, t, Gamma, xi)
        if cost == "normalized":
            r = algebraic_residuals(Rx, tx, l1, l2)
            r = r * _rsqrt_pos(mean_baseline2(Rx, tx, baseline_moments(p1, p2, w)))
        else:
            r = residuals(cost, Rx, tx, l1, l2, p1, p2)
        return 0.5 * jnp.sum(w * get_loss(loss).loss(r * r, s2)) + 0.5 * gauge * xi[0] ** 2

    return fn


def residual_fn(cost):
    """``(ξ, args) -> residuals`` for optimistix, in the chart at ``(R0, t0)``.

    The geometric one has a custom JVP with respect to ``ξ``: the closed-form Sampson
    derivatives of ``sampson`` chained with the chart's, so that optimistix's
    ``jax.linearize`` keeps six (N,) columns and each Jacobian-vector product is N
    multiply-adds, instead of differentiating the Sampson error's arithmetic
    (derivatives with respect to the data, for the implicit-function adjoint, go
    through plain autodiff)."""

    def fn(xi, args):
        l1, l2, sw, p1, p2, R0, t0, G0, gauge = args
        r = residuals(cost, *pose_retract(R0, t0, G0, xi), l1, l2, p1, p2)
        # For central data the scale of t is a gauge: pin its first-order change.
        return jnp.concatenate([sw * r, gauge * xi[:1]])

    if cost != "geometric":
        return fn

    closed = jax.custom_jvp(fn)

    def jvp(primals, tangents):
        xi, args = primals
        dxi, dargs = tangents
        l1, l2, sw, p1, p2, R0, t0, G0, gauge = args
        zero = lambda x: isinstance(x, SymbolicZero)
        if zero(dxi):
            r, J = fn(xi, args), None
        else:
            (R, t), (dR, dt) = jax.jvp(lambda x: pose_retract(R0, t0, G0, x), (xi,), (dxi,))
            r, J = sampson(R, t, l1[:, :3], l2[:, :3], p1, p2, True)
            r = jnp.concatenate([sw * r, gauge * xi[:1]])
            omega = vee(dR @ R.T)  # R → exp([ω]×) R, the frame of sampson's derivatives
            dr = J @ jnp.concatenate([dt, omega])
            J = jnp.concatenate([sw * dr, gauge * dxi[:1]])
        if not all(zero(x) for x in jax.tree_util.tree_leaves(
                dargs, is_leaf=zero)):
            dargs = jax.tree_util.tree_map(
                lambda d, a: jnp.zeros_like(a) if zero(d) else d, dargs, args,
                is_leaf=zero)
            _, da = jax.jvp(lambda a: fn(xi, a), (args,), (dargs,))
            J = da if J is None else J + da
        return r, jnp.zeros_like(r) if J is None else J

    closed.defjvp(jvp, symbolic_zeros=True)
    return closed


COSTS = ("algebraic", "geometric")  # public; "normalized" is the constrained estimate's
COST_IN_CHART = {(c, "squared"): cost_in_chart(c) for c in COSTS + ("normalized",)}
COST_IN_CHART.update({("geometric", l): cost_in_chart("geometric", l) for l in LOSSES
                      if l != "squared"})
RESIDUALS = {c: residual_fn(c) for c in COSTS}


def check_cost(cost, loss="squared"):
    if cost not in COSTS:
        raise ValueError(f"`cost` must be 'algebraic' or 'geometric', got {cost!r}.")
    get_loss(loss)
    if loss != "squared" and cost != "geometric":
        raise ValueError(f"`loss={loss!r}` needs `cost='geometric'`, got {cost!r}.")

"""The robust estimator's degeneracy tests: a scale left open by the inliers (locally
central rays of a rig that only translates), a rig at rest (no parallax beyond the
noise), and how many wrong matches a pose explains by chance (frames that share no
scene)."""

import jax
import jax.numpy as jnp

from .. import _columns as V
from .._conditioning import condition
from .._costs import pivots
from .._rotation_only import REST_RATIO, crossing_errors2, fit_rotation
from .._scale import scale_spread
from .scoring import errors2, gather


def chance_inliers(R, t, cols, groups, valid, c2, rest, d1, d2):
    """How many wrong matches of the same rays the pose ``(R, t)`` calls inliers, for
    the test that it explains the real matches better than chance.

    Each frame-1 ray is paired with the frame-2 ray half its camera pair away, in the
    order of ``groups = (order, start, size)``
    (``gem_jax._robust.sampler.groups``), and judged by the Sampson error
    (squared threshold ``c2``), or, where ``rest``, by the crossing angle of the
    bearings ``d1``, ``d2`` (N, 3) (``gem_jax._rotation_only.crossing_errors2``).
    Rows where ``valid`` is False are left out. Returns the count, an int scalar."""
    order, start, size = groups
    pos = jnp.arange(order.shape[0])
    src, dst = order, order[start + (pos - start + size // 2) % jnp.maximum(size, 1)]
    a, b = gather(cols, src), gather(cols, dst)
    r2 = jnp.where(rest, crossing_errors2(R, d1[src], d2[dst]),
                   errors2(R, t, (a[0], b[1], a[2], b[3]), None))
    return jnp.sum(valid[src] & valid[dst] & (src != dst) & (r2 < c2))


def scale_start(R, t, l1, l2, w, origins, central):
    """Whether the inliers (weights ``w``) may leave the metric scale open at the
    LO-RANSAC pose ``(R, t)``, as for locally central rays of a rig that only
    translates (every camera's baseline is then ``t``, and the Sampson errors depend on
    ``t̂`` alone: the design notes, "Scale observability").

    Judged at the pose with ``t`` scaled to unit length in the inliers' conditioned
    coordinates (about the rig's size): a candidate where the cost is flat along ``t̂``
    there or the standard error of ``‖t‖`` exceeds 1
    (``gem_jax._scale.scale_spread``). Returns ``(candidate, R1, t1)``, with
    ``(R1, t1)`` that pose, the start of the held rounds of
    ``gem_jax._robust.scoring.final_local_optimization``."""
    cond = condition(l1, l2, w)
    Rc, tc = cond.pose_to_conditioned(R, t)
    n = jnp.linalg.norm(tc)
    tu = jnp.where(n > 0, tc / jnp.where(n > 0, n, 1.0), jnp.zeros_like(tc).at[2].set(1.0))
    cl1, cl2 = cond.lines(l1), cond.lines(l2)
    corigins = None if origins is None else tuple(cond.points(o) for o in origins)
    q1, q2 = pivots(cl1, cl2, corigins)
    ccols = (V.cols(cl1[:, :3]), V.cols(cl2[:, :3]), V.cols(q1), V.cols(q2))
    spread, flat = scale_spread(Rc, tu, ccols, w)
    candidate = ~central & (flat | (spread > 1.0))
    R1, t1 = cond.pose_from_conditioned(Rc, tu)
    return candidate, R1, t1


def at_rest(R, d1, d2, w, sw, c2, e2_moving):
    """Whether the inliers' rays show no parallax beyond the noise, and the rotation
    fit to their bearings.

    At rest: most of the correspondences of weight ``w`` are within the threshold
    ``√c2`` of ``d2 ≈ R d1``, and over those the rotation alone explains the rays
    nearly as well as the moving pose, whose squared errors are ``e2_moving``: a sum of
    squared errors at most ``REST_RATIO`` times its (2 in expectation at rest: the
    crossing angle carries the noise of both bearings in two components, the Sampson
    error in one; the design notes, "At rest"). The bearings ``d1``, ``d2`` (N, 3) are
    then fit by the rotation alone, two rounds of: the correspondences (weights
    ``sw``) within the threshold, then ``R`` the rotation factor of ``Σ sw d2 d1ᵀ``
    over them. The error is the crossing angle over ``√2``. Returns ``(rest, R,
    inliers, squared errors)``."""
    e2 = crossing_errors2(R, d1, d2)
    near = w * (e2 < c2)
    rest = (jnp.sum(near) > 0.5 * jnp.sum(w)) & (jnp.sum(near * e2) <= REST_RATIO * jnp.sum(
        near * jnp.minimum(e2_moving, c2)) + 1e-6 * c2 * jnp.sum(near))
    R = jax.lax.fori_loop(0, 2, lambda _, R: fit_rotation(
        R, d1, d2, jnp.where(crossing_errors2(R, d1, d2) < c2, sw, 0.0)), R)
    e2 = crossing_errors2(R, d1, d2)
    return rest, R, e2 < c2, e2

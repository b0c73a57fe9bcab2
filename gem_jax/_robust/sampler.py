"""The robust estimator's sampler: correspondences grouped by camera pair, samples of
five correspondences of one pair plus scale correspondences of others, and the chance
that a sample of a pair is good for an inlier set (which steers the draws and decides
when to stop, ``gem_jax._robust.loop``)."""

import jax
import jax.numpy as jnp


SAMPLE = 5  # correspondences of one camera pair per sample (plus one for the scale)
DRAWS = 1 + SAMPLE  # uniforms per sample, plus one per scale correspondence


def groups(o1, o2, valid):
    """Sort the correspondences by camera pair (equal origins in both frames):
    returns ``order`` (N,), and per sorted position the group's first position, its
    size and its index, and the number of valid correspondences (sorted first)."""
    n, dtype = o1.shape[0], o1.dtype
    # Each pair of origins projected on one generic direction of R⁶, so that one sort
    # groups them: two camera pairs share a key only where the difference of their
    # origins is orthogonal to it. Any fixed draw of normals serves; these are six.
    v1 = jnp.asarray([0.5377, 1.8339, -2.2588], dtype)
    v2 = jnp.asarray([0.8622, 0.3188, -1.3077], dtype)
    key = o1 @ v1 + o2 @ v2
    # Keys within √ε of the largest are one origin pair: the rounding of origins that
    # are equal up to the input's own rounding (e.g. a centre transformed per ray).
    scale = 1.0 + jnp.max(jnp.where(valid, jnp.abs(key), 0.0))
    tol = jnp.sqrt(jnp.finfo(dtype).eps) * scale
    key = jnp.where(valid, key, jnp.inf)
    order = jnp.argsort(key)
    ks = key[order]
    new = jnp.concatenate([jnp.ones((1,), bool), ~(jnp.diff(ks) <= tol)])
    pos = jnp.arange(n)
    start = jax.lax.cummax(jnp.where(new, pos, 0))
    gid = jnp.cumsum(new) - 1
    size = jax.ops.segment_sum(jnp.ones((n,), jnp.int32), gid, n)[gid]
    return order, start, size, gid, jnp.sum(valid)


def distinct(u, size):
    """``len(u)`` distinct integers uniform in ``[0, size)`` (size ≥ len(u)) from as
    many uniforms ``u`` in [0, 1): Floyd's algorithm (no sort, no rejection)."""
    k = u.shape[0]
    chosen = []
    for i in range(k):
        j = size - k + i
        x = jnp.minimum(jnp.floor(u[i] * (j + 1)).astype(jnp.int32), j)
        taken = jnp.any(jnp.stack([x == c for c in chosen])) if chosen else False
        chosen.append(jnp.where(taken, j, x))
    return jnp.stack(chosen)


def draw(u, cdf, start, size, n_valid):
    """One sample from the uniforms ``u`` (``DRAWS + K``,): positions (sorted by camera
    pair) of ``SAMPLE`` distinct correspondences of one camera pair, the pair of an
    anchor position drawn with the probabilities whose running sum is ``cdf``, and of
    ``K`` correspondences of other pairs (uniform, independently, so possibly
    repeated). Returns ``(members (SAMPLE,), others (K,), has_other)``."""
    p = jnp.searchsorted(cdf, u[0].astype(cdf.dtype) * cdf[-1], side="right",
                         method="compare_all")
    p = jnp.minimum(p, cdf.shape[0] - 1)
    st, sz = start[p], size[p]
    members = st + distinct(u[1:DRAWS], sz)
    others = n_valid - sz
    y = jnp.floor(u[DRAWS:] * others).astype(jnp.int32)
    y = jnp.clip(y, 0, jnp.maximum(others - 1, 0))
    y = y + jnp.where(y >= st, sz, 0)
    return members, y, others > 0


def good_chance(inl, gid, size, eligible, n_valid, central, scales):
    """Per sorted position, the probability that a sample anchored in its camera pair
    is good for the inlier set ``inl``: five distinct correspondences of the pair all
    in it (``C(k, 5) / C(n, 5)`` for ``k`` of its ``n``), and of the ``scales``
    correspondences of other pairs at least one (all of them inliers or not
    independently, at the other pairs' inlier ratio; certain without other pairs or
    for central data, whose scale is not sampled)."""
    dtype = inl.dtype
    k = jax.ops.segment_sum(inl, gid, inl.shape[0])[gid]
    n = size.astype(dtype)
    p = jnp.ones_like(k)
    for i in range(SAMPLE):
        p = p * jnp.clip((k - i) / jnp.maximum(n - i, 1.0), 0.0, 1.0)
    others = n_valid - n
    eo = jnp.clip((jnp.sum(inl) - k) / jnp.maximum(others, 1.0), 0.0, 1.0)
    scale_ok = jnp.where(central | (others <= 0), 1.0, -jnp.expm1(scales * jnp.log1p(-eo)))
    return jnp.where(eligible, p * scale_ok, 0.0)

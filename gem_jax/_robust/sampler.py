"""The robust estimator's sampler: correspondences grouped by camera pair, samples of
five correspondences of one pair plus scale correspondences of others, and the chance
that a sample of a pair is good for an inlier set (which steers the draws and decides
when to stop, ``gem_jax._robust.loop``); with sample weights, the guided draws and a
lower bound on their chance of a good sample."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array


SAMPLE = 5  # correspondences of one camera pair per sample (plus one for the scale)
DRAWS = 1 + SAMPLE  # uniforms per sample, plus one per scale correspondence
# With sample weights, this share of the samples is drawn as without them: a prior that
# is wrong (right matches weighted 0) costs at most 1 / UNIFORM_SHARE times the samples.
UNIFORM_SHARE = 0.2


def groups(o1, o2, valid, within=None):
    """Sort the correspondences by camera pair (equal origins in both frames), and
    within a pair by ``within`` (N,) where given (stably: equal values keep the order
    without it): returns ``order`` (N,), and per sorted position the group's first
    position, its size and its index, and the number of valid correspondences (sorted
    first)."""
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
    if within is not None:  # groups stay where they are; their members are reordered
        order = order[jnp.lexsort((within[order], gid))]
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


def draw(u, cdf, start, size, n_valid, guide=None, guided=False):
    """One sample from the uniforms ``u`` (``DRAWS + K``,): positions (sorted by camera
    pair) of ``SAMPLE`` distinct correspondences of one camera pair, the pair of an
    anchor position drawn with the probabilities whose running sum is ``cdf``, and of
    ``K`` correspondences of other pairs (independently, so possibly repeated):
    uniformly, or where ``guided`` (a bool scalar) in proportion to the sample weights
    of ``guide`` (a ``Guide``; members uniform in a pair with fewer than five
    positive weights, others uniform where no other pair has weight). Returns
    ``(members (SAMPLE,), others (K,), has_other)``."""
    p = jnp.searchsorted(cdf, u[0].astype(cdf.dtype) * cdf[-1], side="right",
                         method="compare_all")
    p = jnp.minimum(p, cdf.shape[0] - 1)
    st, sz = start[p], size[p]
    members = st + distinct(u[1:DRAWS], sz)
    others = n_valid - sz
    y = jnp.floor(u[DRAWS:] * others).astype(jnp.int32)
    y = jnp.clip(y, 0, jnp.maximum(others - 1, 0))
    y = y + jnp.where(y >= st, sz, 0)
    if guide is not None:
        g = guide
        wm = weighted_distinct(u[1:DRAWS], g.cum, g.before, g.w, st, sz, g.group[p])
        members = jnp.where(guided & g.members_ok[p], wm, members)
        rest = g.cum[-1] - g.group[p]
        t = u[DRAWS:].astype(g.w.dtype) * rest
        t = t + jnp.where(t >= g.before[st], g.group[p], 0.0)
        wy = jnp.searchsorted(g.cum, t, side="right", method="compare_all")
        wy = jnp.clip(wy, 0, jnp.maximum(n_valid - 1, 0))
        y = jnp.where(guided & (rest > 0), wy, y)
    return members, y, others > 0


class Guide(eqx.Module):
    """Sample weights per sorted position (normalized to a largest of 1, 0 on
    padding), with what the guided draws need: their running sums (inclusive ``cum``
    and exclusive ``before``), each camera pair's total (``group``), whether a pair has
    five positive weights (``members_ok``), the anchor probabilities of the exploring
    draws (``anchor``: in proportion to the weights of the positions in pairs of five),
    whether all weights are equal (``equal``: then every draw is uniform), and each
    position's pair's first position (``start``; within a pair the weights ascend:
    ``groups``'s ``within``)."""

    w: Array
    cum: Array
    before: Array
    group: Array
    members_ok: Array
    anchor: Array
    equal: Array
    start: Array


def make_guide(w, gid, start, valid, eligible, uniform):
    """The ``Guide`` of the sorted, normalized sample weights ``w`` (N,)."""
    n = w.shape[0]
    cum = jnp.cumsum(w)
    before = jnp.concatenate([jnp.zeros((1,), w.dtype), cum[:-1]])
    group = jax.ops.segment_sum(w, gid, n)[gid]
    positive = jax.ops.segment_sum((w > 0).astype(jnp.int32), gid, n)[gid]
    a = jnp.where(eligible, w, 0.0)
    total = jnp.sum(a)
    anchor = jnp.where(total > 0, a / jnp.where(total > 0, total, 1.0), uniform)
    equal = jnp.all(jnp.where(valid, w == 1.0, True))
    return Guide(w, cum, before, group, positive >= SAMPLE, anchor, equal, start)


def weighted_distinct(u, cum, before, w, st, sz, total):
    """``len(u)`` distinct positions of ``[st, st + sz)`` drawn one after another, each
    in proportion to the weights ``w`` of those not yet drawn (running sums ``cum``,
    ``before``; ``total`` their sum over the pair), from as many uniforms ``u``: each
    uniform is mapped onto the weight left and moved past the drawn positions in
    ascending order. Equal weights give uniform draws without replacement."""
    chosen = []  # ascending
    taken = jnp.zeros((), w.dtype)
    for i in range(u.shape[0]):
        t = before[st] + u[i].astype(w.dtype) * (total - taken)
        for c in chosen:
            t = t + jnp.where(t >= before[c], w[c], 0.0)
        x = jnp.searchsorted(cum, t, side="right", method="compare_all")
        x = jnp.clip(x, st, st + sz - 1)
        taken = taken + w[x]
        ascending = []
        for c in chosen:  # insert x, keeping the list ascending
            ascending.append(jnp.minimum(c, x))
            x = jnp.maximum(c, x)
        chosen = ascending + [x]
    return jnp.stack(chosen)


def good_chance(inl, gid, size, eligible, n_valid, central, scales, guide=None,
                guided_inl=None):
    """Per sorted position, the probability that a sample anchored in its camera pair
    is good for the inlier set ``inl``: five distinct correspondences of the pair all
    in it (``C(k, 5) / C(n, 5)`` for ``k`` of its ``n``), and of the ``scales``
    correspondences of other pairs at least one (all of them inliers or not
    independently, at the other pairs' inlier ratio; certain without other pairs or
    for central data, whose scale is not sampled).

    With a ``guide`` (sample weights, ``Guide``) a lower bound for the mixture that
    draws a sample uniformly with probability ``UNIFORM_SHARE`` and guided otherwise:
    ``UNIFORM_SHARE`` times the chance above plus the rest times that of a guided
    sample. The ``i``-th guided member is an inlier with probability
    ``(W_I − S_i) / (W − S_i)``, ``W`` the pair's weight, ``W_I`` its inliers', ``S_i``
    the weight of the ``i`` inliers drawn before it; that decreases in ``S_i ≤ T_i``,
    ``T_i`` the weight of the pair's ``i`` heaviest inliers (the last ones: weights
    ascend within a pair), so ``Π_i (W_I − T_i) / (W − T_i)`` bounds the chance of
    five from below. A scale correspondence is an inlier with
    probability the other pairs' share of inlier weight (exact: they are drawn
    independently; of the inlier set ``guided_inl`` where given, ``inl`` otherwise).
    Exactly the uniform chance where all weights are equal."""
    dtype = inl.dtype
    num = inl.shape[0]
    k = jax.ops.segment_sum(inl, gid, num)[gid]
    n = size.astype(dtype)
    p = jnp.ones_like(k)
    for i in range(SAMPLE):
        p = p * jnp.clip((k - i) / jnp.maximum(n - i, 1.0), 0.0, 1.0)
    others = n_valid - n
    eo = jnp.clip((jnp.sum(inl) - k) / jnp.maximum(others, 1.0), 0.0, 1.0)
    no_scale = central | (others <= 0)
    scale_ok = jnp.where(no_scale, 1.0, -jnp.expm1(scales * jnp.log1p(-eo)))
    chance = p * scale_ok
    if guide is not None:
        w = guide.w
        inl = inl if guided_inl is None else guided_inl
        wi = jax.ops.segment_sum(inl * w, gid, num)[gid]
        ki = jax.ops.segment_sum(inl, gid, num)[gid]
        c = jnp.cumsum(inl)
        above = ki - (c - inl - (c[guide.start] - inl[guide.start]))  # inliers from here on
        wall = guide.group
        pg = jnp.ones_like(k)
        top = jnp.zeros_like(k)  # T_i
        for i in range(SAMPLE):
            pg = pg * jnp.clip((wi - top) / jnp.maximum(wall - top, jnp.finfo(dtype).tiny),
                               0.0, 1.0)
            heavy = jnp.where((inl > 0) & (above <= i + 1), w, 0.0)
            top = jax.ops.segment_sum(heavy, gid, num)[gid]
        pg = jnp.where(guide.members_ok, pg, p)
        rest = guide.cum[-1] - wall
        ego = jnp.clip((jnp.sum(inl * w) - wi) / jnp.where(rest > 0, rest, 1.0), 0.0, 1.0)
        scale_g = jnp.where(rest > 0, -jnp.expm1(scales * jnp.log1p(-ego)), scale_ok)
        guided = pg * jnp.where(no_scale, 1.0, scale_g)
        mixed = UNIFORM_SHARE * chance + (1.0 - UNIFORM_SHARE) * guided
        chance = jnp.where(guide.equal, chance, mixed)
    return jnp.where(eligible, chance, 0.0)


def lowest(ratio, start, size, valid):
    """Per sorted position, whether it is among the ``floor(ratio n)`` first of its
    camera pair's ``n`` (with sample weights, the lowest weighted: ``groups``'s
    ``within``), as 0/1 of ``ratio``'s dtype: the inlier set of a pose with that share
    of every pair that a guided sampler is least likely to find."""
    pos = jnp.arange(start.shape[0])
    k = jnp.floor(ratio * size.astype(ratio.dtype))
    return (valid & (pos - start < k)).astype(ratio.dtype)

"""The hypothesize-and-verify loop of the robust estimator and its stopping rule."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from .._batch import ONE_AT_A_TIME
from .._fivept import ROOTS
from .._fivept import essentials as five_point_essentials
from .hypotheses import hypotheses
from .sampler import DRAWS, SAMPLE, UNIFORM_SHARE, draw, good_chance, groups, lowest, make_guide
from .scoring import gather, local_optimization, reach, scores


ROOT_BUDGET = 6  # real five-point roots scored per sample, on average over a chunk


# The exploiting draws pick a camera pair in proportion to the cube of its chance of
# a good sample (docs/design.md, "The robust sampler": fewer samples than in
# proportion to the chance, and unlike always the best pair, not stuck on a wrong
# pose's favourite).
FOCUS = 3


# Once the best pose has `min_inlier_ratio` of the matches as inliers, or after this many
# samples (the stopping rule not yet met: at 50 % outliers a few hundred suffice), a
# chunk's best finalist is polished and competes by its polished score wherever
# polishing could make it the best pose (``reach``), not only where it beats every raw
# hypothesis. Before either, a frame pair with no right match (whose chance inliers
# pass the bound often on many matches) skips those polishes.
LONG_RUN = 4096

# The first round of a polish fits the correspondences within this many thresholds.
WIDEN = 3.0


class Search(eqx.Module):
    """The loop's state: samples drawn ``k``, the PRNG key, the best pose ``(R, t)``,
    its MSAC score, the lowest MSAC score of an unpolished hypothesis (``raw``), the best
    pose's inlier mask, the chance of a good sample per sorted position for those
    inliers, the samples drawn per camera pair (at its first position), and whether to
    stop."""

    k: Array
    key: Array
    R: Array
    t: Array
    score: Array
    raw: Array
    inliers: Array
    chance: Array
    drawn: Array
    done: Array


def ransac(l1, l2, o1, o2, w, cols, c2, parallax, key, central, floor, guide_weights=None, *,
           confidence, max_samples, min_samples, chunk, scales, min_inliers,
           min_inlier_ratio, preview=24, finalists=4, explore=0.2):
    """The hypothesize-and-verify loop over chunks of ``chunk`` samples (conditioned
    coordinates).

    Per chunk: the hypotheses (``gem_jax._robust.hypotheses.hypotheses``, at most
    ``ROOT_BUDGET`` real five-point roots per sample over the chunk) are scored on
    ``preview`` random correspondences, the ``finalists`` best on all. A chunk's best
    hypothesis that scores below every hypothesis before it (unpolished, PoseLib's
    trigger) gets two rounds of local optimization at once (on the correspondences
    within three thresholds, then on its inliers), and replaces the best pose where its
    polished score is the lower; so the inlier set that decides when to stop is that of
    a polished pose. Once the best pose has ``min_inlier_ratio`` of the matches as
    inliers, or after ``LONG_RUN`` samples, a chunk's best finalist is also polished
    where it could beat the best pose so polished: with every correspondence within
    ``WIDEN`` thresholds an exact inlier its score would be below the best pose's, and
    those are at least ``min_inliers`` (``gem_jax._robust.scoring.reach``).

    Sampling: until a pose has ``min_inliers`` inliers the anchor of a sample is
    uniform among the correspondences whose camera pair has five; then a share
    ``1 − explore`` of the draws picks the camera pair with probability proportional
    to ``P_g ** FOCUS``, ``P_g`` the chance that a sample of pair ``g`` is good for the
    best pose's inliers (``gem_jax._robust.sampler.good_chance``), the rest
    uniformly.

    Guided sampling (``guide_weights``): a sample is drawn as above with probability
    ``UNIFORM_SHARE``; otherwise its exploring anchor is drawn in proportion to the
    sample weights instead of uniformly (the exploiting share still by ``P_g ** FOCUS``),
    its five members one after another in proportion to the weights of the pair's
    matches not yet drawn, and its scale correspondences in proportion to the other
    pairs' weights. ``P_g`` is then a lower bound on the chance of a good sample under
    that mixture, so the stopping rule below stays valid. The coins come from a stream
    of their own, and where all weights are equal every sample is drawn uniformly: the
    same samples and result as without weights.

    Stopping rule: the probability that every sample drawn so far was bad for the best
    pose's inliers, ``Π_g (1 − P_g)^m_g`` over the ``m_g`` samples drawn from each pair,
    is below ``1 − confidence``: exact for any sampling history, since each factor is
    the chance of a bad sample of the pair it was drawn from. While no pose has
    ``min_inlier_ratio`` of the matches as inliers, the search also ends once the same
    bound holds for a hypothetical pose with that share of every pair's matches. At
    least ``min_samples`` and at most ``max_samples`` samples are drawn (the last chunk
    drawing only what is left). The design notes ("The robust sampler") give the
    measurements behind these choices.

    **Arguments:**

    - `l1`, `l2`: (N, 6) conditioned lines; `o1`, `o2`: (N, 3) their pivots (camera
      centres), which group the correspondences by camera pair.
    - `w`: (N,) weights (0: padding); `cols`: the tuple-vector columns of directions
      and pivots (``gem_jax._robust.scoring.scores``).
    - `c2`: the squared threshold (rad²); `parallax`: the cheirality margin (rad) or
      None without origins; `key`: PRNG key; `central`: bool, central data (no scale
      sampled); `floor`: the shortest baseline of a hypothesis.
    - `guide_weights`: (N,) sample weights, largest 1 and 0 on padding, or None
      (uniform sampling).
    - the keyword options of [`gem_jax.estimate_relative_pose_robust`][].

    **Returns:**

    ``(R, t, num_inliers, samples, sampleable, groups)``: the best pose by MSAC score,
    its inlier count, the samples drawn, whether any camera pair has five
    correspondences, and ``(order, start, size)`` of
    ``gem_jax._robust.sampler.groups``.
    """
    chunk = min(chunk, max_samples)
    dtype = l1.dtype
    n = l1.shape[0]
    valid = w > 0
    order, start, size, gid, n_valid = groups(o1, o2, valid, guide_weights)
    sl1, sl2, so1, so2 = l1[order], l2[order], o1[order], o2[order]
    scols, sw = gather(cols, order), w[order]
    vs = valid[order]
    eligible = vs & (size >= SAMPLE)
    sampleable = jnp.any(eligible)
    uniform = jnp.where(sampleable, eligible, True).astype(dtype)
    uniform = uniform / jnp.sum(uniform)
    guide = None if guide_weights is None else make_guide(guide_weights[order], gid, start, vs,
                                                           eligible, uniform)
    log1m = jnp.log1p(-jnp.asarray(confidence, dtype))
    score_all = jax.vmap(scores, (0, 0, None, None, None, None))
    n_valid_f = n_valid.astype(dtype)
    ratio = jnp.asarray(min_inlier_ratio, dtype)
    # With sample weights the guided part plans for the pose whose inliers are each
    # pair's lowest weighted (the least likely to be found).
    hopeless_chance = good_chance(
        jnp.where(vs, ratio, 0.0), gid, size, eligible, n_valid_f, central, scales, guide,
        None if guide is None else lowest(ratio, start, size, vs))
    hopeless_log = jnp.log1p(-jnp.minimum(hopeless_chance, 1.0 - 1e-9))

    def body(s):
        # Only a pose with at least `min_inliers` inliers steers the sampling.
        weight = jnp.where(jnp.sum(s.inliers) >= min_inliers, s.chance ** FOCUS, 0.0)
        total = jnp.sum(weight)
        share = weight / jnp.where(total > 0, total, 1.0)
        bias = jnp.where(total > 0, share, uniform)
        cdf = jnp.cumsum(explore * uniform + (1.0 - explore) * bias)
        if guide is not None:
            bias_g = jnp.where(total > 0, share, guide.anchor)
            cdf_g = jnp.cumsum(explore * guide.anchor + (1.0 - explore) * bias_g)

        def sample(u, guided):
            c = cdf if guide is None else jnp.where(guided, cdf_g, cdf)
            mem, j, has_other = draw(u, c, start, size, n_valid, guide, guided)
            Es, real = five_point_essentials(sl1[mem, :3], sl2[mem, :3])
            return Es, real, mem, j, has_other & ~central

        # One call of the generator per chunk (each call is a loop of its own on CPU).
        key, kc = jax.random.split(s.key)
        u = jax.random.uniform(kc, (chunk * (DRAWS + scales) + preview,), dtype)
        if guide is None:
            guided = jnp.zeros((chunk,), bool)
        else:  # a stream of its own: `u` is the same as without sample weights
            coins = jax.random.uniform(jax.random.fold_in(kc, 1), (chunk,), dtype)
            guided = (coins >= UNIFORM_SHARE) & ~guide.equal
        Es, real, mem, j, has_other = jax.vmap(sample)(
            u[preview:].reshape(chunk, DRAWS + scales), guided)
        if max_samples % chunk:  # the last chunk draws only what is left
            live = jnp.arange(chunk) < max_samples - s.k
            real = real & live[:, None]
            drawn = s.drawn.at[start[mem[:, 0]]].add(live.astype(dtype))
        else:
            drawn = s.drawn.at[start[mem[:, 0]]].add(1.0)
        # The chunk's real roots (about 4.5 of the 10 slots per sample), at most
        # `budget` of them: the poses and their scoring are computed for these only.
        budget = min(ROOT_BUDGET * chunk, ROOTS * chunk)
        pick = jnp.nonzero(real.reshape(-1), size=budget, fill_value=0)[0]
        smp = pick // ROOTS
        m = mem[smp]
        Rs, ts = jax.vmap(hypotheses, (0,) * 8 + (None,))(
            Es.reshape(-1, 3, 3)[pick], sl1[m, :3], sl2[m, :3],
            so1[m[:, 0]], so2[m[:, 0]], sl1[j[smp]], sl2[j[smp]], has_other[smp], floor)
        ok = jnp.arange(budget) < jnp.sum(real)
        Rs = jnp.where(ok[:, None, None, None], Rs, jnp.nan).reshape(-1, 3, 3)
        ts = jnp.where(ok[:, None, None], ts, jnp.nan).reshape(-1, 3)
        pv = jnp.minimum(jnp.floor(u[:preview] * n_valid).astype(jnp.int32), n_valid - 1)
        psc, _ = score_all(Rs, ts, gather(scols, pv), sw[pv], c2, parallax)
        psc = jnp.where(jnp.isfinite(psc), psc, jnp.inf)
        top = []
        for _ in range(finalists):  # a few argmins: cheaper than sorting for top_k
            top.append(jnp.argmin(psc))
            psc = psc.at[top[-1]].set(jnp.inf)
        top = jnp.stack(top)
        sc, floor_sc, near = jax.vmap(reach, (0, 0, None, None, None, None, None))(
            Rs[top], ts[top], scols, sw, c2, parallax, WIDEN)
        sc = jnp.where(jnp.isfinite(sc), sc, jnp.inf)
        f = jnp.argmin(sc)
        i = top[f]
        better = sc[f] < s.raw
        contender = ((s.k >= LONG_RUN) | (jnp.sum(s.inliers) >= ratio * n_valid_f)) & (
            floor_sc[f] < s.score) & (near[f] >= min_inliers)

        def improve(_):
            lo = local_optimization(Rs[i], ts[i], scols, sw, c2, parallax, rounds=2,
                                    steps=3, widen=(WIDEN,))
            keep = lo[2] < s.score
            return jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), lo,
                                          (s.R, s.t, s.score, s.inliers))

        # A new best hypothesis (or the chunk's best where it could win) is polished at
        # once; a branch, so that the chunks without one (most of them) skip it (under
        # jax.vmap both sides run, as selects).
        R, t, score, inliers = jax.lax.cond(better | contender, improve,
                                            lambda _: (s.R, s.t, s.score, s.inliers), None)
        raw = jnp.minimum(s.raw, jnp.min(sc))
        k = s.k + chunk if max_samples % chunk == 0 else jnp.minimum(s.k + chunk, max_samples)
        chance = good_chance(inliers.astype(dtype), gid, size, eligible, n_valid_f,
                             central, scales, guide)
        miss = jnp.sum(drawn * jnp.log1p(-jnp.minimum(chance, 1.0 - 1e-9)))
        # No pose with `min_inlier_ratio` of the matches would have been missed.
        none = (jnp.sum(drawn * hopeless_log) <= log1m) & (
            jnp.sum(inliers) < ratio * n_valid_f)
        done = (((miss <= log1m) | none) & (k >= min_samples)) | (k >= max_samples) | ~sampleable
        return Search(k, key, R, t, score, raw, inliers, chance, drawn, done)

    # The initial state as a function of the data (a select on it), so that under
    # jax.vmap every part of the loop state is batched from the start: the while
    # loop's batching rule then batches the body once less, and the vmapped estimator
    # traces and lowers faster.
    inf = jnp.asarray(jnp.inf, dtype)
    s0 = Search(jnp.asarray(0), key, jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype), inf, inf,
                jnp.zeros((n,), bool), jnp.zeros((n,), dtype), jnp.zeros((n,), dtype),
                jnp.asarray(False))
    s0 = jax.tree_util.tree_map(lambda x: jnp.where(n_valid >= 0, x, x), s0)
    # The scope asks `gem_jax.batched` to map this estimator one problem at a time on a
    # CPU: vmapped, the loop would run as long as the slowest problem of its chunk.
    with jax.named_scope(ONE_AT_A_TIME):
        s = jax.lax.while_loop(lambda s: ~s.done, body, s0)
    return s.R, s.t, jnp.sum(s.inliers), s.k, sampleable, (order, start, size)

"""Robust relative pose from correspondences with wrong matches: LO-RANSAC with
hypotheses generated and scored in parallel, then the geometric refinement on the
inliers.

The hypothesis generator ("5+1"): the correspondences between one camera of frame 1
(centre ``c_a``) and one camera of frame 2 (centre ``c_b``) form a *central* two-view
problem, ``d2ᵀ [b]× R d1 = 0`` with the rig rotation ``R`` and the pair's baseline
``b = R c_a + t − c_b`` (directions in the rig frames), so five of them give
``[b]× R`` by Nistér's five-point solver (:mod:`gem_jax._fivept`, up to ten roots),
each root two rotations in closed form (the one that puts the five points in front
of both cameras is kept), and a correspondence of another camera pair fixes the
metric length of ``b``, hence ``t`` (we try several per sample). Groups of
correspondences are found from the rays' origins (equal origins in frame 1 and in
frame 2: one camera pair). PoseLib's generalized relative pose samples the same "5+1"
(``GeneralizedRelativePoseEstimator::generate_models``: a camera pair uniformly, five
of its correspondences, one of another pair); COLMAP's takes six correspondences of
any pairs (Stewénius' generalized six-point solver).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from . import _columns as V
from ._jit import filter_jit
from ._costs import behind, check_cost, geometric_normal_eq, pivots, sampson
from ._errors import RESULTS, maybe_throw
from ._fivept import ROOTS
from ._fivept import essentials as five_point_essentials
from ._gem import gem_matrix, translation_frame
from ._linear import condition, is_central
from ._lsq import minimize_pose
from ._refine import Loss, check_input, refine_core, scale_ran_off, scale_spread
from ._rotation_only import REST_RATIO, about_meeting_point, crossing_errors2, fit_rotation, polar
from ._linalg import cofactor3
from ._so3 import skew
from ._estimate import nan_if, no_estimate

SAMPLE = 5  # correspondences of one camera pair per sample (plus one for the scale)
ROOT_BUDGET = 6  # real five-point roots scored per sample, on average over a chunk
# The exploiting draws pick a camera pair in proportion to the cube of its chance of
# a good sample (docs/design.md, "The robust sampler": fewer samples than in
# proportion to the chance, and unlike always the best pair, not stuck on a wrong
# pose's favourite).
FOCUS = 3
PARALLAX = 4.0  # the cheirality test's smallest crossing angle, in thresholds
# After this many samples (the stopping rule not yet met: at 50 % outliers a few hundred
# suffice), every chunk's best finalist is polished and competes by its polished score.
LONG_RUN = 4096


class RobustPoseEstimate(eqx.Module):
    """A robust relative pose estimate, ``X2 = R X1 + t``: the fields of
    :class:`gem_jax.PoseEstimate` (``R``, ``t``, ``result``, ``matrix``,
    ``scale_observable``, ``steps``, ``cost`` of the final refinement on the inliers),
    plus ``inliers`` (N,) bool (geometric error below the threshold at the returned
    pose; never true where the weight is 0), ``num_inliers``, ``samples`` (the
    number of RANSAC samples drawn, up to ``10 scales`` hypotheses each) and ``refined``
    (False where the final refinement did not converge and the LO-RANSAC pose is
    returned instead; ``steps`` and ``cost`` are then the refinement's steps and the
    cost at the returned pose)."""

    R: Float[Array, "3 3"]
    t: Float[Array, "3"]
    result: RESULTS
    matrix: Float[Array, "6 6"]
    scale_observable: Bool[Array, ""]
    steps: Int[Array, ""]
    cost: Float[Array, ""]
    inliers: Bool[Array, " n"]
    num_inliers: Int[Array, ""]
    samples: Int[Array, ""]
    refined: Bool[Array, ""]


def _poses_from_essential(E):
    """The two rotations and the unit baseline of ``E ∝ [b]× R`` in closed form:
    ``b`` is ``E``'s left null vector (the largest cross product of two columns) and,
    with ``‖E‖_F = √2``, ``R = cof(E) ∓ [b]× E`` (Horn 1990; the sign of ``E`` only
    swaps the two), each polished by three Newton steps of the polar decomposition
    ``R ← (R + cof(R)/det R) / 2``. Returns ``(R (2, 3, 3), b (3,))``."""
    E = E * (jnp.sqrt(2.0) / jnp.linalg.norm(E))
    c = E.T
    xs = jnp.stack([jnp.cross(c[0], c[1]), jnp.cross(c[0], c[2]), jnp.cross(c[1], c[2])])
    b = xs[jnp.argmax(jnp.sum(xs * xs, -1))]
    b = b / jnp.linalg.norm(b)
    cof, bxE = cofactor3(E), skew(b) @ E
    Rs = jnp.stack([cof - bxE, cof + bxE])

    return jax.vmap(lambda R: polar(R, 3))(Rs), b


def _depths_positive(R, B, d1, d2):
    """Number of correspondences (rows of ``d1``, ``d2``) triangulated in front of both
    cameras of the central pair ``λ2 d2 = λ1 R d1 + B``: :func:`behind` with the
    pivots at the centres and no parallax margin."""
    zero = (jnp.zeros((), B.dtype),) * 3
    return jnp.sum(~behind(R, B, V.cols(d1), V.cols(d2), zero, zero, 0.0))


def _hypotheses(E, d1, d2, ca, cb, l1j, l2j, has_other, floor):
    """``K`` poses from one five-point essential matrix ``E`` of a camera pair
    (centres ``ca`` in frame 1, ``cb`` in frame 2; its five bearings ``d1``, ``d2``
    (5, 3)) and ``K`` correspondences ``(l1j, l2j)`` (K, 6) of other pairs, each of
    which fixes the length of the baseline (unit length where there is none: the
    scale is then unobservable). ``E`` gives two rotations and a baseline direction up
    to sign; of the four, the one that puts most of the five points in front of both
    cameras is kept, and a scale correspondence that puts the baseline the other way
    round gives no hypothesis (NaN). A baseline length below ``floor`` is raised to
    it: where the scale is open (locally central rays of a rig that only translates)
    the scale correspondence gives a length of noise over noise, measured down to
    1e-13 of the truth, where rounding in ``cb − R ca`` then sets the direction of
    ``t``."""

    def translation(R, b, l1j, l2j):
        t0 = cb - R @ ca  # t = t0 + s b, the pair's baseline R ca + t − cb = s b
        g = jnp.cross(R @ l1j[:3], l2j[:3])
        h = l2j[:3] @ (R @ l1j[3:]) + l2j[3:] @ (R @ l1j[:3])
        den = g @ b
        s = -(g @ t0 + h) / jnp.where(den == 0, 1.0, den)
        s = jnp.where(has_other, jnp.where(s > 0, jnp.maximum(s, floor), jnp.nan), 1.0)
        return t0 + s * b

    Rs, b = _poses_from_essential(E)
    Rs4, B4 = jnp.concatenate([Rs, Rs]), jnp.stack([b, b, -b, -b])
    cnt = jax.vmap(_depths_positive, (0, 0, None, None))(Rs4, B4, d1, d2)
    i = jnp.argmax(cnt)
    R, b = Rs4[i], B4[i]
    ts = jax.vmap(translation, (None, None, 0, 0))(R, b, l1j, l2j)
    return jnp.broadcast_to(R, ts.shape[:1] + (3, 3)), ts


def _groups(o1, o2, valid):
    """Sort the correspondences by camera pair (equal origins in both frames):
    returns ``order`` (N,), and per sorted position the group's first position, its
    size and its index, and the number of valid correspondences (sorted first)."""
    n, dtype = o1.shape[0], o1.dtype
    v1 = jnp.asarray([0.5377, 1.8339, -2.2588], dtype)
    v2 = jnp.asarray([0.8622, 0.3188, -1.3077], dtype)
    key = o1 @ v1 + o2 @ v2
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


def _distinct(u, size):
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


DRAWS = 1 + SAMPLE  # uniforms per sample, plus one per scale correspondence


def _draw(u, cdf, start, size, n_valid):
    """One sample from the uniforms ``u`` (``DRAWS + K``,): positions (sorted by camera
    pair) of ``SAMPLE`` correspondences of one camera pair (the anchor drawn with the
    probabilities whose running sum is ``cdf``) and ``K`` of other pairs (independently, so
    possibly repeated)."""
    p = jnp.searchsorted(cdf, u[0].astype(cdf.dtype) * cdf[-1], side="right",
                         method="compare_all")
    p = jnp.minimum(p, cdf.shape[0] - 1)
    st, sz = start[p], size[p]
    members = st + _distinct(u[1:DRAWS], sz)
    others = n_valid - sz
    y = jnp.floor(u[DRAWS:] * others).astype(jnp.int32)
    y = jnp.clip(y, 0, jnp.maximum(others - 1, 0))
    y = y + jnp.where(y >= st, sz, 0)
    return members, y, others > 0


def _errors2(R, t, cols, parallax):
    """Squared Sampson errors of one pose, ``inf`` where not finite and, with
    ``parallax`` (the rays' origins known), where the pair triangulates behind a camera
    at a crossing angle above ``parallax`` (:func:`gem_jax._costs.behind`): the Sampson
    error is blind to the sign of depth, which is what tells a pose from its twisted
    pair."""
    if parallax is None:
        r = sampson(R, t, *cols, False)
        return jnp.where(jnp.isfinite(r), r * r, jnp.inf)
    r, back = sampson(R, t, *cols, False, parallax)
    return jnp.where(jnp.isfinite(r) & ~back, r * r, jnp.inf)


def _chance_inliers(R, t, cols, groups, valid, c2, rest, d1, d2):
    """How many wrong matches of the same rays the pose ``(R, t)`` calls inliers: each
    frame-1 ray paired with the frame-2 ray half its camera pair away (in the order of
    :func:`_groups`: ``groups = (order, start, size)``), by the Sampson error, or at ``rest`` by the crossing angle of the
    bearings ``d1``, ``d2`` (:func:`gem_jax._rotation_only.crossing_errors2`). What a pose
    explains by chance, for the test that it explains the real matches better."""
    order, start, size = groups
    pos = jnp.arange(order.shape[0])
    src, dst = order, order[start + (pos - start + size // 2) % jnp.maximum(size, 1)]
    a, b = _gather(cols, src), _gather(cols, dst)
    r2 = jnp.where(rest, crossing_errors2(R, d1[src], d2[dst]),
                   _errors2(R, t, (a[0], b[1], a[2], b[3]), None))
    return jnp.sum(valid[src] & valid[dst] & (src != dst) & (r2 < c2))


def _scores(R, t, cols, w, c2, parallax):
    """MSAC score ``Σ w min(r², c²)`` and inlier mask of one pose."""
    r2 = _errors2(R, t, cols, parallax)
    score = jnp.sum(w * jnp.minimum(r2, c2))
    return score, (w > 0) & (r2 < c2)


class _Search(eqx.Module):
    k: Array
    key: Array
    R: Array
    t: Array
    score: Array
    inliers: Array
    chance: Array
    drawn: Array
    done: Array


def _gather(cols, idx):
    """The rows ``idx`` of every (N,) column of the pytree ``cols``: one gather of
    the stacked columns (a gather per column was a kernel each)."""
    leaves, tree = jax.tree_util.tree_flatten(cols)
    taken = jnp.stack(leaves)[:, idx]
    return jax.tree_util.tree_unflatten(tree, list(taken))


def _good_chance(inl, gid, size, eligible, n_valid, central, scales):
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


def _ransac(l1, l2, o1, o2, w, cols, c2, parallax, key, central, floor, *, confidence,
            max_samples, min_samples, chunk, scales, min_inliers, min_inlier_ratio,
            preview=24, finalists=4, explore=0.2):
    """The hypothesize-and-verify loop over chunks of ``chunk`` samples; returns the
    best pose by MSAC score, its inlier count, the samples drawn, whether any
    camera pair had five correspondences, and the camera pairs ``(order, start,
    size)`` of :func:`_groups`.

    Per chunk, the hypotheses (``scales`` per real five-point root, at most
    ``ROOT_BUDGET`` roots per sample over the chunk) are first scored on ``preview``
    random correspondences; the ``finalists`` best are scored on all, and a new best
    pose gets two rounds of local optimization at once (Gauss-Newton on the
    correspondences within three thresholds of it, then on the inliers of the result),
    so that the inlier set that decides when to stop is that of a polished pose: a
    pose from a noisy minimal sample a few tenths of a degree off leaves true inliers
    outside the threshold, and each inlier lost from a pair of ~12 divides that pair's
    chance by ~2.5. After ``LONG_RUN`` samples every chunk's best finalist is polished
    and kept if its polished score is the better: at 70 % outliers a raw hypothesis of
    the true pose (a noisy sample, a noisy scale) can score below a polished wrong
    pose with a dozen inliers, which then holds the loop to the cap (``docs/design.md``,
    "The robust sampler").

    Sampling: until a pose has ``min_inliers`` inliers (one with fewer would be
    rejected at the end, and at 70 % outliers such a wrong pose, steering the draws
    to its favourite pair, starves the pairs where the true pose's good samples are:
    ``docs/design.md``, "The robust sampler"), the anchor of a sample is uniform among
    the correspondences whose camera pair has five; then a share ``1 − explore`` of the
    draws picks the anchor's camera pair with probability proportional to the cube of
    the chance ``P_g`` that a sample of it is good for the best pose's inliers
    (:func:`_good_chance`; the pairs' inlier ratios differ, and the chance goes with
    its fifth power), the rest uniformly (in case that inlier set is wrong).
    Stopping: when the probability that every sample drawn so far was bad,
    ``Π_pairs (1 − P_g)^m_g`` over the samples ``m_g`` drawn from each pair, falls
    below ``1 − confidence`` (exact for any sampling history, given the best pose's
    inliers). Its log, ``Σ m_g log(1 − P_g)``, is linear in the samples per pair, so
    for a right pose drawing from its best pair reaches the bound in the fewest
    samples; drawing only from there gets stuck on a wrong pose's favourite pair at 70 %
    outliers, the cube is the compromise (measured: ``docs/design.md``, "The robust
    sampler"). While no pose has ``min_inlier_ratio`` of the correspondences as
    inliers, the same bound is also taken for a hypothetical pose that has that share
    of every camera pair's: once it is met, a pose with at least that share would
    have been found (were its inliers spread like the matches), and the search ends
    (COLMAP's ``min_inlier_ratio``; a pair of frames with no true match ends there
    instead of at ``max_samples``)."""
    dtype = l1.dtype
    n = l1.shape[0]
    valid = w > 0
    order, start, size, gid, n_valid = _groups(o1, o2, valid)
    sl1, sl2, so1, so2 = l1[order], l2[order], o1[order], o2[order]
    scols, sw = _gather(cols, order), w[order]
    vs = valid[order]
    eligible = vs & (size >= SAMPLE)
    sampleable = jnp.any(eligible)
    uniform = jnp.where(sampleable, eligible, True).astype(dtype)
    uniform = uniform / jnp.sum(uniform)
    log1m = jnp.log1p(-jnp.asarray(confidence, dtype))
    score_all = jax.vmap(_scores, (0, 0, None, None, None, None))
    n_valid_f = n_valid.astype(dtype)
    ratio = jnp.asarray(min_inlier_ratio, dtype)
    hopeless_chance = _good_chance(jnp.where(vs, ratio, 0.0), gid, size, eligible, n_valid_f,
                                   central, scales)
    hopeless_log = jnp.log1p(-jnp.minimum(hopeless_chance, 1.0 - 1e-9))

    def body(s):
        # Only a pose with at least `min_inliers` inliers steers the sampling.
        weight = jnp.where(jnp.sum(s.inliers) >= min_inliers, s.chance ** FOCUS, 0.0)
        total = jnp.sum(weight)
        bias = jnp.where(total > 0, weight / jnp.where(total > 0, total, 1.0), uniform)
        cdf = jnp.cumsum(explore * uniform + (1.0 - explore) * bias)

        def sample(u):
            mem, j, has_other = _draw(u, cdf, start, size, n_valid)
            Es, real = five_point_essentials(sl1[mem, :3], sl2[mem, :3])
            return Es, real, mem, j, has_other & ~central

        # One call of the generator per chunk (each call is a loop of its own on CPU).
        key, kc = jax.random.split(s.key)
        u = jax.random.uniform(kc, (chunk * (DRAWS + scales) + preview,), dtype)
        Es, real, mem, j, has_other = jax.vmap(sample)(
            u[preview:].reshape(chunk, DRAWS + scales))
        drawn = s.drawn.at[start[mem[:, 0]]].add(1.0)
        # The chunk's real roots (about 4.5 of the 10 slots per sample), at most
        # `budget` of them: the poses and their scoring are computed for these only.
        budget = min(ROOT_BUDGET * chunk, ROOTS * chunk)
        pick = jnp.nonzero(real.reshape(-1), size=budget, fill_value=0)[0]
        smp = pick // ROOTS
        m = mem[smp]
        Rs, ts = jax.vmap(_hypotheses, (0,) * 8 + (None,))(
            Es.reshape(-1, 3, 3)[pick], sl1[m, :3], sl2[m, :3],
            so1[m[:, 0]], so2[m[:, 0]], sl1[j[smp]], sl2[j[smp]], has_other[smp], floor)
        ok = jnp.arange(budget) < jnp.sum(real)
        Rs = jnp.where(ok[:, None, None, None], Rs, jnp.nan).reshape(-1, 3, 3)
        ts = jnp.where(ok[:, None, None], ts, jnp.nan).reshape(-1, 3)
        pv = jnp.minimum(jnp.floor(u[:preview] * n_valid).astype(jnp.int32), n_valid - 1)
        psc, _ = score_all(Rs, ts, _gather(scols, pv), sw[pv], c2, parallax)
        psc = jnp.where(jnp.isfinite(psc), psc, jnp.inf)
        top = []
        for _ in range(finalists):  # a few argmins: cheaper than sorting for top_k
            top.append(jnp.argmin(psc))
            psc = psc.at[top[-1]].set(jnp.inf)
        top = jnp.stack(top)
        sc, _ = score_all(Rs[top], ts[top], scols, sw, c2, parallax)
        sc = jnp.where(jnp.isfinite(sc), sc, jnp.inf)
        i = top[jnp.argmin(sc)]
        better = jnp.min(sc) < s.score
        long_run = s.k >= LONG_RUN

        def improve(_):
            lo = _local_optimization(Rs[i], ts[i], scols, sw, c2, parallax, rounds=2,
                                     steps=3, widen=(3.0,))
            keep = lo[2] < s.score
            return jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), lo,
                                          (s.R, s.t, s.score, s.inliers))

        # A new best pose (or, in a long run, the chunk's best) is polished at once; a
        # branch, so that the chunks without one (most of them) skip it (under jax.vmap
        # both sides run, as selects).
        R, t, score, inliers = jax.lax.cond(better | long_run, improve,
                                            lambda _: (s.R, s.t, s.score, s.inliers), None)
        k = s.k + chunk
        chance = _good_chance(inliers.astype(dtype), gid, size, eligible, n_valid_f,
                              central, scales)
        miss = jnp.sum(drawn * jnp.log1p(-jnp.minimum(chance, 1.0 - 1e-9)))
        # No pose with `min_inlier_ratio` of the matches would have been missed.
        none = (jnp.sum(drawn * hopeless_log) <= log1m) & (
            jnp.sum(inliers) < ratio * n_valid_f)
        done = (((miss <= log1m) | none) & (k >= min_samples)) | (k >= max_samples) | ~sampleable
        return _Search(k, key, R, t, score, inliers, chance, drawn, done)

    # The initial state as a function of the data (a select on it), so that under
    # jax.vmap every part of the loop state is batched from the start: the while
    # loop's batching rule then batches the body once less (jax.jit of the vmapped
    # estimator, 4 problems: trace and lower 9.4 s against 10.9 s with an unbatched
    # initial state, mean of 3 interleaved runs).
    inf = jnp.asarray(jnp.inf, dtype)
    s0 = _Search(jnp.asarray(0), key, jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype), inf,
                 jnp.zeros((n,), bool), jnp.zeros((n,), dtype), jnp.zeros((n,), dtype),
                 jnp.asarray(False))
    s0 = jax.tree_util.tree_map(lambda x: jnp.where(n_valid >= 0, x, x), s0)
    s = jax.lax.while_loop(lambda s: ~s.done, body, s0)
    return s.R, s.t, jnp.sum(s.inliers), s.k, sampleable, (order, start, size)


def _lo_round(R, t, score, inl, cols, w, c2, parallax, fit, steps, gauge):
    """One round of LO: Gauss-Newton (at most ``steps`` steps; ``gauge``:
    :func:`gem_jax._lsq.minimize_pose`'s, 1 holds ``‖t‖``) on the Sampson cost of the
    correspondences ``fit``, kept only if it lowers the MSAC score of ``(R, t)``,
    ``score`` with inlier mask ``inl`` (:func:`_scores`)."""
    G, _ = translation_frame(t)
    ne = geometric_normal_eq(cols + (jnp.sqrt(w * fit),), G)
    R1, t1, *_ = minimize_pose(ne, R, t, G, max_steps=steps, damped=False,
                               gauge=jnp.asarray(gauge, t.dtype))
    s1, inl1 = _scores(R1, t1, cols, w, c2, parallax)
    better = jnp.isfinite(s1) & (s1 < score)
    return (jnp.where(better, R1, R), jnp.where(better, t1, t),
            jnp.where(better, s1, score), jnp.where(better, inl1, inl))


def _local_optimization(R, t, cols, w, c2, parallax, rounds, steps, widen=()):
    """LO: ``rounds`` times, Gauss-Newton on the Sampson cost of the current inliers
    (in round ``r < len(widen)``, of the correspondences within ``widen[r]``
    thresholds); a round is kept only if it lowers the MSAC score. The rounds are one
    loop (one compiled Gauss-Newton solve instead of one per round). Returns the pose,
    its score and its inlier mask (:func:`_scores`)."""
    widen_r = [widen[r] if r < len(widen) else 0.0 for r in range(rounds)]

    def round_(r, state):
        R, t, score, inl = state
        fit = inl
        if widen:
            wr = jnp.asarray(widen_r, t.dtype)[r]
            wide = (w > 0) & (_errors2(R, t, cols, parallax) < wr**2 * c2)
            fit = jnp.where(r < len(widen), wide, inl)
        return _lo_round(R, t, score, inl, cols, w, c2, parallax, fit, steps, 0.0)

    score, inl = _scores(R, t, cols, w, c2, parallax)
    return jax.lax.fori_loop(0, rounds, round_, (R, t, score, inl))


def _final_local_optimization(R, t, cols, w, c2, parallax, scale_start, rounds=3, steps=10,
                              held_rounds=2, held_steps=3):
    """The LO of the LO-RANSAC pose, ``rounds`` rounds of :func:`_local_optimization`,
    then the test of :func:`_scale_start`: where the scale may be open, ``held_rounds``
    rounds more from its start with ``‖t‖`` held, and where they score no worse than
    the first pose by more than ``2 c²`` the scale is open (the spurious scale fits the
    noise: measured up to 1.2 c² lower at 1 px, 75 inliers, with the rotation no
    better). One loop for both, so that one Gauss-Newton solve is compiled.
    ``scale_start(R, t, inliers) -> (candidate, R1, t1)``. Returns the pose (the held
    one where the scale is open), the first pose's score and inlier mask, and whether
    the scale is open."""
    score, inl = _scores(R, t, cols, w, c2, parallax)
    first = (R, t, score, inl)

    def round_(r, state):
        cur, main, candidate = state

        def restart(_):
            cand, R1, t1 = scale_start(*cur[:2], cur[3])
            return (R1, t1, *_scores(R1, t1, cols, w, c2, parallax)), cur, cand

        cur, main, candidate = jax.lax.cond(r == rounds, restart, lambda _: state, None)
        held = r >= rounds
        n = jnp.where(held, held_steps, steps)
        # A branch: outside jax.vmap the held rounds are skipped where the scale is
        # fixed (most problems).
        cur = jax.lax.cond(
            ~held | candidate,
            lambda c: _lo_round(*c, cols, w, c2, parallax, c[3], n, jnp.where(held, 1.0, 0.0)),
            lambda c: c, cur)
        return cur, main, candidate

    cur, main, candidate = jax.lax.fori_loop(0, rounds + held_rounds, round_,
                                             (first, first, jnp.asarray(False)))
    open_ = jax.lax.stop_gradient(candidate & (cur[2] <= main[2] + 2.0 * c2))
    return (jnp.where(open_, cur[0], main[0]), jnp.where(open_, cur[1], main[1]), main[2],
            main[3], open_)


def _scale_start(R, t, l1, l2, w, origins, central):
    """Whether the inliers (weights ``w``) may leave the metric scale open at the
    LO-RANSAC pose ``(R, t)``, as for locally central rays of a rig that only
    translates: every camera's baseline is then ``t``, the Sampson errors depend on
    ``t̂`` alone, and the scale correspondences of the samples fix ``‖t‖`` by their
    noise. Measured on 64 such problems (25 % outliers, ``‖t‖`` 0.1 m): the LO-RANSAC
    ``‖t‖`` 1e-13 to 1e9 of the truth, and the refinement, blind to the sign of ``t``,
    stepping through zero to ``−t``, after which the cheirality test rejects the true
    inliers (F1 0.05-0.5 on 8 of 64 noise-free problems).

    Judged at the pose with ``t`` scaled to unit length in the inliers' conditioned
    coordinates (about the rig's size): a candidate where the cost is flat along ``t̂``
    there or the standard error of ``‖t‖`` exceeds 1
    (:func:`gem_jax._refine.scale_spread`). Returns ``(candidate, R1, t1)``, ``(R1,
    t1)`` that pose, the start of :func:`_final_local_optimization`'s held rounds
    (where the scale is open the caller returns a unit ``t`` with
    ``scale_observable`` False)."""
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


def _at_rest(R, d1, d2, w, sw, c2, e2_moving):
    """Where the inliers' rays show no parallax: most of the correspondences of weight
    ``w`` are within the threshold ``√c2`` of ``d2 ≈ R d1``, and over those the
    rotation alone explains the rays nearly as well as the moving pose, whose squared
    errors are ``e2_moving``: a sum of squared errors at most 3 times its. At rest the
    ratio is 2 in expectation (the crossing angle carries the noise of both bearings
    in two components, halved below, the Sampson error in one), measured 2.0-3.0 on
    six problems at 1 px; a parallax at the noise level adds to the first only
    (measured 3.0-4.3 at 1 cm and 4-8 m; 1.98-3.72 on 256 problems at rest,
    ``docs/reliability.md``). Then the rig is at rest within the noise (the caller
    turns it about the inliers' meeting point, ``t ≈ 0``), and the bearings are fit by
    the rotation alone, two rounds of:
    the correspondences (weights ``sw``) within the threshold, then ``R`` the rotation
    factor of ``Σ sw d2 d1ᵀ`` over them. The error is the crossing angle over ``√2``
    (two components of error, where the Sampson error has one). Locally central rays
    of a rig at rest fit every epipolar geometry with ``R`` whatever ``t``, wrong
    matches too (25 % outliers, noise-free: 8.6 of 25 accepted at a ``t`` of rounding
    level). Returns ``(rest, R, inliers, squared errors)``."""
    e2 = crossing_errors2(R, d1, d2)
    near = w * (e2 < c2)
    rest = (jnp.sum(near) > 0.5 * jnp.sum(w)) & (jnp.sum(near * e2) <= REST_RATIO * jnp.sum(
        near * jnp.minimum(e2_moving, c2)) + 1e-6 * c2 * jnp.sum(near))
    R = jax.lax.fori_loop(0, 2, lambda _, R: fit_rotation(
        R, d1, d2, jnp.where(crossing_errors2(R, d1, d2) < c2, sw, 0.0)), R)
    e2 = crossing_errors2(R, d1, d2)
    return rest, R, e2 < c2, e2


def estimate_relative_pose_robust(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    weights: Float[Array, " n"] | None = None,
    *,
    threshold: float | Float[Array, ""],
    origins1: Float[Array, "n 3"] | None = None,
    origins2: Float[Array, "n 3"] | None = None,
    key: PRNGKeyArray | None = None,
    confidence: float = 0.999,
    max_samples: int = 65536,
    min_samples: int = 32,
    chunk: int = 32,
    scales: int = 4,
    min_inliers: int = 12,
    min_inlier_ratio: float = 0.25,
    max_steps: int = 30,
    loss: Loss = "squared",
    loss_scale: float = 0.5,
    throw: bool = True,
) -> RobustPoseEstimate:
    """Relative pose ``X2 = R X1 + t`` from correspondences of which some are wrong.

    ``lines1``, ``lines2`` (N, 6): Plücker lines in the rig frames 1 and 2;
    ``origins1``, ``origins2`` (N, 3): each ray's camera centre in its rig frame
    (:func:`gem_jax.rays_from_rig`). Without origins the points where the two lines of
    a pair come closest stand in for them, which is right only for locally central
    correspondences (the same camera in both frames). ``weights`` (N,): per
    correspondence; weight 0 marks padding (never sampled, never an inlier), so that
    ragged problems can share one shape under ``jax.vmap``.

    ``threshold`` (radians): the largest geometric (Sampson bearing) error of an
    inlier, the same error as :func:`geometric_residuals`. From pixels of a pinhole
    camera of focal length ``f`` (px): ``threshold = px / f`` (PoseLib's
    ``max_epipolar_error`` and COLMAP's ``max_error`` are in pixels of the same
    two-sided Sampson error); with mixed cameras use the mean ``1/f``.

    Method: LO-RANSAC. A sample is five correspondences of one camera pair (frame-1
    camera a, frame-2 camera b) and ``scales`` (default 4) of other pairs, each of
    which fixes the metric scale of each of up to ten five-point roots (see the module
    notes): up to ``10 scales`` poses per five-point solve, so that a sample needs
    only one of its ``scales`` extra correspondences right (at 50 % outliers about
    half the samples of ``scales=1``). Chunks of ``chunk`` samples are drawn and
    their hypotheses scored in parallel, first on 24 random correspondences, the four
    best then by the MSAC score ``Σ w min(r², threshold²)`` on all; a new best pose gets
    two rounds of Gauss-Newton at once (first on the correspondences within three
    thresholds, then on its inliers). Once a pose has inliers, four in five samples are
    drawn from the camera pairs in proportion to the cube of their chance of a good
    sample for its inlier set (``C(k, 5) / C(n, 5)`` for ``k`` of a pair's ``n``,
    times the chance that one of the ``scales`` correspondences of other pairs is an
    inlier; it varies several-fold between pairs), the rest uniformly. Sampling
    stops when the probability that all samples drawn so far were bad for that inlier
    set, ``Π (1 − P_pair)^samples_pair``, is below ``1 − confidence`` (at least
    ``min_samples``, at most ``max_samples``, 65536 by default: what 70 % outliers
    need, where 16384 left 6 % of the problems unsolved; a problem with no pose to
    find stops at the bound of ``min_inlier_ratio`` below or runs to it; PoseLib's cap is
    100,000). The best pose
    then gets three rounds of Gauss-Newton on its inliers (kept when the score
    drops), and the result is :func:`refine` (geometric cost) on the final inliers,
    which are recomputed at the refined pose. With origins, a correspondence whose
    rays meet behind either camera (crossing at more than four thresholds, below
    which the sign of a depth is noise) is an outlier of every pose (cheirality: the Sampson error alone cannot tell a pose
    from its twisted pair, 180° off). Where the final refinement does not converge (out
    of steps, or its scale running off: a nearly central rig), the LO-RANSAC pose is
    returned with a success code and ``refined`` False; where the scale of that pose has
    run off too, ``t`` is its unit direction and ``scale_observable`` False. Where the
    inliers leave the scale open at the LO-RANSAC pose (locally central rays of a rig
    that only translates: every camera's baseline is then ``t``), the refinement holds
    ``‖t‖`` and ``t`` is returned as a unit direction with ``scale_observable`` False;
    where moreover the rays show no parallax beyond the noise (a rig at rest), ``R`` is
    fit to the bearings alone and turns the rig about the inliers' meeting point ``c``
    (``t = c − R c ≈ 0``: the same pose whatever the origin), the error being the
    crossing angle over ``√2`` (every epipolar geometry with ``R`` fits such rays, wrong
    matches too;
    ``cost`` is then the sum of its squares over the inliers). Needs a camera pair with
    at least five correspondences; the metric scale needs a second pair (non-central
    data). Under ``gem_jax.batched`` use
    ``batch_size=1``: the samples of one problem are already vectorized, a vmapped
    loop runs as long as its slowest problem (measured 29 ms against 49 ms per
    problem at ``batch_size=4``, 50 % outliers), and chunks of one are mapped
    without a vmap, so that a chunk without a new best pose skips its local
    optimization (under ``jax.vmap`` both branches of a ``lax.cond`` run).

    ``min_inlier_ratio`` (default 0.25, COLMAP's two-view default): the smallest share
    of the matches (weight > 0) the search plans for. While no pose explains that
    share, the sampling also stops once a pose with that share of every camera pair's
    matches would have been found with ``confidence`` (measured: 14,848 samples
    instead of ``max_samples`` for 1,000 wrong matches over 12 camera pairs; 63,200
    for 100 over 4 pairs of 25); 0 turns it off. A pose found with fewer is kept.

    The returned pose must explain ``min_inliers`` and more than twice as many
    correspondences, plus ``min_inliers``, as it calls inliers among wrong matches of the
    same rays (each frame-1 ray paired with another frame-2 ray of its camera pair);
    otherwise ``RESULTS.too_few_inliers``: the best pose of two frames that share no
    scene collects a dozen chance inliers among a thousand wrong matches, as many as
    among rearranged ones.

    ``loss``, ``loss_scale``: the final refinement's loss (:func:`refine`'s: ``"squared"``
    by default, ``"cauchy"``, ``"huber"`` or ``"tls"``) and its scale in thresholds
    (default 0.5, PoseLib's).

    ``key``: the PRNG key of the sampler (default ``jax.random.key(0)``): the result is
    deterministic for a given key. Result codes: those of :func:`refine`, and
    ``RESULTS.too_few_inliers`` when no camera pair has five correspondences or the
    best pose has fewer than ``min_inliers`` inliers (default 12: a pose fitted to a
    sample of six explains those six, whatever they are; nor does such a pose steer
    the sampling), ``RESULTS.bad_threshold``
    for a non-positive or non-finite traced ``threshold``. Gradients: through the
    final refinement, with the inlier set held fixed (zero where ``refined`` is False).
    """
    if isinstance(threshold, (int, float)) and not (np.isfinite(threshold) and threshold > 0):
        raise ValueError(f"`threshold` must be a positive number of radians, got {threshold!r}.")
    # An array, so that a new threshold value does not compile anew.
    return _robust(lines1, lines2, weights, jnp.asarray(threshold), origins1, origins2, key,
                   confidence=confidence, max_samples=max_samples, min_samples=min_samples,
                   chunk=chunk, scales=scales, min_inliers=min_inliers,
                   min_inlier_ratio=min_inlier_ratio, max_steps=max_steps, loss=loss,
                   loss_scale=loss_scale, throw=throw)


@filter_jit
def _robust(lines1, lines2, weights, threshold, origins1, origins2, key, *, confidence,
            max_samples, min_samples, chunk, scales, min_inliers, min_inlier_ratio,
            max_steps, loss, loss_scale, throw):
    for name, v, lo in (("max_samples", max_samples, 1), ("min_samples", min_samples, 0),
                        ("chunk", chunk, 1), ("scales", scales, 1),
                        ("min_inliers", min_inliers, SAMPLE + 1)):
        if not (isinstance(v, int) and v >= lo):
            raise ValueError(f"`{name}` must be an int ≥ {lo}, got {v!r}.")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence!r}.")
    check_cost("geometric", loss)
    if not (isinstance(min_inlier_ratio, (int, float)) and 0.0 <= min_inlier_ratio < 1.0):
        raise ValueError(f"`min_inlier_ratio` must be a number in [0, 1), got "
                         f"{min_inlier_ratio!r}.")
    if not (isinstance(loss_scale, (int, float)) and np.isfinite(loss_scale)
            and loss_scale > 0):
        raise ValueError(f"`loss_scale` must be a positive number (of thresholds), got "
                         f"{loss_scale!r}.")
    l1, l2, w, ok, code, origins = check_input(lines1, lines2, weights, origins1, origins2,
                                               min_count=SAMPLE + 1)
    dtype = l1.dtype
    thr = jnp.asarray(threshold, dtype)
    thr_ok = jnp.isfinite(thr) & (thr > 0)
    code = RESULTS.where(ok & ~thr_ok, RESULTS.bad_threshold, code)
    ok = ok & thr_ok
    c2 = jnp.where(thr_ok, thr, 1.0) ** 2
    w = jnp.where(ok, jnp.maximum(w, 0.0), 1.0)
    key = jax.random.key(0) if key is None else key
    central = is_central(l1, l2)
    p1, p2 = pivots(l1, l2, origins)
    sl1, sl2, sw, sp1, sp2 = jax.lax.stop_gradient((l1, l2, w, p1, p2))
    # The search works in conditioned coordinates (the lines' meeting point at the
    # origin, their RMS distance from it 1): its constraints then do not cancel digits
    # where the input is far from its origin (float32, a rig 10 km away in km, searched
    # in the input coordinates: success 0.81 and 2,800 samples against 1.000 and 43 near
    # the origin, docs/reliability.md). Scores are angles, the same in any such frame.
    wf = condition(sl1, sl2, sw)
    wl1, wl2, wp1, wp2 = wf.lines(sl1), wf.lines(sl2), wf.points(sp1), wf.points(sp2)
    wcols = (V.cols(wl1[:, :3]), V.cols(wl2[:, :3]), V.cols(wp1), V.cols(wp2))
    worigins = None if origins is None else tuple(
        wf.points(o) for o in jax.lax.stop_gradient(origins))

    # The cheirality test needs the camera centres; below this crossing angle (in
    # thresholds) the sign of a triangulated depth is left to the noise.
    parallax = None if origins is None else PARALLAX * jnp.sqrt(c2)
    # A millionth of the lines' RMS distance from their meeting point (about the rig's
    # size): the shortest baseline of a hypothesis.
    floor = jnp.asarray(1e-6, dtype)
    Rw, tw, count, samples, sampleable, groups = _ransac(
        wl1, wl2, wp1, wp2, sw, wcols, c2, parallax, key, central, floor,
        confidence=confidence, max_samples=max_samples, min_samples=min_samples,
        chunk=chunk, scales=scales, min_inliers=min_inliers,
        min_inlier_ratio=min_inlier_ratio)
    Rw, tw, lo_score, inl, open_scale = _final_local_optimization(
        Rw, tw, wcols, sw, c2, parallax,
        lambda R, t, inl: _scale_start(R, t, wl1, wl2, sw * inl, worigins, central))
    enough = sampleable & (jnp.sum(inl) >= min_inliers)
    cond = condition(l1, l2, w * inl)
    # At rest: the rotation fit to the bearings alone (differentiable, with the inlier
    # set held), t ≈ 0 (below), the crossing angle as the error.
    # A branch: only where the scale is open.
    rest, R_rest, rinl, e2r = jax.lax.cond(
        open_scale,
        lambda _: _at_rest(Rw, l1[:, :3], l2[:, :3], sw * inl, sw, c2,
                           _errors2(Rw, tw, wcols, parallax)),
        lambda _: (jnp.asarray(False), Rw, jnp.zeros_like(inl), jnp.zeros_like(sw)), None)
    rest = open_scale & jax.lax.stop_gradient(rest)
    R, t = wf.pose_from_conditioned(Rw, tw)
    ref = refine_core(l1, l2, w * inl, ok, code, central | open_scale, R, t,
                      cost="geometric", solver="gauss_newton", max_steps=max_steps,
                      origins=origins, cond=cond, keep_direction=False, loss=loss,
                      s2=loss_scale**2 * jax.lax.stop_gradient(c2))
    # A refinement that does not converge (out of steps, or its scale running off
    # along a flat valley) leaves the LO-RANSAC pose standing: the better of it and the
    # last iterate by the MSAC score, with a success code and ``refined`` False. Where
    # that pose's scale has run off too, the data do not fix the metric scale: its
    # direction is returned as a unit ``t`` with ``scale_observable`` False.
    stalled = (ref.result == RESULTS.nonlinear_max_steps_reached) | (
        ref.result == RESULTS.scale_diverged)
    ref_w = wf.pose_to_conditioned(*jax.lax.stop_gradient((ref.R, ref.t)))
    use_lo = stalled & ~(_scores(*ref_w, wcols, sw, c2, parallax)[0] <= lo_score)
    Rf, tf = jnp.where(use_lo, R, ref.R), jnp.where(use_lo, t, ref.t)
    runaway = stalled & scale_ran_off(cond.pose_to_conditioned(Rf, tf)[1])
    unit = runaway | open_scale
    tf = jnp.where(unit, tf / jnp.linalg.norm(jnp.where(unit, tf, 1.0)), tf)
    e2f = _errors2(*wf.pose_to_conditioned(*jax.lax.stop_gradient((Rf, tf))), wcols, parallax)
    cost = jnp.where(stalled, jnp.sum(sw * jnp.where(inl, e2f, 0.0)), ref.cost)
    code = RESULTS.where(ok & stalled, RESULTS.successful, ref.result)
    # The rotation about the inliers' meeting point (t = c − R c): the same pose
    # whatever the origin (t = 0 turned the rig about the input's origin, 1 m off for a
    # rig 10 km from it at 1e-4 rad of noise).
    t_rest = about_meeting_point(cond, R_rest)[1]
    Rf, tf = jnp.where(rest, R_rest, Rf), jnp.where(rest, t_rest, tf)
    e2f = jnp.where(rest, jax.lax.stop_gradient(e2r), e2f)
    cost = jnp.where(rest, jnp.sum(sw * jnp.where(rinl, e2r, 0.0)), cost)
    code = RESULTS.where(ok & rest, RESULTS.successful, code)
    stalled = stalled & ~rest
    inl = ok & (sw > 0) & (e2f < c2)
    # The returned pose must itself have `min_inliers` inliers (in float32 at 70 %
    # outliers a refinement converged 157° away with one inlier left, a success code),
    # and more than twice those it finds among wrong matches of the same rays: the
    # best pose of a pair with no true match collects a dozen chance inliers among a
    # thousand wrong matches, as many as it finds among rearranged ones.
    chance = _chance_inliers(*wf.pose_to_conditioned(*jax.lax.stop_gradient((Rf, tf))),
                             wcols, groups, sw > 0, c2, rest, sl1[:, :3], sl2[:, :3])
    enough = enough & (jnp.sum(inl) >= min_inliers + 2 * chance)
    code = RESULTS.where(ok & ~enough, RESULTS.too_few_inliers, code)
    # No pose explains the data, or refinement failed: NaN, never a plausible pose.
    none = ~enough | no_estimate(code)
    inl = inl & ~none
    out = RobustPoseEstimate(
        nan_if(none, Rf), nan_if(none, tf), code, nan_if(none, gem_matrix(Rf, tf)),
        (ref.scale_observable & ~unit) | rest, ref.steps, nan_if(none, cost), inl, jnp.sum(inl),
        samples, ~stalled & ~none)
    return maybe_throw(out, code, throw)

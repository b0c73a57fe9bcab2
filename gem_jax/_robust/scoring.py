"""Scoring of hypotheses (MSAC, with the cheirality test) and local optimization
(Gauss-Newton rounds on the Sampson cost, each kept only where the score drops)."""

import jax
import jax.numpy as jnp

from .._costs import geometric_normal_eq, sampson
from .._gem import translation_frame
from .._lsq import minimize_pose


PARALLAX = 4.0  # the cheirality test's smallest crossing angle, in thresholds


def gather(cols, idx):
    """The rows ``idx`` of every (N,) column of the pytree ``cols``: one gather of
    the stacked columns (a gather per column was a kernel each)."""
    leaves, tree = jax.tree_util.tree_flatten(cols)
    taken = jnp.stack(leaves)[:, idx]
    return jax.tree_util.tree_unflatten(tree, list(taken))


def errors2(R, t, cols, parallax):
    """Squared Sampson errors of one pose, ``inf`` where not finite and, with
    ``parallax`` (the rays' origins known), where the pair triangulates behind a camera
    at a crossing angle above ``parallax`` (``gem_jax._costs.behind``): the Sampson
    error is blind to the sign of depth, which is what tells a pose from its twisted
    pair."""
    if parallax is None:
        r = sampson(R, t, *cols, False)
        return jnp.where(jnp.isfinite(r), r * r, jnp.inf)
    r, back = sampson(R, t, *cols, False, parallax)
    return jnp.where(jnp.isfinite(r) & ~back, r * r, jnp.inf)


def scores(R, t, cols, w, c2, parallax):
    """MSAC score ``Σ w min(r², c²)`` (the truncated loss at the threshold) and inlier
    mask of one pose, by the squared errors of ``errors2``."""
    r2 = errors2(R, t, cols, parallax)
    return jnp.sum(w * jnp.minimum(r2, c2)), (w > 0) & (r2 < c2)


def reach(R, t, cols, w, c2, parallax, widen):
    """MSAC score of one pose (``scores``) and what local optimization could make of
    it at best: the score were every correspondence within ``widen`` thresholds (those
    its first round fits) an exact inlier, ``c² Σ w`` over the others, and their number
    (the inliers it could reach)."""
    r2 = errors2(R, t, cols, parallax)
    near = (w > 0) & (r2 < widen**2 * c2)
    return (jnp.sum(w * jnp.minimum(r2, c2)), c2 * jnp.sum(jnp.where(near, 0.0, w)),
            jnp.sum(near))


def lo_round(R, t, score, inl, cols, w, c2, parallax, fit, steps, gauge):
    """One round of LO: Gauss-Newton (at most ``steps`` steps; ``gauge``:
    ``gem_jax._lsq.minimize_pose``'s, 1 holds ``‖t‖``) on the Sampson cost of the
    correspondences ``fit``, kept only if it lowers the MSAC score of ``(R, t)``,
    ``score`` with inlier mask ``inl`` (``scores``)."""
    G, _ = translation_frame(t)
    ne = geometric_normal_eq(cols + (jnp.sqrt(w * fit),), G)
    R1, t1, *_ = minimize_pose(ne, R, t, G, max_steps=steps, damped=False,
                               gauge=jnp.asarray(gauge, t.dtype))
    s1, inl1 = scores(R1, t1, cols, w, c2, parallax)
    better = jnp.isfinite(s1) & (s1 < score)
    return (jnp.where(better, R1, R), jnp.where(better, t1, t),
            jnp.where(better, s1, score), jnp.where(better, inl1, inl))


def local_optimization(R, t, cols, w, c2, parallax, rounds, steps, widen=()):
    """LO: ``rounds`` times, Gauss-Newton on the Sampson cost of the current inliers
    (in round ``r < len(widen)``, of the correspondences within ``widen[r]``
    thresholds); a round is kept only if it lowers the MSAC score. The rounds are one
    loop (one compiled Gauss-Newton solve instead of one per round). Returns the pose,
    its score and its inlier mask (``scores``)."""
    widen_r = [widen[r] if r < len(widen) else 0.0 for r in range(rounds)]

    def round_(r, state):
        R, t, score, inl = state
        fit = inl
        if widen:
            wr = jnp.asarray(widen_r, t.dtype)[r]
            wide = (w > 0) & (errors2(R, t, cols, parallax) < wr**2 * c2)
            fit = jnp.where(r < len(widen), wide, inl)
        return lo_round(R, t, score, inl, cols, w, c2, parallax, fit, steps, 0.0)

    score, inl = scores(R, t, cols, w, c2, parallax)
    return jax.lax.fori_loop(0, rounds, round_, (R, t, score, inl))


def final_local_optimization(R, t, cols, w, c2, parallax, scale_start, rounds=3, steps=10,
                             held_rounds=2, held_steps=3):
    """The LO of the LO-RANSAC pose, ``rounds`` rounds of ``local_optimization``,
    then the test of ``scale_start``: where the scale may be open, ``held_rounds``
    rounds more from its start with ``‖t‖`` held, and where they score no worse than
    the first pose by more than ``2 c²`` the scale is open (the spurious scale fits the
    noise, by less than that margin, with the rotation no better). One loop for both,
    so that one Gauss-Newton solve is compiled.
    ``scale_start(R, t, inliers) -> (candidate, R1, t1)``. Returns the pose (the held
    one where the scale is open), the first pose's score and inlier mask, and whether
    the scale is open."""
    score, inl = scores(R, t, cols, w, c2, parallax)
    first = (R, t, score, inl)

    def round_(r, state):
        cur, main, candidate = state

        def restart(_):
            cand, R1, t1 = scale_start(*cur[:2], cur[3])
            return (R1, t1, *scores(R1, t1, cols, w, c2, parallax)), cur, cand

        cur, main, candidate = jax.lax.cond(r == rounds, restart, lambda _: state, None)
        held = r >= rounds
        n = jnp.where(held, held_steps, steps)
        # A branch: outside jax.vmap the held rounds are skipped where the scale is
        # fixed (most problems).
        cur = jax.lax.cond(
            ~held | candidate,
            lambda c: lo_round(*c, cols, w, c2, parallax, c[3], n, jnp.where(held, 1.0, 0.0)),
            lambda c: c, cur)
        return cur, main, candidate

    cur, main, candidate = jax.lax.fori_loop(0, rounds + held_rounds, round_,
                                             (first, first, jnp.asarray(False)))
    open_ = jax.lax.stop_gradient(candidate & (cur[2] <= main[2] + 2.0 * c2))
    return (jnp.where(open_, cur[0], main[0]), jnp.where(open_, cur[1], main[1]), main[2],
            main[3], open_)

"""Why the robust estimator's median rotation error at 70 % wrong matches (or another
level of the robust page: ``--fraction``) sits above the floor (the least-squares
refinement of the true inliers from the true pose): the robust page's problems at that
level, its estimator, and the fixed points of "refit on the inliers of the current
pose" started from the floor and from the estimate.

    python experiments/investigations/consensus_fixed_points.py [--trials 256]
        [--min-samples 2048 8192] [--fraction 0.7]

Prints, as ratios of medians over the problems the estimator solves to the floor's
median: the estimator; the floor's set with the wrong matches within the threshold at
the true pose added (what no estimator can tell from right ones); the fixed point
reached from the floor and the one reached from the estimate; each problem's better of
those two by the MSAC score (the sum of squared errors truncated at the threshold);
the estimate refitted on those of its inliers whose deletion residual (the residual
over one minus the leverage) is within the threshold, a test against a wrong match
that pulled the pose towards itself; then the estimator with each ``--min-samples``
(more search): its success, its ratio, its median samples and its time per problem
against the default's, both measured here.
"""

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import robust_benchmark as rb  # noqa: E402

import gem_jax as gj  # noqa: E402
from gem_jax import sim  # noqa: E402



def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=256)
    ap.add_argument("--iterations", type=int, default=10, help="refits per fixed point")
    ap.add_argument("--min-samples", type=int, nargs="*", default=[2048, 8192],
                    help="the estimator's min_samples to try besides its default")
    ap.add_argument("--fraction", type=float, default=0.7,
                    help="the share of wrong matches: one of the robust page's levels")
    args = ap.parse_args()
    bench = rb.parse_args(["--trials", str(args.trials)])
    thr = bench.threshold_px / rb.FOCAL
    level = bench.fractions.index(args.fraction)
    probs, keys = rb.level_problems(bench, level, args.fraction, jnp.float64)
    L = (probs.lines1, probs.lines2, probs.origins1, probs.origins2)

    def robust_with(**options):
        return jax.jit(gj.batched(lambda a, b, o1, o2, k: gj.estimate_relative_pose_robust(
            a, b, threshold=thr, origins1=o1, origins2=o2, key=k, throw=False, **options)))

    robust = robust_with()
    refit = jax.jit(gj.batched(lambda a, b, o1, o2, w, R, t: gj.refine(
        a, b, R, t, w, origins1=o1, origins2=o2, throw=False)))

    @jax.jit
    @jax.vmap
    def errors(a, b, o1, o2, R, t):
        p1, p2 = gj.pivots(a, b, (o1, o2))
        return jnp.abs(gj.geometric_residuals(R, t, a, b, p1, p2))

    angle = jax.jit(jax.vmap(sim.rotation_error_deg))
    est = robust(*L, keys)
    solved = gj.result_names(est.result) == "successful"
    right = np.asarray(probs.inliers)
    floor = refit(*L, jnp.asarray(right, jnp.float64), probs.R, probs.t)
    base = np.median(np.asarray(angle(floor.R, probs.R)))

    def ratio(R):
        return np.median(np.asarray(angle(R, probs.R))[solved]) / base

    def fixed_point(R, t):
        for _ in range(args.iterations):
            inl = np.asarray(errors(*L, R, t)) < thr
            x = refit(*L, jnp.asarray(inl, jnp.float64), R, t)
            R, t = x.R, x.t
        e = np.asarray(errors(*L, R, t))
        return R, np.sum(np.minimum(e, thr) ** 2, 1)

    @jax.jit
    @jax.vmap
    def linearized(a, b, o1, o2, R, t):
        p1, p2 = gj.pivots(a, b, (o1, o2))

        def res(x):  # x = (δt, ω): t + δt, exp([ω]×) R
            return gj.geometric_residuals(gj.so3_exp(x[3:]) @ R, t + x[:3], a, b, p1, p2)

        x0 = jnp.zeros(6, R.dtype)
        return res(x0), jax.jacfwd(res)(x0)

    def screened(R, t):
        # Each inlier's deletion residual |r| / (1 − h) (h its leverage in the linearized
        # least squares on the inliers, from numpy: no LAPACK in a jitted batch here),
        # about its residual at the pose fitted without it; the inliers whose deletion
        # residual is within the threshold, refitted.
        r, J = (np.nan_to_num(np.asarray(x)) for x in linearized(*L, R, t))
        w = (np.abs(r) < thr).astype(float)
        H = np.einsum("bni,bn,bnj->bij", J, w, J) + 1e-30 * np.eye(6)
        h = np.einsum("bni,bij,bnj->bn", J, np.linalg.pinv(H), J) * w
        keep = (w > 0) & (np.abs(r) < thr * np.maximum(1.0 - h, 1e-3))
        return refit(*L, jnp.asarray(keep, jnp.float64), R, t).R

    at_truth = np.asarray(errors(*L, probs.R, probs.t)) < thr
    hidden = refit(*L, jnp.asarray(right | at_truth, jnp.float64), probs.R, probs.t)
    Ra, Sa = fixed_point(floor.R, floor.t)
    Rb, Sb = fixed_point(est.R, est.t)
    differ = np.asarray(angle(Ra, Rb)) > 1e-8
    better = np.where((Sa < Sb)[:, None, None], np.asarray(Ra), np.asarray(Rb))
    print(f"{args.trials} problems at {args.fraction:.0%} wrong matches, {int(solved.sum())} solved; "
          f"rotation error median / the floor's:")
    print(f"  the estimator                                  {ratio(est.R):.3f}")
    print(f"  true inliers + wrong ones within the threshold {ratio(hidden.R):.3f}"
          f"  ({np.mean((at_truth & ~right).any(1)):.2f} of the problems hold such)")
    print(f"  fixed point from the floor                     {ratio(Ra):.3f}")
    print(f"  fixed point from the estimate                  {ratio(Rb):.3f}")
    print(f"  the better of the two by the MSAC score        {ratio(jnp.asarray(better)):.3f}")
    print(f"  the two differ on {int(differ.sum())} problems; the floor's has the lower "
          f"score on {int(np.sum(differ & (Sa < Sb)))} of them")
    Rl = screened(est.R, est.t)
    print(f"  the estimate's inliers screened by deletion    {ratio(Rl):.3f}")

    def timed(fn):
        jax.block_until_ready(fn(*L, keys))  # compiled, warm
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*L, keys))
        return out, (time.perf_counter() - t0) / args.trials

    _, t_default = timed(robust)
    print("more search (min_samples): success, median / the floor's, median samples, "
          "time per problem / the default's")
    for m in args.min_samples:
        e, t = timed(robust_with(min_samples=m))
        ok = gj.result_names(e.result) == "successful"
        err = np.asarray(angle(e.R, probs.R))[ok]
        print(f"  {m:6d}  {np.mean(ok):.3f}  {np.median(err) / base:.3f}  "
              f"{np.median(np.asarray(e.samples)):.0f}  {t / t_default:.2f}")


if __name__ == "__main__":
    main()

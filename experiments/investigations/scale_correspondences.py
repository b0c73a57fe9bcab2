"""What the robust estimator's ``scales`` (scale correspondences per five-point sample)
buys and costs: a frame pair with no right match, against PoseLib, and the robust
page's problems at several shares of wrong matches.

    python experiments/investigations/scale_correspondences.py [--scales 4 8]
        [--trials 128] [--fractions 0.1 0.5 0.7] [--repeats 3]

Each sample's chance of being good is the chance of five right matches of one camera
pair times that of at least one right scale correspondence among ``scales`` of the
other pairs (``1 − (1 − ε)^scales`` at their inlier ratio ε): more scale
correspondences per sample, fewer samples for the same confidence, and more
hypotheses (poses, previews, local optimizations) per sample. Prints, for each
``--scales`` value: on the pairs with no right match (100 matches over 4 locally
central camera pairs; 1000 over 12 cross-camera ones) the samples and the time per
call beside PoseLib's (one process, the pages' round-robin protocol); on the robust
page's problems at each ``--fractions`` level the success rate, the median rotation
error over the floor's (the least-squares refinement of the true inliers from the true
pose), the mean samples and the time per problem of ``jax.jit(batched(...))``, the
values' calls taking turns.
"""

import argparse
import os
import sys
import time

EXPERIMENTS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, EXPERIMENTS)
import _common as C  # noqa: E402

C.use_all_cpu_cores()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import robust_benchmark as rb  # noqa: E402
import _timing as T  # noqa: E402

import gem_jax as gj  # noqa: E402
from gem_jax import sim  # noqa: E402


def hopeless(scales, repeats, threshold):
    """Samples and best times (ms) on the pairs with no right match, PoseLib beside."""
    calls, labels = [], []
    for n, mode in ((100, "locally_central"), (1000, "cross_camera")):
        p = sim.make_problem(jax.random.key(0), num_points=n, noise_px=1.0, fov_deg=120.0,
                             outlier_fraction=1.0, mode=mode)
        for s in scales:
            fn = jax.jit(lambda a, b, o1, o2, k, s=s: gj.estimate_relative_pose_robust(
                a, b, threshold=threshold, origins1=o1, origins2=o2, key=k, scales=s,
                throw=False), compiler_options=gj.COMPILER_OPTIONS)
            args = (p.lines1, p.lines2, p.origins1, p.origins2, jax.random.key(1))
            est = jax.block_until_ready(fn(*args))
            calls.append((lambda fn, args: lambda: fn(*args))(fn, args))
            labels.append(f"{n} matches, {mode}, scales={s}: {int(est.samples)} samples, "
                          f"{gj.result_names(est.result)}")
        host = C.camera_bearings(jax.tree_util.tree_map(lambda a: np.asarray(a)[None], p))[0]
        calls.append(rb.poselib_robust(host, threshold * rb.FOCAL))
        labels.append(f"{n} matches, {mode}, PoseLib")
    for label, t in zip(labels, T.per_call(calls, repeats)):
        print(f"  {label}: {t.best * 1e3:.1f} ms")


def levels(scales, trials, fractions, repeats):
    """Success, median / floor, mean samples and time per problem on the robust page's
    problems (its first ``trials`` of each level)."""
    bench = rb.parse_args(["--trials", str(trials)])
    thr = bench.threshold_px / rb.FOCAL
    angle = jax.jit(jax.vmap(sim.rotation_error_deg))
    refit = jax.jit(gj.batched(lambda a, b, o1, o2, w, R, t: gj.refine(
        a, b, R, t, w, origins1=o1, origins2=o2, throw=False)))
    fns = {s: jax.jit(gj.batched(lambda a, b, o1, o2, k, s=s: gj.estimate_relative_pose_robust(
        a, b, threshold=thr, origins1=o1, origins2=o2, key=k, scales=s, throw=False)))
        for s in scales}
    for frac in fractions:
        li = bench.fractions.index(frac)
        probs, keys = rb.level_problems(bench, li, frac, jnp.float64)
        L = (probs.lines1, probs.lines2, probs.origins1, probs.origins2)
        floor = refit(*L, jnp.asarray(probs.inliers, jnp.float64), probs.R, probs.t)
        base = np.median(np.asarray(angle(floor.R, probs.R)))
        out = {s: jax.block_until_ready(f(*L, keys)) for s, f in fns.items()}  # compiled
        best = {s: np.inf for s in scales}
        for _ in range(repeats):
            for s, f in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(*L, keys))
                best[s] = min(best[s], time.perf_counter() - t0)
        for s in scales:
            ok = gj.result_names(out[s].result) == "successful"
            err = np.asarray(angle(out[s].R, probs.R))[ok]
            print(f"  {frac:.0%} wrong, scales={s}: success {np.mean(ok):.3f}, median / floor "
                  f"{np.median(err) / base:.3f}, mean samples "
                  f"{np.mean(np.asarray(out[s].samples)):.0f}, "
                  f"{best[s] / trials * 1e3:.3f} ms per problem")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--trials", type=int, default=128, help="problems per level")
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.1, 0.5, 0.7],
                    help="levels of the robust page (its --fractions)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print("pairs with no right match (one process, round-robin, best of "
          f"{args.repeats}):")
    hopeless(args.scales, args.repeats, 2.0 / rb.FOCAL)
    print(f"the robust page's problems ({args.trials} per level; batched, calls taking turns, "
          f"best of {args.repeats}):")
    levels(args.scales, args.trials, args.fractions, args.repeats)


if __name__ == "__main__":
    main()

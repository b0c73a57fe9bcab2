"""Exactly 17 locally central rays from cameras in random directions: how often the
linear estimate fails, how often it returns a wrong pose, and the data's structure
behind each (docs/reliability.md, "Seventeen locally central rays from few cameras").

Points all around the rig (4-8 m, not in a cone), ``--cameras`` cameras 0.5 m from its
centre in random directions, each point seen by a random camera in both frames,
rotation up to 0.5 rad, translation ~ N(0, 1) m. For every failure or wrong answer it
prints the rays per camera, ``Σ_k min(n_k, 8)`` (the most rows the linear system can
have) and the fewest rays off the line through any two cameras.

    python experiments/investigations/seventeen_rays.py [--problems 4096] [--noise-px 0]
        [--method linear|constrained|refined]   (the first 20 cases are listed)
"""

import argparse
import itertools

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import gem_jax as gj  # noqa: E402


def problems(n, num_points, cameras, noise_px, seed):
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("l1", "l2", "c", "R", "t")}
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)  # noqa: E731
    for _ in range(n):
        axis = unit(rng.normal(size=3))
        R = np.asarray(gj.so3_exp(jnp.asarray(axis * rng.uniform(0, 0.5))))
        t = rng.normal(size=3)
        cams = 0.5 * unit(rng.normal(size=(cameras, 3)))
        c = cams[rng.integers(0, cameras, num_points)]
        X = unit(rng.normal(size=(num_points, 3))) * rng.uniform(4, 8, (num_points, 1))
        ds = []
        for d in (unit(X - c), unit(X @ R.T + t - c)):
            e = rng.normal(size=d.shape) * noise_px / 800.0
            ds.append(unit(d + e - d * np.sum(e * d, 1, keepdims=True)))
        for k, v in zip(out, (*(np.concatenate([d, np.cross(c, d)], 1) for d in ds), c, R, t)):
            out[k].append(v)
    return {k: np.stack(v) for k, v in out.items()}


def structure(c):
    """Rays per camera, Σ min(n_k, 8), and the fewest rays off a line through two
    camera centres."""
    cams, counts = np.unique(c, axis=0, return_counts=True)
    off = min((len(c) - counts[i] - counts[j] for i, j in
               itertools.combinations(range(len(cams)), 2)), default=0)
    return sorted(counts.tolist()), int(np.minimum(counts, 8).sum()), int(off)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problems", type=int, default=4096)
    ap.add_argument("--points", type=int, default=17)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--noise-px", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--method", default="linear", choices=["linear", "constrained", "refined"])
    args = ap.parse_args()
    p = problems(args.problems, args.points, args.cameras, args.noise_px, args.seed)
    run = jax.jit(jax.vmap(lambda a, b, o: gj.estimate_relative_pose(
        a, b, origins1=o, origins2=o, method=args.method, throw=False)))
    est = run(jnp.asarray(p["l1"]), jnp.asarray(p["l2"]), jnp.asarray(p["c"]))
    names = gj.result_names(est.result)
    ok = names == "successful"
    err = np.asarray(jax.vmap(gj.sim.rotation_error_deg)(
        jnp.nan_to_num(est.R), jnp.asarray(p["R"])))
    tol = 1e-4 if args.noise_px == 0 else 1.0  # degrees
    wrong = ok & (err > tol)
    failures = {str(k): int(n) for k, n in zip(*np.unique(names[~ok], return_counts=True))}
    print(f"{args.problems} problems: {int((~ok).sum())} failures {failures}, "
          f"{int(wrong.sum())} successes more than {tol}° off")
    for i in np.nonzero(~ok | wrong)[0][:20]:
        counts, rows, off = structure(p["c"][i])
        what = names[i] if not ok[i] else f"success {err[i]:.3g}° off"
        print(f"  problem {i}: {what}; rays per camera {counts}, "
              f"Σ min(n, 8) = {rows}, fewest rays off a two-camera line {off}")


if __name__ == "__main__":
    main()

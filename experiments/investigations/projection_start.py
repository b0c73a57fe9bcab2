"""Does projecting the linear 6×6 onto the nearest GEM help, as an estimate or as the
start of the constrained estimate? Measured on the default protocol (120° field of
view, 4 cameras, 100 points, locally central), same problems for every variant.

    python experiments/investigations/projection_start.py [--trials 200] [--noise-px 1.0]
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import gem_jax as gj  # noqa: E402
from gem_jax import sim  # noqa: E402
from gem_jax._constrained import constrained_core  # noqa: E402
from gem_jax._conditioning import is_central  # noqa: E402
from gem_jax._linear import linear_core  # noqa: E402
from gem_jax._estimate import prepare_lines  # noqa: E402


def variants(l1, l2):
    lin = gj.linear_17pt(l1, l2, throw=False)
    proj = gj.project_to_gem(lin.matrix)
    a, b, w, ok, code = prepare_lines(l1, l2, None)
    central = is_central(a, b)
    _, system = linear_core(a, b, w, ok, code, central)
    con = gj.constrained_17pt(l1, l2, throw=False)
    start = gj.PoseEstimate(proj.R, proj.t, lin.result, lin.matrix, lin.scale_observable,
                            lin.steps, lin.cost)
    from_proj = constrained_core(a, b, w, ok, central, start, system, max_steps=30)
    R, t = from_proj.R, from_proj.t
    return dict(linear=(lin.R, lin.t), projected=(proj.R, proj.t),
                constrained_from_linear=(con.R, con.t), constrained_from_projection=(R, t))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--noise-px", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    args = ap.parse_args()
    f = jax.jit(jax.vmap(variants))
    print("| noise (px) | variant | median rot. err (deg) | ratio to linear | median t err (m) |")
    print("|---|---|---|---|---|")
    for n in args.noise_px:
        keys = jax.random.split(jax.random.key(0), args.trials)
        probs = jax.vmap(lambda k: sim.make_problem(k, noise_px=n, fov_deg=120.0))(keys)
        out = f(probs.lines1, probs.lines2)
        med = lambda R: np.median(np.asarray(jax.vmap(sim.rotation_error_deg)(R, probs.R)))
        base = med(out["linear"][0])
        for name in ("linear", "projected", "constrained_from_linear",
                     "constrained_from_projection"):
            R, t = out[name]
            te = np.median(np.asarray(jnp.linalg.norm(t - probs.t, axis=1)))
            print(f"| {n:g} | {name} | {med(R):.4g} | {med(R) / base:.2f} | {te:.4g} |")


if __name__ == "__main__":
    main()

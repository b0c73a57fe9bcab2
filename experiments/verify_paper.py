"""Batched numerical verification of every proposition and theorem of Miraldo & Araujo.

For each statement: the worst deviation over the poses, in float64 and float32, each
relative to max(1, the largest entry of the reference quantity). Poses: ‖t‖
log-uniform in [1e-6, 1e3] plus exact zeros, rotation angles uniform in [0, π] plus
exact identities and half-turns. Statements are checked in their corrected form
("The paper in code", docs/paper.md, section Errata).

    python experiments/verify_paper.py [--poses 100000] [--seed 0]
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import gem_jax as gj  # noqa: E402
from gem_jax._gem import _K  # noqa: E402


def sample_poses(n, seed, dtype):
    rng = np.random.default_rng(seed)
    ax = rng.normal(size=(n, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    ang = rng.uniform(0, np.pi, n)
    ang[: n // 50] = 0.0
    ang[n // 50 : n // 25] = np.pi
    ang[n // 25 : 3 * n // 50] = np.pi - rng.uniform(0, 1e-6, n // 50)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tau = 10 ** rng.uniform(-6, 3, n)
    tau[-n // 50 :] = 0.0
    w = jnp.asarray(ang[:, None] * ax, dtype)
    R = jax.vmap(gj.so3_exp)(w)
    t = jnp.asarray(tau[:, None] * d, dtype)
    sp = jnp.asarray(1 + rng.exponential(2.0, n), dtype)
    G = jax.vmap(gj.so3_exp)(jnp.asarray(rng.normal(size=(n, 3)), dtype))
    phi = jnp.asarray(rng.uniform(-np.pi, np.pi, n), dtype)
    return R, t, sp, G, phi, tau, ang


def _rel(a, ref):
    return jnp.max(jnp.abs(a - ref)) / jnp.maximum(1.0, jnp.max(jnp.abs(ref)))


def checks(R, t, sp_rand, G_rand, phi):
    """Deviation of each statement for one pose (a dict of scalars)."""
    dt = t.dtype
    I3 = jnp.eye(3, dtype=dt)
    S = gj.skew(t)
    E3 = gj.essential_matrix(R, t)
    EEt3 = E3 @ E3.T
    out = {}
    tau = jnp.linalg.norm(t)
    sv3 = jnp.linalg.svd(E3, compute_uv=False)
    out["Proposition 1"] = jnp.maximum(
        _rel(EEt3, -S @ S), _rel(sv3, jnp.stack([tau, tau, 0 * tau]))
    )
    tr = jnp.trace(EEt3)
    scale = jnp.maximum(1.0, tau**4)
    out["Proposition 2"] = jnp.maximum(
        jnp.maximum(jnp.abs(jnp.linalg.det(E3)) / jnp.maximum(1.0, tau**3),
                    jnp.abs(0.5 * tr**2 - jnp.trace(EEt3 @ EEt3)) / scale),
        jnp.max(jnp.abs(0.5 * tr * E3 - EEt3 @ E3)) / jnp.maximum(1.0, tau**3),
    )
    E = gj.gem_matrix(R, t)
    out["Proposition 3 (det = -1)"] = jnp.abs(jnp.linalg.det(E) + 1.0) / jnp.maximum(1.0, tau**2)
    EEt = E @ E.T
    ref7 = jnp.block([[I3 - S @ S, S], [-S, I3]])
    out["Proposition 4"] = _rel(EEt, ref7)
    sp = gj.sigma_plus(t)
    ev = jnp.linalg.eigvalsh(EEt)[::-1]
    lam = jnp.stack([sp, sp, 1 + 0 * sp, 1 + 0 * sp, 1 / sp, 1 / sp]) ** 2
    out["Proposition 5"] = jnp.max(jnp.abs(ev - lam)) / jnp.maximum(1.0, lam[0])
    Gam, _ = gj.translation_frame(t)
    ey, ez = Gam[:, 1], Gam[:, 2]
    zp, zm = 1 / sp, -sp
    o = jnp.zeros(3, dt)
    us = [jnp.concatenate(p) for p in [(ez, zp * ey), (-ey, zp * ez), (o, t), (t, o),
                                        (ez, zm * ey), (-ey, zm * ez)]]
    dev6 = [jnp.max(jnp.abs(EEt @ u - l * u)) / (jnp.max(jnp.abs(EEt)) * jnp.maximum(jnp.max(jnp.abs(u)), 1e-300))
            for u, l in zip(us, lam)]
    # u3, u4 vanish at t = 0 (eq. 20-21 hold trivially there)
    dev6[2] = jnp.where(tau > 0, dev6[2], 0.0)
    dev6[3] = jnp.where(tau > 0, dev6[3], 0.0)
    out["Proposition 6"] = jnp.max(jnp.stack(dev6))
    w, U = gj.gem_eigh(t)
    out["Theorem 1"] = jnp.maximum(_rel((U * w) @ U.T, EEt), _rel(U.T @ U, jnp.eye(6, dtype=dt)))
    tq = (sp_rand**2 - 1) / sp_rand * G_rand[:, 0]
    Eq = gj.gem_matrix(I3, tq)
    Z = jnp.zeros((3, 3), dt)
    Uq = jnp.block([[G_rand, Z], [Z, G_rand]]) @ _K(sp_rand)
    lq = jnp.stack([sp_rand, sp_rand, 1 + 0 * sp_rand, 1 + 0 * sp_rand, 1 / sp_rand, 1 / sp_rand]) ** 2
    out["Proposition 7"] = jnp.maximum(_rel((Uq * lq) @ Uq.T, Eq @ Eq.T),
                                      _rel(Uq.T @ Uq, jnp.eye(6, dtype=dt)))
    U2, S2, Vt2 = gj.gem_svd(R, t)
    out["Theorem 2"] = jnp.maximum(
        jnp.maximum(_rel((U2 * S2) @ Vt2, E), _rel(U2.T @ U2, jnp.eye(6, dtype=dt))),
        _rel(Vt2 @ Vt2.T, jnp.eye(6, dtype=dt)),
    )
    spp, Gp, Dp = gj.svd_params(R, t)
    Rx = gj.so3_exp(jnp.stack([phi, 0 * phi, 0 * phi]))
    out["Theorem 3"] = jnp.maximum(
        _rel(gj.from_svd_params(spp, Gp, Dp), E), _rel(gj.from_svd_params(spp, Gp @ Rx, Dp), E)
    )
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    run = jax.jit(jax.vmap(checks))
    rows = {}
    info = {}
    for dtype in (jnp.float64, jnp.float32):
        R, t, sp, G, phi, tau, ang = sample_poses(args.poses, args.seed, dtype)
        t0 = time.perf_counter()
        out = jax.block_until_ready(run(R, t, sp, G, phi))
        info[jnp.dtype(dtype).name] = time.perf_counter() - t0
        for k, v in out.items():
            rows.setdefault(k, {})[jnp.dtype(dtype).name] = float(jnp.max(v))
    print(f"Verified on {args.poses} poses: ‖t‖ in [{tau.min():.1e}, {tau.max():.1e}] "
          f"(incl. {np.sum(tau == 0)} exact zeros), rotation angle in "
          f"[{ang.min():.3g}, {ang.max():.6g}] rad; seed {args.seed}.")
    print()
    print("| statement | worst deviation float64 | worst deviation float32 |")
    print("|---|---|---|")
    for k, v in rows.items():
        print(f"| {k} | {v['float64']:.2e} | {v['float32']:.2e} |")
    print()
    print(f"wall time (compile + run): float64 {info['float64']:.2f} s, "
          f"float32 {info['float32']:.2f} s")


if __name__ == "__main__":
    main()

"""One test per proposition and theorem of Miraldo & Araujo, named after it.

Each asserts what holds (see "The paper in code", docs/paper.md, section Errata); where
the printed statement is wrong, the test also shows that the misprint fails.
"""

import jax
import jax.numpy as jnp
import numpy as np

import gem_jax as gj
from gem_jax._gem import _K, _L

from .conftest import tol

vgem = jax.jit(jax.vmap(gj.gem_matrix))
vsvd = jax.jit(jax.vmap(gj.gem_svd))
veigh = jax.jit(jax.vmap(gj.gem_eigh))
vsp = jax.jit(jax.vmap(gj.sigma_plus))
vframe = jax.jit(jax.vmap(gj.translation_frame))


def rel(a, b):
    """Worst absolute difference over the batch, relative to max(1, |b|)."""
    a, b = np.asarray(a), np.asarray(b)
    axes = tuple(range(1, a.ndim))
    return np.max(np.abs(a - b).max(axis=axes) / np.maximum(1, np.abs(b).max(axis=axes)))


def test_proposition_1(poses):
    R, t = poses
    E = jax.vmap(gj.essential_matrix)(R, t)
    EEt = E @ jnp.swapaxes(E, 1, 2)
    S = jax.vmap(gj.skew)(t)
    assert rel(EEt, -S @ S) < tol(E.dtype)  # depends on t only
    sv = np.linalg.svd(np.asarray(E), compute_uv=False)
    tau = np.linalg.norm(np.asarray(t), axis=1)
    expected = np.stack([tau, tau, 0 * tau], 1)
    assert np.all(np.abs(sv - expected) <= 1e-9 * (1 + tau[:, None]))


def test_proposition_2(poses):
    R, t = poses
    E = np.asarray(jax.vmap(gj.essential_matrix)(R, t))
    EEt = E @ E.transpose(0, 2, 1)
    scale = 1 + np.linalg.norm(np.asarray(t), axis=1) ** 4
    tr = np.trace(EEt, axis1=1, axis2=2)
    assert np.all(np.abs(np.linalg.det(E)) < 1e-9 * scale)
    c1 = 0.5 * tr**2 - np.trace(EEt @ EEt, axis1=1, axis2=2)
    assert np.all(np.abs(c1) < 1e-9 * scale)
    c2 = 0.5 * tr[:, None, None] * E - EEt @ E
    assert np.all(np.abs(c2).max(axis=(1, 2)) < 1e-9 * scale)


def test_proposition_3(poses):
    """Full rank, but det(𝓔) = −1, not +1 as printed (a 3-column block swap)."""
    R, t = poses
    E = np.asarray(vgem(R, t))
    assert np.all(np.linalg.matrix_rank(E) == 6)
    det = np.linalg.det(E)
    np.testing.assert_allclose(det, -1.0, rtol=1e-9 * (1 + np.abs(E).max() ** 2))
    assert not np.allclose(det, 1.0)


def test_proposition_4(poses):
    R, t = poses
    E = vgem(R, t)
    EEt = E @ jnp.swapaxes(E, 1, 2)
    S = jax.vmap(gj.skew)(t)
    I = jnp.broadcast_to(jnp.eye(3), S.shape)
    expected = jnp.block([[I - S @ S, S], [-S, I]])  # eq. (7)
    assert rel(EEt, expected) < tol(E.dtype)
    # Same t, other rotations: same 𝓔𝓔ᵀ.
    E2 = vgem(jnp.flip(R, 0), t)
    assert rel(E2 @ jnp.swapaxes(E2, 1, 2), EEt) < tol(E.dtype)


def test_proposition_5(poses):
    R, t = poses
    E = np.asarray(vgem(R, t))
    sp = np.asarray(vsp(t))
    tt = np.sum(np.asarray(t) ** 2, axis=1)
    # eq. (13)
    np.testing.assert_allclose(sp**2, 1 + tt / 2 + np.sqrt(tt**2 + 4 * tt) / 2, rtol=1e-12)
    ev = np.linalg.eigvalsh(E @ E.transpose(0, 2, 1))[:, ::-1]
    expected = np.stack([sp**2, sp**2, 1 + 0 * sp, 1 + 0 * sp, sp**-2, sp**-2], 1)
    assert np.all(np.abs(ev - expected) <= 1e-9 * (1 + expected.max(1, keepdims=True)))
    # σ+² σ−² = 1 (eq. 15), σ− computed from its own formula on moderate τ.
    m = tt < 1e4
    sm2 = 1 + tt / 2 - np.sqrt(tt**2 + 4 * tt) / 2
    np.testing.assert_allclose((sp**2 * sm2)[m], 1.0, rtol=1e-9)


def test_proposition_6(poses):
    """Eigenvectors (e_z, ζ+ e_y), (−e_y, ζ+ e_z), (0, t), (t, 0), (e_z, ζ− e_y),
    (−e_y, ζ− e_z) with ζ+ = 1/σ+ and ζ− = −σ+; the last two belong to σ+⁻²
    (printed: σ+²)."""
    R, t = poses
    keep = np.linalg.norm(np.asarray(t), axis=1) > 1e-3  # e_x = t/τ needs τ > 0
    R, t = R[keep], t[keep]
    E = vgem(R, t)
    EEt = np.asarray(E @ jnp.swapaxes(E, 1, 2))
    G, sp = (np.asarray(a) for a in vframe(t))
    ey, ez = G[:, :, 1], G[:, :, 2]
    tau = np.linalg.norm(np.asarray(t), axis=1)
    tt = tau**2
    zp = (sp**2 - 1 - tt) / tau  # eq. (17)
    zm = ((1 / sp**2) - 1 - tt) / tau
    np.testing.assert_allclose(zp, 1 / sp, rtol=1e-6)
    np.testing.assert_allclose(zm, -sp, rtol=1e-6)
    zp, zm = 1 / sp, -sp
    o = np.zeros_like(ey)
    tv = np.asarray(t)
    u = [
        np.concatenate([ez, zp[:, None] * ey], 1),
        np.concatenate([-ey, zp[:, None] * ez], 1),
        np.concatenate([o, tv], 1),
        np.concatenate([tv, o], 1),
        np.concatenate([ez, zm[:, None] * ey], 1),
        np.concatenate([-ey, zm[:, None] * ez], 1),
    ]
    lam = [sp**2, sp**2, 1 + 0 * sp, 1 + 0 * sp, sp**-2, sp**-2]
    for ui, li in zip(u, lam):
        lhs = np.einsum("nij,nj->ni", EEt, ui)
        scale = np.abs(EEt).max((1, 2)) * np.abs(ui).max(1)
        err = np.abs(lhs - li[:, None] * ui).max(1) / scale
        assert err.max() < 1e-13
    # The misprint: u5 with eigenvalue σ+².
    lhs = np.einsum("nij,nj->ni", EEt, u[4])
    assert np.all(np.abs(lhs - (sp**2)[:, None] * u[4]).max(1) > 1e-3)
    U = np.stack(u, 2)
    gram = U.transpose(0, 2, 1) @ U
    off = gram - np.einsum("nii->ni", gram)[:, :, None] * np.eye(6)
    assert np.abs(off).max() / (1 + gram.max()) < 1e-10


def test_theorem_1(poses):
    R, t = poses
    w, U = veigh(t)
    E = vgem(R, t)
    EEt = E @ jnp.swapaxes(E, 1, 2)
    assert rel((U * w[:, None, :]) @ jnp.swapaxes(U, 1, 2), EEt) < tol(E.dtype)
    assert rel(jnp.swapaxes(U, 1, 2) @ U, jnp.broadcast_to(jnp.eye(6), U.shape)) < 1e-13
    assert np.all(np.diff(np.asarray(w), axis=1) <= 0)  # descending, ≥ (equal at t = 0)
    np.testing.assert_allclose(np.linalg.det(np.asarray(U)), -1.0, rtol=1e-12)


def test_proposition_7():
    """Any σ+ ≥ 1 and Γ ∈ SO(3): U = diag(Γ, Γ) K and Σ² are the eigendecomposition of
    𝓔𝓔ᵀ for t = (σ+² − 1)/σ+ γ1, and tᵀt = (σ+² − 1)²/σ+² (eq. 32)."""
    rng = np.random.default_rng(1)
    sps = jnp.asarray(np.concatenate([[1.0, 1 + 1e-12, 1e3], 1 + rng.exponential(2, 20)]))
    Gs = jax.vmap(gj.so3_exp)(jnp.asarray(rng.normal(size=(sps.shape[0], 3))))

    def check(sp, G):
        t = (sp**2 - 1) / sp * G[:, 0]
        Z = jnp.zeros((3, 3))
        U = jnp.block([[G, Z], [Z, G]]) @ _K(sp)
        S2 = jnp.stack([sp, sp, 1.0, 1.0, 1 / sp, 1 / sp]) ** 2
        EEt = gj.gem_matrix(jnp.eye(3), t) @ gj.gem_matrix(jnp.eye(3), t).T
        return (
            jnp.abs((U * S2[None]) @ U.T - EEt).max() / (1 + jnp.abs(EEt).max()),
            jnp.abs(U.T @ U - jnp.eye(6)).max(),
            (t @ t - (sp**2 - 1) ** 2 / sp**2) / (1 + t @ t),
        )

    e1, e2, e3 = jax.vmap(check)(sps, Gs)
    assert np.max(e1) < 1e-12 and np.max(e2) < 1e-14 and np.max(np.abs(e3)) < 1e-12


def test_theorem_2(poses):
    R, t = poses
    U, S, Vt = vsvd(R, t)
    E = vgem(R, t)
    assert rel((U * S[:, None, :]) @ Vt, E) < tol(E.dtype)
    I6 = jnp.broadcast_to(jnp.eye(6), U.shape)
    assert rel(jnp.swapaxes(U, 1, 2) @ U, I6) < 1e-13
    assert rel(Vt @ jnp.swapaxes(Vt, 1, 2), I6) < 1e-13
    sp = vsp(t)
    assert rel(S, jnp.stack([sp, sp, 1 + 0 * sp, 1 + 0 * sp, 1 / sp, 1 / sp], 1)) < 1e-14
    # eq. (41): 𝓔ᵀ u_i = σ_i v_i, and the corrected v3 = (Rᵀ γ1, 0), v4 = (0, Rᵀ γ1).
    lhs = jnp.swapaxes(E, 1, 2) @ U
    assert rel(lhs, jnp.swapaxes(Vt, 1, 2) * S[:, None, :]) < tol(E.dtype)
    G, _ = vframe(t)
    g1 = jnp.einsum("nji,nj->ni", R, G[:, :, 0])
    V = jnp.swapaxes(Vt, 1, 2)
    assert rel(V[:, :3, 2], g1) < 1e-13 and rel(V[:, 3:, 3], g1) < 1e-13
    # the printed v3 = (0, Rᵀ γ1) fails
    assert np.all(np.abs(np.asarray(V[:, 3:, 2])).max(1) < 1e-13)
    dets = np.linalg.det(np.asarray(U)) * np.linalg.det(np.asarray(Vt))
    np.testing.assert_allclose(dets, -1.0, rtol=1e-12)


def _paper_product(sp, G, D, sign):
    """U Σ Vᵀ of Theorem 3 with Γ̃ᵀ = sign · [[0,0,0],[0,0,τ],[0,−τ,0]] Γᵀ (printed: +1)."""
    tau = sp - 1 / sp
    M = sign * jnp.array([[0.0, 0, 0], [0, 0, 1], [0, -1, 0]]) * tau
    Z = jnp.zeros((3, 3))
    S = jnp.stack([sp, sp, 1.0, 1.0, 1 / sp, 1 / sp])
    K = _K(sp)
    A = (K.T / S[:, None]) @ jnp.block([[M @ G.T, G.T], [G.T, Z]])
    Vt = A @ jnp.block([[D, Z], [Z, D]])
    U = jnp.block([[G, Z], [Z, G]]) @ K
    return (U * S[None]) @ Vt, Vt


def test_theorem_3(poses):
    R, t = poses
    from_params = jax.jit(jax.vmap(gj.from_svd_params))
    sp, G, D = jax.jit(jax.vmap(gj.svd_params))(R, t)
    E = vgem(R, t)
    assert rel(from_params(sp, G, D), E) < tol(E.dtype)
    R2, t2 = jax.jit(jax.vmap(gj.pose_from_svd_params))(sp, G, D)
    assert rel(R2, R) < 1e-14 and rel(t2, t) < 1e-14
    # Gauge φ of eq. (44): Γ Rx(φ) gives the same 𝓔.
    for phi in [0.3, np.pi / 2, 2.9]:
        Rx = gj.so3_exp(jnp.array([phi, 0.0, 0.0]))
        assert rel(from_params(sp, G @ Rx, D), E) < tol(E.dtype)
    # Random (σ+, Γ, Δ), including σ+ = 1: the product is a GEM with R = Δ, t = τγ1,
    # Vᵀ from eq. (43) is orthogonal; with the printed sign of Γ̃ it is 𝓔(Δ, −t).
    rng = np.random.default_rng(2)
    n = 16
    sps = jnp.asarray(np.concatenate([[1.0], 1 + rng.exponential(1, n - 1)]))
    exp = jax.jit(jax.vmap(gj.so3_exp))
    Gs = exp(jnp.asarray(rng.normal(size=(n, 3))))
    Ds = exp(jnp.asarray(rng.normal(size=(n, 3))))
    tt = (sps - 1 / sps)[:, None] * Gs[:, :, 0]
    Eg = vgem(Ds, tt)
    prod, Vt = jax.jit(jax.vmap(lambda a, b, c: _paper_product(a, b, c, -1.0)))(sps, Gs, Ds)
    assert rel(prod, Eg) < 1e-12
    assert rel(Vt @ jnp.swapaxes(Vt, 1, 2), jnp.broadcast_to(jnp.eye(6), Vt.shape)) < 1e-12
    printed, _ = jax.jit(jax.vmap(lambda a, b, c: _paper_product(a, b, c, 1.0)))(sps, Gs, Ds)
    assert rel(printed, vgem(Ds, -tt)) < 1e-12
    assert np.all(np.abs(np.asarray(printed - Eg))[1:].max(axis=(1, 2)) > 1e-6)

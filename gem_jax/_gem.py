"""The generalized essential matrix (GEM) and its closed-form decompositions.

``𝓔(R, t) = [[ [t]× R, R ], [R, 0]]`` (Pless 2003; paper eq. 2) with ``X2 = R X1 + t``
(frame 1 to frame 2), so that ``l2ᵀ 𝓔 l1 = 0`` for corresponding Plücker lines
``l1 = (d1, m1)`` in frame 1 and ``l2 = (d2, m2)`` in frame 2.

The eigen- and singular value decompositions follow Miraldo & Araujo, with the
errata listed in "The paper in code" (``docs/paper.md``, section Errata) corrected.
Write ``τ = ‖t‖``, ``σ+ = (τ + √(τ² + 4)) / 2`` (so ``σ+ − 1/σ+ = τ``),
``Γ = [γ1, γ2, γ3] ∈ SO(3)`` with
``γ1 = t / τ``, ``σ(1) = σ+ / √(1 + σ+²)`` and ``σ(2) = 1 / √(1 + σ+²)``.
At ``t = 0`` every singular value is 1 and ``U`` is not unique: ``γ1 = e1`` is used,
with finite gradients.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._errors import check_array
from ._linalg import mm
from ._so3 import frame_from_direction, safe_normalize, skew, vee


def _block(A, B, C, D):
    return jnp.block([[A, B], [C, D]])


def _blockdiag(A):
    Z = jnp.zeros_like(A)
    return _block(A, Z, Z, A)


def essential_matrix(R: Float[Array, "3 3"], t: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The central essential matrix ``E = [t]× R`` (paper eq. 1), ``d2ᵀ E d1 = 0``."""
    R = check_array(R, "R", (3, 3))
    t = check_array(t, "t", (3,))
    return skew(t) @ R


def gem_matrix(R: Float[Array, "3 3"], t: Float[Array, "3"]) -> Float[Array, "6 6"]:
    """Generalized essential matrix ``[[ [t]× R, R ], [R, 0]]`` (paper eq. 2).

    ``R`` (3, 3) rotation and ``t`` (3,) translation with ``X2 = R X1 + t``.
    """
    E = essential_matrix(R, t)
    return _block(E, R, R, jnp.zeros_like(R))


def gem_residuals(
    E: Float[Array, "6 6"], lines1: Float[Array, "n 6"], lines2: Float[Array, "n 6"]
) -> Float[Array, " n"]:
    """Algebraic residuals ``l2ᵀ 𝓔 l1`` of the generalized epipolar constraint (eq. 2)."""
    E = check_array(E, "E", (6, 6))
    lines1 = check_array(lines1, "lines1", (None, 6))
    lines2 = check_array(lines2, "lines2", (lines1.shape[0], 6))
    return jnp.einsum("ni,ij,nj->n", lines2, E, lines1)


def pose_from_gem(E: Float[Array, "6 6"]):
    """``(R, t)`` of an exact GEM: ``R`` from the off-diagonal blocks, ``t`` from
    ``[t]× = E11 Rᵀ``. For a matrix that is not a GEM use :func:`project_to_gem`."""
    E = check_array(E, "E", (6, 6))
    R = 0.5 * (E[:3, 3:] + E[3:, :3])
    return R, vee(E[:3, :3] @ R.T)


def sigma_plus(t: Float[Array, "3"]) -> Float[Array, ""]:
    """Largest singular value ``σ+ = (τ + √(τ² + 4)) / 2`` of ``𝓔`` (Proposition 5,
    eq. 13: ``σ+² = 1 + τ²/2 + √(τ⁴ + 4τ²)/2``), ``τ = ‖t‖``. Finite gradient at 0."""
    t = check_array(t, "t", (3,))
    _, tau = safe_normalize(t, jnp.zeros_like(t))
    return sigma_plus_of_norm(tau)


def sigma_plus_of_norm(tau):
    """``σ+ = (τ + √(τ² + 4)) / 2`` of ``τ = ‖t‖`` (a scalar array)."""
    return 0.5 * (tau + jnp.sqrt(tau * tau + 4.0))


def _sigmas(sp):
    """σ(1) = σ+/√(1+σ+²) and σ(2) = 1/√(1+σ+²) of Proposition 7 (no overflow)."""
    inv = 1.0 / sp
    s1 = 1.0 / jnp.sqrt(1.0 + inv * inv)
    s2 = inv * s1
    return s1, s2


def _K(sp):
    """The 6×6 matrix ``K`` of eq. (31), rebuilt: ``U = diag(Γ, Γ) K`` (Prop. 7).

    Columns are ``u_i`` in the basis ``(γ1, γ2, γ3, γ1, γ2, γ3)``:
    ``u1 = (σ1 γ3, σ2 γ2)``, ``u2 = (−σ1 γ2, σ2 γ3)``, ``u3 = (0, γ1)``,
    ``u4 = (γ1, 0)``, ``u5 = (σ2 γ3, −σ1 γ2)``, ``u6 = (−σ2 γ2, −σ1 γ3)``.
    """
    s1, s2 = _sigmas(sp)
    o, l = jnp.zeros_like(sp), jnp.ones_like(sp)
    rows = [
        [o, o, o, l, o, o],
        [o, -s1, o, o, o, -s2],
        [s1, o, o, o, s2, o],
        [o, o, l, o, o, o],
        [s2, o, o, o, -s1, o],
        [o, s2, o, o, o, -s1],
    ]
    return jnp.stack([jnp.stack(r) for r in rows])


def _L(sp):
    """Coordinates of ``V`` (Theorem 2, eqs. 35-40 corrected): ``V = diag(RᵀΓ, RᵀΓ) L``.

    ``v1 = (σ1 γ2', σ2 γ3')``, ``v2 = (σ1 γ3', −σ2 γ2')``, ``v3 = (γ1', 0)``,
    ``v4 = (0, γ1')``, ``v5 = (−σ2 γ2', σ1 γ3')``, ``v6 = (−σ2 γ3', −σ1 γ2')``,
    with ``γi' = Rᵀ γi``.
    """
    s1, s2 = _sigmas(sp)
    o, l = jnp.zeros_like(sp), jnp.ones_like(sp)
    rows = [
        [o, o, l, o, o, o],
        [s1, o, o, o, -s2, o],
        [o, s1, o, o, o, -s2],
        [o, o, o, l, o, o],
        [o, -s2, o, o, o, -s1],
        [s2, o, o, o, s1, o],
    ]
    return jnp.stack([jnp.stack(r) for r in rows])


def _spectrum(sp):
    inv = 1.0 / sp
    one = 1.0 + 0.0 * sp  # NaN propagates
    return jnp.stack([sp, sp, one, one, inv, inv])


def translation_frame(t: Float[Array, "3"]):
    """``(Γ, σ+)``: the rotation ``Γ`` with first column ``t/‖t‖`` (``e1`` at ``t = 0``)
    used by Theorems 1-3, and ``σ+``. NaN in ``t`` propagates."""
    t = check_array(t, "t", (3,))
    e1 = jnp.zeros_like(t).at[0].set(1.0)
    n, tau = safe_normalize(t, e1)
    return frame_from_direction(n), sigma_plus_of_norm(tau)


def gem_eigh(t: Float[Array, "3"]):
    """Theorem 1 / Proposition 7: eigendecomposition ``𝓔𝓔ᵀ = U diag(w) Uᵀ``.

    ``𝓔𝓔ᵀ = [[I − [t]×², [t]×], [−[t]×, I]]`` depends on ``t`` only (Proposition 4), so
    only ``t`` (3,) is taken. Returns ``w`` (6,) = ``(σ+², σ+², 1, 1, σ+⁻², σ+⁻²)``,
    descending, and orthogonal ``U = diag(Γ, Γ) K`` (6, 6) from the closed form.
    """
    Gamma, sp = translation_frame(t)
    return _spectrum(sp) ** 2, _blockdiag(Gamma) @ _K(sp)


def gem_svd(R: Float[Array, "3 3"], t: Float[Array, "3"]):
    """Theorem 2: closed-form SVD ``𝓔(R, t) = U diag(S) Vt``.

    ``U = diag(Γ, Γ) K`` (Theorem 1), ``S = (σ+, σ+, 1, 1, 1/σ+, 1/σ+)`` (eq. 34) and
    ``V = diag(RᵀΓ, RᵀΓ) L`` (eqs. 35-40, corrected). ``U`` and ``V`` are orthogonal
    with ``det U · det V = det 𝓔 = −1`` (see the errata for Proposition 3).
    """
    R = check_array(R, "R", (3, 3))
    Gamma, sp = translation_frame(t)
    U = _blockdiag(Gamma) @ _K(sp)
    V = _blockdiag(R.T @ Gamma) @ _L(sp)
    return U, _spectrum(sp), V.T


def svd_params(R: Float[Array, "3 3"], t: Float[Array, "3"]):
    """Theorem 3 / Proposition 7: ``(σ+, Γ, Δ)`` with ``t = (σ+ − 1/σ+) γ1`` and
    ``R = Δ``. ``Γ`` is one member of the gauge orbit ``Γ Rx(φ)`` (eq. 44)."""
    R = check_array(R, "R", (3, 3))
    Gamma, sp = translation_frame(t)
    return sp, Gamma, R


def _check_params(sigma_plus, Gamma, Delta):
    sigma_plus = check_array(sigma_plus, "sigma_plus", ())
    Gamma = check_array(Gamma, "Gamma", (3, 3))
    Delta = check_array(Delta, "Delta", (3, 3))
    return sigma_plus, Gamma, Delta


def pose_from_svd_params(sigma_plus, Gamma, Delta):
    """``(R, t) = (Δ, (σ+ − 1/σ+) γ1)`` (Theorem 3; Proposition 7, eq. 33)."""
    sigma_plus, Gamma, Delta = _check_params(sigma_plus, Gamma, Delta)
    return Delta, (sigma_plus - 1.0 / sigma_plus) * Gamma[:, 0]


def from_svd_params(
    sigma_plus: Float[Array, ""], Gamma: Float[Array, "3 3"], Delta: Float[Array, "3 3"]
) -> Float[Array, "6 6"]:
    """Theorem 3: the GEM with SVD parameters ``(σ+ ≥ 1, Γ, Δ ∈ SO(3))``, computed as
    the product ``U Σ Vᵀ`` of the paper's construction.

    ``U = diag(Γ, Γ) K`` (eq. 31), ``Σ`` (eq. 34) and ``Vᵀ = A diag(Δ, Δ)`` (eq. 43) with
    ``A = Σ⁻¹ Kᵀ [[Γ̃ᵀ, Γᵀ], [Γᵀ, 0]]`` (eq. 42) where, corrected,
    ``Γ̃ᵀ = [τ e1]× Γᵀ`` and ``τ = σ+ − 1/σ+``. Equals ``gem_matrix(Δ, τ γ1)``.
    """
    sigma_plus, Gamma, Delta = _check_params(sigma_plus, Gamma, Delta)
    tau = sigma_plus - 1.0 / sigma_plus
    e1 = jnp.zeros((3,), Gamma.dtype).at[0].set(1.0)
    Gt = skew(tau * e1) @ Gamma.T
    K = _K(sigma_plus)
    S = _spectrum(sigma_plus)
    A = (K.T / S[:, None]) @ _block(Gt, Gamma.T, Gamma.T, jnp.zeros_like(Gamma))
    U = _blockdiag(Gamma) @ K
    return (U * S[None, :]) @ (A @ _blockdiag(Delta))


def design_matrix(lines1, lines2):
    """Rows ``a_i`` (N, 18) with ``a_i · (vec E, vec R) = l2ᵀ [[E, R], [R, 0]] l1``
    (row-major ``vec``)."""
    d1, m1, d2, m2 = lines1[:, :3], lines1[:, 3:], lines2[:, :3], lines2[:, 3:]
    aE = jnp.einsum("ni,nj->nij", d2, d1).reshape(-1, 9)
    aR = (jnp.einsum("ni,nj->nij", d2, m1) + jnp.einsum("ni,nj->nij", m2, d1)).reshape(-1, 9)
    return jnp.concatenate([aE, aR], -1)


def pose_vector(R, t):
    """``x = (vec [t]×R, vec R)`` (18,), row-major: ``l2ᵀ 𝓔(R, t) l1 = a · x``."""
    return jnp.concatenate([mm(skew(t), R).reshape(-1), R.reshape(-1)])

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
    """The central essential matrix ``E = [t]× R`` (paper eq. 1).

    For a central camera that moves by ``X2 = R X1 + t`` (frame 1 to frame 2), the
    bearings ``d1`` (frame 1) and ``d2`` (frame 2) of one scene point satisfy
    ``d2ᵀ E d1 = 0``. It is the upper-left block of the generalized essential matrix
    [`gem_jax.gem_matrix`][]. Propositions 1 and 2 of the paper are properties of this
    matrix: ``E Eᵀ = −[t]×²`` depends on ``t`` only, the singular values are
    ``(‖t‖, ‖t‖, 0)``, ``det E = 0`` and ``2 E Eᵀ E = tr(E Eᵀ) E``.

    **Arguments:**

    - `R`: (3, 3) float rotation, frame 1 to frame 2.
    - `t`: (3,) float translation, the origin of frame 1 in frame 2, in any length unit.

    **Returns:**

    ``E`` (3, 3) float, in the length unit of `t`.

    Raises ``ValueError``, naming the argument, where `R` is not (3, 3) or `t` not (3,),
    or either is not floating point (``check_array``).
    """
    R = check_array(R, "R", (3, 3))
    t = check_array(t, "t", (3,))
    return skew(t) @ R


def gem_matrix(R: Float[Array, "3 3"], t: Float[Array, "3"]) -> Float[Array, "6 6"]:
    """The generalized essential matrix ``𝓔 = [[ [t]× R, R ], [R, 0]]`` (paper eq. 2).

    Pless's generalized epipolar constraint: for the pose ``X2 = R X1 + t`` (frame 1 to
    frame 2) and the Plücker lines ``l1 = (d1, m1)`` (frame 1) and ``l2 = (d2, m2)``
    (frame 2) of two rays through one scene point, ``l2ᵀ 𝓔 l1 = 0``. Rows and columns
    are ordered ``(d, m)``; the upper-left block is [`gem_jax.essential_matrix`][]. 𝓔
    has full rank and ``det 𝓔 = −1`` (Proposition 3 as corrected in "The paper in code",
    section Errata); its closed-form SVD is [`gem_jax.gem_svd`][].

    **Arguments:**

    - `R`: (3, 3) float rotation, frame 1 to frame 2.
    - `t`: (3,) float translation, the origin of frame 1 in frame 2, in the length unit
      of the lines' moments.

    **Returns:**

    ``𝓔`` (6, 6) float.

    Raises ``ValueError``, naming the argument, where `R` is not (3, 3) or `t` not (3,),
    or either is not floating point (``check_array``).
    """
    E = essential_matrix(R, t)
    return _block(E, R, R, jnp.zeros_like(R))


def gem_residuals(
    E: Float[Array, "6 6"], lines1: Float[Array, "n 6"], lines2: Float[Array, "n 6"]
) -> Float[Array, " n"]:
    """Algebraic residuals ``l2ᵀ 𝓔 l1`` of the generalized epipolar constraint (eq. 2).

    One residual per correspondence: zero where the line of frame 1, moved into frame 2,
    meets its partner (or is parallel to it). For unit directions the residual is a
    length, in the unit of the moments, and it depends on how each line is scaled. The
    estimators' costs are [`gem_jax.algebraic_residuals`][] (the same value from
    ``(R, t)``, without forming 𝓔) and [`gem_jax.geometric_residuals`][].

    **Arguments:**

    - `E`: (6, 6) float GEM, e.g. ``gem_matrix(R, t)`` ([`gem_jax.gem_matrix`][]); any
      6×6 matrix is accepted.
    - `lines1`: (N, 6) float Plücker lines ``(d, m)`` in frame 1.
    - `lines2`: (N, 6) float Plücker lines ``(d, m)`` in frame 2, ``lines2[i]`` the
      correspondence of ``lines1[i]``.

    **Returns:**

    (N,) float residuals.

    Raises ``ValueError``, naming the argument, where `E` is not (6, 6), `lines1` not
    (N, 6) or `lines2` not of the shape of `lines1`, or one of them is not floating
    point (``check_array``).
    """
    E = check_array(E, "E", (6, 6))
    lines1 = check_array(lines1, "lines1", (None, 6))
    lines2 = check_array(lines2, "lines2", (lines1.shape[0], 6))
    return jnp.einsum("ni,ij,nj->n", lines2, E, lines1)


def pose_from_gem(E: Float[Array, "6 6"]):
    """The pose ``(R, t)`` of an exact GEM, read from its blocks.

    ``R = (E12 + E21) / 2``, the mean of the two off-diagonal blocks, and ``t`` from
    ``[t]× = E11 Rᵀ`` (``E11 = [t]× R``, paper eq. 2), with ``X2 = R X1 + t``. Nothing
    is projected: the result is right only for an unscaled GEM ``gem_matrix(R, t)``. For
    a matrix that is not a GEM (a scaled or noisy estimate) use
    [`gem_jax.project_to_gem`][].

    **Arguments:**

    - `E`: (6, 6) float GEM, rows and columns ordered ``(d, m)``.

    **Returns:**

    A tuple ``(R, t)``: ``R`` (3, 3), frame 1 to frame 2 (not re-orthogonalized), and
    ``t`` (3,), the origin of frame 1 in frame 2.

    Raises ``ValueError``, naming the argument, where `E` is not (6, 6) or not floating
    point (``check_array``).
    """
    E = check_array(E, "E", (6, 6))
    R = 0.5 * (E[:3, 3:] + E[3:, :3])
    return R, vee(E[:3, :3] @ R.T)


def sigma_plus(t: Float[Array, "3"]) -> Float[Array, ""]:
    """The largest singular value ``σ+`` of ``𝓔(R, t)``, a function of ``‖t‖`` only.

    ``σ+ = (τ + √(τ² + 4)) / 2``, the closed form of Proposition 5, eq. 13:
    ``σ+² = 1 + τ²/2 + √(τ⁴ + 4τ²)/2``. So ``σ+ ≥ 1`` and ``σ+ − 1/σ+ = τ``; the
    singular values of 𝓔 are ``σ+, 1, 1/σ+``, each twice ([`gem_jax.gem_svd`][]). ``σ+``
    is not scale invariant: it depends on the length unit of `t`. The gradient is finite
    (zero) at ``t = 0``.

    **Arguments:**

    - `t`: (3,) float translation of ``X2 = R X1 + t``, the origin of frame 1 in frame
      2, in any length unit.

    **Returns:**

    ``σ+``, a float scalar ``()``, at least 1.

    Raises ``ValueError``, naming the argument, where `t` is not (3,) or not floating
    point (``check_array``).
    """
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
    """The translation's frame ``Γ`` and ``σ+``: the SVD parameters set by ``t``.

    ``Γ = [γ1, γ2, γ3]`` is a rotation whose first column is ``γ1 = t / ‖t‖``, built by
    [`gem_jax.frame_from_direction`][], which fixes the gauge ``Γ Rx(φ)`` of eq. (44);
    at ``t = 0``, where every direction serves, ``γ1 = e1`` and ``Γ = I``, with finite
    gradients. ``σ+`` is [`gem_jax.sigma_plus`][]. The closed forms of Theorems 1-3
    ([`gem_jax.gem_eigh`][], [`gem_jax.gem_svd`][], [`gem_jax.svd_params`][]) are built
    on these two. NaN in ``t`` propagates to both.

    **Arguments:**

    - `t`: (3,) float translation of ``X2 = R X1 + t``, the origin of frame 1 in frame
      2, in any length unit.

    **Returns:**

    A tuple ``(Γ, σ+)``: ``Γ`` (3, 3) float rotation, its columns in frame 2, and ``σ+``
    (a float scalar, at least 1).

    Raises ``ValueError``, naming the argument, where `t` is not (3,) or not floating
    point (``check_array``).
    """
    t = check_array(t, "t", (3,))
    e1 = jnp.zeros_like(t).at[0].set(1.0)
    n, tau = safe_normalize(t, e1)
    return frame_from_direction(n), sigma_plus_of_norm(tau)


def gem_eigh(t: Float[Array, "3"]):
    """Theorem 1 / Proposition 7: the eigendecomposition ``𝓔𝓔ᵀ = U diag(w) Uᵀ``.

    ``𝓔𝓔ᵀ = [[I − [t]×², [t]×], [−[t]×, I]]`` depends on ``t`` only (Proposition 4), so
    only ``t`` is taken. The eigenvalues are ``w = (σ+², σ+², 1, 1, σ+⁻², σ+⁻²)``,
    descending, and ``U = diag(Γ, Γ) K`` with ``(Γ, σ+)`` from
    [`gem_jax.translation_frame`][] and ``K`` the matrix of eq. (31) as corrected (the
    private ``_K``). With ``σ(1) = σ+ / √(1 + σ+²)`` and ``σ(2) = 1 / √(1 + σ+²)``, the
    columns ``u = (upper half, lower half)`` are ``u1 = (σ(1) γ3, σ(2) γ2)``,
    ``u2 = (−σ(1) γ2, σ(2) γ3)``, ``u3 = (0, γ1)``, ``u4 = (γ1, 0)``,
    ``u5 = (σ(2) γ3, −σ(1) γ2)`` and ``u6 = (−σ(2) γ2, −σ(1) γ3)``. ``U`` is orthogonal
    with ``det U = −1``. No LAPACK call; at ``t = 0``, where all six eigenvalues are 1,
    ``Γ = I`` and the gradients are finite.

    **Arguments:**

    - `t`: (3,) float translation of ``X2 = R X1 + t``, the origin of frame 1 in frame
      2, in any length unit.

    **Returns:**

    A tuple ``(w, U)``: ``w`` (6,) float eigenvalues, descending, and ``U`` (6, 6) float
    orthogonal, column ``i`` the eigenvector of ``w[i]``.

    Raises ``ValueError``, naming the argument, where `t` is not (3,) or not floating
    point (``check_array``).
    """
    Gamma, sp = translation_frame(t)
    return _spectrum(sp) ** 2, _blockdiag(Gamma) @ _K(sp)


def gem_svd(R: Float[Array, "3 3"], t: Float[Array, "3"]):
    """Theorem 2: the closed-form SVD ``𝓔(R, t) = U diag(S) Vt`` of the GEM.

    ``U = diag(Γ, Γ) K`` as in Theorem 1 ([`gem_jax.gem_eigh`][]), the singular values
    ``S = (σ+, σ+, 1, 1, 1/σ+, 1/σ+)`` (eq. 34), descending, and
    ``V = diag(RᵀΓ, RᵀΓ) L`` (eqs. 35-40, corrected), with ``(Γ, σ+)`` from
    [`gem_jax.translation_frame`][]. In the notation of [`gem_jax.gem_eigh`][] and with
    ``γi' = Rᵀ γi``, the columns of ``V`` are ``v1 = (σ(1) γ2', σ(2) γ3')``,
    ``v2 = (σ(1) γ3', −σ(2) γ2')``, ``v3 = (γ1', 0)``, ``v4 = (0, γ1')``,
    ``v5 = (−σ(2) γ2', σ(1) γ3')`` and ``v6 = (−σ(2) γ3', −σ(1) γ2')``. ``U`` and ``V``
    are orthogonal with ``det U · det V = det 𝓔 = −1`` (see the errata for
    Proposition 3), so they cannot both be rotations. No LAPACK call; at ``t = 0``,
    where all six singular values are 1, ``Γ = I`` and the gradients are finite.

    **Arguments:**

    - `R`: (3, 3) float rotation, frame 1 to frame 2.
    - `t`: (3,) float translation, the origin of frame 1 in frame 2, in any length unit.

    **Returns:**

    A tuple ``(U, S, Vt)``: ``U`` (6, 6) float orthogonal, ``S`` (6,) float singular
    values, descending, and ``Vt`` (6, 6) float, the transpose of the orthogonal ``V``;
    ``(U * S) @ Vt`` is ``gem_matrix(R, t)`` ([`gem_jax.gem_matrix`][]) to rounding.

    Raises ``ValueError``, naming the argument, where `R` is not (3, 3) or `t` not (3,),
    or either is not floating point (``check_array``).
    """
    R = check_array(R, "R", (3, 3))
    Gamma, sp = translation_frame(t)
    U = _blockdiag(Gamma) @ _K(sp)
    V = _blockdiag(R.T @ Gamma) @ _L(sp)
    return U, _spectrum(sp), V.T


def svd_params(R: Float[Array, "3 3"], t: Float[Array, "3"]):
    """Theorem 3 / Proposition 7: the SVD parameters ``(σ+, Γ, Δ)`` of ``(R, t)``.

    Theorem 3 writes every GEM as a product ``U Σ Vᵀ`` built from ``σ+ ≥ 1`` and
    ``Γ, Δ ∈ SO(3)``, with ``t = (σ+ − 1/σ+) γ1`` and ``R = Δ``. ``(Γ, σ+)`` come from
    [`gem_jax.translation_frame`][]; ``Γ`` is one member of the gauge orbit ``Γ Rx(φ)``
    (eq. 44), all of which give the same 𝓔. The inverse is
    [`gem_jax.pose_from_svd_params`][], the product [`gem_jax.from_svd_params`][];
    [`gem_jax.GEMPoint`][] holds the same three parameters.

    **Arguments:**

    - `R`: (3, 3) float rotation, frame 1 to frame 2.
    - `t`: (3,) float translation, the origin of frame 1 in frame 2, in any length unit.

    **Returns:**

    A tuple ``(σ+, Γ, Δ)``: ``σ+`` a float scalar (at least 1), ``Γ`` (3, 3) float
    rotation whose first column is ``t / ‖t‖`` in frame 2 (``e1`` at ``t = 0``), and
    ``Δ`` (3, 3), `R` itself.

    Raises ``ValueError``, naming the argument, where `R` is not (3, 3) or `t` not (3,),
    or either is not floating point (``check_array``).
    """
    R = check_array(R, "R", (3, 3))
    Gamma, sp = translation_frame(t)
    return sp, Gamma, R


def _check_params(sigma_plus, Gamma, Delta):
    sigma_plus = check_array(sigma_plus, "sigma_plus", ())
    Gamma = check_array(Gamma, "Gamma", (3, 3))
    Delta = check_array(Delta, "Delta", (3, 3))
    return sigma_plus, Gamma, Delta


def pose_from_svd_params(sigma_plus, Gamma, Delta):
    """The pose ``(R, t) = (Δ, (σ+ − 1/σ+) γ1)`` of the SVD parameters ``(σ+, Γ, Δ)``.

    The pose of Theorem 3 (Proposition 7, eq. 33), and the inverse of
    [`gem_jax.svd_params`][] for any member of the gauge orbit of ``Γ``: only its first
    column ``γ1`` is used. The pose maps frame 1 to frame 2, ``X2 = R X1 + t``.

    **Arguments:**

    - `sigma_plus`: () float, ``σ+ ≥ 1``, the largest singular value of the GEM
      ([`gem_jax.sigma_plus`][]).
    - `Gamma`: (3, 3) float rotation ``Γ``, whose first column is the direction of ``t``
      in frame 2.
    - `Delta`: (3, 3) float rotation ``Δ``, frame 1 to frame 2.

    **Returns:**

    A tuple ``(R, t)``: ``R = Δ`` (3, 3) and ``t`` (3,), of length ``σ+ − 1/σ+`` in the
    length unit ``σ+`` was computed in.

    Raises ``ValueError``, naming the argument, where `sigma_plus` is not a scalar,
    `Gamma` or `Delta` not (3, 3), or one of them is not floating point
    (``check_array``).
    """
    sigma_plus, Gamma, Delta = _check_params(sigma_plus, Gamma, Delta)
    return Delta, (sigma_plus - 1.0 / sigma_plus) * Gamma[:, 0]


def from_svd_params(
    sigma_plus: Float[Array, ""], Gamma: Float[Array, "3 3"], Delta: Float[Array, "3 3"]
) -> Float[Array, "6 6"]:
    """Theorem 3: the GEM with SVD parameters ``(σ+, Γ, Δ)``, as the product ``U Σ Vᵀ``.

    The product of the paper's construction: ``U = diag(Γ, Γ) K`` (eq. 31), ``Σ``
    (eq. 34) and ``Vᵀ = A diag(Δ, Δ)`` (eq. 43) with ``A = Σ⁻¹ Kᵀ [[Γ̃ᵀ, Γᵀ], [Γᵀ, 0]]``
    (eq. 42) where, corrected, ``Γ̃ᵀ = [τ e1]× Γᵀ`` and ``τ = σ+ − 1/σ+`` (with the
    printed sign the product is ``𝓔(Δ, −t)``). Equals ``gem_matrix(Δ, τ γ1)``
    ([`gem_jax.gem_matrix`][]) to rounding, for every ``Γ`` of the gauge orbit
    ``Γ Rx(φ)``; the inverse is [`gem_jax.svd_params`][].

    **Arguments:**

    - `sigma_plus`: () float, ``σ+ ≥ 1``, the largest singular value.
    - `Gamma`: (3, 3) float rotation ``Γ``, whose first column is the direction of ``t``
      in frame 2.
    - `Delta`: (3, 3) float rotation ``Δ = R``, frame 1 to frame 2.

    **Returns:**

    The GEM (6, 6) float, rows and columns ordered ``(d, m)``.

    Raises ``ValueError``, naming the argument, where `sigma_plus` is not a scalar,
    `Gamma` or `Delta` not (3, 3), or one of them is not floating point
    (``check_array``).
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

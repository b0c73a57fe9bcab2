"""The GEM manifold: points ``(σ+, Γ, Δ)`` (Theorem 3) with a gauge-free 6-dof chart.

Theorem 3 uses seven parameters (1 for σ+, 3 for Γ, 3 for Δ) for six degrees of
freedom: rotating ``Γ`` about its own first axis (angle φ, eq. 44) leaves ``𝓔``
unchanged. The chart used here removes that gauge. A tangent vector is
``xi = (xi_t, xi_R)`` (6,):

- ``xi_t`` (3,): a displacement of ``t = τ γ1`` written in the frame ``Γ``. Its first
  coordinate changes ``τ`` (hence σ+); the other two move ``γ1`` on the sphere
  (rotations of ``Γ`` about its own 2nd and 3rd axes, the gauge-free part of Γ);
- ``xi_R`` (3,): a rotation vector applied on the right of ``Δ``.

``retract`` gives ``t' = t + Γ xi_t`` and ``Δ' = Δ exp(xi_R)``, a chart that is smooth
and of full rank through ``t = 0`` (a polar chart ``(ρ, angles)`` is smooth there too
but loses rank 2, which breaks Gauss-Newton on pure rotations). The new ``Γ'`` is the
parallel transport of ``Γ`` (the minimal rotation taking ``γ1`` to ``γ1'``), so the
gauge never drifts.
"""

import equinox as eqx
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float

from ._errors import check_array
from ._gem import gem_matrix, pose_from_svd_params, sigma_plus_of_norm, svd_params
from ._so3 import nearest_rotation, rotation_between, safe_normalize, so3_exp, so3_log, vee
from ._linalg import mm


class GEMPoint(eqx.Module):
    """A GEM given by its SVD parameters ``(σ+, Γ, Δ)`` (Theorem 3).

    The pose is ``R = Δ`` and ``t = (σ+ − 1/σ+) γ1`` with ``X2 = R X1 + t`` (frame 1 to
    frame 2), ``γ1`` the first column of ``Γ``. Seven parameters for six degrees of
    freedom: rotating ``Γ`` about ``γ1`` (the gauge ``φ`` of eq. 44) leaves the GEM
    unchanged. [`gem_jax.retract`][] and [`gem_jax.local`][] give the points a
    gauge-free 6-dof chart. Made by ``GEMPoint.from_pose(R, t)``; an equinox module, so
    it passes through ``jax.jit`` and ``jax.vmap``.

    **Fields:**

    - `sigma_plus`: () float, ``σ+ ≥ 1``, the largest singular value of the GEM
      ([`gem_jax.sigma_plus`][]).
    - `Gamma`: (3, 3) float rotation ``Γ = [γ1, γ2, γ3]``, ``γ1`` the direction of ``t``
      in frame 2.
    - `Delta`: (3, 3) float rotation ``Δ = R``, frame 1 to frame 2.
    """

    sigma_plus: Float[Array, ""]
    Gamma: Float[Array, "3 3"]
    Delta: Float[Array, "3 3"]

    @classmethod
    def from_pose(cls, R: Float[Array, "3 3"], t: Float[Array, "3"]) -> "GEMPoint":
        """The point of the pose ``(R, t)``, ``X2 = R X1 + t``.

        Its parameters are those of [`gem_jax.svd_params`][].

        **Arguments:**

        - `R`: (3, 3) float rotation, frame 1 to frame 2.
        - `t`: (3,) float translation, the origin of frame 1 in frame 2, in any length
          unit.

        **Returns:**

        A [`gem_jax.GEMPoint`][].

        Raises ``ValueError``, naming the argument, where `R` is not (3, 3) or `t` not
        (3,) (``check_array``).
        """
        return cls(*svd_params(R, t))

    def to_pose(self):
        """The pose ``(R, t)`` of the point, ``X2 = R X1 + t``.

        Computed by [`gem_jax.pose_from_svd_params`][].

        **Returns:**

        A tuple ``(R, t)``: ``R`` (3, 3), frame 1 to frame 2, and ``t`` (3,), the origin
        of frame 1 in frame 2.
        """
        return pose_from_svd_params(self.sigma_plus, self.Gamma, self.Delta)

    def to_matrix(self) -> Float[Array, "6 6"]:
        """The 6×6 GEM of the point: ``gem_matrix(R, t)`` of its pose.

        Equal to ``from_svd_params(σ+, Γ, Δ)`` ([`gem_jax.from_svd_params`][]), computed
        directly with [`gem_jax.gem_matrix`][].

        **Returns:**

        The GEM (6, 6) float.
        """
        return gem_matrix(*self.to_pose())


def retract(point: GEMPoint, xi: Float[Array, "6"]) -> GEMPoint:
    """Move ``point`` along the tangent vector ``xi`` in the gauge-free chart.

    ``xi_t`` is a displacement of ``t = τ γ1`` written in the frame ``Γ`` (its first
    coordinate changes ``τ``, hence ``σ+``; the other two move ``γ1`` on the sphere) and
    ``xi_R`` a rotation vector applied on the right of ``Δ``: ``t' = t + Γ xi_t`` and
    ``Δ' = Δ exp(xi_R)``. The new ``Γ'`` is the parallel transport of ``Γ`` (the minimal
    rotation taking ``γ1`` to ``γ1'``, and a half-turn about its third axis where ``t``
    passed through the origin), so the gauge never drifts. The chart is smooth and of
    full rank through ``t = 0`` (a polar chart ``(ρ, angles)`` is smooth there too but
    loses rank 2, which breaks Gauss-Newton on pure rotations). The inverse is
    [`gem_jax.local`][].

    **Arguments:**

    - `point`: the [`gem_jax.GEMPoint`][] to move from.
    - `xi`: (6,) float tangent vector: ``xi_t = xi[:3]`` in the length unit of ``t``, in
      the frame ``Γ``, and ``xi_R = xi[3:]`` in radians, a rotation vector in frame 1
      (``R' = R exp([xi_R]×)``).

    **Returns:**

    The moved [`gem_jax.GEMPoint`][].

    Raises ``ValueError``, naming the argument, where `xi` is not (6,) or not floating
    point (``check_array``).
    """
    xi = check_array(xi, "xi", (6,))
    xi_t, xi_R = xi[:3], xi[3:]
    tau = point.sigma_plus - 1.0 / point.sigma_plus
    w = xi_t.at[0].add(tau)  # new t in the frame Γ
    sgn = jnp.where(w[0] >= 0, 1.0, -1.0).astype(w.dtype)
    e1 = jnp.zeros_like(w).at[0].set(1.0)
    u, tau_new = safe_normalize(sgn * w, e1)
    Gamma = point.Gamma @ rotation_between(e1, u)  # u[0] >= 0: well conditioned
    # Where t passed through the origin, the first axis flips: rotate Γ by π about γ3.
    flip = jnp.stack([sgn, sgn, jnp.ones_like(sgn)])
    Gamma = Gamma * flip[None, :]
    sp = sigma_plus_of_norm(tau_new)
    return GEMPoint(sp, Gamma, point.Delta @ so3_exp(xi_R))


def local(point: GEMPoint, other: GEMPoint) -> Float[Array, "6"]:
    """The tangent vector from ``point`` to ``other``, the inverse of ``retract``.

    The inverse of [`gem_jax.retract`][]: ``xi_t = Γᵀ (t' − t)``, the change of
    translation in the frame ``Γ`` of ``point``, and ``xi_R = log(ΔᵀΔ')``
    ([`gem_jax.so3_log`][]), so that ``retract(point, local(point, other)) == other``
    (as matrices: their ``Γ`` may differ by the gauge), for rotations ``ΔᵀΔ'`` of angle
    below π.

    **Arguments:**

    - `point`: the [`gem_jax.GEMPoint`][] at which the chart is taken.
    - `other`: the [`gem_jax.GEMPoint`][] to reach.

    **Returns:**

    ``xi`` (6,) float, ``(xi_t, xi_R)`` as in [`gem_jax.retract`][]: ``xi_t`` in the
    length unit of ``t``, ``xi_R`` in radians.

    Raises ``ValueError``, naming the field (`sigma_plus`, `Gamma`, `Delta`), where a
    field of either point has the wrong shape (``check_array``).
    """
    _, t = point.to_pose()
    _, t2 = other.to_pose()
    xi_t = point.Gamma.T @ (t2 - t)
    return jnp.concatenate([xi_t, so3_log(point.Delta.T @ other.Delta)])


def pose_retract(R, t, Gamma, xi):
    """The pose of [`gem_jax.retract`][] at ``(R, t)``, without rebuilding ``Γ'``.

    ``R' = R exp([xi_R]×)`` and ``t' = t + Γ xi_t`` with the frame ``Γ``: the chart the
    solvers differentiate. Differentiating through a [`gem_jax.GEMPoint`][] at exactly
    ``σ+ = 1`` loses the derivative of ``t``, whose norm/direction split is singular
    there; this form is linear in ``xi_t``.

    **Arguments:**

    - `R`: (3, 3) float rotation, frame 1 to frame 2.
    - `t`: (3,) float translation, the origin of frame 1 in frame 2.
    - `Gamma`: (3, 3) float frame in which ``xi_t`` is written, its columns in frame 2,
      e.g. ``Γ`` of [`gem_jax.translation_frame`][]`(t)`.
    - `xi`: (6,) float tangent vector: ``xi_t = xi[:3]`` in the length unit of `t`,
      ``xi_R = xi[3:]`` in radians (a rotation vector in frame 1).

    **Returns:**

    A tuple ``(R', t')``: (3, 3) and (3,) float.

    The shapes are not checked here.
    """
    return mm(R, so3_exp(xi[3:])), t + jnp.sum(Gamma * xi[None, :3], -1)


class GEMProjection(eqx.Module):
    """The result of [`gem_jax.project_to_gem`][]: ``scale * gem_matrix(R, t) ≈ M``.

    Unpacks as ``R, t, scale = project_to_gem(M)``.

    **Fields:**

    - `R`: (3, 3) float rotation of the nearest GEM, frame 1 to frame 2.
    - `t`: (3,) float translation of the nearest GEM, the origin of frame 1 in frame 2,
      in the length unit of the lines ``M`` was estimated from.
    - `scale`: () float, the scale ``s`` (of either sign) with ``M ≈ s 𝓔(R, t)``.
    - `distance`: () float, ``‖M − scale 𝓔(R, t)‖_F``.
    - `naive_distance`: () float, the same distance for the naive block projection, the
      start of the refinement; ``distance ≤ naive_distance``.
    """

    R: Float[Array, "3 3"]
    t: Float[Array, "3"]
    scale: Float[Array, ""]
    distance: Float[Array, ""]
    naive_distance: Float[Array, ""]

    def __iter__(self):  # allows ``R, t, scale = project_to_gem(M)``
        return iter((self.R, self.t, self.scale))


def _best_scale(M, R, t):
    """Optimal ``s`` for ``min_s ‖M − s 𝓔‖``: ``<M, 𝓔> / ‖𝓔‖²`` with
    ``‖𝓔‖² = Σ σi² = 2σ+² + 2 + 2σ+⁻² = 6 + 2τ²`` (Theorem 2)."""
    E = gem_matrix(R, t)
    return jnp.sum(M * E) / (6.0 + 2.0 * (t @ t)), E


def _naive_block_projection(M):
    """Rotation from the nearest rotation to ``±(M12 + M21)``, scale from those blocks,
    ``t`` from the skew part of ``M11 Rᵀ / scale``."""
    P = M[:3, 3:] + M[3:, :3]
    Rp, Rm = nearest_rotation(P), nearest_rotation(-P)
    cp, cm = jnp.sum(P * Rp), -jnp.sum(P * Rm)
    R = jnp.where(cp >= cm, Rp, Rm)
    s0 = jnp.maximum(cp, cm) / 6.0 * jnp.where(cp >= cm, 1.0, -1.0)
    s0 = jnp.where(s0 == 0, 1.0, s0)
    t = vee(M[:3, :3] @ R.T) / s0
    return R, t


def _projection_residual(xi, args):
    M, R0, t0, Gamma0 = args
    R, t = pose_retract(R0, t0, Gamma0, xi)
    s, E = _best_scale(M, R, t)
    return (M - s * E).reshape(-1)


def project_to_gem(M: Float[Array, "6 6"], *, max_steps: int = 20) -> GEMProjection:
    """The nearest scaled GEM to a 6×6 matrix in the Frobenius norm.

    Minimizes ``‖M − s 𝓔(R, t)‖_F`` over the scale ``s`` (either sign) and the pose,
    i.e. over the 6-dof manifold of Theorem 3 times a scale. The scale is eliminated in
    closed form (variable projection, with ``‖𝓔‖² = 6 + 2τ²`` from the spectrum of
    Theorem 2); the pose starts from the naive block projection (the rotation nearest to
    ``±(M12 + M21)``, ``t`` from the skew part of ``M11 Rᵀ``) and is refined by
    Gauss-Newton (optimistix) in the gauge-free chart of [`gem_jax.retract`][]. The
    better of the refined and the naive projection is returned, so the result is never
    farther from ``M`` than the naive block projection; on an exact scaled GEM it is
    exact. Unlike Miraldo & Cardoso (JMIV 2020), who pose the closest-GEM problem with
    the 33 quadratic constraints of the GEM recast as orthogonality constraints on
    Stiefel-type variables, this works in 6 unconstrained coordinates and also frees the
    scale, since a linear 17-point estimate ([`gem_jax.linear_17pt`][]) is only defined
    up to scale.

    To estimate a pose from lines, use [`gem_jax.constrained_17pt`][] rather than this
    projection of a linear estimate (the design notes give the reasons). Unlike the
    estimators, this calls ``jnp.linalg.svd`` (through [`gem_jax.nearest_rotation`][]).

    **Arguments:**

    - `M`: (6, 6) float matrix, e.g. a linear estimate of the GEM, of any scale and
      sign, rows and columns ordered ``(d, m)`` as in [`gem_jax.gem_matrix`][].
    - `max_steps`: keyword-only int, the most Gauss-Newton iterations (default 20). The
      tolerances are at float64's rounding, so float32 runs all of them.

    **Returns:**

    A [`gem_jax.GEMProjection`][].

    Raises ``ValueError``, naming the argument, where `M` is not (6, 6) or not floating
    point (``check_array``). There is no result code: where Gauss-Newton does not
    converge, or ends farther from ``M`` or non-finite, the naive projection is
    returned.
    """
    M = check_array(M, "M", (6, 6))
    R0, t0 = _naive_block_projection(M)
    Gamma0 = svd_params(R0, t0)[1]
    s_naive, E_naive = _best_scale(M, R0, t0)
    naive = jnp.sqrt(jnp.sum((M - s_naive * E_naive) ** 2))
    # Tolerances at float64's rounding, where Gauss-Newton converges in a few steps;
    # float32 never meets them and runs all `max_steps` (the result is still kept only
    # where it beats the naive projection).
    sol = optx.least_squares(
        _projection_residual,
        optx.GaussNewton(rtol=1e-10, atol=1e-12),
        jnp.zeros(6, M.dtype),
        args=(M, R0, t0, Gamma0),
        max_steps=max_steps,
        throw=False,
    )
    R, t = pose_retract(R0, t0, Gamma0, sol.value)
    s, E = _best_scale(M, R, t)
    dist = jnp.sqrt(jnp.sum((M - s * E) ** 2))
    better = jnp.isfinite(dist) & (dist <= naive)
    pick = lambda a, b: jnp.where(better, a, b)
    return GEMProjection(
        pick(R, R0), pick(t, t0), pick(s, s_naive), pick(dist, naive), naive
    )

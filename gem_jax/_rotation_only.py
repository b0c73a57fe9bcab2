"""A rig at rest: rays without parallax, explained by the rotation alone.

Locally central rays of a rig that does not move (``t = 0``, ``R = I`` up to the
noise) have no baseline: every camera's pivot baseline ``(R − I) c + t`` vanishes, and
with it the Sampson error of the generalized epipolar constraint, which is then
homogeneous of degree 0 in that baseline (``docs/reliability.md``). Such rays fix only
the rotation, ``d2 ≈ R d1``; the error of a pair is the angle at which its two rays
cross, over ``√2`` (two components of error, where the Sampson error has one).
"""

import functools

import jax
import jax.numpy as jnp

from ._linalg import cofactor3, det3, solve3
from ._so3 import skew, vee

# At rest the rotation-only cost is about 2-3.7 times the moving pose's Sampson cost
# (the crossing angle carries the noise of both bearings in two components; measured on
# 256 problems at 1 px, docs/reliability.md); a parallax above the noise adds to it.
REST_RATIO = 3.0


@functools.partial(jax.custom_jvp, nondiff_argnums=(1, 2))
def polar(M, steps, scaled=False):
    """The rotation factor of the polar decomposition of ``M`` (det > 0) by ``steps``
    Newton steps ``M ← (M + M⁻ᵀ) / 2`` (``M⁻ᵀ = cof(M) / det M``), each after scaling
    ``M`` to unit determinant where ``scaled`` (Higham's scaling, for a start far from
    orthogonal). Its derivative is that of the exact factor (``_polar_jvp``), not
    of the unrolled steps, whose linearization made the gradient of the robust
    estimator far slower to compile (``docs/gradients.md``)."""
    def step(_, M):
        if scaled:
            M = M / jnp.cbrt(det3(M))
        return 0.5 * (M + cofactor3(M) / det3(M))

    return jax.lax.fori_loop(0, steps, step, M)


@polar.defjvp
def _polar_jvp(steps, scaled, primals, tangents):
    """``M = R S`` with ``S`` symmetric positive definite: ``Rᵀ dM = Ω S + dS`` with
    ``Ω = Rᵀ dR = [ω]×``, whose skew part ``Ω S + S Ω = [(tr S I − S) ω]×`` gives
    ``ω = (tr S I − S)⁻¹ vee(Rᵀ dM − dMᵀ R)``."""
    (M,), (dM,) = primals, tangents
    R = polar(M, steps, scaled)
    S = R.T @ M
    S = 0.5 * (S + S.T)
    omega = solve3(jnp.trace(S) * jnp.eye(3, dtype=M.dtype) - S, 2.0 * vee(R.T @ dM))
    return R, R @ skew(omega)


def crossing_errors2(R, d1, d2):
    """Squared errors (N,) of the bearings ``d1``, ``d2`` (N, 3) explained by the
    rotation ``R`` alone: half the squared sine of the angle between ``R d1`` and
    ``d2`` (radians², to first order)."""
    x = jnp.cross(d1 @ R.T, d2)
    return 0.5 * jnp.sum(x * x, -1)


def fit_rotation(R, d1, d2, w):
    """The rotation that best aligns ``R d1`` with ``d2`` (N, 3) in the weights ``w``:
    the rotation factor of ``Σ w d2 d1ᵀ`` (least squares of ``‖d2 − R d1‖²``), or ``R``
    where that matrix is nearly singular (and no NaN in either's gradient)."""
    M = jnp.einsum("n,ni,nj->ij", w, d2, d1)
    # Nearly singular: the smallest singular value of M below about 1e-9 of the mean
    # (bearings all in one plane or along one direction), where its rotation factor is
    # set by rounding.
    good = det3(M) > 1e-9 * (jnp.abs(jnp.trace(M)) / 3) ** 3
    R1 = polar(jnp.where(good, M, R), 8, scaled=True)
    return jnp.where(good & jnp.all(jnp.isfinite(R1)), R1, R)


def about_meeting_point(cond, R):
    """The pose of a rig at rest that turns by ``R`` about the lines' meeting point, the
    centre ``c`` of the conditioning ``cond`` (``gem_jax._conditioning.Conditioning``):
    ``(R, c − R c)``, the same pose whatever the origin of the input (``t = 0`` would
    turn it about that origin)."""
    return cond.pose_from_conditioned(R, jnp.zeros(3, R.dtype))

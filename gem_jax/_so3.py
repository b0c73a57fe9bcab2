"""SO(3) helpers: skew matrices, exp/log maps, nearest rotation, orthonormal frames.

All functions act on one rotation (3, 3) or one vector (3,); batch with ``jax.vmap``.
Angles are in radians. Small-angle branches use the "double where" pattern so that
values *and* gradients stay finite at the identity.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._errors import check_array
from ._linalg import mm

# Below this squared angle the Taylor branches are used. Their truncation error is
# O(theta^6) < 1e-14 relative, so the same threshold serves float32 and float64.
_SMALL_SQ = 1e-4


def skew(v: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The cross-product matrix ``[v]×``: ``[v]× w = v × w`` (the paper's ``s``, eq. 1).

    ``[v]× = [[0, −v3, v2], [v3, 0, −v1], [−v2, v1, 0]]``, skew-symmetric; the inverse
    is [`gem_jax.vee`][].

    **Arguments:**

    - `v`: (3,) float vector, in any frame and unit.

    **Returns:**

    ``[v]×`` (3, 3) float.

    Raises ``ValueError``, naming the argument, where `v` is not (3,) or not floating
    point (``check_array``).
    """
    v = check_array(v, "v", (3,))
    x, y, z = v[0], v[1], v[2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y]), jnp.stack([z, o, -x]), jnp.stack([-y, x, o])]
    )


def vee(S: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """The vector of a matrix's skew-symmetric part: the inverse of [`gem_jax.skew`][].

    ``vee(S) = v`` with ``[v]× = (S − Sᵀ) / 2``, so that ``vee(skew(v)) = v``; for a
    rotation of angle ``θ`` about the unit axis ``n``, ``vee(R) = sin θ n``.

    **Arguments:**

    - `S`: (3, 3) float matrix.

    **Returns:**

    ``v`` (3,) float.

    Raises ``ValueError``, naming the argument, where `S` is not (3, 3) or not floating
    point (``check_array``).
    """
    S = check_array(S, "S", (3, 3))
    return 0.5 * jnp.stack([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


def safe_sqrt(x2):
    """sqrt with a zero gradient (not inf/NaN) at 0; NaN propagates."""
    pos = x2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x2, 1.0)), 0.0 * x2)


def so3_exp(w: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The rotation matrix ``exp([w]×)`` of a rotation vector ``w`` (axis times angle).

    Rodrigues' formula ``I + A [w]× + B [w]×²`` with ``θ = ‖w‖``, ``A = sin θ / θ`` and
    ``B = (1 − cos θ) / θ² = 2 sin²(θ/2) / θ²`` (no cancellation); below ``θ² = 10⁻⁴``,
    Taylor series of ``A`` and ``B`` (the "double where" pattern) keep values and
    gradients finite at the identity. The inverse is [`gem_jax.so3_log`][].

    **Arguments:**

    - `w`: (3,) float rotation vector: the unit axis times the angle in radians
      (right-handed about the axis).

    **Returns:**

    The rotation matrix (3, 3) float.

    Raises ``ValueError``, naming the argument, where `w` is not (3,) or not floating
    point (``check_array``).
    """
    w = check_array(w, "w", (3,))
    th2 = w @ w
    small = th2 < _SMALL_SQ
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0 + th2**2 / 120.0, jnp.sin(th) / th)
    b = jnp.where(
        small, 0.5 - th2 / 24.0 + th2**2 / 720.0, 2.0 * jnp.sin(0.5 * th) ** 2 / th2s
    )
    K = skew(w)
    return jnp.eye(3, dtype=w.dtype) + a * K + b * mm(K, K)


def so3_log(R: Float[Array, "3 3"]) -> Float[Array, "3"]:
    """The rotation vector ``w`` with ``so3_exp(w) = R`` and angle ``‖w‖ ∈ [0, π]``.

    The angle comes from ``atan2(sin θ, cos θ)`` (accurate everywhere). For
    ``cos θ > 0`` the axis is the skew part scaled by ``θ / sin θ`` (Taylor near 0);
    otherwise (towards π, where the skew part vanishes) the axis is read from the
    symmetric part ``(R + Rᵀ)/2 − cos θ I = (1 − cos θ) n nᵀ`` and its sign from the
    skew part. Values and gradients are finite at the identity and near π; at exactly π,
    ``w`` and ``−w`` are the same rotation and either may come back. The inverse of
    [`gem_jax.so3_exp`][].

    **Arguments:**

    - `R`: (3, 3) float rotation matrix (not checked to be orthogonal).

    **Returns:**

    ``w`` (3,) float: the unit axis times the angle in radians.

    Raises ``ValueError``, naming the argument, where `R` is not (3, 3) or not floating
    point (``check_array``).
    """
    R = check_array(R, "R", (3, 3))
    v = vee(R)  # sin θ n
    c = 0.5 * (jnp.trace(R) - 1.0)
    s2 = v @ v
    s = safe_sqrt(s2)
    th = jnp.arctan2(s, c)
    # Branch 1: cos θ > 0, w = v θ / sin θ.
    small = s2 < _SMALL_SQ
    ss = jnp.where(small, 1.0, s)
    ths = jnp.where(small, 1.0, th)
    # θ / sin θ as a series in s² = sin² θ: 1 + s²/6 + 3 s⁴/40.
    f = jnp.where(small, 1.0 + s2 / 6.0 + 3.0 * s2**2 / 40.0, ths / ss)
    w_near0 = f * v
    # Branch 2: cos θ <= 0.
    S = 0.5 * (R + R.T) - c * jnp.eye(3, dtype=R.dtype)
    k = jnp.argmax(jnp.diagonal(S))
    col = S[:, k]
    n = col / safe_sqrt(col @ col + jnp.where(c > 0, 1.0, 0.0))
    n = jnp.where(n @ v < 0, -n, n)
    w_far = th * n
    return jnp.where(c > 0, w_near0, w_far)


def rotation_angle(R: Float[Array, "3 3"]) -> Float[Array, ""]:
    """The angle of a rotation, in radians in [0, π].

    ``atan2(‖vee(R)‖, (tr R − 1) / 2) = atan2(sin θ, cos θ)``: accurate at every angle,
    unlike ``arccos`` near 0 and π. For the angle between two rotations pass ``R1ᵀ R2``.
    At the identity, where the angle has a kink, the gradient is zero (finite: fit for a
    training loss).

    **Arguments:**

    - `R`: (3, 3) float rotation matrix.

    **Returns:**

    The angle, a float scalar ``()`` in radians.

    Raises ``ValueError``, naming the argument, where `R` is not (3, 3) or not floating
    point (``check_array``).
    """
    R = check_array(R, "R", (3, 3))
    v = vee(R)
    return jnp.arctan2(safe_sqrt(v @ v), 0.5 * (jnp.trace(R) - 1.0))


def nearest_rotation(M: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """The rotation closest to ``M`` (Frobenius norm): ``U diag(1, 1, det UVᵀ) Vᵀ``.

    From the SVD ``M = U S Vᵀ`` (``jnp.linalg.svd``, a LAPACK call on CPU); the result
    has determinant +1 also where ``det M < 0``. Its derivative is undefined where ``M``
    has repeated singular values, so do not differentiate through this function there.

    **Arguments:**

    - `M`: (3, 3) float matrix.

    **Returns:**

    The rotation matrix (3, 3) float.

    Raises ``ValueError``, naming the argument, where `M` is not (3, 3) or not floating
    point (``check_array``).
    """
    M = check_array(M, "M", (3, 3))
    U, _, Vt = jnp.linalg.svd(M)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    d = jnp.where(d == 0, 1.0, d)
    return (U * jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d])[None, :]) @ Vt


def rotation_between(a: Float[Array, "3"], b: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The minimal rotation taking the unit vector ``a`` to the unit vector ``b``.

    ``I + [v]× + [v]×² / (1 + a·b)`` with ``v = a × b``: well conditioned for
    ``a·b ≥ −1/2``, singular at ``a·b = −1``.

    **Arguments:**

    - `a`, `b`: unit vectors (3,), in one frame.

    **Returns:**

    The rotation matrix (3, 3) with ``R a = b`` about the axis ``a × b``.
    """
    K = skew(jnp.cross(a, b))
    return jnp.eye(3, dtype=a.dtype) + K + (K @ K) / (1.0 + a @ b)


def frame_from_direction(n: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """A rotation ``Γ = [n, γ2, γ3]`` whose first column is the unit vector ``n``.

    ``Γ`` is the minimal rotation taking ``e1`` to ``n`` where ``n1 ≥ −1/2``, and the
    minimal rotation taking ``−e1`` to ``n`` composed with a half-turn about ``e3``
    elsewhere; it is smooth except on the circle ``n1 = −1/2`` (some discontinuity is
    unavoidable, by the hairy-ball theorem) and exactly ``I`` at ``n = e1``. This fixes
    the gauge ``φ`` of the paper's eq. (44) for a given direction;
    [`gem_jax.translation_frame`][] applies it to ``t / ‖t‖``.

    **Arguments:**

    - `n`: (3,) float unit vector, in any frame (not normalized here).

    **Returns:**

    ``Γ`` (3, 3) float rotation, its columns in the frame of `n`.

    Raises ``ValueError``, naming the argument, where `n` is not (3,) or not floating
    point (``check_array``).
    """
    n = check_array(n, "n", (3,))
    e1 = jnp.zeros_like(n).at[0].set(1.0)
    near = n[0] >= -0.5
    a = jnp.where(near, e1, -e1)
    G = rotation_between(a, n)
    flip = jnp.where(near, 1.0, -1.0).astype(n.dtype)
    return G * jnp.stack([flip, flip, jnp.ones_like(flip)])[None, :]


def safe_normalize(v: Float[Array, "3"], fallback: Float[Array, "3"]):
    """``(v / ‖v‖, ‖v‖)``; ``fallback`` where ``v = 0``, with finite gradients there.

    NaN in ``v`` propagates to both outputs (never replaced by the fallback).
    """
    n2 = v @ v
    pos = n2 > 0
    nrm = jnp.sqrt(jnp.where(pos, n2, 1.0))
    u = jnp.where(pos, v / nrm, fallback + 0.0 * n2)
    return u, jnp.where(pos, nrm, 0.0 * n2)

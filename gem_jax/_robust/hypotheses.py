"""Hypotheses of the robust estimator from its minimal samples ("5+1").

The correspondences between one camera of frame 1 (centre ``c_a``) and one camera of
frame 2 (centre ``c_b``) form a *central* two-view problem, ``d2ᵀ [b]× R d1 = 0`` with
the rig rotation ``R`` and the pair's baseline ``b = R c_a + t − c_b`` (directions in the
rig frames). Five of them give ``[b]× R`` by Nistér's five-point solver
(``gem_jax._fivept``, up to ten roots), each root two rotations in closed form (the
one that puts the five points in front of both cameras is kept), and a correspondence
of another camera pair fixes the metric length of ``b``, hence ``t``. PoseLib's
generalized relative pose samples the same "5+1"
(``GeneralizedRelativePoseEstimator::generate_models``); COLMAP's takes six
correspondences of any pairs (Stewénius' generalized six-point solver).
"""

import jax
import jax.numpy as jnp

from .. import _columns as V
from .._costs import behind
from .._linalg import cofactor3
from .._rotation_only import polar
from .._so3 import skew


def poses_from_essential(E):
    """The two rotations and the unit baseline of ``E ∝ [b]× R`` in closed form:
    ``b`` is ``E``'s left null vector (the largest cross product of two columns) and,
    with ``‖E‖_F = √2``, ``R = cof(E) ∓ [b]× E`` (Horn 1990; the sign of ``E`` only
    swaps the two), each polished by three Newton steps of the polar decomposition
    ``R ← (R + cof(R)/det R) / 2``. Returns ``(R (2, 3, 3), b (3,))``."""
    E = E * (jnp.sqrt(2.0) / jnp.linalg.norm(E))
    c = E.T
    xs = jnp.stack([jnp.cross(c[0], c[1]), jnp.cross(c[0], c[2]), jnp.cross(c[1], c[2])])
    b = xs[jnp.argmax(jnp.sum(xs * xs, -1))]
    b = b / jnp.linalg.norm(b)
    cof, bxE = cofactor3(E), skew(b) @ E
    Rs = jnp.stack([cof - bxE, cof + bxE])

    return jax.vmap(lambda R: polar(R, 3))(Rs), b


def depths_positive(R, B, d1, d2):
    """Number of correspondences (rows of ``d1``, ``d2``) triangulated in front of both
    cameras of the central pair ``λ2 d2 = λ1 R d1 + B``: ``behind`` with the
    pivots at the centres and no parallax margin."""
    zero = (jnp.zeros((), B.dtype),) * 3
    return jnp.sum(~behind(R, B, V.cols(d1), V.cols(d2), zero, zero, 0.0))


def hypotheses(E, d1, d2, ca, cb, l1j, l2j, has_other, floor):
    """``K`` poses from one five-point essential matrix ``E`` of a camera pair
    (centres ``ca`` in frame 1, ``cb`` in frame 2; its five bearings ``d1``, ``d2``
    (5, 3)) and ``K`` correspondences ``(l1j, l2j)`` (K, 6) of other pairs, each of
    which fixes the length of the baseline (unit length where there is none: the
    scale is then unobservable). ``E`` gives two rotations and a baseline direction up
    to sign; of the four, the one that puts most of the five points in front of both
    cameras is kept, and a scale correspondence that puts the baseline the other way
    round gives no hypothesis (NaN). A baseline length below ``floor`` is raised to
    it: where the scale is open (locally central rays of a rig that only translates)
    the scale correspondence gives a length of noise over noise, possibly so short
    that rounding in ``cb − R ca`` would set the direction of ``t`` (``docs/design.md``,
    "Straight motion")."""

    def translation(R, b, l1j, l2j):
        t0 = cb - R @ ca  # t = t0 + s b, the pair's baseline R ca + t − cb = s b
        g = jnp.cross(R @ l1j[:3], l2j[:3])
        h = l2j[:3] @ (R @ l1j[3:]) + l2j[3:] @ (R @ l1j[:3])
        den = g @ b
        s = -(g @ t0 + h) / jnp.where(den == 0, 1.0, den)
        s = jnp.where(has_other, jnp.where(s > 0, jnp.maximum(s, floor), jnp.nan), 1.0)
        return t0 + s * b

    Rs, b = poses_from_essential(E)
    Rs4, B4 = jnp.concatenate([Rs, Rs]), jnp.stack([b, b, -b, -b])
    cnt = jax.vmap(depths_positive, (0, 0, None, None))(Rs4, B4, d1, d2)
    i = jnp.argmax(cnt)
    R, b = Rs4[i], B4[i]
    ts = jax.vmap(translation, (None, None, 0, 0))(R, b, l1j, l2j)
    return jnp.broadcast_to(R, ts.shape[:1] + (3, 3)), ts

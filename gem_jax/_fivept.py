"""Nistér's five-point solver for the essential matrix (Nistér 2004, "An efficient
solution to the five-point relative pose problem", with the 3×3 polynomial matrix
``B(z)`` of its section 3.2), written for many hypotheses under ``jax.vmap``: no
LAPACK eigen-decomposition and no data-dependent shapes.

``d2ᵀ E d1 = 0`` for five correspondences leaves ``E = x X + y Y + z Z + W`` in the
4-dimensional null space; the cubic constraints ``det E = 0`` and
``2 E Eᵀ E − tr(E Eᵀ) E = 0`` give ten equations in the twenty monomials of
``(x, y, z)``; Gauss-Jordan elimination and ``⟨e⟩ − z⟨f⟩``, ``⟨g⟩ − z⟨h⟩``,
``⟨i⟩ − z⟨j⟩`` give ``B(z) (x, y, 1)ᵀ = 0`` whose determinant is the degree-10
polynomial in ``z``. Its real roots are bracketed on a grid of ``θ = arctan z``
(``q(θ) = cos¹⁰θ · n(tan θ)``, bounded) and refined by Newton's method safeguarded by
bisection inside each bracket: two roots closer
than the grid step (π/256 in θ) are missed, which costs a RANSAC loop an occasional
sample, never a wrong answer.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from . import _columns as V
from ._linalg import first_true, gauss_jordan, orthonormalize

_LIN = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)]  # x, y, z, 1
_QUAD = sorted({tuple(a + b for a, b in zip(p, q)) for p in _LIN for q in _LIN})
_CUBIC = [(3, 0, 0), (0, 3, 0), (2, 1, 0), (1, 2, 0), (2, 0, 1), (2, 0, 0), (0, 2, 1),
          (0, 2, 0), (1, 1, 1), (1, 1, 0), (1, 0, 2), (1, 0, 1), (1, 0, 0), (0, 1, 2),
          (0, 1, 1), (0, 1, 0), (0, 0, 3), (0, 0, 2), (0, 0, 1), (0, 0, 0)]  # Nistér's order


def _mul_table(a, b, c):
    T = np.zeros((len(a), len(b), len(c)))
    for (i, p), (j, q) in itertools.product(enumerate(a), enumerate(b)):
        T[i, j, c.index(tuple(u + v for u, v in zip(p, q)))] = 1.0
    return T


_LL = _mul_table(_LIN, _LIN, _QUAD)
_QL = _mul_table(_QUAD, _LIN, _CUBIC)
GRID = 256
ROOTS = 10


def null_basis(A, k):
    """``k`` orthonormal vectors (k, n) spanning the null space of ``A`` (m, n),
    ``m + k = n``: Gram-Schmidt on the rows (``gem_jax._linalg.orthonormalize``),
    then pivoted Gram-Schmidt on the columns of the null-space projector, each a loop
    of one compiled step. Elementwise arithmetic only, so cheap for many small
    systems under ``jax.vmap``."""
    Q = orthonormalize(A.T)
    P = jnp.eye(A.shape[1], dtype=A.dtype) - Q @ Q.T

    def column(i, PN):
        P, N = PN
        j = jnp.argmax(jnp.sum(P * P, 0))
        n = P[:, j] / jnp.linalg.norm(P[:, j])
        return P - jnp.outer(n, n @ P), N.at[i].set(n)

    return jax.lax.fori_loop(0, k, column, (P, jnp.zeros((k, A.shape[1]), A.dtype)))[1]


def _bz_index():
    """Flat indices into ``G`` (10, 10), with 100 for zero, of the coefficients
    (ascending in ``z``, five each) of ``B(z)``'s entries: row ``i`` is
    ``⟨e⟩ − z⟨f⟩``, ``⟨g⟩ − z⟨h⟩``, ``⟨i⟩ − z⟨j⟩``, its columns multiply ``x``,
    ``y`` and 1 (the tail of an eliminated row: columns 2..0, 5..3 and 9..6)."""
    parts = ([2, 1, 0], [5, 4, 3], [9, 8, 7, 6])
    plus, minus = np.full((3, 3, 5), 100), np.full((3, 3, 5), 100)
    for i, (r0, r1) in enumerate(((4, 5), (6, 7), (8, 9))):
        for j, cols in enumerate(parts):
            plus[i, j, :len(cols)] = [10 * r0 + c for c in cols]
            minus[i, j, 1:len(cols) + 1] = [10 * r1 + c for c in cols]
    return plus, minus


_BZ_PLUS, _BZ_MINUS = _bz_index()
# Products of polynomials of five coefficients: (a * b)_k = Σ a_i b_j T[i, j, k].
_POWERS = [(k,) for k in range(13)]  # monomials of one variable, z^0 .. z^12
_MUL5 = _mul_table(_POWERS[:5], _POWERS[:5], _POWERS[:9])
_MUL59 = _mul_table(_POWERS[:5], _POWERS[:9], _POWERS)


def _bz(G):
    """``B(z)`` (3, 3, 5): ascending coefficients of its entries (degree 3, 3, 4 in
    the columns), a fixed selection of the eliminated rows ``G`` (one gather)."""
    g = jnp.concatenate([G.reshape(-1), jnp.zeros((1,), G.dtype)])
    return g[_BZ_PLUS] - g[_BZ_MINUS]


def _det_poly(B):
    """``det B(z)``, degree 10 (11 ascending coefficients), by the first row's
    cofactors: the six products of the second and third rows' entries at once, then
    the three of the first row's with their minors."""
    i1, i2 = np.array([1, 2, 2, 0, 0, 1]), np.array([2, 1, 0, 2, 1, 0])
    P = jnp.einsum("si,sj,ijk->sk", B[1, i1], B[2, i2], jnp.asarray(_MUL5, B.dtype))
    minors = P[0::2] - P[1::2]  # (ly m1 − l1 my, l1 mx − lx m1, lx my − ly mx)
    T = jnp.einsum("si,sj,ijk->sk", B[0], minors, jnp.asarray(_MUL59, B.dtype))
    return jnp.sum(T, 0)[:11]


def _polyval(p, z):
    """Horner's rule for ascending coefficients ``p`` (..., m) at ``z`` (...);
    returns (value, derivative)."""
    v, dv = p[..., -1] + 0 * z, 0 * z
    for k in range(p.shape[-1] - 2, -1, -1):
        dv = dv * z + v
        v = v * z + p[..., k]
    return v, dv


_TH = np.linspace(-np.pi / 2, np.pi / 2, GRID + 1)
# q(θ_g) = Σ_k n_k sin^k θ_g cos^(10−k) θ_g = (_VQ @ n)_g on the fixed grid.
_VQ = np.sin(_TH)[:, None] ** np.arange(11) * np.cos(_TH)[:, None] ** (10 - np.arange(11))
with np.errstate(divide="ignore"):
    _ZB = np.tan(np.clip(_TH, -np.pi / 2 + 1e-9, np.pi / 2 - 1e-9))
    _WB = np.cos(_TH) / np.sin(_TH)  # cot; used for |θ| > π/4 only


def _real_roots(n, iters):
    """Up to ten real roots ``z`` of the degree-10 polynomial ``n`` and a validity
    mask: sign changes of ``cos¹⁰θ n(tan θ)`` on the fixed grid of ``θ`` (a constant
    matrix times ``n``), then ``iters`` steps of Newton's method safeguarded by
    bisection inside each bracket, in ``z`` for ``|z| ≤ 1`` and in ``w = 1/z`` (the
    reversed polynomial) beyond, so that every bracket is bounded."""
    dtype = n.dtype
    n = n / jnp.max(jnp.abs(n))
    q = jnp.asarray(_VQ, dtype) @ n
    change = (q[:-1] * q[1:]) < 0
    idx = first_true(change, ROOTS)
    valid = jnp.arange(ROOTS) < jnp.sum(change)
    th, zb, wb = (jnp.asarray(a, dtype) for a in (_TH, _ZB, _WB))
    use_w = jnp.abs(th[idx] + th[idx + 1]) > jnp.pi / 2
    p = jnp.where(use_w[:, None], n[::-1], n)
    lo = jnp.where(use_w, wb[idx + 1], zb[idx])
    hi = jnp.where(use_w, wb[idx], zb[idx + 1])
    slo = jnp.sign(jnp.where(use_w, q[idx + 1], q[idx]))

    def step(_, state):
        u, lo, hi = state
        v, dv = _polyval(p, u)
        left = slo * jnp.sign(v) <= 0  # the root is in [lo, u]
        hi = jnp.where(left, u, hi)
        lo = jnp.where(left, lo, u)
        un = u - v / jnp.where(dv == 0, 1.0, dv)
        return jnp.where((un >= lo) & (un <= hi), un, 0.5 * (lo + hi)), lo, hi

    # A loop of one compiled step: unrolled, XLA fused the steps into the consumers
    # of the roots and recomputed them there for every power of every root.
    u = jax.lax.fori_loop(0, iters, step, (0.5 * (lo + hi), lo, hi))[0]
    z = jnp.where(use_w, 1.0 / jnp.where(u == 0, jnp.finfo(dtype).tiny, u), u)
    return z, valid


def essentials(d1, d2):
    """Up to ten essential matrices ``E`` with ``d2ᵀ E d1 = 0`` for five unit bearings
    ``d1``, ``d2`` (5, 3): returns ``E`` (10, 3, 3) (unit Frobenius norm) and a mask of
    the valid ones (real roots)."""
    dtype = d1.dtype
    # A (5, 9): rows d2 ⊗ d1; built transposed, the layout the null basis reads (built
    # as rows, XLA transposed it in a copy kernel of its own).
    A = (d2.T[:, None, :] * d1.T[None, :, :]).reshape(9, 5).T
    X, Y, Z, W = null_basis(A, 4).reshape(4, 3, 3)
    Ep = jnp.stack([X, Y, Z, W], -1)  # (3, 3, 4) over (x, y, z, 1)
    LL, QL = jnp.asarray(_LL, dtype), jnp.asarray(_QL.reshape(40, 20), dtype)
    EEt = jnp.einsum("ikp,jkq,pqr->ijr", Ep, Ep, LL)
    tr = EEt[0, 0] + EEt[1, 1] + EEt[2, 2]
    # The cubic rows as products of quadratic (p) and linear (q) coefficients, all
    # ten multiplied out by one product with the table: det E (by the cofactors of
    # the first row) and 2 E Eᵀ E − tr(E Eᵀ) E.
    r1, r2 = (1, 2, 0), (2, 0, 1)
    C = (Ep[1, r1][:, :, None] * Ep[2, r2][:, None, :]
         - Ep[1, r2][:, :, None] * Ep[2, r1][:, None, :])  # (3, 4, 4)
    cof = jnp.einsum("jpq,pqr->jr", C, LL)
    det = jnp.einsum("jp,jq->pq", cof, Ep[0])
    T = (2 * jnp.einsum("ikp,kjq->ijpq", EEt, Ep)
         - tr[None, None, :, None] * Ep[:, :, None, :])
    M = jnp.concatenate([det.reshape(1, 40), T.reshape(9, 40)], 0) @ QL
    G = gauss_jordan(M)
    B = _bz(G)
    z, valid = _real_roots(_det_poly(B), iters=4)

    # (x, y, 1) ∝ the null vector of B(z): the largest cross product of two rows,
    # for all ten roots at once (selects, not gathers: cheaper under vmap).
    z2 = z * z  # the powers by products: `z ** k` is a call of pow each
    Bz = B @ jnp.stack([jnp.ones_like(z), z, z2, z2 * z, z2 * z2])  # (3, 3, 10)
    xs = [V.cross(Bz[0], Bz[1]), V.cross(Bz[0], Bz[2]), V.cross(Bz[1], Bz[2])]
    n2 = [sum(c * c for c in x) for x in xs]
    pick1 = n2[1] > n2[0]
    v = [jnp.where(pick1, b, a) for a, b in zip(xs[0], xs[1])]
    pick2 = n2[2] > jnp.maximum(n2[0], n2[1])
    v = [jnp.where(pick2, b, a) for a, b in zip(v, xs[2])]
    Es = (v[0][:, None, None] * X[None] + v[1][:, None, None] * Y[None]
          + v[2][:, None, None] * (z[:, None, None] * Z[None] + W[None]))
    Es = Es * jax.lax.rsqrt(jnp.sum(Es * Es, axis=(1, 2)))[:, None, None]
    valid = valid & jnp.all(jnp.isfinite(Es), axis=(1, 2))
    return Es, valid

"""Small dense linear algebra without LAPACK: determinants, solves and symmetric
eigendecompositions of fixed small sizes, written as elementwise operations.

Why: under ``jax.vmap`` on CPU, ``jnp.linalg.eigh``/``solve``/``det`` of a batch of
3×3..9×9 matrices are LAPACK custom calls that cost far more than their arithmetic,
and jaxlib 0.10's CPU LAPACK kernels split a batch over XLA's intra-op thread pool and
block waiting for the pieces: when as many independent batched LAPACK calls run at
once as the pool has threads, every thread waits and the process hangs
(``docs/design.md``, "No LAPACK inside the estimators"). Everything in the estimators' path uses these
instead.
"""

import jax
import jax.numpy as jnp
import numpy as np


def rsqrt(x):
    """``1/√x``; in float64 as ``√(1/x)`` (equal to within an ulp): XLA:CPU's float64
    ``rsqrt``, which its simplifier also makes of ``1/√x`` and ``y/√x``, is not
    vectorized and is slower than a square root and a division (``docs/design.md``;
    its float32 ``rsqrt`` is the faster)."""
    if x.dtype == jnp.float64:
        return jnp.sqrt(1.0 / x)
    return jax.lax.rsqrt(x)


def mm(A, B):
    """``A @ B`` for small matrices (..., n, k) and (..., k, m) as one product and a
    sum over ``k``, which XLA:CPU fuses with the operations around them (a dot is a
    kernel of its own there)."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def det3(A):
    """Determinant of a 3×3 matrix (cofactor expansion)."""
    a, b, c, d, e, f, g, h, i = jnp.unstack(A.reshape(9))
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def cofactor3(A):
    """The cofactor matrix of a 3×3 matrix (``adj(A)ᵀ``; ``det(A) A⁻ᵀ``): its columns
    are cross products of the columns of ``A``."""
    c0, c1, c2 = A[:, 0], A[:, 1], A[:, 2]
    return jnp.stack([jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1)], 1)


def solve3(A, b):
    """``A⁻¹ b`` for a 3×3 ``A`` by the adjugate (Cramer's rule)."""
    C = cofactor3(A)
    return (C.T @ b) / det3(A)


def gauss_jordan(M, pivot=True):
    """``M[:, :m]⁻¹ M[:, m:]`` for ``M`` (m, n) by Gauss-Jordan elimination
    (elementwise under ``jax.vmap``), its m steps rolled into one loop: one compiled
    step instead of m (the unrolled steps were the largest share of the estimators'
    kernels, at no gain in speed: ``docs/design.md``). ``pivot``: partial pivoting;
    without it (the cheaper form) ``M[:, :m]`` must be symmetric positive definite,
    for which elimination in order is stable (it is Cholesky's)."""
    m = M.shape[0]
    rows = jnp.arange(m)

    def step(k, M):
        if pivot:
            p = jnp.argmax(jnp.where(rows >= k, jnp.abs(M[:, k]), -1.0))
            perm = jnp.where(rows == k, p, jnp.where(rows == p, k, rows))
            M = M[perm]
        # Row k ← row k / pivot, every other row i ← row i − M[i, k] (row k / pivot).
        piv = M[k][None, :] / M[k, k]
        return jnp.where(rows[:, None] == k, piv, M - M[:, k][:, None] * piv)

    return jax.lax.fori_loop(0, m, step, M)[:, m:]


def first_true(mask, size):
    """The positions (``size``,) int32 of the first ``size`` true entries of the 1-D
    ``mask`` in increasing order, 0 past the last: ``jnp.nonzero(mask, size=size,
    fill_value=0)[0]`` without its scatter (on XLA:CPU a loop over every entry of
    the mask, a third of the five-point solver's time under ``jax.vmap``). The mask
    as 32-bit words; slot ``r`` is in the word where the running count of set bits
    passes ``r``, at the bit left after clearing that word's lower set bits."""
    n = mask.shape[0]
    words = -(-n // 32)
    m = jnp.zeros(words * 32, bool).at[:n].set(mask) if n % 32 else mask
    shifts = jnp.arange(32, dtype=jnp.uint32)
    w = jnp.sum(m.reshape(words, 32).astype(jnp.uint32) << shifts[None, :], axis=1, dtype=jnp.uint32)
    count = jax.lax.population_count(w).astype(jnp.int32)
    upto = jnp.cumsum(count) if words > 1 else count
    r = jnp.arange(size, dtype=jnp.int32)
    word = jnp.sum(upto[None, :] <= r[:, None], axis=1, dtype=jnp.int32)
    word_c = jnp.minimum(word, words - 1)
    onehot = jnp.arange(words)[None, :] == word_c[:, None]
    v = jnp.sum(jnp.where(onehot, w[None, :], jnp.uint32(0)), axis=1, dtype=jnp.uint32)
    k = r - jnp.sum(jnp.where(onehot, (upto - count)[None, :], 0), axis=1, dtype=jnp.int32)
    for j in range(min(size, 32) - 1):  # clear the k lower set bits
        v = jnp.where(j < k, v & (v - jnp.uint32(1)), v)
    low = v & (~v + jnp.uint32(1))
    bit = jax.lax.population_count(low - jnp.uint32(1)).astype(jnp.int32)
    return jnp.where(word < words, 32 * word_c + bit, 0)


def spd_solve(A, B):
    """``A⁻¹ B`` for a small symmetric positive definite ``A`` (n, n), ``B`` (n, k)."""
    return gauss_jordan(jnp.concatenate([A, B], 1), pivot=False)


def rounding_floor(D):
    """The diagonal added to a Gauss-Newton matrix with diagonal ``D`` before an
    unpivoted solve: ``10 ε D`` (relative to each entry: a weak direction, such as the
    scale of t at ~1e-6 of the largest entry, is not damped; ``docs/reliability.md``)
    plus ``ε² max(D)`` against an exactly zero column."""
    eps = jnp.finfo(D.dtype).eps
    return 10 * eps * D + eps * eps * jnp.max(D)


def factored(dtype):
    """Whether the algebraic stages work on QR factors instead of formed moment
    matrices: float32 and narrower (see ``qr_r``)."""
    return jnp.finfo(dtype).eps > 1e-10


def qr_r(M):
    """The triangular factor ``R`` (n, n) of a QR factorization of ``M`` (m, n)
    (``RᵀR = MᵀM``; zero rows are appended when m < n), by n Householder
    reflections on whole columns, unrolled (as one loop of masked steps it compiled
    faster but ran slower batched: ``docs/design.md``). Unlike forming
    ``MᵀM``, ``‖R x‖`` is computed without cancellation: with ``MᵀM`` nearly singular
    (the linear system of noisy correspondences: smallest eigenvalue ~1e-6 of the
    largest) ``xᵀ MᵀM x`` loses ~6 digits to rounding, all of float32's."""
    m, n = M.shape
    if m < n:
        M = jnp.concatenate([M, jnp.zeros((n - m, n), M.dtype)], 0)
    tiny = jnp.finfo(M.dtype).tiny
    for j in range(n):
        x = M[j:, j]
        nx = jnp.sqrt(x @ x)
        v = x.at[0].add(jnp.where(x[0] >= 0, nx, -nx))
        Mj, s = M[j:, j:], 2.0 / jnp.maximum(v @ v, tiny)
        M = M.at[j:, j:].set(Mj - s * v[:, None] * (v @ Mj)[None, :])
    return jnp.triu(M[:n])


def inverse(A):
    """``A⁻¹`` for a small square ``A`` (n, n) (``gauss_jordan``). Used as
    ``inverse(A) @ b`` where ``b`` carries tangents, so that the result is linear in
    them (transposable)."""
    return gauss_jordan(jnp.concatenate([A, jnp.eye(A.shape[0], dtype=A.dtype)], 1))


def _rotation(app, aqq, apq):
    """``(c, s)`` of the Jacobi rotation that zeroes ``apq``, in a form whose
    derivative stays finite where ``apq`` is already zero:
    ``t = 2 apq sgn(d) / (|d| + sqrt(d² + 4 apq²))``, ``d = aqq − app``."""
    d = aqq - app
    r2 = d * d + 4 * apq * apq
    zero = r2 == 0
    r = jnp.sqrt(jnp.where(zero, 1.0, r2))
    sgn = jnp.where(d >= 0, 1.0, -1.0)
    t = jnp.where(zero, 0.0, 2 * apq * sgn / jnp.where(zero, 1.0, jnp.abs(d) + r))
    c = rsqrt(1 + t * t)
    return c, t * c


def _round_robin(m):
    """Partners (m−1, m) of the circle-method schedule for even ``m``: in every
    round each index is paired with one other, and over the m−1 rounds with every
    other exactly once; ``first`` (m−1, m): the index is the smaller of its pair."""
    idx = list(range(m))
    partner = np.zeros((m - 1, m), np.int32)
    for r in range(m - 1):
        for i in range(m // 2):
            a, b = idx[i], idx[m - 1 - i]
            partner[r, a], partner[r, b] = b, a
        idx = [idx[0], idx[-1]] + idx[1:-1]
    first = np.arange(m)[None, :] < partner
    return partner, first


def eigh(A, sweeps=None):
    """Eigenvalues (ascending) and eigenvectors (columns) of a small symmetric ``A``
    (n, n) by Jacobi sweeps: ``A = V diag(w) Vᵀ``. Each sweep runs n−1 rounds (n
    padded to even) of n/2 disjoint rotations applied at once (round-robin order),
    so a round is a few elementwise operations and gathers. Jacobi computes the small
    eigenvalues of a positive semi-definite matrix to high relative accuracy, which
    is what the near-null spaces of the linear estimate need. ``sweeps`` defaults to
    enough for float64 at n ≤ 10 (5 up to n = 3, else 7; convergence is
    quadratic)."""
    n = A.shape[0]
    dtype = A.dtype
    if sweeps is None:
        sweeps = 5 if n <= 3 else 7
    m = n + n % 2
    partner, first = _round_robin(m)
    partner, first = jnp.asarray(partner), jnp.asarray(first)
    A = 0.5 * (A + A.T)
    A = jnp.pad(A, ((0, m - n), (0, m - n)))
    rows = jnp.arange(m)

    def body(i, AV):
        A, V = AV
        r = i % (m - 1)
        pk, fk = partner[r], first[r]
        dg = jnp.diagonal(A)
        app = jnp.where(fk, dg, dg[pk])
        aqq = jnp.where(fk, dg[pk], dg)
        # Both members of a pair must compute the same rotation: symmetrize apq
        # (rounding makes A[p, q] and A[q, p] differ in their last bits).
        c, s = _rotation(app, aqq, 0.5 * (A[rows, pk] + A[pk, rows]))
        s = jnp.where(fk, -s, s)
        # rows k ← c_k row k + σ_k s_k row partner(k), then the same for columns.
        A = c[:, None] * A + s[:, None] * A[pk]
        A = A * c[None, :] + A[:, pk] * s[None, :]
        V = V * c[None, :] + V[:, pk] * s[None, :]
        return A, V

    D, V = jax.lax.fori_loop(0, sweeps * (m - 1), body, (A, jnp.eye(m, dtype=dtype)))
    w = jnp.diagonal(D)[:n]
    V = V[:n, :n]
    # Ascending order without a sort (a sort keeps XLA:CPU from compiling the
    # loop around it as one kernel): the rank of w[i] is the number of entries
    # before it, ties broken by index; then a one-hot permutation.
    i, j = jnp.arange(n)[:, None], jnp.arange(n)[None, :]
    rank = jnp.sum((w[None, :] < w[:, None]) | ((w[None, :] == w[:, None]) & (j < i)), 1)
    onehot = rank[:, None] == jnp.arange(n)[None, :]  # [i, r]
    return (jnp.sum(jnp.where(onehot, w[:, None], 0.0), 0),
            jnp.sum(jnp.where(onehot[None], V[:, :, None], 0.0), 1))


def orthonormalize(X):
    """Orthonormal columns spanning those of ``X`` (n, k): Gram-Schmidt, each column
    projected out of the previous ones twice ("twice is enough"), one loop over the
    columns."""
    tiny = jnp.finfo(X.dtype).tiny
    k = X.shape[1]

    def column(j, Q):
        Qj = jnp.where(jnp.arange(k)[None, :] < j, Q, 0.0)  # the columns done
        v = Q[:, j]
        for _ in range(2):
            v = v - Qj @ (Qj.T @ v)
        return Q.at[:, j].set(v / jnp.maximum(jnp.sqrt(v @ v), tiny))

    return jax.lax.fori_loop(0, k, column, X)


def _start(n, k):
    """A fixed start subspace (n, k) in general position."""
    X = np.random.default_rng(20261214).normal(size=(n, k))
    return np.linalg.qr(X)[0]


def smallest_eigh(A, k, iters=3, factor=None):
    """The ``k`` smallest eigenvalues (ascending) and their eigenvectors (columns) of a
    small symmetric positive semi-definite ``A`` (n, n), and ``trace(A)`` (a scale
    between ``λ_max`` and ``n λ_max``).

    Shifted inverse subspace iteration: ``X ← orth((A + δI)⁻¹ X)`` from a fixed start,
    ``iters`` times, then Rayleigh-Ritz (``eigh`` of the k×k ``XᵀAX``). The i-th
    vector converges by ``(λ_i + δ)/(λ_{k+1} + δ)`` per iteration, so the near-null
    directions the linear estimate needs converge in one or two iterations; a Ritz
    value is never below its eigenvalue, so a rank test ``λ_i ≤ tol`` on them never
    reports a large eigenvalue as null. ``δ = 100 n ε trace(A)`` keeps the
    elimination positive definite; one n×n inverse and ``iters`` n×n×k products, no
    iteration to convergence (cf. ``eigh``'s 7 Jacobi sweeps).

    ``factor``: an upper triangular ``F`` with ``FᵀF = A`` (a QR factor). Then the
    iteration solves with ``F`` (two triangular solves, its diagonal moved away
    from zero by ``ε^¾ √trace A``: a shift of ``ε^1.5 trace A`` instead of ``δ``)
    and Rayleigh-Ritz uses ``(F X)ᵀ(F X)``, whose small eigenvalues carry an error of
    ``~ε² trace A`` instead of the ``~ε trace A`` of ``A`` formed: what float32 needs
    to tell a weak direction (``λ ~ 1e-6 trace A``) from a null one."""
    n, dtype = A.shape[0], A.dtype
    A = 0.5 * (A + A.T)
    scale = jnp.trace(A)
    eye = jnp.eye(n, dtype=dtype)
    shift = 100 * n * jnp.finfo(dtype).eps * scale + jnp.finfo(dtype).tiny
    if factor is None:
        Ainv = spd_solve(A + shift * eye, eye)
        step = lambda X: Ainv @ X
    else:
        d = jnp.diagonal(factor)
        tau = jnp.finfo(dtype).eps ** 0.75 * jnp.sqrt(scale) + jnp.finfo(dtype).tiny
        Fs = factor + jnp.diag(jnp.where(d >= 0, tau, -tau))
        step = lambda X: _solve_upper(Fs, _solve_upper(Fs, X, transpose=True))
    X = jax.lax.fori_loop(0, iters, lambda _, X: orthonormalize(step(X)),
                          jnp.asarray(_start(n, k), dtype))
    if factor is None:
        w, U = eigh(X.T @ A @ X)
    else:
        FX = factor @ X
        w, U = eigh(FX.T @ FX)
    return w, X @ U, scale


def _solve_upper(U, B, transpose=False):
    """``U⁻¹ B`` (or ``U⁻ᵀ B``) for an upper triangular ``U`` (n, n), ``B`` (n, k):
    substitution, unrolled."""
    n = U.shape[0]
    rows = [None] * n
    if transpose:  # forward substitution on the lower Uᵀ
        for i in range(n):
            acc = B[i]
            for j in range(i):
                acc = acc - U[j, i] * rows[j]
            rows[i] = acc / U[i, i]
    else:
        for i in range(n - 1, -1, -1):
            acc = B[i]
            for j in range(i + 1, n):
                acc = acc - U[i, j] * rows[j]
            rows[i] = acc / U[i, i]
    return jnp.stack(rows)

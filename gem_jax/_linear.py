"""The linear 17-point estimate of the GEM (Pless 2003; Li, Hartley & Kim 2008)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._jit import filter_jit
from ._errors import RESULTS, check_lines_pair, maybe_throw
from ._linalg import det3, eigh, factored, qr_r, smallest_eigh, solve3, spd_solve
from . import _columns as V
from ._so3 import frame_from_direction, rotation_angle, safe_normalize, skew
from ._conditioning import Conditioning, condition, is_central
from ._estimate import PoseEstimate, nan_if, no_estimate, prepare_lines
from ._gem import design_matrix, pose_vector


def axial_system(lines):
    """``(A, scale)`` for the test whether one line meets all ``lines``: the smallest
    singular value of the N×6 matrix ``Q = [m | d]``, whose null vector ``(a, m_a)`` is
    that line, vanishes. ``A`` (9, 9) is ``QᵀQ`` with ``trace(QᵀQ) I₃`` beside it (its
    three smallest eigenvalues are those of ``QᵀQ``), the size of the reduced system,
    so that both share one ``gem_jax._linalg.smallest_eigh``; see ``is_axial``."""
    Q = jnp.concatenate([lines[:, 3:], lines[:, :3]], -1)
    QQ = Q.T @ Q
    scale = jnp.trace(QQ)
    A = jnp.zeros((9, 9), lines.dtype).at[:6, :6].set(QQ).at[6:, 6:].set(
        scale * jnp.eye(3, dtype=lines.dtype))
    return A, scale


def is_axial(smallest, scale):
    """True when one line meets all the lines of ``axial_system`` (``smallest``:
    the least eigenvalue of its ``A``, ``scale`` its trace of ``QᵀQ``)."""
    return smallest <= 10 * jnp.finfo(scale.dtype).eps ** 0.75 * scale


def pairs_meet(lines1, lines2):
    """True when each ``lines1[i]`` meets ``lines2[i]`` overlaid in one frame (locally
    central data: both pass through the same camera centre). Then ``(0, I)`` solves
    the linear system; with an axial rig the system loses two more ranks (14)."""
    rec = jnp.sum(lines1[:, :3] * lines2[:, 3:] + lines1[:, 3:] * lines2[:, :3], -1)
    # Zero up to the rounding of the conditioned moments (a few ε times the input's
    # distance from the lines' meeting point in conditioned units): √ε / 100 leaves
    # that six orders of magnitude in float64, three in float32.
    return jnp.max(jnp.abs(rec)) <= jnp.sqrt(jnp.finfo(lines1.dtype).eps) * 1e-2


def _rotations_from_essential(E):
    """The two rotations of an essential matrix and the unit translation direction
    (Hartley & Zisserman, result 9.19), from an SVD ``E = U diag(σ1, σ2, 0) Vᵀ`` with
    ``det U = det V = +1`` built from the 3×3 eigendecomposition of ``EᵀE``
    (``u_i = E v_i / σ_i``, third columns by cross products): any such SVD gives the
    same pair of rotations, and a batched 3×3 ``eigh`` costs less than an ``svd``."""
    _, Vv = eigh(E.T @ E)  # ascending
    v1, v2 = Vv[:, 2], Vv[:, 1]
    e1 = jnp.zeros(3, E.dtype).at[0].set(1.0)
    u1, _ = safe_normalize(E @ v1, e1)
    Ev2 = E @ v2
    u2, _ = safe_normalize(Ev2 - u1 * (u1 @ Ev2), frame_from_direction(u1)[:, 1])
    U = jnp.stack([u1, u2, jnp.cross(u1, u2)], 1)
    Vt = jnp.stack([v1, v2, jnp.cross(v1, v2)], 0)
    W = jnp.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], E.dtype)
    return U @ W @ Vt, U @ W.T @ Vt, U[:, 2]


def _translation_basis(R):
    """``B`` (9, 3) with ``vec([t]× R) = B t`` (row-major ``vec``)."""
    eye = jnp.eye(3, dtype=R.dtype)
    return jnp.stack([(skew(eye[c]) @ R).reshape(-1) for c in range(3)], -1)


def translation_given_rotation(R, P):
    """Least-squares ``t`` given ``R``: the algebraic cost ``xᵀ P x`` with
    ``x = (vec [t]×R, vec R)`` is quadratic in ``t`` (the constraint is linear in
    ``t``), so ``t`` solves a 3×3 system built from the 18×18 moment matrix ``P``
    alone, with no pass over the correspondences. Returns ``(t, cost)``."""
    B = _translation_basis(R)
    r = R.reshape(-1)
    H = B.T @ P[:9, :9] @ B
    g = -B.T @ (P[:9, 9:] @ r)
    reg = jnp.finfo(H.dtype).eps * jnp.trace(H)
    t = solve3(H + reg * jnp.eye(3, dtype=H.dtype), g)
    x = jnp.concatenate([B @ t, r])
    return t, x @ P @ x


def _depth_votes(R, t, lines1, lines2):
    """Numbers of correspondences with positive depth in both frames (central rays)
    for ``(R, t)`` and for ``(R, −t)`` (which flips the sign of both depths)."""
    d1, d2 = V.cols(lines1[:, :3]), V.cols(lines2[:, :3])
    Rd1 = V.mv(R, d1)
    c = V.cross(Rd1, d2)
    tc = V.const(t)
    lam1 = -V.dot(V.cross(tc, d2), c)  # λ2 d2 = λ1 R d1 + t, times ‖c‖²
    lam2 = -V.dot(V.cross(tc, Rd1), c)
    return jnp.stack([jnp.sum((lam1 > 0) & (lam2 > 0)), jnp.sum((lam1 < 0) & (lam2 < 0))])


# A candidate's algebraic cost at most this share of trace P fits exactly (rounding:
# ~1e-16 on noise-free problems; 1 px of noise gives ~1e-6 on a moving rig); two such
# rotations more than this many radians apart are two poses. (At rest the baselines,
# and with them every candidate's cost, vanish whatever the noise: rotations within
# the noise of each other, ~1e-3 rad at 1 px, are one pose there.)
_EXACT = 1e3 * float(np.finfo(np.float64).eps)
_DISTINCT = 1e-2


def _real_cubic_roots(c):
    """Three real candidates for the roots of ``c0 + c1 x + c2 x² + c3 x³``
    (trigonometric / Cardano; a repeated candidate where only one root is real)."""
    c0, c1, c2, c3 = c[0], c[1], c[2], c[3]
    c3 = jnp.where(c3 == 0, jnp.finfo(c.dtype).tiny, c3)
    a, b, cc = c2 / c3, c1 / c3, c0 / c3
    Q = (a * a - 3 * b) / 9
    Rr = (2 * a**3 - 9 * a * b + 27 * cc) / 54
    three = Rr * Rr < Q**3
    Qs = jnp.where(three, Q, 1.0)
    th = jnp.arccos(jnp.clip(Rr / jnp.sqrt(Qs**3), -1.0, 1.0))
    k = jnp.arange(3, dtype=c.dtype)
    trig = -2 * jnp.sqrt(Qs) * jnp.cos((th + 2 * jnp.pi * k) / 3) - a / 3
    disc = jnp.where(three, 0.0, Rr * Rr - Q**3)
    A = -jnp.sign(Rr) * jnp.cbrt(jnp.abs(Rr) + jnp.sqrt(disc))
    B = jnp.where(A == 0, 0.0, Q / jnp.where(A == 0, 1.0, A))
    one = (A + B - a / 3) * jnp.ones(3, c.dtype)
    return jnp.where(three, trig, one)


def _essential_candidates(E1, E2):
    """``E1`` and the members ``E1 + λ E2`` with ``det = 0`` (unit norm)."""
    lam = np.array([-1.0, 0.0, 1.0, 2.0])
    dets = jax.vmap(lambda x: det3(E1 + x * E2))(jnp.asarray(lam, E1.dtype))
    # The cubic through the four values: the Vandermonde inverse is a constant.
    Vinv = np.linalg.inv(lam[:, None] ** np.arange(4)[None, :])
    coef = jnp.asarray(Vinv, E1.dtype) @ dets
    roots = _real_cubic_roots(coef)
    Es = jnp.concatenate([E1[None], E1[None] + roots[:, None, None] * E2[None]], 0)
    Es = Es / jnp.linalg.norm(Es, axis=(1, 2), keepdims=True)
    return jnp.where(jnp.all(jnp.isfinite(Es), axis=(1, 2), keepdims=True), Es, E1)


@filter_jit
def linear_17pt(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    weights: Float[Array, " n"] | None = None,
    *,
    throw: bool = True,
) -> PoseEstimate:
    """The unconstrained linear (17-point) estimate of the GEM and the pose from it.

    The generalized epipolar constraint ``l2ᵀ 𝓔 l1 = 0`` with
    ``𝓔 = [[E, R], [R, 0]]`` (the paper's eq. 2; Pless 2003) is linear in
    ``(vec E, vec R)``: one row of ``A (vec E, vec R) = 0`` (N × 18) per correspondence,
    built on conditioned lines (one similarity for both frames: the origin at the lines'
    least-squares meeting point, their RMS distance from it 1). Following Li, Hartley &
    Kim (CVPR 2008) ``R`` is eliminated, ``min ‖A_E e + A_R r‖`` over ``r`` (a slightly
    regularized solve), and ``e`` is the least eigenvector of the reduced 9×9 system
    with ``‖e‖ = 1``; this handles the 2-dimensional null space of locally central rigs,
    where ``(E, R) = (0, I)`` always solves the system. The pose: the two rotations of
    the essential matrix ``E`` (Hartley & Zisserman, result 9.19), for each ``t`` by
    linear least squares from the moments (metric), the rotation with the smaller
    algebraic residual kept. For central data (all lines of a frame through one point)
    the scale of ``t`` is unobservable: ``t`` comes from ``E`` as a direction, chosen
    with its rotation by positive depths. Poses map frame 1 to frame 2,
    ``X2 = R X1 + t``. A camera's locally central rays give at most 8 independent rows,
    so the system needs ``Σ_k min(n_k, 8) ≥ 16`` over the cameras ``k`` with ``n_k``
    rays. The start of [`gem_jax.constrained_17pt`][] and
    [`gem_jax.estimate_relative_pose`][].

    **Arguments:**

    - `lines1`: (N, 6) float Plücker lines ``(d, m)``, ``m = c × d``, in frame 1,
      ``N ≥ 17``, any unit of length (``t`` comes back in it); ``d`` need not be unit
      (directions are normalized, moments with them).
    - `lines2`: (N, 6) float, the corresponding lines in frame 2, the same unit.
    - `weights`: (N,) float, non-negative per-correspondence weights of the algebraic
      cost (default ones); weight 0 marks padding, so that ragged problems share one
      shape under ``jax.vmap``.
    - `throw`: ``True`` (default) raises ``equinox.EquinoxRuntimeError`` with the
      code's message where ``result`` is not ``successful``; ``False`` returns the
      code (per problem under ``jax.vmap``, so that one bad problem cannot abort a
      batch).

    **Returns:**

    A [`gem_jax.PoseEstimate`][]: ``R``, ``t`` the pose; ``matrix`` the unconstrained
    linear 6×6 (unit Frobenius norm, in the input coordinates, not in general a GEM);
    ``scale_observable`` False for central data, where ``t`` is a direction (the
    lines' meeting point ``c`` moved by a unit length, ``‖t + R c − c‖ = 1``);
    ``steps`` 0; ``cost`` the algebraic cost ``Σ w (l2ᵀ 𝓔(R, t) l1)²`` of the returned
    pose on the unit-direction input lines (length²).

    ``ValueError`` where `lines1` or `lines2` is not an (N, 6) floating-point array,
    their N differ or ``N < 17``, or `weights` is not (N,). Result codes
    ([`gem_jax.RESULTS`][]), each with a NaN pose: ``nonfinite_input`` (NaN or inf in
    the weights or in a line of nonzero weight); ``degenerate_lines`` (a zero-length
    direction); ``rank_deficient``, where the reduced system has three or more null
    directions (two or more for central data), for an axial rig with locally central
    correspondences (rank 14: the linear system cannot determine the pose; use a
    minimal solver or another start, then [`gem_jax.refine`][]), and where two
    candidate poses with rotations more than 0.01 rad apart both fit to rounding
    (locally central rays all but one of which come from two cameras: a turn about
    the line through their centres fits them too; the reliability notes);
    ``nonfinite_estimate`` (NaN or inf from finite input).

    Differentiable by plain autodiff through the unrolled linear algebra (the
    derivative of the computed iterates).
    """
    lines1, lines2, weights = check_lines_pair(lines1, lines2, weights)
    l1, l2, w, ok, code = prepare_lines(lines1, lines2, weights)
    out, _ = linear_core(l1, l2, w, ok, code, is_central(l1, l2))
    return maybe_throw(out, out.result, throw)


class LinearSystem(eqx.Module):
    """What the later stages reuse from the linear estimate: the conditioning, the
    conditioned lines and the 18×18 moment matrix ``P = Σ w a aᵀ`` of the rows of
    ``design_matrix`` on them (the algebraic cost of a pose is ``xᵀ P x`` with
    ``x = pose_vector(R, t_conditioned)``)."""

    cond: Conditioning
    lines1: Float[Array, "n 6"]
    lines2: Float[Array, "n 6"]
    P: Float[Array, "18 18"]
    # float32: F with FᵀF = P (a QR factor, columns permuted back to (vec E, vec R)),
    # what the algebraic stages use there (gem_jax._costs.moment_form); else None.
    F: Float[Array, "18 18"] | None = None


def linear_core(l1, l2, w, ok, code, central):
    """[`gem_jax.linear_17pt`][] on prepared lines (see ``prepare_lines``); returns the
    estimate (not thrown) and the ``LinearSystem``."""
    dtype = l1.dtype
    cond = condition(l1, l2, w)
    c1l, c2l = cond.lines(l1), cond.lines(l2)

    A = design_matrix(c1l, c2l)
    P = (A * w[:, None]).T @ A
    Pee, Per, Prr = P[:9, :9], P[:9, 9:], P[9:, 9:]
    # r minimizing ‖A_E e + A_R r‖ is −Z e, Z = Prr⁻¹ Perᵀ, regularized by
    # δ = ε trace P (+ the smallest normal number, for P = 0): Prr is singular for locally central data (A_R vec I = 0), and
    # zero up to rounding for central data, where Per is too.
    eps = jnp.finfo(dtype).eps
    delta = eps * jnp.trace(P) + jnp.finfo(dtype).tiny
    Z = spd_solve(Prr + delta * jnp.eye(9, dtype=dtype), Per.T)
    S = Pee - Per @ Z
    # The three smallest of S (s_scale = trace S), and in the same solve the axial test's.
    A_ax, ax_scale = axial_system(c1l)
    (sw, aw), (sV, _), (s_scale, _) = jax.vmap(lambda A: smallest_eigh(A, 3))(
        jnp.stack([S, A_ax]))
    E1, E2 = sV[:, 0].reshape(3, 3), sV[:, 1].reshape(3, 3)

    # Non-central: candidates E (the least eigenvector and, only where the reduced
    # system has a second near-null direction as for an axial rig, the essential
    # matrices in the span of the two least); two rotations each; t by least squares;
    # least residual wins. (Offering span members when the second direction is mere
    # noise was measured to over-fit: wrong rotations with lower residuals.)
    two_dim = sw[1] <= 100.0 * jnp.abs(sw[0]) + 10 * eps**0.75 * s_scale
    Es = jnp.where(two_dim, _essential_candidates(E1, E2), E1)
    Ra, Rb, tdirs = jax.vmap(_rotations_from_essential)(Es)
    Rs = jnp.concatenate([Ra, Rb], 0)

    ts, res = jax.vmap(translation_given_rotation, (0, None))(Rs, P)
    i = jnp.argmin(jnp.where(jnp.isfinite(res), res, jnp.inf))
    R_nc, t_nc = Rs[i], ts[i]
    # Two different rotations that both fit to rounding: the data admit both poses
    # exactly (locally central rays of which all but one come from two cameras: a
    # turn about the line through those two centres keeps both in place, zero
    # baselines, and the one other ray fixes its angle; docs/reliability.md).
    exact = res <= _EXACT * jnp.trace(P)
    turn = jax.vmap(lambda Rj: rotation_angle(Rj.T @ R_nc))(Rs)
    ambiguous = two_dim & exact[i] & jnp.any(exact & (turn > _DISTINCT))
    # Central: four (R, ±t̂) from the least eigenvector, chosen by positive depths.
    cands_R = jnp.stack([Ra[0], Ra[0], Rb[0], Rb[0]])
    cands_t = jnp.stack([tdirs[0], -tdirs[0], tdirs[0], -tdirs[0]])
    votes = jax.vmap(_depth_votes, (0, None, None, None))(
        cands_R[::2], tdirs[0], c1l, c2l).reshape(-1)
    best = jnp.argmax(votes)
    R = jnp.where(central, cands_R[best], R_nc)
    t_cond = jnp.where(central, cands_t[best], t_nc)
    _, t = cond.pose_from_conditioned(R, t_cond)  # k = 1 for central data

    r = -Z @ sV[:, 0]
    # The linear 6×6 in input coordinates, unit Frobenius norm.
    Rm = r.reshape(3, 3)
    M_cond = jnp.block([[E1, Rm], [Rm, jnp.zeros_like(Rm)]])
    T = cond.line_transform()
    M = T.T @ M_cond @ T
    M = M / jnp.linalg.norm(M)

    tol = 10 * eps**0.75
    null_dim = lambda lam, scale, tol: lam <= tol * jnp.maximum(scale, eps)
    # three null directions (two for central data)
    null_nc = null_dim(sw[2], s_scale, tol)
    if factored(dtype):
        # float32: the spectrum of S formed from P carries rounding and the ridge's
        # bias of ~1e3 ε trace S, as much as the third eigenvalue of valid weak
        # problems. The non-central rank test then uses the reduced system in factored
        # form, S' = F_EEᵀ F_EE from a QR factorization of the rows [A_R A_E] without
        # ridge: its Ritz values ‖F_EE x‖² are exact to the shift of the iteration,
        # ε^1.5 trace S, well below the tolerance 10 ε^1.25. Without the ridge, null
        # directions of A_R (locally central rows) are eliminated with the rest: one
        # direction, so by interlacing λ3(S') ≥ λ2(S) of the true S
        # (docs/reliability.md, "The rank test in factored form").
        F_RE = qr_r(jnp.concatenate([A[:, 9:], A[:, :9]], 1) * jnp.sqrt(w)[:, None])
        F_EE = F_RE[9:, 9:]
        fw, _, f_scale = smallest_eigh(F_EE.T @ F_EE, 4, factor=F_EE)
        null_nc = null_dim(fw[2], f_scale, 10 * eps**1.25)
    # The Schur complement of a PSD matrix is PSD: a clearly negative eigenvalue
    # means the elimination of R was ill-posed (e.g. one line repeated: rank 6);
    # valid problems stay above −4e-8 of the trace (float32). And when the reduced
    # system vanishes against the whole one (the E-part is explained by the R-part:
    # every frame-1 line the same, rank 6), its own spectrum is rounding noise and the
    # tests above, relative to its trace, can pass: on valid problems trace S / trace P
    # is ≥ 0.014 (docs/reliability.md, "Fuzzing").
    rank_def = jnp.where(central, null_dim(sw[1], s_scale, tol), null_nc) | (
        s_scale <= tol * jnp.trace(P)) | (
        sw[0] < -1e3 * eps * s_scale) | (
        ~central & is_axial(aw[0], ax_scale) & pairs_meet(c1l, c2l)) | (~central & ambiguous)
    code = RESULTS.where(ok & rank_def, RESULTS.rank_deficient, code)
    finite_out = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    code = RESULTS.where(ok & ~finite_out, RESULTS.nonfinite_estimate, code)
    bad = ~ok | no_estimate(code)
    # Residuals on conditioned lines are k times those on the input lines.
    x = pose_vector(R, t_cond)
    cost = x @ P @ x / cond.k**2
    out = PoseEstimate(
        nan_if(bad, R), nan_if(bad, t), code, nan_if(bad, M), ~central,
        jnp.asarray(0), nan_if(bad, cost),
    )
    F = jnp.concatenate([F_RE[:, 9:], F_RE[:, :9]], 1) if factored(dtype) else None
    return out, LinearSystem(cond, c1l, c2l, P, F)

"""The GEM-constrained 17-point estimate: the linear objective minimized over true
GEMs only, the (σ+, Γ, Δ) manifold of Theorem 3."""

from typing import Literal

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._jit import filter_jit
from ._errors import RESULTS, maybe_throw
from ._conditioning import is_central
from ._linear import linear_core
from ._estimate import check_input, finish
from ._solve import solve
from ._estimate import PoseEstimate


Objective = Literal["normalized", "algebraic"]


def check_objective(objective):
    if objective not in ("normalized", "algebraic"):
        raise ValueError(
            f"`objective` must be 'normalized' or 'algebraic', got {objective!r}.")


def constrained_core(l1, l2, w, ok, central, lin, system, *, max_steps,
                     objective="normalized"):
    """The constrained estimate from the linear one and its ``LinearSystem``."""
    return finish(*constrained_solve(l1, l2, w, ok, central, lin, system,
                                     max_steps=max_steps, objective=objective))


def constrained_solve(l1, l2, w, ok, central, lin, system, *, max_steps,
                      objective="normalized"):
    """The arguments of ``finish`` for ``constrained_core``: the pose is the
    last iterate also where the result code will make it NaN (a runaway scale)."""
    dtype = l1.dtype
    lin_ok = lin.result == RESULTS.successful
    R0 = jnp.where(lin_ok, lin.R, jnp.eye(3, dtype=dtype))
    # Without a linear estimate its code is returned; the start only has to keep the
    # iterations finite (the normalized objective is singular at t = 0).
    t0 = jnp.where(lin_ok, lin.t, jnp.ones(3, dtype))
    cond = system.cond
    Rc, tc = cond.pose_to_conditioned(R0, t0)
    R, t, res, steps, c, _ = solve(
        system.lines1, system.lines2, w, Rc, tc, cost=objective,
        solver="gauss_newton", max_steps=max_steps, central=central,
        P=system.P if system.F is None else system.F,
    )
    R, t = cond.pose_from_conditioned(R, t)
    code = RESULTS.where(lin_ok, res, lin.result)
    # Residuals on conditioned lines are k times those on the input lines; the
    # normalized objective is a ratio, the same in both.
    c = c / cond.k**2 if objective == "algebraic" else c
    return R, t, code, ok, central, steps, c


@filter_jit
def constrained_17pt(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    weights: Float[Array, " n"] | None = None,
    *,
    objective: Objective = "normalized",
    max_steps: int = 30,
    throw: bool = True,
) -> PoseEstimate:
    """The GEM-constrained linear estimate: the 17-point objective minimized over true
    GEMs only.

    Minimizes the linear 17-point objective, on the same conditioned lines as
    [`gem_jax.linear_17pt`][], over the (σ+, Γ, Δ) manifold of true GEMs (the paper's
    Theorem 3), by Gauss-Newton in the gauge-free 6-dimensional chart
    ([`gem_jax.pose_retract`][]) from the linear estimate. Poses map frame 1 to
    frame 2, ``X2 = R X1 + t``; the objectives, with ``p1_i``, ``p2_i`` the points
    where the two lines of pair i come closest (the camera centre for a locally central
    pair, one seen by the same camera in both frames):

    - ``"normalized"``: ``Σ w_i (l2ᵀ 𝓔 l1)² / mean_i ‖t + R p1_i − p2_i‖²`` on the
      conditioned lines, the algebraic objective over the mean squared pivot baseline.
      For a locally central pair the residual is ``d2ᵀ [b]× R d1`` with its camera's
      baseline ``b = t + R c − c``, so this scales the per-camera essential matrices to
      unit mean size, as the linear estimate fixes ``‖E‖ = 1``.
    - ``"algebraic"``: the plain ``Σ w_i (l2ᵀ 𝓔 l1)²`` (the paper's comparison). On
      locally central correspondences ``(R, t) = (I, 0)`` zeroes every residual
      whatever the noise, so noise pulls this estimate toward it (``‖t‖`` shrinks); the
      normalization vanishes there and removes that zero, while staying positive at a
      pure rotation ``(R ≠ I, t = 0)``.

    Both are ``xᵀ P x`` with the linear system's 18×18 moment matrix ``P`` (``x``
    scaled by the normalization, itself a quadratic in ``(R, t)`` from 3×3 moments of
    the pivots), so an iteration costs nothing per correspondence; in float32 they are
    evaluated as ``‖F x‖²`` with the QR factor ``F`` of the weighted design matrix
    (``xᵀ P x`` loses most of its digits to cancellation there). The design notes ("The
    constrained objective's normalization") compare the two.

    **Arguments:**

    - `lines1`: (N, 6) float Plücker lines ``(d, m)``, ``m = c × d``, in frame 1,
      ``N ≥ 17``, any unit of length (``t`` comes back in it); ``d`` need not be unit.
    - `lines2`: (N, 6) float, the corresponding lines in frame 2, the same unit.
    - `weights`: (N,) float, non-negative per-correspondence weights (default ones);
      weight 0 marks padding.
    - `objective`: ``"normalized"`` (default) or ``"algebraic"``, as above.
    - `max_steps`: int, the most Gauss-Newton iterations (default 30).
    - `throw`: ``True`` (default) raises ``equinox.EquinoxRuntimeError`` with the
      code's message where ``result`` is not ``successful``; ``False`` returns the
      code (per problem under ``jax.vmap``).

    **Returns:**

    A [`gem_jax.PoseEstimate`][]: ``R``, ``t`` the pose; ``matrix``
    ``gem_matrix(R, t)``; ``scale_observable`` False for central data (``‖t‖`` stays
    close to the linear estimate's); ``steps`` the Gauss-Newton iterations; ``cost`` the
    objective's value, for ``"algebraic"`` in the input coordinates (length²), for
    ``"normalized"`` a ratio, the same in any unit.

    ``ValueError`` for a bad `objective`, and where `lines1` or `lines2` is not an
    (N, 6) floating-point array, their N differ or ``N < 17``, or `weights` is not
    (N,). Result codes ([`gem_jax.RESULTS`][]): those of [`gem_jax.linear_17pt`][]
    (its failure is returned as is); ``nonlinear_max_steps_reached`` where
    `max_steps` iterations did not converge (the pose is the last iterate);
    ``scale_diverged`` where ``t`` ran off beyond 10⁶ times the size of the data (the
    correspondences do not fix the metric scale; [`gem_jax.estimate_relative_pose`][]
    hands the last iterate to its refinement, which returns the direction of ``t``);
    ``nonfinite_estimate``. Every
    failure but ``nonlinear_max_steps_reached`` comes with a NaN pose.

    Differentiable by the implicit function theorem at the minimum of the objective
    (with respect to the lines and weights; the linear start gets no gradient).
    """
    check_objective(objective)
    l1, l2, w, ok, code, _ = check_input(lines1, lines2, weights, None, None)
    central = is_central(l1, l2)
    lin, system = linear_core(l1, l2, w, ok, code, central)
    out = constrained_core(l1, l2, w, ok, central, lin, system, max_steps=max_steps,
                           objective=objective)
    return maybe_throw(out, out.result, throw)

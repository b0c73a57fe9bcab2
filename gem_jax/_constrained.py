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
    """The constrained estimate from the linear one and its :class:`LinearSystem`."""
    return finish(*constrained_solve(l1, l2, w, ok, central, lin, system,
                                     max_steps=max_steps, objective=objective))


def constrained_solve(l1, l2, w, ok, central, lin, system, *, max_steps,
                      objective="normalized"):
    """The arguments of :func:`finish` for :func:`constrained_core`: the pose is the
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
    """The GEM-constrained linear estimate.

    Minimizes the linear 17-point objective — on the same conditioned lines as
    :func:`linear_17pt` — over true GEMs only, i.e. over the (σ+, Γ, Δ) manifold
    (Theorem 3), by Gauss-Newton from the linear estimate. ``objective``:

    - ``"normalized"`` (default): ``Σ w_i (l2ᵀ 𝓔 l1)² / mean_i ‖t + R p1_i − p2_i‖²``
      on the conditioned lines, where ``p1_i``, ``p2_i`` are the points where the two
      lines of pair i come closest (the camera centre for locally central pairs): the
      algebraic objective divided by the mean squared pivot baseline. For locally
      central data each pair's residual is ``d2ᵀ [b]× R d1`` with its camera's
      baseline ``b = t + R c − c``, so this scales the per-camera essential matrices to
      unit mean size, as the linear estimate fixes ``‖E‖ = 1``.
    - ``"algebraic"``: the plain ``Σ w_i (l2ᵀ 𝓔 l1)²`` (the paper's comparison). For
      locally central correspondences (each point seen by the same camera in both
      frames) ``(R, t) = (I, 0)`` zeroes every residual whatever the noise, so this
      objective has an exact zero there and noise pulls the estimate toward it
      (``‖t‖`` shrinks). The normalization vanishes there and removes that zero,
      while staying positive at a pure rotation ``(R ≠ I, t = 0)`` (dividing by
      ``‖[t]× R‖²`` instead was measured to fail there).

    Both are ``xᵀ P x`` (``x`` scaled by the normalization, itself a quadratic in
    ``(R, t)`` from 3×3 moments of the pivots) with the linear system's 18×18 moment
    matrix, so the iterations cost nothing per correspondence; in float32 they are
    evaluated as ``‖F x‖²`` with the QR factor ``F`` of the weighted design matrix
    (``xᵀ P x`` there loses most of its digits to cancellation). ``cost``
    is the objective's value, in the input coordinates for ``"algebraic"``
    (the normalized one is the same in any units).

    Projecting the linear 6×6 onto the nearest GEM (:func:`gem_jax.project_to_gem`)
    instead was measured to make the estimate less accurate than the unconstrained
    one (``experiments/investigations/projection_start.py``), so it is not used.
    """
    check_objective(objective)
    l1, l2, w, ok, code, _ = check_input(lines1, lines2, weights, None, None)
    central = is_central(l1, l2)
    lin, system = linear_core(l1, l2, w, ok, code, central)
    out = constrained_core(l1, l2, w, ok, central, lin, system, max_steps=max_steps,
                           objective=objective)
    return maybe_throw(out, out.result, throw)

"""The GEM-constrained 17-point estimate: the linear objective minimized over true
GEMs only, the (σ+, Γ, Δ) manifold of Theorem 3."""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._errors import RESULTS, maybe_throw
from ._linear import is_central, linear_core
from ._refine import check_input, finish, solve
from ._solution import PoseEstimate


def constrained_core(l1, l2, w, ok, central, lin, system, *, max_steps):
    """The constrained estimate from the linear one and its :class:`LinearSystem`."""
    dtype = l1.dtype
    lin_ok = lin.result == RESULTS.successful
    R0 = jnp.where(lin_ok, lin.R, jnp.eye(3, dtype=dtype))
    t0 = jnp.where(lin_ok, lin.t, 0.0)
    cond = system.cond
    Rc, tc = cond.pose_to_conditioned(R0, t0)
    R, t, res, steps, c = solve(
        system.lines1, system.lines2, w, Rc, tc, cost="algebraic",
        solver="gauss_newton", max_steps=max_steps, central=central, P=system.P,
    )
    R, t = cond.pose_from_conditioned(R, t)
    code = RESULTS.where(lin_ok, res, lin.result)
    # Residuals on conditioned lines are k times those on the input lines.
    return finish(R, t, code, ok, central, steps, c / cond.k**2)


def constrained_17pt(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    weights: Float[Array, " n"] | None = None,
    *,
    max_steps: int = 30,
    throw: bool = True,
) -> PoseEstimate:
    """The GEM-constrained linear estimate.

    Minimizes the linear 17-point objective ``Σ w_i (l2ᵀ 𝓔 l1)²`` — on the same
    conditioned lines as :func:`linear_17pt` — over true GEMs only, i.e. over the
    (σ+, Γ, Δ) manifold (Theorem 3), by Gauss-Newton from the linear estimate. On a
    GEM the objective needs no normalization (the R blocks fix the scale). The
    objective is ``xᵀ P x`` with the linear system's 18×18 moment matrix, so the
    iterations cost nothing per correspondence. ``cost`` is reported in the input
    coordinates.

    Projecting the linear 6×6 onto the nearest GEM (:func:`gem_jax.project_to_gem`)
    instead was measured to make the estimate less accurate than the unconstrained
    one (``experiments/projection_start.py``), so it is not used.
    """
    l1, l2, w, ok, code, _ = check_input(lines1, lines2, weights, None, None)
    central = is_central(l1, l2)
    lin, system = linear_core(l1, l2, w, ok, code, central)
    out = constrained_core(l1, l2, w, ok, central, lin, system, max_steps=max_steps)
    return maybe_throw(out, out.result, throw)

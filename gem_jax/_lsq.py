"""A small dense Gauss-Newton / Levenberg-Marquardt for the 6-dof pose chart.

Why not optimistix here: its solvers take the N residuals and build the Jacobian by
forward-mode autodiff, then a QR factorization of the N×6 Jacobian, several times
dearer per iteration under ``jax.vmap``. The estimators instead hand over the 6×6
normal equations ``(cost, H, g)`` computed in closed form (``gem_jax._costs``),
solved here by unpivoted Gauss-Jordan elimination on whole rows
(``gem_jax._linalg.spd_solve``). optimistix solvers remain available through
``refine(..., solver=optx.LevenbergMarquardt(...))``.

Derivatives of the solution follow from the implicit function theorem at the optimum
(``at_solution``), as optimistix's ``ImplicitAdjoint`` does: the solver loop
itself is never differentiated.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp

from ._manifold import pose_retract
from ._linalg import inverse, rounding_floor, spd_solve
from ._so3 import skew


def tolerances(dtype):
    """``(step, cost)`` tolerances: converged when a step moves the rotation by less
    than ``step`` (rad) and ``t`` by less than ``step (1 + ‖t‖)``, or changes the cost
    by less than ``cost`` times its value: far below the statistical accuracy, and
    above the rounding floor of the dtype (float32 steps stall near 1e-5)."""
    return (1e-8, 1e-10) if jnp.dtype(dtype) == jnp.float64 else (2e-5, 1e-5)


class _State(eqx.Module):
    k: jax.Array
    R: jax.Array
    t: jax.Array
    cost: jax.Array
    H: jax.Array
    g: jax.Array
    lam: jax.Array
    done: jax.Array
    dx: jax.Array  # the last Gauss-Newton step (before extrapolation)


def minimize_pose(normal_eq, R0, t0, Gamma, *, max_steps, damped, gauge, extrapolate=False):
    """Minimize a sum of squares over poses in the chart ``t = t_k + Γ ξ_t``,
    ``R = R_k exp(ξ_R)`` ([`gem_jax.pose_retract`][]), re-centred at every iterate.

    ``normal_eq(R, t) -> (cost, H, g)``: the cost and its Gauss-Newton normal equations
    ``H = JᵀJ``, ``g = Jᵀr`` (6×6, 6) in chart coordinates at ``(R, t)``.
    ``damped=False``: Gauss-Newton (every step taken); ``True``: Levenberg-Marquardt
    (``H + λ diag H``, a step is kept only if the cost does not increase). ``gauge``
    (scalar) is added to ``H[0, 0]``: for central data it pins ``‖t‖`` (the first axis
    of ``Γ`` is ``t̂``), whose derivative vanishes.

    ``extrapolate`` (Gauss-Newton only): where two successive steps point the same way
    (cosine > 0.99) and shrink by a ratio ``ρ`` in (0.3, 0.95), linear convergence
    along one direction, the step is stretched to the limit of that geometric series,
    ``dx / (1 − ρ)``. Near degenerate motion (a rig at or near rest, whose locally
    central pairs' Sampson errors turn with the direction of a vanishing baseline:
    large second-order terms that ``JᵀJ`` lacks) Gauss-Newton converges only linearly,
    along one direction with a steady ratio (``docs/design.md``, "At rest").
    Quadratic convergence (``ρ`` ≪ 0.3) never triggers it.

    Returns ``(R, t, cost, steps, converged, H)``: converged when a kept step met
    ``tolerances`` within ``max_steps`` steps; ``H`` the Gauss-Newton matrix at
    ``(R, t)`` (chart axes ``Γ``, no damping or gauge).
    """
    dtype = t0.dtype
    tol, ftol = tolerances(dtype)
    pen = jnp.zeros(6, dtype).at[0].set(gauge)

    def solve(H, g, lam):
        # (A floor of 10 ε max(D) instead damped the scale of t in float32 to linear
        # convergence: ratio ~0.85 per step, 10-30 steps.)
        D = jnp.diagonal(H)
        reg = lam * D + pen + rounding_floor(D)
        return -spd_solve(H + jnp.diag(reg), g[:, None])[:, 0]

    # The start is evaluated by the loop's first pass (k = −1), so that ``normal_eq``
    # is traced, compiled and launched from one place: from H = I and g = 0 that pass
    # steps by exactly zero (``exp(0) = I``, ``t + Γ·0 = t``) and takes what it finds.
    inf = jnp.asarray(jnp.inf, dtype)
    # Levenberg-Marquardt's first damping, relative to diag H: small, as the starts
    # are closed-form estimates near the optimum, where the undamped step is right.
    lam0 = jnp.asarray(1e-4 if damped else 0.0, dtype)
    s0 = _State(jnp.asarray(-1), R0, t0, inf, jnp.eye(6, dtype=dtype), jnp.zeros(6, dtype),
                lam0, jnp.asarray(False), jnp.zeros(6, dtype))

    def body(s):
        first = s.k < 0
        dx = solve(s.H, s.g, s.lam)
        step = dx
        if extrapolate and not damped:
            n, n0 = jnp.linalg.norm(dx), jnp.linalg.norm(s.dx)
            rho = n / jnp.where(n0 > 0, n0, jnp.inf)
            cos = (dx @ s.dx) / jnp.where(n * n0 > 0, n * n0, jnp.inf)
            # Within ~8° (cosine 0.99) of the last step's direction; ρ > 0.3 leaves
            # quadratic convergence alone; ρ < 0.95 stretches a step at most 20×.
            line = (cos > 0.99) & (rho > 0.3) & (rho < 0.95)
            step = jnp.where(line, dx / (1 - jnp.where(line, rho, 0.0)), dx)
        R1, t1 = pose_retract(s.R, s.t, Gamma, step)
        c1, H1, g1 = normal_eq(R1, t1)
        finite = jnp.isfinite(c1) & jnp.all(jnp.isfinite(step))
        keep = first | (finite & (c1 <= s.cost)) if damped else jnp.asarray(True)
        small = (jnp.linalg.norm(dx[3:]) <= tol) & (
            jnp.linalg.norm(dx[:3]) <= tol * (1 + jnp.linalg.norm(s.t))
        )
        pick = lambda a, b: jnp.where(keep, a, b)
        if damped:
            # Marquardt's factors: λ ÷ 10 after a kept step, × 10 after a rejected one.
            # The floor 1e-9 (a negligible damping) keeps a run of kept steps from
            # shrinking λ so far that a rejection needs many ×10 to recover: nine to 1.
            lam = jnp.where(first, s.lam,
                            jnp.where(keep, jnp.maximum(s.lam * 0.1, 1e-9), s.lam * 10.0))
            # Above 1e8 a step is ~1e-8 of a gradient step scaled by diag H: no
            # decrease even for that is a minimum within rounding.
            stuck = s.lam > 1e8
        else:
            lam, stuck = s.lam, ~finite
        flat = jnp.abs(s.cost - c1) <= ftol * s.cost
        done = jnp.where(first, ~jnp.isfinite(c1), (keep & (small | flat)) | stuck)
        return _State(s.k + 1, pick(R1, s.R), pick(t1, s.t), pick(c1, s.cost),
                      pick(H1, s.H), pick(g1, s.g), lam, done, pick(dx, s.dx))

    s = jax.lax.while_loop(lambda s: (s.k < max_steps) & ~s.done, body, s0)
    converged = s.done & jnp.isfinite(s.cost)
    return s.R, s.t, s.cost, s.k, converged, s.H


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def at_solution(cost, R, t, Gamma, theta):
    """``(R, t)`` unchanged, with the derivative of the minimizer with respect to the
    data ``theta`` from the implicit function theorem.

    ``cost(xi, R, t, Γ, theta)`` (scalar) is the objective in the chart at the optimum
    ``(R, t)``, stationary at ``xi = 0``: ``dxi = −(∂²cost/∂xi²)⁻¹ ∂²cost/∂xi∂θ · dθ``
    (exact Hessian, not the Gauss-Newton one), then ``dR = R [dxi_R]×``,
    ``dt = Γ dxi_t``. Tangents of ``R``, ``t``, ``Γ`` are ignored: pass them through
    ``jax.lax.stop_gradient``. Meaningful where the solver converged."""
    return R, t


@at_solution.defjvp
def _at_solution_jvp(cost, primals, tangents):
    R, t, Gamma, theta = primals
    dtheta = tangents[3]
    xi0 = jnp.zeros(6, t.dtype)
    grad = lambda xi, th: jax.grad(cost)(xi, R, t, Gamma, th)
    H = jax.jacfwd(grad)(xi0, theta)
    _, b = jax.jvp(lambda th: grad(xi0, th), (theta,), (dtheta,))
    dxi = -(inverse(H) @ b)
    return (R, t), (R @ skew(dxi[3:]), Gamma @ dxi[:3])

"""The optimistix path of [`gem_jax.refine`][]: a LAPACK-free lineax solver and the
optimistix Gauss-Newton solver that ``solver="optimistix"`` stands for.

optimistix's Gauss-Newton and Dogleg solve each step with ``lx.AutoLinearSolver``
(QR for the N×6 Jacobian) and Levenberg-Marquardt with ``lx.QR``: batched LAPACK
``geqrf`` calls, which cost more than their arithmetic under ``jax.vmap`` on CPU and
which, in jaxlib 0.10, deadlock when as many run at once as XLA's pool has threads
(``docs/design.md``, "No LAPACK inside the estimators").
``NormalEquations`` forms ``AᵀA`` (6×6) and solves it by the unpivoted
Gauss-Jordan of ``gem_jax._linalg``, as the built-in solvers do; ``refine`` puts it
into an optimistix solver's descent in place of those two defaults.
"""

from typing import Any

import equinox as eqx
import jax
import jax.flatten_util as jfu
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from ._linalg import rounding_floor, spd_solve


class NormalEquations(lx.AbstractLinearSolver):
    """Least squares ``min ‖A x − b‖`` through the normal equations ``AᵀA x = Aᵀb``
    (``A`` materialized, m × n with m ≥ n, full column rank), solved by unpivoted
    Gauss-Jordan with the rounding floor of the built-in solvers. Squares the condition
    number: fine for the well-scaled 6-column pose Jacobians of [`gem_jax.refine`][], not a
    general-purpose solver."""

    def init(self, operator, options: dict[str, Any]):
        del options
        A = operator.as_matrix()
        H = A.T @ A
        H = H + jnp.diag(rounding_floor(jnp.diagonal(H)))
        return A, H, eqx.filter_eval_shape(lambda: operator.in_structure())

    def compute(self, state, vector, options: dict[str, Any]):
        del options
        A, H, in_struct = state
        b, _ = jfu.ravel_pytree(vector)
        x = spd_solve(H, (A.T @ b)[:, None])[:, 0]
        zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), in_struct)
        _, unravel = jfu.ravel_pytree(zeros)
        return unravel(x), lx.RESULTS.successful, {}

    def transpose(self, state, options: dict[str, Any]):
        raise NotImplementedError("NormalEquations has no transpose (forward solves only).")

    def conj(self, state, options: dict[str, Any]):
        return state, options

    def assume_full_rank(self):
        return True


def without_lapack(solver: optx.AbstractLeastSquaresSolver) -> optx.AbstractLeastSquaresSolver:
    """``solver`` with ``NormalEquations`` in place of its descent's default
    LAPACK-backed linear solver (``AutoLinearSolver`` or ``QR``); a linear solver the
    user chose is kept."""
    descent = getattr(solver, "descent", None)
    ls = getattr(descent, "linear_solver", None)
    if isinstance(ls, (lx.AutoLinearSolver, lx.QR)):
        return eqx.tree_at(lambda s: s.descent.linear_solver, solver, NormalEquations())
    return solver


def optimistix_gauss_newton(dtype=jnp.float64) -> optx.GaussNewton:
    """optimistix's Gauss-Newton solver, set up for the pose chart of
    [`gem_jax.refine`][]: the solver that ``solver="optimistix"`` stands for.

    An ``optx.GaussNewton(rtol=0, atol=...)`` whose steps solve the normal equations
    ``JᵀJ x = Jᵀr`` (6×6) by unpivoted Gauss-Jordan elimination instead of lineax's
    LAPACK QR, which deadlocks in batched calls on jaxlib 0.10's CPU backend (the
    design notes, "No LAPACK inside the estimators"). optimistix stops when both the
    last step (chart coordinates: radians, and lengths in the refinement's conditioned
    units, so unit-free) and the change of every residual (radians) are below
    ``atol + rtol |·|`` in RMS; a relative test on the chart's ``y`` (zero at the
    start) is meaningless, hence ``rtol=0``. ``atol`` is loose enough that a problem
    stops within a step of the built-in Gauss-Newton (under ``jax.vmap`` a chunk runs
    as many steps as its slowest problem) and tight enough that the pose is
    converged far below its noise; in float32 it is the built-in solver's step
    tolerance, which rounding lets every problem meet. Pass it, or a variant of it,
    as ``refine(..., solver=...)``.

    **Arguments:**

    - `dtype`: the data's floating-point dtype (default float64): ``atol=1e-6`` for
      float64, ``2e-5`` otherwise.

    **Returns:**

    An ``optimistix.GaussNewton`` instance (no errors of its own: what it returns in
    [`gem_jax.refine`][] is that function's [`gem_jax.PoseEstimate`][]).
    """
    atol = 1e-6 if jnp.dtype(dtype) == jnp.float64 else 2e-5
    return optx.GaussNewton(rtol=0.0, atol=atol, linear_solver=NormalEquations())

"""The optimistix path of :func:`gem_jax.refine`: a LAPACK-free lineax solver and the
optimistix Gauss-Newton solver that ``solver="optimistix"`` stands for.

optimistix's Gauss-Newton and Dogleg solve each step with ``lx.AutoLinearSolver``
(QR for the N×6 Jacobian) and Levenberg-Marquardt with ``lx.QR``: batched LAPACK
``geqrf`` calls, which cost more than their arithmetic under ``jax.vmap`` on CPU and
which, in jaxlib 0.10, deadlock when as many run at once as XLA's pool has threads
(captured with gdb: both pool threads in ``lapack_dgeqrf_ffi`` →
``jax::ParallelBatchMap`` → ``BlockingCounter::Wait``; ``docs/design.md``).
:class:`NormalEquations` forms ``AᵀA`` (6×6) and solves it by the unpivoted
Gauss-Jordan of :mod:`gem_jax._linalg`, as the built-in solvers do; ``refine`` puts it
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
    number: fine for the well-scaled 6-column pose Jacobians of :func:`refine`, not a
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
    """``solver`` with :class:`NormalEquations` in place of its descent's default
    LAPACK-backed linear solver (``AutoLinearSolver`` or ``QR``); a linear solver the
    user chose is kept."""
    descent = getattr(solver, "descent", None)
    ls = getattr(descent, "linear_solver", None)
    if isinstance(ls, (lx.AutoLinearSolver, lx.QR)):
        return eqx.tree_at(lambda s: s.descent.linear_solver, solver, NormalEquations())
    return solver


def optimistix_gauss_newton(dtype=jnp.float64) -> optx.GaussNewton:
    """optimistix's Gauss-Newton with :class:`NormalEquations` and tolerances for the
    pose chart of :func:`gem_jax.refine` (``solver="optimistix"`` builds it for the
    data's dtype): ``rtol=0``, ``atol=1e-6`` (float64) or ``2e-5`` (float32).

    optimistix stops when both the last step (chart coordinates: radians, and
    lengths in the refinement's conditioned units, so unit-free) and the change of
    every residual (radians) are below ``atol + rtol |·|`` in RMS. A relative test
    on the chart's ``y`` (zero at the start) is meaningless, hence ``rtol=0``.
    Measured on 256 problems (100 points, 1 px, float64; steps count optimistix's
    evaluations, the first at the start): 4.1 steps (at most 5, as the built-in
    Gauss-Newton's 3.1 steps after its first evaluation) against 4.6 (at most 6)
    for ``atol=1e-7`` and 6.3 for ``GaussNewton(1e-9, 1e-12)``; the pose within
    9e-8° and 1.5e-8 of a run to ``atol=1e-14`` (the built-in: 1.7e-8°, 2.3e-8).
    Under ``jax.vmap`` a chunk runs as many steps as its slowest problem, so the
    largest count is what costs. In float32, ``2e-5`` (the built-in's step
    tolerance) converges on every problem where ``1e-7`` fails on a third
    (rounding). See ``docs/design.md``."""
    atol = 1e-6 if jnp.dtype(dtype) == jnp.float64 else 2e-5
    return optx.GaussNewton(rtol=0.0, atol=atol, linear_solver=NormalEquations())

"""A LAPACK-free lineax solver for the optimistix path of :func:`gem_jax.refine`.

optimistix's Gauss-Newton and Dogleg solve each step with ``lx.AutoLinearSolver``
(QR for the N×6 Jacobian) and Levenberg-Marquardt with ``lx.QR``: batched LAPACK
``geqrf`` calls, which cost more than their arithmetic under ``jax.vmap`` on CPU and
which, in jaxlib 0.10, deadlock when as many run at once as XLA's pool has threads
(captured here with gdb: both pool threads in ``lapack_dgeqrf_ffi`` →
``jax::ParallelBatchMap`` → ``BlockingCounter::Wait``; README). :class:`NormalEquations`
forms ``AᵀA`` (6×6) and solves it by the unpivoted Gauss-Jordan of
:mod:`gem_jax._small`, as the built-in solvers do; ``refine`` puts it into an
optimistix solver's descent in place of those two defaults.
"""

from typing import Any

import equinox as eqx
import jax
import jax.flatten_util as jfu
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from ._small import rounding_floor, spd_solve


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

"""The value every estimator returns, the input checks and preparation they share, and
the assembly of the returned estimate."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._errors import RESULTS, all_finite, check_array, check_lines_pair
from ._gem import gem_matrix


class PoseEstimate(eqx.Module):
    """A relative pose estimate, ``X2 = R X1 + t`` (frame 1 to frame 2), as every
    estimator returns it.

    An ``equinox.Module`` (a pytree): under ``jax.vmap`` or [`gem_jax.batched`][] every
    field gains the leading batch axes. Lengths are in the unit of the input lines'
    moments. [`gem_jax.linear_17pt`][], [`gem_jax.constrained_17pt`][],
    [`gem_jax.refine`][] and [`gem_jax.estimate_relative_pose`][] return it;
    [`gem_jax.estimate_relative_pose_robust`][] returns its subclass
    [`gem_jax.RobustPoseEstimate`][]. Each estimator's docstring says what ``cost`` and
    ``steps`` are for it.

    **Attributes:**

    - `R`: (3, 3) float, the rotation from frame 1 to frame 2; NaN where `result` is a
      failure other than ``nonlinear_max_steps_reached`` (whose pose is the last
      iterate).
    - `t`: (3,) float, the translation (frame 1's origin seen from frame 2), NaN
      likewise. Where `scale_observable` is False only its direction is determined
      (below).
    - `result`: a [`gem_jax.RESULTS`][] code, ``RESULTS.successful`` for a valid
      estimate; [`gem_jax.result_names`][] gives its name.
    - `matrix`: (6, 6) float, the estimated GEM ``𝓔``: for [`gem_jax.linear_17pt`][]
      the unconstrained linear solution (unit Frobenius norm, in the input
      coordinates); otherwise ``gem_matrix(R, t)`` ([`gem_jax.gem_matrix`][]).
    - `scale_observable`: () bool. False for central data (all lines of a frame
      through one point ``c``): only the direction of the translation is determined
      and its length is arbitrary (the linear estimate moves ``c`` by a unit length,
      ``‖t + R c − c‖ = 1``, and the estimators started from it stay near that
      length; [`gem_jax.refine`][] stays near the length of ``t0``).
      [`gem_jax.refine`][] and [`gem_jax.estimate_relative_pose`][] also return False, with a unit ``t`` (the
      direction of the translation of the lines' meeting point, or of the estimate's
      own ``t``) and a success code, where the data determine the rotation and the
      direction of ``t`` but not its length: the scale ran off during the iterations;
      the metric pose they converged to has most rays meeting behind the cameras (a
      nearly central rig: a rig small against its scene, high noise); or its ``‖t‖``
      is not pinned by the data (the cost flat along ``t̂``, as for locally central
      rays of a rig that only translates, or a standard error of ``‖t‖`` above both
      ``‖t‖`` and the rig's size).
    - `steps`: () int, iterations of the nonlinear solver (0 for the linear estimate).
    - `cost`: () float, the final value of the estimator's cost at the returned pose
      (a weighted sum of squared residuals, or of a robust loss of them); NaN with a
      NaN pose.
    """

    R: Float[Array, "3 3"]
    t: Float[Array, "3"]
    result: RESULTS
    matrix: Float[Array, "6 6"]
    scale_observable: Bool[Array, ""]
    steps: Int[Array, ""]
    cost: Float[Array, ""]


def _dummy_lines(n, dtype):
    """A fixed, well-posed, noise-free problem (identity pose) of ``n`` lines, used in
    place of a bad input so that solvers run a normal short course on it."""
    rng = np.random.default_rng(12345)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    c = rng.normal(size=(n, 3))
    lines = np.concatenate([d, np.cross(c, d)], 1)
    return jnp.asarray(lines, dtype)


def prepare_lines(lines1, lines2, weights, *extra):
    """Normalize directions (and moments with them) and screen the input.

    Returns ``(lines1, lines2, weights, ok, code)`` where bad problems (non-finite
    values, zero-length directions) are replaced by a fixed well-posed dummy, and
    ``code`` says why (``RESULTS.successful`` when the input is good). Rows of weight
    0 are padding: whatever they hold, they are replaced by dummy rows (weight 0) and
    never make a problem bad. ``extra`` arrays (an initial pose, origins (N, 3)) are
    included in the finiteness check; ``extra`` arrays with N rows are checked on
    the rows of nonzero weight only.
    """
    n, dtype = lines1.shape[0], lines1.dtype
    if weights is None:
        weights = jnp.ones((n,), dtype)
    pad = weights == 0
    dummy = _dummy_lines(n, dtype)
    lines1 = jnp.where(pad[:, None], dummy, lines1)
    lines2 = jnp.where(pad[:, None], dummy, lines2)
    rows = lambda x: jnp.where(pad[:, None], 0.0, x) if x.ndim == 2 and x.shape[0] == n else x
    finite = all_finite(lines1, lines2, weights, *(rows(x) for x in extra))
    n1 = jnp.linalg.norm(lines1[:, :3], axis=-1)
    n2 = jnp.linalg.norm(lines2[:, :3], axis=-1)
    # A direction shorter than this is zero up to the rounding of the input (a bearing
    # from pixels has a norm near 1): normalizing it would multiply its moment by more
    # than 1e4 / √ε, far beyond any real ray.
    tiny = jnp.sqrt(jnp.finfo(dtype).eps) * 1e-4
    nondegenerate = jnp.all(n1 > tiny) & jnp.all(n2 > tiny)
    code = RESULTS.where(finite, RESULTS.successful, RESULTS.nonfinite_input)
    code = RESULTS.where(finite & ~nondegenerate, RESULTS.degenerate_lines, code)
    ok = finite & nondegenerate
    safe = lambda x, n_: jnp.where(ok, x / jnp.where(ok, n_, 1.0)[:, None], 0.0)
    l1 = jnp.where(ok, safe(lines1, n1), dummy)
    l2 = jnp.where(ok, safe(lines2, n2), dummy)
    w = jnp.where(ok, weights, jnp.ones_like(weights))
    return l1, l2, w, ok, code


def no_estimate(code):
    """True for the result codes that come without a pose (NaN is returned): every
    failure except ``nonlinear_max_steps_reached``, whose pose is the last iterate."""
    return ~((code == RESULTS.successful) | (code == RESULTS.nonlinear_max_steps_reached))


def nan_if(bad, x):
    """``x`` with NaN where ``bad`` (a scalar bool)."""
    return jnp.where(bad, jnp.nan, x)


def stop_gradient_tree(tree):
    return jax.tree_util.tree_map(jax.lax.stop_gradient, tree)


def check_origins(origins1, origins2, n):
    """Both or neither: (N, 3) camera centres of the rays of each frame."""
    if (origins1 is None) != (origins2 is None):
        missing = "origins2" if origins2 is None else "origins1"
        raise ValueError(f"`origins1` and `origins2` go together: `{missing}` is missing.")
    if origins1 is None:
        return None
    return (check_array(origins1, "origins1", (n, 3)),
            check_array(origins2, "origins2", (n, 3)))


def check_input(lines1, lines2, weights, origins1, origins2, *, min_count=17):
    """Shape checks and input preparation shared by the estimators: returns
    ``(l1, l2, w, ok, code, origins)`` (see ``prepare_lines``)."""
    lines1, lines2, weights = check_lines_pair(lines1, lines2, weights, min_count=min_count)
    origins = check_origins(origins1, origins2, lines1.shape[0])
    extra = () if origins is None else tuple(o.astype(lines1.dtype) for o in origins)
    l1, l2, w, ok, code = prepare_lines(lines1, lines2, weights, *extra)
    if origins is not None:
        pad = (w == 0)[:, None]
        origins = tuple(jnp.where(ok & ~pad, o, 0.0) for o in extra)
    return l1, l2, w, ok, code, origins


def finish(R, t, code, ok, central, steps, cost, observable=None):
    """The ``PoseEstimate``, NaN where the input was bad (``~ok``);
    ``observable`` (default ``~central``): its ``scale_observable``."""
    finite = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    code = RESULTS.where(ok & ~finite, RESULTS.nonfinite_estimate, code)
    bad = ~ok | no_estimate(code)
    observable = ~central if observable is None else observable
    return PoseEstimate(
        nan_if(bad, R), nan_if(bad, t), code, nan_if(bad, gem_matrix(R, t)), observable,
        jnp.asarray(steps), nan_if(bad, cost),
    )

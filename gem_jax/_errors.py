"""Result codes and argument checks shared by the whole library.

Two layers of errors, as in optimistix:

- structural problems (shapes, dtypes, too few correspondences) raise ``ValueError``
  in Python, naming the argument; shapes are static, so this also fires under ``jax.jit``;
- value problems (NaN, degenerate geometry, no convergence) are returned as a
  [`gem_jax.RESULTS`][] code; with ``throw=True`` the estimators raise
  ``equinox.EquinoxRuntimeError`` (through ``eqx.error_if`` under ``jit``), with
  ``throw=False`` the code is returned per problem so that one bad problem cannot abort
  a vmapped batch.
"""

import jax.numpy as jnp
import numpy as np
import optimistix as optx


class RESULTS(optx.RESULTS):  # pyright: ignore
    """The result codes of the estimators: the ``result`` field of every estimate.

    An ``equinox.Enumeration`` extending ``optimistix.RESULTS``. Value problems (NaN
    input, degenerate geometry, no convergence) are reported here rather than raised, so
    that one bad problem cannot abort a batch under ``jax.vmap``: with ``throw=True`` an
    estimator raises ``equinox.EquinoxRuntimeError`` with the code's message (also
    under ``jax.jit``), with ``throw=False`` it returns the code. Structural problems
    (shapes, dtypes, too few correspondences, bad static options) raise ``ValueError``
    at trace time instead. Compare with ``est.result == gj.RESULTS.successful``;
    [`gem_jax.result_names`][] turns codes into names. Every code except
    ``successful`` and ``nonlinear_max_steps_reached`` comes with a NaN pose (and
    matrix and cost): a failure never returns a plausible-looking pose.

    **Codes:**

    - ``successful``: the estimate is valid.
    - ``nonfinite_input``: the input lines (rows of nonzero weight), weights, origins or
      initial pose hold NaN or inf; every estimator.
    - ``degenerate_lines``: a line of nonzero weight has a (near) zero-length
      direction; every estimator.
    - ``rank_deficient``: the correspondences do not determine the pose through the
      linear system (too large a null space, e.g. an axial rig with locally central
      rays, or two poses that fit exactly); [`gem_jax.linear_17pt`][] and the
      estimators started from it ([`gem_jax.constrained_17pt`][],
      [`gem_jax.estimate_relative_pose`][]).
    - ``nonfinite_estimate``: the computation produced NaN or inf from finite input;
      every estimator.
    - ``too_few_inliers``: [`gem_jax.estimate_relative_pose_robust`][], where no camera
      pair has the five correspondences a sample needs, or the best pose explains
      fewer than ``min_inliers``, or no more than chance does (as many as among
      rearranged wrong matches: frames that share no scene); [`gem_jax.refine`][] with
      ``loss="tls"``, where fewer than 6 correspondences end within ``loss_scale``.
    - ``bad_threshold``: an inlier threshold
      ([`gem_jax.estimate_relative_pose_robust`][]) or robust loss scale
      ([`gem_jax.refine`][]) given as an array (traced or not) that is not positive and
      finite (a Python number raises ``ValueError`` instead).
    - ``bad_sample_weights``: [`gem_jax.estimate_relative_pose_robust`][] with
      `sample_weights` that hold NaN, inf or a negative value, or are 0 on every
      correspondence of nonzero weight.
    - ``scale_diverged``: the iterations ran off along the scale of ``t`` (more than
      10⁶ times the size of the data): these correspondences do not determine the
      metric scale (e.g. high noise on a rig that is small against its scene).
      Returned by [`gem_jax.constrained_17pt`][] (and
      ``estimate_relative_pose(method="constrained")``); [`gem_jax.refine`][] and
      [`gem_jax.estimate_relative_pose`][] return the rotation and the direction of
      ``t`` instead (success, ``scale_observable`` False).
    - ``rays_behind``: the refinement (geometric cost) converged to a metric pose where
      most rays, crossing at a clear angle, meet behind their cameras: a wrong local
      minimum of the cost (the reliability notes). Returned by [`gem_jax.refine`][] and
      [`gem_jax.estimate_relative_pose`][]; try
      [`gem_jax.estimate_relative_pose_robust`][] or another start.
    - ``nonlinear_max_steps_reached`` (from optimistix): the iterations did not
      converge within ``max_steps``; the pose is the last iterate, not NaN.
      [`gem_jax.constrained_17pt`][], [`gem_jax.refine`][],
      [`gem_jax.estimate_relative_pose`][]; the robust estimator returns its LO-RANSAC
      pose with a success code instead.
    - the other optimistix codes (e.g. ``nonlinear_divergence``): only from
      [`gem_jax.refine`][] (or [`gem_jax.estimate_relative_pose`][]) with an optimistix
      solver.
    """

    degenerate_lines = "A line has a zero-length direction."
    rank_deficient = "The correspondences do not determine the relative pose."
    nonfinite_estimate = "The estimate is not finite."
    too_few_inliers = (
        "Too few inliers: no camera pair has five correspondences, or the best pose "
        "found explains fewer than `min_inliers` of them, or no more than chance (are "
        "the matches, threshold or origins right? frames that share no scene?)."
    )
    bad_threshold = "The inlier threshold must be a positive, finite number of radians."
    bad_sample_weights = (
        "The sample weights must be finite and non-negative, and positive on some "
        "correspondence of nonzero weight."
    )
    scale_diverged = (
        "The translation ran off to more than 1e6 times the size of the data: the "
        "correspondences do not determine the metric scale of t (high noise on a rig "
        "small against its scene?)."
    )
    rays_behind = (
        "The refinement converged to a pose where most rays that cross at a clear angle "
        "meet behind their cameras: a wrong local minimum (try "
        "estimate_relative_pose_robust, or another start)."
    )


def result_names(result: RESULTS) -> np.ndarray:
    """The names of result codes, as in ``RESULTS.<name>``, for counting and printing
    the outcomes of a batch on the host.

    **Arguments:**

    - `result`: a [`gem_jax.RESULTS`][] item, one estimate's or a batch's (the
      ``result`` field of an estimate, with any leading batch axes), concrete (not
      traced).

    **Returns:**

    A NumPy array of ``str`` of the batch's shape (a 0-d array for one estimate):
    ``"successful"``, ``"too_few_inliers"``, ... Count the outcomes of a batch with
    ``np.unique(gj.result_names(est.result), return_counts=True)``, or test one with
    ``gj.result_names(est.result) == "rank_deficient"``.

    ``ValueError`` where `result` is not a [`gem_jax.RESULTS`][] item.
    """
    if not isinstance(result, RESULTS):
        raise ValueError(f"`result` must be a gem_jax.RESULTS item, got {type(result)}.")
    names = np.empty(len(RESULTS), dtype=object)
    for name, item in RESULTS._name_to_item.items():
        names[int(item._value)] = name
    return np.asarray(names[np.asarray(result._value)], dtype=str)


def check_array(x, name: str, shape: tuple, *, floating: bool = True):
    """Raise ``ValueError`` unless ``x`` has the given shape (``None`` = any size).

    Returns ``x`` as a JAX array. Called at trace time, so it also fires under jit.
    """
    x = jnp.asarray(x)
    expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
    if x.ndim != len(shape) or any(
        s is not None and s != xs for s, xs in zip(shape, x.shape)
    ):
        raise ValueError(
            f"`{name}` must have shape {expected}, got shape {tuple(x.shape)}."
        )
    if floating and not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"`{name}` must be a floating-point array, got dtype {x.dtype}.")
    return x


def check_lines_pair(lines1, lines2, weights=None, *, min_count: int = 17):
    """Validate two (N, 6) Plücker arrays (and optional (N,) weights); return them."""
    lines1 = check_array(lines1, "lines1", (None, 6))
    lines2 = check_array(lines2, "lines2", (None, 6))
    if lines1.shape[0] != lines2.shape[0]:
        raise ValueError(
            f"`lines1` and `lines2` must hold the same number of lines, got "
            f"{lines1.shape[0]} and {lines2.shape[0]}."
        )
    if lines1.shape[0] < min_count:
        raise ValueError(
            f"`lines1` must hold at least {min_count} correspondences, got "
            f"{lines1.shape[0]}."
        )
    dtype = jnp.result_type(lines1, lines2)
    if weights is not None:
        weights = check_array(weights, "weights", (lines1.shape[0],)).astype(dtype)
    return lines1.astype(dtype), lines2.astype(dtype), weights


def all_finite(*xs):
    """Scalar bool: every element of every array is finite."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in xs]))


def maybe_throw(token, result: RESULTS, throw: bool):
    """Raise ``result``'s message (also under jit) when ``throw`` and not successful.

    ``token`` is threaded through (returned), as for ``equinox.error_if``.
    """
    if throw:
        return result.error_if(token, result != RESULTS.successful)
    return token

"""Result codes and argument checks shared by the whole library.

Two layers of errors, as in optimistix:

- structural problems (shapes, dtypes, too few correspondences) raise ``ValueError``
  in Python, naming the argument; shapes are static, so this also fires under ``jax.jit``;
- value problems (NaN, degenerate geometry, no convergence) are returned as a
  :class:`RESULTS` code; with ``throw=True`` the estimators raise through
  ``eqx.error_if`` (also under ``jit``), with ``throw=False`` the code is returned per
  problem so that one bad problem cannot abort a vmapped batch.
"""

import jax.numpy as jnp
import numpy as np
import optimistix as optx


class RESULTS(optx.RESULTS):  # pyright: ignore
    """Outcome of an estimator. Extends ``optimistix.RESULTS``.

    - ``successful``: the estimate is valid.
    - ``nonfinite_input``: the input lines (or weights, or the initial pose) hold NaN or
      inf; the returned pose is NaN.
    - ``degenerate_lines``: a line has a (near) zero-length direction.
    - ``rank_deficient``: the correspondences do not determine the pose (too many
      lines are degenerate, or the linear system has too large a null space, or two
      poses fit them exactly).
    - ``nonfinite_estimate``: the computation produced NaN/inf from finite input.
    - ``too_few_inliers`` (robust estimator): no camera pair has the five
      correspondences a sample needs, or the best pose explains fewer than
      ``min_inliers``, or no more than chance does (as many as among rearranged
      wrong matches: frames that share no scene); (:func:`refine` with
      ``loss="tls"``) fewer than 6 correspondences end within ``loss_scale``.
    - ``bad_threshold`` (robust estimator): the inlier threshold is not positive.
    - ``scale_diverged``: the iterations ran off along the scale of ``t`` (more than
      10⁶ times the size of the data): these correspondences do not determine the
      metric scale (e.g. high noise on a rig that is small against its scene).
      Returned by :func:`constrained_17pt`; :func:`refine` and
      :func:`estimate_relative_pose` return the rotation and the direction of ``t``
      instead (success, ``scale_observable`` False).
    - ``rays_behind``: the refinement (geometric cost) converged to a
      metric pose where most rays, crossing at a clear angle, meet behind their
      cameras: a wrong local minimum of the cost (``docs/reliability.md``). Returned by
      :func:`refine` and :func:`estimate_relative_pose`; try
      :func:`estimate_relative_pose_robust` or another start.
    - inherited from optimistix: ``nonlinear_max_steps_reached`` (the iterations did
      not converge within ``max_steps``), ...

    Every code except ``successful`` and ``nonlinear_max_steps_reached`` comes with a
    NaN pose (and matrix and cost): a failure never returns a plausible-looking pose.
    With ``nonlinear_max_steps_reached`` the pose is the last iterate.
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
    """The names of result codes, as in ``RESULTS.<name>``.

    **Arguments:**

    - `result`: a [`gem_jax.RESULTS`][] item, one estimate's or a batch's (the
      ``result`` field of an estimate, with any leading batch axes), concrete (not
      traced).

    **Returns:**

    A NumPy array of ``str`` of the batch's shape (a 0-d array for one estimate):
    ``"successful"``, ``"too_few_inliers"``, ... Count the outcomes of a batch with
    ``np.unique(gj.result_names(est.result), return_counts=True)``, or test one with
    ``gj.result_names(est.result) == "rank_deficient"``.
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

"""The robust estimator: input checks, the search (``gem_jax._robust.loop``), the
final local optimization, the degeneracy tests and the final refinement, assembled into a
[`gem_jax.RobustPoseEstimate`][]."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from .. import _columns as V
from .._conditioning import condition, is_central
from .._costs import check_cost, pivots
from .._errors import RESULTS, check_array, maybe_throw
from .._estimate import PoseEstimate, check_input, nan_if, no_estimate
from .._gem import gem_matrix
from .._jit import filter_jit
from .._losses import LossName
from .._refine import refine_core
from .._rotation_only import about_meeting_point
from .._solve import scale_ran_off
from .degeneracy import at_rest, chance_inliers, scale_start
from .loop import ransac
from .sampler import SAMPLE
from .scoring import PARALLAX, errors2, final_local_optimization, scores


class RobustPoseEstimate(PoseEstimate):
    """A robust relative pose estimate, ``X2 = R X1 + t`` (frame 1 to frame 2), as
    [`gem_jax.estimate_relative_pose_robust`][] returns it.

    A [`gem_jax.PoseEstimate`][] with four more fields; under ``jax.vmap`` or
    [`gem_jax.batched`][] every field gains the leading batch axes.

    **Attributes:**

    - `R`, `t`, `result`, `matrix`, `scale_observable`: as in
      [`gem_jax.PoseEstimate`][] (``t`` a unit direction where the inliers leave the
      scale open, ``scale_observable`` then False).
    - `steps`: () int, the final refinement's iterations.
    - `cost`: () float, the final refinement's cost on the inliers (rad²), or where it
      did not converge the cost at the returned pose; at rest the sum of the squared
      crossing errors.
    - `inliers`: (N,) bool, geometric error below the threshold at the returned pose;
      never true where the weight is 0, all false on failure.
    - `num_inliers`: () int, their number.
    - `samples`: () int, the RANSAC samples drawn, up to ``10 scales`` hypotheses each.
    - `refined`: () bool, False where the final refinement did not converge and the
      LO-RANSAC pose is returned instead (``steps`` are then the refinement's and
      ``cost`` the cost at the returned pose), and on failure.
    """

    inliers: Bool[Array, " n"]
    num_inliers: Int[Array, ""]
    samples: Int[Array, ""]
    refined: Bool[Array, ""]


def estimate_relative_pose_robust(
    lines1: Float[Array, "n 6"],
    lines2: Float[Array, "n 6"],
    weights: Float[Array, " n"] | None = None,
    *,
    threshold: float | Float[Array, ""],
    origins1: Float[Array, "n 3"] | None = None,
    origins2: Float[Array, "n 3"] | None = None,
    key: PRNGKeyArray | None = None,
    sample_weights: Float[Array, " n"] | None = None,
    confidence: float = 0.999,
    max_samples: int = 65536,
    min_samples: int = 32,
    chunk: int = 32,
    scales: int = 4,
    min_inliers: int = 12,
    min_inlier_ratio: float = 0.25,
    max_steps: int = 30,
    loss: LossName = "squared",
    loss_scale: float = 0.5,
    throw: bool = True,
) -> RobustPoseEstimate:
    """Relative pose ``X2 = R X1 + t`` from correspondences of which some are wrong:
    LO-RANSAC on minimal "5+1" samples, then the geometric refinement on the inliers.

    A sample is five correspondences of one camera pair (a camera of frame 1 and one of
    frame 2) and ``scales`` correspondences of other pairs: Nistér's five-point solver
    gives up to ten rotations and baseline directions, and each scale correspondence
    fixes the metric length, so a sample gives up to ``10 scales`` poses and needs only
    one of its scale correspondences right. Chunks of ``chunk`` samples are drawn and
    scored in parallel (a preview on 24 random correspondences, then the MSAC score
    ``Σ w min(r², threshold²)`` on all for the four best); a hypothesis that scores
    below every one before it is polished at once by two rounds of Gauss-Newton
    (PoseLib's trigger) and kept where it then beats the best pose. Once a pose has
    ``min_inliers`` inliers, four in five samples come from the camera pairs in
    proportion to the cube of their chance of a good sample for its inlier set, the rest
    uniformly. Sampling stops when the probability that every sample so far was bad for
    that inlier set is below ``1 − confidence``, or at ``max_samples``. The best pose
    gets three more rounds of Gauss-Newton, and the result is [`gem_jax.refine`][]
    (geometric cost) on the inliers, recomputed at the refined pose. With origins, a
    correspondence whose rays meet behind either camera (crossing at more than four
    thresholds) is an outlier of every pose: the Sampson error alone cannot tell a pose
    from its twisted pair.
    The design notes ("The robust sampler") give the reasons and the measurements.

    Degenerate data: where the inliers leave the scale open (locally central rays of a
    rig that only translates), ``t`` is a unit direction and ``scale_observable`` False;
    where moreover the rays show no parallax beyond the noise (a rig at rest), ``R`` is
    fit to the bearings alone and turns the rig about the inliers' meeting point (``t``
    ≈ 0), the error being the crossing angle over ``√2``. Where the final refinement
    does not converge, the LO-RANSAC pose is returned with a success code and
    ``refined`` False (a unit ``t`` where its scale ran off too). Needs a camera pair
    with at least five correspondences; the metric scale needs a second pair.

    [`gem_jax.batched`][] maps it one problem at a time on a CPU by default (its search
    loop runs in the scope that asks for it): the samples of one problem are already
    vectorized, a vmapped loop runs as long as its slowest problem, and unmapped chunks
    skip the local optimization where there is no new best pose.

    **Arguments:**

    - `lines1`, `lines2`: (N, 6) float Plücker lines ``(d, m)`` of the correspondences
      in the rig frames 1 and 2 (any length unit; ``d`` need not be unit).
    - `weights`: (N,) float, non-negative, per correspondence (default ones); weight 0
      marks padding (never sampled, never an inlier), so that ragged problems share one
      shape under ``jax.vmap``.
    - `threshold`: the largest geometric (Sampson bearing) error of an inlier, in
      radians, a Python number or a traced scalar; the error of
      [`gem_jax.geometric_residuals`][]. From pixels of a pinhole camera of focal
      length ``f``: ``px / f`` (PoseLib's ``max_epipolar_error`` and COLMAP's
      ``max_error`` are pixels of the same two-sided Sampson error); with mixed
      cameras use the mean ``1/f``.
    - `origins1`, `origins2`: (N, 3) float, each ray's camera centre in its rig frame
      ([`gem_jax.rays_from_rig`][]), both or neither. Without them the points where the
      two lines of a pair come closest stand in, which is right only for locally
      central correspondences (the same camera in both frames), and there is no
      cheirality test.
    - `key`: the sampler's PRNG key (default ``jax.random.key(0)``); the result is
      deterministic for a given key.
    - `sample_weights`: (N,) float, non-negative, or ``None`` (default: uniform
      sampling): a prior score per correspondence (a matcher's confidence, a
      network's output) for guided sampling, in any scale. Four in five samples draw
      their camera pair's exploring share, their five members and their scale
      correspondences in proportion to it; one in five is drawn as without it, so
      that a wrong prior costs at most five times the samples. The stopping rule uses
      a lower bound on the chance of a good sample under these draws, so it stays
      valid. All-equal sample weights give the same samples and the same result as
      none. Not differentiated (held fixed, as the sampling is).
    - `confidence`: in (0, 1), the stopping rule's confidence.
    - `max_samples`: int ≥ 1, the most samples drawn (PoseLib's cap is 100,000).
    - `min_samples`: int ≥ 0, the fewest samples drawn.
    - `chunk`: int ≥ 1, samples drawn and scored together.
    - `scales`: int ≥ 1, scale correspondences per sample.
    - `min_inliers`: int ≥ 6, the fewest inliers of a returned pose (a pose fitted to a
      sample of six explains those six, whatever they are); a pose with fewer does not
      steer the sampling either.
    - `min_inlier_ratio`: in [0, 1), the smallest share of the matches (weight > 0) the
      search plans for (COLMAP's two-view default, 0.25): while no pose explains that
      share, the sampling also stops once a pose with that share of every camera
      pair's matches would have been found with ``confidence``; 0 turns it off. A pose
      found with fewer is kept.
    - `max_steps`: int, the final refinement's most iterations.
    - `loss`: the final refinement's loss, ``"squared"``, ``"huber"``, ``"cauchy"`` or
      ``"tls"`` ([`gem_jax.refine`][]).
    - `loss_scale`: positive, its scale in thresholds (PoseLib's 0.5).
    - `throw`: ``True`` (default) raises ``equinox.EquinoxRuntimeError`` with the
      code's message where ``result`` is not ``successful``; ``False`` returns the
      code (per problem under ``jax.vmap`` or [`gem_jax.batched`][]).

    **Returns:**

    A [`gem_jax.RobustPoseEstimate`][]. The returned pose must explain ``min_inliers``
    and more than twice as many correspondences, plus ``min_inliers``, as it calls
    inliers among wrong matches of the same rays (each frame-1 ray paired with another
    frame-2 ray of its camera pair: frames that share no scene).

    ``ValueError`` where `lines1` or `lines2` is not an (N, 6) floating-point array,
    their N differ or ``N < 6``, `weights` or `sample_weights` is not (N,), or only
    one of `origins1`, `origins2` is given or either is not (N, 3); and for a Python `threshold` that is
    not positive and finite, `confidence` outside (0, 1), `max_samples`, `chunk` or
    `scales` not an int ≥ 1, `min_samples` not an int ≥ 0, `min_inliers` not an int
    ≥ 6, `min_inlier_ratio` outside [0, 1), an unknown `loss`, or a `loss_scale` that
    is not a positive number. Result codes ([`gem_jax.RESULTS`][]): ``nonfinite_input``
    and ``degenerate_lines`` for bad input rows; ``bad_sample_weights`` where
    `sample_weights` hold NaN, inf or a negative value, or are 0 on every
    correspondence of nonzero weight; ``bad_threshold`` for a `threshold`
    array (traced or not) that is not positive and finite; ``too_few_inliers`` where
    no camera pair has five correspondences, the best pose fails the test above, or
    (``loss="tls"``) fewer than 6 inliers end within the loss's scale;
    ``nonfinite_estimate``. Every failure comes with a NaN pose. A final refinement
    that runs out of steps or whose scale runs off is no failure: its code is
    ``successful`` with ``refined`` False.

    Gradients flow through the final refinement with the inlier set held fixed (zero
    where ``refined`` is False).
    """
    if isinstance(threshold, (int, float)) and not (np.isfinite(threshold) and threshold > 0):
        raise ValueError(f"`threshold` must be a positive number of radians, got {threshold!r}.")
    # An array, so that a new threshold value does not compile anew.
    return _robust(lines1, lines2, weights, jnp.asarray(threshold), origins1, origins2, key,
                   sample_weights, confidence=confidence, max_samples=max_samples,
                   min_samples=min_samples, chunk=chunk, scales=scales, min_inliers=min_inliers,
                   min_inlier_ratio=min_inlier_ratio, max_steps=max_steps, loss=loss,
                   loss_scale=loss_scale, throw=throw)


def _check_options(confidence, max_samples, min_samples, chunk, scales, min_inliers,
                   min_inlier_ratio, loss, loss_scale):
    """``ValueError`` naming the first static option out of its range."""
    for name, v, lo in (("max_samples", max_samples, 1), ("min_samples", min_samples, 0),
                        ("chunk", chunk, 1), ("scales", scales, 1),
                        ("min_inliers", min_inliers, SAMPLE + 1)):
        if not (isinstance(v, int) and v >= lo):
            raise ValueError(f"`{name}` must be an int ≥ {lo}, got {v!r}.")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence!r}.")
    check_cost("geometric", loss)
    if not (isinstance(min_inlier_ratio, (int, float)) and 0.0 <= min_inlier_ratio < 1.0):
        raise ValueError(f"`min_inlier_ratio` must be a number in [0, 1), got "
                         f"{min_inlier_ratio!r}.")
    if not (isinstance(loss_scale, (int, float)) and np.isfinite(loss_scale)
            and loss_scale > 0):
        raise ValueError(f"`loss_scale` must be a positive number (of thresholds), got "
                         f"{loss_scale!r}.")


@filter_jit
def _robust(lines1, lines2, weights, threshold, origins1, origins2, key, sample_weights, *,
            confidence,
            max_samples, min_samples, chunk, scales, min_inliers, min_inlier_ratio,
            max_steps, loss, loss_scale, throw):
    _check_options(confidence, max_samples, min_samples, chunk, scales, min_inliers,
                   min_inlier_ratio, loss, loss_scale)
    l1, l2, w, ok, code, origins = check_input(lines1, lines2, weights, origins1, origins2,
                                               min_count=SAMPLE + 1)
    dtype = l1.dtype
    thr = jnp.asarray(threshold, dtype)
    thr_ok = jnp.isfinite(thr) & (thr > 0)
    code = RESULTS.where(ok & ~thr_ok, RESULTS.bad_threshold, code)
    ok = ok & thr_ok
    c2 = jnp.where(thr_ok, thr, 1.0) ** 2
    w = jnp.where(ok, jnp.maximum(w, 0.0), 1.0)
    guide = None
    if sample_weights is not None:
        s = check_array(sample_weights, "sample_weights", (l1.shape[0],)).astype(dtype)
        s = jax.lax.stop_gradient(jnp.where(w > 0, s, 0.0))
        top = jnp.max(s)
        s_ok = jnp.all(jnp.isfinite(s)) & jnp.all(s >= 0) & (top > 0)
        code = RESULTS.where(ok & ~s_ok, RESULTS.bad_sample_weights, code)
        ok = ok & s_ok
        # Largest 1, so that equal weights are exactly 1 (``sampler.make_guide``).
        guide = jnp.where(s_ok, s / jnp.where(s_ok, top, 1.0), (w > 0).astype(dtype))
    key = jax.random.key(0) if key is None else key
    central = is_central(l1, l2)
    p1, p2 = pivots(l1, l2, origins)
    sl1, sl2, sw, sp1, sp2 = jax.lax.stop_gradient((l1, l2, w, p1, p2))
    # The search works in conditioned coordinates (the lines' meeting point at the
    # origin, their RMS distance from it 1): its constraints then do not cancel digits
    # where the input is far from its origin (float32, a rig 10 km away in km, searched
    # in the input coordinates: success 0.81, docs/reliability.md). Scores are angles,
    # the same in any such frame.
    wf = condition(sl1, sl2, sw)
    wl1, wl2, wp1, wp2 = wf.lines(sl1), wf.lines(sl2), wf.points(sp1), wf.points(sp2)
    wcols = (V.cols(wl1[:, :3]), V.cols(wl2[:, :3]), V.cols(wp1), V.cols(wp2))
    worigins = None if origins is None else tuple(
        wf.points(o) for o in jax.lax.stop_gradient(origins))

    # The cheirality test needs the camera centres; below this crossing angle (in
    # thresholds) the sign of a triangulated depth is left to the noise.
    parallax = None if origins is None else PARALLAX * jnp.sqrt(c2)
    # A millionth of the lines' RMS distance from their meeting point (about the rig's
    # size): the shortest baseline of a hypothesis.
    floor = jnp.asarray(1e-6, dtype)
    Rw, tw, count, samples, sampleable, groups = ransac(
        wl1, wl2, wp1, wp2, sw, wcols, c2, parallax, key, central, floor, guide,
        confidence=confidence, max_samples=max_samples, min_samples=min_samples,
        chunk=chunk, scales=scales, min_inliers=min_inliers,
        min_inlier_ratio=min_inlier_ratio)
    Rw, tw, lo_score, inl, open_scale = final_local_optimization(
        Rw, tw, wcols, sw, c2, parallax,
        lambda R, t, inl: scale_start(R, t, wl1, wl2, sw * inl, worigins, central))
    enough = sampleable & (jnp.sum(inl) >= min_inliers)
    cond = condition(l1, l2, w * inl)
    # At rest: the rotation fit to the bearings alone (differentiable, with the inlier
    # set held), t ≈ 0 (below), the crossing angle as the error.
    # A branch: only where the scale is open.
    rest, R_rest, rinl, e2r = jax.lax.cond(
        open_scale,
        lambda _: at_rest(Rw, l1[:, :3], l2[:, :3], sw * inl, sw, c2,
                          errors2(Rw, tw, wcols, parallax)),
        lambda _: (jnp.asarray(False), Rw, jnp.zeros_like(inl), jnp.zeros_like(sw)), None)
    rest = open_scale & jax.lax.stop_gradient(rest)
    R, t = wf.pose_from_conditioned(Rw, tw)
    ref = refine_core(l1, l2, w * inl, ok, code, central | open_scale, R, t,
                      cost="geometric", solver="gauss_newton", max_steps=max_steps,
                      origins=origins, cond=cond, keep_direction=False, loss=loss,
                      s2=loss_scale**2 * jax.lax.stop_gradient(c2))
    # A refinement that does not converge (out of steps, or its scale running off
    # along a flat valley) leaves the LO-RANSAC pose standing: the better of it and the
    # last iterate by the MSAC score, with a success code and ``refined`` False. Where
    # that pose's scale has run off too, the data do not fix the metric scale: its
    # direction is returned as a unit ``t`` with ``scale_observable`` False.
    stalled = (ref.result == RESULTS.nonlinear_max_steps_reached) | (
        ref.result == RESULTS.scale_diverged)
    ref_w = wf.pose_to_conditioned(*jax.lax.stop_gradient((ref.R, ref.t)))
    use_lo = stalled & ~(scores(*ref_w, wcols, sw, c2, parallax)[0] <= lo_score)
    Rf, tf = jnp.where(use_lo, R, ref.R), jnp.where(use_lo, t, ref.t)
    runaway = stalled & scale_ran_off(cond.pose_to_conditioned(Rf, tf)[1])
    unit = runaway | open_scale
    tf = jnp.where(unit, tf / jnp.linalg.norm(jnp.where(unit, tf, 1.0)), tf)
    e2f = errors2(*wf.pose_to_conditioned(*jax.lax.stop_gradient((Rf, tf))), wcols, parallax)
    cost = jnp.where(stalled, jnp.sum(sw * jnp.where(inl, e2f, 0.0)), ref.cost)
    code = RESULTS.where(ok & stalled, RESULTS.successful, ref.result)
    # The rotation about the inliers' meeting point (t = c − R c): the same pose
    # whatever the origin (t = 0 turned the rig about the input's origin, 1 m off for a
    # rig 10 km from it at 1e-4 rad of noise).
    t_rest = about_meeting_point(cond, R_rest)[1]
    Rf, tf = jnp.where(rest, R_rest, Rf), jnp.where(rest, t_rest, tf)
    e2f = jnp.where(rest, jax.lax.stop_gradient(e2r), e2f)
    cost = jnp.where(rest, jnp.sum(sw * jnp.where(rinl, e2r, 0.0)), cost)
    code = RESULTS.where(ok & rest, RESULTS.successful, code)
    stalled = stalled & ~rest
    inl = ok & (sw > 0) & (e2f < c2)
    # The returned pose must itself have `min_inliers` inliers (in float32 at 70 %
    # outliers a refinement converged 157° away with one inlier left, a success code),
    # and more than twice those it finds among wrong matches of the same rays: the
    # best pose of a pair with no true match collects a dozen chance inliers among a
    # thousand wrong matches, as many as it finds among rearranged ones.
    chance = chance_inliers(*wf.pose_to_conditioned(*jax.lax.stop_gradient((Rf, tf))),
                            wcols, groups, sw > 0, c2, rest, sl1[:, :3], sl2[:, :3])
    enough = enough & (jnp.sum(inl) >= min_inliers + 2 * chance)
    code = RESULTS.where(ok & ~enough, RESULTS.too_few_inliers, code)
    # No pose explains the data, or refinement failed: NaN, never a plausible pose.
    none = ~enough | no_estimate(code)
    inl = inl & ~none
    out = RobustPoseEstimate(
        nan_if(none, Rf), nan_if(none, tf), code, nan_if(none, gem_matrix(Rf, tf)),
        (ref.scale_observable & ~unit) | rest, ref.steps, nan_if(none, cost), inl, jnp.sum(inl),
        samples, ~stalled & ~none)
    return maybe_throw(out, code, throw)

"""Whether the data fix the metric scale of ``t`` at a pose: the standard error of
``‖t‖`` (``scale_spread``), and the direction-only estimate where they do not
(``direction_only``)."""

import jax
import jax.numpy as jnp

from . import _columns as V
from ._costs import behind, geometric_normal_eq, pivots
from ._errors import RESULTS
from ._gem import translation_frame
from ._linalg import rounding_floor, spd_solve

# A converged metric pose is contradicted where more than half of the weight meets
# behind a camera at a crossing angle of more than this many RMS errors of the fit:
# right poses put at most 0.13 of the weight there (a rig 100 m from a 6 m scene,
# locally central rays), the wrong local minima of that family nearly all of it
# (docs/reliability.md, "A rig far from its scene").
CONTRADICTED_PARALLAX = 20.0


def direction_only(R, t, res, l1, l2, w, central, origins=None, normal=None, cost=None):
    """Where the data determine the rotation and the direction of ``t`` but not the
    metric scale, the direction-only estimate (the design notes, "Scale observability
    and direction-only results", give the measurements behind each test).

    Flagged (conditioned coordinates):

    - a runaway scale (``res`` is ``scale_diverged``);
    - a converged metric pose that most rays contradict while its reversal does not:
      more than half of the weight triangulates behind a camera at ``(R, t)``, less
      than a tenth at ``(R, −t)`` (a nearly central rig hardly tells ``t`` from
      ``−t``); a pose wrong in more than the sign of ``t`` is left as it is;
    - a converged metric pose whose length of ``t`` the data leave open
      (``scale_spread``): the cost is flat along ``t̂``, or the standard error of
      ``‖t‖`` exceeds both ``‖t‖`` and the unit of the conditioned coordinates (about
      the rig's size, so that a translation known to be near zero is not flagged).

    Sign: the one with the smaller weighted count of rays meeting behind their camera
    centres (``gem_jax._costs.behind``, no parallax margin; without ``origins``
    behind the points of the lines nearest the lines' meeting point). A direction-only
    rotation that puts most rays behind at both signs while its twisted pair (``H R``,
    ``H`` the half turn about ``t̂``) puts few there is replaced by the twisted pair.
    No gradient flows through the flagged branch.

    **Arguments:**

    - `R`, `t`: the converged pose (conditioned coordinates); `res`: its result code.
    - `l1`, `l2`: (N, 6) conditioned lines; `w`: (N,) weights; `central`: bool.
    - `origins`: the conditioned camera centres ``(origins1, origins2)`` or None.
    - `normal`: the solver's ``(cost, H, Γ)`` at ``(R, t)`` (``scale_spread``).
    - `cost`: the geometric cost at ``(R, t)`` (the sum of the weighted squared
      errors, rad²), or None: with it, a metric pose that is not flagged but where more
      than half of the weight meets behind a camera at a crossing angle (sine) above
      ``CONTRADICTED_PARALLAX`` RMS errors ``σ̂ = (cost / (Σw − 6))^½`` gets
      ``rays_behind`` (a wrong local minimum).

    **Returns:**

    ``(R, t, res, flagged, own)``: where ``flagged``, ``t`` the unit direction, ``R``
    the rotation or its twisted pair and ``res`` successful; unchanged elsewhere.
    ``own``: flagged for the third reason only, where the caller takes the direction
    from the estimate's own ``t`` (input coordinates) rather than from the motion of the
    lines' meeting point, which differs from it by ``(R − I) m``.
    """
    runaway = res == RESULTS.scale_diverged
    # Without the camera centres, each line's point nearest the conditioned origin
    # (the lines' meeting point, inside the rig) stands in for its camera: the points
    # where a pair's lines come closest would be the scene point itself for a
    # cross-camera pair at zero motion, with no depth to sign.
    centres = (jnp.zeros(3, l1.dtype),) * 2 if origins is None else origins
    p1, p2 = jax.lax.stop_gradient(pivots(l1, l2, centres))
    cols = (V.cols(l1[:, :3]), V.cols(l2[:, :3]), V.cols(p1), V.cols(p2))
    R_, t_ = jax.lax.stop_gradient((R, jnp.where(jnp.all(t == 0), jnp.ones_like(t), t)))
    total = jnp.sum(w)
    check = cost is not None
    sigma = (jnp.sqrt(jax.lax.stop_gradient(cost) / jnp.maximum(total - 6.0, 1.0))
             if check else 0.0)
    count = lambda RR, tt, m: jnp.sum(jnp.where(behind(RR, tt, *cols, m), w, 0.0))
    # The twisted pair: (H R, ±t) with H the half turn about t̂ fits a (nearly) central
    # rig's epipolar constraints as well as (R, ±t) (the E-block changes sign only);
    # the depths' signs tell them apart. One pass: (R, ±t) and (H R, ±t) without a
    # margin, and (R, t) with the parallax margin.
    unit = t_ / jnp.linalg.norm(t_)
    H = 2.0 * jnp.outer(unit, unit) - jnp.eye(3, dtype=unit.dtype)
    margins = jnp.stack([0.0, 0.0, 0.0, 0.0, CONTRADICTED_PARALLAX * sigma]).astype(t_.dtype)
    n_plus, n_minus, n_H, n_Hm, n_far = jax.vmap(count)(
        jnp.stack([R_, R_, H @ R_, H @ R_, R_]), jnp.stack([t_, -t_, t_, -t_, t_]), margins)
    metric = (res == RESULTS.successful) & ~central
    wrong_sign = metric & (n_plus > 0.5 * total) & (n_minus < 0.1 * total)
    # The cost's pivots: the centres where given (as above), else where the lines meet.
    q1, q2 = (p1, p2) if origins is not None else jax.lax.stop_gradient(
        pivots(l1, l2, None))
    spread, flat = scale_spread(R_, t_, (cols[0], cols[1], V.cols(q1), V.cols(q2)), w,
                                jax.lax.stop_gradient(normal))
    weak = metric & (flat | (spread > jnp.maximum(jnp.linalg.norm(t_), 1.0)))
    flagged = runaway | wrong_sign | weak
    # A direction-only rotation that puts most rays behind at both signs while its
    # twist puts few there is the twist of the pose.
    twist = flagged & (jnp.minimum(n_plus, n_minus) > 0.5 * total) & (
        jnp.minimum(n_H, n_Hm) < 0.1 * total)
    R_out = jnp.where(twist, H @ R_, R)
    unit = jnp.where(jnp.where(twist, n_Hm < n_H, n_minus < n_plus), -unit, unit)
    res = RESULTS.where(flagged, RESULTS.successful, res)
    if check:
        contradicted = metric & ~flagged & (n_far > 0.5 * total)
        res = RESULTS.where(contradicted, RESULTS.rays_behind, res)
    return (R_out, jnp.where(flagged, unit, t), res, flagged,
            weak & ~runaway & ~wrong_sign & ~twist)


def scale_spread(R, t, cols, w, normal=None):
    """How well the data fix the length of ``t`` at the pose ``(R, t)`` (conditioned
    coordinates), from the Gauss-Newton normal equations ``H`` of the geometric cost
    (``cols``: ``gem_jax._costs.geometric_normal_eq``'s data without the weights)
    in the chart whose first axis is ``t̂``. Returns ``(spread, flat)``: ``spread`` the
    standard error of ``‖t‖``, ``σ̂ / √S`` with ``S`` the Schur complement of the
    other five chart directions in ``H`` and ``σ̂² = cost / (n − 6)`` over the ``n``
    weighted rows (``inf`` where ``S ≤ 0``); ``flat``, ``S`` at most ``10 ε`` times
    the curvature across ``t̂`` (the mean of the two other translation axes): the
    cost does not change with the length of ``t``, as for locally central rays of a
    rig that only translates (``10 ε`` lies between the rounding noise of ``S`` there
    and its smallest value on valid float32 problems). ``normal``: ``(cost, H, Γ0)``
    of the solver at ``(R, t)`` in chart axes ``Γ0``, which saves a pass over the
    data."""
    dtype = t.dtype
    G, _ = translation_frame(t)
    if normal is None:
        cost, H, _ = geometric_normal_eq(cols + (jnp.sqrt(w),), G)(R, t)
    else:  # the solver's own H at (R, t), turned from its chart axes G0 to G
        cost, H, G0 = normal
        T = jnp.eye(6, dtype=dtype).at[:3, :3].set(G0.T @ G)
        H = T.T @ H @ T
    h = H[1:, 0]
    Hr = H[1:, 1:]
    Hr = Hr + jnp.diag(rounding_floor(jnp.diagonal(Hr)))
    schur = H[0, 0] - h @ spd_solve(Hr, h[:, None])[:, 0]
    n = jnp.sum(w > 0).astype(dtype)
    var = cost / jnp.maximum(n - 6.0, 1.0)
    spread = jnp.where(schur > 0, jnp.sqrt(var / jnp.where(schur > 0, schur, 1.0)), jnp.inf)
    flat = schur <= 10 * jnp.finfo(dtype).eps * 0.5 * (H[1, 1] + H[2, 2])
    return spread, flat

"""Rays with origins and the robust estimator: the origin pivot on cross-camera data,
exact recovery with outliers, padding, hopeless problems in a batch, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gem_jax as gj
from gem_jax import sim

from .conftest import codes, errors

N = 120
B = 4


def _robust(l1, l2, o1, o2, w, key, thr):
    return gj.estimate_relative_pose_robust(
        l1, l2, w, threshold=thr, origins1=o1, origins2=o2, key=key, throw=False,
        max_samples=2000)  # the cap (not a multiple of the chunk): the hopeless problem runs to it


# One compilation (N, B fixed) for every float64 test: `gem_jax.batched` in chunks of
# two problems, each chunk vmapped (a hopeless problem shares its vmap with another).
robust = jax.jit(gj.batched(_robust, batch_size=2))


def _robust_guided(l1, l2, o1, o2, w, key, thr, sw):
    return gj.estimate_relative_pose_robust(
        l1, l2, w, threshold=thr, origins1=o1, origins2=o2, key=key, throw=False,
        max_samples=2000, sample_weights=sw)


robust_guided = jax.jit(gj.batched(_robust_guided, batch_size=2))


def _problems(n, seed=0, **kw):
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.vmap(lambda k: sim.make_problem(k, num_points=N, **kw))(keys)


def _run(probs, thr, w=None, seed=1):
    w = jnp.ones(probs.lines1.shape[:2]) if w is None else w
    keys = jax.random.split(jax.random.key(seed), probs.lines1.shape[0])
    thr = jnp.full((probs.lines1.shape[0],), thr, jnp.float64)  # not weakly typed: one compilation
    return robust(probs.lines1, probs.lines2, probs.origins1, probs.origins2, w, keys, thr)


def _rot_err(est, probs):
    return errors(est, probs)[0]


# refine without and with origins, 64 problems of N (one compilation, two tests)
_refine_both = jax.jit(jax.vmap(lambda a, b, o1, o2, R, t: (
    gj.refine(a, b, R, t, throw=False),
    gj.refine(a, b, R, t, origins1=o1, origins2=o2, throw=False))))


def test_origins_pivot_cross_camera():
    """Cross-camera pairs: pivoting each ray about its camera centre (origins) is
    measurably more accurate than about the point where the two lines come closest;
    on locally central data both pivots are the camera centre and agree."""
    kw = dict(noise_px=2.0, noise="gaussian", fov_deg=120.0)
    cross = _problems(64, seed=3, mode="cross_camera", **kw)
    f = _refine_both
    args = (cross.origins1, cross.origins2, cross.R, cross.t)
    old, new = f(cross.lines1, cross.lines2, *args)
    rms = lambda e: np.sqrt(np.mean(_rot_err(e, cross) ** 2))
    e_old, e_new = rms(old), rms(new)
    assert e_new < 0.9 * e_old, (e_new, e_old)
    # The origin pivots are the camera centres.
    p1, p2 = jax.vmap(lambda a, b, o1, o2: gj.pivots(a, b, (o1, o2)))(
        cross.lines1, cross.lines2, cross.origins1, cross.origins2)
    np.testing.assert_allclose(p1, cross.origins1, atol=1e-12)
    central = _problems(64, seed=5, **kw)
    old, new = f(central.lines1, central.lines2, central.origins1, central.origins2,
                 central.R, central.t)
    np.testing.assert_allclose(old.R, new.R, atol=1e-9)


def test_refine_reports_a_length_of_t_that_the_data_leave_open():
    """A rig that only translates, each point seen by the same camera in both frames:
    every camera's baseline is ``t``, so the cost is flat along ``t̂`` and the length
    of ``t`` is not determined. ``refine`` from the true pose (noise-free) returns
    the rotation, the unit direction of ``t`` and ``scale_observable`` False (reported
    as metric, the pipeline's ``‖t‖`` from its own start would be up to 1e5 times too
    long). With a small rotation (0.05 rad) the same problems are metric and exact."""
    keys = jax.random.split(jax.random.key(5), 64)
    dirs = jax.random.normal(jax.random.key(6), (64, 3))
    dirs = dirs / jnp.linalg.norm(dirs, axis=1, keepdims=True)
    for R, flat in ((jnp.eye(3), True), (gj.so3_exp(jnp.array([0.03, -0.04, 0.0])), False)):
        probs = jax.vmap(lambda k, tv: sim.make_problem(
            k, num_points=N, fov_deg=120.0, rotation=R, translation=tv))(keys, dirs)
        for est in _refine_both(probs.lines1, probs.lines2, probs.origins1, probs.origins2,
                                probs.R, probs.t):
            assert np.all(codes(est) == "successful")
            assert _rot_err(est, probs).max() < 1e-9
            np.testing.assert_array_equal(np.asarray(est.scale_observable), not flat)
            np.testing.assert_allclose(est.t, probs.t, atol=1e-9)  # ‖t_true‖ = 1


def test_refine_from_the_twisted_pair_fails_or_turns_back():
    """A rig 100 m from a 6 m scene (1 px, mixed rays, rotation 1 rad) is nearly
    central there, and the twisted pair of its pose, ``(H R, ±t)`` with ``H`` the half
    turn about ``t̂``, is a local minimum of the geometric cost. Refined from it,
    without the depths' test, every result is a success 177-180° off (metric or
    direction only). A metric minimum that most rays with parallax contradict is
    ``rays_behind`` (NaN), and a direction-only one is turned back by the depths'
    signs (a few degrees off, as direction-only rotations are in this family); from
    the true pose, none is flagged."""

    def family(k):
        k1, k2, k3 = jax.random.split(k, 3)
        axis, tdir = (v / jnp.linalg.norm(v) for v in jax.random.normal(k1, (2, 3)))
        return sim.make_problem(k3, num_points=N, noise_px=1.0, noise="gaussian",
                                fov_deg=120.0, mode="mixed", rotation=gj.so3_exp(axis),
                                translation=100.0 * tdir)

    probs = jax.vmap(family)(jax.random.split(jax.random.key(1), 32))
    probs = jax.tree_util.tree_map(lambda a: jnp.concatenate([a, a]), probs)  # 64, two signs
    u = probs.t / jnp.linalg.norm(probs.t, axis=1, keepdims=True)
    H = 2.0 * u[:, :, None] * u[:, None, :] - jnp.eye(3)[None]
    sign = jnp.repeat(jnp.array([1.0, -1.0]), 32)[:, None]
    x = (probs.lines1, probs.lines2, probs.origins1, probs.origins2)
    # Without and with origins (without them the cameras' stand-ins sign the depths).
    for est in _refine_both(*x, H @ probs.R, sign * probs.t):
        code = codes(est)
        behind = code == "rays_behind"
        ok = code == "successful"
        assert np.all(behind | ok) and behind.sum() >= 8 and ok.sum() >= 8, code
        assert np.all(np.isnan(np.asarray(est.R)[behind]))
        assert not np.any(np.asarray(est.scale_observable)[ok])
        assert _rot_err(est, probs)[ok].max() < 10.0
    for truth in _refine_both(*x, probs.R, probs.t):
        assert np.all(codes(truth) == "successful")
        assert _rot_err(truth, probs).max() < 10.0


def test_rays_from_rig_origins():
    rig = sim.make_rig(jax.random.key(0))
    cam = jnp.array([0, 1, 2, 3, 1])
    bearings = jax.random.normal(jax.random.key(1), (5, 3))
    lines, origins = gj.rays_from_rig(rig.centers, rig.rotations, cam, bearings)
    np.testing.assert_allclose(origins, rig.centers[cam])
    np.testing.assert_allclose(lines, gj.lines_from_rig(rig.centers, rig.rotations, cam, bearings))
    np.testing.assert_allclose(jnp.cross(origins, lines[:, :3]), lines[:, 3:], atol=1e-14)


def test_five_point_solver():
    """Nistér's five-point solver: the true essential matrix is among the roots (to
    1e-9) except where two roots fall into one cell of the root-bracketing grid
    (measured 93.4 % found here; 96.6 % on another generator)."""
    from gem_jax._fivept import essentials

    def one(k):
        k1, k2, k3 = jax.random.split(k, 3)
        R, t = sim.random_rotation(k1), jax.random.normal(k2, (3,))
        X = jax.random.normal(k3, (5, 3)) + jnp.array([[0.0, 0.0, 6.0]])
        X2 = X @ R.T + t[None]
        d1 = X / jnp.linalg.norm(X, axis=1, keepdims=True)
        d2 = X2 / jnp.linalg.norm(X2, axis=1, keepdims=True)
        E = gj.skew(t) @ R
        E = E / jnp.linalg.norm(E)
        Es, valid = essentials(d1, d2)
        res = jnp.abs(jnp.einsum("ni,kij,nj->kn", d2, Es, d1)).max(-1)
        err = jnp.minimum(jnp.linalg.norm(Es - E[None], axis=(1, 2)),
                          jnp.linalg.norm(Es + E[None], axis=(1, 2)))
        return jnp.min(jnp.where(valid, err, jnp.inf)), jnp.max(jnp.where(valid, res, 0.0))

    err, res = jax.jit(jax.vmap(one))(jax.random.split(jax.random.key(0), 500))
    assert np.mean(np.asarray(err) < 1e-9) > 0.9
    assert np.asarray(res).max() < 1e-9  # every returned root satisfies the five constraints



def test_polar_factor_and_its_derivative():
    """The at-rest rotation fit's polar factor (scaled Newton iteration): orthonormal,
    ``Rᵀ M`` symmetric positive definite, and its closed-form derivative (the exact
    factor's, not the unrolled steps') against central finite differences, forward
    and reverse, from near-orthogonal to far from it."""
    from gem_jax._rotation_only import polar as _polar

    f = lambda M: _polar(M, 8, True)

    @jax.jit
    @jax.vmap
    def check(M, dM, ct, h=1e-6):
        R, jvp = jax.jvp(f, (M,), (dM,))
        vjp = jax.vjp(f, M)[1](ct)[0]
        fd = (f(M + h * dM) - f(M - h * dM)) / (2 * h)
        S = R.T @ M
        return (jnp.abs(R.T @ R - jnp.eye(3)).max(), jnp.abs(S - S.T).max(),
                jnp.linalg.eigvalsh(S).min(), jnp.abs(jvp - fd).max(),
                jnp.sum(vjp * dM) - jnp.sum(ct * fd), jnp.abs(fd).max())

    k1, k2, k3, k4 = jax.random.split(jax.random.key(3), 4)
    scale = jnp.array([0.01, 0.3, 1.0, 3.0])[:, None, None]  # distance from orthogonal
    M = 2.0 * (jax.vmap(sim.random_rotation)(jax.random.split(k1, 4))
               + scale * jax.random.normal(k2, (4, 3, 3)))
    M = M * jnp.sign(jnp.linalg.det(M))[:, None, None]  # det > 0
    orth, sym, smin, d_fwd, d_rev, size = map(np.asarray, check(
        M, jax.random.normal(k3, (4, 3, 3)), jax.random.normal(k4, (4, 3, 3))))
    assert orth.max() < 1e-14 and sym.max() < 1e-12 * np.abs(np.asarray(M)).max() and smin.min() > 0
    assert np.all(d_fwd < 1e-7 * size) and np.all(np.abs(d_rev) < 1e-7 * size)

def test_robust_noise_free_half_outliers_exact():
    """Noise-free data with 50 % outliers: the exact pose and the exact inlier set."""
    probs = _problems(B, seed=7, outlier_fraction=0.5, num_cameras=2, fov_deg=120.0)
    est = _run(probs, 1e-7)
    assert np.all(codes(est) == "successful")
    assert _rot_err(est, probs).max() < 1e-8
    np.testing.assert_allclose(est.t, probs.t, atol=1e-8)
    np.testing.assert_array_equal(est.inliers, probs.inliers)
    assert np.all(est.scale_observable)


def _straight(seed, length=0.1, **kw):
    """Problems of a rig that only translates (R = I), ``length`` m in a random
    direction."""
    def one(k):
        d = jax.random.normal(jax.random.fold_in(k, 1), (3,))
        return sim.make_problem(k, num_points=N, rotation=jnp.eye(3), fov_deg=120.0,
                                translation=length * d / jnp.linalg.norm(d), **kw)
    return jax.vmap(one)(jax.random.split(jax.random.key(seed), B))


def test_robust_straight_motion_leaves_the_scale_open():
    """Locally central rays of a rig that only translates: every camera's baseline is
    ``t``, so its length is not observable. Noise-free, 25 % outliers: the exact
    rotation and inlier set, the exact direction of ``t`` as a unit vector with
    `scale_observable` False. Left to the samples' scales (noise over noise, down to
    1e-13 m), ``t`` goes to rounding level and through zero to ``−t``, and the
    cheirality test then rejects most true inliers (F1 0.05-0.5 on 8 of 64). At 1 px
    the direction and the inliers hold too. At rest (``t = 0``) every epipolar
    geometry with ``R`` fits, wrong matches too: the rotation alone is fit, ``t = 0``
    (with ``t`` free, wrong matches are accepted: F1 0.945 over 128 noise-free
    problems)."""
    probs = _straight(11, outlier_fraction=0.25)
    est = _run(probs, 1e-7)
    assert np.all(codes(est) == "successful")
    assert _rot_err(est, probs).max() < 1e-8
    assert not np.any(est.scale_observable)
    np.testing.assert_allclose(est.t, probs.t / 0.1, atol=1e-8)
    np.testing.assert_array_equal(est.inliers, probs.inliers)
    probs = _straight(12, outlier_fraction=0.25, noise_px=1.0)
    est = _run(probs, 2.0 / 800)
    assert np.all(codes(est) == "successful")
    assert _rot_err(est, probs).max() < 0.5
    cos = np.sum(np.asarray(est.t) * np.asarray(probs.t), 1) / np.linalg.norm(
        np.asarray(est.t), axis=1) / 0.1
    assert cos.min() > np.cos(np.radians(10.0)), cos
    gt, inl = np.asarray(probs.inliers), np.asarray(est.inliers)
    f1 = 2 * (inl & gt).sum(1) / (inl.sum(1) + gt.sum(1))
    assert f1.min() > 0.95, f1
    probs = _straight(13, length=0.0, outlier_fraction=0.25)
    est = _run(probs, 1e-7)
    assert np.all(codes(est) == "successful")
    assert _rot_err(est, probs).max() < 1e-8
    np.testing.assert_allclose(est.t, 0.0, atol=1e-8)
    np.testing.assert_array_equal(est.inliers, probs.inliers)
    assert np.all(est.scale_observable)
    # At rest, 1 px, and the same problems 10 km from the origin: the pose changes as
    # geometry says, t' = t + o − R o (t = 0 turned the rig about the far origin: ~1 m
    # off at the rotation's 1e-4 rad of noise). The two searches need not agree to
    # rounding: at rest the scale is barely observable (baselines (R − I) c of 1e-4 m),
    # and conditioned inputs 1e-11 apart send them to different near-optimal poses.
    probs = _straight(14, length=0.0, outlier_fraction=0.25, noise_px=1.0)
    o = jnp.array([6000.0, -3000.0, 7400.0])
    shift = lambda l: l.at[..., 3:].add(jnp.cross(jnp.broadcast_to(o, l[..., :3].shape),
                                                  l[..., :3]))
    far = probs.__class__(**{**probs.__dict__, "lines1": shift(probs.lines1),
                             "lines2": shift(probs.lines2),
                             "origins1": probs.origins1 + o[None, None],
                             "origins2": probs.origins2 + o[None, None]})
    est, est_far = _run(probs, 2.0 / 800), _run(far, 2.0 / 800)
    back = est_far.t - o[None] + jnp.einsum("bij,j->bi", est_far.R, o)
    for e, t in ((est, est.t), (est_far, back)):
        assert np.all(codes(e) == "successful")
        assert _rot_err(e, probs).max() < 0.1
        metric = np.asarray(e.scale_observable)  # elsewhere t is a unit direction
        assert metric.sum() >= B // 2
        assert np.abs(np.asarray(t)[metric]).max() < 5e-3, t


def test_robust_noisy_outliers_padding_and_a_hopeless_problem():
    """1 px noise and 25 % outliers; padded rows (weight 0, zero lines) are ignored;
    a problem of outliers only fails with a code and NaN, the others are unaffected."""
    probs = _problems(B, seed=8, outlier_fraction=0.25, noise_px=1.0, fov_deg=120.0)
    hopeless = _problems(B, seed=9, outlier_fraction=1.0, noise_px=1.0)  # B: shapes seen before
    probs = jax.tree_util.tree_map(lambda a, b: a.at[0].set(b[0]), probs, hopeless)
    pad = jnp.arange(N) >= N - 10  # the last 10 rows are padding, full of zeros
    w = jnp.broadcast_to(~pad, (B, N)).astype(float)
    zero = lambda x: jnp.where(pad[None, :, None], 0.0, x)
    padded = probs.__class__(**{**probs.__dict__, "lines1": zero(probs.lines1),
                                "lines2": zero(probs.lines2)})
    est = _run(padded, 2.0 / 800, w)
    c = codes(est)
    assert c[0] == "too_few_inliers"
    assert int(est.samples[0]) == 2000  # the cap exactly, the last chunk drawing what is left
    assert np.all(np.isnan(np.asarray(est.R[0]))) and not np.any(est.inliers[0])
    assert np.all(c[1:] == "successful")
    assert _rot_err(est, probs)[1:].max() < 0.2
    gt = np.asarray(probs.inliers[1:]) & ~np.asarray(pad)
    inl = np.asarray(est.inliers[1:])
    assert not np.any(inl[:, np.asarray(pad)])
    f1 = 2 * (inl & gt).sum(1) / (inl.sum(1) + gt.sum(1))
    assert f1.min() > 0.95, f1
    again = _run(padded, 2.0 / 800, w)  # deterministic for a given key
    np.testing.assert_array_equal(again.R, est.R)


def test_robust_on_a_matchers_problems():
    """:func:`gem_jax.sim.make_matched_problem` at its defaults (half of the wrong
    matches structured: a moving object, repeated structure, the vehicle's body; noise
    three times larger in one camera and growing to the border), 4 px: the pose, most
    right matches kept, few wrong ones, every kind of wrong match mostly rejected,
    pooled over the problems. Every pose is checked, not a median: a hypothesis that is
    polished only when it beats the best polished pose (rather than every unpolished
    one so far) loses the right matches of a whole camera on one of these four."""
    keys = jax.random.split(jax.random.key(21), B)
    probs = jax.vmap(lambda k: sim.make_matched_problem(k, num_points=N))(keys)
    est = _run(probs, 4.0 / 800)
    assert np.all(codes(est) == "successful")
    err = _rot_err(est, probs)
    assert err.max() < 0.6, err
    inl, kind = np.asarray(est.inliers), np.asarray(probs.kind)
    right = kind == sim.MATCH_KINDS.index("right")
    assert inl[right].mean() > 0.7 and inl[~right].mean() < 0.1
    for k in np.unique(kind[~right]):
        assert inl[kind == k].mean() < 0.5, sim.MATCH_KINDS[k]


def test_cheirality_tells_a_pose_from_its_twisted_pair():
    """The Sampson error is blind to the sign of depth: on a central rig the twisted
    pair (R turned by π about the baseline) fits every correspondence as well as the
    true pose. `behind` flags it (most rays meet behind a camera) and not the true
    pose, also at zero baseline, where every depth is noise (1 px here)."""
    from gem_jax._costs import behind
    from gem_jax import _columns as V
    for t in (None, jnp.zeros(3)):
        p = sim.make_problem(jax.random.key(3), num_points=N, rig="central", noise_px=1.0,
                             fov_deg=120.0, translation=t)
        d1, d2 = V.cols(p.lines1[:, :3]), V.cols(p.lines2[:, :3])
        o1, o2 = V.cols(p.origins1), V.cols(p.origins2)
        flags = lambda R, t: np.asarray(behind(R, t, d1, d2, o1, o2, 4 * 2.0 / 800))
        assert not flags(p.R, p.t).any()
        if t is None:
            b = p.t / jnp.linalg.norm(p.t)
            twisted = (2 * jnp.outer(b, b) - jnp.eye(3)) @ p.R  # rotation by π about b
            r = gj.geometric_residuals(twisted, p.t, p.lines1, p.lines2, p.origins1,
                                       p.origins2)
            assert np.abs(np.asarray(r)).max() < 4 / 800  # as good a fit as the truth
            assert flags(twisted, p.t).mean() > 0.9


def test_robust_nearly_central_rig():
    """Cameras 1 mm apart, 1 px noise, 25 % outliers: the metric scale is barely
    determined and the final refinement may run off along it. The rotation is kept
    (success, under 0.5°); a refinement that did not converge says so (`refined`
    False), and a runaway scale comes back as a unit `t` with `scale_observable`
    False. Without the cheirality test two of these twelve are silent twisted pairs,
    180° off with a success code."""
    n_kept = 0
    for seed in (4, 5, 6):
        probs = _problems(B, seed=seed, outlier_fraction=0.25, noise_px=1.0, fov_deg=120.0,
                          offset=1e-3)
        est = _run(probs, 2.0 / 800)
        assert np.all(codes(est) == "successful")
        assert _rot_err(est, probs).max() < 0.5
        tn = np.linalg.norm(np.asarray(est.t), axis=1)
        tn_true = np.linalg.norm(np.asarray(probs.t), axis=1)
        unobservable = ~np.asarray(est.scale_observable)
        np.testing.assert_allclose(tn[unobservable], 1.0, rtol=1e-12)
        assert np.all(tn < 100 * tn_true)
        # Not refined yet metric: the LO-RANSAC pose (or the last iterate) kept, whose
        # scale did not run off: ‖t‖ of the truth's order (within 3x), no runaway.
        kept = ~np.asarray(est.refined) & ~unobservable
        assert np.all((tn[kept] < 3 * tn_true[kept]) & (tn[kept] > tn_true[kept] / 3))
        n_kept += kept.sum()
        assert np.all(np.isfinite(np.asarray(est.cost)))
    assert n_kept >= 1  # problem 2 of seed 5 (‖t‖ 1.36 against 2.13): the check ran


def test_robust_bad_input():
    p = sim.make_problem(jax.random.key(0), num_points=N)
    args = (p.lines1, p.lines2)
    with pytest.raises(ValueError, match="threshold"):
        gj.estimate_relative_pose_robust(*args, threshold=0.0)
    with pytest.raises(ValueError, match="lines1"):
        gj.estimate_relative_pose_robust(p.lines1[:5], p.lines2[:5], threshold=1e-3)
    with pytest.raises(ValueError, match="origins2"):
        gj.estimate_relative_pose_robust(*args, threshold=1e-3, origins1=p.origins1)
    with pytest.raises(ValueError, match="origins1"):
        gj.estimate_relative_pose_robust(*args, threshold=1e-3, origins1=p.origins1[:5],
                                         origins2=p.origins2)
    probs = _problems(B, seed=1)
    bad = probs.lines1.at[0, 3, 2].set(jnp.nan)
    est = _run(probs.__class__(**{**probs.__dict__, "lines1": bad}), 1e-3)
    assert codes(est)[0] == "nonfinite_input"
    assert np.all(np.isnan(np.asarray(est.R[0])))
    keys = jax.random.split(jax.random.key(0), B)
    w = jnp.ones((B, N))
    est = robust(probs.lines1, probs.lines2, probs.origins1, probs.origins2, w, keys,
                 jnp.array([-1.0, 1e-3, 1e-3, 1e-3]))
    assert codes(est)[0] == "bad_threshold" and codes(est)[1] == "successful"


def test_robust_float32_vmapped_and_its_gradient():
    """float32 under `jax.vmap`, and the gradient through the final refinement (the
    inlier set held fixed) in the same compilation: finite and not zero; with equal
    sample weights (uniform draws) for one problem and guided draws for the other."""
    probs = _problems(2, seed=2, outlier_fraction=0.25, noise_px=1.0, fov_deg=120.0,
                      dtype=jnp.float32)
    sw = jnp.stack([jnp.ones(N), jnp.where(probs.inliers[1], 0.8, 0.3)]).astype(jnp.float32)

    def loss(l1, l2, o1, o2, sw):
        est = gj.estimate_relative_pose_robust(l1, l2, threshold=2.0 / 800, origins1=o1,
                                               origins2=o2, sample_weights=sw, throw=False)
        return jnp.sum(est.R * jnp.arange(9.0, dtype=l1.dtype).reshape(3, 3)), est

    g, est = jax.jit(jax.vmap(jax.grad(loss, has_aux=True)))(
        probs.lines1, probs.lines2, probs.origins1, probs.origins2, sw)
    assert est.R.dtype == jnp.float32 and g.dtype == jnp.float32
    assert np.all(codes(est) == "successful")
    assert _rot_err(est, probs).max() < 0.5
    assert np.all(np.isfinite(np.asarray(g)))
    assert np.all(np.abs(np.asarray(g)).reshape(2, -1).max(1) > 0)


def test_a_frame_pair_with_no_true_match_is_rejected_early():
    """1000 wrong matches over 12 camera pairs (frames that share no scene): the best
    pose collects more than ``min_inliers`` chance inliers, no more than chance, so the
    result is a failure code; and the search ends at ``min_inlier_ratio``'s bound, long
    before ``max_samples``."""
    p = sim.make_problem(jax.random.key(0), num_points=1000, noise_px=1.0, fov_deg=120.0,
                         outlier_fraction=1.0, mode="cross_camera")
    est = gj.estimate_relative_pose_robust(p.lines1, p.lines2, threshold=2.0 / 800,
                                           origins1=p.origins1, origins2=p.origins2,
                                           throw=False)
    assert codes(est) == "too_few_inliers"
    assert np.all(np.isnan(np.asarray(est.R))) and not np.any(est.inliers)
    assert int(est.samples) < 65536 // 2


def _guided(probs, sw, thr=2.0 / 800, seed=1):
    n = probs.lines1.shape[0]
    keys = jax.random.split(jax.random.key(seed), n)
    return robust_guided(probs.lines1, probs.lines2, probs.origins1, probs.origins2,
                         jnp.ones((n, N)), keys, jnp.full((n,), thr, jnp.float64),
                         jnp.asarray(sw, jnp.float64))  # not weakly typed: one compilation


def test_guided_sampling():
    """Sample weights: all equal, the same samples, inliers and pose as none (the pose
    to rounding: the two programs are compiled apart, and XLA fuses them apart); an
    informative score (60 % wrong matches), fewer samples; a wrong prior (right matches
    weighted 0) at 50 %, still found through the uniform share (at 70 % it would need
    five times the uniform sampler's samples, beyond ``max_samples``); bad weights,
    result codes."""
    probs = _problems(B, seed=3, outlier_fraction=0.6, noise_px=0.5, fov_deg=90.0)
    base = _run(probs, 2.0 / 800)
    same = _guided(probs, jnp.full((B, N), 2.5))
    assert np.array_equal(base.samples, same.samples)
    assert np.array_equal(base.inliers, same.inliers)
    assert np.array_equal(codes(base), codes(same))
    np.testing.assert_allclose(same.R, base.R, rtol=0, atol=1e-12)
    np.testing.assert_allclose(same.t, base.t, rtol=0, atol=1e-11)
    rng = np.random.default_rng(0)
    inl = np.asarray(probs.inliers)
    score = np.where(inl, rng.beta(4, 2, inl.shape), rng.beta(2, 3, inl.shape))
    good = _guided(probs, jnp.asarray(score))
    half = _problems(B, seed=4, outlier_fraction=0.5, noise_px=0.5, fov_deg=90.0)
    wrong = _guided(half, ~half.inliers * 1.0)
    for name, est, p in (("uniform", base, probs), ("guided", good, probs),
                         ("wrong prior", wrong, half)):
        assert np.all(codes(est) == "successful"), (name, codes(est), est.samples)
        assert _rot_err(est, p).max() < 0.5
    assert np.sum(good.samples) < 0.6 * np.sum(base.samples)
    sw = jnp.asarray(score).at[0, 3].set(jnp.nan).at[1, 5].set(-1.0).at[2].set(0.0)
    assert list(codes(_guided(probs, sw))) == ["bad_sample_weights"] * 3 + ["successful"]
    with pytest.raises(ValueError, match="sample_weights"):
        gj.estimate_relative_pose_robust(probs.lines1[0], probs.lines2[0], threshold=1e-3,
                                         sample_weights=jnp.ones(N - 1))


def test_guided_chance_is_a_lower_bound():
    """The stopping rule's chance of a good guided sample
    (``gem_jax._robust.sampler.good_chance``) bounds from below the share of good
    samples among 20,000 guided draws, in each of three camera pairs; with equal
    weights it is the uniform chance."""
    from gem_jax._robust.sampler import DRAWS, draw, good_chance, groups, make_guide

    rng = np.random.default_rng(1)
    sizes, scales = (9, 14, 17), 2
    n = sum(sizes)
    o1 = jnp.asarray(np.repeat(rng.normal(size=(3, 3)), sizes, axis=0))
    o2 = o1 + 1.0
    valid = jnp.ones(n, bool)
    raw = jnp.asarray(rng.uniform(0.05, 1.0, n))
    inl = jnp.asarray(rng.uniform(size=n) < 0.6 + 0.3 * np.asarray(raw))
    order, start, size, gid, nv = groups(o1, o2, valid, raw)
    eligible = size >= 5
    uniform = jnp.full(n, 1.0 / n)
    for w in (raw / jnp.max(raw), jnp.ones(n)):
        guide = make_guide(w[order], gid, start, valid, eligible, uniform)
        sinl = inl[order].astype(jnp.float64)
        bound = good_chance(sinl, gid, size, eligible, nv.astype(jnp.float64), False,
                            scales, guide)
        plain = good_chance(sinl, gid, size, eligible, nv.astype(jnp.float64), False,
                            scales)
        u = jax.random.uniform(jax.random.key(0), (20000, DRAWS + scales), jnp.float64)
        mem, oth, _ = jax.jit(jax.vmap(lambda u: draw(u, jnp.cumsum(guide.anchor), start, size,
                                                      nv, guide, jnp.asarray(True))))(u)
        good = np.all(np.asarray(sinl)[np.asarray(mem)] > 0, 1) & np.any(
            np.asarray(sinl)[np.asarray(oth)] > 0, 1)
        for g0 in np.unique(np.asarray(start)):
            drawn = np.asarray(start)[np.asarray(mem[:, 0])] == g0
            share = good[drawn].mean()
            # the bound is for the mixture with the uniform share: its guided part
            lo = float(bound[g0] - 0.2 * plain[g0]) / 0.8 if not guide.equal else float(bound[g0])
            assert share >= lo - 4 * np.sqrt(share * (1 - share) / drawn.sum()) - 1e-3
            if guide.equal:
                np.testing.assert_allclose(bound[g0], plain[g0], rtol=1e-12)
                np.testing.assert_allclose(share, plain[g0], atol=4 * np.sqrt(share / drawn.sum()))
        assert np.all(np.asarray(mem[:, 1:]) != np.asarray(mem[:, :1]))  # distinct

"""Estimators: noise-free recovery in every observable mode, accuracy under noise,
gradients through the solution, bad input and degenerate geometry."""

import types

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gem_jax as gj
from gem_jax import sim

from .conftest import N, codes, direction_error_deg, errors, problems

B = 8  # every batched pipeline call uses this batch size: one compilation


def _pipeline(l1, l2):
    lin = gj.linear_17pt(l1, l2, throw=False)
    con = gj.constrained_17pt(l1, l2, throw=False)
    ref = gj.estimate_relative_pose(l1, l2, throw=False)
    return lin, con, ref


pipeline = jax.jit(jax.vmap(_pipeline))


MODES = {
    "locally_central": dict(),
    "fov120": dict(fov_deg=120.0),
    "cross_camera": dict(mode="cross_camera"),
    "mixed": dict(mode="mixed"),
    "axial_cross_camera": dict(rig="axial", mode="cross_camera"),
    "generic": dict(rig="generic"),
    "pure_rotation": dict(translation=jnp.zeros(3)),
    "large_translation": dict(translation=jnp.array([60.0, -48.0, 64.0])),  # ‖t‖ = 100
}


@pytest.mark.parametrize("mode", list(MODES))
def test_noise_free_recovery(mode):
    probs = problems(B, num_points=N, **MODES[mode])
    for i, est in enumerate(pipeline(probs.lines1, probs.lines2)):
        re, te = errors(est, probs)
        assert np.all(codes(est) == "successful")
        assert np.all(est.scale_observable)
        tnorm = np.linalg.norm(np.asarray(probs.t), axis=1)
        # At ‖t‖ = 100 m frame-2 rays are nearly parallel: the linear least-squares t
        # is ill-conditioned (measured ~6e-9 relative), and the constrained estimate,
        # which minimizes xᵀPx with the 18×18 moment matrix, has a rounding floor of
        # ~1e-9 relative (measured 0.9-1.1e-9 with jax 0.10); the refined one 1e-13.
        rel_tol = 1e-8 if (mode == "large_translation" and i < 2) else 1e-9
        assert re.max() < 1e-9 * 180 / np.pi and np.all(te < rel_tol * (1 + tnorm))


def test_central_rig_reports_unobservable_scale():
    probs = problems(B, num_points=N, rig="central")
    for est in pipeline(probs.lines1, probs.lines2):
        assert np.all(codes(est) == "successful")
        assert not np.any(est.scale_observable)
        re, _ = errors(est, probs)
        assert re.max() < 1e-8
        tdir = np.asarray(probs.t) / np.linalg.norm(np.asarray(probs.t), axis=1, keepdims=True)
        est_dir = np.asarray(est.t) / np.linalg.norm(np.asarray(est.t), axis=1, keepdims=True)
        assert np.abs(est_dir - tdir).max() < 1e-8


def test_exactly_17_points():
    # Padded to 100 rows of weight 0 (copies of row 0): the rank test's compilation.
    probs = problems(4, num_points=17)
    rows = np.r_[np.arange(17), np.zeros(83, int)]
    w = jnp.asarray(np.broadcast_to(np.r_[np.ones(17), np.zeros(83)], (4, 100)))
    est = linear_batch(probs.lines1[:, rows], probs.lines2[:, rows], w)
    re, te = errors(est, probs)
    assert np.all(codes(est) == "successful") and re.max() < 1e-8 and te.max() < 1e-8


linear_batch = jax.jit(jax.vmap(lambda a, b, w: gj.linear_17pt(a, b, w, throw=False)))


def test_rank_test_in_float32_as_in_float64():
    """The rank test of the linear stage gives the same verdict in both precisions.
    In float32 it reads the spectrum of the QR factor of the reduced system: read from
    the reduced system formed from ``P``, whose rounding and ridge bias are ~1e3 ε of
    its trace, four valid but weak problems of the fuzz (third eigenvalue of the
    reduced system 3.5-5.3e-5 of its trace) come back ``rank_deficient`` in float32
    only, and of 17-point problems with only 15 distinct rows (three null directions)
    23 of 1024 pass it in float32 (4 of them shown here, padded to the weak problems'
    100 rows with weight 0: one compilation per dtype), some as successes 24° off
    later."""
    keys = jax.random.split(jax.random.key(15), 8192)[np.array([706, 5336, 5577, 8170])]
    weak = jax.vmap(lambda k: sim.make_problem(k, num_points=100, noise_px=1.0,
                                               fov_deg=120.0))(keys)
    keys = jax.random.split(jax.random.key(1), 1024)[np.array([36, 47, 68, 126])]
    dup = jax.vmap(lambda k: sim.make_problem(k, num_points=17, mode="mixed"))(keys)
    rows = np.r_[np.arange(15), np.arange(2), np.zeros(83, int)]  # 15 distinct rows of 17
    w_dup = np.broadcast_to(np.r_[np.ones(17), np.zeros(83)], (4, 100))
    for dtype in (jnp.float32, jnp.float64):
        est = linear_batch(weak.lines1.astype(dtype), weak.lines2.astype(dtype),
                           jnp.ones((4, 100), dtype))
        assert np.all(codes(est) == "successful")
        assert errors(est, weak)[0].max() < 1.0
        est = linear_batch(dup.lines1[:, rows].astype(dtype), dup.lines2[:, rows].astype(dtype),
                           jnp.asarray(w_dup, dtype))
        assert np.all(codes(est) == "rank_deficient")
        assert np.all(np.isnan(np.asarray(est.R)))


def test_accuracy_under_noise_constrained_beats_linear():
    """1 px, 120° field of view: the constrained estimate beats the unconstrained one
    and the geometric refinement beats both (medians over 24 problems)."""
    ests = []
    for seed in (1, 2, 3):
        probs = problems(B, seed=seed, num_points=N, noise_px=1.0, fov_deg=120.0)
        ests.append((probs, pipeline(probs.lines1, probs.lines2)))
    med = [np.median(np.concatenate([errors(e[i], p)[0] for p, e in ests])) for i in range(3)]
    lin, con, ref = ests[0][1]
    assert all(np.all(codes(e) == "successful") for e in (lin, con, ref))
    assert med[1] < med[0] and med[2] < med[1]


def test_float32_iterations_settle():
    """float32, 100 points at 1 px: the constrained and refined iterations converge in
    a few steps, as in float64. Where the constrained one evaluates ``xᵀ P x`` (~5 %
    rounding error) instead of ``‖F x‖²`` and the Gauss-Newton floor damps the weak
    scale-of-t direction, 5 % of constrained and 1.5 % of refined estimates take 9-30
    steps."""
    probs = problems(64, seed=5, num_points=100, noise_px=1.0, fov_deg=120.0,
                      dtype=jnp.float32)
    lin, con, ref = pipeline(probs.lines1, probs.lines2)
    for est in (con, ref):
        assert est.R.dtype == jnp.float32 and np.all(codes(est) == "successful")
        assert np.max(est.steps) <= 8
    assert np.median(errors(ref, probs)[0]) < 0.05


plain_constrained = jax.jit(jax.vmap(
    lambda a, b: gj.constrained_17pt(a, b, objective="algebraic", throw=False)))


def test_constrained_normalized_objective_is_not_pulled_toward_identity():
    """Locally central data: ``(R, t) = (I, 0)`` zeroes every residual ``l2ᵀ 𝓔 l1``
    whatever the noise (each pair of lines meets), so the plain algebraic objective
    has an exact zero there and at high noise pulls the estimate toward it: ``‖t‖``
    shrinks. Normalized by ``‖[t]× R‖`` (the default) the zero is gone and ``‖t‖`` is
    unbiased to a few percent; the rotation error drops below the linear one's."""
    probs = problems(B, seed=5, num_points=N, noise_px=8.0, fov_deg=120.0)
    at_identity = jax.vmap(lambda a, b: jnp.sum(
        gj.algebraic_residuals(jnp.eye(3), jnp.zeros(3), a, b) ** 2))(probs.lines1, probs.lines2)
    plain = plain_constrained(probs.lines1, probs.lines2)
    lin, norm, _ = pipeline(probs.lines1, probs.lines2)
    assert np.all(codes(plain) == "successful") and np.all(codes(norm) == "successful")
    assert np.all(np.asarray(at_identity) < 1e-20 * np.asarray(plain.cost))
    tn = np.linalg.norm(np.asarray(probs.t), axis=1)
    shrink = {k: np.median(np.linalg.norm(np.asarray(e.t), axis=1) / tn)
              for k, e in (("plain", plain), ("normalized", norm))}
    assert shrink["plain"] < 0.8 and 0.9 < shrink["normalized"] < 1.2, shrink
    rot = {k: np.median(errors(e, probs)[0]) for k, e in
           (("linear", lin), ("plain", plain), ("normalized", norm))}
    assert rot["normalized"] < 0.6 * min(rot["linear"], rot["plain"]), rot
    # A rig rotating in place (t = 0, R ≠ I): the normalization must stay regular
    # there (dividing by ‖[t]× R‖² instead failed on 8 of 256 such problems).
    probs = problems(B, seed=6, num_points=N, noise_px=1.0, fov_deg=120.0,
                      translation=jnp.zeros(3))
    plain = plain_constrained(probs.lines1, probs.lines2)
    _, norm, _ = pipeline(probs.lines1, probs.lines2)
    # (one of these 8 needs 43 Gauss-Newton steps, more than the default 30)
    assert np.sum(codes(norm) == "successful") >= 7 and np.all(np.isfinite(np.asarray(norm.t)))
    assert np.median(errors(norm, probs)[0]) < 1.2 * np.median(errors(plain, probs)[0])
    assert np.median(errors(norm, probs)[1]) < 0.05


def test_eager_jit_vmap_agree():
    probs = problems(B, seed=2, num_points=N, noise_px=1.0)
    batched = pipeline(probs.lines1, probs.lines2)
    # One problem, each estimator compiled on its own (called directly, ``throw=True``
    # runs the ``throw=False`` program: the one the bad-values test uses).
    l1, l2 = probs.lines1[1], probs.lines2[1]
    eager = (gj.linear_17pt(l1, l2), gj.constrained_17pt(l1, l2),
             gj.estimate_relative_pose(l1, l2))
    for b, e in zip(batched, eager):
        np.testing.assert_allclose(b.R[1], e.R, atol=1e-10)
        np.testing.assert_allclose(b.t[1], e.t, atol=1e-10)
    # Inside a user's jax.jit that captures the data (no tracer among the arguments),
    # with gem_jax.COMPILER_OPTIONS passed on: the outer jit's options rule, no error.
    inner = jax.jit(lambda: gj.linear_17pt(l1, l2, throw=False),  # (all share filter_jit)
                    compiler_options=gj.COMPILER_OPTIONS)()
    np.testing.assert_allclose(inner.R, eager[0].R, atol=1e-10)


def test_nearly_central_rig_gives_the_rotation_and_the_direction_of_t():
    """Cameras 1 mm apart, 1 px: the metric scale is barely determined. Of this
    batch's constrained estimates two run off along the scale (``scale_diverged``)
    and four converge with ``t`` pointing the wrong way (a nearly central rig's
    Sampson error hardly tells ``t`` from ``−t``). Without the refinement's
    direction-only test the pipeline returns those as they are (measured on 1,024
    such problems: 289 ``scale_diverged``, 288 of the 735 successes with ``t``
    reversed). With it every refined estimate is a success with the right rotation
    and the right direction of ``t``; where the scale is not determined, a unit ``t``
    with ``scale_observable`` False."""
    probs = problems(B, seed=6, num_points=N, noise_px=1.0, offset=1e-3)
    _, con, ref = pipeline(probs.lines1, probs.lines2)
    assert np.sum(codes(con) == "scale_diverged") == 2
    assert np.sum((codes(con) == "successful") & (direction_error_deg(con.t, probs.t) > 90)) == 4
    assert np.all(codes(ref) == "successful")
    re, _ = errors(ref, probs)
    assert re.max() < 0.5 and direction_error_deg(ref.t, probs.t).max() < 2.0
    unobservable = ~np.asarray(ref.scale_observable)
    assert 0 < unobservable.sum() < B
    np.testing.assert_allclose(np.linalg.norm(ref.t, axis=1)[unobservable], 1.0, rtol=1e-12)


@pytest.mark.parametrize("jit", [False, True])
def test_bad_shapes_raise_value_error(jit):
    wrap = jax.jit if jit else (lambda f: f)
    p = sim.make_problem(jax.random.key(5), num_points=20)
    with pytest.raises(ValueError, match="at least 17"):
        wrap(gj.linear_17pt)(p.lines1[:16], p.lines2[:16])
    with pytest.raises(ValueError, match="same number"):
        wrap(gj.constrained_17pt)(p.lines1, p.lines2[:18])
    with pytest.raises(ValueError, match=r"`lines1` must have shape \(N, 6\)"):
        wrap(gj.estimate_relative_pose)(p.lines1[:, :5], p.lines2)
    with pytest.raises(ValueError, match="`weights`"):
        wrap(gj.linear_17pt)(p.lines1, p.lines2, jnp.ones(3))
    with pytest.raises(ValueError, match="`t0`"):
        wrap(gj.refine)(p.lines1, p.lines2, jnp.eye(3), jnp.zeros(2))
    with pytest.raises(ValueError, match="`method`"):
        gj.estimate_relative_pose(p.lines1, p.lines2, method="magic")


def test_bad_values_give_result_codes_and_do_not_abort_a_batch():
    probs = problems(B, seed=6, num_points=N)
    l1 = probs.lines1.at[1, 3, 2].set(jnp.nan)  # NaN in problem 1
    l1 = l1.at[2, 5, :3].set(0.0)  # zero-length direction in problem 2
    l2 = probs.lines2
    for est in pipeline(l1, l2):
        c = codes(est)
        assert c[0] == "successful" and np.all(c[3:] == "successful")
        assert c[1] == "nonfinite_input" and c[2] == "degenerate_lines"
        assert np.all(np.isnan(np.asarray(est.R[1:3])))
        re, _ = errors(est, probs)
        assert re[[0, 3, 4, 5, 6, 7]].max() < 1e-8
    with pytest.raises(eqx.EquinoxRuntimeError, match="NaN or inf"):
        gj.estimate_relative_pose(l1[1], l2[1])


def test_throw_is_checked_on_the_host_by_one_program(caplog):
    """Called directly, ``throw=True`` and ``throw=False`` run one compiled program,
    which holds no host callback (so JAX's persistent cache can keep it): the code is
    checked after the call. Inside a trace, ``throw=True`` is ``eqx.error_if``."""
    probs = problems(B, seed=6, num_points=N)
    l1, l2 = probs.lines1[1], probs.lines2[1]
    bad = l1.at[3, 2].set(jnp.nan)
    with jax.log_compiles():
        assert codes(gj.linear_17pt(l1, l2, throw=False)) == "successful"
        caplog.clear()
        with pytest.raises(eqx.EquinoxRuntimeError, match="NaN or inf"):
            gj.linear_17pt(bad, l2)
        assert codes(gj.linear_17pt(bad, l2, throw=False)) == "nonfinite_input"
    assert not [r for r in caplog.records if "linear_17pt" in r.getMessage()
                and "ompil" in r.getMessage()]
    def jaxpr(throw):
        return str(jax.make_jaxpr(lambda a, b: gj.linear_17pt(a, b, throw=throw))(l1, l2))

    assert "callback" not in jaxpr(False) and "callback" in jaxpr(True)


def test_rank_deficient_axial_locally_central_is_reported():
    probs = problems(B, seed=7, num_points=N, rig="axial", noise_px=1.0)
    lin, con, ref = pipeline(probs.lines1, probs.lines2)
    for est in (lin, con, ref):
        assert np.all(codes(est) == "rank_deficient")


def _two_camera_problem(rng, counts):
    """Noise-free locally central rays, ``counts`` of them per camera (cameras 0.5 m
    from the rig's centre in random directions, points all around at 4-8 m)."""
    R = np.asarray(gj.so3_exp(jnp.asarray(rng.normal(size=3) * 0.2)))
    t = rng.normal(size=3)
    cams = rng.normal(size=(len(counts), 3))
    cams = 0.5 * cams / np.linalg.norm(cams, axis=1, keepdims=True)
    c = np.repeat(cams, counts, 0)
    X = rng.normal(size=(len(c), 3))
    X = X / np.linalg.norm(X, axis=1, keepdims=True) * rng.uniform(4, 8, (len(c), 1))
    unit = lambda v: v / np.linalg.norm(v, axis=1, keepdims=True)
    d1, d2 = unit(X - c), unit(X @ R.T + t - c)
    line = lambda d: np.concatenate([d, np.cross(c, d)], 1)
    return line(d1), line(d2), c, R, t, cams


def test_all_but_one_ray_on_two_cameras_admit_two_poses_and_are_reported():
    """17 locally central rays, 8 + 8 from two cameras and one from a third: a turn
    about the line through the first two centres keeps both in place (zero baselines,
    their 16 constraints hold whatever the angle), and the one other ray fixes the
    angle: a second pose that fits every constraint exactly. The linear estimate
    then returns ``rank_deficient``; with 8 + 7 + 2 rays the pose is determined."""
    def pose(th, u, c0):  # a turn by th about the line through c0 along u
        Rt = gj.so3_exp(th * u)
        return Rt, c0 - Rt @ c0

    # The last ray's residual after the turn, on a grid of angles (one compiled call).
    last = jax.jit(jax.vmap(lambda th, u, c0, a, b: gj.algebraic_residuals(
        *pose(th, u, c0), a[-1:], b[-1:])[0], (0, None, None, None, None)))
    rng = np.random.default_rng(5)
    ambiguous, determined = [], []
    for _ in range(4):
        l1, l2, c, R, t, cams = _two_camera_problem(rng, [8, 8, 1])
        u = (cams[1] - cams[0]) / np.linalg.norm(cams[1] - cams[0])
        f = lambda th: np.asarray(last(jnp.atleast_1d(th), u, cams[0], l1, l2))
        grid = np.linspace(0.05, 2 * np.pi - 0.05, 400)
        vals = f(grid)
        k = np.nonzero(np.sign(vals[:-1]) != np.sign(vals[1:]))[0][0]
        lo, hi = grid[k], grid[k + 1]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if np.sign(f(mid)[0]) != np.sign(f(lo)[0]) else (mid, hi)
        Rw, tw = (np.asarray(x) for x in pose(lo, u, cams[0]))
        assert np.abs(np.asarray(gj.algebraic_residuals(Rw, tw, l1, l2))).max() < 1e-12
        assert np.degrees(float(gj.rotation_angle(Rw.T @ R))) > 1.0
        ambiguous.append((l1, l2, c))
        determined.append(_two_camera_problem(rng, [8, 7, 2])[:3])
    run = jax.jit(jax.vmap(lambda a, b, o: gj.estimate_relative_pose(
        a, b, origins1=o, origins2=o, method="linear", throw=False)))
    stack = lambda ps: [jnp.asarray(np.stack(x)) for x in zip(*ps)]
    assert np.all(codes(run(*stack(ambiguous))) == "rank_deficient")
    assert np.all(codes(run(*stack(determined))) == "successful")


def test_rank_deficient_identical_frame1_rows_is_reported():
    """Every frame-1 line the same (rank 6): the reduced 9×9 system is rounding noise
    (trace 1e-13 of the whole), whose own spectrum can pass the rank tests relative to
    its trace: without the test of its trace against the whole system's, problem 5 of
    this seed passes the linear stage as a success."""
    probs = problems(B, seed=9, num_points=N, noise_px=1.0)
    l1 = jnp.broadcast_to(probs.lines1[:, :1], probs.lines1.shape)
    lin, con, ref = pipeline(l1, probs.lines2)
    for est in (lin, con, ref):
        assert np.all(codes(est) == "rank_deficient")
        assert np.all(np.isnan(est.R))


def test_scale_running_off_is_reported():
    """Problem 226 of the default sweep's 5 px level: the linear start has ‖t‖ 0.055
    against 1.03, and the constrained objective decreases along the scale of t without
    bound (Gauss-Newton reaches ‖t‖ ~1e10 m and stops on a flat cost, which without
    the test of the scale would be a success). The result is ``scale_diverged`` with a
    NaN pose."""
    keys = jax.random.split(jax.random.fold_in(jax.random.key(0), 10), 1000)
    p = sim.make_problem(keys[226], num_points=100, noise_px=5.0, fov_deg=120.0)
    est = gj.constrained_17pt(p.lines1, p.lines2, throw=False)
    assert est.result == gj.RESULTS.scale_diverged and np.all(np.isnan(est.t))


def test_max_steps_reached_is_reported():
    p = sim.make_problem(jax.random.key(8), num_points=N, noise_px=2.0)
    est = gj.refine(p.lines1, p.lines2, p.R @ gj.so3_exp(jnp.array([0.05, 0.0, 0.0])),
                    p.t + 0.3, max_steps=1, throw=False)
    assert codes(est) == "nonlinear_max_steps_reached"


def test_batched_matches_vmap_with_padding():
    """``gem_jax.batched`` gives vmap's values, also when the batch is not a whole
    number of chunks (padded, then dropped), and rejects bad arguments."""
    probs = problems(B, seed=12, num_points=N, noise_px=1.0)
    fn = lambda a, b: gj.linear_17pt(a, b, throw=False)
    out = jax.jit(gj.batched(fn, batch_size=3))(probs.lines1, probs.lines2)  # 9 = 8 + 1 pad
    ref = pipeline(probs.lines1, probs.lines2)[0]  # the same function under jax.vmap
    assert out.R.shape == (B, 3, 3)
    np.testing.assert_allclose(out.R, ref.R, atol=1e-12)
    np.testing.assert_allclose(out.t, ref.t, atol=1e-12)
    np.testing.assert_array_equal(codes(out), codes(ref))
    # Chunks of one run without a vmap: a `lax.cond` stays a branch (a vmap, even of
    # size one, turns it into a select of both sides), with vmap's values.
    def toy(x):
        y = jax.lax.while_loop(lambda c: c[1] < 3, lambda c: (c[0] * x, c[1] + 1), (x, 0))[0]
        return jax.lax.cond(y > 1.0, jnp.sqrt, jnp.negative, y)

    xs = jnp.linspace(0.5, 2.0, 5)
    for n in (1, 5):
        jaxpr = str(jax.make_jaxpr(gj.batched(toy, batch_size=1))(xs[:n]))
        assert "cond[" in jaxpr and "select_n" not in jaxpr
        np.testing.assert_allclose(gj.batched(toy, batch_size=1)(xs[:n]), jax.vmap(toy)(xs[:n]))
    with pytest.raises(ValueError, match="batch_size"):
        gj.batched(fn, batch_size=0)
    with pytest.raises(ValueError, match="leading"):
        gj.batched(fn)(probs.lines1, probs.lines2[:2])


def test_rank_deficient_but_determined_is_solved_from_the_minimal_solvers():
    """17 noise-free locally central rays of a 4-camera rig, 10-12 of them from one
    camera: its rays give at most 8 independent equations, so the linear system is
    rank-deficient (``rank_deficient`` from the linear and constrained stages for 11
    and 12), although the pose is determined; the refined estimate starts from the
    largest camera pair's essential matrix and recovers it, the same whatever the rest
    of the batch. Where all but one ray come from two cameras (8 + 8 + 1, 12 + 4 + 1:
    a turn about the line through their centres fits too) or all but three from one
    (14 + 1 + 1 + 1: a turn about its centre), the data admit another pose and the
    result stays ``rank_deficient``. Each problem's 17 rays are repeated to the
    pipeline's N rows (its compiled program; without origins, the pivots of these
    pairs are their camera centres): repeated rays add no equation, and the test of a
    second pose counts them once."""
    determined = [[10, 3, 2, 2], [11, 2, 2, 2], [11, 3, 2, 1], [12, 2, 2, 1], [12, 3, 1, 1]]
    ambiguous = [[8, 8, 1], [12, 4, 1], [14, 1, 1, 1]]
    rng = np.random.default_rng(11)
    probs = [_two_camera_problem(rng, c) for c in determined + ambiguous]
    rows = np.arange(N) % 17
    l1, l2, _, R, t = (jnp.asarray(np.stack(x)) for x in list(zip(*probs))[:5])
    lin, con, ref = pipeline(l1[:, rows], l2[:, rows])
    k = len(determined)
    for est in (lin, con):
        assert np.all(codes(est)[1:] == "rank_deficient")
    assert np.all(codes(ref)[:k] == "successful")
    re, te = errors(ref, types.SimpleNamespace(R=R, t=t))
    assert re[:k].max() < 1e-6 and te[:k].max() < 1e-9
    assert np.all(codes(ref)[k:] == "rank_deficient") and np.all(np.isnan(ref.R[k:]))
    # Deterministic: no key, and each problem's result does not depend on the others.
    flip = lambda x: x[::-1]
    again = pipeline(flip(l1)[:, rows], flip(l2)[:, rows])[2]
    np.testing.assert_array_equal(flip(again.R), ref.R)
    np.testing.assert_array_equal(flip(again.t), ref.t)

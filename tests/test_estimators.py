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

N = 40
B = 8  # every batched pipeline call uses this batch size: one compilation


def _pipeline(l1, l2):
    lin = gj.linear_17pt(l1, l2, throw=False)
    con = gj.constrained_17pt(l1, l2, throw=False)
    ref = gj.estimate_relative_pose(l1, l2, throw=False)
    return lin, con, ref


pipeline = jax.jit(jax.vmap(_pipeline))


def _problems(n, seed=0, **kw):
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.vmap(lambda k: sim.make_problem(k, **kw))(keys)


def _errors(est, probs):
    re = jax.vmap(sim.rotation_error_deg)(est.R, probs.R)
    te = jnp.linalg.norm(est.t - probs.t, axis=1)
    return np.asarray(re), np.asarray(te)


def _codes(est):
    return np.asarray(est.result._value)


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
    probs = _problems(B, num_points=N, **MODES[mode])
    for i, est in enumerate(pipeline(probs.lines1, probs.lines2)):
        re, te = _errors(est, probs)
        assert np.all(_codes(est) == 0)
        assert np.all(est.scale_observable)
        tnorm = np.linalg.norm(np.asarray(probs.t), axis=1)
        # At ‖t‖ = 100 m frame-2 rays are nearly parallel: the linear least-squares t
        # is ill-conditioned (measured ~6e-9 relative), and the constrained estimate,
        # which minimizes xᵀPx with the 18×18 moment matrix, has a rounding floor of
        # ~1e-9 relative (measured 0.9-1.1e-9 with jax 0.10); the refined one 1e-13.
        rel_tol = 1e-8 if (mode == "large_translation" and i < 2) else 1e-9
        assert re.max() < 1e-9 * 180 / np.pi and np.all(te < rel_tol * (1 + tnorm))


def test_central_rig_reports_unobservable_scale():
    probs = _problems(B, num_points=N, rig="central")
    for est in pipeline(probs.lines1, probs.lines2):
        assert np.all(_codes(est) == 0)
        assert not np.any(est.scale_observable)
        re, _ = _errors(est, probs)
        assert re.max() < 1e-8
        tdir = np.asarray(probs.t) / np.linalg.norm(np.asarray(probs.t), axis=1, keepdims=True)
        est_dir = np.asarray(est.t) / np.linalg.norm(np.asarray(est.t), axis=1, keepdims=True)
        assert np.abs(est_dir - tdir).max() < 1e-8


def test_exactly_17_points():
    probs = _problems(2, num_points=17)
    est = jax.jit(jax.vmap(lambda a, b: gj.linear_17pt(a, b, throw=False)))(
        probs.lines1, probs.lines2)
    re, te = _errors(est, probs)
    assert np.all(_codes(est) == 0) and re.max() < 1e-8 and te.max() < 1e-8


def test_accuracy_under_noise_constrained_beats_linear():
    """1 px, 120° field of view: the constrained estimate beats the unconstrained one
    and the geometric refinement beats both (medians over 24 problems)."""
    ests = []
    for seed in (1, 2, 3):
        probs = _problems(B, seed=seed, num_points=N, noise_px=1.0, fov_deg=120.0)
        ests.append((probs, pipeline(probs.lines1, probs.lines2)))
    med = [np.median(np.concatenate([_errors(e[i], p)[0] for p, e in ests])) for i in range(3)]
    lin, con, ref = ests[0][1]
    assert all(np.all(_codes(e) == 0) for e in (lin, con, ref))
    assert med[1] < med[0] and med[2] < med[1]


def test_float32_iterations_settle():
    """float32, 100 points at 1 px: the constrained and refined iterations converge in
    a few steps, as in float64. Before, the constrained one evaluated ``xᵀ P x`` with
    ~5 % rounding error and the Gauss-Newton floor damped the weak scale-of-t
    direction: 5 % of constrained and 1.5 % of refined estimates took 9-30 steps."""
    probs = _problems(64, seed=5, num_points=100, noise_px=1.0, fov_deg=120.0,
                      dtype=jnp.float32)
    lin, con, ref = pipeline(probs.lines1, probs.lines2)
    for est in (con, ref):
        assert est.R.dtype == jnp.float32 and np.all(_codes(est) == 0)
        assert np.max(est.steps) <= 8
    assert np.median(_errors(ref, probs)[0]) < 0.05


plain_constrained = jax.jit(jax.vmap(
    lambda a, b: gj.constrained_17pt(a, b, objective="algebraic", throw=False)))


def test_constrained_normalized_objective_is_not_pulled_toward_identity():
    """Locally central data: ``(R, t) = (I, 0)`` zeroes every residual ``l2ᵀ 𝓔 l1``
    whatever the noise (each pair of lines meets), so the plain algebraic objective
    has an exact zero there and at high noise pulls the estimate toward it: ``‖t‖``
    shrinks. Normalized by ``‖[t]× R‖`` (the default) the zero is gone and ``‖t‖`` is
    unbiased to a few percent; the rotation error drops below the linear one's."""
    probs = _problems(B, seed=5, num_points=N, noise_px=8.0, fov_deg=120.0)
    at_identity = jax.vmap(lambda a, b: jnp.sum(
        gj.algebraic_residuals(jnp.eye(3), jnp.zeros(3), a, b) ** 2))(probs.lines1, probs.lines2)
    plain = plain_constrained(probs.lines1, probs.lines2)
    lin, norm, _ = pipeline(probs.lines1, probs.lines2)
    assert np.all(_codes(plain) == 0) and np.all(_codes(norm) == 0)
    assert np.all(np.asarray(at_identity) < 1e-20 * np.asarray(plain.cost))
    tn = np.linalg.norm(np.asarray(probs.t), axis=1)
    shrink = {k: np.median(np.linalg.norm(np.asarray(e.t), axis=1) / tn)
              for k, e in (("plain", plain), ("normalized", norm))}
    assert shrink["plain"] < 0.8 and 0.9 < shrink["normalized"] < 1.2, shrink
    rot = {k: np.median(_errors(e, probs)[0]) for k, e in
           (("linear", lin), ("plain", plain), ("normalized", norm))}
    assert rot["normalized"] < 0.6 * min(rot["linear"], rot["plain"]), rot
    # A rig rotating in place (t = 0, R ≠ I): the normalization must stay regular
    # there (dividing by ‖[t]× R‖² instead failed on 8 of 256 such problems).
    probs = _problems(B, seed=6, num_points=N, noise_px=1.0, fov_deg=120.0,
                      translation=jnp.zeros(3))
    plain = plain_constrained(probs.lines1, probs.lines2)
    _, norm, _ = pipeline(probs.lines1, probs.lines2)
    # (one of these 8 needs 43 Gauss-Newton steps, more than the default 30)
    assert np.sum(_codes(norm) == 0) >= 7 and np.all(np.isfinite(np.asarray(norm.t)))
    assert np.median(_errors(norm, probs)[0]) < 1.2 * np.median(_errors(plain, probs)[0])
    assert np.median(_errors(norm, probs)[1]) < 0.05


def test_eager_jit_vmap_agree():
    probs = _problems(B, seed=2, num_points=N, noise_px=1.0)
    batched = pipeline(probs.lines1, probs.lines2)
    eager = _pipeline(probs.lines1[1], probs.lines2[1])
    for b, e in zip(batched, eager):
        np.testing.assert_allclose(b.R[1], e.R, atol=1e-10)
        np.testing.assert_allclose(b.t[1], e.t, atol=1e-10)
    # Inside a user's jax.jit that captures the data (no tracer among the arguments),
    # with gem_jax.COMPILER_OPTIONS passed on: the outer jit's options rule, no error.
    l1, l2 = probs.lines1[1], probs.lines2[1]
    inner = jax.jit(lambda: gj.linear_17pt(l1, l2, throw=False),  # (all share filter_jit)
                    compiler_options=gj.COMPILER_OPTIONS)()
    np.testing.assert_allclose(inner.R, eager[0].R, atol=1e-10)


def _near_truth(seed, num_points=N):
    """A 1 px problem and a start 3° and 5 cm off its true pose."""
    p = sim.make_problem(jax.random.key(seed), num_points=num_points, noise_px=1.0)
    return p, types.SimpleNamespace(R=p.R @ gj.so3_exp(jnp.array([0.03, -0.04, 0.02])),
                                    t=p.t + jnp.array([0.05, -0.03, 0.02]))


def test_levenberg_marquardt_reaches_the_same_minimum():
    p, con = _near_truth(3)
    f = jax.jit(lambda a, b, R, t, s: gj.refine(a, b, R, t, solver=s, max_steps=60, throw=False),
                static_argnums=4)
    gn = f(p.lines1, p.lines2, con.R, con.t, "gauss_newton")
    lm = f(p.lines1, p.lines2, con.R, con.t, "levenberg_marquardt")
    assert int(gn.result._value) == 0
    np.testing.assert_allclose(lm.R, gn.R, atol=1e-7)
    np.testing.assert_allclose(lm.t, gn.t, atol=1e-6)
    np.testing.assert_allclose(lm.cost, gn.cost, rtol=1e-6)


def test_optimistix_solvers_reach_the_same_minimum():
    """optimistix's Gauss-Newton (``solver="optimistix"``: its tolerances for the pose
    chart) and Levenberg-Marquardt reach the built-in solver's minimum, the first in at
    most two steps more, and the optimistix path calls no LAPACK routine (jaxlib
    0.10's batched LAPACK kernels can deadlock; README): the default QR step is
    replaced by the normal equations, and a linear solver the user chose is kept."""
    import lineax as lx
    import optimistix as optx
    from gem_jax._lineax import NormalEquations, without_lapack

    p, con = _near_truth(3)
    gn = gj.refine(p.lines1, p.lines2, con.R, con.t)
    assert isinstance(gj.optimistix_gauss_newton().descent.linear_solver, NormalEquations)
    assert gj.optimistix_gauss_newton(jnp.float32).atol > gj.optimistix_gauss_newton().atol
    for solver in ("optimistix", optx.LevenbergMarquardt(1e-6, 1e-9),
                   optx.Dogleg(1e-9, 1e-12)):
        if not isinstance(solver, str):
            assert isinstance(without_lapack(solver).descent.linear_solver, NormalEquations)
        lowered = jax.jit(lambda a, b: gj.refine(
            a, b, con.R, con.t, solver=solver, max_steps=100, throw=False)).lower(
            p.lines1, p.lines2)
        assert "lapack" not in lowered.as_text().lower()
        if isinstance(solver, optx.Dogleg):
            continue
        ox = lowered.compile()(p.lines1, p.lines2)  # the same code, run
        assert int(ox.result._value) == 0
        np.testing.assert_allclose(ox.R, gn.R, atol=1e-7)
        np.testing.assert_allclose(ox.t, gn.t, atol=1e-6)
        np.testing.assert_allclose(ox.cost, gn.cost, rtol=1e-6)
        if isinstance(solver, str):
            assert int(ox.steps) <= int(gn.steps) + 2, (int(ox.steps), int(gn.steps))
    with pytest.raises(ValueError, match="solver"):
        gj.refine(p.lines1, p.lines2, con.R, con.t, solver="newton")
    mine = optx.GaussNewton(1e-9, 1e-12, linear_solver=lx.SVD())
    assert isinstance(without_lapack(mine).descent.linear_solver, lx.SVD)


def test_sampson_closed_form_and_jacobian():
    """The collapsed denominator equals the definition with F, P1, P2, and the
    closed-form derivatives equal forward-mode autodiff."""
    from gem_jax import _vec as V
    from gem_jax._plucker import line_points_near_each_other
    from gem_jax._costs import sampson as _sampson

    p = sim.make_problem(jax.random.key(11), num_points=N, noise_px=2.0, mode="mixed")
    l1, l2 = p.lines1, p.lines2
    p1, p2 = line_points_near_each_other(l1, l2)
    R, t = p.R @ gj.so3_exp(jnp.array([0.01, -0.02, 0.005])), p.t + 0.05
    d1, d2 = l1[:, :3], l2[:, :3]
    F = gj.skew(t) @ R + R @ jax.vmap(gj.skew)(p1) - jax.vmap(gj.skew)(p2) @ R
    Fd1 = jnp.einsum("nij,nj->ni", F, d1)
    Ftd2 = jnp.einsum("nji,nj->ni", F, d2)
    proj = lambda d, v: v - d * jnp.sum(d * v, -1, keepdims=True)
    den = jnp.sqrt(jnp.sum(proj(d1, Ftd2) ** 2, -1) + jnp.sum(proj(d2, Fd1) ** 2, -1))
    direct = jnp.sum(d2 * Fd1, -1) / den
    np.testing.assert_allclose(gj.geometric_residuals(R, t, l1, l2, p1, p2), direct,
                               rtol=1e-10, atol=1e-14)
    cols = (V.cols(d1), V.cols(d2), V.cols(p1), V.cols(p2))
    _, J = _sampson(R, t, *cols, True)

    def r_of(x):  # t + δt, exp([ω]×) R
        return _sampson(gj.so3_exp(x[3:]) @ R, t + x[:3], *cols, False)

    J_ad = jax.jacfwd(r_of)(jnp.zeros(6))
    np.testing.assert_allclose(jnp.stack(J, -1), J_ad, rtol=1e-9, atol=1e-12)
    # The optimistix path's residuals in the chart at (R, t), away from its centre
    # (where the derivative of exp is not the identity): the closed-form JVP equals
    # autodiff of the same function, and so do the derivatives of its gradient with
    # respect to the data (the implicit-function adjoint needs them).
    from gem_jax._costs import RESIDUALS
    from gem_jax._gem import translation_frame

    closed = RESIDUALS["geometric"]
    args = (l1, l2, jnp.linspace(0.5, 1.0, N), p1, p2, R, t, translation_frame(t)[0],
            jnp.asarray(1.0))
    xi = jnp.array([0.1, -0.2, 0.05, 0.3, -0.1, 0.2])
    for f in (jax.jacfwd, jax.jacrev):
        np.testing.assert_allclose(f(closed)(xi, args), f(closed.fun)(xi, args),
                                   rtol=1e-10, atol=1e-13)
    grad_of = lambda fn: lambda a: jax.grad(
        lambda x: 0.5 * jnp.sum(fn(x, (a,) + args[1:]) ** 2))(xi)
    np.testing.assert_allclose(jax.jacfwd(grad_of(closed))(l1),
                               jax.jacfwd(grad_of(closed.fun))(l1), rtol=1e-9, atol=1e-12)


def _value_grad_jvp(loss):
    """One compilation of ``loss``, its gradient (reverse mode) and its derivative
    along ``v`` (forward mode) at ``x`` (a tuple of arrays)."""

    @jax.jit
    def f(x, v, *args):
        value, jvp = jax.jvp(lambda y: loss(y, *args), (x,), (v,))
        return value, jax.grad(loss)(x, *args), jvp

    return f


def _check_against_fd(f, x, seed, *args, h=1e-6):
    """``f`` from :func:`_value_grad_jvp`: the vjp and the jvp along two random
    directions against central finite differences of the value."""
    rng = np.random.default_rng(seed)
    for _ in range(2):
        v = tuple(jnp.asarray(rng.normal(size=a.shape)) for a in x)
        _, g, jvp = f(x, v, *args)
        plus = tuple(a + h * b for a, b in zip(x, v))
        minus = tuple(a - h * b for a, b in zip(x, v))
        fd = (f(plus, v, *args)[0] - f(minus, v, *args)[0]) / (2 * h)
        vjp = sum(jnp.sum(a * b) for a, b in zip(g, v))
        assert all(np.all(np.isfinite(np.asarray(a))) for a in g)
        assert abs(float(vjp - fd)) < 1e-4 * abs(float(fd)) + 1e-8
        assert abs(float(jvp - fd)) < 1e-4 * abs(float(fd)) + 1e-8


def _loss_refined(x, R0, t0):
    est = gj.refine(*x, R0, t0, throw=False)
    return jnp.sum(est.R * jnp.arange(9.0).reshape(3, 3)) + jnp.sum(est.t**2)


_refined_value_grad_jvp = _value_grad_jvp(_loss_refined)


def test_gradients_through_the_solution_match_finite_differences():
    """Reverse mode (``jax.grad``) and forward mode (``jax.jvp``) of a loss of the
    refined pose against central finite differences."""
    p, start = _near_truth(4, num_points=20)
    _check_against_fd(_refined_value_grad_jvp, (p.lines1, p.lines2), 0, start.R, start.t)


def _direction_error_deg(t, t_true):
    t, t_true = jnp.atleast_2d(t), jnp.atleast_2d(t_true)
    return np.asarray(jax.vmap(sim.translation_errors)(t, t_true)[2])


def test_nearly_central_rig_gives_the_rotation_and_the_direction_of_t():
    """Cameras 1 mm apart, 1 px: the metric scale is barely determined. Of this
    batch's constrained estimates two ran off along the scale (``scale_diverged``)
    and four converged with ``t`` pointing the wrong way (a nearly central rig's
    Sampson error hardly tells ``t`` from ``−t``); the pipeline used to return those
    as they were (measured on 1,024 such problems: 289 ``scale_diverged``, 288 of
    the 735 successes with ``t`` reversed). Now every refined estimate is a success
    with the right rotation and the right direction of ``t``; where the scale is not
    determined, a unit ``t`` with ``scale_observable`` False."""
    probs = _problems(B, seed=6, num_points=N, noise_px=1.0, offset=1e-3)
    _, con, ref = pipeline(probs.lines1, probs.lines2)
    assert np.sum(_codes(con) == gj.RESULTS.scale_diverged._value) == 2
    assert np.sum((_codes(con) == 0) & (_direction_error_deg(con.t, probs.t) > 90)) == 4
    assert np.all(_codes(ref) == 0)
    re, _ = _errors(ref, probs)
    assert re.max() < 0.5 and _direction_error_deg(ref.t, probs.t).max() < 2.0
    unobservable = ~np.asarray(ref.scale_observable)
    assert 0 < unobservable.sum() < B
    np.testing.assert_allclose(np.linalg.norm(ref.t, axis=1)[unobservable], 1.0, rtol=1e-12)
    # Refinement from the reversed translation: the cheirality vote turns it round,
    # and no gradient (zero, not NaN) flows through the direction-only result.
    p = sim.make_problem(jax.random.key(0), num_points=20, noise_px=1.0, offset=1e-3)
    x = (p.lines1, p.lines2)
    est = gj.refine(*x, p.R, -p.t, throw=False)
    assert est.result == gj.RESULTS.successful and not est.scale_observable
    assert _direction_error_deg(est.t, p.t)[0] < 2.0
    _, g, _ = _refined_value_grad_jvp(x, x, p.R, -p.t)
    assert all(np.all(np.asarray(a) == 0) for a in g)
    # From the identity pose with zero translation (t = 0 has no direction to vote on)
    # the gradient stays finite. (Without origins the cross-camera pairs of a rig at
    # rest pivot about their scene points, where the Sampson error degenerates; this
    # refinement then runs off along the scale and returns a direction.)
    p0 = sim.make_problem(jax.random.key(7), num_points=20, noise_px=1.0, mode="cross_camera",
                          rotation=jnp.eye(3), translation=jnp.zeros(3))
    x0 = (p0.lines1, p0.lines2)
    value0, g0, _ = _refined_value_grad_jvp(x0, x0, jnp.eye(3), jnp.zeros(3))
    assert np.isfinite(float(value0))
    assert all(np.all(np.isfinite(np.asarray(a))) for a in g0)


def _loss_constrained(x):
    est = gj.constrained_17pt(*x, throw=False)
    return jnp.sum(est.R * jnp.arange(9.0).reshape(3, 3)) + jnp.sum(est.t**2)


def test_gradients_of_the_constrained_estimate_match_finite_differences():
    """The constrained estimate is differentiable too (implicit function theorem at
    the minimum of its normalized objective, through the conditioning of the lines):
    ``jax.grad`` and ``jax.jvp`` against central finite differences, 1 px, 20 points."""
    p = sim.make_problem(jax.random.key(6), num_points=20, noise_px=1.0)
    assert gj.constrained_17pt(p.lines1, p.lines2, throw=False).result == gj.RESULTS.successful
    f = _value_grad_jvp(_loss_constrained)
    _check_against_fd(f, (p.lines1, p.lines2), 1)
    # At the identity pose with zero translation (cross-camera pairs: well posed there),
    # the gradient is finite.
    p0 = sim.make_problem(jax.random.key(7), num_points=20, noise_px=1.0, mode="cross_camera",
                          rotation=jnp.eye(3), translation=jnp.zeros(3))
    x0 = (p0.lines1, p0.lines2)
    g0 = f(x0, x0)[1]
    assert all(np.all(np.isfinite(np.asarray(a))) for a in g0)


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
    probs = _problems(B, seed=6, num_points=N)
    l1 = probs.lines1.at[1, 3, 2].set(jnp.nan)  # NaN in problem 1
    l1 = l1.at[2, 5, :3].set(0.0)  # zero-length direction in problem 2
    l2 = probs.lines2
    for est in pipeline(l1, l2):
        codes = _codes(est)
        assert codes[0] == 0 and np.all(codes[3:] == 0)
        assert codes[1] == gj.RESULTS.nonfinite_input._value
        assert codes[2] == gj.RESULTS.degenerate_lines._value
        assert np.all(np.isnan(np.asarray(est.R[1:3])))
        re, _ = _errors(est, probs)
        assert re[[0, 3, 4, 5, 6, 7]].max() < 1e-8
    with pytest.raises(eqx.EquinoxRuntimeError, match="NaN or inf"):
        gj.estimate_relative_pose(l1[1], l2[1])


def test_rank_deficient_axial_locally_central_is_reported():
    probs = _problems(B, seed=7, num_points=N, rig="axial", noise_px=1.0)
    lin, con, ref = pipeline(probs.lines1, probs.lines2)
    for est in (lin, con, ref):
        assert np.all(_codes(est) == gj.RESULTS.rank_deficient._value)


def test_rank_deficient_identical_frame1_rows_is_reported():
    """Every frame-1 line the same (rank 6): the reduced 9×9 system is rounding noise
    (trace 1e-13 of the whole), whose own spectrum passed the rank tests relative to
    its trace: problem 5 of this seed came back from the linear stage as a success."""
    probs = _problems(B, seed=9, num_points=N, noise_px=1.0)
    l1 = jnp.broadcast_to(probs.lines1[:, :1], probs.lines1.shape)
    lin, con, ref = pipeline(l1, probs.lines2)
    for est in (lin, con, ref):
        assert np.all(_codes(est) == gj.RESULTS.rank_deficient._value)
        assert np.all(np.isnan(est.R))


def test_scale_running_off_is_reported():
    """Problem 226 of the default sweep's 5 px level: the linear start has ‖t‖ 0.055
    against 1.03, and the constrained objective decreases along the scale of t without
    bound (Gauss-Newton reached ‖t‖ ~1e10 m and stopped on a flat cost, a success
    code before). Now ``scale_diverged`` with a NaN pose."""
    keys = jax.random.split(jax.random.fold_in(jax.random.key(0), 10), 1000)
    p = sim.make_problem(keys[226], num_points=100, noise_px=5.0, fov_deg=120.0)
    est = gj.constrained_17pt(p.lines1, p.lines2, throw=False)
    assert est.result == gj.RESULTS.scale_diverged and np.all(np.isnan(est.t))


def test_max_steps_reached_is_reported():
    p = sim.make_problem(jax.random.key(8), num_points=N, noise_px=2.0)
    est = gj.refine(p.lines1, p.lines2, p.R @ gj.so3_exp(jnp.array([0.05, 0.0, 0.0])),
                    p.t + 0.3, max_steps=1, throw=False)
    assert int(est.result._value) != 0


def test_batched_matches_vmap_with_padding():
    """``gem_jax.batched`` gives vmap's values, also when the batch is not a whole
    number of chunks (padded, then dropped), and rejects bad arguments."""
    probs = _problems(B, seed=12, num_points=N, noise_px=1.0)
    fn = lambda a, b: gj.linear_17pt(a, b, throw=False)
    out = jax.jit(gj.batched(fn, batch_size=3))(probs.lines1, probs.lines2)  # 9 = 8 + 1 pad
    ref = pipeline(probs.lines1, probs.lines2)[0]  # the same function under jax.vmap
    assert out.R.shape == (B, 3, 3)
    np.testing.assert_allclose(out.R, ref.R, atol=1e-12)
    np.testing.assert_allclose(out.t, ref.t, atol=1e-12)
    np.testing.assert_array_equal(_codes(out), _codes(ref))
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

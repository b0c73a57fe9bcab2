"""Refinement: the solvers reach the same minimum, the closed-form Sampson
derivatives, gradients through the refined and the constrained estimates against
finite differences, and the direction-only result's gradient.

(Apart from tests/test_estimators.py so that the two pytest workers share the load.)"""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gem_jax as gj
from gem_jax import sim

from .conftest import N, codes, direction_error_deg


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
    assert codes(gn) == "successful"
    np.testing.assert_allclose(lm.R, gn.R, atol=1e-7)
    np.testing.assert_allclose(lm.t, gn.t, atol=1e-6)
    np.testing.assert_allclose(lm.cost, gn.cost, rtol=1e-6)


def test_optimistix_solvers_reach_the_same_minimum():
    """optimistix's Gauss-Newton (``solver="optimistix"``: its tolerances for the pose
    chart) and Levenberg-Marquardt reach the built-in solver's minimum, the first in at
    most two steps more, and the optimistix path calls no LAPACK routine (jaxlib
    0.10's batched LAPACK kernels can deadlock; docs/design.md): the default QR step is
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
        assert codes(ox) == "successful"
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
    closed-form derivatives equal forward-mode autodiff. (Everything in one
    ``jax.jit``: run eagerly, each of its primitives compiled on its own, 28 s.)"""
    from gem_jax import _columns as V
    from gem_jax._costs import RESIDUALS
    from gem_jax._costs import sampson as _sampson
    from gem_jax._gem import translation_frame
    from gem_jax._plucker import line_points_near_each_other

    p = sim.make_problem(jax.random.key(11), num_points=N, noise_px=2.0, mode="mixed")
    R, t = p.R @ gj.so3_exp(jnp.array([0.01, -0.02, 0.005])), p.t + 0.05
    closed = RESIDUALS["geometric"]
    xi = jnp.array([0.1, -0.2, 0.05, 0.3, -0.1, 0.2])

    @jax.jit
    def pairs(l1, l2, R, t):
        """(ours, reference) pairs to compare."""
        p1, p2 = line_points_near_each_other(l1, l2)
        d1, d2 = l1[:, :3], l2[:, :3]
        F = (gj.skew(t) @ R)[None] + R @ jax.vmap(gj.skew)(p1) - jax.vmap(gj.skew)(p2) @ R
        Fd1 = jnp.einsum("nij,nj->ni", F, d1)
        Ftd2 = jnp.einsum("nji,nj->ni", F, d2)
        proj = lambda d, v: v - d * jnp.sum(d * v, -1, keepdims=True)
        den = jnp.sqrt(jnp.sum(proj(d1, Ftd2) ** 2, -1) + jnp.sum(proj(d2, Fd1) ** 2, -1))
        direct = jnp.sum(d2 * Fd1, -1) / den
        cols = (V.cols(d1), V.cols(d2), V.cols(p1), V.cols(p2))
        _, J = _sampson(R, t, *cols, True)

        def r_of(x):  # t + δt, exp([ω]×) R
            return _sampson(gj.so3_exp(x[3:]) @ R, t + x[:3], *cols, False)

        out = {"residuals": (gj.geometric_residuals(R, t, l1, l2, p1, p2), direct),
               "jacobian": (J, jax.jacfwd(r_of)(jnp.zeros(6)))}
        # The optimistix path's residuals in the chart at (R, t), away from its centre
        # (where the derivative of exp is not the identity): the closed-form JVP
        # equals autodiff of the same function, and so do the derivatives of its
        # gradient with respect to the data (the implicit-function adjoint needs them).
        args = (l1, l2, jnp.linspace(0.5, 1.0, N), p1, p2, R, t, translation_frame(t)[0],
                jnp.asarray(1.0))
        for name, f in (("jacfwd", jax.jacfwd), ("jacrev", jax.jacrev)):
            out[name] = (f(closed)(xi, args), f(closed.fun)(xi, args))
        grad_of = lambda fn: lambda a: jax.grad(
            lambda x: 0.5 * jnp.sum(fn(x, (a,) + args[1:]) ** 2))(xi)
        out["gradient_by_lines"] = (jax.jacfwd(grad_of(closed))(l1),
                                    jax.jacfwd(grad_of(closed.fun))(l1))
        return out

    tols = {"residuals": (1e-10, 1e-14), "jacobian": (1e-9, 1e-12), "jacfwd": (1e-10, 1e-13),
            "jacrev": (1e-10, 1e-13), "gradient_by_lines": (1e-9, 1e-12)}
    for name, (ours, ref) in pairs(p.lines1, p.lines2, R, t).items():
        rtol, atol = tols[name]
        np.testing.assert_allclose(ours, ref, rtol=rtol, atol=atol, err_msg=name)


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


def test_direction_only_refinement_turns_t_round_without_gradient():
    """Cameras 1 mm apart, 1 px (a nearly central rig, see
    ``tests/test_estimators.py::test_nearly_central_rig_gives_the_rotation_and_the_direction_of_t``):
    refinement from the reversed translation is turned round by the cheirality vote
    and returns the direction of ``t``, and no gradient (zero, not NaN) flows through
    that direction-only result."""
    p = sim.make_problem(jax.random.key(0), num_points=20, noise_px=1.0, offset=1e-3)
    x = (p.lines1, p.lines2)
    est = gj.refine(*x, p.R, -p.t, throw=False)
    assert est.result == gj.RESULTS.successful and not est.scale_observable
    assert direction_error_deg(est.t, p.t)[0] < 2.0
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


def test_rig_at_rest_with_origins():
    """``R = I``, ``t = 0``, cross-camera and mixed rays with their origins: the linear
    stage cannot express the GEM at rest, ``(0, I)``, and a refinement started from its
    estimate alone ends, noise-free, 0.9° and 180° off on 2 of 8 such problems, and at
    1 px gives successes up to 1.1° off (docs/reliability.md). The pose at rest is a
    second start, judged by the same cost: exact noise-free, and at 1 px as accurate as
    a moving rig's estimate; and a rig that moves by 1 cm, noise-free, exact; and the
    refinement at rest converges within its steps where it converges linearly; and
    locally central rays at rest, where it may not converge, give the rig at rest."""
    f = lambda p: gj.estimate_relative_pose(p.lines1, p.lines2, origins1=p.origins1,
                                            origins2=p.origins2, throw=False)
    rest = dict(rotation=jnp.eye(3), translation=jnp.zeros(3))
    for seed in range(4):
        for mode in ("cross_camera", "mixed"):
            p = sim.make_problem(jax.random.key(seed), num_points=N, mode=mode, **rest)
            est = f(p)
            assert est.result == gj.RESULTS.successful and est.scale_observable
            np.testing.assert_allclose(est.R, np.eye(3), atol=1e-12)
            np.testing.assert_allclose(est.t, np.zeros(3), atol=1e-12)
            p = sim.make_problem(jax.random.key(seed), num_points=N, mode=mode,
                                 noise_px=1.0, **rest)
            est = f(p)
            assert est.result == gj.RESULTS.successful
            assert float(sim.rotation_error_deg(est.R, p.R)) < 0.1
            assert float(jnp.linalg.norm(est.t)) < 0.02
    p = sim.make_problem(jax.random.key(0), num_points=N, mode="cross_camera",
                         rotation=jnp.eye(3), translation=jnp.array([0.01, 0.0, 0.0]))
    est = f(p)
    assert est.result == gj.RESULTS.successful
    np.testing.assert_allclose(est.t, p.t, atol=1e-12)
    # Mixed rays at rest, 1 px: Gauss-Newton converges only linearly there (the locally
    # central pairs' baselines vanish); these two run out of its 30 steps without the
    # extrapolation of parallel, shrinking steps (docs/reliability.md, near rest).
    for seed in (23, 38):
        p = sim.make_problem(jax.random.key(seed), num_points=N, mode="mixed", noise_px=1.0,
                             **rest)
        est = f(p)
        assert est.result == gj.RESULTS.successful and int(est.steps) < 30
        assert float(sim.rotation_error_deg(est.R, p.R)) < 0.1
    # Locally central rays at rest, 1 px: no baseline at all, and Gauss-Newton may not
    # settle (it ran out of 30 steps on 35 % of 256 such problems: docs/reliability.md,
    # a rig at rest in the pipeline). Where it runs out of steps (here after one, so
    # that it does whatever the rounding) the rig is at rest within the noise: the
    # rotation fit to the bearings alone, about the lines' meeting point (t ≈ 0); a
    # moving rig's run out of steps stays so.
    # One compilation for the estimates and the gradient check below: the value and
    # gradient of a scalar of the pose, with the estimate as auxiliary output.
    def loss(l1, l2, o1, o2):
        est = gj.estimate_relative_pose(l1, l2, origins1=o1, origins2=o2, max_steps=1,
                                        throw=False)
        value = jnp.sum(est.R * jnp.arange(9.0).reshape(3, 3)) + est.t @ jnp.arange(1.0, 4.0)
        return value, est

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    g = lambda p: vg(p.lines1, p.lines2, p.origins1, p.origins2)[0][1]
    for seed in (0, 1, 4):
        p = sim.make_problem(jax.random.key(seed), num_points=N, mode="locally_central",
                             noise_px=1.0, **rest)
        est = g(p)
        assert est.result == gj.RESULTS.successful and est.scale_observable
        assert float(sim.rotation_error_deg(est.R, p.R)) < 0.05
        assert float(jnp.linalg.norm(est.t)) < 1e-3
        d1, d2 = np.asarray(p.lines1[:, :3]), np.asarray(p.lines2[:, :3])
        x = np.cross(d1 @ np.asarray(est.R).T, d2)
        np.testing.assert_allclose(float(est.cost), 0.5 * np.sum(x * x), rtol=1e-10)
        p = sim.make_problem(jax.random.key(seed), num_points=N, mode="locally_central",
                             noise_px=1.0)
        est = g(p)
        assert est.result == gj.RESULTS.nonlinear_max_steps_reached
        assert float(jnp.linalg.norm(est.t - p.t)) < 0.2 * float(jnp.linalg.norm(p.t))
    # The pose at rest is differentiable (the polar factor's closed-form derivative, the
    # meeting point's): reverse mode against a central difference along a direction.
    p = sim.make_problem(jax.random.key(0), num_points=N, mode="locally_central",
                         noise_px=1.0, **rest)
    o = (p.origins1, p.origins2)
    (_, _), (g1, g2) = vg(p.lines1, p.lines2, *o)
    k1, k2 = jax.random.split(jax.random.key(9))
    d1, d2 = (1e-3 * jax.random.normal(k, p.lines1.shape) for k in (k1, k2))
    h = 1e-4
    fd = (vg(p.lines1 + h * d1, p.lines2 + h * d2, *o)[0][0]
          - vg(p.lines1 - h * d1, p.lines2 - h * d2, *o)[0][0]) / (2 * h)
    np.testing.assert_allclose(float(jnp.sum(g1 * d1) + jnp.sum(g2 * d2)), float(fd),
                               rtol=1e-6)


def test_robust_losses_weights_are_their_derivatives():
    """``ρ'(r²)`` (the reweighting) is the derivative of ``ρ``, ``ρ ≈ r²`` near zero,
    and ``ρ`` bounds the pull of a large residual (all but least squares)."""
    from gem_jax._losses import LOSSES

    s2 = 0.7**2
    r2 = jnp.array([1e-6, 0.1, 0.45, 0.5, 2.0, 30.0])
    for loss, obj in LOSSES.items():
        rho, w = obj.loss(r2, s2), obj.weight(r2, s2)
        drho = jax.vmap(jax.grad(lambda x: obj.loss(x, s2)))(r2)
        np.testing.assert_allclose(w, drho, rtol=1e-12, err_msg=loss)
        np.testing.assert_allclose(rho[0], r2[0], rtol=1e-5, err_msg=loss)
        assert (float(w[-1]) < 0.2) == (loss != "squared"), loss


@jax.jit
def _plant(d, c, R, t, l1, o1, px):
    """Ray ``(d, c)`` of frame 2 turned about its centre to ``px`` pixels (of 800) of
    geometric error from the pose ``(R, t)`` for frame-1 ray ``l1`` (1, 6) from ``o1``
    (3,): the new line (6,) and its error (rad). One compiled program for every ray
    (eagerly, each operation compiled on its own)."""
    u = jnp.cross(d, jnp.array([0.3, -0.5, 0.8]))
    u = u / jnp.linalg.norm(u)

    def line(a):
        dd = (d + a * u) / jnp.linalg.norm(d + a * u)
        return jnp.concatenate([dd, jnp.cross(c, dd)])

    def residual(a):
        l2 = line(a)[None]
        return gj.geometric_residuals(R, t, l1, l2, *gj.pivots(l1, l2, (o1[None], c[None])))[0]

    a = (px / 800 - residual(0.0)) / jax.grad(residual)(0.0)
    return line(a), residual(a)


def _planted(seed=5, num_points=60, px=1.8):
    """A 1 px problem whose first ``3`` frame-2 bearings are replaced by wrong ones at
    ``px`` pixels (of 800) of geometric error from the true pose: inside a 2 px inlier
    threshold, so no inlier test can reject them."""
    p = sim.make_problem(jax.random.key(seed), num_points=num_points, noise_px=1.0)
    L2 = np.array(p.lines2)
    l1, o1, o2 = np.asarray(p.lines1), np.asarray(p.origins1), np.asarray(p.origins2)
    for i in range(3):
        new, err = _plant(L2[i, :3], o2[i], p.R, p.t, l1[i:i + 1], o1[i], px)
        assert abs(float(err) * 800) < 2.0
        L2[i] = np.asarray(new)
    return p, jnp.asarray(L2)


def test_robust_loss_ignores_wrong_matches_inside_the_threshold():
    """Three wrong matches within 2 px move the least-squares refinement; truncated
    least squares at 1 px ignores them (the pose of the clean set) and Cauchy's loss
    at 1 px moves less far (measured 0.55 of the least-squares move: the planted
    errors' weight is 0.24, the right matches' own weights, 0.4-1, scale it up)."""
    p, L2 = _planted()
    o = dict(origins1=p.origins1, origins2=p.origins2)
    f = jax.jit(lambda l2, w, loss: gj.refine(p.lines1, l2, p.R, p.t, w, loss=loss,
                                              loss_scale=1 / 800, throw=False, **o),
                static_argnums=2)
    clean = jnp.ones(L2.shape[0]).at[:3].set(0.0)
    move = {}
    for loss in ("squared", "tls", "cauchy"):
        on_all, on_clean = f(L2, jnp.ones(L2.shape[0]), loss), f(p.lines2, clean, loss)
        assert codes(on_all) == "successful" and codes(on_clean) == "successful"
        move[loss] = float(gj.rotation_angle(on_all.R @ on_clean.R.T))
    assert move["squared"] > 1e-5  # about 0.01° at 1.8 px
    assert move["tls"] < 1e-9 * max(1.0, move["squared"] * 1e4)
    assert move["cauchy"] < 0.75 * move["squared"]


def _loss_refined_cauchy(x, R0, t0):
    est = gj.refine(*x, R0, t0, loss="cauchy", loss_scale=1 / 800, throw=False)
    return jnp.sum(est.R * jnp.arange(9.0).reshape(3, 3)) + jnp.sum(est.t**2)


def test_gradients_through_a_robust_refinement_match_finite_differences():
    """The implicit-function derivative of the robust minimizer (exact Hessian of the
    robust cost) against central finite differences."""
    p, start = _near_truth(4, num_points=20)
    _check_against_fd(_value_grad_jvp(_loss_refined_cauchy), (p.lines1, p.lines2), 1,
                      start.R, start.t)


def test_robust_loss_arguments():
    p, _ = _near_truth(4, num_points=20)
    for kw, name in ((dict(loss="cauchy"), "loss_scale"), (dict(loss="l1", loss_scale=1.0), "loss"),
                     (dict(loss="cauchy", loss_scale=-1.0), "loss_scale"),
                     (dict(loss="huber", loss_scale=1.0, cost="algebraic"), "loss"),
                     (dict(loss="tls", loss_scale=1.0, solver="optimistix"), "solver")):
        with pytest.raises(ValueError, match=f"`{name}"):
            gj.refine(p.lines1, p.lines2, p.R, p.t, **kw)

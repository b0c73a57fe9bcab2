"""Core API: transforms (eager == jit == vmap), gradients, float32, bad input,
the manifold chart and project_to_gem."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gem_jax as gj

from .conftest import make_poses


def _flat_outputs(R, t):
    U, S, Vt = gj.gem_svd(R, t)
    w, Ue = gj.gem_eigh(t)
    sp, G, D = gj.svd_params(R, t)
    return jnp.concatenate(
        [x.reshape(-1) for x in (gj.gem_matrix(R, t), U, S, Vt, w, Ue, sp, G,
                                 gj.from_svd_params(sp, G, D))]
    )


_jit_flat = jax.jit(_flat_outputs)
_vmap_flat = jax.jit(jax.vmap(_flat_outputs))


def test_eager_jit_vmap_agree():
    R, t = make_poses(seed=3, n_random=4)
    batched = _vmap_flat(R, t)
    for i in [0, 7, 20, len(t) - 1]:
        eager = _flat_outputs(R[i], t[i])
        np.testing.assert_allclose(_jit_flat(R[i], t[i]), eager, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(batched[i], eager, rtol=1e-12, atol=1e-12)


def _scalar_fn(w, t):
    """A scalar mixing every closed-form output; smooth where U is unique (t ≠ 0)."""
    R = gj.so3_exp(w)
    U, S, Vt = gj.gem_svd(R, t)
    rng = np.random.default_rng(0)
    P = jnp.asarray(rng.normal(size=(6, 6)))
    sp, G, D = gj.svd_params(R, t)
    return (jnp.sum(P * (U * S[None]) @ Vt) + jnp.sum(S**3)
            + jnp.sum(P * gj.from_svd_params(sp, G, D)) + jnp.sum(P[:3, :3] * G)
            + jnp.sum(P * U) + gj.so3_log(R) @ P[0, :3])


_grad = jax.jit(jax.grad(_scalar_fn, argnums=(0, 1)))


@pytest.mark.parametrize(
    "w,t",
    [([0.3, -0.2, 0.5], [0.4, 1.0, -2.0]), ([1e-3, 0.0, 2e-3], [1e-2, 0, 0]),
     ([0.0, 2.5, 0.2], [30.0, -5.0, 2.0])],
)
def test_jvp_vjp_against_finite_differences(w, t):
    w, t = jnp.asarray(w), jnp.asarray(t)
    rng = np.random.default_rng(5)
    dw, dt = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=3))
    h = 1e-6
    fd = (_scalar_fn(w + h * dw, t + h * dt) - _scalar_fn(w - h * dw, t - h * dt)) / (2 * h)
    _, jvp = jax.jvp(_scalar_fn, (w, t), (dw, dt))
    gw, gt = _grad(w, t)
    scale = 1 + abs(float(fd))
    assert abs(float(jvp) - float(fd)) < 1e-6 * scale
    assert abs(float(gw @ dw + gt @ dt) - float(fd)) < 1e-6 * scale


@pytest.mark.parametrize("angle", [0.0, 1e-8, np.pi - 1e-7, np.pi])
@pytest.mark.parametrize("tau", [0.0, 1e-9, 1.0])
def test_gradients_finite_at_edges(angle, tau):
    w = jnp.asarray([angle, 0.0, 0.0])
    t = jnp.asarray([0.0, tau, 0.0])
    gw, gt = _grad(w, t)
    assert np.all(np.isfinite(gw)) and np.all(np.isfinite(gt))
    # 𝓔 itself is smooth: its derivative at t = 0 matches finite differences.
    f = lambda t: gj.gem_matrix(gj.so3_exp(w), t)
    J = jax.jacfwd(f)(t)
    h = 1e-6
    fd = (f(t + h * jnp.eye(3)[0]) - f(t - h * jnp.eye(3)[0])) / (2 * h)
    np.testing.assert_allclose(J[..., 0], fd, atol=1e-8)


def test_sigma_plus_gradient_at_zero_is_finite():
    g = jax.grad(gj.sigma_plus)(jnp.zeros(3))
    assert np.all(np.isfinite(g))


def test_pose_errors_have_finite_gradients_at_zero_error():
    """The rotation and translation errors as training losses: at zero error their
    gradients are finite (zero, at the norm's kink), and elsewhere they match central
    finite differences."""
    from gem_jax import sim

    R = gj.so3_exp(jnp.array([0.3, -0.2, 0.5]))
    t = jnp.array([0.4, -1.0, 2.0])
    at_zero = jax.jit(lambda: [
        jax.grad(gj.rotation_angle)(jnp.eye(3)),
        jax.grad(lambda Re: sim.rotation_error_deg(Re, R))(R),
        jax.jacrev(lambda te: jnp.stack(sim.translation_errors(te, t)))(t)])()
    for g in at_zero:
        assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(at_zero[0], 0.0, atol=1e-12)

    rot = lambda w: sim.rotation_error_deg(gj.so3_exp(w) @ R, R)
    trans = lambda te: jnp.stack(sim.translation_errors(te, t))
    for f, x in ((rot, jnp.array([0.01, 0.02, -0.03])), (trans, t + jnp.array([0.1, -0.2, 0.05]))):
        J = jax.jit(jax.jacfwd(f))(x)
        h = 1e-6
        f = jax.jit(f)
        fd = jnp.stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in jnp.eye(3)], -1)
        np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-8)


def test_float32_smoke():
    R, t = make_poses(seed=4, n_random=4)
    R32, t32 = R.astype(jnp.float32), t.astype(jnp.float32)
    keep = np.linalg.norm(np.asarray(t), axis=1) < 100

    @jax.jit  # one program (eagerly, each operation would compile on its own)
    def run(R32, t32):
        E = jax.vmap(gj.gem_matrix)(R32, t32)
        U, S, Vt = jax.vmap(gj.gem_svd)(R32, t32)
        back = jax.vmap(gj.from_svd_params)(*jax.vmap(gj.svd_params)(R32, t32))
        g = jax.grad(lambda t: jnp.sum(gj.gem_svd(R32[0], t)[1]))(jnp.zeros(3, jnp.float32))
        return jax.vmap(_flat_outputs)(R32, t32), E, (U * S[:, None]) @ Vt, back, g

    out32, E, usv, back, g = (np.asarray(x) for x in run(R32, t32))
    assert out32.dtype == np.float32
    scale = 1 + np.abs(E).max((1, 2))
    for M in (usv, back):
        err = np.abs(M - E).max((1, 2))
        assert np.all(err[keep] / scale[keep] < 1e-5)
    assert g.dtype == jnp.float32 and np.all(np.isfinite(g))


@pytest.mark.parametrize("jit", [False, True])
def test_bad_shapes_raise_value_error(jit):
    wrap = jax.jit if jit else (lambda f: f)
    R, t = jnp.eye(3), jnp.zeros(3)
    with pytest.raises(ValueError, match=r"`t` must have shape \(3\)"):
        wrap(gj.gem_matrix)(R, jnp.zeros(4))
    with pytest.raises(ValueError, match=r"`R` must have shape \(3, 3\)"):
        wrap(gj.gem_svd)(jnp.eye(4), t)
    with pytest.raises(ValueError, match="`t` must be a floating-point array"):
        wrap(gj.gem_eigh)(jnp.zeros(3, jnp.int32))
    with pytest.raises(ValueError, match="`Gamma`"):
        wrap(gj.from_svd_params)(jnp.asarray(1.0), jnp.eye(2), jnp.eye(3))
    with pytest.raises(ValueError, match="`M`"):
        wrap(gj.project_to_gem)(jnp.zeros((6, 5)))
    with pytest.raises(ValueError, match="`lines`"):
        wrap(gj.transform_lines)(R, t, jnp.zeros((4, 5)))


def test_result_names():
    """``gj.result_names``: the names of a batch of codes (here vmapped twice), of its
    shape; a 0-d array for one code; ``ValueError`` for anything but a RESULTS item."""
    R = gj.RESULTS
    pick = lambda c: R.where(c == 0, R.successful, R.where(
        c == 1, R.rank_deficient, R.nonlinear_max_steps_reached))
    names = gj.result_names(jax.vmap(jax.vmap(pick))(jnp.array([[0, 1, 2], [2, 0, 0]])))
    np.testing.assert_array_equal(names, [
        ["successful", "rank_deficient", "nonlinear_max_steps_reached"],
        ["nonlinear_max_steps_reached", "successful", "successful"]])
    assert names.shape == (2, 3) and names.dtype.kind == "U"
    one = gj.result_names(R.too_few_inliers)
    assert one.shape == () and one == "too_few_inliers"
    with pytest.raises(ValueError, match="RESULTS"):
        gj.result_names(jnp.zeros(3, jnp.int32))


def test_nonfinite_input_propagates():
    """NaN in → NaN out; the safe branch at t = 0 never turns NaN into a plausible value."""
    t = jnp.asarray([jnp.nan, 0.0, 0.0])
    U, S, Vt = gj.gem_svd(jnp.eye(3), t)
    assert np.all(np.isnan(S)) and np.any(np.isnan(U)) and np.any(np.isnan(Vt))
    w, Ue = gj.gem_eigh(t)
    assert np.all(np.isnan(w)) and np.any(np.isnan(Ue))
    assert np.isnan(gj.sigma_plus(t))


def test_manifold_retract_local_roundtrip():
    rng = np.random.default_rng(7)
    for tau in [0.0, 1e-8, 0.5, 100.0]:
        R = gj.so3_exp(jnp.asarray(rng.normal(size=3)))
        d = rng.normal(size=3)
        t = jnp.asarray(tau * d / np.linalg.norm(d))
        p = gj.GEMPoint.from_pose(R, t)
        np.testing.assert_allclose(p.to_matrix(), gj.gem_matrix(R, t), atol=1e-12 * (1 + tau))
        for _ in range(3):
            xi = jnp.asarray(rng.normal(size=6) * 0.4)
            q = gj.retract(p, xi)
            np.testing.assert_allclose(gj.local(p, q), xi, atol=1e-11 * (1 + tau))
            # q is a valid point: σ+ ≥ 1, Γ a rotation, matrix = from_svd_params
            assert float(q.sigma_plus) >= 1.0
            np.testing.assert_allclose(np.linalg.det(q.Gamma), 1.0, atol=1e-12)
            np.testing.assert_allclose(
                gj.from_svd_params(q.sigma_plus, q.Gamma, q.Delta), q.to_matrix(),
                atol=1e-11 * (1 + tau))


def test_manifold_smooth_and_full_rank_through_zero():
    """The chart has full rank 6 at t = 0 and the matrix is smooth along a path through
    t = 0 (the first axis of Γ flips, 𝓔 does not jump)."""
    p = gj.GEMPoint.from_pose(gj.so3_exp(jnp.asarray([0.1, 0.2, 0.3])), jnp.zeros(3))
    R, t = p.to_pose()
    J = jax.jit(jax.jacfwd(
        lambda xi: gj.gem_matrix(*gj.pose_retract(R, t, p.Gamma, xi)).reshape(-1)))(jnp.zeros(6))
    assert np.linalg.matrix_rank(np.asarray(J), tol=1e-9) == 6
    s = jnp.linspace(-1e-3, 1e-3, 9)
    path = jax.jit(jax.vmap(
        lambda a: gj.retract(p, jnp.asarray([1.0, 0.3, 0, 0, 0, 0]) * a).to_matrix()))(s)
    second = np.asarray(path[2:] - 2 * path[1:-1] + path[:-2])
    assert np.abs(second).max() < 1e-12  # linear in t: no kink at 0


def test_project_to_gem_exact_and_not_worse_than_naive():
    rng = np.random.default_rng(8)
    proj = jax.jit(jax.vmap(gj.project_to_gem))
    R, t = make_poses(seed=9, n_random=6)
    keep = np.linalg.norm(np.asarray(t), axis=1) <= 50
    R, t = R[keep], t[keep]
    scales = jnp.asarray(rng.choice([-3.0, 0.5, 2.0], size=len(t)))
    M = scales[:, None, None] * jax.vmap(gj.gem_matrix)(R, t)
    out = proj(M)
    Mp = out.scale[:, None, None] * jax.vmap(gj.gem_matrix)(out.R, out.t)
    assert np.abs(np.asarray(Mp - M)).max() < 1e-9
    np.testing.assert_allclose(out.scale, scales, rtol=1e-9)
    noisy = M + 0.1 * jnp.asarray(rng.normal(size=M.shape))
    out = proj(noisy)
    assert np.all(np.asarray(out.distance) <= np.asarray(out.naive_distance) + 1e-12)
    assert np.mean(np.asarray(out.distance) < np.asarray(out.naive_distance) - 1e-6) > 0.5
    Mp = out.scale[:, None, None] * jax.vmap(gj.gem_matrix)(out.R, out.t)
    np.testing.assert_allclose(np.sqrt(np.sum(np.asarray(noisy - Mp) ** 2, (1, 2))), out.distance, rtol=1e-9)


def test_small_linear_algebra_matches_numpy():
    """The LAPACK-free kernels of gem_jax._linalg (Jacobi eigh, det, solves)."""
    from gem_jax import _linalg

    # Each kernel compiled once per size (eagerly, each of its operations would be).
    eigh, smallest3, spd_solve = (jax.jit(f) for f in (
        _linalg.eigh, lambda A: _linalg.smallest_eigh(A, 3), _linalg.spd_solve))
    rng = np.random.default_rng(0)
    for n in (3, 6, 9):
        Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        w = np.concatenate([[0.0, 1e-9], np.logspace(-3, 3, n - 2)])
        A = (Q * w) @ Q.T
        wj, Vj = (np.asarray(x) for x in eigh(jnp.asarray(A)))
        assert np.all(np.diff(wj) >= 0)
        np.testing.assert_allclose(wj, np.linalg.eigvalsh(A), atol=1e-12 * w.max())
        assert np.abs(Vj.T @ Vj - np.eye(n)).max() < 1e-14
        assert np.abs(A @ Vj - Vj * wj).max() < 1e-12 * w.max()
        # The three smallest by inverse subspace iteration: the near-null pair to the
        # rounding floor; the Ritz values never below the eigenvalues.
        ws, Vs, scale = (np.asarray(x) for x in smallest3(jnp.asarray(A)))
        np.testing.assert_allclose(scale, np.trace(A), rtol=1e-12)
        assert np.all(ws >= np.sort(w)[:3] - 1e-12 * w.max())
        np.testing.assert_allclose(ws[:2], [0.0, 1e-9], atol=1e-12 * w.max())
        assert np.abs(A @ Vs - Vs * ws)[:, :2].max() < 1e-12 * w.max()
        assert np.abs(Q[:, :2].T @ Vs[:, 2]).max() < 1e-9  # the null pair's span
        np.testing.assert_allclose(spd_solve(jnp.asarray(A + np.eye(n)), jnp.eye(n)),
                                   np.linalg.inv(A + np.eye(n)), atol=1e-11)
    A, b = rng.normal(size=(3, 3)), rng.normal(size=3)
    assert abs(float(jax.jit(_linalg.det3)(jnp.asarray(A))) - np.linalg.det(A)) < 1e-14
    np.testing.assert_allclose(jax.jit(_linalg.solve3)(jnp.asarray(A), jnp.asarray(b)),
                               np.linalg.solve(A, b), atol=1e-13)
    A = rng.normal(size=(6, 6))
    np.testing.assert_allclose(jax.jit(_linalg.inverse)(jnp.asarray(A)), np.linalg.inv(A),
                               atol=1e-12)
    # The QR factor: RᵀR = MᵀM, upper triangular, also for m < n (zero rows added).
    for m, n in ((30, 18), (6, 18)):
        M = rng.normal(size=(m, n))
        Rq = np.asarray(jax.jit(_linalg.qr_r)(jnp.asarray(M)))
        assert Rq.shape == (n, n) and np.all(np.tril(Rq, -1) == 0)
        np.testing.assert_allclose(Rq.T @ Rq, M.T @ M, atol=1e-12)
    g = jax.grad(lambda M: _linalg.eigh(M)[0][0])(jnp.eye(4))  # repeated eigenvalues
    assert np.all(np.isfinite(np.asarray(g)))


def test_compiler_options_only_where_this_jaxlib_has_them():
    """``xla_cpu_use_fusion_emitters`` left XLA:CPU in jaxlib 0.11.1; from there an
    unknown compiler option is an error and an unknown ``XLA_FLAGS`` entry aborts the
    process, so gem_jax asks for it only before that version (checked by hand on
    0.10.2, 0.11.0, 0.11.1, 0.11.2, 0.12.0, 0.12.1). The options in use compile."""
    import jaxlib
    from gem_jax._jit import XLA_FLAGS, _has_fusion_emitters_option as has

    assert has("0.10.2") and has("0.11.0") and has("0.9.2.dev20260101")
    assert not has("0.11.1") and not has("0.12.1") and not has("1.0.0")
    assert bool(gj.COMPILER_OPTIONS) == has(jaxlib.__version__) == bool(XLA_FLAGS)
    f = jax.jit(lambda x: x + 1, compiler_options=gj.COMPILER_OPTIONS)
    assert float(f(jnp.ones(()))) == 2.0

"""The matcher-like simulator: its kinds of match are what they claim, its noise is
heteroscedastic, its score overlaps between right and wrong matches and no single input
feature gives the answer away; the exact AUROC (the robust estimator on its problems:
``tests/test_robust.py``, with that file's compiled estimator)."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gem_jax as gj
from gem_jax import sim

B = 64  # problems at the default arguments
RIGHT, RANDOM, MOVING, REPEATED, BODY = range(5)


# One compilation for every float64 problem: B noisy problems at the defaults, then 8
# noise-free ones for the geometric tests (the noise is traced).
_batch = jax.jit(jax.vmap(lambda k, noise_px: sim.make_matched_problem(k, noise_px=noise_px)))
# Rows of scores against one row of labels: one compilation per shape.
_aurocs = jax.jit(jax.vmap(sim.auroc, in_axes=(0, None)))


@pytest.fixture(scope="module")
def both():
    keys = jax.random.split(jax.random.key(0), B + 8)
    return _batch(keys, jnp.concatenate([jnp.ones(B), jnp.zeros(8)]))


@pytest.fixture(scope="module")
def noisy(both):
    return jax.tree.map(lambda a: a[:B], both)


@pytest.fixture(scope="module")
def clean(both):
    return jax.tree.map(lambda a: a[B:], both)


def _brute_auroc(s, y):
    pos, neg = s[y][:, None], s[~y][None, :]
    return (np.sum(pos > neg) + 0.5 * np.sum(pos == neg)) / (pos.size * neg.size)


def test_auroc_is_exact_with_ties():
    rng = np.random.default_rng(0)
    y = rng.random(300) < 0.3
    rows = np.stack([rng.integers(0, 7, 300).astype(float),  # many ties
                     rng.normal(size=300), np.arange(300.0) * y, -np.arange(300.0) * y,
                     np.ones(300)])
    got = np.asarray(_aurocs(rows, y))
    np.testing.assert_allclose(got, [_brute_auroc(r, y) for r in rows], atol=1e-12)
    np.testing.assert_allclose(got[2:], [1.0, 0.0, 0.5])
    assert np.isnan(float(sim.auroc(np.arange(4.0), np.ones(4, bool))))


def _features(p):
    """The per-match inputs a network would see (not sigma), named."""
    displacement = jnp.arccos(jnp.clip(jnp.sum(p.bearings1 * p.bearings2, -1), -1, 1))
    feats = {"score": p.score, "camera": p.cam1, "displacement": displacement}
    for f, i in itertools.product((1, 2), range(3)):
        feats[f"bearings{f}[{i}]"] = getattr(p, f"bearings{f}")[..., i]
    for f, i in itertools.product((1, 2), range(2)):
        feats[f"pixels{f}[{i}]"] = getattr(p, f"pixels{f}")[..., i]
    feats["pixel displacement"] = jnp.linalg.norm(p.pixels2 - p.pixels1, axis=-1)
    return feats


def test_score_overlaps_and_no_single_feature_separates(noisy):
    feats = _features(noisy)
    a = np.asarray(_aurocs(jnp.stack([jnp.ravel(f).astype(float) for f in feats.values()]),
                           jnp.ravel(noisy.inliers)))
    separation = dict(zip(feats, np.maximum(a, 1 - a)))
    assert 0.75 <= separation["score"] <= 0.85, separation
    assert max(separation.values()) <= 0.9, separation
    # Structured wrong matches score as high as right ones, random ones lower.
    s, kind = np.asarray(noisy.score), np.asarray(noisy.kind)
    right = s[kind == RIGHT].mean()
    for k in (MOVING, REPEATED, BODY):
        assert abs(s[kind == k].mean() - right) < 0.05
    assert s[kind == RANDOM].mean() < right - 0.3


def test_fields_counts_and_views(noisy):
    n = noisy.kind.shape[1]
    counts = np.stack([np.sum(np.asarray(noisy.kind) == k, 1) for k in range(5)], 1)
    np.testing.assert_array_equal(counts.sum(1), n)
    # Every share is the rounded count; a point leaving the view became a random match.
    assert np.all(counts[:, BODY] == 10)
    assert np.all(counts[:, RANDOM] >= 70) and np.all(counts[:, [MOVING, REPEATED]] <= 10)
    assert counts[:, RANDOM].sum() - 70 * B < 0.01 * B * n
    np.testing.assert_array_equal(noisy.inliers, noisy.kind == RIGHT)
    np.testing.assert_array_equal(noisy.cam1, noisy.cam2)
    assert noisy.kind.dtype == jnp.int32 and noisy.score.dtype == jnp.float64
    assert np.all((noisy.score >= 0) & (noisy.score <= 1))
    # The lines are the camera bearings in the rig frame; pixels are those bearings'.
    Rc = jax.vmap(lambda r, c: r[c])(noisy.rig.rotations, noisy.cam1)
    np.testing.assert_allclose(jnp.einsum("bnij,bnj->bni", Rc, noisy.bearings1),
                               noisy.lines1[..., :3], atol=1e-12)
    np.testing.assert_allclose(jnp.einsum("bnij,bnj->bni", Rc, noisy.bearings2),
                               noisy.lines2[..., :3], atol=1e-12)
    np.testing.assert_allclose(800 * noisy.bearings2[..., :2] / noisy.bearings2[..., 2:],
                               noisy.pixels2, rtol=1e-12)
    assert sim.MATCH_KINDS[BODY] == "body" and len(sim.MATCH_KINDS) == 5


def test_heteroscedastic_noise(noisy):
    """The noise of each bearing has the standard deviation `sigma` per tangent axis,
    three times larger on camera 0 and growing toward the border; noisier right matches
    score lower."""
    Rc = jax.vmap(lambda r, c: r[c])(noisy.rig.rotations, noisy.cam1)
    clean1 = jnp.einsum("bnji,bnj->bni", Rc, noisy.points1 - noisy.origins1)
    clean1 = clean1 / jnp.linalg.norm(clean1, axis=-1, keepdims=True)
    err = jnp.arccos(jnp.clip(jnp.sum(clean1 * noisy.bearings1, -1), -1, 1)) / noisy.sigma
    assert abs(float(jnp.mean(err**2)) - 2) < 0.1  # two tangent axes of unit variance
    sigma, cam = np.asarray(noisy.sigma), np.asarray(noisy.cam1)
    assert 2.5 < sigma[cam == 0].mean() / sigma[cam != 0].mean() < 3.5
    rho = np.linalg.norm(np.asarray(noisy.pixels1), axis=-1)
    ordinary = cam != 0
    assert np.corrcoef(rho[ordinary], sigma[ordinary])[0, 1] > 0.5
    right = np.asarray(noisy.inliers)
    assert np.corrcoef(np.log(sigma[right]), np.asarray(noisy.score)[right])[0, 1] < -0.1


def test_kinds_are_geometrically_what_they_claim(clean):
    p = clean
    res = lambda R, t: np.abs(np.asarray(jax.vmap(gj.geometric_residuals)(
        R, t, p.lines1, p.lines2, p.origins1, p.origins2)))
    kind = np.asarray(p.kind)
    true, moving = res(p.R, p.t), res(p.R_moving, p.t_moving)
    assert np.all(true[kind == RIGHT] < 1e-9)
    assert np.all(moving[kind == MOVING] < 1e-9)
    assert np.median(true[kind == MOVING]) > 1e-2  # ten 4 px thresholds
    # Every ray passes through the point it claims to see, in view of its camera.
    for X, o, line, b in ((p.points1, p.origins1, p.lines1, p.bearings1),
                          (p.points2, p.origins2, p.lines2, p.bearings2)):
        off = jnp.linalg.norm(jnp.cross(X - o, line[..., :3]), axis=-1)
        assert float(jnp.max(off)) < 1e-9
        assert float(jnp.min(b[..., 2])) >= np.cos(np.pi / 4) - 1e-12
    # The body: the same ray in both frames (a point fixed in the rig frame).
    body = kind == BODY
    np.testing.assert_allclose(np.asarray(p.lines1)[body], np.asarray(p.lines2)[body],
                               atol=1e-14)
    assert np.all(np.asarray(p.pixels1)[body][:, 1] >= 0)  # the lower half of the image
    # Repeated structure: the true point shifted by one period along one direction.
    shift = jnp.einsum("bji,bnj->bni", p.R, p.points2 - p.t[:, None]) - p.points1
    np.testing.assert_allclose(np.linalg.norm(shift, axis=-1)[kind == REPEATED], 0.5,
                               rtol=1e-12)
    for b in range(shift.shape[0]):
        d = np.asarray(shift[b])[kind[b] == REPEATED] / 0.5
        np.testing.assert_allclose(np.abs(d @ d[0]), 1, rtol=1e-12)
    assert np.median(true[kind == REPEATED]) > 1e-2


def test_make_problem_is_one_program_per_structure():
    """Called eagerly, ``make_problem`` runs as one compiled program: new values of its
    numbers (given or by default), or its dtype named another way, compile nothing, and
    the problem is the one ``jax.jit`` of it gives."""
    compiles = []

    def listen(event, duration, **kw):
        if event.startswith("/jax/core/compile/"):  # tracing, lowering or compiling
            compiles.append((event, kw.get("fun_name")))

    kw = dict(num_points=23, fov_deg=100.0, mode="mixed")
    key = jax.random.key(5)
    first = sim.make_problem(key, noise_px=0.5, outlier_fraction=0.2, **kw)
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        other = sim.make_problem(key, noise_px=2.0, outlier_fraction=0.4, max_rotation=0.3,
                                 depth_range=(3.0, 9.0), dtype=np.dtype("float64"), **kw)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiles == []
    assert not np.array_equal(first.lines2, other.lines2)
    jitted = jax.jit(lambda k: sim.make_problem(k, noise_px=2.0, outlier_fraction=0.4,
                                                max_rotation=0.3, depth_range=(3.0, 9.0),
                                                **kw))(key)
    for a, b in zip(jax.tree_util.tree_leaves(other), jax.tree_util.tree_leaves(jitted)):
        # To rounding: the tests' LLVM level 0 moves a last bit that the default keeps.
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-15)


def test_float32_and_traced_shares():
    one = jax.jit(jax.vmap(lambda k, f: sim.make_matched_problem(
        k, num_points=50, moving_fraction=f, dtype=jnp.float32), in_axes=(0, None)))
    p = one(jax.random.split(jax.random.key(2), 4), 0.2)
    assert p.lines1.dtype == p.score.dtype == p.sigma.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(p.lines2))) and bool(jnp.all(jnp.isfinite(p.score)))
    assert np.all(np.sum(np.asarray(p.kind) == MOVING, 1) <= 10)
    assert np.sum(np.asarray(p.kind) == MOVING) >= 36


@pytest.mark.parametrize("kw", [dict(rig="generic"), dict(fov_deg=180.0),
                                dict(random_fraction=0.9, body_fraction=0.2),
                                dict(moving_fraction=-0.1), dict(noisy_cameras=-1)])
def test_bad_arguments(kw):
    with pytest.raises(ValueError):
        sim.make_matched_problem(jax.random.key(0), **kw)

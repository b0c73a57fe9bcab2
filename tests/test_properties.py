"""Property-based tests (hypothesis) of the public estimators: random rigs, poses and
scenes, edge cases included (‖t‖ = 0, rotations up to π, far origins, tiny and huge
units, corrupted rows). Every example runs through one compiled function of fixed
shapes, so that the examples cost milliseconds, not compilations.

Invariants:
- with ``throw=False`` nothing raises; a success code comes with a finite,
  orthonormal ``R`` and a finite ``t``; every failure code except
  ``nonlinear_max_steps_reached`` comes with a NaN pose;
- a noise-free, well-posed problem is solved to ~1e-9;
- moving the origin of both frames and changing the unit of length changes the pose
  only as geometry says (``t' = s (t + o − R o)``), for the linear, constrained and
  refined estimates;
- swapping the two frames gives the inverse pose.
"""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import example, given, settings, strategies as st

import gem_jax as gj
from gem_jax import sim

from .conftest import codes

N = 30
SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)


def _similar(lines, origins, off, s):
    """Lines and origins in coordinates ``X' = s (X + off)``."""
    d, m = lines[:, :3], lines[:, 3:]
    return (jnp.concatenate([d, s * (m + jnp.cross(off, d))], -1), s * (origins + off[None]))


def _estimates(l1, l2, o1, o2):
    kw = dict(origins1=o1, origins2=o2, throw=False)
    return (gj.linear_17pt(l1, l2, throw=False), gj.constrained_17pt(l1, l2, throw=False),
            gj.estimate_relative_pose(l1, l2, **kw))


# The three estimators on three problems at once, as one compiled program that the
# corrupted-input test shares (one copy of the estimators' code to compile for both).
_ESTIMATES = jax.jit(jax.vmap(_estimates))


@jax.jit
def _variant_inputs(key, omega, tvec, off, log_s, noise_px, mixed):
    """The problem, its copy in coordinates ``s (X + off)`` and its frames swapped,
    stacked for ``_ESTIMATES``; and the truth."""
    R = gj.so3_exp(omega)
    p = sim.make_problem(key, num_points=N, noise_px=noise_px, noise="gaussian",
                         fov_deg=120.0, mode="mixed", rotation=R, translation=tvec)
    # ``mixed`` picks mixed (cross-camera and same-camera) or locally central rays.
    q = sim.make_problem(key, num_points=N, noise_px=noise_px, noise="gaussian",
                         fov_deg=120.0, rotation=R, translation=tvec)
    p = jax.tree_util.tree_map(lambda a, b: jnp.where(mixed, a, b), p, q)
    s = 10.0**log_s
    l1s, o1s = _similar(p.lines1, p.origins1, off, s)
    l2s, o2s = _similar(p.lines2, p.origins2, off, s)
    t_s = s * (p.t + off - p.R @ off)
    ins = [(p.lines1, p.lines2, p.origins1, p.origins2), (l1s, l2s, o1s, o2s),
           (p.lines2, p.lines1, p.origins2, p.origins1)]
    return (p.R, p.t, t_s, s), jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ins)


def _variants(key, omega, tvec, off, log_s, noise_px, mixed):
    truth, ins = _variant_inputs(key, omega, tvec, off, log_s, noise_px, mixed)
    ests = _ESTIMATES(*ins)
    plain, similar, swapped = (jax.tree_util.tree_map(lambda a: a[i], ests) for i in range(3))
    return dict(truth=truth, plain=plain, similar=similar, swapped=swapped[2])


def _angle(Ra, Rb):
    return float(gj.rotation_angle(jnp.asarray(Ra).T @ jnp.asarray(Rb)))


def _check_codes(est):
    """Success: finite orthonormal R, finite t. Failure: NaN unless max steps."""
    code = codes(est)
    R, t = np.asarray(est.R), np.asarray(est.t)
    if code == "successful":
        assert np.all(np.isfinite(R)) and np.all(np.isfinite(t))
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-9 and abs(np.linalg.det(R) - 1) < 1e-9
    elif code != "nonlinear_max_steps_reached":
        assert np.all(np.isnan(R)) and np.all(np.isnan(t))
    return code


unit_vectors = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), axis=unit_vectors,
       angle=st.sampled_from([0.0, 1e-9, 1e-4]) | st.floats(0.0, np.pi),
       t_dir=unit_vectors, t_norm=st.sampled_from([0.0, 1e-6, 100.0]) | st.floats(0.0, 5.0),
       off_dir=unit_vectors, off_norm=st.sampled_from([0.0, 1e4]) | st.floats(0.0, 100.0),
       log_s=st.floats(-3.0, 3.0), noisy=st.booleans(), mixed=st.booleans())
# A rig that only translates, locally central rays, noise-free (the flat scale).
@example(seed=3, axis=(1.0, 0.0, 0.0), angle=0.0, t_dir=(0.3, -0.5, 0.8), t_norm=1.0,
         off_dir=(0.0, 1.0, 0.0), off_norm=0.0, log_s=0.0, noisy=False, mixed=False)
# A rig at rest, mixed rays, noise-free: seed 4 is a silent failure (0.015° off) without
# the pose at rest as the refinement's second start.
@example(seed=4, axis=(1.0, 0.0, 0.0), angle=0.0, t_dir=(0.3, -0.5, 0.8), t_norm=0.0,
         off_dir=(0.0, 1.0, 0.0), off_norm=1e4, log_s=0.0, noisy=False, mixed=True)
def test_pose_properties(seed, axis, angle, t_dir, t_norm, off_dir, off_norm, log_s, noisy,
                         mixed):
    unit = lambda v: np.asarray(v) / np.linalg.norm(v)
    omega = jnp.asarray(angle * unit(axis))
    tvec = jnp.asarray(t_norm * unit(t_dir))
    off = jnp.asarray(off_norm * unit(off_dir))
    out = _variants(jax.random.key(seed), omega, tvec, off, log_s, 1.0 if noisy else 0.0,
                    mixed)
    R_true, t_true, t_sim, s = out["truth"]
    for group in ("plain", "similar"):
        for est in out[group]:
            _check_codes(est)
    ref = out["plain"][2]
    if not mixed and angle < 1e-3:
        # Locally central rays and (almost) no rotation: every camera's baseline is
        # t + R c − c ≈ t, the same for all, so the metric scale of t is not
        # determined (with t ≈ 0 the true GEM is the spurious (0, I) itself): a known
        # degeneracy of generalized relative pose. With noise the estimate may keep a
        # spurious metric scale (docs/reliability.md), so only noise-free draws with
        # motion are checked: the rotation exact, and t exact where it is reported
        # metric, else its direction, with `scale_observable` False (without rotation
        # the cost is flat along t; reported metric, t would be up to 1e5 times too
        # long).
        if noisy or t_norm < 1e-3:
            return
        assert _check_codes(ref) == "successful"
        assert _angle(ref.R, R_true) < 1e-9
        tn = float(np.linalg.norm(t_true))
        if angle == 0.0:
            assert not bool(ref.scale_observable)
        if bool(ref.scale_observable):
            assert np.linalg.norm(np.asarray(ref.t - t_true)) < 1e-9 * (1 + tn)
        else:  # the direction of the rays' meeting point's motion: t's up to (R − I) m
            assert np.linalg.norm(np.asarray(ref.t) - np.asarray(t_true) / tn) < 1e-6
        return
    if angle < 1e-3 and t_norm < 1e-3:
        # (Almost) no motion: the Sampson residuals of the locally central pairs are
        # homogeneous of degree 0 in their vanishing baselines; with noise Gauss-Newton
        # may not settle within max_steps, and the linear stage cannot express the GEM
        # at rest, (0, I). Exactly at rest, noise-free, the pipeline starts its
        # refinement from the pose at rest (zero cost) and is exact in all three copies;
        # without that start, seed 4 gives a success 0.015° off and seed 26 a swapped
        # problem `rank_deficient`. Near rest (1e-4 rad, 1e-6 m) and with noise it is
        # not checked here (docs/reliability.md).
        if mixed and not noisy and angle == 0.0 and t_norm == 0.0:
            for est in (ref, out["similar"][2], out["swapped"]):
                assert _check_codes(est) == "successful"
                assert _angle(est.R, np.eye(3)) < 1e-9
                assert np.linalg.norm(np.asarray(est.t)) < 1e-9 * float(s) * (
                    1 + float(np.linalg.norm(off)))
        return
    if noisy and t_norm > 10.0:
        # ‖t‖ = 100 m against a 6 m scene, with noise: the copies can reach different
        # local minima (seed 76, 1 rad, with twisted-pair minima unflagged: plain and
        # swapped estimates 3.1° apart, the similar copy's t 9 m off). Twisted-pair
        # minima are `rays_behind` or turned back, but the copies can still reach
        # different minima: an open finding (docs/reliability.md), left out here.
        return
    assert _check_codes(ref) == "successful" and _check_codes(out["swapped"]) == "successful"
    tn = float(np.linalg.norm(t_true))
    if not noisy:  # noise-free and well posed: exact
        assert _angle(ref.R, R_true) < 1e-9
        assert np.linalg.norm(np.asarray(ref.t - t_true)) < 1e-9 * (1 + tn)
    # A similarity of both frames: the same rotations, translations mapped.
    # (tolerances: near-degenerate draws, e.g. ‖t‖ = 100 m against a 6 m scene, are
    # ill-conditioned: their minima are determined to ~1e-6 only)
    scale_t = float(s) * (1 + tn + float(np.linalg.norm(off)) * 2)
    for a, b in zip(out["plain"], out["similar"]):
        if codes(a) == "successful" and codes(b) == "successful":
            assert _angle(a.R, b.R) < 1e-6
            t_mapped = float(s) * (np.asarray(a.t) + np.asarray(off) - np.asarray(a.R) @ np.asarray(off))
            assert np.linalg.norm(np.asarray(b.t) - t_mapped) < 1e-5 * scale_t
    assert codes(out["similar"][2]) == "successful"
    # Swapping the frames: the inverse pose.
    sw = out["swapped"]
    assert _angle(sw.R, np.asarray(ref.R).T) < 1e-6
    np.testing.assert_allclose(np.asarray(sw.t), -np.asarray(ref.R).T @ np.asarray(ref.t),
                               atol=1e-5 * (1 + float(np.linalg.norm(ref.t))))


CORRUPTIONS = ("nan", "inf", "zero_direction", "huge", "duplicate_all", "zero_weight_all")


@jax.jit
def _corrupted_inputs(key, kind, row, value):
    """A problem with one row of ``lines1`` corrupted by ``CORRUPTIONS[kind]``: its
    rays, weights and true pose."""
    p = sim.make_problem(key, num_points=N, noise_px=1.0, fov_deg=120.0, mode="mixed")
    l1, w = p.lines1, jnp.ones(N)
    bad = jnp.stack([
        l1.at[row, 4].set(jnp.nan), l1.at[row, 1].set(jnp.inf),
        l1.at[row, :3].set(0.0), l1.at[row, 3:].multiply(value),
        jnp.broadcast_to(l1[row], l1.shape), l1])
    l1 = bad[kind]
    w = jnp.where(kind == 5, 0.0, w)
    return l1, p.lines2, p.origins1, p.origins2, w, p.R, p.t


def _corrupted(key, kind, row, value):
    l1, l2, o1, o2, w, R, t = _corrupted_inputs(key, kind, row, value)
    # The properties test's program, the corrupted problem in each of its three slots.
    ests = _ESTIMATES(*(jnp.stack([x] * 3) for x in (l1, l2, o1, o2)))
    return (jax.tree_util.tree_map(lambda a: a[0], ests),
            gj.refine(l1, l2, R, t, w, throw=False))


@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), kind=st.sampled_from(range(len(CORRUPTIONS))),
       row=st.integers(0, N - 1), value=st.sampled_from([1e30, 1e150, 1e300, -1e300]))
def test_corrupted_input_gives_codes_not_crashes(seed, kind, row, value):
    ests, ref = _corrupted(jax.random.key(seed), kind, row, value)
    got = [_check_codes(e) for e in (*ests, ref)]
    name = CORRUPTIONS[kind]
    expected = {"nan": "nonfinite_input", "inf": "nonfinite_input",
                "zero_direction": "degenerate_lines"}.get(name)
    if expected is not None:
        assert all(c == expected for c in got), (name, got)
    elif name == "duplicate_all":  # one line repeated: nothing is determined
        assert all(c != "successful" for c in got[:3]), got
    elif name == "zero_weight_all":
        assert got[3] != "successful"

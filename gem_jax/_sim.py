"""Synthetic generalized-camera problems (OpenGV's non-central benchmark protocol), and
problems whose matches look like a real matcher's, for learning to weight them.

Single-problem functions keyed by a PRNG key; batch with ``jax.vmap`` over keys::

    keys = jax.random.split(jax.random.key(0), 1000)
    probs = jax.vmap(lambda k: gem_jax.sim.make_problem(k, noise_px=1.0))(keys)

``make_problem`` draws the scene, the pose and uniform wrong matches;
``make_matched_problem`` builds on its noise-free scene a matcher's output: scores,
structured wrong matches (``MATCH_KINDS``) and heteroscedastic noise; ``auroc`` says how
well a per-match feature tells right from wrong.

Frames: the rig frame at time 1 ("frame 1") and at time 2 ("frame 2"), with
``X2 = R X1 + t``; camera ``k`` sits at ``rig.centers[k]`` with orientation
``rig.rotations[k]`` (camera-to-rig) in both. Units: metres and radians; noise in
pixels of a camera with focal length ``focal`` (px).
"""

import functools
import inspect
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from ._conventions import rotation_from_quaternion
from ._plucker import rays_from_rig
from ._so3 import rotation_angle, safe_sqrt, so3_exp


class Rig(eqx.Module):
    """The cameras of a rig: their centres and orientations in the rig frame.

    The rig is rigid: its cameras sit at the same place in frame 1 and in frame 2.
    Camera ``j`` maps a point from its own frame to the rig frame by
    ``X_rig = rotations[j] @ X_cam + centers[j]``, the convention of
    [`gem_jax.lines_from_rig`][] and [`gem_jax.rays_from_rig`][]. Made by
    [`gem_jax.sim.make_rig`][]; an equinox module, so it can be passed through
    ``jax.jit`` and ``jax.vmap``.

    **Fields:**

    - `centers`: (k, 3) float, metres, rig frame: the centre of each of the `k`
      cameras.
    - `rotations`: (k, 3, 3) float: each camera's rotation, camera-to-rig (camera-frame
      vectors to rig-frame vectors).
    """

    centers: Float[Array, "k 3"]
    rotations: Float[Array, "k 3 3"]


class Problem(eqx.Module):
    """A synthetic relative-pose problem of `n` correspondences, with its ground truth.

    Made by [`gem_jax.sim.make_problem`][]. Frame 1 and frame 2 are the rig frame at the
    two times, related by the true pose: ``X2 = R @ X1 + t``. Lines are Plücker lines
    ``(d, m)`` with unit direction ``d`` and moment ``m = o × d`` for the ray's origin
    ``o``; lengths are in metres. Pass ``lines1``, ``lines2``, ``origins1`` and
    ``origins2`` to the estimators (e.g. [`gem_jax.estimate_relative_pose`][]) and
    compare their pose with ``R`` and ``t`` ([`gem_jax.sim.rotation_error_deg`][],
    [`gem_jax.sim.translation_errors`][]). An equinox module: ``jax.vmap`` over keys
    gives a batch of problems, every field with a leading batch axis.

    **Fields:**

    - `lines1`: (n, 6) float, frame 1: the ray of each correspondence at time 1.
    - `lines2`: (n, 6) float, frame 2: the ray of each correspondence at time 2; for an
      inlier it passes through the same point as `lines1[i]` (up to the bearing
      noise).
    - `R`: (3, 3) float: the true rotation, frame 1 to frame 2.
    - `t`: (3,) float, metres, frame 2: the true translation.
    - `inliers`: (n,) bool: True for a true match, False for a wrong one (an outlier:
      `lines2[i]` is a random ray of its camera).
    - `rig`: the [`gem_jax.sim.Rig`][] of `k` cameras that took the pictures.
    - `cam1`: (n,) int: the camera (an index into `rig`) that sees each point in frame 1.
    - `cam2`: (n,) int: the camera that sees each point in frame 2.
    - `points1`: (n, 3) float, metres, frame 1: the point that each correspondence
      observes (for an outlier, the point of `lines1[i]`).
    - `origins1`: (n, 3) float, metres, frame 1: each ray's origin, its camera's
      centre (for the `"generic"` rig, a random point of its own), the estimators'
      `origins1`.
    - `origins2`: (n, 3) float, metres, frame 2: the same for `lines2`, the
      estimators' `origins2`.
    """

    lines1: Float[Array, "n 6"]
    lines2: Float[Array, "n 6"]
    R: Float[Array, "3 3"]
    t: Float[Array, "3"]
    inliers: Bool[Array, " n"]
    rig: Rig
    cam1: Int[Array, " n"]
    cam2: Int[Array, " n"]
    points1: Float[Array, "n 3"]
    origins1: Float[Array, "n 3"]
    origins2: Float[Array, "n 3"]


def _compiled(*values):
    """``eqx.filter_jit`` for a generator, with the arguments named in ``values``
    (given or by default) passed as arrays where they are Python numbers (or tuples of
    them), and a ``dtype`` argument as a ``numpy.dtype`` (``jnp.float64``,
    ``np.float64`` and ``"float64"`` are one): one program per structure (sizes, kinds,
    ``dtype``, which arguments are ``None``), whatever those values are. Called
    eagerly, the generator's few hundred operations would each compile on their first
    use."""

    def wrap(fn):
        jitted = eqx.filter_jit(fn)
        signature = inspect.signature(fn)

        def as_array(v):
            if isinstance(v, tuple) and all(isinstance(x, (int, float)) for x in v):
                return tuple(jnp.asarray(x) for x in v)
            return jnp.asarray(v) if isinstance(v, (int, float)) and not isinstance(
                v, bool) else v

        @functools.wraps(fn)
        def call(*args, **kwargs):
            # The defaults too: a value passed and the default give one program.
            bound = signature.bind(*args, **kwargs)
            bound.apply_defaults()
            for k in values:
                bound.arguments[k] = as_array(bound.arguments[k])
            if "dtype" in bound.arguments:
                bound.arguments["dtype"] = jnp.dtype(bound.arguments["dtype"])
            return jitted(*bound.args, **bound.kwargs)

        return call

    return wrap


def _unit(key, shape, dtype):
    v = jax.random.normal(key, shape + (3,), dtype)
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def _in_cone(key, shape, half, dtype):
    """Unit vectors uniform in the cone of half-angle ``half`` about ``z``."""
    ku, kphi = jax.random.split(key)
    cos_t = 1 - jax.random.uniform(ku, shape, dtype) * (1 - jnp.cos(half))
    phi = jax.random.uniform(kphi, shape, dtype, 0, 2 * jnp.pi)
    sin_t = jnp.sqrt(1 - cos_t**2)
    return jnp.stack([sin_t * jnp.cos(phi), sin_t * jnp.sin(phi), cos_t], -1)


def random_rotation(key: PRNGKeyArray, dtype=jnp.float64) -> Float[Array, "3 3"]:
    """A random rotation, uniform on SO(3).

    A quaternion with four independent standard normal entries, normalized, is uniform
    on the unit sphere of quaternions, and so its rotation is uniform on SO(3) (the
    Haar measure). The same key gives the same rotation.

    **Arguments:**

    - `key`: a PRNG key (``jax.random.key``).
    - `dtype`: the floating-point dtype of the result (default ``jnp.float64``, which
      needs ``jax_enable_x64``).

    **Returns:**

    A rotation matrix, shape (3, 3), of `dtype`.
    """
    return rotation_from_quaternion(jax.random.normal(key, (4,), dtype))


def rotation_from_rpy(rpy: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The rotation of roll, pitch and yaw angles: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

    Each factor is an active right-handed rotation about a fixed axis (``x``, ``y``,
    ``z``), so a vector is rolled about ``x`` first, then pitched about ``y``, then
    yawed about ``z``. [`gem_jax.sim.make_problem`][] draws its poses this way.

    **Arguments:**

    - `rpy`: (3,) float, radians: ``(roll, pitch, yaw)``.

    **Returns:**

    The rotation matrix, shape (3, 3), of the dtype of `rpy`.
    """
    o = jnp.zeros_like(rpy)
    return (
        so3_exp(jnp.stack([o[0], o[0], rpy[2]]))
        @ so3_exp(jnp.stack([o[0], rpy[1], o[0]]))
        @ so3_exp(jnp.stack([rpy[0], o[0], o[0]]))
    )


RigKind = Literal["multi", "axial", "central", "generic"]


@eqx.filter_jit
def make_rig(
    key: PRNGKeyArray,
    kind: RigKind = "multi",
    num_cameras: int = 4,
    offset: float = 0.5,
    dtype=jnp.float64,
) -> Rig:
    """A random rig of cameras, of one of four kinds.

    Every camera gets a rotation (camera-to-rig) uniform on SO(3)
    ([`gem_jax.sim.random_rotation`][]); where the centres go depends on `kind`. Lengths
    are in metres, in the rig frame.

    **Arguments:**

    - `key`: a PRNG key; the same key gives the same rig.
    - `kind`: where the centres go (default ``"multi"``):
        - ``"multi"``: each at distance `offset` from the rig origin, in a random
          direction (OpenGV's ``generateRandomCameraSystem``);
        - ``"axial"``: on one random line through the origin, each at a distance
          uniform in ``[0, offset]`` on either side;
        - ``"central"``: all at the origin (a central camera: the scale of ``t`` is
          then unobservable);
        - ``"generic"``: as ``"multi"``; [`gem_jax.sim.make_problem`][] then gives
          every ray an origin of its own (a generic non-central camera).
    - `num_cameras`: the number of cameras `k` (int, default 4).
    - `offset`: the size of the rig in metres (float, default 0.5), as above.
    - `dtype`: the floating-point dtype of the arrays (default ``jnp.float64``).

    **Returns:**

    A [`gem_jax.sim.Rig`][] of `num_cameras` cameras.

    **Raises:**

    ``ValueError`` if `kind` is not one of the four above.
    """
    kc, kr, ka = jax.random.split(key, 3)
    if kind in ("multi", "generic"):
        centers = offset * _unit(kc, (num_cameras,), dtype)
    elif kind == "axial":
        axis = _unit(ka, (), dtype)
        s = jax.random.uniform(kc, (num_cameras,), dtype, -1.0, 1.0)
        centers = offset * s[:, None] * axis[None, :]
    elif kind == "central":
        centers = jnp.zeros((num_cameras, 3), dtype)
    else:
        raise ValueError(f"`kind` must be one of {RigKind.__args__}, got {kind!r}.")
    rotations = jax.vmap(lambda k: random_rotation(k, dtype))(
        jax.random.split(kr, num_cameras)
    )
    return Rig(centers, rotations)


def _tangent_noise(key, f, noise_px, focal, noise):
    """Perturb bearings ``f`` (n, 3) along two tangent axes by ``noise_px / focal``."""
    a = jnp.cross(f, jnp.array([[0.0, 0.0, 1.0]], f.dtype) + 0 * f)
    # Within 1e-6 rad of ±z, f × z vanishes or carries a relative rounding error of
    # ε / 1e-6 or more: take f × y there.
    a = jnp.where(jnp.linalg.norm(a, axis=-1, keepdims=True) < 1e-6,
                  jnp.cross(f, jnp.array([[0.0, 1.0, 0.0]], f.dtype) + 0 * f), a)
    a = a / jnp.linalg.norm(a, axis=-1, keepdims=True)
    b = jnp.cross(f, a)
    if noise == "uniform":
        uv = jax.random.uniform(key, f.shape[:-1] + (2,), f.dtype, -1.0, 1.0)
    elif noise == "gaussian":
        uv = jax.random.normal(key, f.shape[:-1] + (2,), f.dtype)
    else:
        raise ValueError(f"`noise` must be 'uniform' or 'gaussian', got {noise!r}.")
    uv = uv * (noise_px / focal)
    g = f + uv[..., :1] * a + uv[..., 1:] * b
    return g / jnp.linalg.norm(g, axis=-1, keepdims=True)


@_compiled("noise_px", "focal", "fov_deg", "outlier_fraction", "max_rotation",
           "max_translation", "depth_range")
def make_problem(
    key: PRNGKeyArray,
    *,
    num_points: int = 100,
    noise_px: float | Float[Array, ""] = 0.0,
    noise: Literal["uniform", "gaussian"] = "uniform",
    focal: float = 800.0,
    fov_deg: float | None = None,
    rig: RigKind | Rig = "multi",
    num_cameras: int = 4,
    offset: float = 0.5,
    mode: Literal["locally_central", "cross_camera", "mixed"] = "locally_central",
    outlier_fraction: float = 0.0,
    max_rotation: float = 0.5,
    max_translation: float = 2.0,
    depth_range: tuple[float, float] = (4.0, 8.0),
    rotation: Float[Array, "3 3"] | None = None,
    translation: Float[Array, "3"] | None = None,
    dtype=jnp.float64,
) -> Problem:
    """One synthetic relative-pose problem with its ground truth.

    The defaults follow OpenGV's non-central benchmark protocol. A random pose
    ``X2 = R @ X1 + t`` relates the rig frame at time 1 (frame 1) and at time 2
    (frame 2); `num_points` points are drawn in frame 1, each seen by one camera of the
    rig at each time; the bearings get noise of `noise_px` pixels of a camera of focal
    length `focal` (an angle of ``noise_px / focal`` radians), and a fraction of the
    correspondences are made wrong matches. Lengths are in metres, angles in radians
    (`fov_deg` in degrees). For a batch, ``jax.vmap`` over keys with the other
    arguments closed over (see the module's example); the numbers (`noise_px`,
    `focal`, `fov_deg`, `outlier_fraction`, `max_rotation`, `max_translation`,
    `depth_range`), `rotation` and `translation` may be traced, while `num_points`,
    `noise`, `rig` (as a kind), `num_cameras`, `mode`, `dtype` and whether
    `fov_deg`, `rotation` and `translation` are ``None`` must be Python values. It
    runs as one compiled program for each of those structures, also when called
    eagerly: those numbers are passed to it as arrays, so that a new value does not
    compile anew.

    **Arguments:**

    - `key`: a PRNG key; the same key (and arguments) gives the same problem.
    - `num_points`: the number of correspondences `n` (int, default 100). Point ``i``
      is seen in frame 1 by camera ``i mod k``.
    - `noise_px`: the bearing noise in pixels (float or scalar array, default 0),
      applied in both frames along two tangent axes of each bearing, scaled by
      ``1 / focal``; the bearing is then normalized.
    - `noise`: the distribution of each tangent coordinate of the noise: ``"uniform"``
      in ``[-noise_px, noise_px]`` (default) or ``"gaussian"`` with standard deviation
      `noise_px`.
    - `focal`: the cameras' focal length in pixels (float, default 800), converting
      `noise_px` to an angle.
    - `fov_deg`: the cameras' full viewing angle in degrees, or ``None`` (default: they
      see in every direction). With it, each point is drawn in the viewing cone of its
      frame-1 camera (about the camera's ``z`` axis) at a distance in `depth_range`
      from that camera, and redrawn (up to 8 draws) until it also lies in the cone of
      its frame-2 camera (if none does, the first draw is kept).
    - `rig`: a kind of rig for [`gem_jax.sim.make_rig`][] (``"multi"``, default;
      ``"axial"``; ``"central"``; ``"generic"``: every ray with an origin of its own)
      or a [`gem_jax.sim.Rig`][] to use as it is.
    - `num_cameras`: the number of cameras `k` for [`gem_jax.sim.make_rig`][] (int,
      default 4; unused when `rig` is a [`gem_jax.sim.Rig`][]).
    - `offset`: the rig's size in metres for [`gem_jax.sim.make_rig`][] (float,
      default 0.5); for ``"generic"`` also the standard deviation of each coordinate of
      a ray's origin.
    - `mode`: which camera sees a point in frame 2: the one that sees it in frame 1
      (``"locally_central"``, default), another one chosen at random
      (``"cross_camera"``), or the same one for even ``i`` and another for odd ``i``
      (``"mixed"``). With one camera, always the same one.
    - `outlier_fraction`: the probability that a correspondence is a wrong match
      (float in ``[0, 1]``, default 0): its frame-2 bearing is replaced by a random
      direction of its frame-2 camera, without noise, uniform on the sphere or, with
      `fov_deg`, uniform in that camera's viewing cone (a wrong match is still a pixel
      of that camera); ``inliers`` is False there.
    - `max_rotation`: roll, pitch and yaw are uniform in ``[-max_rotation,
      max_rotation]`` (radians, default 0.5), composed by
      [`gem_jax.sim.rotation_from_rpy`][].
    - `max_translation`: each coordinate of ``t`` is uniform in ``[-max_translation,
      max_translation]`` (metres, default 2).
    - `depth_range`: ``(lo, hi)`` in metres (default ``(4, 8)``): each point's distance
      is uniform in it, measured from the rig origin in frame 1 (OpenGV's shell) or,
      with `fov_deg`, from its frame-1 camera.
    - `rotation`: a rotation (3, 3), frame 1 to frame 2, in place of the random one
      (default ``None``).
    - `translation`: a translation (3,) in metres in place of the random one (default
      ``None``).
    - `dtype`: the floating-point dtype of every array (default ``jnp.float64``, which
      needs ``jax_enable_x64``).

    **Returns:**

    A [`gem_jax.sim.Problem`][] of `num_points` correspondences (its docstring lists
    the fields and their frames).

    **Raises:**

    ``ValueError`` if `rig` is a string but not a kind of rig, `mode` is not one of the
    three above, or `noise` is neither ``"uniform"`` nor ``"gaussian"``.
    """
    dtype = jnp.dtype(dtype)
    k_rig, k_pose, k_t, k_cam, k_pts, k_n1, k_n2, k_out, k_cross = jax.random.split(key, 9)
    if isinstance(rig, str):
        rig_kind = rig
        rig = make_rig(k_rig, rig, num_cameras, offset, dtype)
    else:
        rig_kind = "multi"
    k = rig.centers.shape[0]
    n = num_points
    rpy = jax.random.uniform(k_pose, (3,), dtype, -max_rotation, max_rotation)
    R = rotation_from_rpy(rpy)
    t = jax.random.uniform(k_t, (3,), dtype, -max_translation, max_translation)
    if rotation is not None:
        R = jnp.asarray(rotation, dtype)
    if translation is not None:
        t = jnp.asarray(translation, dtype)

    cam1 = jnp.arange(n) % k
    if mode == "locally_central" or k == 1:
        cam2 = cam1
    elif mode in ("cross_camera", "mixed"):
        shift = jax.random.randint(k_cross, (n,), 1, k)
        cam2 = (cam1 + shift) % k
        if mode == "mixed":
            cam2 = jnp.where(jnp.arange(n) % 2 == 0, cam1, cam2)
    else:
        raise ValueError(
            f"`mode` must be 'locally_central', 'cross_camera' or 'mixed', got {mode!r}."
        )

    lo, hi = depth_range
    tries = 8 if fov_deg is not None else 1
    kd, kr_ = jax.random.split(k_pts)
    dirs = _unit(kd, (tries, n), dtype)
    dist = jax.random.uniform(kr_, (tries, n), dtype, lo, hi)
    if fov_deg is None:
        cand = dist[..., None] * dirs  # shell around the rig origin
    else:
        # Uniform in the cone of half-angle fov/2 about each frame-1 camera's z axis.
        local = _in_cone(kd, (tries, n), jnp.deg2rad(fov_deg) / 2, dtype)
        world = jnp.einsum("nij,tnj->tni", rig.rotations[cam1], local)
        cand = rig.centers[cam1][None] + dist[..., None] * world
    cand2 = jnp.einsum("ij,tnj->tni", R, cand) + t[None, None, :]
    f1 = jnp.einsum("nji,tnj->tni", rig.rotations[cam1], cand - rig.centers[cam1][None])
    f2 = jnp.einsum("nji,tnj->tni", rig.rotations[cam2], cand2 - rig.centers[cam2][None])
    f1 = f1 / jnp.linalg.norm(f1, axis=-1, keepdims=True)
    f2 = f2 / jnp.linalg.norm(f2, axis=-1, keepdims=True)
    if fov_deg is not None:
        ok = f2[..., 2] >= jnp.cos(jnp.deg2rad(fov_deg) / 2)
        pick = jnp.argmax(ok, axis=0)  # first try visible in frame 2 (else the first)
    else:
        pick = jnp.zeros((n,), jnp.int32)
    sel = lambda a: jnp.take_along_axis(a, pick[None, :, None], 0)[0]
    X1, f1, f2 = sel(cand), sel(f1), sel(f2)

    f1 = _tangent_noise(k_n1, f1, noise_px, focal, noise)
    f2 = _tangent_noise(k_n2, f2, noise_px, focal, noise)
    ko1, ko2 = jax.random.split(k_out)
    outlier = jax.random.uniform(ko1, (n,), dtype) < outlier_fraction
    if fov_deg is None:
        wrong = _unit(ko2, (n,), dtype)
    else:  # a wrong match is still a pixel of the frame-2 camera: inside its cone
        wrong = _in_cone(ko2, (n,), jnp.deg2rad(fov_deg) / 2, dtype)
    f2 = jnp.where(outlier[:, None], wrong, f2)

    lines1, o1 = rays_from_rig(rig.centers, rig.rotations, cam1, f1)
    lines2, o2 = rays_from_rig(rig.centers, rig.rotations, cam2, f2)
    if rig_kind == "generic":
        # Every ray gets its own origin: slide the camera centre off the ray.
        kg1, kg2 = jax.random.split(k_cross)
        o1 = offset * jax.random.normal(kg1, (n, 3), dtype)
        X2 = X1 @ R.T + t[None, :]
        o2 = offset * jax.random.normal(kg2, (n, 3), dtype)
        d1 = X1 - o1
        d2 = X2 - o2
        d1 = d1 / jnp.linalg.norm(d1, axis=-1, keepdims=True)
        d2 = d2 / jnp.linalg.norm(d2, axis=-1, keepdims=True)
        d1 = _tangent_noise(k_n1, d1, noise_px, focal, noise)
        d2 = _tangent_noise(k_n2, d2, noise_px, focal, noise)
        # The wrong matches' bearings above, in the frame-2 camera's frame, written in
        # the rig frame (uniform on the sphere, without `fov_deg`, in either frame).
        if fov_deg is not None:
            wrong = jnp.einsum("nij,nj->ni", rig.rotations[cam2], wrong)
        d2 = jnp.where(outlier[:, None], wrong, d2)
        lines1 = jnp.concatenate([d1, jnp.cross(o1, d1)], -1)
        lines2 = jnp.concatenate([d2, jnp.cross(o2, d2)], -1)
    return Problem(lines1, lines2, R, t, ~outlier, rig, cam1, cam2, X1, o1, o2)


MATCH_KINDS = ("right", "random", "moving", "repeated", "body")
"""The kinds of match of [`gem_jax.sim.make_matched_problem`][], by code: the
``MatchedProblem.kind`` of a match indexes this tuple.

- ``0``, ``"right"``: a true match of a static scene point (an inlier of the pose).
- ``1``, ``"random"``: a wrong match: its frame-2 pixel is a random pixel of its camera.
- ``2``, ``"moving"``: a true match of a point of a moving object, which has a rigid
  motion of its own (``MatchedProblem.R_moving``, ``t_moving``).
- ``3``, ``"repeated"``: repeated structure: the frame-2 pixel sees the scene point
  shifted by one period along the structure's direction.
- ``4``, ``"body"``: the vehicle's own body: a point fixed in the rig frame, at the same
  pixel of the same camera in both frames (the rays of a rig at rest).
"""


class MatchedProblem(Problem):
    """A synthetic relative-pose problem whose matches look like a real matcher's: a
    [`gem_jax.sim.Problem`][] with the side information a learned filter would see.

    Made by [`gem_jax.sim.make_matched_problem`][]. Every camera is a pinhole of focal
    length ``focal`` (px) whose image is the disc of its viewing cone; pixel
    coordinates are measured from the principal point (``u`` along the camera's ``x``,
    ``v`` along its ``y``, ``z`` the optical axis). Match ``i`` is seen by the same
    camera in both frames (``cam1 == cam2``). An equinox module: ``jax.vmap`` over keys
    gives a batch, every field with a leading batch axis.

    **Fields:**

    - `lines1`, `lines2`, `R`, `t`, `rig`, `cam1`, `cam2`, `origins1`, `origins2`: as in
      [`gem_jax.sim.Problem`][]; the lines carry the bearing noise.
    - `inliers`: (n,) bool: ``kind == 0``, the matches of the true pose.
    - `points1`: (n, 3) float, metres, frame 1: the point that the frame-1 ray sees
      (for a body match, the body point in the rig frame).
    - `points2`: (n, 3) float, metres, frame 2: the point that the frame-2 ray sees:
      ``R @ points1 + t`` for a right match, ``R_moving @ points1 + t_moving`` for a
      moving one, ``R @ (points1 + s) + t`` for repeated structure (``s`` the shift of
      one period, ``± period`` times one unit direction of the problem),
      ``points1`` for a body match, and a point at a random depth of `depth_range` on
      the random ray for a random one.
    - `kind`: (n,) int32: the kind of each match, a code of
      [`gem_jax.sim.MATCH_KINDS`][] (0 right, 1 random, 2 moving, 3 repeated, 4 body).
    - `score`: (n,) float in ``[0, 1]``: the matcher's confidence.
    - `sigma`: (n,) float, radians: the standard deviation of the Gaussian noise on
      each tangent axis of both of the match's bearings.
    - `bearings1`, `bearings2`: (n, 3) float, unit, in the frame of the match's camera:
      the noisy bearings of `lines1` and `lines2`.
    - `pixels1`, `pixels2`: (n, 2) float, px: the noisy pixel ``focal * (x, y) / z``
      of each bearing, from the principal point.
    - `R_moving`: (3, 3) float: the moving object's rotation, frame 1 to frame 2.
    - `t_moving`: (3,) float, metres, frame 2: the moving object's translation; its
      points map by ``X2 = R_moving @ X1 + t_moving``.
    """

    points2: Float[Array, "n 3"]
    kind: Int[Array, " n"]
    score: Float[Array, " n"]
    sigma: Float[Array, " n"]
    bearings1: Float[Array, "n 3"]
    bearings2: Float[Array, "n 3"]
    pixels1: Float[Array, "n 2"]
    pixels2: Float[Array, "n 2"]
    R_moving: Float[Array, "3 3"]
    t_moving: Float[Array, "3"]


def _count(fraction, n):
    """The number of matches of a share of ``n`` (rounded), as an int32 array."""
    return jnp.round(jnp.asarray(fraction) * n).astype(jnp.int32)


def make_matched_problem(
    key: PRNGKeyArray,
    *,
    num_points: int = 200,
    random_fraction: float | Float[Array, ""] = 0.35,
    moving_fraction: float | Float[Array, ""] = 0.05,
    repeated_fraction: float | Float[Array, ""] = 0.05,
    body_fraction: float | Float[Array, ""] = 0.05,
    moving_rotation: float | Float[Array, ""] = 0.2,
    moving_translation: float | Float[Array, ""] = 0.5,
    period: float | Float[Array, ""] = 0.5,
    noise_px: float | Float[Array, ""] = 1.0,
    noisy_cameras: int = 1,
    noisy_factor: float | Float[Array, ""] = 3.0,
    border_noise: float | Float[Array, ""] = 2.0,
    score_logits: tuple[float, ...] | Float[Array, "5"] = (1.5, -0.5, 1.5, 1.5, 1.5),
    score_noise_slope: float | Float[Array, ""] = 0.5,
    score_std: float | Float[Array, ""] = 1.0,
    focal: float = 800.0,
    fov_deg: float = 90.0,
    rig: RigKind | Rig = "multi",
    num_cameras: int = 4,
    offset: float = 0.5,
    max_rotation: float = 0.3,
    max_translation: float = 1.0,
    depth_range: tuple[float, float] = (4.0, 8.0),
    rotation: Float[Array, "3 3"] | None = None,
    translation: Float[Array, "3"] | None = None,
    dtype=jnp.float64,
) -> MatchedProblem:
    """One synthetic relative-pose problem whose matches look like a real matcher's:
    scored, with structured wrong matches and heteroscedastic noise.

    The scene, rig and pose are those of [`gem_jax.sim.make_problem`][] with
    `fov_deg` (each point in the viewing cone of its camera, which sees it in both
    frames: ``cam1 == cam2``), drawn noise-free from its own share of `key`. Then:

    - Kinds ([`gem_jax.sim.MATCH_KINDS`][]): the moving object is the
      ``round(moving_fraction n)`` points nearest to a random point of the scene (in
      frame 1) that its motion keeps in view; of the others, in random order,
      ``round(repeated_fraction n)`` see repeated structure, ``round(body_fraction n)``
      are replaced by points of the vehicle's body (in the lower half ``v ≥ 0`` of
      their camera's image, 0.5 to 2 m from it) and ``round(random_fraction n)`` get a
      random frame-2 pixel (uniform in the viewing cone); the rest are right. A match
      whose frame-2 point would leave its camera's view becomes a random match, so
      that every noise-free pixel lies in its camera's view.
    - The moving object turns by `moving_rotation` about a random axis through its
      seed point and moves by `moving_translation` in a random direction (both in
      frame 1) before the rig's motion; repeated structure shifts the point by
      `period` along one random direction of the problem (or against it, where that
      keeps it in view).
    - Noise: match ``i`` has ``sigma_px = noise_px g`` with the noise factor ``g =
      c (1 + border_noise (ρ1² + ρ2²) / 2)``: ``c`` is `noisy_factor` for the first
      `noisy_cameras` cameras and 1 for the others, ``ρ`` each noise-free pixel's
      distance from the principal point over the image's radius ``focal tan(fov/2)``.
      Both bearings get Gaussian noise of ``sigma = sigma_px / focal`` radians on each
      tangent axis.
    - Score: ``sigmoid(score_logits[kind] − score_noise_slope log2(g) + score_std
      z)``, ``z`` standard normal: right and wrong scores overlap, noisier matches score
      lower, and at the defaults structured wrong matches score as high as right ones
      (the pooled AUROC of the score, right against wrong, is about 0.8).

    Every share, magnitude and noise or score parameter may be traced (so ``jax.vmap``
    over them works; traced shares are not checked, and where they sum to more than 1
    there are no right matches); `num_points`, `noisy_cameras`, `fov_deg`, `focal`, `rig` (as a
    kind), `num_cameras`, `dtype` and whether `rotation` and `translation` are
    ``None`` must be Python values. Lengths in metres, angles in radians (`fov_deg` in
    degrees).

    **Arguments:**

    - `key`: a PRNG key; the same key (and arguments) gives the same problem.
    - `num_points`: the number of matches `n` (int, default 200); match ``i`` is seen
      by camera ``i mod k``.
    - `random_fraction`: the share of the `n` matches that are random wrong matches
      (default 0.35).
    - `moving_fraction`: the share on the moving object, its size (default 0.05).
    - `repeated_fraction`: the share of repeated structure (default 0.05).
    - `body_fraction`: the share on the vehicle's body (default 0.05). The four shares
      are non-negative and sum to at most 1; the rest are right matches.
    - `moving_rotation`: the moving object's rotation angle, radians (default 0.2).
    - `moving_translation`: the length of its translation, metres (default 0.5).
    - `period`: the period of the repeated structure, metres (default 0.5).
    - `noise_px`: the noise standard deviation in px of an ordinary camera at the
      principal point (default 1).
    - `noisy_cameras`: how many cameras (the first ones) are noisier (int, default 1).
    - `noisy_factor`: how much noisier they are (default 3).
    - `border_noise`: the growth of the noise toward the image border: at the border
      ``1 + border_noise`` times the noise at the centre (default 2).
    - `score_logits`: (5,) the mean logit of the score of each kind of match, by code
      (default ``(1.5, -0.5, 1.5, 1.5, 1.5)``: only random matches score low).
    - `score_noise_slope`: the fall of the logit per doubling of the noise factor
      ``g`` (default 0.5).
    - `score_std`: the standard deviation of the logit about its mean (default 1).
    - `focal`: the focal length in px (default 800).
    - `fov_deg`: the cameras' full viewing angle in degrees, in (0, 180) (default 90).
    - `rig`: a kind of rig of [`gem_jax.sim.make_rig`][] (``"multi"``, default;
      ``"axial"``; ``"central"``; not ``"generic"``, whose rays have no cameras) or a
      [`gem_jax.sim.Rig`][].
    - `num_cameras`: the number of cameras `k` of a rig made here (int, default 4).
    - `offset`: the size of a rig made here, metres (default 0.5).
    - `max_rotation`: the bound of roll, pitch and yaw of the pose, radians (default
      0.3), as in [`gem_jax.sim.make_problem`][].
    - `max_translation`: the bound of each coordinate of ``t``, metres (default 1).
    - `depth_range`: ``(lo, hi)``, metres: each scene point's distance from its
      camera (default ``(4, 8)``).
    - `rotation`: a rotation (3, 3) in place of the random one (default ``None``).
    - `translation`: a translation (3,) in metres in place of the random one
      (default ``None``).
    - `dtype`: the floating-point dtype of every float array (default
      ``jnp.float64``, which needs ``jax_enable_x64``).

    **Returns:**

    A [`gem_jax.sim.MatchedProblem`][] of `num_points` matches (its docstring lists
    the fields, their units and frames).

    **Raises:**

    ``ValueError`` if `rig` is ``"generic"`` or not a kind of rig, `fov_deg` is not
    in (0, 180), `noisy_cameras` is not an int ≥ 0, or Python shares are negative or
    sum to more than 1.
    """
    shares = dict(random_fraction=random_fraction, moving_fraction=moving_fraction,
                  repeated_fraction=repeated_fraction, body_fraction=body_fraction)
    for name, v in shares.items():
        if isinstance(v, (int, float)) and not v >= 0:
            raise ValueError(f"`{name}` must be non-negative, got {v!r}.")
    if all(isinstance(v, (int, float)) for v in shares.values()) and sum(shares.values()) > 1:
        raise ValueError(f"The shares {shares} must sum to at most 1.")
    if isinstance(rig, str) and rig == "generic":
        raise ValueError("`rig` must not be 'generic': its rays have no cameras.")
    if not 0 < fov_deg < 180:
        raise ValueError(f"`fov_deg` must be in (0, 180), got {fov_deg!r}.")
    if not isinstance(noisy_cameras, int) or noisy_cameras < 0:
        raise ValueError(f"`noisy_cameras` must be an int >= 0, got {noisy_cameras!r}.")
    dtype = jnp.dtype(dtype)
    n = num_points
    (k_base, k_seed, k_axis, k_move, k_order, k_dir, k_body, k_bdepth, k_rand,
     k_rdepth, k_noise, k_score) = jax.random.split(key, 12)
    base = make_problem(
        k_base, num_points=n, focal=focal, fov_deg=fov_deg, rig=rig,
        num_cameras=num_cameras, offset=offset, max_rotation=max_rotation,
        max_translation=max_translation, depth_range=depth_range, rotation=rotation,
        translation=translation, dtype=dtype,
    )
    R, t, cams, X1 = base.R, base.t, base.cam1, base.points1
    Rc, C = base.rig.rotations[cams], base.rig.centers[cams]
    half = jnp.deg2rad(jnp.asarray(fov_deg, dtype)) / 2

    def bearing(X):  # the unit bearing of rig-frame points in their cameras' frames
        f = jnp.einsum("nji,nj->ni", Rc, X - C)
        return f / jnp.linalg.norm(f, axis=-1, keepdims=True)

    def in_view(X):
        return bearing(X)[:, 2] >= jnp.cos(half)

    def to_frame2(X):
        return X @ R.T + t[None, :]

    # The moving object: the points nearest to a seed that stay in view.
    seed = X1[jax.random.randint(k_seed, (), 0, n)]
    Q = so3_exp(moving_rotation * _unit(k_axis, (), dtype))
    v = moving_translation * _unit(k_move, (), dtype)
    R_moving, t_moving = R @ Q, R @ (seed - Q @ seed + v) + t
    X2_moving = X1 @ R_moving.T + t_moving[None, :]
    far = jnp.linalg.norm(X1 - seed[None, :], axis=-1) + jnp.where(in_view(X2_moving), 0, 1e9)
    moving = jnp.argsort(jnp.argsort(far)) < _count(moving_fraction, n)
    # The other kinds, in random order among the remaining points.
    order = jnp.argsort(jnp.argsort(
        jnp.where(moving, 2.0, jax.random.uniform(k_order, (n,), dtype))))
    edges = jnp.cumsum(jnp.stack([_count(repeated_fraction, n), _count(body_fraction, n),
                                  _count(random_fraction, n)]))
    kind = jnp.where(moving, 2, jnp.select(
        [order < edges[0], order < edges[1], order < edges[2]], [3, 4, 1], 0))

    # Frame-2 points of each kind (frame 1 for the body: fixed in the rig frame).
    shift = period * _unit(k_dir, (), dtype)[None, :]
    X2_repeated = jnp.where(in_view(to_frame2(X1 + shift))[:, None],
                            to_frame2(X1 + shift), to_frame2(X1 - shift))
    b_body = _in_cone(k_body, (n,), half, dtype)
    b_body = b_body.at[:, 1].set(jnp.abs(b_body[:, 1]))  # the lower half of the image
    X_body = C + jax.random.uniform(k_bdepth, (n, 1), dtype, 0.5, 2.0) * jnp.einsum(
        "nij,nj->ni", Rc, b_body)
    depth = jax.random.uniform(k_rdepth, (n, 1), dtype, *depth_range)
    X2_random = C + depth * jnp.einsum("nij,nj->ni", Rc, _in_cone(k_rand, (n,), half, dtype))
    X2 = jnp.select([kind[:, None] == c for c in (0, 2, 3, 4)],
                    [to_frame2(X1), X2_moving, X2_repeated, X_body], X2_random)
    lost = (kind != 4) & ~in_view(X2)  # a point out of view: a random match instead
    kind = jnp.where(lost, 1, kind).astype(jnp.int32)
    X1 = jnp.where(kind[:, None] == 4, X_body, X1)
    X2 = jnp.where(lost[:, None], X2_random, X2)

    # Heteroscedastic noise and the score.
    f1, f2 = bearing(X1), bearing(X2)
    radius = jnp.tan(half)
    rho2 = (jnp.sum(f1[:, :2] ** 2, -1) / f1[:, 2] ** 2
            + jnp.sum(f2[:, :2] ** 2, -1) / f2[:, 2] ** 2) / (2 * radius**2)
    factor = jnp.where(jnp.arange(base.rig.centers.shape[0]) < noisy_cameras,
                       jnp.asarray(noisy_factor, dtype), jnp.ones((), dtype))[cams]
    g = factor * (1 + border_noise * rho2)
    sigma_px = noise_px * g
    kn1, kn2 = jax.random.split(k_noise)
    f1 = _tangent_noise(kn1, f1, sigma_px[:, None], focal, "gaussian")
    f2 = _tangent_noise(kn2, f2, sigma_px[:, None], focal, "gaussian")
    logit = (jnp.asarray(score_logits, dtype)[kind] - score_noise_slope * jnp.log2(g)
             + score_std * jax.random.normal(k_score, (n,), dtype))
    lines1, o1 = rays_from_rig(base.rig.centers, base.rig.rotations, cams, f1)
    lines2, o2 = rays_from_rig(base.rig.centers, base.rig.rotations, cams, f2)
    return MatchedProblem(
        lines1=lines1, lines2=lines2, R=R, t=t, inliers=kind == 0, rig=base.rig,
        cam1=cams, cam2=cams, points1=X1, origins1=o1, origins2=o2, points2=X2,
        kind=kind, score=jax.nn.sigmoid(logit), sigma=(sigma_px / focal).astype(dtype),
        bearings1=f1, bearings2=f2, pixels1=focal * f1[:, :2] / f1[:, 2:],
        pixels2=focal * f2[:, :2] / f2[:, 2:], R_moving=R_moving, t_moving=t_moving,
    )


def auroc(scores: Float[Array, " n"], labels: Bool[Array, " n"]) -> Float[Array, ""]:
    """The exact area under the ROC curve of scores for binary labels (Mann–Whitney).

    The probability that the score of a random positive exceeds that of a random
    negative, ties counting one half: ``(#{s_p > s_q} + #{s_p = s_q} / 2) / (P Q)`` over
    the ``P`` positives ``p`` and ``Q`` negatives ``q``, by sorting (``O(n log n)``).
    0.5 is chance; a score that ranks the negatives above is below 0.5 (use ``max(a,
    1 − a)`` for how well a feature separates the classes either way). Jittable.

    **Arguments:**

    - `scores`: (n,) float or int, finite: the score of each sample.
    - `labels`: (n,) bool: True for a positive (e.g. ``MatchedProblem.inliers``).

    **Returns:**

    A float scalar array in ``[0, 1]`` (the default float dtype); NaN where there is
    no positive or no negative.
    """
    scores, labels = jnp.ravel(scores), jnp.ravel(labels).astype(bool)
    negatives = jnp.sort(jnp.where(labels, jnp.inf, scores))  # positives sort last
    below = jnp.searchsorted(negatives, scores, side="left")
    upto = jnp.searchsorted(negatives, scores, side="right")
    ftype = jnp.result_type(float)
    wins = jnp.sum(jnp.where(labels, (below + upto).astype(ftype) / 2, 0))
    pos = jnp.sum(labels).astype(ftype)
    return wins / (pos * (labels.size - pos))


def rotation_error_deg(R_est: Float[Array, "3 3"], R_true: Float[Array, "3 3"]):
    """The angle between an estimated and a true rotation, in degrees.

    The angle of the rotation ``R_trueᵀ R_est`` (the geodesic distance on SO(3)),
    computed with ``atan2``, accurate for small and large errors alike.

    **Arguments:**

    - `R_est`: (3, 3) float: the estimated rotation.
    - `R_true`: (3, 3) float: the true rotation (e.g. ``Problem.R``).

    **Returns:**

    A float scalar array: the angle in degrees, in ``[0, 180]``.
    """
    return jnp.rad2deg(rotation_angle(R_true.T @ R_est))


def translation_errors(t_est: Float[Array, "3"], t_true: Float[Array, "3"]):
    """The errors of an estimated translation: absolute, relative and of direction.

    Both translations are in the same frame and units (for a
    [`gem_jax.sim.Problem`][], frame 2 and metres). The direction error is the one to
    use where the scale is unobservable (a central rig).

    **Arguments:**

    - `t_est`: (3,) float: the estimated translation.
    - `t_true`: (3,) float: the true translation (e.g. ``Problem.t``).

    **Returns:**

    A tuple ``(absolute, relative, angular_deg)`` of float scalar arrays:

    - `absolute`: ``‖t_true − t_est‖``, in the units of the translations (metres);
    - `relative`: ``‖t_true − t_est‖ / ‖t_true‖`` (unitless; not finite where
      `t_true` is zero);
    - `angular_deg`: the angle between the directions of `t_est` and `t_true`, in
      degrees, in ``[0, 180]`` (``atan2``, accurate at small angles).

    Every error has a finite gradient at zero error (zero there, where the norm has its
    kink), so that they serve as training losses; so has [`gem_jax.sim.rotation_error_deg`][].
    """
    d, c = t_true - t_est, jnp.cross(t_est, t_true)
    err = safe_sqrt(d @ d)
    nt = safe_sqrt(t_true @ t_true)
    ang = jnp.rad2deg(jnp.arctan2(safe_sqrt(c @ c), t_est @ t_true))
    return err, err / nt, ang

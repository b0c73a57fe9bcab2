"""Synthetic generalized-camera problems (OpenGV's non-central benchmark protocol).

Single-problem functions keyed by a PRNG key; batch with ``jax.vmap`` over keys::

    keys = jax.random.split(jax.random.key(0), 1000)
    probs = jax.vmap(lambda k: gem_jax.sim.make_problem(k, noise_px=1.0))(keys)

Frames: the rig frame at time 1 ("frame 1") and at time 2 ("frame 2"), with
``X2 = R X1 + t``; camera ``k`` sits at ``rig.centers[k]`` with orientation
``rig.rotations[k]`` (camera-to-rig) in both. Units: metres and radians; noise in
pixels of a camera with focal length ``focal`` (px).
"""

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
    arguments closed over (see the module's example); `noise_px`, `rotation` and
    `translation` may be traced, while `num_points`, `noise`, `rig` (as a kind),
    `num_cameras`, `mode`, `dtype` and whether `fov_deg`, `rotation` and
    `translation` are ``None`` must be Python values.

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

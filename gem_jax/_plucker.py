"""Plücker lines ``l = (d, m)``: unit direction ``d``, moment ``m = c × d`` for any
point ``c`` on the line. Lengths are in the units of the rig (metres in ``gem_jax.sim``).
"""

import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from . import _columns as V
from ._errors import check_array


def lines_from_points(
    origins: Float[Array, "n 3"], directions: Float[Array, "n 3"]
) -> Float[Array, "n 6"]:
    """Plücker lines ``(d, c × d)`` through the points ``origins`` along ``directions``.

    ``d`` is the normalized direction and ``m = c × d`` the moment, the same for every
    point ``c`` of the line; the lines are in the frame of the inputs. A zero direction
    gives a NaN line (never a plausible one), which the estimators report as
    ``RESULTS.degenerate_lines`` ([`gem_jax.RESULTS`][]).

    **Arguments:**

    - `origins`: (N, 3) float, a point ``c`` of each line, in any length unit.
    - `directions`: (N, 3) float, the direction of each line, of any nonzero length, in
      the frame of `origins`.

    **Returns:**

    (N, 6) float lines ``(d, m)``, the moments in the length unit of `origins`.

    Raises ``ValueError``, naming the argument, where `origins` is not (N, 3) or
    `directions` not of its shape, or either is not floating point (``check_array``).
    """
    origins = check_array(origins, "origins", (None, 3))
    directions = check_array(directions, "directions", (origins.shape[0], 3))
    d = directions / jnp.linalg.norm(directions, axis=-1, keepdims=True)
    return jnp.concatenate([d, jnp.cross(origins, d)], axis=-1)


def lines_from_rig(
    centers: Float[Array, "k 3"],
    rotations: Float[Array, "k 3 3"],
    camera_index: Int[Array, " n"],
    bearings: Float[Array, "n 3"],
) -> Float[Array, "n 6"]:
    """Plücker lines, in the rig frame, of bearings seen by the cameras of a rig.

    Bearing ``i`` is rotated into the rig frame by the rotation of camera
    ``camera_index[i]`` and becomes the line through that camera's centre
    ([`gem_jax.lines_from_points`][]). To pass the camera centres to the estimators as
    well, use [`gem_jax.rays_from_rig`][].

    **Arguments:**

    - `centers`: (K, 3) float, each camera's centre in the rig frame, in any length
      unit.
    - `rotations`: (K, 3, 3) float, each camera's camera-to-rig rotation
      (``X_rig = rotations[k] X_cam + centers[k]``, the convention of
      [`gem_jax.sim.Rig`][]; [`gem_jax.rig_camera`][] converts PoseLib's and COLMAP's
      extrinsics).
    - `camera_index`: (N,) int, the camera of each bearing, in ``[0, K)``.
    - `bearings`: (N, 3) float, each ray's direction in its camera's frame, of any
      nonzero length.

    **Returns:**

    (N, 6) float lines ``(d, m)`` in the rig frame, the moments in the length unit of
    `centers`.

    Raises ``ValueError``, naming the argument, where `centers` is not (K, 3),
    `rotations` not (K, 3, 3), `bearings` not (N, 3) or `camera_index` not (N,)
    (``check_array``).
    """
    return rays_from_rig(centers, rotations, camera_index, bearings)[0]


def rays_from_rig(
    centers: Float[Array, "k 3"],
    rotations: Float[Array, "k 3 3"],
    camera_index: Int[Array, " n"],
    bearings: Float[Array, "n 3"],
) -> tuple[Float[Array, "n 6"], Float[Array, "n 3"]]:
    """The lines of [`gem_jax.lines_from_rig`][] and each ray's origin.

    The origin of a ray is its camera's centre in the rig frame. Pass the origins as
    ``origins1``/``origins2`` to [`gem_jax.estimate_relative_pose`][],
    [`gem_jax.estimate_relative_pose_robust`][] or [`gem_jax.refine`][], whose geometric
    cost then pivots each ray about its own camera centre.

    **Arguments:**

    - `centers`: (K, 3) float, each camera's centre in the rig frame, in any length
      unit.
    - `rotations`: (K, 3, 3) float, each camera's camera-to-rig rotation
      (``X_rig = rotations[k] X_cam + centers[k]``, the convention of
      [`gem_jax.sim.Rig`][]; [`gem_jax.rig_camera`][] converts PoseLib's and COLMAP's
      extrinsics).
    - `camera_index`: (N,) int, the camera of each bearing, in ``[0, K)``.
    - `bearings`: (N, 3) float, each ray's direction in its camera's frame, of any
      nonzero length.

    **Returns:**

    A tuple ``(lines, origins)``: ``lines`` (N, 6) float in the rig frame and
    ``origins`` (N, 3) float, ``centers[camera_index]``.

    Raises ``ValueError``, naming the argument, where `centers` is not (K, 3),
    `rotations` not (K, 3, 3), `bearings` not (N, 3) or `camera_index` not (N,)
    (``check_array``).
    """
    centers = check_array(centers, "centers", (None, 3))
    rotations = check_array(rotations, "rotations", (centers.shape[0], 3, 3))
    bearings = check_array(bearings, "bearings", (None, 3))
    camera_index = check_array(
        camera_index, "camera_index", (bearings.shape[0],), floating=False
    )
    d = jnp.einsum("nij,nj->ni", rotations[camera_index], bearings)
    origins = centers[camera_index]
    return lines_from_points(origins, d), origins


def transform_lines(
    R: Float[Array, "3 3"], t: Float[Array, "3"], lines: Float[Array, "n 6"]
) -> Float[Array, "n 6"]:
    """Lines of frame 1 written in frame 2, for ``X2 = R X1 + t``.

    ``(d, m) -> (R d, R m + t × R d)``: the direction rotates, and the moment picks up
    the translation. For the other direction pass the inverse pose,
    [`gem_jax.invert_pose`][]`(R, t)`.

    **Arguments:**

    - `R`: (3, 3) float rotation, frame 1 to frame 2.
    - `t`: (3,) float translation, the origin of frame 1 in frame 2, in the length unit
      of the moments.
    - `lines`: (N, 6) float Plücker lines ``(d, m)`` in frame 1.

    **Returns:**

    (N, 6) float lines in frame 2.

    Raises ``ValueError``, naming the argument, where `R` is not (3, 3), `t` not (3,) or
    `lines` not (N, 6), or one of them is not floating point (``check_array``).
    """
    R = check_array(R, "R", (3, 3))
    t = check_array(t, "t", (3,))
    lines = check_array(lines, "lines", (None, 6))
    d = lines[:, :3] @ R.T
    m = lines[:, 3:] @ R.T + jnp.cross(t, d)
    return jnp.concatenate([d, m], axis=-1)


def line_points_near_each_other(
    lines1: Float[Array, "n 6"], lines2: Float[Array, "n 6"]
) -> tuple[Float[Array, "n 3"], Float[Array, "n 3"]]:
    """For each pair, the points of ``lines1[i]`` and ``lines2[i]`` (overlaid in one
    frame) where they come closest; the lines' foot points where they are (near)
    parallel. For a locally central rig both are the camera centre."""

    d1, m1, d2, m2 = (V.cols(x) for x in (lines1[:, :3], lines1[:, 3:], lines2[:, :3], lines2[:, 3:]))
    p1, p2 = V.cross(d1, m1), V.cross(d2, m2)
    # Minimize |p1 + a d1 - p2 - b d2|² over a, b.
    b11, b12, b22 = V.dot(d1, d1), V.dot(d1, d2), V.dot(d2, d2)
    w = V.add(p1, V.scale(-1.0, p2))
    det = b11 * b22 - b12 * b12
    # det = b11 b22 sin²θ (θ: the angle between the directions). Below sin²θ = 1e-8
    # (θ < 1e-4 rad) the pair counts as parallel: a and b are ratios of quantities of
    # order sin²θ, whose cancellation leaves them a relative error of about ε / sin²θ
    # (2e-8 in float64; in float32, ε = 1.2e-7, det is rounding noise at that size).
    ok = det > 1e-8 * b11 * b22
    dets = jnp.where(ok, det, 1.0)
    a = jnp.where(ok, (b12 * V.dot(d2, w) - b22 * V.dot(d1, w)) / dets, 0.0)
    b = jnp.where(ok, (b11 * V.dot(d2, w) - b12 * V.dot(d1, w)) / dets, 0.0)
    q1 = V.add(p1, V.scale(a, d1))
    q2 = V.add(p2, V.scale(b, d2))
    return jnp.stack(q1, -1), jnp.stack(q2, -1)

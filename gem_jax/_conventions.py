"""Conversions to and from the conventions of PoseLib, COLMAP and OpenGV, written once.

gem_jax: a relative pose ``(R, t)`` maps rig frame 1 to rig frame 2,
``X2 = R X1 + t`` (PoseLib's returned ``CameraPose`` and COLMAP's ``rig2_from_rig1``
mean the same, so they need no conversion; OpenGV's ``transformation_t [R|t]`` is the
inverse, frame 2 in frame 1: see [`gem_jax.invert_pose`][]). A camera of a rig is
given by its centre ``c`` and its camera-to-rig rotation ``Rc``
(``X_rig = Rc X_cam + c``), as in OpenGV's ``camOffsets``/``camRotations``; PoseLib's
``CameraPose`` and COLMAP's ``Rigid3d`` for camera extrinsics are ``cam_from_rig``:
``X_cam = R X_rig + t``, so ``R = Rcᵀ``, ``t = −Rcᵀ c``. Quaternions: PoseLib
``q = (w, x, y, z)``, COLMAP ``Rotation3d.quat = (x, y, z, w)``; both Hamilton, unit,
active rotation.
"""

from typing import Literal

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._errors import check_array


def invert_pose(R: Float[Array, "3 3"], t: Float[Array, "3"]):
    """The inverse pose ``(Rᵀ, −Rᵀ t)``: ``b_from_a`` from ``a_from_b``.

    If ``X2 = R X1 + t`` then ``X1 = Rᵀ X2 − Rᵀ t``. It converts gem_jax's relative pose
    (frame 1 to frame 2, as PoseLib's returned ``CameraPose`` and COLMAP's
    ``rig2_from_rig1``) to and from OpenGV's ``transformation_t [R|t]`` (frame 2 in
    frame 1).

    **Arguments:**

    - `R`: (3, 3) float rotation of the pose ``a_from_b``.
    - `t`: (3,) float translation of the pose ``a_from_b`` (the origin of ``b`` in
      ``a``).

    **Returns:**

    A tuple ``(Rᵀ, −Rᵀ t)``: (3, 3) and (3,) float, the pose ``b_from_a``.

    Raises ``ValueError``, naming the argument, where `R` is not (3, 3) or `t` not (3,),
    or either is not floating point (``check_array``).
    """
    R = check_array(R, "R", (3, 3))
    t = check_array(t, "t", (3,))
    return R.T, -R.T @ t


def cam_from_rig(center: Float[Array, "3"], rotation: Float[Array, "3 3"]):
    """PoseLib's and COLMAP's camera extrinsics ``(R, t)`` of a rig camera.

    A rig camera is given, as in OpenGV's ``camOffsets``/``camRotations`` and
    [`gem_jax.sim.Rig`][], by its centre ``c`` in the rig frame and its camera-to-rig
    rotation ``Rc`` (``X_rig = Rc X_cam + c``). PoseLib's ``CameraPose`` and COLMAP's
    ``Rigid3d`` hold ``cam_from_rig``, ``X_cam = R X_rig + t``, with ``R = Rcᵀ`` and
    ``t = −Rcᵀ c``. The inverse is [`gem_jax.rig_camera`][].

    **Arguments:**

    - `center`: (3,) float, the camera's centre ``c`` in the rig frame, in the length
      unit of the rig.
    - `rotation`: (3, 3) float, the camera-to-rig rotation ``Rc``.

    **Returns:**

    A tuple ``(R, t)``: (3, 3) and (3,) float, with ``X_cam = R X_rig + t``.

    Raises ``ValueError``, naming the argument, where `center` is not (3,) or `rotation`
    not (3, 3), or either is not floating point (``check_array``).
    """
    center = check_array(center, "center", (3,))
    rotation = check_array(rotation, "rotation", (3, 3))
    return rotation.T, -rotation.T @ center


def rig_camera(R: Float[Array, "3 3"], t: Float[Array, "3"]):
    """The rig camera ``(center, rotation)`` of camera extrinsics ``(R, t)``.

    The inverse of [`gem_jax.cam_from_rig`][]. For PoseLib's ``CameraPose`` or COLMAP's
    ``cam_from_rig`` ``(R, t)``, ``X_cam = R X_rig + t``: ``center = −Rᵀ t`` and
    ``rotation = Rᵀ``, the inputs of [`gem_jax.lines_from_rig`][] and
    [`gem_jax.rays_from_rig`][].

    **Arguments:**

    - `R`: (3, 3) float rotation, rig frame to camera frame.
    - `t`: (3,) float translation, the rig origin in the camera frame.

    **Returns:**

    A tuple ``(center, rotation)``: ``center`` (3,) float, the camera's centre in the
    rig frame, and ``rotation`` (3, 3) float, camera to rig.

    Raises ``ValueError``, naming the argument, where `R` is not (3, 3) or `t` not (3,),
    or either is not floating point (``check_array``).
    """
    Rt, c = invert_pose(R, t)
    return c, Rt


QuatOrder = Literal["wxyz", "xyzw"]


def _check_order(order):
    if order not in ("wxyz", "xyzw"):
        raise ValueError(f"`order` must be 'wxyz' (PoseLib) or 'xyzw' (COLMAP), got {order!r}.")


def rotation_from_quaternion(q: Float[Array, "4"], order: QuatOrder = "wxyz"):
    """The rotation matrix of a Hamilton quaternion (active rotation).

    ``q`` is normalized first, so any nonzero norm will do, and ``q`` and ``−q`` give
    the same rotation. PoseLib stores ``(w, x, y, z)``, COLMAP's ``Rotation3d.quat``
    ``(x, y, z, w)``. The inverse is [`gem_jax.quaternion_from_rotation`][].

    **Arguments:**

    - `q`: (4,) float quaternion, of any nonzero norm (a zero ``q`` gives NaN).
    - `order`: ``"wxyz"`` (PoseLib's order, the default) or ``"xyzw"`` (COLMAP's).

    **Returns:**

    The rotation matrix (3, 3), of the dtype of `q`.

    Raises ``ValueError`` naming `order` for another order, and, naming `q`, where `q`
    is not (4,) or not floating point (``check_array``).
    """
    _check_order(order)
    q = check_array(q, "q", (4,))
    q = q / jnp.linalg.norm(q)
    if order == "wxyz":
        w, x, y, z = q
    else:
        x, y, z, w = q
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ],
        q.dtype,
    )


def quaternion_from_rotation(R: Float[Array, "3 3"], order: QuatOrder = "wxyz"):
    """The unit quaternion (``w ≥ 0``) of a rotation matrix, in ``order``.

    Shepperd's method: the largest of ``w², x², y², z²`` decides the branch, so the
    result is accurate at every angle. Hamilton convention, active rotation, as in
    PoseLib and COLMAP; the inverse is [`gem_jax.rotation_from_quaternion`][].

    **Arguments:**

    - `R`: (3, 3) float rotation matrix.
    - `order`: ``"wxyz"`` (PoseLib's order, the default) or ``"xyzw"`` (COLMAP's).

    **Returns:**

    The unit quaternion (4,) float, in `order`, with ``w ≥ 0``.

    Raises ``ValueError`` naming `order` for another order, and, naming `R`, where `R`
    is not (3, 3) or not floating point (``check_array``).
    """
    _check_order(order)
    R = check_array(R, "R", (3, 3))
    tr = jnp.trace(R)
    cands = jnp.stack([
        jnp.stack([1 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
        jnp.stack([R[2, 1] - R[1, 2], 1 + 2 * R[0, 0] - tr, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]),
        jnp.stack([R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1 + 2 * R[1, 1] - tr, R[1, 2] + R[2, 1]]),
        jnp.stack([R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1 + 2 * R[2, 2] - tr]),
    ])
    i = jnp.argmax(jnp.stack([tr, R[0, 0], R[1, 1], R[2, 2]]))
    q = cands[i]
    q = q / jnp.linalg.norm(q)
    q = jnp.where(q[0] < 0, -q, q)
    return q if order == "wxyz" else jnp.concatenate([q[1:], q[:1]])


def pinhole_bearings(
    pixels: Float[Array, "n 2"],
    focal: Float[Array, "n 2"] | Float[Array, "2"],
    principal_point: Float[Array, "n 2"] | Float[Array, "2"],
) -> Float[Array, "n 3"]:
    """Unit bearings (camera frame, ``z`` forward) of pixels of pinhole cameras.

    ``((u − cx)/fx, (v − cy)/fy, 1)``, normalized: ``x`` along the image's ``u`` axis
    and ``y`` along ``v``. For cameras with distortion, undistort first
    (``pycolmap.Camera.cam_from_img`` gives the normalized ``(x, y)``: pass it with
    focal 1 and principal point 0). A pixel error ``e`` of such a camera is a bearing
    error of about ``e / f`` radians, the unit of the robust estimator's ``threshold``
    ([`gem_jax.estimate_relative_pose_robust`][]).

    **Arguments:**

    - `pixels`: (N, 2) float pixel coordinates ``(u, v)``.
    - `focal`: (N, 2) or (2,) float focal lengths ``(fx, fy)`` in pixels, one per pixel
      or shared.
    - `principal_point`: (N, 2) or (2,) float principal point ``(cx, cy)`` in pixels,
      one per pixel or shared.

    **Returns:**

    (N, 3) float unit bearings in the camera frame, of the dtype of `pixels`.

    Raises ``ValueError`` naming `pixels` where it is not (N, 2) or not floating point
    (``check_array``); `focal` and `principal_point` must broadcast to (N, 2).
    """
    pixels = check_array(pixels, "pixels", (None, 2))
    n = pixels.shape[0]
    focal = jnp.broadcast_to(jnp.asarray(focal, pixels.dtype), (n, 2))
    pp = jnp.broadcast_to(jnp.asarray(principal_point, pixels.dtype), (n, 2))
    xy = (pixels - pp) / focal
    f = jnp.concatenate([xy, jnp.ones((n, 1), pixels.dtype)], -1)
    return f / jnp.linalg.norm(f, axis=-1, keepdims=True)

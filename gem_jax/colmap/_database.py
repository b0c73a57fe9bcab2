"""Reading a COLMAP project: its rigs, frames, cameras, keypoints and matches, as the
matches of every pair of frames, and those matches as padded batches of rays."""

import dataclasses
import functools
import os
import sqlite3

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pycolmap
from jaxtyping import Array, Bool, Float, Int

import gem_jax as gj


class Rays(eqx.Module):
    """The rays of a batch of frame pairs, padded with weight 0 to one number of rows,
    as [`gem_jax.colmap.FramePairs.rays`][] returns them: the arguments of
    [`gem_jax.estimate_relative_pose_robust`][] with a leading batch axis.

    **Attributes:**

    - `lines1`, `lines2`: (B, N, 6) float Plücker lines ``(d, m)`` of each match in
      the rig frames of the frame pair's first and second frame (unit ``d``, the length
      unit of the rigs' ``sensor_from_rig``).
    - `origins1`, `origins2`: (B, N, 3) float, each ray's camera centre in its rig
      frame.
    - `weights`: (B, N) float, 1 for a match, 0 for padding and for keypoints that
      could not be undistorted.
    - `frame_pairs`: (B,) int, the index of each row's frame pair in
      [`gem_jax.colmap.FramePairs`][], −1 for a padding problem (all weights 0).
    """

    lines1: Float[Array, "b n 6"]
    lines2: Float[Array, "b n 6"]
    origins1: Float[Array, "b n 3"]
    origins2: Float[Array, "b n 3"]
    weights: Float[Array, "b n"]
    frame_pairs: Int[Array, " b"]


@dataclasses.dataclass(frozen=True, eq=False)
class FramePairs:
    """The matches of a COLMAP database grouped by pairs of frames, as
    [`gem_jax.colmap.read_database`][] reads them.

    A frame is one exposure of a rig (the images of its cameras taken together). Every
    image pair with matches belongs to one frame pair: ``(frame_id1, frame_id2)`` with
    ``frame_id1 < frame_id2``, or ``frame_id1 == frame_id2`` for two images of one
    frame, whose relative pose the rig's calibration gives. The matches are stored flat,
    ``M`` rows in all, grouped by frame pair (rows ``offsets[p]:offsets[p + 1]``) and,
    inside it, by image pair (rows ``image_pair_offsets[q]:image_pair_offsets[q + 1]``),
    each row oriented from the image of the first frame to the image of the second.

    Cameras are indexed ``k = 0 … K − 1`` over all rigs. Conventions: COLMAP's
    ``sensor_from_rig`` (``X_cam = R X_rig + t``) for each camera; a frame pair's
    relative pose is ``rig2_from_rig1``, gem_jax's ``(R, t)`` with ``X2 = R X1 + t``.

    **Attributes:**

    - `database`: the database's path.
    - `cameras`: tuple of K ``pycolmap.Camera``, with their models and distortion.
    - `cams_from_rig`: tuple of K ``pycolmap.Rigid3d``, each camera's
      ``sensor_from_rig`` (the identity for a rig's reference camera).
    - `centers`: (K, 3) float, each camera's centre in its rig frame.
    - `rotations`: (K, 3, 3) float, each camera's camera-to-rig rotation
      ([`gem_jax.rig_camera`][]).
    - `rigs_of_one`: bool, True where the database had no rigs or frames and each
      camera was taken as a rig of one, each image as a frame of its own.
    - `frame_ids`: (P, 2) int, the frames of each frame pair.
    - `offsets`: (P + 1,) int, the first row of each frame pair, then ``M``.
    - `image_ids`: (Q, 2) int, each image pair's images, the first in ``frame_ids[p,
      0]``, the second in ``frame_ids[p, 1]``.
    - `image_pair_offsets`: (Q + 1,) int, the first row of each image pair, then ``M``.
    - `image_pair_frame_pair`: (Q,) int, the frame pair ``p`` of each image pair.
    - `matches`: (M, 2) int, each match's keypoint indices in its two images (the rows
      of ``Database.read_matches(image_id1, image_id2)``, oriented as `image_ids`).
    - `points1`, `points2`: (M, 2) float, the keypoints in pixels.
    - `camera1`, `camera2`: (M,) int, the camera index ``k`` of each keypoint.
    - `bearings1`, `bearings2`: (M, 3) float unit bearings in the camera frames
      (``pycolmap.Camera.cam_ray_from_img``: distortion removed), NaN where a keypoint
      could not be undistorted.
    - `thresholds`: (M,) float, radians per pixel of each match: the mean of its two
      cameras' ``cam_from_img_threshold(1)`` (``1/f`` for a pinhole camera).
    - `true_inliers`: (M,) bool or None: with a reconstruction, whether both keypoints
      observe the same 3D point.
    - `true_poses`: (P, 3, 4) float or None: with a reconstruction, each frame pair's
      true ``rig2_from_rig1`` as ``[R | t]`` (NaN where a frame has no pose).
    """

    database: str
    cameras: tuple
    cams_from_rig: tuple
    centers: Float[np.ndarray, "k 3"]
    rotations: Float[np.ndarray, "k 3 3"]
    rigs_of_one: bool
    frame_ids: Int[np.ndarray, "p 2"]
    offsets: Int[np.ndarray, " p1"]
    image_ids: Int[np.ndarray, "q 2"]
    image_pair_offsets: Int[np.ndarray, " q1"]
    image_pair_frame_pair: Int[np.ndarray, " q"]
    matches: Int[np.ndarray, "m 2"]
    points1: Float[np.ndarray, "m 2"]
    points2: Float[np.ndarray, "m 2"]
    camera1: Int[np.ndarray, " m"]
    camera2: Int[np.ndarray, " m"]
    bearings1: Float[np.ndarray, "m 3"]
    bearings2: Float[np.ndarray, "m 3"]
    thresholds: Float[np.ndarray, " m"]
    true_inliers: Bool[np.ndarray, " m"] | None = None
    true_poses: Float[np.ndarray, "p 3 4"] | None = None

    @property
    def same_frame(self) -> Bool[np.ndarray, " p"]:
        """(P,) bool: whether each frame pair is two images of one frame."""
        return self.frame_ids[:, 0] == self.frame_ids[:, 1]

    @property
    def num_matches(self) -> Int[np.ndarray, " p"]:
        """(P,) int: each frame pair's number of matches."""
        return np.diff(self.offsets)

    def flat_rays(self):
        """The rays of all M matches, unpadded: lines and origins in the rig frames
        ([`gem_jax.rays_from_rig`][]) and weights, 0 where a keypoint could not be
        undistorted. Computed once, then kept.

        **Returns:**

        A tuple ``(lines1, lines2, origins1, origins2, weights)`` of NumPy arrays,
        (M, 6), (M, 6), (M, 3), (M, 3) and (M,) float.
        """
        return self._rays_of_all

    @functools.cached_property
    def _rays_of_all(self):
        out = []
        for cam, f in ((self.camera1, self.bearings1), (self.camera2, self.bearings2)):
            ok = np.all(np.isfinite(f), axis=1)
            f = np.where(ok[:, None], f, [0.0, 0.0, 1.0])
            lines, origins = _rays_from_rig(jnp.asarray(self.centers), jnp.asarray(
                self.rotations), jnp.asarray(cam), jnp.asarray(f))
            out.append((np.asarray(lines), np.asarray(origins), ok))
        (l1, o1, ok1), (l2, o2, ok2) = out
        return l1, l2, o1, o2, (ok1 & ok2).astype(np.float64)

    def rays(self, indices, size: int | None = None) -> Rays:
        """The rays of some frame pairs, padded with weight 0 to `size` rows.

        Lines and origins in the rig frames through [`gem_jax.rays_from_rig`][], from
        each keypoint's bearing; rows whose keypoint could not be undistorted get
        weight 0.

        **Arguments:**

        - `indices`: (B,) int, frame pairs ``p`` (−1: a padding problem of weight 0).
        - `size`: int, the rows of each problem, at least the largest frame pair's
          number of matches (default: that number).

        **Returns:**

        A [`gem_jax.colmap.Rays`][] of B problems of `size` rows.
        """
        indices = np.asarray(indices, np.int64)
        counts = np.where(indices >= 0, self.num_matches[indices], 0)
        size = int(max(counts.max(initial=0), 1)) if size is None else int(size)
        if counts.max(initial=0) > size:
            raise ValueError(f"`size` {size} is below a frame pair's {counts.max()} matches.")
        flat = self.flat_rays()
        out = [np.zeros((len(indices), size, x.shape[1]) if x.ndim == 2 else
                        (len(indices), size)) for x in flat]
        for i, p in enumerate(indices):
            if p < 0:
                continue
            rows = slice(self.offsets[p], self.offsets[p + 1])
            for o, x in zip(out, flat):
                o[i, : counts[i]] = x[rows]
        l1, l2, o1, o2, w = (jnp.asarray(x) for x in out)
        return Rays(l1, l2, o1, o2, w, jnp.asarray(indices))


# One compiled program (called eagerly, each of its operations would compile on first
# use); the same values.
_rays_from_rig = jax.jit(gj.rays_from_rig)


def _open(database):
    """``pycolmap.Database`` of an existing file (``Database.open`` creates one)."""
    path = os.fspath(database)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no COLMAP database at {path!r}")
    try:
        return pycolmap.Database.open(path)
    except RuntimeError as e:
        raise ValueError(f"{path!r} is not a COLMAP database: {e}") from None


def _rigs(db, cameras):
    """The camera index table ``{camera_id: k}`` over all rigs and each camera's
    ``sensor_from_rig``."""
    index, cams_from_rig = {}, []
    for rig in db.read_all_rigs():
        for s in sorted(rig.sensor_ids(), key=lambda s: s.id):
            if s.type != pycolmap.SensorType.CAMERA:
                continue
            if s.id not in cameras:
                raise ValueError(f"rig {rig.rig_id} names camera {s.id}, which the "
                                 "database does not hold")
            if rig.is_ref_sensor(s):
                pose = pycolmap.Rigid3d()
            elif rig.has_sensor_from_rig(s):
                pose = rig.sensor_from_rig(s)
            else:
                raise ValueError(
                    f"rig {rig.rig_id} has no calibration (sensor_from_rig) for camera "
                    f"{s.id}: give it one (colmap rig_configurator with the "
                    "cam_from_rig poses) or configure its cameras as rigs of one")
            if s.id in index:
                raise ValueError(f"camera {s.id} belongs to more than one rig")
            index[s.id] = len(cams_from_rig)
            cams_from_rig.append(pose)
    return index, cams_from_rig


def _keypoints(db, image_id, image, camera):
    """Pixels (n, 2) of an image's keypoints and their bearings (n, 3), NaN where the
    camera's model does not undistort them."""
    kp = db.read_keypoints(image_id)
    if kp.shape[0] == 0:
        raise ValueError(f"image {image_id} ({image.name!r}) has matches but no "
                         "keypoints in the database")
    px = np.asarray(kp[:, :2], np.float64)
    try:
        f = np.asarray(camera.cam_ray_from_img(px), np.float64)
    except Exception as e:  # pycolmap raises its own types
        raise ValueError(f"camera {camera.camera_id} ({camera.model.name}) cannot "
                         f"undistort the keypoints of image {image_id}: {e}") from None
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    return px, f


def _reconstruction(reconstruction):
    if reconstruction is None or isinstance(reconstruction, pycolmap.Reconstruction):
        return reconstruction
    path = os.fspath(reconstruction)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no COLMAP reconstruction folder at {path!r}")
    return pycolmap.Reconstruction(path)


def read_database(database, *, reconstruction=None) -> FramePairs:
    """Read a COLMAP database's rigs, frames, cameras, keypoints and matches, grouped by
    pairs of frames.

    Every camera must belong to a rig whose ``sensor_from_rig`` is known for it (the
    rig's reference camera has the identity); every image to a frame. A database without
    rigs or frames (images imported one by one) is read as rigs of one camera, each
    image a frame of its own (`rigs_of_one`). Keypoints are undistorted through each
    camera's model (``pycolmap.Camera.cam_ray_from_img``); a keypoint that does not
    undistort to a finite bearing gets weight 0 in the rays. Image pairs without
    matches are left out.

    **Arguments:**

    - `database`: the path of a COLMAP database (``database.db``), read only.
    - `reconstruction`: optional truth to compare with: a ``pycolmap.Reconstruction``
      or the folder of a sparse model of the same images (its frames' poses and the 3D
      points each keypoint observes).

    **Returns:**

    A [`gem_jax.colmap.FramePairs`][].

    Raises ``FileNotFoundError`` where `database` or `reconstruction` is no file or
    folder, and ``ValueError`` naming the thing where the database is not a COLMAP
    database, has no images or no matches, a rig lacks a camera's calibration or names
    a camera the database does not hold, an image has no camera, no frame (where other
    images have frames) or matches but no keypoints, a match names a keypoint the image
    does not have, or a camera's parameters do not fit its model.
    """
    db = _open(database)
    try:
        return _read(db, os.fspath(database), _reconstruction(reconstruction))
    finally:
        db.close()


def _cameras(db, path):
    """``{camera_id: pycolmap.Camera}``; a camera pycolmap cannot read (an unknown model,
    parameters that do not fit it) named."""
    try:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
    except (ValueError, RuntimeError) as e:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            ids = [r[0] for r in con.execute("SELECT camera_id FROM cameras")]
        finally:
            con.close()
        for i in ids:
            try:
                db.read_camera(i)
            except (ValueError, RuntimeError) as e1:
                raise ValueError(f"camera {i} of {path!r} cannot be read: {e1}") from None
        raise ValueError(f"the cameras of {path!r} cannot be read: {e}") from None
    for c in cameras.values():
        if not c.verify_params():
            raise ValueError(f"camera {c.camera_id}: its {len(c.params)} parameters do "
                             f"not fit its model {c.model.name}")
    return cameras


def _read(db, path, rec):
    cameras = _cameras(db, path)
    images = {im.image_id: im for im in db.read_all_images()}
    if not images:
        raise ValueError(f"the database {path!r} has no images")
    rigs_of_one = db.num_frames() == 0
    if rigs_of_one:
        index = {cid: k for k, cid in enumerate(sorted(cameras))}
        cams_from_rig = [pycolmap.Rigid3d() for _ in index]
    else:
        index, cams_from_rig = _rigs(db, cameras)
    frame_of = {}
    for iid, im in images.items():
        if im.camera_id not in cameras:
            raise ValueError(f"image {iid} ({im.name!r}) names camera {im.camera_id}, "
                             "which the database does not hold")
        if im.camera_id not in index:
            raise ValueError(f"camera {im.camera_id} of image {iid} ({im.name!r}) "
                             "belongs to no rig")
        if rigs_of_one:
            frame_of[iid] = iid
        elif not im.has_frame_id():
            raise ValueError(f"image {iid} ({im.name!r}) belongs to no frame")
        else:
            frame_of[iid] = im.frame_id

    pair_ids, all_matches = db.read_all_matches()
    groups = {}
    for pair_id, M in zip(pair_ids, all_matches):
        if len(M) == 0:
            continue
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        for i in (a, b):
            if i not in images:
                raise ValueError(f"matches name image {i}, which the database does "
                                 "not hold")
        fa, fb = frame_of[a], frame_of[b]
        M = np.asarray(M, np.int64)
        if fa > fb or (fa == fb and a > b):
            a, b, fa, fb, M = b, a, fb, fa, M[:, ::-1]
        groups.setdefault((fa, fb), []).append((a, b, M))
    if not groups:
        raise ValueError(f"the database {path!r} has no matches: run COLMAP's feature "
                         "matching first")

    keypoints = {}

    def kp(i):
        if i not in keypoints:
            keypoints[i] = _keypoints(db, i, images[i], cameras[images[i].camera_id])
        return keypoints[i]

    point3d = {}

    def observed(i):
        if i not in point3d:
            if i not in rec.images:
                point3d[i] = np.full(len(kp(i)[0]), -1, np.int64)
            else:
                pts = rec.images[i].points2D
                if len(pts) != len(kp(i)[0]):
                    raise ValueError(f"the reconstruction's image {i} has {len(pts)} "
                                     f"keypoints, the database's {len(kp(i)[0])}")
                point3d[i] = np.array([p.point3D_id if p.has_point3D() else -1
                                       for p in pts], np.int64)
        return point3d[i]

    cam_k = {iid: index[im.camera_id] for iid, im in images.items()}
    frames, offsets, pairs, pair_offsets, pair_frame, rows = [], [0], [], [0], [], []
    truth, true_poses = [], []
    n = 0
    for p, key in enumerate(sorted(groups)):
        for a, b, M in sorted(groups[key], key=lambda g: g[:2]):
            for i, col in ((a, 0), (b, 1)):
                if M[:, col].max() >= len(kp(i)[0]) or M[:, col].min() < 0:
                    raise ValueError(f"matches of images {a} and {b} name keypoint "
                                     f"{M[:, col].max()} of image {i}, which has "
                                     f"{len(kp(i)[0])}")
            rows.append((a, b, M))
            pairs.append((a, b))
            pair_frame.append(p)
            n += len(M)
            pair_offsets.append(n)
            if rec is not None:
                ia, ib = observed(a)[M[:, 0]], observed(b)[M[:, 1]]
                truth.append((ia >= 0) & (ia == ib))
        frames.append(key)
        offsets.append(n)
        if rec is not None:
            true_poses.append(_true_pose(rec, key, groups[key][0][:2], rigs_of_one))

    def stack(fn, width):
        return np.concatenate([fn(a, b, M) for a, b, M in rows]).reshape(-1, width)

    cams = [cameras[cid] for cid in sorted(index, key=index.get)]
    per_px = np.array([c.cam_from_img_threshold(1.0) for c in cams])
    camera1 = np.concatenate([np.full(len(M), cam_k[a]) for a, _, M in rows])
    camera2 = np.concatenate([np.full(len(M), cam_k[b]) for _, b, M in rows])
    centers, rotations = zip(*(gj.rig_camera(jnp.asarray(T.rotation.matrix()),
                                             jnp.asarray(T.translation))
                               for T in cams_from_rig))
    return FramePairs(
        database=path,
        cameras=tuple(cams),
        cams_from_rig=tuple(cams_from_rig),
        centers=np.stack([np.asarray(c) for c in centers]),
        rotations=np.stack([np.asarray(r) for r in rotations]),
        rigs_of_one=rigs_of_one,
        frame_ids=np.array(frames, np.int64).reshape(-1, 2),
        offsets=np.array(offsets, np.int64),
        image_ids=np.array(pairs, np.int64).reshape(-1, 2),
        image_pair_offsets=np.array(pair_offsets, np.int64),
        image_pair_frame_pair=np.array(pair_frame, np.int64),
        matches=stack(lambda a, b, M: M, 2),
        points1=stack(lambda a, b, M: kp(a)[0][M[:, 0]], 2),
        points2=stack(lambda a, b, M: kp(b)[0][M[:, 1]], 2),
        camera1=camera1,
        camera2=camera2,
        bearings1=stack(lambda a, b, M: kp(a)[1][M[:, 0]], 3),
        bearings2=stack(lambda a, b, M: kp(b)[1][M[:, 1]], 3),
        thresholds=(per_px[camera1] + per_px[camera2]) / 2,
        true_inliers=None if rec is None else np.concatenate(truth),
        true_poses=None if rec is None else np.stack(true_poses),
    )


def _true_pose(rec, frames, images, rigs_of_one):
    """``rig2_from_rig1`` (3, 4) of a frame pair in the reconstruction, NaN where a
    frame is not in it or has no pose."""
    try:
        if rigs_of_one:
            P1, P2 = (rec.images[i].cam_from_world() for i in images)
        else:
            P1, P2 = (rec.frames[f].rig_from_world for f in frames)
        T = P2 * P1.inverse()
    except (KeyError, IndexError, ValueError, RuntimeError):
        return np.full((3, 4), np.nan)
    return np.asarray(T.matrix())

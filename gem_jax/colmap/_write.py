"""Two-view geometries from rig poses, and writing them into a COLMAP database in one
transaction (all of them or none)."""

import os
import sqlite3
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pycolmap

import gem_jax as gj

from .._costs import behind
from ._database import FramePairs
from ._verify import RigPose

# The cheirality test's smallest crossing angle, in thresholds (the robust estimator's).
_PARALLAX = 4.0
_BLOCK = 1 << 16  # rows per call of the error function (one compiled shape)

# Why an image pair is not verified (the summary counts them).
VERIFIED, NO_POSE, SCALE, NO_BASELINE, TOO_FEW = range(5)


@jax.jit
def _row_errors(R, t, l1, l2, o1, o2, thr):
    """Per row: the absolute geometric (Sampson bearing) error at its own pose, and
    whether its rays meet behind a camera at a crossing angle above ``_PARALLAX``
    thresholds."""

    def one(R, t, l1, l2, o1, o2, thr):
        l1, l2, o1, o2 = (x[None] for x in (l1, l2, o1, o2))
        p1, p2 = gj.pivots(l1, l2, (o1, o2))
        r = gj.geometric_residuals(R, t, l1, l2, p1, p2)
        back = behind(R, t, l1[:, :3], l2[:, :3], p1, p2, _PARALLAX * thr)
        return jnp.abs(r[0]), back[0]

    return jax.vmap(one)(R, t, l1, l2, o1, o2, thr)


# One compiled program, not each operation compiled on first use; the same values.
_essential_matrices = jax.jit(jax.vmap(gj.essential_matrix))


def _inliers(rays, R, t, thr):
    """(n,) bool: rays ``(lines1, lines2, origins1, origins2, weights)`` of n rows
    within their threshold ``thr`` (radians) at their pose ``R``, ``t`` (per row), not
    behind a camera, of weight > 0."""
    l1, l2, o1, o2, w = rays
    out = np.zeros(len(thr), bool)
    for s in range(0, len(thr), _BLOCK):
        rows = slice(s, min(s + _BLOCK, len(thr)))
        n = rows.stop - rows.start
        args = [np.concatenate([x[rows], np.repeat(x[rows][-1:], _BLOCK - n, 0)])
                for x in (R, t, l1, l2, o1, o2, thr)]
        r, back = _row_errors(*(jnp.asarray(a) for a in args))
        r, back = np.asarray(r)[:n], np.asarray(back)[:n]
        out[rows] = np.isfinite(r) & (r < thr[rows]) & ~back & (w[rows] > 0)
    return out


def _pose(pose):
    """``(Rigid3d, scale observable)`` of a pose given as a RigPose or a Rigid3d."""
    if isinstance(pose, RigPose):
        return pose.rig2_from_rig1, pose.scale_observable
    return pose, True


def geometries_and_reasons(fp: FramePairs, poses, threshold_px, min_num_inliers):
    """The two-view geometry of each image pair and why it is not verified (one of
    ``VERIFIED, NO_POSE, …`` per image pair), and the inlier mask of the rows."""
    P, M = len(fp.frame_ids), len(fp.matches)
    Rp, tp = np.tile(np.eye(3), (P, 1, 1)), np.zeros((P, 3))
    scale = np.ones(P, bool)
    posed = fp.same_frame.copy()
    for p, pose in poses.items():
        T, scale[p] = _pose(pose)
        if T is not None and not fp.same_frame[p]:
            Rp[p], tp[p], posed[p] = T.rotation.matrix(), T.translation, True
    row_p = np.repeat(np.arange(P), fp.num_matches)
    inl = np.zeros(M, bool)
    rows = posed[row_p]
    if rows.any():
        inl[rows] = _inliers([x[rows] for x in fp.flat_rays()], Rp[row_p][rows],
                             tp[row_p][rows], (fp.thresholds * threshold_px)[rows])
    cams_from_rig, centers = fp.cams_from_rig, np.linalg.norm(fp.centers, axis=1)
    reach = max(float(centers.max(initial=0.0)), float(np.abs(tp).max(initial=0.0)), 1e-300)
    why, poses_c = np.full(len(fp.image_ids), VERIFIED), {}
    for q in range(len(fp.image_ids)):
        p = fp.image_pair_frame_pair[q]
        s, e = fp.image_pair_offsets[q], fp.image_pair_offsets[q + 1]
        k1, k2 = fp.camera1[s], fp.camera2[s]
        if not posed[p]:
            why[q] = NO_POSE
        elif not scale[p] and not (k1 == k2 or centers[k1] == centers[k2] == 0):
            why[q] = SCALE
        else:
            T = pycolmap.Rigid3d(pycolmap.Rotation3d(Rp[p]), tp[p])
            poses_c[q] = cams_from_rig[k2] * T * cams_from_rig[k1].inverse()
            baseline = np.linalg.norm(poses_c[q].translation)
            if baseline <= 1e-9 * reach:
                why[q] = NO_BASELINE
            elif inl[s:e].sum() < min_num_inliers:
                why[q] = TOO_FEW
        if why[q] != VERIFIED:
            inl[s:e] = False
    verified = np.flatnonzero(why == VERIFIED)
    E = np.zeros((0, 3, 3))
    if len(verified):
        Rc = np.stack([poses_c[q].rotation.matrix() for q in verified])
        tc = np.stack([poses_c[q].translation for q in verified])
        E = np.asarray(_essential_matrices(
            jnp.asarray(Rc), jnp.asarray(tc / np.linalg.norm(tc, axis=1, keepdims=True))))
    geometries = {}
    for q, (a, b) in enumerate(fp.image_ids):
        g = pycolmap.TwoViewGeometry()
        g.config = pycolmap.TwoViewGeometryConfiguration.DEGENERATE
        geometries[(int(a), int(b))] = g
    for i, q in enumerate(verified):
        g = geometries[tuple(int(x) for x in fp.image_ids[q])]
        s, e = fp.image_pair_offsets[q], fp.image_pair_offsets[q + 1]
        g.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        g.cam2_from_cam1 = poses_c[q]
        g.E = E[i]
        g.inlier_matches = fp.matches[s:e][inl[s:e]].astype(np.uint32)
    return geometries, why, inl


def two_view_geometries(
    frame_pairs: FramePairs,
    poses,
    *,
    threshold_px: float = 2.0,
    min_num_inliers: int = 15,
) -> dict:
    """The two-view geometry of every image pair implied by its frame pair's rig pose,
    in COLMAP's conventions.

    For an image pair of cameras ``k1`` (first frame) and ``k2`` (second frame):
    ``cam2_from_cam1 = sensor_from_rig(k2) · rig2_from_rig1 · sensor_from_rig(k1)⁻¹``
    (the identity rig pose for two images of one frame: the rig's calibration), and
    ``E = [t̂]× R`` of it with ``t̂`` its unit translation. Its inliers are the matches
    whose geometric (Sampson bearing) error under that pose is below `threshold_px`
    times the mean of the two cameras' radians per pixel and whose rays do not meet
    behind a camera (at a crossing angle above four thresholds, as the robust
    estimator's test). A pair with at least `min_num_inliers` inliers is
    ``CALIBRATED`` with ``cam2_from_cam1`` (in the rigs' length unit), ``E`` and its
    inlier matches; any other is ``DEGENERATE`` with none, as COLMAP writes a pair that
    fails: its frame pair has no pose, its cameras' centres coincide (no baseline, no
    epipolar geometry), or the pose leaves the scale open (`scale_observable` False)
    and the pair is not of one camera (its ``cam2_from_cam1`` depends on the scale).

    **Arguments:**

    - `frame_pairs`: a [`gem_jax.colmap.FramePairs`][].
    - `poses`: a mapping from frame pair index ``p`` (of distinct frames) to its pose,
      a [`gem_jax.colmap.RigPose`][] or a ``pycolmap.Rigid3d`` ``rig2_from_rig1``
      (metric); frame pairs it lacks are not verified.
    - `threshold_px`: positive float, the largest error of an inlier, in pixels.
    - `min_num_inliers`: int, the fewest inliers of a verified image pair (COLMAP's
      ``min_num_inliers``, per image pair).

    **Returns:**

    A dict ``{(image_id1, image_id2): pycolmap.TwoViewGeometry}`` over every image pair
    of `frame_pairs`, oriented as its `image_ids`.
    """
    return geometries_and_reasons(frame_pairs, poses, threshold_px, min_num_inliers)[0]


def check_writable(database, timeout: float = 2.0) -> None:
    """Raise ``RuntimeError`` naming `database` where it cannot be written now: a
    read-only file or folder, or locked by another process (COLMAP's GUI, a running
    matcher) for longer than `timeout` seconds."""
    path = os.fspath(database)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.access(path, os.W_OK) or not os.access(folder, os.W_OK):
        raise RuntimeError(f"the database {path!r} is read-only (it and its folder must "
                           "be writable); nothing was written")
    con = sqlite3.connect(path, timeout=timeout, isolation_level=None)
    try:
        con.execute("BEGIN IMMEDIATE")
        con.execute("ROLLBACK")
    except sqlite3.OperationalError as e:
        raise RuntimeError(f"the database {path!r} cannot be written ({e}): is another "
                           "program using it? Nothing was written") from None
    finally:
        con.close()


def write_two_view_geometries(database, geometries, *, timeout: float = 10.0) -> int:
    """Replace all two-view geometries of a COLMAP database with `geometries`, in one
    transaction: the database holds either its old geometries or all the new ones,
    whatever happens (an error, a kill, a full disk).

    The geometries are first written by pycolmap into a temporary database, then copied
    into `database`'s ``two_view_geometries`` table by SQLite in one transaction that
    first deletes the old rows.

    **Arguments:**

    - `database`: path of the COLMAP database.
    - `geometries`: a dict ``{(image_id1, image_id2): pycolmap.TwoViewGeometry}``, as
      [`gem_jax.colmap.two_view_geometries`][] returns it.
    - `timeout`: seconds to wait for another program's lock on the database.

    **Returns:**

    The number of two-view geometries written.

    Raises ``RuntimeError`` naming the database where it is read-only, locked, or its
    table did not take the rows (nothing is written then).
    """
    path = os.fspath(database)
    check_writable(path, timeout)
    with tempfile.TemporaryDirectory(prefix="gem_jax_colmap_") as tmp:
        staged = os.path.join(tmp, "two_view_geometries.db")
        db = pycolmap.Database.open(staged)
        try:
            with pycolmap.DatabaseTransaction(db):
                for (a, b), g in geometries.items():
                    db.write_two_view_geometry(a, b, g)
        finally:
            db.close()
        con = sqlite3.connect(path, timeout=timeout, isolation_level=None)
        try:
            con.execute("ATTACH DATABASE ? AS staged", (staged,))
            cols = [r[1] for r in con.execute("PRAGMA main.table_info(two_view_geometries)")]
            have = {r[1] for r in con.execute("PRAGMA staged.table_info(two_view_geometries)")}
            cols = [c for c in cols if c in have]
            if not {"pair_id", "rows", "cols", "data", "config"} <= set(cols):
                raise RuntimeError(f"the database {path!r} has no two_view_geometries "
                                   "table of COLMAP's; nothing was written")
            names = ", ".join(f'"{c}"' for c in cols)
            try:
                con.execute("BEGIN IMMEDIATE")
                con.execute("DELETE FROM main.two_view_geometries")
                con.execute(f"INSERT INTO main.two_view_geometries ({names}) "
                            f"SELECT {names} FROM staged.two_view_geometries")
                n = con.execute("SELECT count(*) FROM main.two_view_geometries").fetchone()[0]
                if n != len(geometries):
                    raise RuntimeError(f"the database {path!r} took {n} of "
                                       f"{len(geometries)} two-view geometries; nothing "
                                       "was written")
                con.execute("COMMIT")
            except BaseException as e:
                if con.in_transaction:
                    con.execute("ROLLBACK")
                if isinstance(e, sqlite3.Error):
                    raise RuntimeError(f"writing the database {path!r} failed ({e}); "
                                       "nothing was written") from None
                raise
            finally:
                con.execute("DETACH DATABASE staged")
        finally:
            con.close()
    return len(geometries)

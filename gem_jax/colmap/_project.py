"""Verifying a COLMAP project: read, estimate every frame pair, write the two-view
geometries back; the summary of a run and the poses as JSON."""

import collections
import dataclasses
import json
import os
import time

import numpy as np
import pycolmap

from ._database import FramePairs, read_database
from ._verify import estimate_resumable
from ._write import (NO_BASELINE, NO_POSE, SCALE, TOO_FEW, VERIFIED, geometries_and_reasons,
                     check_writable, write_two_view_geometries)

_WHY = {NO_POSE: "frame pair without a pose", SCALE: "scale open, not of one camera",
        NO_BASELINE: "no baseline", TOO_FEW: "too few inliers"}


@dataclasses.dataclass(frozen=True)
class VerificationSummary:
    """What [`gem_jax.colmap.verify_database`][] did; ``str(summary)`` is the report
    that ``python -m gem_jax.colmap`` prints.

    **Attributes:**

    - `database`: the database's path.
    - `written`: bool, whether the two-view geometries were written into it.
    - `threshold_px`: float, the inlier threshold in pixels.
    - `min_num_inliers`: int, the fewest inliers of a verified image pair.
    - `rigs_of_one`: bool, whether the database had no frames and each camera was
      taken as a rig of one.
    - `frame_pairs`: int, pairs of distinct frames with matches.
    - `results`: dict, the estimator's result codes over them, ``{name: count}``.
    - `scale_unobserved`: int, frame pairs whose pose leaves the metric scale open
      (only their image pairs of one camera are verified).
    - `resumed`: int, frame pairs read from an earlier run's checkpoint.
    - `image_pairs`: int, image pairs with matches (those of one frame included).
    - `image_pairs_same_frame`: int, of those, pairs of two images of one frame
      (verified with the rig's calibration).
    - `verified`: int, image pairs written ``CALIBRATED``.
    - `not_verified`: dict, image pairs written ``DEGENERATE``, ``{reason: count}``.
    - `matches`: int, all matches; `inlier_matches`: int, those written as inliers.
    - `not_undistorted`: int, matches with a keypoint its camera could not undistort.
    - `poses`: dict ``{(frame_id1, frame_id2): pycolmap.Rigid3d}``, the estimated
      ``rig2_from_rig1`` of each frame pair with a pose.
    - `seconds`: dict, wall time of the steps (``read``, ``estimate``, ``write``).
    """

    database: str
    written: bool
    threshold_px: float
    min_num_inliers: int
    rigs_of_one: bool
    frame_pairs: int
    results: dict
    scale_unobserved: int
    resumed: int
    image_pairs: int
    image_pairs_same_frame: int
    verified: int
    not_verified: dict
    matches: int
    inlier_matches: int
    not_undistorted: int
    poses: dict
    seconds: dict

    def __str__(self):
        res = ", ".join(f"{n} {k}" for k, n in sorted(self.results.items()))
        why = ", ".join(f"{n} {k}" for k, n in self.not_verified.items() if n) or "none"
        lines = [
            f"{self.database}: threshold {self.threshold_px:g} px, at least "
            f"{self.min_num_inliers} inliers per image pair"
            + (" (no frames: each camera a rig of one)" if self.rigs_of_one else ""),
            f"frame pairs: {self.frame_pairs} ({res or 'none'}"
            + (f"; {self.resumed} from the checkpoint" if self.resumed else "") + ")",
            f"image pairs: {self.verified} of {self.image_pairs} verified "
            f"({self.image_pairs_same_frame} inside a frame, by the rig's calibration); "
            f"not verified: {why}",
            f"matches: {self.inlier_matches} inliers of {self.matches}"
            + (f"; {self.not_undistorted} with a keypoint that could not be undistorted"
               if self.not_undistorted else ""),
        ]
        if self.scale_unobserved:
            lines.append(f"{self.scale_unobserved} frame pairs leave the metric scale "
                         "open: only their image pairs of one camera were written")
        t = ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items())
        lines.append(("two-view geometries written" if self.written else
                      "nothing written (dry run)") + f"; {t}")
        return "\n".join(lines)


def checkpoint_path(database, folder=None) -> str:
    """The checkpoint file of [`gem_jax.colmap.verify_database`][] for `database`:
    ``<database>.gem_jax-checkpoint.jsonl`` beside it, or in `folder`.

    **Arguments:**

    - `database`: path of the COLMAP database.
    - `folder`: a folder for the checkpoint, or None (default) for the database's.

    **Returns:**

    The path, a str.
    """
    path = os.path.abspath(os.fspath(database))
    name = os.path.basename(path) + ".gem_jax-checkpoint.jsonl"
    return os.path.join(os.path.dirname(path) if folder is None else os.fspath(folder), name)


def verify_database(
    database,
    *,
    threshold_px: float = 2.0,
    min_num_inliers: int = 15,
    poses=None,
    write: bool = True,
    checkpoint_dir=None,
    resume: bool = True,
    batch_size: int | None = None,
    pairs_per_call: int | None = None,
    key: int = 0,
    progress: bool = True,
    options: dict | None = None,
) -> VerificationSummary:
    """Rig-aware geometric verification of a COLMAP project, written back into its
    database for COLMAP's mappers.

    Reads the database ([`gem_jax.colmap.read_database`][]), estimates the relative rig
    pose of every pair of frames from all its image pairs' matches at once
    ([`gem_jax.colmap.estimate_frame_pairs`][], batched, with a progress bar and a
    checkpoint file that a killed run resumes from), and replaces the database's
    two-view geometries with those the poses imply
    ([`gem_jax.colmap.two_view_geometries`][]: ``CALIBRATED`` with the inlier matches,
    ``cam2_from_cam1`` and ``E`` of each image pair, image pairs inside one frame by the
    rig's calibration, ``DEGENERATE`` where an image pair fails), all in one
    transaction ([`gem_jax.colmap.write_two_view_geometries`][]). The checkpoint is
    removed once the run has finished. It verifies in place: keep a copy of the
    database.

    **Arguments:**

    - `database`: path of the COLMAP database (``database.db``).
    - `threshold_px`: positive float, the largest error of an inlier, in pixels (the
      Sampson error, as COLMAP's ``max_error``).
    - `min_num_inliers`: int ≥ 0, the fewest inliers of a verified image pair
      (COLMAP's ``min_num_inliers``; default 15, COLMAP's).
    - `poses`: a path to write the frame pairs' poses and inliers to as JSON
      ([`gem_jax.colmap.write_poses`][]), or None.
    - `write`: bool, write the two-view geometries into the database (default True;
      False: a dry run that only reports and writes `poses`).
    - `checkpoint_dir`: folder of the checkpoint file (default: the database's;
      [`gem_jax.colmap.checkpoint_path`][]).
    - `resume`: bool, keep the frame pairs an interrupted run on the same matches and
      arguments left in the checkpoint (default True).
    - `batch_size`, `pairs_per_call`, `key`, `progress`, `options`: as
      [`gem_jax.colmap.estimate_frame_pairs`][].

    **Returns:**

    A [`gem_jax.colmap.VerificationSummary`][]; its `poses` hold the estimated
    ``rig2_from_rig1`` of each frame pair as a ``pycolmap.Rigid3d``.

    Raises ``ValueError`` for a bad `threshold_px` or `min_num_inliers` and as
    [`gem_jax.colmap.read_database`][] does; ``RuntimeError`` naming the database where
    it is read-only or locked by another program (checked before estimating) or its
    write fails. The database is never left half-written.
    """
    if not (isinstance(min_num_inliers, (int, np.integer)) and min_num_inliers >= 0):
        raise ValueError(f"`min_num_inliers` must be an int ≥ 0, got {min_num_inliers!r}")
    if not (isinstance(threshold_px, (int, float)) and np.isfinite(threshold_px)
            and threshold_px > 0):
        raise ValueError(f"`threshold_px` must be a positive number, got {threshold_px!r}")
    seconds = {}
    t0 = time.perf_counter()
    if write:
        check_writable(database)
    fp = read_database(database)
    seconds["read"] = time.perf_counter() - t0
    ckpt = checkpoint_path(database, checkpoint_dir)
    t0 = time.perf_counter()
    est, resumed = estimate_resumable(fp, threshold_px=threshold_px, key=key,
                             batch_size=batch_size, pairs_per_call=pairs_per_call,
                             checkpoint=ckpt, resume=resume, progress=progress,
                             options=options)
    seconds["estimate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    geometries, why, inl = geometries_and_reasons(fp, est, threshold_px, min_num_inliers)
    if write:
        write_two_view_geometries(database, geometries)
    if poses is not None:
        write_poses(poses, fp, est, geometries)
    seconds["write"] = time.perf_counter() - t0
    if os.path.exists(ckpt):
        os.remove(ckpt)
    counts = collections.Counter(why.tolist())
    ok1 = np.all(np.isfinite(fp.bearings1), 1) & np.all(np.isfinite(fp.bearings2), 1)
    return VerificationSummary(
        database=os.fspath(database), written=write, threshold_px=float(threshold_px),
        min_num_inliers=int(min_num_inliers), rigs_of_one=fp.rigs_of_one,
        frame_pairs=len(est),
        results=dict(collections.Counter(r.result for r in est.values())),
        scale_unobserved=sum(r.result == "successful" and not r.scale_observable
                             for r in est.values()),
        resumed=resumed, image_pairs=len(fp.image_ids),
        image_pairs_same_frame=int(fp.same_frame[fp.image_pair_frame_pair].sum()),
        verified=counts[VERIFIED], not_verified={v: counts[k] for k, v in _WHY.items()},
        matches=len(fp.matches), inlier_matches=int(inl.sum()),
        not_undistorted=int((~ok1).sum()),
        poses={(r.frame_id1, r.frame_id2): r.rig2_from_rig1 for r in est.values()
               if r.rig2_from_rig1 is not None},
        seconds=seconds)


def write_poses(path, frame_pairs: FramePairs, poses, geometries) -> None:
    """Write the frame pairs' rig poses and inlier matches as JSON, atomically (a
    temporary file renamed over `path`).

    A list with one entry per frame pair of distinct frames: ``frame_id1``,
    ``frame_id2``, ``result``, ``scale_observable``, ``rig2_from_rig1`` (COLMAP's
    ``Rigid3d``: ``rotation_xyzw`` and ``translation``, or null), ``num_inliers`` (the
    inliers written, over its image pairs) and ``inlier_matches``: per image pair
    ``image_id1``, ``image_id2``, ``config`` (the written configuration's name) and
    ``rows``, the inliers' rows of ``Database.read_matches(image_id1, image_id2)``.

    **Arguments:**

    - `path`: the JSON file to write.
    - `frame_pairs`: the [`gem_jax.colmap.FramePairs`][] the poses were estimated on.
    - `poses`: ``{p: RigPose}``, as [`gem_jax.colmap.estimate_frame_pairs`][] returns.
    - `geometries`: ``{(image_id1, image_id2): pycolmap.TwoViewGeometry}``, as
      [`gem_jax.colmap.two_view_geometries`][] returns.

    **Returns:**

    None.
    """
    fp = frame_pairs
    by_frame_pair = collections.defaultdict(list)
    for q, p in enumerate(fp.image_pair_frame_pair):
        by_frame_pair[int(p)].append(q)
    out = []
    for p, r in poses.items():
        pairs, total = [], 0
        for q in by_frame_pair[p]:
            a, b = (int(x) for x in fp.image_ids[q])
            g = geometries[(a, b)]
            rows = _rows(fp.matches[fp.image_pair_offsets[q]: fp.image_pair_offsets[q + 1]],
                         g.inlier_matches)
            total += len(rows)
            pairs.append(dict(image_id1=a, image_id2=b, config=_config_name(g), rows=rows))
        T = r.rig2_from_rig1
        out.append(dict(
            frame_id1=r.frame_id1, frame_id2=r.frame_id2, result=r.result,
            scale_observable=r.scale_observable, num_inliers=total,
            rig2_from_rig1=None if T is None else dict(
                rotation_xyzw=[float(x) for x in T.rotation.quat],
                translation=[float(x) for x in T.translation]),
            inlier_matches=pairs))
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(out, fh, indent=1)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _rows(matches, inliers):
    """Rows of `matches` (n, 2) that are among `inliers` (k, 2), as a list of ints."""
    if len(inliers) == 0:
        return []
    key = lambda m: np.asarray(m, np.int64) @ np.array([1 << 32, 1], np.int64)
    return np.flatnonzero(np.isin(key(matches), key(inliers))).tolist()


def _config_name(geometry):
    return pycolmap.TwoViewGeometryConfiguration(int(geometry.config)).name

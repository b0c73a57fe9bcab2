"""Estimating the relative rig pose of every frame pair: batched calls of the robust
estimator over frame pairs of similar sizes, a progress bar, and a checkpoint file
that a killed run resumes from."""

import dataclasses
import functools
import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pycolmap
from tqdm.auto import tqdm

import gem_jax as gj

from ._database import FramePairs

_SMALLEST_BUCKET = 64
_PAIRS_PER_DEVICE = 16  # frame pairs per device and batched call, by default
_FORMAT = 1  # of the checkpoint file


@dataclasses.dataclass(frozen=True)
class RigPose:
    """The estimated relative pose of one frame pair, as
    [`gem_jax.colmap.estimate_frame_pairs`][] returns it.

    **Attributes:**

    - `frame_id1`, `frame_id2`: int, the two frames.
    - `rig2_from_rig1`: ``pycolmap.Rigid3d``, the rig pose of the second frame from
      the first's (gem_jax's ``(R, t)``, ``X2 = R X1 + t``; ``t`` in the rigs' length
      unit, a unit direction where `scale_observable` is False), or None where no pose
      was found.
    - `result`: str, the estimator's result code ([`gem_jax.RESULTS`][]:
      ``"successful"``, ``"too_few_inliers"``, ...).
    - `scale_observable`: bool, whether the inliers fix the metric scale of ``t``.
    - `num_inliers`: int, the estimator's inliers among the frame pair's matches.
    """

    frame_id1: int
    frame_id2: int
    rig2_from_rig1: pycolmap.Rigid3d | None
    result: str
    scale_observable: bool
    num_inliers: int

    def _record(self, p):
        T = self.rig2_from_rig1
        return dict(p=int(p), frames=[self.frame_id1, self.frame_id2], result=self.result,
                    scale_observable=self.scale_observable, num_inliers=self.num_inliers,
                    matrix=None if T is None else np.asarray(T.matrix()).ravel().tolist())

    @classmethod
    def _from_record(cls, r):
        T = None if r["matrix"] is None else _rigid(np.reshape(r["matrix"], (3, 4)))
        return cls(*r["frames"], T, r["result"], r["scale_observable"], r["num_inliers"])


def _rigid(matrix):
    return pycolmap.Rigid3d(pycolmap.Rotation3d(matrix[:, :3]), matrix[:, 3])


def _bucket(n):
    """The rows a frame pair of ``n`` matches is padded to: a power of two (few shapes,
    each compiled once, at most twice the work)."""
    return max(_SMALLEST_BUCKET, 1 << int(np.ceil(np.log2(max(n, 1)))))


@functools.lru_cache(maxsize=None)
def _estimator(batch_size, options):
    """The batched robust estimator, one per `batch_size` and set of options (each
    keeps its compiled programs); the threshold and key are per problem, so that
    neither recompiles."""
    kw = dict(options)
    return gj.batched(lambda l1, l2, o1, o2, w, thr, key: gj.estimate_relative_pose_robust(
        l1, l2, w, threshold=thr, origins1=o1, origins2=o2, key=key, throw=False, **kw),
        batch_size=batch_size)


@jax.jit
def _keys(seed, frame_pairs):
    """The sampler's key of each frame pair: ``fold_in(key(seed), p)``."""
    return jax.vmap(lambda p: jax.random.fold_in(jax.random.key(seed), p))(frame_pairs)


def _fingerprint(frame_pairs, threshold_px, key, options):
    """What a checkpoint's estimates depend on: the matches, cameras, rigs and the
    estimator's arguments."""
    h = hashlib.sha256(json.dumps([_FORMAT, float(threshold_px), int(key),
                                   sorted(options.items())], default=str).encode())
    for x in (frame_pairs.frame_ids, frame_pairs.offsets, frame_pairs.bearings1,
              frame_pairs.bearings2, frame_pairs.camera1, frame_pairs.camera2,
              frame_pairs.thresholds, frame_pairs.centers, frame_pairs.rotations):
        h.update(np.ascontiguousarray(x).tobytes())
    return h.hexdigest()


class _Checkpoint:
    """Finished frame pairs, one JSON line each after a header line with the run's
    fingerprint, appended and flushed to disk after every batched call. A line cut off
    by a kill is ignored; a file of another run is started afresh."""

    def __init__(self, path, fingerprint, resume):
        self.path, self.done = path, {}
        if path is None:
            return
        header = json.dumps(dict(gem_jax_colmap_checkpoint=_FORMAT, key=fingerprint))
        if resume and os.path.exists(path):
            with open(path) as fh:
                lines = fh.read().split("\n")
            if lines and lines[0] == header:
                for line in lines[1:]:
                    try:
                        r = json.loads(line)
                    except ValueError:
                        continue
                    self.done[r["p"]] = RigPose._from_record(r)
        if not self.done:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            with open(path, "w") as fh:
                fh.write(header + "\n")
                fh.flush()
                os.fsync(fh.fileno())

    def save(self, poses):
        if self.path is None:
            return
        with open(self.path, "a") as fh:
            fh.write("".join(json.dumps(r._record(p)) + "\n" for p, r in poses.items()))
            fh.flush()
            os.fsync(fh.fileno())



def estimate_frame_pairs(
    frame_pairs: FramePairs,
    *,
    threshold_px: float = 2.0,
    key: int = 0,
    batch_size: int | None = None,
    pairs_per_call: int | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = True,
    progress: bool = True,
    options: dict | None = None,
) -> dict:
    """The relative rig pose of every pair of distinct frames, from all its image pairs'
    matches at once: [`gem_jax.estimate_relative_pose_robust`][] in batched calls.

    Frame pairs are padded with weight 0 to a power of two of rows (one compiled program
    per size) and solved `pairs_per_call` at a time by [`gem_jax.batched`][] (over this
    process's devices, in one process: on a CPU, expose its cores as devices before JAX
    starts, as ``python -m gem_jax.colmap`` does). A frame pair's threshold in radians
    is `threshold_px` times the mean over its matches of their cameras' radians per
    pixel (the mean ``1/f``), and its key is ``fold_in(key, p)``: a frame pair's estimate does
    not depend on the others, on the batching or on resuming. With a `checkpoint` file,
    each batched call's frame pairs are appended to it as they finish, and a run that
    finds the file of a run on the same matches and arguments (`resume`) keeps them.

    **Arguments:**

    - `frame_pairs`: a [`gem_jax.colmap.FramePairs`][].
    - `threshold_px`: positive float, the largest error of an inlier, in pixels.
    - `key`: int, the seed of the sampler's keys.
    - `batch_size`: int or None, [`gem_jax.batched`][]'s chunk (default: its choice).
    - `pairs_per_call`: int or None, frame pairs per batched call (default 16 per
      device); a smaller number writes the checkpoint more often.
    - `checkpoint`: path of the checkpoint file, or None for none.
    - `resume`: bool, keep the frame pairs that `checkpoint` holds from an earlier run
      with the same matches and arguments (default True); False starts afresh.
    - `progress`: bool, show a progress bar (tqdm) over the frame pairs.
    - `options`: dict of further keyword arguments of
      [`gem_jax.estimate_relative_pose_robust`][] (``confidence``, ``max_samples``,
      ...), or None.

    **Returns:**

    A dict ``{p: RigPose}`` over the frame pairs ``p`` of distinct frames (indices into
    `frame_pairs`), each a [`gem_jax.colmap.RigPose`][].

    Raises ``ValueError`` where `threshold_px` is not a positive finite number or
    `pairs_per_call` not a positive int.
    """
    return estimate_resumable(frame_pairs, threshold_px=threshold_px, key=key,
                              batch_size=batch_size, pairs_per_call=pairs_per_call,
                              checkpoint=checkpoint, resume=resume, progress=progress,
                              options=options)[0]


def estimate_resumable(frame_pairs, *, threshold_px, key, batch_size, pairs_per_call,
                       checkpoint, resume, progress, options):
    """:func:`estimate_frame_pairs`, and how many frame pairs the checkpoint gave."""
    if not (isinstance(threshold_px, (int, float)) and np.isfinite(threshold_px)
            and threshold_px > 0):
        raise ValueError(f"`threshold_px` must be a positive number, got {threshold_px!r}")
    if pairs_per_call is not None and not (isinstance(pairs_per_call, int)
                                           and pairs_per_call >= 1):
        raise ValueError(f"`pairs_per_call` must be a positive int, got {pairs_per_call!r}")
    options = dict(options or {})
    fp = frame_pairs
    ckpt = _Checkpoint(None if checkpoint is None else os.fspath(checkpoint),
                       _fingerprint(fp, threshold_px, key, options), resume)
    todo = [p for p in np.flatnonzero(~fp.same_frame) if p not in ckpt.done]
    poses = {int(p): ckpt.done[p] for p in np.flatnonzero(~fp.same_frame)
             if p in ckpt.done}
    devices = len(jax.local_devices())
    per_call = pairs_per_call or _PAIRS_PER_DEVICE * devices
    # One call size for all the frame pairs, rounded up to the devices (so that a resumed
    # run calls the programs compiled for the first), at most `per_call`.
    per_call = min(per_call, -(-int((~fp.same_frame).sum()) // devices) * devices)
    estimator = _estimator(batch_size, tuple(sorted(options.items())))
    thr = threshold_px * _mean_per_frame_pair(fp, fp.thresholds)
    by_size = {}
    for p in todo:
        by_size.setdefault(_bucket(fp.num_matches[p]), []).append(int(p))
    bar = tqdm(total=len(todo) + len(poses), initial=len(poses), disable=not progress,
               unit="frame pair", desc="gem_jax.colmap")
    try:
        for size in sorted(by_size):
            group = by_size[size]
            for i in range(0, len(group), per_call):
                chunk = group[i: i + per_call]
                idx = np.array(chunk + [-1] * (per_call - len(chunk)))
                rays = fp.rays(idx, size)
                t = jnp.asarray(np.where(idx >= 0, thr[np.maximum(idx, 0)], 1.0))
                est = estimator(rays.lines1, rays.lines2, rays.origins1, rays.origins2,
                                rays.weights, t, _keys(key, jnp.asarray(np.maximum(idx, 0))))
                new = _poses(fp, chunk, est)
                ckpt.save(new)
                poses.update(new)
                bar.update(len(chunk))
    finally:
        bar.close()
    return dict(sorted(poses.items())), len(ckpt.done)


def _mean_per_frame_pair(fp, x):
    """(P,) the mean of `x` (M,) over each frame pair's rows whose rays are finite and
    `x` too (1 where there are none: such a pair has weight 0 everywhere)."""
    ok = np.all(np.isfinite(fp.bearings1), 1) & np.all(np.isfinite(fp.bearings2), 1)
    ok &= np.isfinite(x)
    total = np.add.reduceat(np.where(ok, x, 0.0), fp.offsets[:-1])
    count = np.add.reduceat(ok.astype(np.int64), fp.offsets[:-1])
    return np.where(count > 0, total / np.maximum(count, 1), 1.0)


def _poses(fp, chunk, est):
    names = gj.result_names(est.result)
    R, t = np.asarray(est.R), np.asarray(est.t)
    scale, n = np.asarray(est.scale_observable), np.asarray(est.num_inliers)
    out = {}
    for i, p in enumerate(chunk):
        ok = names[i] == "successful"
        T = _rigid(np.concatenate([R[i], t[i][:, None]], 1)) if ok else None
        out[p] = RigPose(int(fp.frame_ids[p, 0]), int(fp.frame_ids[p, 1]), T,
                         str(names[i]), bool(scale[i]) if ok else False, int(n[i]))
    return out

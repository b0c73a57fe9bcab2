"""Shared pieces of the experiments: the methods, batched runs sharded over devices,
and the peers, PoseLib and pycolmap (optional), as calls for :mod:`_timing`."""

import functools
import inspect
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

import gem_jax as gj
from gem_jax import sim

from _timing import Host


def use_all_cpu_cores():
    """Expose every CPU core as a JAX host device (``gem_jax.batched`` splits batches
    across devices), unless ``XLA_FLAGS`` already says otherwise, and compile with
    ``gem_jax.COMPILER_OPTIONS`` (as a flag, so that every ``jax.jit`` of the scripts
    gets them). Only effective before JAX starts its backend (importing jax and
    gem_jax does not start it): each script calls it at its top, before anything that
    computes. Reads only the public ``gem_jax.COMPILER_OPTIONS``, so that it works with
    the package of an older commit (``regression.py``)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        flags = f"{flags} --xla_force_host_platform_device_count={n}"
    for name, value in gj.COMPILER_OPTIONS.items():  # {} where jaxlib lacks the options
        if name not in flags:
            value = str(value).lower() if isinstance(value, bool) else value
            flags = f"{flags} --{name}={value}"
    os.environ["XLA_FLAGS"] = flags.strip()


METHODS = ("linear", "constrained", "constrained_algebraic", "refined_algebraic",
           "refined_geometric", "robust")


@functools.lru_cache(maxsize=None)
def batched_method(method, solver="gauss_newton", max_steps=30):
    """``jax.jit(gem_jax.batched(method_fn(...)))`` (its default chunks: 32 problems,
    one at a time for the robust estimator; split across devices), memoized so that
    repeated runs in one process reuse the compiled code. Every method takes
    ``(lines1, lines2, origins1, origins2, threshold)`` per problem."""
    return jax.jit(gj.batched(method_fn(method, solver=solver, max_steps=max_steps)))


def method_fn(method, *, solver="gauss_newton", max_steps=30):
    """A function of one problem's rays ``(lines1, lines2, origins1, origins2,
    threshold)`` returning a PoseEstimate (the threshold, in radians, is used by
    ``"robust"`` only; the refinements pivot each ray about its origin)."""
    if method == "linear":
        return lambda l1, l2, o1, o2, thr: gj.linear_17pt(l1, l2, throw=False)
    if method in ("constrained", "constrained_algebraic"):
        objective = "algebraic" if method == "constrained_algebraic" else "normalized"
        return lambda l1, l2, o1, o2, thr: gj.constrained_17pt(
            l1, l2, objective=objective, throw=False)
    if method in ("refined_algebraic", "refined_geometric"):
        cost = method.split("_")[1]
        return lambda l1, l2, o1, o2, thr: gj.estimate_relative_pose(
            l1, l2, origins1=o1, origins2=o2, cost=cost, solver=solver,
            max_steps=max_steps, throw=False)
    if method == "robust":
        return lambda l1, l2, o1, o2, thr: gj.estimate_relative_pose_robust(
            l1, l2, threshold=thr, origins1=o1, origins2=o2, max_steps=max_steps,
            throw=False)
    raise ValueError(f"unknown method {method!r}")


def add_distributed_arguments(ap):
    """The arguments of ``jax.distributed.initialize``: run one process per host (or per
    GPU), each with its ``--process-id``; process 0 writes the outputs."""
    g = ap.add_argument_group("several processes (jax.distributed)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="process 0's address, the same for every process")
    g.add_argument("--num-processes", type=int, default=1)
    g.add_argument("--process-id", type=int, default=0)


def init_distributed(args):
    """``jax.distributed.initialize`` from the arguments (nothing for one process)."""
    if args.num_processes > 1:
        if not args.coordinator:
            raise ValueError("--num-processes > 1 needs --coordinator HOST:PORT")
        jax.distributed.initialize(args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)


def on_processes(f, *arrays):
    """``f(*arrays)`` on a batch (leading axis) computed in shares by the processes of
    ``jax.distributed`` (round-robin, :func:`gem_jax.process_indices`) and gathered on
    process 0 (:func:`gem_jax.gather_to_process_zero`): the whole result there as NumPy
    arrays, None on the others. With one process, ``f(*arrays)`` itself."""
    if jax.process_count() == 1:
        return f(*arrays)
    n = arrays[0].shape[0]
    idx = gj.process_indices(n)
    share = jax.block_until_ready(f(*(jnp.asarray(x)[idx] for x in arrays)))
    return gj.gather_to_process_zero(share, n)


def agree(flag):
    """Process 0's ``flag`` (bool) on every process, e.g. whether a unit of work is on
    disk from an earlier run (``--resume``): all processes then skip it together."""
    if jax.process_count() == 1:
        return flag
    return gj.broadcast_from_process_zero(b"1" if flag else b"0") == b"1"


def outputs_written():
    """Call on every process once process 0 has written the outputs: the others wait
    for it here (so that no process leaves ``jax.distributed`` early)."""
    if jax.process_count() > 1:
        gj.broadcast_from_process_zero(b"written" if jax.process_index() == 0 else None)


def batch_sharding():
    """A 1-D mesh over this process's devices; the batch axis is split across it."""
    mesh = Mesh(np.array(jax.local_devices()), ("batch",))
    return NamedSharding(mesh, P("batch"))


def shard_keys(seed, level_index, trials):
    """PRNG keys for the trials of one noise level, padded to a multiple of the
    device count and sharded over the batch axis."""
    nd = len(jax.local_devices())
    padded = -(-trials // nd) * nd
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), level_index), padded)
    return jax.device_put(keys, batch_sharding()), padded


def make_problems_fn(problem_kwargs):
    return jax.jit(jax.vmap(lambda k, n: sim.make_problem(k, noise_px=n, **problem_kwargs),
                            in_axes=(0, None)))


def errors_fn():
    def one(R, t, Rg, tg):
        re = sim.rotation_error_deg(R, Rg)
        ta, tr, tang = sim.translation_errors(t, tg)
        return re, ta, tr, tang

    return jax.jit(jax.vmap(one))


# --- the peers (PoseLib, pycolmap) -------------------------------------------------

class PeerCall:
    """A peer's call on one problem, its inputs built beforehand (the matches, cameras
    and start: Python setup, outside any timing): calling it runs the library's call
    alone and returns its output as a :class:`_timing.Host` (what :mod:`_timing`
    times); :meth:`result` reads that output."""

    def __init__(self, call, read):
        self._call, self._read = call, read

    def __call__(self):
        return Host(self._call())

    def result(self, out):
        return self._read(out.value)


def poselib_available():
    try:
        import poselib  # noqa: F401
        return True
    except ImportError:
        return False


def poselib_refine_call(prob_np, R0, t0, max_iterations=100):
    """PoseLib's refine_generalized_relative_pose from (R0, t0) on one problem, as a
    :class:`PeerCall` whose result is ``(R, t)``.

    Conventions: PoseLib's CameraPose maps world to camera, ``x_cam = R X + t``. The
    camera extrinsics are camera-from-rig: ``R_k = Rc_kᵀ``, ``t_k = −Rc_kᵀ c_k``;
    the relative pose maps rig 1 to rig 2 like ours (checked on noise-free data in
    ``tests/test_experiments.py``). Bearings enter as normalized pinhole points
    (focal 1), which requires them in front of the camera.
    """
    import poselib

    centers, rots = prob_np["centers"], prob_np["rotations"]
    exts, cams = [], []
    for c, Rc in zip(centers, rots):
        pose = poselib.CameraPose()
        pose.R = Rc.T
        pose.t = -Rc.T @ c
        exts.append(pose)
        cams.append({"model": "PINHOLE", "width": 2, "height": 2, "params": [1.0, 1.0, 0.0, 0.0]})
    matches = []
    k = len(centers)
    for a in range(k):
        for b in range(k):
            sel = (prob_np["cam1"] == a) & (prob_np["cam2"] == b)
            if not np.any(sel):
                continue
            m = poselib.PairwiseMatches()
            m.cam_id1, m.cam_id2 = a, b
            f1, f2 = prob_np["f1"][sel], prob_np["f2"][sel]
            m.x1 = f1[:, :2] / f1[:, 2:]
            m.x2 = f2[:, :2] / f2[:, 2:]
            matches.append(m)
    init = poselib.CameraPose()
    init.R = np.asarray(R0, np.float64)
    init.t = np.asarray(t0, np.float64)
    opts = {"loss_type": "TRIVIAL", "max_iterations": max_iterations}
    return PeerCall(lambda: poselib.refine_generalized_relative_pose(
        matches, init, exts, cams, exts, cams, opts),
        lambda out: (np.asarray(out[0].R), np.asarray(out[0].t)))


def poselib_refine(prob_np, R0, t0, max_iterations=100):
    """One call of :func:`poselib_refine_call` (untimed): ``(R, t)``."""
    call = poselib_refine_call(prob_np, R0, t0, max_iterations)
    return call.result(call())


def camera_bearings(probs):
    """Per-problem numpy dicts with the camera-frame bearings PoseLib needs."""
    d1 = np.asarray(probs.lines1[..., :3])
    d2 = np.asarray(probs.lines2[..., :3])
    rots = np.asarray(probs.rig.rotations)
    cam1, cam2 = np.asarray(probs.cam1), np.asarray(probs.cam2)
    centers = np.asarray(probs.rig.centers)
    out = []
    for i in range(d1.shape[0]):
        f1 = np.einsum("nji,nj->ni", rots[i][cam1[i]], d1[i])
        f2 = np.einsum("nji,nj->ni", rots[i][cam2[i]], d2[i])
        out.append(dict(centers=centers[i], rotations=rots[i], cam1=cam1[i], cam2=cam2[i],
                        f1=f1, f2=f2))
    return out


def inlier_f1(found, truth):
    """F1 score of an inlier mask against the true inliers."""
    return 2 * np.sum(found & truth) / max(np.sum(found) + np.sum(truth), 1)


def loss_kwargs(loss, loss_scale):
    """The robust estimator's keyword arguments for its final ``loss`` and
    ``loss_scale`` (in thresholds); None leaves its default."""
    kw = {} if loss is None else dict(loss=loss)
    return kw if loss_scale is None else dict(kw, loss_scale=loss_scale)


def loss_name(loss):
    """The row of gem_jax with the robust estimator's final ``loss``: plain "gem_jax" for
    its default."""
    default = inspect.signature(gj.estimate_relative_pose_robust).parameters["loss"].default
    return "gem_jax" if loss in (None, default) else f"gem_jax ({loss})"


def _poselib_rig(x1, x2, cam1, cam2, cams_from_rig):
    """PoseLib's camera extrinsics (``CameraPose`` per camera, ``X_cam = R X_rig + t``)
    and the matches grouped by camera pair (``PairwiseMatches``), with the rows of
    each group."""
    import poselib

    exts = []
    for R, t in cams_from_rig:
        p = poselib.CameraPose()
        p.R, p.t = np.asarray(R, np.float64), np.asarray(t, np.float64)
        exts.append(p)
    groups, index = [], []
    for a, b in sorted(set(zip(np.asarray(cam1).tolist(), np.asarray(cam2).tolist()))):
        sel = np.flatnonzero((cam1 == a) & (cam2 == b))
        m = poselib.PairwiseMatches()
        m.cam_id1, m.cam_id2, m.x1, m.x2 = a, b, x1[sel], x2[sel]
        groups.append(m)
        index.append(sel)
    return exts, groups, index


def poselib_robust_pairs(x1, x2, cam1, cam2, cams_from_rig, cameras, thr_px):
    """PoseLib's ``estimate_generalized_relative_pose`` on pixel matches ``x1``, ``x2``
    (N, 2) of cameras ``cam1``, ``cam2`` (N,) of one rig, grouped by camera pair.
    ``cams_from_rig``: ``(R, t)`` per camera (``X_cam = R X_rig + t``); ``cameras``:
    PoseLib camera dicts. Default options but ``max_epipolar_error = thr_px`` (seed 0:
    every call returns the same). A :class:`PeerCall` whose result is ``(R, t, inlier
    mask (N,))``, or None where PoseLib's sampler would loop forever (fewer than two
    non-empty pairs, or none with 5 matches: verified with PoseLib 2.0.5)."""
    import poselib

    exts, groups, index = _poselib_rig(x1, x2, cam1, cam2, cams_from_rig)
    if len(groups) < 2 or max(len(s) for s in index) < 5:
        return None
    opts = {"max_epipolar_error": thr_px, "seed": 0}

    def read(out):
        pose, info = out
        inl = np.zeros(len(cam1), bool)
        for sel, flags in zip(index, info["inliers"]):
            inl[sel] = np.asarray(flags, bool)
        return np.asarray(pose.R), np.asarray(pose.t), inl

    return PeerCall(lambda: poselib.estimate_generalized_relative_pose(
        groups, exts, cameras, exts, cameras, opts, {}), read)


def poselib_refine_pairs(x1, x2, cam1, cam2, cams_from_rig, cameras, R0, t0):
    """PoseLib's ``refine_generalized_relative_pose`` (least squares, at most 100
    iterations) of pixel matches of one rig (as :func:`poselib_robust_pairs`) from
    ``(R0, t0)``: a :class:`PeerCall` whose result is ``(R, t, None)``."""
    import poselib

    exts, groups, _ = _poselib_rig(x1, x2, cam1, cam2, cams_from_rig)
    init = poselib.CameraPose()
    init.R, init.t = np.asarray(R0, np.float64), np.asarray(t0, np.float64)
    opts = {"loss_type": "TRIVIAL", "max_iterations": 100}
    return PeerCall(lambda: poselib.refine_generalized_relative_pose(
        groups, init, exts, cameras, exts, cameras, opts),
        lambda out: (np.asarray(out[0].R), np.asarray(out[0].t), None))


def pycolmap_robust_pairs(x1, x2, cam1, cam2, cams_from_rig, cameras, options):
    """pycolmap's ``estimate_generalized_relative_pose`` on pixel matches of one rig
    (``cams_from_rig``: ``pycolmap.Rigid3d`` per camera; ``options``: ``RANSACOptions``,
    with a fixed seed: every call returns the same). A :class:`PeerCall` whose result
    is ``(R, t, inlier mask)``, or None where it finds no pose or only a central one
    (``pano2_from_pano1``, unit-length t)."""
    import pycolmap

    cam1, cam2 = [int(c) for c in cam1], [int(c) for c in cam2]

    def read(out):
        if out is None or "rig2_from_rig1" not in out:
            return None
        T = out["rig2_from_rig1"]
        return (np.asarray(T.rotation.matrix()), np.asarray(T.translation),
                np.asarray(out["inlier_mask"], bool))

    return PeerCall(lambda: pycolmap.estimate_generalized_relative_pose(
        x1, x2, cam1, cam2, cams_from_rig, cameras, options), read)

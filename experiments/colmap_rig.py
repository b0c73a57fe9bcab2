"""The real-data example: COLMAP's own synthetic multi-camera rig, all matches between
every pair of frames (same-camera and cross-camera, with wrong matches), rays through
each camera's ``cam_from_img`` (SIMPLE_RADIAL, with distortion), gem_jax's robust
estimate against pycolmap's and PoseLib's generalized relative pose on the same pairs.

    python experiments/colmap_rig.py                    # writes results/colmap_rig/
    python experiments/colmap_rig.py --frames 6 --inlier-ratio 0.5

Conventions: COLMAP's ``Rigid3d`` ``cam_from_rig`` (X_cam = R X_rig + t) gives each
camera's centre and camera-to-rig rotation with :func:`gem_jax.rig_camera`;
``rig2_from_rig1 = rig_from_world(frame 2) · rig_from_world(frame 1)⁻¹`` is gem_jax's
``(R, t)`` (X2 = R X1 + t) and what both peers return. True inliers: matches whose two
keypoints observe the same 3D point. Frame pairs have different numbers of matches:
they are padded to one shape with weight 0 and solved in one batched call. The project
(the synthetic one is written to ``--out/database.db``) is read, and its rays built, by
``gem_jax.colmap``; ``poses.json`` is ``gem_jax.colmap.write_poses``'s.
"""

import argparse
import collections
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _common import use_all_cpu_cores  # noqa: E402

use_all_cpu_cores()  # before JAX starts its backend

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

jax.config.update("jax_enable_x64", True)

import gem_jax as gj  # noqa: E402
import gem_jax.colmap as gcm  # noqa: E402
from gem_jax import sim  # noqa: E402

import _timing as T  # noqa: E402
from _checkpoint import Checkpoint, add_resume_argument, run_key  # noqa: E402
from _common import (  # noqa: E402
    add_distributed_arguments, init_distributed, inlier_f1, loss_kwargs, loss_name,
    on_processes, outputs_written, poselib_refine_pairs, poselib_robust_pairs,
    pycolmap_robust_pairs,
)
from _report import (  # noqa: E402
    parse, add_out_argument, add_page_argument, atomic_write, write_page,
)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--database", default=None, metavar="PATH",
                    help="a COLMAP database (rigs, frames, cameras, matches) to read instead "
                         "of the synthetic one; every frame pair with matches is estimated "
                         "and the poses are written to --out/poses.json")
    ap.add_argument("--reconstruction", default=None, metavar="DIR",
                    help="with --database: a COLMAP sparse model of the same images whose "
                         "frame poses and 3D points are the truth to compare with")
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--frames", type=int, default=15,
                    help="frames of the rig (all pairs used: 105 for 15 frames)")
    ap.add_argument("--points-3d", type=int, default=200, help="3D points of the scene")
    ap.add_argument("--inlier-ratio", type=float, default=0.7, help="COLMAP's inlier_match_ratio")
    ap.add_argument("--noise-px", type=float, default=0.5, help="keypoint noise (std, px)")
    ap.add_argument("--rig-translation-stddev", type=float, default=0.05,
                    help="COLMAP's sensor_from_rig_translation_stddev (rig units)")
    ap.add_argument("--rig-rotation-stddev-deg", type=float, default=5.0,
                    help="COLMAP's sensor_from_rig_rotation_stddev (degrees)")
    ap.add_argument("--threshold-px", type=float, default=2.0)
    ap.add_argument("--losses", nargs="+", default=[None], metavar="LOSS",
                    help="the robust estimator's final loss(es) (squared, huber, cauchy, tls; "
                         "default: its default); one gem_jax row each")
    ap.add_argument("--loss-scale", type=float, default=None,
                    help="their scale in thresholds (default: the estimator's)")
    ap.add_argument("--colmap-max-trials", type=int, default=200,
                    help="pycolmap's RANSAC trials (its default of at least 1000 6-point "
                         "trials takes tens of seconds per pair here; 0: pycolmap not run)")
    ap.add_argument("--poselib", action=argparse.BooleanOptionalAction, default=True,
                    help="run PoseLib")
    ap.add_argument("--repeats", type=int, default=2,
                    help="k of the protocol (_timing.py): each call's time is the best of k "
                         "calls after a warm-up (the peers' calls are long: a small k)")
    ap.add_argument("--seed", type=int, default=0)
    add_out_argument(ap, "colmap_rig")
    add_resume_argument(ap, "peers' results per frame pair")
    ap.add_argument("--page-name", default="colmap_rig",
                    help="the benchmark page's name (several rigs, several pages)")
    add_distributed_arguments(ap)
    add_page_argument(ap)
    return parse(ap, argv)


def make_dataset(args):
    """COLMAP's synthetic rig written into ``<--out>/database.db`` (replaced): the
    database's path and the true reconstruction."""
    import pycolmap

    pycolmap.set_random_seed(args.seed)
    opt = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=args.cameras, num_frames_per_rig=args.frames,
        num_points3D=args.points_3d, inlier_match_ratio=args.inlier_ratio,
        sensor_from_rig_translation_stddev=args.rig_translation_stddev,
        sensor_from_rig_rotation_stddev=args.rig_rotation_stddev_deg)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "database.db")
    if os.path.exists(path):
        os.remove(path)
    db = pycolmap.Database.open(path)
    rec = pycolmap.synthesize_dataset(opt, db)
    pycolmap.synthesize_noise(pycolmap.SyntheticNoiseOptions(point2D_stddev=args.noise_px), rec, db)
    db.close()
    return path, rec


def frame_pairs(fp):
    """Every pair of distinct frames of a project read by ``gem_jax.colmap.read_database``
    (``fp``) as a dict: its index in ``fp`` and frame ids, the pixel matches ``x1``,
    ``x2`` (N, 2) and camera indices ``cam1``, ``cam2`` (N,); with a reconstruction
    also the true-inlier flags (both keypoints observe the same 3D point) and the true
    ``rig2_from_rig1`` as ``R``, ``t``."""
    out = []
    for p in np.flatnonzero(~fp.same_frame):
        rows = slice(fp.offsets[p], fp.offsets[p + 1])
        pair = dict(index=int(p), frames=tuple(int(f) for f in fp.frame_ids[p]),
                    x1=fp.points1[rows], x2=fp.points2[rows], cam1=fp.camera1[rows],
                    cam2=fp.camera2[rows])
        if fp.true_inliers is not None:
            pair.update(inliers=fp.true_inliers[rows], R=fp.true_poses[p][:, :3],
                        t=fp.true_poses[p][:, 3])
        out.append(pair)
    return out


def batch_rays(fp, pairs):
    """The rays (lines and origins, rig frames) of every pair, padded with weight 0 to
    the largest pair (``FramePairs.rays``): ``(L1, L2, O1, O2, W)`` as NumPy arrays
    with a leading axis of pairs."""
    r = fp.rays([p["index"] for p in pairs])
    return tuple(np.asarray(x) for x in (r.lines1, r.lines2, r.origins1, r.origins2,
                                         r.weights))


def estimate(rays, thr, loss=None, loss_scale=None, repeat=2):
    """gem_jax's robust estimate of every pair in one batched call (one pair at a time,
    all devices; with several processes each computes its share, gathered on process
    0), timed by the protocol (:mod:`_timing`: the best of ``repeat`` calls after the
    first): ``(estimate, seconds per pair, compile seconds)``, the estimate None on the
    other processes."""
    kw = loss_kwargs(loss, loss_scale)
    fn = jax.jit(gj.batched(lambda a, b, o1, o2, w: gj.estimate_relative_pose_robust(
        a, b, w, threshold=thr, origins1=o1, origins2=o2, throw=False, **kw)))
    a = tuple(jnp.asarray(x) for x in rays)
    x = T.best_of(lambda: on_processes(fn, *a), repeat)
    return x.out, x.best / len(rays[0]), x.first - x.best


def run_poselib(pair, fp, thr_px):
    return poselib_robust_pairs(pair["x1"], pair["x2"], pair["cam1"], pair["cam2"],
                                _poses(fp), _poselib_cameras(fp), thr_px)


def _poses(fp):
    return [(T.rotation.matrix(), T.translation) for T in fp.cams_from_rig]


def _poselib_cameras(fp):
    return [{"model": c.model.name, "width": c.width, "height": c.height,
             "params": list(c.params)} for c in fp.cameras]


def run_colmap(pair, fp, thr_px, max_trials):
    import pycolmap

    opts = pycolmap.RANSACOptions(max_error=thr_px, random_seed=0,
                                  min_num_trials=min(100, max_trials), max_num_trials=max_trials)
    return pycolmap_robust_pairs(pair["x1"], pair["x2"], pair["cam1"], pair["cam2"],
                                 fp.cams_from_rig, fp.cameras, opts)


def _errors(R, t, Rg, tg, R_floor):
    """Rotation error (deg), translation error and its ratio to ``‖t_true‖``, and the
    angle to the floor's rotation (deg)."""
    deg = lambda A, B: float(sim.rotation_error_deg(jnp.asarray(A), jnp.asarray(B)))
    return (deg(R, Rg), float(np.linalg.norm(t - tg)),
            float(np.linalg.norm(t - tg) / np.linalg.norm(tg)), deg(R, R_floor))


def write_poses(path, fp, pairs, est, thr_px):
    """The estimates in COLMAP's conventions, as ``gem_jax.colmap.write_poses`` writes
    them: per frame pair ``rig2_from_rig1``, the result code, whether the metric scale
    is observed, and the inlier matches of each image pair at ``thr_px`` (rows of
    ``Database.read_matches(image_id1, image_id2)``)."""
    import pycolmap

    names = gj.result_names(est.result)
    poses = {}
    for i, p in enumerate(pairs):
        T = (pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(est.R[i])), np.asarray(est.t[i]))
             if names[i] == "successful" else None)
        poses[p["index"]] = gcm.RigPose(*p["frames"], T, str(names[i]),
                                        bool(est.scale_observable[i]) and T is not None,
                                        int(est.num_inliers[i]))
    geometries = gcm.two_view_geometries(fp, poses, threshold_px=thr_px, min_num_inliers=0)
    gcm.write_poses(path, fp, poses, geometries)
    return poses


def refine_from_truth(rays, pairs, masks):
    """:func:`gem_jax.refine` (least squares) of the correspondences ``masks`` (a list
    of (N,) bool per pair) from the true pose, batched over the pairs. On the true
    inliers: what a final refinement that knew the inliers reaches (the floor)."""
    L1, L2, O1, O2, W = rays
    Wm = W.copy()
    for i, m in enumerate(masks):
        Wm[i, :len(m)] = m
    R0 = np.stack([p["R"] for p in pairs])
    t0 = np.stack([p["t"] for p in pairs])
    fn = _REFINE.setdefault("fn", jax.jit(gj.batched(lambda a, b, o1, o2, w, R, t: gj.refine(
        a, b, R, t, w, origins1=o1, origins2=o2, throw=False))))
    return jax.block_until_ready(fn(*(jnp.asarray(x) for x in (L1, L2, O1, O2, Wm, R0, t0))))


_REFINE = {}
FLOOR = "refine of the true inliers from the truth"


def wrong_inside(rays, pairs, thr):
    """Per pair: the wrong matches whose geometric error at the true pose is within
    the threshold (those no inlier test can reject)."""
    L1, L2, O1, O2, W = (jnp.asarray(x) for x in rays)

    def errors(a, b, o1, o2, R, t):
        return gj.geometric_residuals(R, t, a, b, *gj.pivots(a, b, (o1, o2)))

    R = jnp.asarray(np.stack([p["R"] for p in pairs]))
    t = jnp.asarray(np.stack([p["t"] for p in pairs]))
    e = np.abs(np.asarray(jax.jit(jax.vmap(errors))(L1, L2, O1, O2, R, t)))
    return [int(np.sum(~p["inliers"] & (e[i, :len(p["x1"])] < thr)))
            for i, p in enumerate(pairs)]


def main(argv=None):
    args = parse_args(argv)
    init_distributed(args)
    lead = jax.process_index() == 0  # with several processes, process 0 writes
    if args.database is not None:
        path, rec = args.database, args.reconstruction
    else:
        path, rec = make_dataset(args)
    fp = gcm.read_database(path, reconstruction=rec)
    pairs = frame_pairs(fp)
    focal = np.mean([c.mean_focal_length() for c in fp.cameras])
    thr = args.threshold_px / focal
    sizes = [len(p["x1"]) for p in pairs]
    n = max(sizes)
    cross = float(np.mean(np.concatenate([p["cam1"] != p["cam2"] for p in pairs])))
    print(f"{len(fp.cameras)} cameras, {len(np.unique(fp.frame_ids))} frames, {len(pairs)} frame "
          f"pairs with matches, {min(sizes)}-{n} matches per pair, cross-camera share "
          f"{cross:.3f}, threshold {args.threshold_px} px = {thr:.3g} rad (mean focal "
          f"{focal:.0f} px)")
    rays = batch_rays(fp, pairs)
    rows, compile_s = {}, {}
    if rec is not None and lead:  # the floor, whose rotations the others are compared with
        floor_est = refine_from_truth(rays, pairs, [p["inliers"] for p in pairs])
        floor_R = np.asarray(floor_est.R)
    for li, loss in enumerate(args.losses):
        est, dt, compile_s[loss] = estimate(rays, thr, loss, args.loss_scale, args.repeats)
        name = loss_name(loss)
        if not lead:
            continue
        if li == 0:
            poses = write_poses(os.path.join(args.out, "poses.json"), fp, pairs, est,
                                args.threshold_px)
            codes = collections.Counter(p.result for p in poses.values())
            print(f"{name}: {dict(codes)}; {dt * 1e3:.1f} ms per pair, compile "
                  f"{compile_s[loss]:.1f} s; wrote {os.path.join(args.out, 'poses.json')}")
        if rec is None:
            continue
        rows[name] = []
        solved = gj.result_names(est.result) == "successful"
        for i, p in enumerate(pairs):
            e = (_errors(np.asarray(est.R[i]), np.asarray(est.t[i]), p["R"], p["t"],
                         floor_R[i]) if solved[i] else (np.inf,) * 4)
            rows[name].append((*e[:3], inlier_f1(np.asarray(est.inliers[i])[:len(p["x1"])],
                                                 p["inliers"]), dt, e[3]))
        if li == 0:
            returned = [np.asarray(est.inliers[i])[:len(p["x1"])] for i, p in enumerate(pairs)]
    if rec is None or not lead:
        outputs_written()
        return
    # The floor, and what the returned inliers give from the same start.
    for name, ref in ((f"gem_jax {FLOOR}", floor_est),
                      ("gem_jax refine of its returned inliers from the truth",
                       refine_from_truth(rays, pairs, returned))):
        rows[name] = []
        for i, p in enumerate(pairs):
            e = _errors(np.asarray(ref.R[i]), np.asarray(ref.t[i]), p["R"], p["t"], floor_R[i])
            rows[name].append((*e[:3], float("nan"), float("nan"), e[3]))
    inside = wrong_inside(rays, pairs, thr)
    wrong_returned = [int(np.sum(m & ~p["inliers"])) for m, p in zip(returned, pairs)]
    mechanism = (
        f"Wrong matches within the threshold at the true pose, per pair: median "
        f"{np.median(inside):.0f} (of {np.median([np.sum(~p['inliers']) for p in pairs]):.0f} "
        f"wrong, {np.median([np.sum(p['inliers']) for p in pairs]):.0f} right); wrong "
        f"matches among gem_jax's returned inliers: median {np.median(wrong_returned):.0f}.")
    print(mechanism)

    # The peers' results, pair by pair (unit i: frame pair i), kept on disk as they come;
    # gem_jax's losses do not change them. Process 0 alone runs the peers.
    ckpt = Checkpoint(args, run_key(args, ignore=("losses", "loss_scale", "page_name")),
                      every_process=False)
    for name in ("PoseLib", "pycolmap", f"PoseLib {FLOOR}"):
        rows.setdefault(name, [])
    for i, pair in enumerate(pairs):
        found, saved = ckpt.load(i)
        if found:
            for name, r in saved.items():
                rows[name].append(tuple(r))
            continue
        done, calls = {}, {}
        Rg, tg, gt = pair["R"], pair["t"], pair["inliers"]
        for name, run, make in (
                ("PoseLib", args.poselib,
                 lambda: run_poselib(pair, fp, args.threshold_px)),
                ("pycolmap", args.colmap_max_trials > 0,
                 lambda: run_colmap(pair, fp, args.threshold_px, args.colmap_max_trials)),
                (f"PoseLib {FLOOR}", args.poselib, lambda: poselib_refine_pairs(
                    pair["x1"][gt], pair["x2"][gt], pair["cam1"][gt], pair["cam2"][gt],
                    _poses(fp), _poselib_cameras(fp), Rg, tg))):
            if not run:
                continue
            try:
                calls[name] = make()
            except ImportError:
                continue
        # The peers' calls on this pair taking turns (the protocol, :mod:`_timing`); a
        # call that finds no pose counts with its time, one never made (PoseLib's
        # sampler would loop forever) without.
        ran = {name: c for name, c in calls.items() if c is not None}
        timed = dict(zip(ran, T.per_call(list(ran.values()), args.repeats)))
        for name, c in calls.items():
            out = None if c is None else c.result(timed[name].out)
            sec = timed[name].best if name in timed else np.nan
            if out is None:  # no pose
                done[name] = (np.inf, np.inf, np.inf, 0.0, sec, np.inf)
            else:
                R, t, mask = out
                f1 = float("nan") if mask is None else float(inlier_f1(mask, gt))
                e = tuple(map(float, _errors(R, t, Rg, tg, floor_R[i])))
                done[name] = (*e[:3], f1, sec, e[3])
            rows[name].append(done[name])
        ckpt.save(i, done)

    floor = np.median(np.array(rows[f"gem_jax {FLOOR}"], float)[:, 0])
    lines = ["| method | pairs | success (< 1°) | rot. median (deg) | rot. median / floor | "
             "from the floor, median (deg) | rot. p90 (deg) | t median (rig units) | t p90 | "
             "inlier F1 median | ms per pair |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    summary = {}
    for name, rr in rows.items():
        if not rr:
            continue
        r = np.array(rr, float)
        summary[name] = dict(
            pairs=len(rr), success=float(np.mean(r[:, 0] < 1.0)),
            rot_median_deg=float(np.median(r[:, 0])), rot_p90_deg=float(np.percentile(r[:, 0], 90)),
            to_floor=float(np.median(r[:, 0]) / floor),
            from_floor_deg=float(np.median(r[:, 5])),
            t_median=float(np.median(r[:, 1])), t_p90=float(np.percentile(r[:, 1], 90)),
            f1_median=float(np.median(r[:, 3])), ms_per_pair=float(np.nanmean(r[:, 4]) * 1e3))
        s = summary[name]
        lines.append(f"| {name} | {s['pairs']} | {s['success']:.3f} | {s['rot_median_deg']:.4f} | "
                     f"{s['to_floor']:.3f} | {s['from_floor_deg']:.4f} | "
                     f"{s['rot_p90_deg']:.4f} | {s['t_median']:.4f} | "
                     f"{s['t_p90']:.4f} | {s['f1_median']:.3f} | {s['ms_per_pair']:.1f} |")
    table = "\n".join(lines).replace("nan |", "– |")
    print(table)
    first = compile_s[args.losses[0]]
    print(f"gem_jax: one batched call over {len(pairs)} pairs padded to {n} matches; "
          f"compile {first:.1f} s")
    atomic_write(os.path.join(args.out, "summary.md"), table + "\n")
    atomic_write(os.path.join(args.out, "run.json"), json.dumps(
        dict(args=vars(args), sizes=sizes, summary=summary, wrong_inside=inside,
             per_pair={k: [list(map(float, r)) for r in v] for k, v in rows.items()}), indent=1))
    inl = float(np.mean(np.concatenate([p["inliers"] for p in pairs])))
    source = (f"the COLMAP database `{os.path.basename(args.database)}`"
              if args.database is not None else
              f"COLMAP's own synthetic multi-camera rig (`pycolmap.synthesize_dataset`): one "
              f"rig of {args.cameras} SIMPLE_RADIAL cameras (with distortion; sensor_from_rig "
              f"spread {args.rig_translation_stddev:g} units and "
              f"{args.rig_rotation_stddev_deg:g}°), {args.frames} frames, {args.points_3d} "
              f"points, `inlier_match_ratio={args.inlier_ratio:g}`, {args.noise_px:g} px "
              f"keypoint noise")
    intro = (
        f"From {source}: all {len(pairs)} pairs of frames, every "
        f"match between any camera of one frame and any camera of the other "
        f"({min(sizes)}–{n} matches per pair, {inl:.0%} right, {cross:.0%} cross-camera). "
        f"Rays through each camera's `cam_ray_from_img`; threshold {args.threshold_px:g} px "
        f"({thr:.3g} rad). gem_jax: a batched call over all pairs (padded with weight 0, "
        f"with the rays' origins), compile {first:.1f} s excluded; "
        f"PoseLib's `estimate_generalized_relative_pose` and pycolmap's (at most "
        f"{args.colmap_max_trials} RANSAC trials; no nonlinear refinement) per call on one "
        f"core, the three peer calls of a pair taking turns (a call that finds no pose "
        "counted too). " + T.protocol(args.repeats, "mean")
        + " The floor: a least-squares refinement (gem_jax's `refine`, PoseLib's "
        "`refine_generalized_relative_pose`) of the true inliers started from the true "
        "pose; `from the floor`: the angle between a method's rotation and the floor's, "
        "pair by pair (how far wrong matches and missed inliers pull it). Translations in "
        "the rig's units; success: rotation error < 1°.")
    write_page(args.page_name, f"COLMAP rig: {len(fp.cameras)} cameras", intro,
               [("Results", table), ("Wrong matches inside the threshold", mechanism)],
               dict(summary=summary, sizes=sizes, config=vars(args)), page_dir=args.page_dir,
               argv=[__file__, *args.argv])
    outputs_written()
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for name, rr in rows.items():
            if rr:
                e = np.sort(np.array(rr, float)[:, 0])
                ax.step(e, np.arange(1, len(e) + 1) / len(e), where="post", label=name)
        ax.set_xscale("log")
        ax.set_xlabel("rotation error (deg)")
        ax.set_ylabel("fraction of frame pairs")
        ax.set_title("COLMAP synthetic rig: robust generalized relative pose")
        ax.legend()
        fig.tight_layout()
        fig.savefig(os.path.join(args.out, "rotation_cdf.png"), dpi=120)
    except ImportError:
        pass
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

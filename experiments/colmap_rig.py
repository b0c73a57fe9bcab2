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
they are padded to one shape with weight 0 and solved in one batched call.
"""

import argparse
import itertools
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _report import parse, add_page_argument, atomic_write, write_page  # noqa: E402
from _common import (  # noqa: E402
    inlier_f1, poselib_robust_pairs, pycolmap_robust_pairs, use_all_cpu_cores,
)

use_all_cpu_cores()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

jax.config.update("jax_enable_x64", True)

import gem_jax as gj  # noqa: E402
from gem_jax import sim  # noqa: E402


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--frames", type=int, default=10,
                    help="frames of the rig (all pairs used: 45 for 10 frames)")
    ap.add_argument("--points3D", type=int, default=400)
    ap.add_argument("--inlier-ratio", type=float, default=0.7, help="COLMAP's inlier_match_ratio")
    ap.add_argument("--noise-px", type=float, default=0.5, help="keypoint noise (std, px)")
    ap.add_argument("--threshold-px", type=float, default=2.0)
    ap.add_argument("--colmap-max-trials", type=int, default=500,
                    help="pycolmap's RANSAC trials (its default of at least 1000 6-point "
                         "trials takes tens of seconds per pair here; 0: pycolmap not run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(HERE), "results", "colmap_rig"))
    ap.add_argument("--resume", action="store_true",
                    help="keep the peers' results per frame pair that an earlier run with the "
                         "same arguments wrote to --out/peers.json (written pair by pair)")
    add_page_argument(ap)
    return parse(ap, argv)


def make_dataset(args):
    import pycolmap

    pycolmap.set_random_seed(args.seed)
    opt = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=args.cameras, num_frames_per_rig=args.frames,
        num_points3D=args.points3D, inlier_match_ratio=args.inlier_ratio)
    db = pycolmap.Database.open(":memory:")
    rec = pycolmap.synthesize_dataset(opt, db)
    pycolmap.synthesize_noise(pycolmap.SyntheticNoiseOptions(point2D_stddev=args.noise_px), rec, db)
    return rec, db


def rig_of(rec):
    import pycolmap

    rig = next(iter(rec.rigs.values()))
    sensors = list(rig.sensor_ids())
    index = {s.id: k for k, s in enumerate(sensors)}
    cameras = [rec.cameras[s.id] for s in sensors]
    cams_from_rig = [pycolmap.Rigid3d() if rig.is_ref_sensor(s) else rig.sensor_from_rig(s)
                     for s in sensors]
    centers, rotations = [], []
    for T in cams_from_rig:
        c, Rc = gj.rig_camera(jnp.asarray(T.rotation.matrix()), jnp.asarray(T.translation))
        centers.append(np.asarray(c))
        rotations.append(np.asarray(Rc))
    return index, cameras, cams_from_rig, np.stack(centers), np.stack(rotations)


def frame_pair(rec, db, index, f1, f2):
    """All matches between the images of frames ``f1`` and ``f2``: pixels, camera
    indices, true-inlier flags, and the true ``rig2_from_rig1``."""
    P1, P2, C1, C2, INL = [], [], [], [], []
    for a in [d.id for d in rec.frames[f1].image_ids]:
        for b in [d.id for d in rec.frames[f2].image_ids]:
            M = db.read_matches(a, b)
            if len(M) == 0:
                continue
            ia, ib = rec.images[a], rec.images[b]
            ka, kb = db.read_keypoints(a)[:, :2], db.read_keypoints(b)[:, :2]
            P1.append(ka[M[:, 0]].astype(np.float64))
            P2.append(kb[M[:, 1]].astype(np.float64))
            INL.append(np.array([ia.points2D[i].has_point3D() and ib.points2D[j].has_point3D()
                                 and ia.points2D[i].point3D_id == ib.points2D[j].point3D_id
                                 for i, j in M]))
            C1 += [index[ia.camera_id]] * len(M)
            C2 += [index[ib.camera_id]] * len(M)
    T = rec.frames[f2].rig_from_world * rec.frames[f1].rig_from_world.inverse()
    return (np.concatenate(P1), np.concatenate(P2), np.array(C1), np.array(C2),
            np.concatenate(INL), np.asarray(T.rotation.matrix()), np.asarray(T.translation))


def bearings(cameras, cam, px):
    out = np.zeros((len(px), 3))
    for k, c in enumerate(cameras):
        sel = cam == k
        if np.any(sel):
            out[sel] = c.cam_ray_from_img(px[sel])
    return out


def run_poselib(pair, cameras, cams_from_rig, thr_px):
    cd = [{"model": c.model.name, "width": c.width, "height": c.height, "params": list(c.params)}
          for c in cameras]
    poses = [(T.rotation.matrix(), T.translation) for T in cams_from_rig]
    return poselib_robust_pairs(*pair[:4], poses, cd, thr_px)


def run_colmap(pair, cameras, cams_from_rig, thr_px, max_trials):
    import pycolmap

    opts = pycolmap.RANSACOptions(max_error=thr_px, random_seed=0,
                                  min_num_trials=min(100, max_trials), max_num_trials=max_trials)
    return pycolmap_robust_pairs(*pair[:4], cams_from_rig, cameras, opts)


def _errors(R, t, Rg, tg):
    return (float(sim.rotation_error_deg(jnp.asarray(R), jnp.asarray(Rg))),
            float(np.linalg.norm(t - tg)), float(np.linalg.norm(t - tg) / np.linalg.norm(tg)))


def main(argv=None):
    args = parse_args(argv)
    rec, db = make_dataset(args)
    index, cameras, cams_from_rig, centers, rotations = rig_of(rec)
    focal = np.mean([c.mean_focal_length() for c in cameras])
    thr = args.threshold_px / focal
    frames = sorted(rec.frames)
    pairs = [frame_pair(rec, db, index, a, b) for a, b in itertools.combinations(frames, 2)]
    sizes = [len(p[0]) for p in pairs]
    n = max(sizes)
    print(f"{args.cameras} cameras, {len(frames)} frames, {len(pairs)} frame pairs, "
          f"{min(sizes)}-{n} matches per pair, true inlier ratio "
          f"{np.mean(np.concatenate([p[4] for p in pairs])):.3f}, "
          f"cross-camera share {np.mean(np.concatenate([p[2] != p[3] for p in pairs])):.3f}, "
          f"threshold {args.threshold_px} px = {thr:.3g} rad (mean focal {focal:.0f} px)")

    L1, L2, O1, O2, W = (np.zeros((len(pairs), n, k)) for k in (6, 6, 3, 3, 1))
    for i, (P1, P2, C1, C2, *_rest) in enumerate(pairs):
        m = len(P1)
        l1, o1 = gj.rays_from_rig(centers, rotations, jnp.asarray(C1), jnp.asarray(bearings(cameras, C1, P1)))
        l2, o2 = gj.rays_from_rig(centers, rotations, jnp.asarray(C2), jnp.asarray(bearings(cameras, C2, P2)))
        L1[i, :m], L2[i, :m], O1[i, :m], O2[i, :m], W[i, :m] = l1, l2, o1, o2, 1.0
    fn = jax.jit(gj.batched(lambda a, b, o1, o2, w: gj.estimate_relative_pose_robust(
        a, b, w, threshold=thr, origins1=o1, origins2=o2, throw=False), batch_size=1))
    a = tuple(jnp.asarray(x) for x in (L1, L2, O1, O2, W[..., 0]))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*a))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    est = jax.block_until_ready(fn(*a))
    dt = (time.perf_counter() - t0) / len(pairs)

    rows = {"gem_jax": [], "PoseLib": [], "pycolmap": []}
    # The peers' results, pair by pair, kept on disk as they come (--resume keeps them).
    run_key = {k: v for k, v in sorted(vars(args).items())
               if k not in ("resume", "page_dir", "out", "argv")}
    peers_file = os.path.join(args.out, "peers.json")
    peers = {}
    if args.resume and os.path.exists(peers_file):
        with open(peers_file) as fh:
            saved = json.load(fh)
        if saved.get("key") == run_key:
            peers = {int(i): v for i, v in saved["pairs"].items()}
    for i, pair in enumerate(pairs):
        gt, Rg, tg = pair[4], pair[5], pair[6]
        m = len(pair[0])
        ok = int(est.result._value[i]) == 0
        R, t = np.asarray(est.R[i]), np.asarray(est.t[i])
        e = _errors(R, t, Rg, tg) if ok else (np.inf, np.inf, np.inf)
        rows["gem_jax"].append((*e, inlier_f1(np.asarray(est.inliers[i])[:m], gt), dt))
        if i in peers:
            for name, r in peers[i].items():
                rows[name].append(tuple(r))
            continue
        done = {}
        for name, fn_peer in (("PoseLib", lambda: run_poselib(pair, cameras, cams_from_rig, args.threshold_px)),
                              ("pycolmap", lambda: run_colmap(pair, cameras, cams_from_rig,
                                                              args.threshold_px, args.colmap_max_trials))):
            if name == "pycolmap" and args.colmap_max_trials <= 0:
                continue
            try:
                out = fn_peer()
            except ImportError:
                continue
            if out is None:
                done[name] = (np.inf, np.inf, np.inf, 0.0, np.nan)
            else:
                R, t, mask, sec = out
                done[name] = (*map(float, _errors(R, t, Rg, tg)), float(inlier_f1(mask, gt)), sec)
            rows[name].append(done[name])
        peers[i] = done
        os.makedirs(args.out, exist_ok=True)
        atomic_write(peers_file, json.dumps(dict(key=run_key, pairs=peers)))

    lines = ["| method | pairs | success (< 1°) | rot. median (deg) | rot. p90 (deg) | "
             "t median (rig units) | t p90 | inlier F1 median | ms per pair |",
             "|---|---|---|---|---|---|---|---|---|"]
    summary = {}
    for name, rr in rows.items():
        if not rr:
            continue
        r = np.array(rr, float)
        summary[name] = dict(
            pairs=len(rr), success=float(np.mean(r[:, 0] < 1.0)),
            rot_median_deg=float(np.median(r[:, 0])), rot_p90_deg=float(np.percentile(r[:, 0], 90)),
            t_median=float(np.median(r[:, 1])), t_p90=float(np.percentile(r[:, 1], 90)),
            f1_median=float(np.median(r[:, 3])), ms_per_pair=float(np.nanmean(r[:, 4]) * 1e3))
        s = summary[name]
        lines.append(f"| {name} | {s['pairs']} | {s['success']:.3f} | {s['rot_median_deg']:.4f} | "
                     f"{s['rot_p90_deg']:.4f} | {s['t_median']:.4f} | {s['t_p90']:.4f} | "
                     f"{s['f1_median']:.3f} | {s['ms_per_pair']:.1f} |")
    table = "\n".join(lines)
    print(table)
    print(f"gem_jax: one batched call over {len(pairs)} pairs padded to {n} matches; "
          f"compile {first - dt * len(pairs):.1f} s")
    os.makedirs(args.out, exist_ok=True)
    atomic_write(os.path.join(args.out, "summary.md"), table + "\n")
    atomic_write(os.path.join(args.out, "run.json"), json.dumps(
        dict(args=vars(args), sizes=sizes, summary=summary,
             per_pair={k: [list(map(float, r)) for r in v] for k, v in rows.items()}), indent=1))
    cross = float(np.mean(np.concatenate([p[2] != p[3] for p in pairs])))
    inl = float(np.mean(np.concatenate([p[4] for p in pairs])))
    intro = (
        f"COLMAP's own synthetic multi-camera rig (`pycolmap.synthesize_dataset`): one rig "
        f"of {args.cameras} SIMPLE_RADIAL cameras (with distortion), {len(frames)} frames, "
        f"{args.points3D} points, `inlier_match_ratio={args.inlier_ratio:g}`, "
        f"{args.noise_px:g} px keypoint noise; all {len(pairs)} pairs of frames, every "
        f"match between any camera of one frame and any camera of the other "
        f"({min(sizes)}–{n} matches per pair, {inl:.0%} right, {cross:.0%} cross-camera). "
        f"Rays through each camera's `cam_ray_from_img`; threshold {args.threshold_px:g} px "
        f"({thr:.3g} rad). gem_jax: one batched call over all pairs (padded with weight 0, "
        f"with the rays' origins), compile {first - dt * len(pairs):.1f} s excluded; "
        f"PoseLib's `estimate_generalized_relative_pose` and pycolmap's (at most "
        f"{args.colmap_max_trials} RANSAC trials; no nonlinear refinement) per call on one "
        f"core. Translations in the rig's units; success: rotation error < 1°.")
    write_page("colmap_rig", "COLMAP rig", intro, [("Results", table)],
               dict(summary=summary, sizes=sizes, config=vars(args)), page_dir=args.page_dir,
               argv=[__file__, *args.argv])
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

"""Robust relative pose with wrong matches: gem_jax against PoseLib's and pycolmap's
generalized relative pose (LO-RANSAC; PoseLib with the 5+1 minimal solver, COLMAP with the
generalized 6-point one) on the same problems, in the same run.

OpenGV's non-central protocol (gem_jax.sim: 4 cameras at 0.5 m, 120° field of view,
100 correspondences, 1 px uniform noise of an 800 px camera); a fraction of the
frame-2 bearings replaced by random pixels of the same camera. Every method gets the
same inlier threshold, 2 px of Sampson error (gem_jax: 2/800 rad). Success: rotation
error < 1°. Inlier F1 against the true inlier set. Time, by the protocol of every page
(``experiments/_timing.py``, k = --repeats): gem_jax per problem from the best of k
batched calls on all problems after the first (all cores; the first call, with the
compilation, reported apart); PoseLib and pycolmap per call, one core, each problem's
best of k calls after a warm-up, round-robin over the problems, the mean over them.

    python experiments/robust_benchmark.py       # 10/25/50/70 %: results/robust_benchmark/run.json
    python experiments/robust_benchmark.py --trials 100 --fractions 0.25 --mode cross_camera
"""

import argparse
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

import gem_jax as gj  # noqa: E402
from gem_jax import sim  # noqa: E402

import _timing as T  # noqa: E402
from _checkpoint import Checkpoint, add_resume_argument  # noqa: E402
from _common import (  # noqa: E402
    add_distributed_arguments, camera_bearings, init_distributed, inlier_f1, loss_kwargs,
    loss_name, on_processes, outputs_written, poselib_available, poselib_robust_pairs,
    pycolmap_robust_pairs,
)
from _report import (  # noqa: E402
    parse, add_out_argument, add_page_argument, atomic_write, versions, write_page,
)

FOCAL = 800.0


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.1, 0.25, 0.5, 0.7])
    ap.add_argument("--trials", type=int, default=256, help="problems per outlier level")
    ap.add_argument("--peer-trials", type=int, default=100,
                    help="of those, problems given to PoseLib")
    ap.add_argument("--colmap-trials", type=int, default=3,
                    help="of those, problems given to pycolmap (seconds per call, a minute "
                         "at 70 %% wrong: each made 1 + --repeats times)")
    ap.add_argument("--repeats", type=int, default=2,
                    help="k of the protocol (_timing.py): each call's time is the best of k "
                         "calls after a warm-up (the peers' calls are long: a small k)")
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--noise-px", type=float, default=1.0)
    ap.add_argument("--threshold-px", type=float, default=2.0)
    ap.add_argument("--mode", default="locally_central",
                    choices=["locally_central", "cross_camera", "mixed"])
    ap.add_argument("--straight", type=float, default=None, metavar="METRES",
                    help="straight motion: no rotation (R = I), a translation of this "
                         "length in a random direction (default: random motion)")
    ap.add_argument("--rotation-rad", type=float, default=0.0, metavar="RADIANS",
                    help="with --straight: a rotation of this angle about a random axis "
                         "instead of none (nearly straight motion, between the regimes)")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--losses", nargs="+", default=[None], metavar="LOSS",
                    help="the robust estimator's final loss(es) (squared, huber, cauchy, tls; "
                         "default: its default); the first gets the peers' comparison, the "
                         "others a row of their own")
    ap.add_argument("--loss-scale", type=float, default=None,
                    help="their scale in thresholds (default: the estimator's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--matched-trials", type=int, default=64,
                    help="problems of gem_jax.sim.make_matched_problem (a matcher's wrong "
                         "matches, uneven noise) for gem_jax and PoseLib; 0: none")
    ap.add_argument("--matched-points", type=int, default=120)
    ap.add_argument("--matched-threshold-px", type=float, default=4.0)
    ap.add_argument("--guided", action=argparse.BooleanOptionalAction, default=True,
                    help="also gem_jax with sample_weights: a score per match whose logit "
                         "is normal with mean +/- SCORE_SHIFT (right / wrong matches)")
    add_out_argument(ap, "robust_benchmark")
    add_resume_argument(ap, "outlier levels")
    add_distributed_arguments(ap)
    add_page_argument(ap)
    return parse(ap, argv)


def _motion(key, args, dtype):
    """``make_problem``'s pose arguments: none (random motion), or ``--straight`` (with
    ``--rotation-rad`` about a random axis)."""
    if args.straight is None:
        return {}
    d = jax.random.normal(jax.random.fold_in(key, 7), (3,), dtype)
    a = jax.random.normal(jax.random.fold_in(key, 8), (3,), dtype)
    R = gj.so3_exp(args.rotation_rad * a / jnp.linalg.norm(a))
    return dict(rotation=R, translation=args.straight * d / jnp.linalg.norm(d))


# The score of the guided rows: sigmoid of a normal logit, mean +SCORE_SHIFT for a right
# match and -SCORE_SHIFT for a wrong one, standard deviation 1 (AUROC Φ(SCORE_SHIFT √2),
# about 0.8; the page gives the measured one).
SCORE_SHIFT = 0.6


def level_scores(args, li, probs, dtype):
    """A matcher-like score per match of level ``li``'s problems (``SCORE_SHIFT``)."""
    key = jax.random.fold_in(jax.random.key(args.seed + 2), li)
    z = jax.random.normal(key, probs.inliers.shape, dtype)
    return jax.nn.sigmoid(z + jnp.where(probs.inliers, SCORE_SHIFT, -SCORE_SHIFT))


def level_problems(args, li, frac, dtype):
    """The problems of outlier level ``li`` (fraction ``frac``) and their sampler keys."""
    keys = jax.random.split(jax.random.fold_in(jax.random.key(args.seed), li), args.trials)
    probs = jax.jit(jax.vmap(lambda k: sim.make_problem(
        k, num_points=args.points, noise_px=args.noise_px, fov_deg=120.0,
        outlier_fraction=frac, mode=args.mode, dtype=dtype, **_motion(k, args, dtype))))(keys)
    return probs, jax.random.split(jax.random.key(args.seed + 1), args.trials)


def _pixels(f):
    return FOCAL * f[:, :2] / f[:, 2:]


def _rig_poses(pb):
    """cam_from_rig of each camera: ``R = Rcᵀ``, ``t = −Rcᵀ c`` (sim stores rig_from_cam)."""
    return [(Rc.T, -Rc.T @ c) for c, Rc in zip(pb["centers"], pb["rotations"])]


def poselib_robust(pb, thr_px, pixels=None):
    """PoseLib's robust call on the problem ``pb`` (:func:`_common.poselib_robust_pairs`:
    a call for :mod:`_timing`, or None): pinhole cameras of focal ``FOCAL``, the pixels
    of the bearings ``f1``, ``f2`` or ``pixels`` = (x1, x2) where given."""
    cam = {"model": "PINHOLE", "width": 1600, "height": 1600, "params": [FOCAL, FOCAL, 0.0, 0.0]}
    x1, x2 = pixels or (_pixels(pb["f1"]), _pixels(pb["f2"]))
    return poselib_robust_pairs(x1, x2, pb["cam1"], pb["cam2"], _rig_poses(pb),
                                [cam] * len(pb["centers"]), thr_px)


def colmap_robust(pb, thr_px):
    """pycolmap's robust call on the problem ``pb`` (:func:`_common.pycolmap_robust_pairs`:
    a call for :mod:`_timing`)."""
    import pycolmap

    cams_from_rig = [pycolmap.Rigid3d(pycolmap.Rotation3d(R), t) for R, t in _rig_poses(pb)]
    cam = pycolmap.Camera(model="PINHOLE", width=1600, height=1600,
                          params=[FOCAL, FOCAL, 0.0, 0.0])
    cameras = [cam] * len(cams_from_rig)
    opts = pycolmap.RANSACOptions(max_error=thr_px, random_seed=0)
    return pycolmap_robust_pairs(_pixels(pb["f1"]), _pixels(pb["f2"]), pb["cam1"], pb["cam2"],
                                 cams_from_rig, cameras, opts)


def _direction_deg(t, t_true):
    """Angle between two translations, degrees (for a unit ``t`` of unknown scale)."""
    c = np.dot(t, t_true) / max(np.linalg.norm(t) * np.linalg.norm(t_true), 1e-300)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _row(name, frac, rerr, terr, f1, times, n_total, tdir=(), from_floor=()):
    rerr, terr, tdir = np.asarray(rerr), np.asarray(terr), np.asarray(tdir)
    ok = rerr < 1.0
    return dict(method=name, outliers=frac, problems=n_total, solved=int(len(rerr)),
                success=float(np.sum(ok) / n_total),
                rot_median_deg=float(np.median(rerr)) if len(rerr) else float("nan"),
                rot_p90_deg=float(np.percentile(rerr, 90)) if len(rerr) else float("nan"),
                t_median=float(np.median(terr)) if len(terr) else float("nan"),
                t_dir_median_deg=float(np.median(tdir)) if len(tdir) else float("nan"),
                f1_median=float(np.median(f1)) if len(f1) else float("nan"),
                f1_mean=float(np.mean(f1)) if len(f1) else float("nan"),
                from_floor_median_deg=(float(np.median(from_floor)) if len(from_floor)
                                       else float("nan")),
                ms_per_problem=float(np.mean(times) * 1e3))


FLOOR = "gem_jax refine of the true inliers from the truth"


def matched_rows(args, floor_fn, est_fn, have_poselib, lead=True):
    """gem_jax (``est_fn``, its threshold ``--matched-threshold-px``) and PoseLib on
    ``--matched-trials`` problems of ``gem_jax.sim.make_matched_problem`` at its
    defaults (the same camera in both frames, pinhole f = 800 px): one row each, with
    the floor's (None on the processes but the first, which only share gem_jax's call)."""
    keys = jax.random.split(jax.random.key(args.seed + 3), args.matched_trials)
    probs = jax.jit(jax.vmap(lambda k: sim.make_matched_problem(
        k, num_points=args.matched_points)))(keys)
    skeys = jax.random.split(jax.random.key(args.seed + 4), args.matched_trials)
    x = T.best_of(lambda: on_processes(est_fn, probs.lines1, probs.lines2, probs.origins1,
                                       probs.origins2, skeys), args.repeats)
    if not lead:
        return None
    est = x.out
    floor = floor_fn(probs.lines1, probs.lines2, probs.origins1, probs.origins2,
                     probs.inliers.astype(probs.lines1.dtype), probs.R, probs.t)
    fl = np.asarray(jax.vmap(sim.rotation_error_deg)(floor.R, probs.R))
    gt = np.asarray(probs.inliers)

    def row(name, R, solved, inl, times, samples=None):
        re = np.asarray(jax.vmap(sim.rotation_error_deg)(jnp.asarray(R), probs.R))
        ok = solved & np.isfinite(re)
        r = dict(method=name, problems=args.matched_trials,
                 success=float(np.mean(ok & (re < 1.0))),
                 rot_median_deg=float(np.median(re[ok])), rot_mean_deg=float(np.mean(re[ok])),
                 rot_p90_deg=float(np.percentile(re[ok], 90)), rot_max_deg=float(np.max(re[ok])),
                 over_twice_floor=float(np.mean(~ok | (re > 2 * fl))),
                 f1_median=float(np.median([inlier_f1(a, b) for a, b in zip(inl, gt)])),
                 ms_per_problem=float(np.mean(times) * 1e3))
        if samples is not None:
            r["mean_samples"] = float(np.mean(samples))
        return r

    rows = [row(FLOOR, np.asarray(floor.R), np.ones(len(fl), bool), gt, [np.nan]),
            row("gem_jax", np.asarray(est.R), gj.result_names(est.result) == "successful",
                np.asarray(est.inliers), [x.best / args.matched_trials], est.samples)]
    if have_poselib:
        pbs = [jax.tree_util.tree_map(lambda a: np.asarray(a[i]), probs)
               for i in range(args.matched_trials)]
        calls = [poselib_robust(dict(cam1=pb.cam1, cam2=pb.cam2, centers=pb.rig.centers,
                                     rotations=pb.rig.rotations), args.matched_threshold_px,
                                (pb.pixels1, pb.pixels2)) for pb in pbs]
        timed = T.per_call(calls, args.repeats)
        outs = [c.result(t.out) for c, t in zip(calls, timed)]
        rows.append(row("PoseLib", np.stack([o[0] for o in outs]), np.ones(len(outs), bool),
                        np.stack([o[2] for o in outs]), [t.best for t in timed]))
    return rows


def matched_table(rows):
    """The matched problems' table (``matched_rows``)."""
    fl = rows[0]["rot_median_deg"]
    return "\n".join(
        ["| method | success | rot. median (deg) | rot. median / floor | rot. mean (deg) | "
         "rot. p90 (deg) | rot. max (deg) | share above twice the floor | inlier F1 median | "
         "mean samples | ms per problem |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        + [f"| {r['method']} | {r['success']:.3f} | {r['rot_median_deg']:.4f} | "
           f"{r['rot_median_deg'] / fl:.3f} | {r['rot_mean_deg']:.4f} | "
           f"{r['rot_p90_deg']:.4f} | {r['rot_max_deg']:.4f} | {r['over_twice_floor']:.3f} | "
           f"{r['f1_median']:.3f} | {r.get('mean_samples', float('nan')):.0f} | "
           f"{r['ms_per_problem']:.3f} |" for r in rows]).replace("nan |", "– |")


def main(argv=None):
    args = parse_args(argv)
    init_distributed(args)
    lead = jax.process_index() == 0  # with several processes, process 0 writes
    dtype = jnp.dtype(args.dtype)
    if dtype == jnp.float64:
        jax.config.update("jax_enable_x64", True)
    thr = args.threshold_px / FOCAL

    def robust_fn(loss):
        kw = loss_kwargs(loss, args.loss_scale)
        return jax.jit(gj.batched(lambda a, b, o1, o2, k: gj.estimate_relative_pose_robust(
            a, b, threshold=thr, origins1=o1, origins2=o2, key=k, throw=False, **kw)))

    est_fns = {loss: robust_fn(loss) for loss in args.losses}
    mthr = args.matched_threshold_px / FOCAL
    matched_fn = jax.jit(gj.batched(lambda a, b, o1, o2, k: gj.estimate_relative_pose_robust(
        a, b, threshold=mthr, origins1=o1, origins2=o2, key=k, throw=False,
        **loss_kwargs(args.losses[0], args.loss_scale))))
    guided_fn = jax.jit(gj.batched(lambda a, b, o1, o2, k, sw: gj.estimate_relative_pose_robust(
        a, b, threshold=thr, origins1=o1, origins2=o2, key=k, sample_weights=sw, throw=False,
        **loss_kwargs(args.losses[0], args.loss_scale))))
    # The floor: least squares on the true inliers from the true pose.
    floor_fn = jax.jit(gj.batched(lambda a, b, o1, o2, w, R, t: gj.refine(
        a, b, R, t, w, origins1=o1, origins2=o2, throw=False)))
    angle = jax.jit(jax.vmap(sim.rotation_error_deg))
    have_poselib = poselib_available()
    try:
        import pycolmap  # noqa: F401
        have_colmap = True
    except ImportError:
        have_colmap = False
    rows = []
    print(f"devices: {jax.devices()}, dtype {args.dtype}, mode {args.mode}, "
          f"{args.points} points, {args.noise_px} px noise, threshold {args.threshold_px} px"
          + ("" if args.straight is None else f", straight motion of {args.straight} m")
          + (f", rotation {args.rotation_rad} rad" if args.rotation_rad else ""))
    ckpt = Checkpoint(args)  # unit li: outlier level li
    for li, frac in enumerate(args.fractions):
        found, saved = ckpt.load(li)
        if found:
            if lead:
                rows += saved
                print(f"  {frac:4.2f}: kept from {ckpt.path(li)}", flush=True)
            continue
        first_row = len(rows)
        probs, skeys = level_problems(args, li, frac, dtype)
        a = (probs.lines1, probs.lines2, probs.origins1, probs.origins2, skeys)
        ests = {}
        for loss, est_fn in est_fns.items():
            x = T.best_of(lambda: on_processes(est_fn, *a), args.repeats)
            ests[loss] = (x.out, x.best / args.trials, x.first)
        if args.guided:
            score = level_scores(args, li, probs, dtype)
            x = T.best_of(lambda: on_processes(guided_fn, *a, score), args.repeats)
            guided = (x.out, x.best / args.trials, x.first)
        if not lead:
            continue
        floor = floor_fn(probs.lines1, probs.lines2, probs.origins1, probs.origins2,
                         probs.inliers.astype(dtype), probs.R, probs.t)
        gt = np.asarray(probs.inliers)
        rows.append(_row(FLOOR, frac, np.asarray(angle(floor.R, probs.R)),
                         np.asarray(jnp.linalg.norm(floor.t - probs.t, axis=1)), [], [np.nan],
                         args.trials, from_floor=np.zeros(args.trials)))
        for loss in list(ests)[1:]:  # the other losses: gem_jax's figures only
            est, dt, _ = ests[loss]
            solved = gj.result_names(est.result) == "successful"
            re = np.asarray(angle(est.R, probs.R))
            rows.append(_row(loss_name(loss), frac, re[solved],
                             np.asarray(jnp.linalg.norm(est.t - probs.t, axis=1))[solved],
                             [inlier_f1(np.asarray(est.inliers)[i], gt[i])
                              for i in range(args.trials)], [dt], args.trials,
                             from_floor=np.asarray(angle(est.R, floor.R))[solved]))
        est, dt, first = ests[args.losses[0]]
        re = np.asarray(jax.vmap(sim.rotation_error_deg)(est.R, probs.R))
        te = np.asarray(jnp.linalg.norm(est.t - probs.t, axis=1))
        td = np.asarray([_direction_deg(a, b) for a, b in zip(np.asarray(est.t), np.asarray(probs.t))])
        gt = np.asarray(probs.inliers)
        inl = np.asarray(est.inliers)
        solved = gj.result_names(est.result) == "successful"
        f1 = [inlier_f1(inl[i], gt[i]) for i in range(args.trials)]
        ff = np.asarray(angle(est.R, floor.R))
        name = loss_name(args.losses[0])
        rows.append(_row(name, frac, re[solved], te[solved], np.asarray(f1), [dt],
                         args.trials, td[solved], ff[solved]))
        rows[-1]["first_call_s"] = first  # includes the compilation on the first level
        rows[-1]["codes_not_successful"] = int(np.sum(~solved))
        rows[-1]["success_any_code"] = float(np.mean(re < 1.0))
        rows[-1]["mean_samples"] = float(np.mean(est.samples))
        # Metric scale not fixed by the inliers: t is then a unit direction.
        rows[-1]["scale_observable"] = float(np.mean(np.asarray(est.scale_observable)[solved]))
        if args.guided:
            g, gdt, gfirst = guided
            gsolved = gj.result_names(g.result) == "successful"
            gre = np.asarray(angle(g.R, probs.R))
            gte = np.asarray(jnp.linalg.norm(g.t - probs.t, axis=1))
            gtd = np.asarray([_direction_deg(a, b) for a, b in zip(np.asarray(g.t),
                                                                   np.asarray(probs.t))])
            ginl = np.asarray(g.inliers)
            rows.append(_row(f"{name}, score-guided", frac, gre[gsolved], gte[gsolved],
                             np.asarray([inlier_f1(ginl[i], gt[i]) for i in range(args.trials)]),
                             [gdt], args.trials, gtd[gsolved],
                             np.asarray(angle(g.R, floor.R))[gsolved]))
            rows[-1]["first_call_s"] = gfirst
            rows[-1]["codes_not_successful"] = int(np.sum(~gsolved))
            rows[-1]["success_any_code"] = float(np.mean(gre < 1.0))
            rows[-1]["scale_observable"] = float(np.mean(np.asarray(g.scale_observable)[gsolved]))
            rows[-1]["mean_samples"] = float(np.mean(g.samples))
            rows[-1]["score_auroc"] = float(np.mean(jax.vmap(sim.auroc)(score, probs.inliers)))
            rows[-1]["samples_vs_uniform"] = float(np.mean(g.samples) / np.mean(est.samples))
        # The peers on the first problems of the same set; gem_jax's figures there too.
        probs_np = camera_bearings(jax.tree_util.tree_map(lambda x: x[: args.peer_trials], probs))
        sub = slice(0, args.peer_trials)
        if args.peer_trials > 0:
            rows.append(_row(f"{name} (first {args.peer_trials})", frac,
                             re[sub][solved[sub]], te[sub][solved[sub]], np.asarray(f1)[sub],
                             [dt], args.peer_trials, td[sub][solved[sub]],
                             ff[sub][solved[sub]]))
        for name, fn, n_peer, have in (("PoseLib", poselib_robust, args.peer_trials, have_poselib),
                                       ("pycolmap", colmap_robust, args.colmap_trials, have_colmap)):
            if not have or n_peer <= 0:
                continue
            rr, tt, tdp, ffp, fl = [], [], [], [], []
            # Every problem it can run (PoseLib's sampler loops forever on some), its
            # calls round-robin; a call's time counts whether or not it found a pose.
            made = [fn(pb, args.threshold_px) for pb in probs_np[:n_peer]]
            calls = [(i, c) for i, c in enumerate(made) if c is not None]
            timed = T.per_call([c for _, c in calls], args.repeats)
            times = [x.best for x in timed]
            for (i, c), x in zip(calls, timed):
                out = c.result(x.out)
                if out is None:
                    continue
                R, t, pinl = out
                rr.append(float(sim.rotation_error_deg(jnp.asarray(R), probs.R[i])))
                tt.append(float(np.linalg.norm(t - np.asarray(probs.t[i]))))
                tdp.append(_direction_deg(t, np.asarray(probs.t[i])))
                ffp.append(inlier_f1(pinl, gt[i]))
                fl.append(float(sim.rotation_error_deg(jnp.asarray(R), floor.R[i])))
            rows.append(_row(name, frac, rr, tt, np.asarray(ffp), times, n_peer, tdp, fl))
        ckpt.save(li, rows[first_row:])
        for r in rows[-4:]:
            if r["outliers"] == frac:
                print(f"  {frac:4.2f} {r['method']:>22s}: success {r['success']:.3f}, median rot "
                      f"{r['rot_median_deg']:.4f} deg (p90 {r['rot_p90_deg']:.4f}), median t "
                      f"{r['t_median']:.4f} m (direction {r['t_dir_median_deg']:.3f} deg), F1 {r['f1_median']:.3f} (mean {r['f1_mean']:.3f}), "
                      f"{r['ms_per_problem']:.3f} ms/problem"
                      + (f", {r['codes_not_successful']} result codes not successful (success "
                         f"counting their poses: {r['success_any_code']:.3f}), mean samples "
                         f"{r['mean_samples']:.0f}, scale observable "
                         f"{r['scale_observable']:.3f}" if "mean_samples" in r else ""), flush=True)
    matched = []
    if args.matched_trials > 0:
        found, saved = ckpt.load(len(args.fractions))
        if found:
            matched = saved or []
        else:
            matched = matched_rows(args, floor_fn, matched_fn, have_poselib, lead)
            ckpt.save(len(args.fractions), matched)
    floors = {r["outliers"]: r["rot_median_deg"] for r in rows if r["method"] == FLOOR}
    table = "\n".join(
        ["| outliers | method | success | rot. median (deg) | rot. median / floor | from the "
         "floor, median (deg) | rot. p90 (deg) | t median (m) | t direction median (deg) | "
         "inlier F1 median / mean | ms per problem |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
        + [f"| {r['outliers']:.0%} | {r['method']} | {r['success']:.3f} | "
           f"{r['rot_median_deg']:.4f} | {r['rot_median_deg'] / floors[r['outliers']]:.3f} | "
           f"{r.get('from_floor_median_deg', float('nan')):.4f} | "
           f"{r['rot_p90_deg']:.4f} | {r['t_median']:.4f} | "
           f"{r['t_dir_median_deg']:.3f} | "
           f"{r['f1_median']:.3f} / {r['f1_mean']:.3f} | {r['ms_per_problem']:.3f} |"
           for r in rows]).replace("nan |", "– |").replace("nan / –", "–")
    if not lead:
        outputs_written()
        return
    print("\n" + table)
    out_file = os.path.join(args.out, "run.json")
    atomic_write(out_file, json.dumps(dict(args=vars(args), versions=versions(),
                                           devices=str(jax.devices()), rows=rows), indent=1))
    print(f"wrote {out_file}")
    intro = (
        f"LO-RANSAC with wrong matches: `gem_jax.estimate_relative_pose_robust` against "
        f"PoseLib's `estimate_generalized_relative_pose` (5+1 minimal solver, default "
        f"options, `max_epipolar_error` = the threshold) and pycolmap's "
        f"`estimate_generalized_relative_pose` (generalized 6-point solver, no nonlinear "
        f"refinement) on the same problems in the same run. OpenGV's non-central protocol "
        f"(`gem_jax.sim`): 4 cameras at 0.5 m, 120° field of view, {args.points} "
        f"{args.mode.replace('_', ' ')} correspondences, {args.noise_px:g} px uniform noise "
        f"of an 800 px camera; a fraction of the frame-2 bearings replaced by random pixels "
        f"of the same camera. Every method: threshold {args.threshold_px:g} px of Sampson "
        f"error (gem_jax: {args.threshold_px:g}/800 rad). {args.trials} problems per level "
        f"for gem_jax, the first {args.peer_trials} for PoseLib and the first "
        f"{args.colmap_trials} for pycolmap (seconds per call; few problems, not a "
        f"statistic), and gem_jax's figures on PoseLib's problems too. Success: rotation "
        f"error < 1° and a successful result code. Time: gem_jax per problem from a "
        f"batched call over all problems (`gem_jax.batched` with its default chunking, "
        f"all devices), the peers per call on one core (a call that finds no pose "
        "counted too). " + T.protocol(args.repeats, "mean")
        + " `t direction`: the angle between the estimated and the true `t`. "
        "The floor: gem_jax's least-squares `refine` of the true inliers started from the "
        "true pose; `from the floor`: the angle between a method's rotation and the "
        "floor's, problem by problem.")
    sections = [("Results", table)]
    guided_rows = [r for r in rows if r["method"].endswith("score-guided")]
    if guided_rows:
        uniform = {r["outliers"]: r for r in rows if r["method"] == loss_name(args.losses[0])}
        lines = ["| outliers | score AUROC (mean per problem) | mean samples, uniform | "
                 "mean samples, guided | guided / uniform | success, uniform | "
                 "success, guided | target: ≤ 0.5 × the samples, no lower success |",
                 "|---|---|---|---|---|---|---|---|"]
        for r in guided_rows:
            u = uniform[r["outliers"]]
            ok = r["samples_vs_uniform"] <= 0.5 and r["success"] >= u["success"]
            lines.append(f"| {r['outliers']:.0%} | {r['score_auroc']:.3f} | "
                         f"{u['mean_samples']:.0f} | {r['mean_samples']:.0f} | "
                         f"{r['samples_vs_uniform']:.3f} | {u['success']:.3f} | "
                         f"{r['success']:.3f} | {'met' if ok else 'missed'} |")
        sections.append(("Guided sampling", (
            "The same problems and sampler keys with `sample_weights` = a score per match: "
            "the sigmoid of a normal logit of standard deviation 1 and mean "
            f"±{SCORE_SHIFT:g} for right / wrong matches (the AUROC below is measured). "
            "The target applies at 70 % wrong matches.\n\n" + "\n".join(lines))))
    if matched:
        print("\n" + matched_table(matched))
        sections.append(("A matcher's problems", (
            f"{args.matched_trials} problems of `gem_jax.sim.make_matched_problem` at its "
            f"defaults, {args.matched_points} matches each: half of the wrong matches "
            "structured (a moving object, repeated structure, the vehicle's body), the "
            "noise three times larger in one camera and growing towards the image border. "
            f"Threshold {args.matched_threshold_px:g} px for both (gem_jax: "
            f"{args.matched_threshold_px:g}/800 rad); PoseLib with default options and "
            "seed 0, the same timing protocol as above. `share above twice the floor`: "
            "the problems whose rotation error is more than twice the floor's (or that "
            "failed).\n\n" + matched_table(matched))))
    write_page("robust_benchmark", "Robust estimation", intro, sections,
               dict(rows=rows, matched=matched, config=vars(args)), page_dir=args.page_dir,
               argv=[__file__, *args.argv])
    outputs_written()


if __name__ == "__main__":
    main()

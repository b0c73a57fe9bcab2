"""Noise sweep: constrained against unconstrained linear estimates, refinement, and
PoseLib's refinement as a peer, on OpenGV's non-central protocol (gem_jax.sim).

Every method sees the same problems. Each batch of trials is one jitted call of
``gem_jax.batched`` (chunks of 32 problems, split across all JAX devices; on CPU one
host device per core). Failures are counted from the result codes, never fatal.
Timings by the protocol of every page (``_timing.py``: the best of --repeats calls after
the first). Writes only to --out (default results/noise_sweep/): trials.csv (per trial,
with each result code's name), summary.md, rotation.png / translation.png, run.json
(configuration, seed, versions, device, timings). With --page-dir DIR also the
benchmark page: DIR/noise_sweep.md, its JSON and its plots (noise_sweep_rotation.png,
noise_sweep_translation.png).

    python experiments/noise_sweep.py                 # the default sweep: results/ only
    python experiments/noise_sweep.py --trials 200 --noise-levels 0.5 1 2
    python experiments/noise_sweep.py --page-dir docs/benchmarks   # the published page
"""

import argparse
import csv
import io
import json
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _common import use_all_cpu_cores  # noqa: E402

use_all_cpu_cores()  # before JAX starts its backend

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import gem_jax as gj  # noqa: E402

import _common as C  # noqa: E402
import _timing as T  # noqa: E402
from _checkpoint import Checkpoint, add_resume_argument, run_key  # noqa: E402
from _report import (  # noqa: E402
    parse, add_out_argument, add_page_argument, atomic_write, page_paths, versions, write_page,
)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="gem_jax noise sweep")
    ap.add_argument("--noise-levels", type=float, nargs="+",
                    default=[0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0],
                    help="noise levels in pixels (focal 800 px)")
    ap.add_argument("--trials", type=int, default=1000, help="trials per noise level")
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--mode", default="locally_central",
                    choices=["locally_central", "cross_camera", "mixed"])
    ap.add_argument("--rig", default="multi", choices=["multi", "axial", "central", "generic"])
    ap.add_argument("--fov-deg", type=float, default=120.0,
                    help="field of view in degrees (0: OpenGV's all-direction shell)")
    ap.add_argument("--outlier-fraction", type=float, default=0.0)
    ap.add_argument("--robust-threshold-px", type=float, default=None,
                    help="inlier threshold of the 'robust' method (default: max(2, 3 × noise) px)")
    ap.add_argument("--noise", default="uniform", choices=["uniform", "gaussian"])
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", nargs="+",
                    default=["linear", "constrained", "constrained_algebraic",
                             "refined_geometric", "poselib"],
                    help="constrained: the normalized objective (default of "
                         "constrained_17pt); constrained_algebraic: the plain one; "
                         "refined_algebraic (not by default) refines the plain algebraic "
                         "cost and so reaches constrained_algebraic's minimum")
    ap.add_argument("--poselib-trials", type=int, default=None,
                    help="trials per level for PoseLib (default: all)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="k of the protocol (_timing.py) of the timings: the best of k "
                         "calls after a warm-up (gem_jax: each level's batched call; "
                         "PoseLib: each problem's call)")
    add_out_argument(ap, "noise_sweep")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                    help="a progress bar (tqdm)")
    add_resume_argument(ap, "noise levels")
    add_page_argument(ap)
    C.add_distributed_arguments(ap)
    return parse(ap, argv)


def t_scale(t_est, t_true):
    """``‖t‖ / ‖t_true‖`` per trial: below 1 where an estimate shrinks the baseline."""
    return (np.linalg.norm(np.asarray(t_est), axis=-1)
            / np.linalg.norm(np.asarray(t_true), axis=-1))


def summarize(rows, methods, levels, metric=True):
    """Median / mean / 90th percentile of the errors of successful trials and the
    failure rate, per method and level. With ``metric`` (a non-central rig) the
    translation errors and scales are over the successes that have a metric scale;
    those that return only the direction of ``t`` (``scale_observable`` False) are
    counted as ``direction_only``."""
    table = []
    for m in methods:
        for lv in levels:
            sel = [r for r in rows if r["method"] == m and r["noise_px"] == lv]
            if not sel:
                continue
            ok = [r for r in sel if r["result"] == "successful"]
            re = np.array([r["rot_err_deg"] for r in ok])
            ok_t = [r for r in ok if r["scale_observable"] or not metric]
            te = np.array([r["t_err"] for r in ok_t])
            ts = np.array([r["t_scale"] for r in ok_t])
            stat = lambda a, f: float(f(a)) if a.size else float("nan")
            table.append(dict(
                method=m, noise_px=lv, trials=len(sel), failures=len(sel) - len(ok),
                failure_rate=(len(sel) - len(ok)) / len(sel),
                direction_only=sum(not r["scale_observable"] for r in ok),
                rot_median=stat(re, np.median), rot_mean=stat(re, np.mean),
                rot_p90=stat(re, lambda a: np.percentile(a, 90)),
                t_median=stat(te, np.median), t_mean=stat(te, np.mean),
                t_p90=stat(te, lambda a: np.percentile(a, 90)),
                t_scale_median=stat(ts, np.median),
            ))
    return table


def markdown(table, note):
    lines = [note, "",
             "| method | noise (px) | rot. median (deg) | rot. mean | rot. p90 | t median (m) | t mean | t p90 | ‖t‖/‖t_true‖ median | failures | direction only |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        lines.append(
            f"| {r['method']} | {r['noise_px']:g} | {r['rot_median']:.4g} | {r['rot_mean']:.4g} | "
            f"{r['rot_p90']:.4g} | {r['t_median']:.4g} | {r['t_mean']:.4g} | {r['t_p90']:.4g} | "
            f"{r['t_scale_median']:.3f} | "
            f"{r['failures']}/{r['trials']} | {r['direction_only']} |")
    return "\n".join(lines) + "\n"


def plot(table, methods, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for key, label, fname in [("rot_median", "median rotation error (deg)", "rotation.png"),
                              ("t_median", "median translation error (m)", "translation.png")]:
        fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=90)
        for m in methods:
            rs = [r for r in table if r["method"] == m and r["noise_px"] > 0]
            if rs:
                ax.plot([r["noise_px"] for r in rs], [r[key] for r in rs], marker="o", ms=3, label=m)
        ax.set_yscale("log")
        ax.set_xlabel("noise (px, focal 800 px)")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = os.path.join(out, fname)
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    return paths


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total, disabled):
    """A tqdm bar over levels × methods (a silent stand-in without tqdm)."""
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar()
    return tqdm(total=total, disable=disabled, desc="sweep")


def run(args):
    C.init_distributed(args)
    jax.config.update("jax_enable_x64", args.dtype == "float64")
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    os.makedirs(args.out, exist_ok=True)
    problem_kwargs = dict(num_points=args.points, num_cameras=args.cameras, mode=args.mode,
                          rig=args.rig, fov_deg=args.fov_deg or None,
                          outlier_fraction=args.outlier_fraction, noise=args.noise, dtype=dtype)
    gen = C.make_problems_fn(problem_kwargs)
    errs = C.errors_fn()
    jax_methods = [m for m in args.methods if m in C.METHODS]
    want_poselib = "poselib" in args.methods
    have_poselib = want_poselib and C.poselib_available()
    fns = {m: C.batched_method(m) for m in jax_methods}
    if have_poselib and "constrained" not in fns:
        fns["constrained"] = C.batched_method("constrained")
    total = len(args.noise_levels) * (len(jax_methods) + int(have_poselib))
    bar = _progress(total, not args.progress)
    # Per method: the first call (the first level's: compile and run), and the sum over
    # the levels of the best of --repeats batched calls after it (compiled code only),
    # with the problems they solved.
    rows, timings = [], {m: {"compile_and_first_s": None, "run_s": 0.0, "problems": 0}
                         for m in fns}
    if have_poselib:
        timings["poselib"] = {"solver_s": 0.0}  # the sum of its problems' best calls
    t_start = time.perf_counter()
    ckpt = Checkpoint(args, run_key(args, ignore=("progress",)))  # unit li: noise level li
    lead = jax.process_index() == 0  # with several processes, process 0 writes
    for li, lv in enumerate(args.noise_levels):
        found, done = ckpt.load(li)
        if found:  # --resume: this level is on disk from an earlier run
            if lead:
                rows += done
                bar.update(len(jax_methods) + int(have_poselib))
            continue
        first_row = len(rows)
        keys, padded = C.shard_keys(args.seed, li, args.trials)
        probs = jax.block_until_ready(gen(keys, jnp.asarray(lv, dtype)))
        results = {}
        thr_px = args.robust_threshold_px or max(2.0, 3.0 * lv)
        thr = jnp.full(probs.lines1.shape[:1], thr_px / 800.0, dtype)  # sim's focal: 800 px
        share = (probs.lines1, probs.lines2, probs.origins1, probs.origins2, thr)
        if args.num_processes > 1:  # this process's problems (round-robin)
            idx = gj.process_indices(padded)
            share = tuple(jnp.asarray(np.asarray(x)[idx]) for x in share)
        for m, f in fns.items():
            best, first, est = T.best_of(lambda: f(*share), args.repeats)
            if timings[m]["compile_and_first_s"] is None:
                timings[m]["compile_and_first_s"] = first
            timings[m]["run_s"] += best
            timings[m]["problems"] += args.trials
            if args.num_processes > 1:
                est = gj.gather_to_process_zero(est, padded)
            results[m] = est
            if m in jax_methods:
                bar.update(1)
        if not lead:
            continue
        for m in jax_methods:
            est = results[m]
            re, ta, tr, tang = (np.asarray(a) for a in errs(est.R, est.t, probs.R, probs.t))
            names = gj.result_names(est.result)
            steps = np.asarray(est.steps)
            obs = np.asarray(est.scale_observable)
            scale = t_scale(est.t, probs.t)
            for i in range(args.trials):
                rows.append(dict(noise_px=lv, trial=i, method=m, rot_err_deg=float(re[i]),
                                 t_err=float(ta[i]), t_err_rel=float(tr[i]),
                                 t_err_ang_deg=float(tang[i]), t_scale=float(scale[i]),
                                 result=str(names[i]), steps=int(steps[i]),
                                 scale_observable=bool(obs[i])))
        if have_poselib:
            con = results["constrained"]
            n_pl = min(args.trials, args.poselib_trials or args.trials)
            host = C.camera_bearings(jax.tree_util.tree_map(lambda a: np.asarray(a)[:n_pl], probs))
            R0, t0_, Rg, tg = (np.asarray(a) for a in (con.R, con.t, probs.R, probs.t))
            ok0 = gj.result_names(con.result) == "successful"
            # Not run: no valid start, or a ray behind its camera (pinhole input).
            run_on = [i for i in range(n_pl) if ok0[i] and np.all(host[i]["f1"][:, 2] > 0)
                      and np.all(host[i]["f2"][:, 2] > 0)]
            calls = {i: C.poselib_refine_call(host[i], R0[i], t0_[i]) for i in run_on}
            timed = dict(zip(calls, T.per_call(list(calls.values()), args.repeats)))
            timings["poselib"]["solver_s"] += sum(x.best for x in timed.values())
            timings["poselib"]["problems"] = timings["poselib"].get("problems", 0) + len(timed)
            Rp, tp, outcome = [], [], []
            for i in range(n_pl):
                if i not in timed:
                    Rp.append(np.full((3, 3), np.nan)); tp.append(np.full(3, np.nan))
                    outcome.append("not_run")
                    continue
                R_, t_ = calls[i].result(timed[i].out)
                ok = np.all(np.isfinite(R_)) and np.all(np.isfinite(t_))
                Rp.append(R_); tp.append(t_); outcome.append("successful" if ok else "not_finite")
            re, ta, tr, tang = (np.asarray(a) for a in errs(jnp.asarray(np.stack(Rp), dtype),
                                                             jnp.asarray(np.stack(tp), dtype),
                                                             jnp.asarray(Rg[:n_pl]), jnp.asarray(tg[:n_pl])))
            scale = t_scale(np.stack(tp), tg[:n_pl])
            for i in range(n_pl):
                rows.append(dict(noise_px=lv, trial=i, method="poselib", rot_err_deg=float(re[i]),
                                 t_err=float(ta[i]), t_err_rel=float(tr[i]),
                                 t_err_ang_deg=float(tang[i]), t_scale=float(scale[i]),
                                 result=outcome[i], steps=-1, scale_observable=True))
            bar.update(1)
        ckpt.save(li, rows[first_row:])
    bar.close()
    if jax.process_index() != 0:
        gj.broadcast_from_process_zero(None)  # wait for process 0's outputs, then exit
        return None
    wall = time.perf_counter() - t_start
    methods_out = jax_methods + (["poselib"] if have_poselib else [])
    table = summarize(rows, methods_out, args.noise_levels, metric=args.rig != "central")
    scale_note = ("metric scale of t is unobservable (central rig): translation errors "
                  "compare unit directions" if args.rig == "central" else
                  "non-central rig: the metric scale of t is observable")
    note = (f"{args.trials} trials per level, {args.points} points, {args.cameras} cameras, "
            f"{args.rig} rig, {args.mode}, field of view {args.fov_deg or 'all directions'} deg, "
            f"{args.noise} noise, outliers {args.outlier_fraction}, {args.dtype}, seed {args.seed}; "
            f"{scale_note}. Errors over successful trials (translation: over those with a "
            f"metric scale; 'direction only': successes that return the direction of t "
            f"only); failures counted from result codes."
            + ("" if have_poselib or not want_poselib else " PoseLib not installed: skipped."))
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write(os.path.join(args.out, "trials.csv"), buf.getvalue())
    md_text = markdown(table, note)
    atomic_write(os.path.join(args.out, "summary.md"), md_text)
    pngs = plot(table, methods_out, args.out)
    for m, t in timings.items():  # per problem, over the levels computed in this run
        key = "solver" if m == "poselib" else "run"
        us = t[f"{key}_s"] / max(1, t.get("problems", 0)) * 1e6
        t["solver_per_problem_us" if m == "poselib" else "per_problem_us_after_compile"] = us
    meta = dict(config=vars(args), versions=versions(),
                devices=[str(d) for d in jax.devices()], backend=jax.default_backend(),
                platform=platform.platform(), wall_time_s=wall, timings=timings,
                summary=table, files=["trials.csv", "summary.md"] + [os.path.basename(p) for p in pngs])
    atomic_write(os.path.join(args.out, "run.json"), json.dumps(meta, indent=2, default=str))
    _page(args, table, md_text, pngs, timings, wall)
    if args.num_processes > 1:
        gj.broadcast_from_process_zero(b"written")
    print(md_text)
    print(f"wall time {wall:.1f} s on {len(jax.devices())} {jax.default_backend()} device(s); "
          f"outputs in {args.out}")
    return meta


def _page(args, table, md_text, pngs, timings, wall):
    """With ``--page-dir DIR``: ``DIR/noise_sweep.md`` (with the plots beside it) and its
    JSON; without it nothing (the plots stay in ``--out``)."""
    import shutil

    if not args.page_dir:
        return
    folder = os.path.dirname(page_paths("noise_sweep", args.page_dir)[0])
    os.makedirs(folder, exist_ok=True)
    for p in pngs:
        shutil.copyfile(p, os.path.join(folder, "noise_sweep_" + os.path.basename(p)))
    intro = (
        "Constrained against unconstrained linear estimates, the geometric refinement and "
        "PoseLib's refinement (`refine_generalized_relative_pose`, started from the same "
        "constrained estimate) on OpenGV's non-central protocol (`gem_jax.sim`): every "
        "method sees the same problems. Rotation errors in degrees, translation errors in "
        "metres; medians and means over the trials with a successful result code. PoseLib "
        "takes pinhole points, so trials with a ray behind its camera are counted as its "
        "failures. Per-trial rows: `results/noise_sweep/trials.csv`. "
        + T.protocol(args.repeats, "mean"))
    figures = ("![median rotation error against noise](noise_sweep_rotation.png)\n\n"
               "![median translation error against noise](noise_sweep_translation.png)")
    timing = "\n".join(
        ["| method | compile and first call (s) | µs per problem |",
         "|---|---|---|"]
        + [f"| {m} | {t.get('compile_and_first_s') or float('nan'):.1f} | "
           f"{t.get('per_problem_us_after_compile', t.get('solver_per_problem_us', float('nan'))):.1f} |"
           for m, t in timings.items()]
        + ["", f"gem_jax: each level's batched call (the best of {args.repeats} after the "
               f"first), divided by its problems, the mean over the levels; PoseLib: its "
               f"solver call per problem (the best of {args.repeats} after the first), the "
               f"mean over the problems it ran on. Wall time of the sweep: {wall:.1f} s."])
    write_page("noise_sweep", "Noise sweep", intro,
               [("Results", md_text), ("Figures", figures), ("Timings", timing)],
               dict(summary=table, timings=timings, wall_time_s=wall,
                    config={k: v for k, v in vars(args).items() if k != 'argv'}),
               page_dir=args.page_dir,
               argv=[__file__, *args.argv])


if __name__ == "__main__":
    run(parse_args())

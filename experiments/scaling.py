"""Scaling: the noise sweep on one and on two processes (``jax.distributed`` on
127.0.0.1, one device each), the cost of one problem as the number of correspondences
grows (time and peak memory, PoseLib in the same run), and the cost of a frame pair
with no true match (every match wrong) against PoseLib's on the same pair.

    python experiments/scaling.py                      # writes docs/benchmarks/scaling.md
    python experiments/scaling.py --sizes 1000 10000 --no-processes

Each measurement runs in a fresh process (``sys.executable``), so that its peak memory
(``ru_maxrss``) and its compile time are its own.
"""

import argparse
import csv
import json
import os
import shlex
import socket
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import _timing as T  # noqa: E402
from _report import add_page_argument, parse, write_page  # noqa: E402

# One problem of N correspondences through one estimator, in a fresh interpreter, by
# the protocol (_timing.py): the compile and first call, then the best of `repeats`
# calls; peak memory (before PoseLib runs); and PoseLib's call on the same problem by
# the same protocol, its calls and gem_jax's taking turns (refinement from the same
# start for the pipeline, LO-RANSAC for the robust estimator).
_ONE = r"""
import json, resource, sys, time
sys.path.insert(0, {here!r})
import _common as C
import _timing as T
C.use_all_cpu_cores()
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
import gem_jax as gj
import robust_benchmark as RB
stage, n, frac, repeats, mode = {stage!r}, {n}, {frac}, {repeats}, {mode!r}
p = gj.sim.make_problem(jax.random.key(0), num_points=n, noise_px=1.0, fov_deg=120.0,
                        outlier_fraction=frac, mode=mode)
thr = 2.0 / 800.0
if stage == "pipeline":
    f = lambda: gj.estimate_relative_pose(p.lines1, p.lines2, origins1=p.origins1,
                                          origins2=p.origins2, throw=False)
else:
    f = lambda: gj.estimate_relative_pose_robust(
        p.lines1, p.lines2, threshold=thr, origins1=p.origins1, origins2=p.origins2,
        key=jax.random.key(1), throw=False)
t0 = time.perf_counter()
est = jax.block_until_ready(f())  # the compile and first call
first = time.perf_counter() - t0
peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
call = None
if C.poselib_available():
    host = C.camera_bearings(jax.tree_util.tree_map(lambda a: np.asarray(a)[None], p))[0]
    if stage == "pipeline":
        con = gj.constrained_17pt(p.lines1, p.lines2, throw=False)
        if np.all(host["f1"][:, 2] > 0) and np.all(host["f2"][:, 2] > 0):
            call = C.poselib_refine_call(host, np.asarray(con.R), np.asarray(con.t))
    else:
        call = RB.poselib_robust(host, 2.0)
# gem_jax's calls and PoseLib's taking turns (the protocol's rounds).
timed = T.per_call([f] + ([] if call is None else [call]), repeats)
out = dict(stage=stage, n=n, outliers=frac, first_s=first, best_ms=timed[0].best * 1e3,
           result=str(gj.result_names(est.result)),
           rot_err_deg=float(gj.sim.rotation_error_deg(est.R, p.R)),
           samples=int(getattr(est, "samples", 0)),
           camera_pairs=len(set(zip(np.asarray(p.cam1).tolist(), np.asarray(p.cam2).tolist()))),
           peak_mb=peak_mb)
if C.poselib_available():
    pl = None if call is None else timed[1]
    if pl is not None and stage != "pipeline":
        out["poselib_rot_err_deg"] = float(gj.sim.rotation_error_deg(
            jnp.asarray(call.result(pl.out)[0]), p.R))
    out["poselib_best_ms"] = None if pl is None else pl.best * 1e3
print("RESULT " + json.dumps(out))
"""


def _measure(stage, n, frac, repeats, mode="locally_central"):
    code = _ONE.format(here=HERE, stage=stage, n=n, frac=frac, repeats=repeats, mode=mode)
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=3600)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
    if line is None:
        raise RuntimeError(f"{stage} N={n} failed:\n{proc.stdout[-2000:]}{proc.stderr[-3000:]}")
    r = json.loads(line[len("RESULT "):])
    print(json.dumps(r), flush=True)
    return r


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sweep(processes, sweep_args, out):
    """The noise sweep on ``processes`` processes of one device each; wall seconds."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1")
    cmd = [sys.executable, os.path.join(HERE, "noise_sweep.py"), *sweep_args, "--out", out,
           "--page-dir", "", "--no-progress"]
    if processes > 1:
        port = _free_port()
        cmds = [cmd + ["--coordinator", f"127.0.0.1:{port}", "--num-processes",
                       str(processes), "--process-id", str(i)] for i in range(processes)]
    else:
        cmds = [cmd]
    t0 = time.perf_counter()
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for c in cmds]
    outs = [p.communicate(timeout=3600) for p in procs]
    wall = time.perf_counter() - t0
    for p, (o, e) in zip(procs, outs):
        if p.returncode:
            raise RuntimeError(o[-2000:] + e[-3000:])
    with open(os.path.join(out, "run.json")) as fh:
        meta = json.load(fh)
    with open(os.path.join(out, "trials.csv")) as fh:
        rows = list(csv.DictReader(fh))
    t = meta["timings"].values()
    compile_s = sum(x.get("compile_and_first_s") or 0.0 for x in t)
    run_s = sum(x.get("run_s", 0.0) for x in t)
    return wall, meta["wall_time_s"], rows, compile_s, run_s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--outliers", type=float, default=0.3,
                    help="wrong matches of the robust estimator's problems")
    ap.add_argument("--repeats", type=int, default=3,
                    help="k of the protocol (_timing.py) of the one-problem rows: the best "
                         "of k calls after the first (gem_jax's and PoseLib's)")
    ap.add_argument("--hopeless", nargs="+", default=["100:locally_central", "1000:cross_camera"],
                    metavar="N:MODE",
                    help="pairs with no true match: matches and gem_jax.sim's mode")
    ap.add_argument("--sweep", default="--trials 256 --noise-levels 1 2 --methods "
                                        "refined_geometric robust --outlier-fraction 0.3",
                    help="arguments of the noise sweep timed on 1 and 2 processes "
                         "(one string: --sweep='--trials 64 --noise-levels 1')")
    ap.add_argument("--processes", action=argparse.BooleanOptionalAction, default=True,
                    help="time the noise sweep on one and on two processes")
    add_page_argument(ap)
    args = parse(ap, argv)
    args.sweep = shlex.split(args.sweep)
    sections, results = [], {}

    if args.processes:
        runs = {}
        with tempfile.TemporaryDirectory() as tmp:
            for p in (1, 2):
                runs[p] = _sweep(p, args.sweep, os.path.join(tmp, f"p{p}"))
                print(f"{p} process(es): {runs[p][0]:.1f} s wall, sweep {runs[p][1]:.1f} s",
                      flush=True)
        r1, r2 = runs[1][2], runs[2][2]
        same = len(r1) == len(r2) and all(
            a["method"] == b["method"] and a["trial"] == b["trial"] and a["result"] == b["result"]
            for a, b in zip(r1, r2))
        diff = max(abs(float(a["rot_err_deg"]) - float(b["rot_err_deg"])) for a, b in zip(r1, r2))
        results["processes"] = dict(wall_s={p: runs[p][0] for p in runs},
                                    sweep_s={p: runs[p][1] for p in runs},
                                    compile_s={p: runs[p][3] for p in runs},
                                    compiled_s={p: runs[p][4] for p in runs}, rows=len(r1),
                                    same_rows=same, max_rot_err_diff_deg=diff)
        sections.append(("One process against two", "\n".join([
            f"`python experiments/noise_sweep.py {' '.join(args.sweep)}` with one device per "
            f"process (`XLA_FLAGS=--xla_force_host_platform_device_count=1`); two processes "
            f"with `jax.distributed` on 127.0.0.1, each computing every second problem of "
            f"each level, process 0 gathering the shares and running PoseLib and the "
            f"statistics. Wall: the whole command; sweep: the sweep's own time from its "
            f"`run.json`, with the first call of each method (the first level's: "
            f"compilation and run) and the compiled calls of every level (each the best of "
            f"the sweep's calls after its first, by the protocol; compiled code only), as "
            f"process 0 saw them.",
            "",
            "| processes | wall (s) | sweep (s) | first calls: compile + run (s) | compiled "
            "calls (s) | speed-up of the compiled calls |",
            "|---|---|---|---|---|---|",
            *[f"| {p} | {runs[p][0]:.1f} | {runs[p][1]:.1f} | {runs[p][3]:.1f} | "
              f"{runs[p][4]:.2f} | {runs[1][4] / runs[p][4]:.2f}× |" for p in runs],
            "",
            "Compiling is the same work in every process: XLA:CPU compiles a program on "
            "all the cores of its machine, so two processes on one 2-core machine compile "
            "at half the speed each, and only the compiled work is shared out. With one "
            "process per host the compilation is paid once per host, in parallel.",
            "",
            f"The {len(r1)} rows of `trials.csv`: {'the same methods, trials and result codes' if same else 'DIFFERENT'}; "
            f"largest difference of a rotation error {diff:.2g}° (the problems are "
            f"chunked differently, which can move the last bits).",
        ])))

    cost = []
    for stage, frac in (("pipeline", 0.0), ("robust", args.outliers)):
        for n in args.sizes:
            cost.append(_measure(stage, n, frac, args.repeats))
    results["cost"] = cost
    lines = ["| estimator | N | compile + first call (s) | best call (ms) | ms per 1000 correspondences "
             "| peak memory (MB) | PoseLib (ms) | rotation error (deg) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in cost:
        pl = r.get("poselib_best_ms")
        lines.append(f"| {r['stage']}{' (%d %% wrong)' % round(100 * r['outliers']) if r['outliers'] else ''} "
                     f"| {r['n']} | {r['first_s']:.1f} | {r['best_ms']:.2f} | "
                     f"{r['best_ms'] / r['n'] * 1000:.2f} | {r['peak_mb']:.0f} | "
                     f"{'—' if pl is None else f'{pl:.2f}'} | {r['rot_err_deg']:.4f} |")
    sections.append(("Cost against the number of correspondences", "\n".join([
        "One problem (`gem_jax.sim`, 4 cameras, 120° field of view, 1 px), float64, in a "
        "fresh process each: `estimate_relative_pose` (with origins), and "
        f"`estimate_relative_pose_robust` with {args.outliers:.0%} wrong matches and a "
        f"2 px threshold; the best of {args.repeats} calls after the first (the page's "
        "protocol). Peak memory: the process's maximum resident size (JAX and the compiled "
        "programs included) before PoseLib runs. PoseLib, its calls and gem_jax's taking "
        "turns: "
        "`refine_generalized_relative_pose` from the constrained start (the pipeline's "
        "refinement stage; '—' where a ray lies behind its camera, which its pinhole input "
        "cannot represent) and `estimate_generalized_relative_pose` on the same problem, "
        "one core.", "", *lines])))

    hope = []
    for spec in args.hopeless:
        n, mode = spec.split(":")
        hope.append(dict(_measure("robust", int(n), 1.0, args.repeats, mode), mode=mode))
    results["hopeless"] = hope
    ms = lambda v: "—" if v is None else f"{v:.1f}"  # noqa: E731
    sections.append(("A pair with no true match", "\n".join([
        "Every match wrong (`outlier_fraction=1`): what exhaustive matching gives for two "
        "frames that share no scene. gem_jax stops at the bound of `min_inlier_ratio` (or "
        "at `max_samples` where a camera pair has too few matches for that bound) and "
        "returns a failure code; PoseLib runs its RANSAC to its own iteration cap and "
        "returns a pose.", "",
        "| matches | camera pairs | gem_jax (ms) | gem_jax result | samples | PoseLib (ms) |",
        "|---|---|---|---|---|---|"] + [
        f"| {h['n']} | {h['camera_pairs']} ({h['mode'].replace('_', ' ')}) "
        f"| {h['best_ms']:.1f} | {h['result']} "
        f"| {h['samples']} | {ms(h.get('poselib_best_ms'))} |" for h in hope])))
    for h, body in sections:
        print(f"\n## {h}\n\n{body}")
    intro = ("How the cost grows with the work: more processes, more correspondences, and "
             "a frame pair that has no pose. " + T.protocol(args.repeats))
    write_page("scaling", "Scaling", intro, sections, results, page_dir=args.page_dir,
               argv=[__file__, *args.argv])


if __name__ == "__main__":
    main()

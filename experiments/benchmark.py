"""Throughput and per-problem latency of each stage, with PoseLib's refinement as the
baseline timed in the same run on the same problems, and a comparison of refinement
back ends (optimistix Gauss-Newton, optimistix Levenberg-Marquardt, jaxopt's
Levenberg-Marquardt) on identical problems.

    python experiments/benchmark.py     # batches 1..4096, f32 + f64: results/benchmark/run.json
    python experiments/benchmark.py --batch-sizes 1 64 --dtypes float64 --no-poselib

Timing: the protocol of every page (``experiments/_timing.py``): compile time (the
first call) apart, then the best of --repeats calls (the one-problem latency: of
--latency-calls calls) per batch or per problem, the calls taking turns. Stages:
linear (linear_17pt), constrained (constrained_17pt, which includes the linear start),
refine (geometric refinement from the constrained estimate), pipeline
(estimate_relative_pose: all three).
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import use_all_cpu_cores  # noqa: E402

use_all_cpu_cores()  # before JAX starts its backend

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import gem_jax as gj  # noqa: E402
from gem_jax import sim  # noqa: E402

import _common as C  # noqa: E402
import _timing as T  # noqa: E402
from _report import (  # noqa: E402
    parse, Capture, versions, add_out_argument, add_page_argument, atomic_write,
    printed_sections, write_page,
)

STAGES = ("linear", "constrained", "refine", "pipeline")


LATENCY_OPTIONS = {
    "gem_jax": ("gem_jax.COMPILER_OPTIONS", gj.COMPILER_OPTIONS),
    # (jaxlib >= 0.11.1 has no such option: gem_jax's options are then XLA's defaults)
    "xla_default": ("XLA default (fusion emitters on)", {"xla_cpu_use_fusion_emitters": True})
    if gj.COMPILER_OPTIONS else ("XLA default (the same: no fusion-emitters option)", {}),
}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="gem_jax benchmark")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16, 256, 4096])
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--noise-px", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=5,
                    help="k of the protocol (_timing.py) for the batches, PoseLib's "
                         "refinement and the back ends: the best of k calls after a warm-up")
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--poselib-problems", type=int, default=500)
    ap.add_argument("--backend-problems", type=int, default=256)
    ap.add_argument("--stages", nargs="+", default=list(STAGES), choices=list(STAGES))
    ap.add_argument("--poselib", action=argparse.BooleanOptionalAction, default=True,
                    help="time PoseLib's refinement beside gem_jax's")
    ap.add_argument("--backends", action=argparse.BooleanOptionalAction, default=True,
                    help="compare the refinement back ends")
    ap.add_argument("--batching", choices=["batched", "vmap"], default="batched",
                    help="gem_jax.batched (chunks of --chunk, split across devices) or "
                         "one jax.vmap over the whole batch")
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--device", choices=["cpu", "gpu"], default="cpu",
                    help="run gem_jax on this platform (the same code; where it has no "
                         "such device the output says so and the run uses the CPU)")
    ap.add_argument("--latency-calls", type=int, default=300,
                    help="k of the one-problem latency (gem_jax's and PoseLib's): the best "
                         "of k calls after a warm-up, the calls taking turns")
    ap.add_argument("--latency-options", nargs="+", default=list(LATENCY_OPTIONS),
                    choices=list(LATENCY_OPTIONS),
                    help="compiler options of the one-problem latency and compile rows")
    ap.add_argument("--jaxopt", action=argparse.BooleanOptionalAction, default=False,
                    help="also time jaxopt's Levenberg-Marquardt among the back ends")
    add_out_argument(ap, "benchmark")
    add_page_argument(ap)
    return parse(ap, argv)


def _stage_fns():
    def refine_stage(l1, l2, R0, t0):
        return gj.refine(l1, l2, R0, t0, throw=False)

    return {
        "linear": lambda l1, l2, R0, t0: gj.linear_17pt(l1, l2, throw=False),
        "constrained": lambda l1, l2, R0, t0: gj.constrained_17pt(l1, l2, throw=False),
        "refine": refine_stage,
        "pipeline": lambda l1, l2, R0, t0: gj.estimate_relative_pose(l1, l2, throw=False),
    }


def problems(n, points, noise, dtype, seed=0):
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.jit(jax.vmap(lambda k: sim.make_problem(
        k, num_points=points, noise_px=noise, fov_deg=120.0, dtype=dtype)))(keys)


def batch(fn, args, devices=None):
    if args.batching == "vmap":
        return jax.vmap(fn)
    return gj.batched(fn, batch_size=args.chunk, devices=devices or args.devs)


def stage_table(args):
    """Times every stage; returns the rows and, per dtype, the problems and the
    constrained starts it used (the PoseLib baseline reuses the float64 ones)."""
    rows, used = [], {}
    fns = {stage: jax.jit(batch(fn, args)) for stage, fn in _stage_fns().items()}
    # The pipeline on one device too (the throughput of one core), where there are
    # several: at the largest batch only.
    one = len(args.devs) > 1 and "pipeline" in args.stages
    if one:
        fns["pipeline, one device"] = jax.jit(batch(_stage_fns()["pipeline"], args,
                                                    devices=args.devs[:1]))
    for dname in args.dtypes:
        dtype = jnp.dtype(dname)
        big = problems(max(args.batch_sizes), args.points, args.noise_px, dtype)
        n = big.lines1.shape[0]
        # The constrained starts of the refine stage, by the constrained stage's own
        # compiled function (its pose arguments are unused).
        con_all = fns["constrained"](big.lines1, big.lines2,
                                     jnp.broadcast_to(jnp.eye(3, dtype=dtype), (n, 3, 3)),
                                     jnp.zeros((n, 3), dtype))
        used[dname] = (big, con_all)
        for stage, f in fns.items():
            if stage not in args.stages and not (one and stage == "pipeline, one device"):
                continue
            sizes = args.batch_sizes if stage in args.stages else [max(args.batch_sizes)]
            for b in sizes:
                sl = lambda a: a[:b]
                a = (sl(big.lines1), sl(big.lines2), sl(con_all.R), sl(con_all.t))
                best, first, out = T.best_of(lambda: f(*a), args.repeats)
                ok = float(np.mean(gj.result_names(out.result) == "successful"))
                rows.append(dict(stage=stage, dtype=dname, batch=b, compile_s=first - best,
                                 per_problem_us=best / b * 1e6, problems_per_s=b / best,
                                 success_rate=ok))
                print(f"{stage:21s} {dname:8s} batch {b:5d}: {best / b * 1e6:9.1f} us/problem "
                      f"{b / best:10.0f} problems/s  compile {first - best:6.2f} s  ok {ok:.3f}",
                      flush=True)
    return rows, used


def poselib_baseline(args, rows, used):
    """PoseLib's refinement on the first --poselib-problems of the float64 batch the
    stage table timed (same problems, same constrained start), next to the per-problem
    time of the whole gem_jax pipeline at each batch size from the same run."""
    if not args.poselib or not C.poselib_available():
        return None
    n = min(args.poselib_problems, max(args.batch_sizes))
    if "float64" not in used:
        big = problems(max(args.batch_sizes), args.points, args.noise_px, jnp.float64)
        used["float64"] = (big, jax.jit(batch(
            lambda a, b: gj.constrained_17pt(a, b, throw=False), args))(big.lines1, big.lines2))
    probs, con = jax.tree_util.tree_map(lambda a: a[:n], used["float64"])
    host = C.camera_bearings(probs)
    Rs = np.asarray(con.R)
    ts = np.asarray(con.t)
    calls = [C.poselib_refine_call(host[i], Rs[i], ts[i]) for i in range(n)]
    ours = jax.jit(batch(lambda a, b, R0, t0: gj.refine(a, b, R0, t0, throw=False), args))
    # gem_jax's whole batch and PoseLib's problems in the same rounds.
    timed = T.per_call([lambda: ours(probs.lines1, probs.lines2, con.R, con.t)] + calls,
                       args.repeats)
    best, out = timed[0].best, timed[0].out
    rot = [float(sim.rotation_error_deg(jnp.asarray(c.result(x.out)[0]), probs.R[i]))
           for i, (c, x) in enumerate(zip(calls, timed[1:]))]
    rot_ours = np.asarray(jax.vmap(sim.rotation_error_deg)(out.R, probs.R))
    pipe = {r["batch"]: r["per_problem_us"] for r in rows
            if r["stage"] == "pipeline" and r["dtype"] == "float64"}
    one = {r["batch"]: r["per_problem_us"] for r in rows
           if r["stage"] == "pipeline, one device" and r["dtype"] == "float64"}
    res = dict(problems=n, poselib_refine_us=float(np.mean([x.best for x in timed[1:]])) * 1e6,
               gem_jax_refine_us=best / n * 1e6, gem_jax_pipeline_us_by_batch=pipe,
               gem_jax_pipeline_one_device_us_by_batch=one,
               poselib_median_rot_deg=float(np.median(rot)),
               gem_jax_median_rot_deg=float(np.median(rot_ours)))
    print(f"\nPoseLib baseline on {n} of the same problems (float64, same constrained start; "
          f"best of {args.repeats} calls each, the mean over the problems):")
    print(f"  PoseLib refine_generalized_relative_pose: {res['poselib_refine_us']:.1f} us/problem "
          f"(the solver call, one core), median rot. error "
          f"{res['poselib_median_rot_deg']:.4g} deg")
    print(f"  gem_jax refine (batch {n}):               {res['gem_jax_refine_us']:.1f} us/problem, "
          f"median rot. error {res['gem_jax_median_rot_deg']:.4g} deg")
    for b, us in pipe.items():
        print(f"  gem_jax whole pipeline, batch {b:5d}:     {us:.1f} us/problem "
              f"({us / res['poselib_refine_us']:.2f}x PoseLib's refinement)")
    for b, us in one.items():
        print(f"  gem_jax whole pipeline, one device, batch {b:5d}: {us:.1f} us/problem "
              f"({us / res['poselib_refine_us']:.2f}x PoseLib's refinement)")
    return res


def backends(args):
    if not args.backends:
        return None
    from gem_jax._conditioning import is_central
    from gem_jax._plucker import line_points_near_each_other
    from gem_jax._costs import RESIDUALS as _RESIDUALS
    from gem_jax._gem import translation_frame
    from gem_jax._manifold import pose_retract

    n = args.backend_problems
    probs = problems(n, args.points, args.noise_px, jnp.float64, seed=2)
    con = jax.jit(batch(lambda a, b: gj.constrained_17pt(a, b, throw=False), args))(
        probs.lines1, probs.lines2)
    out = []
    import optimistix as optx

    # One device for every back end (jaxopt's solver is not LAPACK-free).
    one_device = args.devs[:1]

    solvers = {
        "gem_jax gauss_newton (default)": "gauss_newton",
        "gem_jax levenberg_marquardt": "levenberg_marquardt",
        "optimistix GaussNewton (solver='optimistix')": "optimistix",
        "optimistix GaussNewton(1e-9, 1e-12)": optx.GaussNewton(1e-9, 1e-12),
        "optimistix LevenbergMarquardt(1e-9, 1e-12)": optx.LevenbergMarquardt(1e-9, 1e-12),
    }
    # Compiled first (the warm-up round), then timed round-robin: this machine's speed
    # drifts by 1.5x within minutes, which back-to-back timing of one back end after
    # the other turns into false ratios.
    a = (probs.lines1, probs.lines2, con.R, con.t)
    fns = {name: jax.jit(batch(lambda a, b, R0, t0, solver=solver: gj.refine(
        a, b, R0, t0, solver=solver, max_steps=100, throw=False), args, one_device))
        for name, solver in solvers.items()}
    timed = dict(zip(fns, T.per_call([lambda f=f: f(*a) for f in fns.values()], args.repeats)))
    best = {name: x.best for name, x in timed.items()}
    first = {name: x.first for name, x in timed.items()}
    ests = {name: x.out for name, x in timed.items()}
    for name, est in ests.items():
        re = np.asarray(jax.vmap(sim.rotation_error_deg)(est.R, probs.R))
        out.append(dict(backend=name, mean_steps=float(np.mean(est.steps)),
                        max_steps=int(np.max(est.steps)), per_problem_us=best[name] / n * 1e6,
                        compile_s=first[name] - best[name], median_cost=float(np.median(est.cost)),
                        median_rot_deg=float(np.median(re)),
                        converged=float(np.mean(gj.result_names(est.result) == "successful"))))
    jaxopt = None
    if args.jaxopt:  # off by default: its Cholesky steps are batched LAPACK calls,
        try:         # which can deadlock on jaxlib 0.10 (README)
            import jaxopt
        except ImportError:
            pass
    if jaxopt is not None:
        fn = _RESIDUALS["geometric"]

        def one(l1, l2, R0, t0):
            p1, p2 = line_points_near_each_other(l1, l2)
            G0, _ = translation_frame(t0)
            gauge = jnp.where(is_central(l1, l2), 1.0, 0.0)
            a = (l1, l2, jnp.ones(l1.shape[0]), p1, p2, R0, t0, G0, gauge)
            lm = jaxopt.LevenbergMarquardt(lambda xi: fn(xi, a), maxiter=100, tol=1e-10,
                                           xtol=1e-12, gtol=1e-12)
            sol = lm.run(jnp.zeros(6))
            R, t = pose_retract(R0, t0, G0, sol.params)
            r = fn(sol.params, a)
            return R, t, sol.state.iter_num, jnp.sum(r * r)

        f = jax.jit(batch(one, args, one_device))
        best, first, (R, t, it, cost) = T.best_of(
            lambda: f(probs.lines1, probs.lines2, con.R, con.t), args.repeats)
        re = np.asarray(jax.vmap(sim.rotation_error_deg)(R, probs.R))
        out.append(dict(backend="jaxopt LevenbergMarquardt", mean_steps=float(np.mean(it)),
                        max_steps=int(np.max(it)), per_problem_us=best / n * 1e6,
                        compile_s=first - best, median_cost=float(np.median(cost)),
                        median_rot_deg=float(np.median(re)), converged=float("nan")))
    print(f"\nRefinement back ends, geometric cost, same {n} problems (float64, batch {n}, one "
          f"device; best of {args.repeats} calls each, round-robin):")
    print("| back end | mean steps | max steps | us/problem | x built-in GN | compile (s) | median cost | median rot. err (deg) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in out:
        r["vs_builtin"] = r["per_problem_us"] / out[0]["per_problem_us"]
        print(f"| {r['backend']} | {r['mean_steps']:.1f} | {r['max_steps']} | {r['per_problem_us']:.1f} | "
              f"{r['vs_builtin']:.2f} | "
              f"{r['compile_s']:.1f} | {r['median_cost']:.4e} | {r['median_rot_deg']:.4g} |")
    return out


def select_device(args):
    """The devices gem_jax runs on: every device of ``--device``'s platform, or the
    CPU's where there is none (said in the output and the JSON)."""
    try:
        devs = jax.devices(args.device)
        note = None
    except RuntimeError as e:
        devs = jax.devices("cpu")
        note = f"no {args.device} on this machine ({str(e).splitlines()[0]}): running on cpu"
        print(note + "\n")
    jax.config.update("jax_default_device", devs[0])
    return devs, note


def latency_and_compile(args):
    """One problem through ``jax.jit(estimate_relative_pose)``: tracing and lowering,
    XLA compile time, and the latency of a call (the best of --latency-calls), with
    XLA's default options and with gem_jax.COMPILER_OPTIONS; PoseLib's refinement on
    the same problem from the same start in the same rounds."""
    prob = problems(1, args.points, args.noise_px, jnp.float64, seed=3)
    l1, l2 = prob.lines1[0], prob.lines2[0]
    out, calls = [], []
    # gem_jax's options first: its trace + lower time is the cold one (the second
    # configuration reuses equinox's trace caches).
    for key in args.latency_options:
        name, opts = LATENCY_OPTIONS[key]
        f = jax.jit(lambda a, b: gj.estimate_relative_pose(a, b, throw=False),
                    compiler_options=opts)
        t0 = time.perf_counter()
        lowered = f.trace(l1, l2).lower()
        t1 = time.perf_counter()
        comp = lowered.compile()
        t2 = time.perf_counter()
        out.append(dict(options=name, trace_lower_s=t1 - t0, compile_s=t2 - t1))
        calls.append(lambda comp=comp: comp(l1, l2))
    peer = args.poselib and C.poselib_available()
    if peer:
        con = gj.constrained_17pt(l1, l2, throw=False)
        calls.append(C.poselib_refine_call(C.camera_bearings(prob)[0], np.asarray(con.R),
                                           np.asarray(con.t)))
    timed = T.per_call(calls, args.latency_calls)
    for r, x in zip(out, timed):
        r.update(latency_min_us=x.best * 1e6, steps=int(x.out.steps))
    pl = dict(latency_min_us=timed[-1].best * 1e6) if peer else None
    print("\nOne problem through jax.jit(estimate_relative_pose) (float64, "
          f"{args.points} points; latency: the best of {args.latency_calls} calls, the "
          f"calls taking turns):")
    print("| options | trace + lower (s) | XLA compile (s) | latency (us) |")
    print("|---|---|---|---|")
    for r in out:
        print(f"| {r['options']} | {r['trace_lower_s']:.2f} | {r['compile_s']:.2f} | "
              f"{r['latency_min_us']:.0f} |")
    if pl:
        print(f"| PoseLib refine_generalized_relative_pose, same problem and start | | | "
              f"{pl['latency_min_us']:.0f} |")
        print(f"gem_jax latency / PoseLib refine: "
              f"{out[0]['latency_min_us'] / pl['latency_min_us']:.1f}x")
    return dict(gem_jax=out, poselib=pl)


def main(argv=None):
    args = parse_args(argv)
    with Capture() as cap:
        out = _measure(args)
    intro = (
        "Throughput and latency of each stage of `gem_jax.estimate_relative_pose` "
        "(linear, constrained, refine, pipeline), PoseLib's refinement "
        "(`refine_generalized_relative_pose`) timed in the same run on the same problems "
        "from the same start, one problem's trace/lower/compile times and latency, and "
        "refinement back ends on identical problems. gem_jax batches run through "
        "`jax.jit(gem_jax.batched(...))` over all devices; PoseLib runs on one core. "
        + T.protocol({"the batches, PoseLib's refinement and the back ends": args.repeats,
                      "the one-problem latency": args.latency_calls}, "mean"))
    sections = printed_sections(cap.text)
    write_page("benchmark", "Speed", intro, sections, out, page_dir=args.page_dir,
               argv=[__file__, *args.argv])


def _measure(args):
    devs, device_note = select_device(args)
    args.devs = devs
    print(f"backend {devs[0].platform}, devices {devs}, {args.points} points, "
          f"{args.noise_px} px noise; {versions()}\n")
    rows, used = stage_table(args)
    base = poselib_baseline(args, rows, used)
    lat = latency_and_compile(args)
    back = backends(args)
    print("\nEvery stage (gem_jax; per problem at each batch size):")
    print("| stage | dtype | batch | us/problem | problems/s | compile (s) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['stage']} | {r['dtype']} | {r['batch']} | {r['per_problem_us']:.1f} | "
              f"{r['problems_per_s']:.0f} | {r['compile_s']:.2f} |")
    out = dict(backend=devs[0].platform, devices=[str(d) for d in devs],
               device_note=device_note, versions=versions(),
               config={k: v for k, v in vars(args).items() if k != "devs"},
               rows=rows, poselib=base, latency=lat, backends=back)
    out_file = os.path.join(args.out, "run.json")
    atomic_write(out_file, json.dumps(out, indent=2, default=str))
    print(f"\nwritten {out_file}")
    return out


if __name__ == "__main__":
    main()

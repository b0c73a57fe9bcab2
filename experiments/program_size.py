"""The structure of the compiled programs: per public estimator, on one problem, the
number of fusions (kernels) and HLO instructions of the optimized program, the trace,
lower and XLA compile times, and the latency of a call; which source lines of gem_jax
produce the most operations (from the lowered program's debug locations); and the
batched pipeline's compile time at 4096 problems. Writes --out (default
results/program_size/): summary.md (the page's tables) and run.json; with --page-dir DIR
also the benchmark page DIR/program_size.md and its JSON.

With ``--before REV`` (a development check) the same measurements of the library at
commit ``REV``, in the same process (its package imported beside this one), the
latencies timed round-robin with this commit's: the comparison is printed and written
to --out (before_after.md, and both versions' rows in run.json), never to the page
(--before and --page-dir exclude each other).

    python experiments/program_size.py --suite --page-dir docs/benchmarks  # the published page
    python experiments/program_size.py --points 50 --calls 50             # results/ only
    python experiments/program_size.py --before bce3e16   # against bce3e16: console, results/
    python experiments/program_size.py --batch 0 --compiles 1 --calls 8   # the quickest run

The counts are deterministic for a given JAX version and options; the times are this
machine's. Each version is compiled with its own ``COMPILER_OPTIONS`` (as its
estimators are when called directly).
"""

import argparse
import collections
import contextlib
import importlib
import os
import re
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
_ENV = dict(os.environ)  # for the test suite's run: without the XLA flags set below
from _common import use_all_cpu_cores  # noqa: E402

# XLA:CPU's fusion emitters off for every version (also one whose COMPILER_OPTIONS
# lack the option), then every core a device (for the batched rows) and this commit's
# other COMPILER_OPTIONS as flags, as in the other scripts.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                           + " --xla_cpu_use_fusion_emitters=false").strip()
use_all_cpu_cores()  # before JAX starts its backend

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import gem_jax as gj  # noqa: E402

import _common as C  # noqa: E402
import _timing as T  # noqa: E402
from _report import (  # noqa: E402
    add_out_argument, add_page_argument, atomic_write, parse, stamp, write_page,
)

_FUSION = re.compile(r"= .*? fusion\(.*kind=(kLoop|kInput|kOutput|kCustom)")

_INSTR = re.compile(r"^\s+(ROOT )?%[\w.\-]+ = ", re.M)
NOW = "this commit"  # the version of the rows of this checkout


def estimators(p, thr, g=gj, q=None):
    """The public estimators of the library ``g`` on the problem ``p`` (the robust
    one on ``q``, default ``p``)."""
    o1, o2 = p.origins1, p.origins2
    q = p if q is None else q
    return {
        "linear_17pt": (lambda a, b: g.linear_17pt(a, b, throw=False), (p.lines1, p.lines2)),
        "constrained_17pt": (lambda a, b: g.constrained_17pt(a, b, throw=False),
                             (p.lines1, p.lines2)),
        "refine": (lambda a, b, R, t: g.refine(a, b, R, t, origins1=o1, origins2=o2,
                                               throw=False), (p.lines1, p.lines2, p.R, p.t)),
        "estimate_relative_pose": (lambda a, b: g.estimate_relative_pose(
            a, b, origins1=o1, origins2=o2, throw=False), (p.lines1, p.lines2)),
        "estimate_relative_pose_robust": (lambda a, b, k: g.estimate_relative_pose_robust(
            a, b, threshold=thr, origins1=q.origins1, origins2=q.origins2, key=k,
            throw=False), (q.lines1, q.lines2, jax.random.key(1))),
    }


# The pipeline traced without its start for rank-deficient linear systems (the minimal
# solvers' start, ``gem_jax._pipeline._minimal_fallback``, replaced by none): the size
# of the common path alone.
NO_MINIMAL = "estimate_relative_pose, without the rank-deficient start"


@contextlib.contextmanager
def without_minimal_start(g):
    """Within: ``g``'s pipeline traces its rank-deficient start as none, ``(I, 0,
    False)``, as if the linear system were never rank-deficient."""
    mod = g._pipeline
    old = mod._minimal_fallback

    def none(need, system, w, corigins, cpivots=None):
        dtype = system.lines1.dtype
        return jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype), jnp.zeros((), bool)

    mod._minimal_fallback = none
    try:
        yield
    finally:
        mod._minimal_fallback = old


def library_at(rev):
    """The package ``gem_jax`` at commit ``rev``, imported as ``gem_jax_before``."""
    tmp = tempfile.mkdtemp(prefix="gem_jax_before")
    archive = subprocess.run(["git", "archive", rev, "gem_jax"], cwd=os.path.dirname(HERE),
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
    os.rename(os.path.join(tmp, "gem_jax"), os.path.join(tmp, "gem_jax_before"))
    sys.path.insert(0, tmp)
    return importlib.import_module("gem_jax_before")


_TABLE = re.compile(r"^(FileNames|FunctionNames|FileLocations|StackFrames)\n((?:\d+ .*\n)*)", re.M)
_KERNEL = re.compile(r"^\s+(?:ROOT )?%([\w.\-]+) = .*? ([a-z][a-z\-]*)\((.*)$", re.M)
_NOT_KERNELS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while",
                "conditional", "call"}


def frames(text):
    """The optimized HLO module's stack frame table: frame id -> its chain of
    ``(file path, line, function)``, innermost first."""
    tables = {name: dict((int(i), rest) for i, rest in re.findall(r"^(\d+) (.*)$", body, re.M))
              for name, body in _TABLE.findall(text)}
    files = {i: v.strip('"') for i, v in tables.get("FileNames", {}).items()}
    funcs = {i: v.strip('"') for i, v in tables.get("FunctionNames", {}).items()}
    locs = {}
    for i, v in tables.get("FileLocations", {}).items():
        d = dict(re.findall(r"(\w+)=(\d+)", v))
        locs[i] = (files[int(d["file_name_id"])], int(d["line"]), funcs[int(d["function_name_id"])])
    table = {i: tuple(int(x) for x in re.findall(r"=(\d+)", v))
             for i, v in tables.get("StackFrames", {}).items()}

    def chain(fid):
        out = []
        while fid in table and len(out) < 64:  # parent ids count from 1; 0: none
            loc, parent = table[fid]
            out.append(locs[loc])
            fid = parent - 1
        return out

    return {fid: chain(fid) for fid in table}


def kernels(text, package="gem_jax"):
    """Every kernel of the optimized HLO ``text`` (a fusion, or an unfused operation
    other than control flow and tuples, in any computation but a fused one): its
    name, operation and where in ``package`` it comes from, ``(file:line, "f (in
    g)")``: the innermost line, and the innermost two functions other than the
    tuple-vector helpers and the jit wrapper (for a fusion the most common among its
    fused operations), or None."""
    helpers = ("_columns.py", "_jit.py")

    def where(chain):
        own = [(os.path.basename(f), n, fn) for f, n, fn in chain
               if f"{os.sep}{package}{os.sep}" in f]
        own = [x for x in own if x[0] != "_jit.py"]
        if not own:
            return None
        names = []
        for f, _, fn in own:
            if f not in helpers and fn not in names:
                names.append(fn)
        label = " (in ".join(names[:2]) + (")" if len(names) > 1 else "")
        return f"{own[0][0]}:{own[0][1]}", label or own[0][2]

    own = {fid: where(ch) for fid, ch in frames(text).items()}
    comps = re.split(r"\n(?=\S)", text)
    body = {}
    for c in comps:
        m = re.match(r"(?:ENTRY )?%?([\w.\-]+) ", c)
        if m:
            body[m.group(1)] = c
    fused = set(re.findall(r"calls=%([\w.\-]+)", text))
    out = []
    for name, c in body.items():
        if name in fused:
            continue
        for inst, op, rest in _KERNEL.findall(c):
            if op in _NOT_KERNELS:
                continue
            if op == "fusion":
                callee = re.search(r"calls=%([\w.\-]+)", rest).group(1)
                ids = re.findall(r"stack_frame_id=(\d+)", body.get(callee, ""))
            else:
                ids = re.findall(r"stack_frame_id=(\d+)", rest)
            where = collections.Counter(own.get(int(i)) for i in ids if own.get(int(i)))
            out.append((inst, op, where.most_common(1)[0][0] if where else None))
    return out


def kernels_per_source_line(text, package="gem_jax"):
    """Fusions of the optimized HLO per innermost ``package`` source line
    (``file:line``): where the kernels come from."""
    return collections.Counter(w[0] for _, op, w in kernels(text, package)
                               if op == "fusion" and w)


def kernel_time(compiled, args, text, calls=5, package="gem_jax"):
    """Where the time of a call goes: the kernels' time per call, from a
    ``jax.profiler`` trace of ``calls`` calls, summed by the innermost ``package``
    functions of each kernel (:func:`kernels`; ``{functions: µs}``, and the number
    of kernels run per call). The profiler's own cost per kernel inflates the small ones."""
    from jax.profiler import ProfileData

    where = {inst: w for inst, _, w in kernels(text, package)}
    for _ in range(2):
        jax.block_until_ready(compiled(*args))
    d = tempfile.mkdtemp(prefix="gem_jax_profile")
    jax.profiler.start_trace(d)
    for _ in range(calls):
        jax.block_until_ready(compiled(*args))
    jax.profiler.stop_trace()
    path = next(os.path.join(r, f) for r, _, fs in os.walk(d) for f in fs
                if f.endswith(".xplane.pb"))
    total, count = collections.Counter(), 0
    for plane in ProfileData.from_file(path).planes:
        for line in plane.lines:
            for ev in line.events:
                if ev.name in where:
                    w = where[ev.name]
                    total[w[1] if w else "(no source)"] += ev.duration_ns / calls / 1e3
                    count += 1
    return total, count / calls


def compile_one(version, g, name, fn, args):
    """Trace, lower and compile ``fn`` (caches cleared first); the counts."""
    jax.clear_caches()
    f = jax.jit(fn, compiler_options=g.COMPILER_OPTIONS)
    t0 = time.perf_counter()
    lowered = f.trace(*args).lower()
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    text = compiled.as_text()
    kinds = collections.Counter(m.group(1) for m in _FUSION.finditer(text))
    lines = kernels_per_source_line(text, g.__name__)
    jax.block_until_ready(compiled(*args))
    return dict(version=version, estimator=name, fusions=sum(kinds.values()),
                fusion_kinds=dict(kinds), instructions=len(_INSTR.findall(text)),
                trace_lower_s=t1 - t0, compile_s=t2 - t1, top_lines=lines.most_common(12),
                _call=(compiled, args), _text=text)


def least_of(k, versions, make, keys):
    """``make(version, g)`` ``k`` times per version, the versions taking turns (so that
    a slow spell of the machine hits them all): per version its first row, holding the
    least of each of ``keys`` over the ``k``."""
    best = {}
    for i in range(k):
        for version, g in (versions if i % 2 == 0 else versions[::-1]):
            r = make(version, g)
            b = best.setdefault(version, r)
            for key in keys:
                b[key] = min(b[key], r[key])
    return [best[version] for version, _ in versions]


def time_latency(rows, calls, peer=None):
    """Latency of every compiled program of ``rows`` and of ``peer`` (PoseLib's call,
    :func:`poselib_call`, or None) by the protocol (:mod:`_timing`): the best of
    ``calls`` calls after a warm-up, the programs and the peer taking turns (so that a
    slow spell of the machine hits them all). Sets each row's ``latency_min_us``;
    returns the peer's ``{latency_min_us}`` (None without one)."""
    fns = [lambda c=r["_call"]: c[0](*c[1]) for r in rows] + ([peer] if peer else [])
    timed = T.per_call(fns, calls)
    for r, x in zip(rows, timed):
        r["latency_min_us"] = x.best * 1e6
        del r["_call"], r["_text"]
    return dict(latency_min_us=timed[-1].best * 1e6) if peer else None


def batched_compile(version, g, dtype, n, points):
    """``jax.jit(g.batched(estimate_relative_pose))`` at ``n`` problems: trace, compile
    and the first call (s); the row keeps the compiled call for :func:`time_batched`."""
    jax.clear_caches()
    keys = jax.random.split(jax.random.key(2), n)
    P = jax.jit(jax.vmap(lambda k: gj.sim.make_problem(k, num_points=points, noise_px=1.0,
                                                       fov_deg=120.0)))(keys)
    args = jax.block_until_ready(tuple(x.astype(dtype) for x in (
        P.lines1, P.lines2, P.origins1, P.origins2)))
    f = jax.jit(g.batched(lambda a, b, c, d: g.estimate_relative_pose(
        a, b, origins1=c, origins2=d, throw=False)), compiler_options=g.COMPILER_OPTIONS)
    t0 = time.perf_counter()
    compiled = f.lower(*args).compile()  # held: later rows clear JAX's caches
    jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t0
    text = compiled.as_text()
    qr = sum(1 for _, op, w in kernels(text, g.__name__)
             if op == "fusion" and w and w[1].split(" (in ")[0] == "qr_r")
    return dict(version=version, dtype=jnp.dtype(dtype).name, problems=n,
                compile_and_first_s=first, fusions=len(_FUSION.findall(text)),
                instructions=len(_INSTR.findall(text)), qr_fusions=qr,
                _call=(compiled, args))


BATCH_REPEATS = 6  # k of the batched rows' calls (seconds each at 4096 problems)


def time_batched(rows, repeat=BATCH_REPEATS):
    """Per problem (µs) of each row of :func:`batched_compile` by the protocol: the best
    of ``repeat`` whole-batch calls after a warm-up, divided by the problems, the rows'
    calls taking turns so that every version sees the same drift of the machine's
    speed."""
    timed = T.per_call([lambda c=r["_call"]: c[0](*c[1]) for r in rows], repeat)
    for r, x in zip(rows, timed):
        del r["_call"]
        r["per_problem_us"] = x.best / r["problems"] * 1e6


def poselib_call(p):
    """PoseLib's ``refine_generalized_relative_pose`` on the same problem from the
    constrained estimate (the pipeline's last stage), a call for :func:`time_latency`;
    None without PoseLib."""
    if not C.poselib_available():
        return None
    host = C.camera_bearings(jax.tree_util.tree_map(lambda a: np.asarray(a)[None], p))[0]
    con = gj.constrained_17pt(p.lines1, p.lines2, throw=False)
    return C.poselib_refine_call(host, np.asarray(con.R), np.asarray(con.t))


def suite_time():
    """The README's test command (``python -m pytest``, with the repository's options)
    in this interpreter, each test profiled by :mod:`_suite_profile`: the wall time,
    the counts of its summary line, and the tests' time summed over the processes
    that ran them (tracing, lowering, compiling, the rest), with the longest tests."""
    import glob
    import json

    folder = tempfile.mkdtemp(prefix="gem_jax_suite")
    env = dict(_ENV, GEM_JAX_SUITE_PROFILE=folder,
               PYTHONPATH=os.pathsep.join(filter(None, [HERE, _ENV.get("PYTHONPATH")])))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "_suite_profile"],
                          cwd=os.path.dirname(HERE), env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    last = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    counts = {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|errors?)", last)}
    tests, processes = {}, 0
    for f in sorted(glob.glob(os.path.join(folder, "*.json"))):
        with open(f) as fh:
            ran = {k: v for k, v in json.load(fh).items() if "wall_s" in v}
        tests.update(ran)
        processes += bool(ran)
    keys = ("wall_s", "trace_s", "lower_s", "compile_s", "compiles", "quick_compiles")
    total = {k: sum(t.get(k, 0) for t in tests.values()) for k in keys}
    top = sorted(tests.items(), key=lambda kv: -kv[1].get("wall_s", 0))[:8]
    print(f"test suite: {wall:.0f} s, {last}", flush=True)
    return dict(wall_s=wall, returncode=proc.returncode, counts=counts, processes=processes,
                total=total, top=[dict(test=k, **{x: v.get(x, 0) for x in keys})
                                  for k, v in top])


def _minutes(s):
    m, s = divmod(round(s), 60)
    return f"{m} min {s} s"


def _page(name):
    """A benchmark page's JSON (results and stamp), or None."""
    import json

    path = os.path.join(os.path.dirname(HERE), "docs", "benchmarks", f"{name}.json")
    if not os.path.exists(path):
        return None
    with open(path) as fh:
        return json.load(fh)


def targets(rows, batched, peer, suite=None):
    """The targets of the compiled programs (and with ``suite``, of the test suite)
    against this run's figures, and the throughput targets against the speed and
    robust pages' (named with their commit)."""
    ours = [r for r in rows if r["version"] == NOW]
    get = lambda name: next(r for r in ours if r["estimator"] == name)
    pipe, rob = get("estimate_relative_pose"), get("estimate_relative_pose_robust")
    ok = lambda good: "✓" if good else "✗"
    out = ["| target | measured | met |", "|---|---|---|"]
    out.append(f"| `estimate_relative_pose`, one problem: ≤ 200 fusions | {pipe['fusions']} "
               f"| {ok(pipe['fusions'] <= 200)} |")
    tl = pipe["trace_lower_s"] + pipe["compile_s"]
    out.append(f"| … trace + lower + compile ≤ 2.5 s | {tl:.2f} s | {ok(tl <= 2.5)} |")
    peer_txt = f" (PoseLib's refinement {peer['latency_min_us']:.0f} µs)" if peer else ""
    out.append(f"| … latency ≤ 200 µs | {pipe['latency_min_us']:.0f} µs{peer_txt} | "
               f"{ok(pipe['latency_min_us'] <= 200)} |")
    out.append(f"| `estimate_relative_pose_robust`, one problem: ≤ 450 fusions | "
               f"{rob['fusions']} | {ok(rob['fusions'] <= 450)} |")
    tr = rob["trace_lower_s"] + rob["compile_s"]
    out.append(f"| … trace + lower + compile ≤ 6 s | {tr:.2f} s | {ok(tr <= 6.0)} |")
    for b in batched:
        if b["version"] == NOW:
            out.append(f"| `jax.jit(batched(estimate_relative_pose))` at {b['problems']}, "
                       f"{b['dtype']}: compile + first call ≤ 6 s | "
                       f"{b['compile_and_first_s']:.2f} s | {ok(b['compile_and_first_s'] <= 6)} |")
    speed = _page("benchmark")
    if speed:
        res, st = speed["results"], speed["stamp"]
        pl = res.get("poselib") or {}
        by = pl.get("gem_jax_pipeline_us_by_batch", {})
        big = max(by, key=int) if by else None
        if big and pl.get("poselib_refine_us"):
            x = by[big] / pl["poselib_refine_us"]
            out.append(f"| the pipeline at {big} on all cores ≤ 0.5× PoseLib's refinement per "
                       f"problem ([speed](benchmark.md), `{st['commit']}`) | {by[big]:.1f} "
                       f"against {pl['poselib_refine_us']:.1f} µs: {x:.2f}× | {ok(x <= 0.5)} |")
    robust = _page("robust_benchmark")
    if robust:
        rr, st = robust["results"]["rows"], robust["stamp"]
        for frac in (0.1, 0.25, 0.5):
            ms = {r["method"]: r["ms_per_problem"] for r in rr if r["outliers"] == frac}
            if "gem_jax" in ms and "PoseLib" in ms:
                x = ms["PoseLib"] / ms["gem_jax"]
                out.append(f"| the robust estimator ≥ 10× faster than PoseLib at {frac:.0%} "
                           f"([robust](robust_benchmark.md), `{st['commit']}`) | "
                           f"{ms['gem_jax']:.2f} against {ms['PoseLib']:.2f} ms: {x:.1f}× | "
                           f"{ok(x >= 10)} |")
    if suite:
        c = ", ".join(f"{n} {k}" for k, n in suite["counts"].items())
        out.append(f"| the test suite (the README's test command) ≤ 2.5 min | "
                   f"{_minutes(suite['wall_s'])} ({c}) | "
                   f"{ok(suite['wall_s'] <= 150 and suite['returncode'] == 0)} |")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--outliers", type=float, default=0.25,
                    help="wrong matches of the robust estimator's problem")
    ap.add_argument("--calls", type=int, default=400,
                    help="k of the one-problem latency (_timing.py): the best of k calls "
                         "of each program and of PoseLib's after a warm-up, taking turns")
    ap.add_argument("--before", default=None, metavar="REV",
                    help="a git revision to measure beside this commit, in the same "
                         "process: the comparison is printed and written to --out "
                         "(before_after.md), never to the page")
    ap.add_argument("--compiles", type=int, default=2,
                    help="compiles of each program, the versions taking turns; the least "
                         "times are kept")
    ap.add_argument("--batch", type=int, default=4096,
                    help="problems of the batched pipeline's compile row (0: none)")
    ap.add_argument("--suite", action=argparse.BooleanOptionalAction, default=False,
                    help="also run the test suite (the README's test command) and time it")
    add_out_argument(ap, "program_size", "the summary, run.json and the --before comparison")
    add_page_argument(ap)
    args = parse(ap, argv)
    if args.before and args.page_dir:
        ap.error("--before is a development comparison written to --out only; write the "
                 "page (--page-dir) from a run without --before")
    suite = suite_time() if args.suite else None
    p = gj.sim.make_problem(jax.random.key(0), num_points=args.points, noise_px=1.0,
                            fov_deg=120.0)
    q = gj.sim.make_problem(jax.random.key(0), num_points=args.points, noise_px=1.0,
                            fov_deg=120.0, outlier_fraction=args.outliers)
    versions = [(NOW, gj)]
    if args.before:
        versions.insert(0, (f"before ({args.before})", library_at(args.before)))
    versions_by = dict(versions)
    rows = []
    for name in estimators(p, 0.0):
        def one(version, g):
            fn, a = estimators(p, 2.0 / 800.0, g, q)[name]
            return compile_one(version, g, name, fn, a)

        def one_without(version, g):
            fn, a = estimators(p, 2.0 / 800.0, g, q)[name]
            with without_minimal_start(g):
                return dict(compile_one(version, g, name, fn, a), estimator=NO_MINIMAL)

        variants = [one]
        if name == "estimate_relative_pose" and all(
                hasattr(getattr(g, "_pipeline", None), "_minimal_fallback")
                for _, g in versions):  # every version has the start to leave out
            variants.append(one_without)
        for make in variants:
            for r in least_of(args.compiles, versions, make, ("trace_lower_s", "compile_s")):
                rows.append(r)
                print(f"{r['version']}: {r['estimator']}: {r['fusions']} fusions, "
                      f"{r['instructions']} instructions, trace+lower "
                      f"{r['trace_lower_s']:.2f} s, compile {r['compile_s']:.2f} s", flush=True)
    # Where the time of a call goes, for this commit: the pipeline on the problem
    # above, the robust estimator (the same compiled program) on one with half of the
    # matches wrong, where sampling dominates.
    h = gj.sim.make_problem(jax.random.key(0), num_points=args.points, noise_px=1.0,
                            fov_deg=120.0, outlier_fraction=0.5)
    profiles = []
    for name, a in (("estimate_relative_pose", None),
                    ("estimate_relative_pose_robust", (h.lines1, h.lines2, jax.random.key(1)))):
        r = next(r for r in rows if r["version"] == NOW and r["estimator"] == name)
        compiled, a0 = r["_call"]
        total, count = kernel_time(compiled, a if a else a0, r["_text"])
        profiles.append(dict(estimator=name, kernels_per_call=count,
                             kernel_us=sum(total.values()), top=total.most_common(12)))
    # Kernels per call of the pipeline in every version (its latency beside them).
    for r in rows:
        if r["estimator"] in ("estimate_relative_pose", NO_MINIMAL):
            compiled, a0 = r["_call"]
            r["kernels_per_call"] = kernel_time(compiled, a0, r["_text"], calls=2,
                                                package=versions_by[r["version"]].__name__)[1]
    peer = time_latency(rows, args.calls, poselib_call(p))
    batched = []
    if args.batch:
        for dtype in (jnp.float64, jnp.float32):
            batched += least_of(
                args.compiles, versions,
                lambda version, g: batched_compile(version, g, dtype, args.batch, args.points),
                ("compile_and_first_s",))
        time_batched(batched)
        for b in batched:
            print(b, flush=True)
    write_outputs(args, rows, batched, peer, profiles, suite)


def programs_table(rows, peer=None, versions=False):
    """Markdown table of the rows of :func:`compile_one` (timed), with a version column
    where ``versions``; PoseLib's row last."""
    vh, vs = (" version |", "---|") if versions else ("", "")
    out = [f"| estimator |{vh} fusions | HLO instructions | trace + lower (s) | XLA "
           f"compile (s) | latency (µs) |",
           f"|---|{vs}---|---|---|---|---|"]
    for r in rows:
        v = f" {r['version']} |" if versions else ""
        label = (f"`estimate_relative_pose`, without the rank-deficient start"
                 if r["estimator"] == NO_MINIMAL else f"`{r['estimator']}`")
        out.append(f"| {label} |{v} {r['fusions']} | {r['instructions']} | "
                   f"{r['trace_lower_s']:.2f} | {r['compile_s']:.2f} | "
                   f"{r['latency_min_us']:.0f} |")
    if peer:
        out.append(f"| PoseLib `refine_generalized_relative_pose` (same problem, constrained "
                   f"start) |{' |' if versions else ''} | | | | {peer['latency_min_us']:.0f} |")
    return "\n".join(out)


def batched_table(batched, versions=False):
    """Markdown table of the rows of :func:`batched_compile` (timed)."""
    vh, vs = (" version |", "---|") if versions else ("", "")
    return "\n".join(
        [f"| dtype |{vh} problems | fusions | HLO instructions | compile + first call "
         "(s) | per problem (µs) |",
         f"|---|{vs}---|---|---|---|---|"]
        + [f"| {b['dtype']} |{' ' + b['version'] + ' |' if versions else ''} {b['problems']} | "
           f"{b['fusions']} | {b['instructions']} | {b['compile_and_first_s']:.2f} | "
           f"{b['per_problem_us']:.1f} |" for b in batched])


def _top_lines(rows, versions=False):
    return "\n\n".join(
        f"**`{r['estimator']}`**{', ' + r['version'] if versions else ''}: " + ", ".join(
            f"`{src}` {n}" for src, n in r["top_lines"]) for r in rows)


def page(args, rows, batched, peer, profiles, suite):
    """The benchmark page, ``(intro, sections, results)``: this commit's figures only
    (the rows of a ``--before`` version go to :func:`comparison`, never to the page)."""
    rows = [r for r in rows if r["version"] == NOW]
    batched = [b for b in batched if b["version"] == NOW]
    intro = (f"One problem of {args.points} correspondences (float64, 1 px; for the robust "
             f"estimator one with {args.outliers:.0%} of them wrong), each public "
             f"estimator through `jax.jit(..., compiler_options=COMPILER_OPTIONS)`. "
             f"Fusions: the `kLoop`, `kInput`, `kOutput` and `kCustom` fusions of the "
             f"optimized HLO (each one kernel, once per loop iteration where inside a "
             f"loop); instructions: every instruction of the optimized HLO module. Trace "
             f"and lower after `jax.clear_caches()`; trace, lower and compile times the "
             f"least of {args.compiles} compiles. Latency: a call of the compiled "
             f"program, PoseLib's refinement of the same problem from the constrained "
             f"estimate beside them. "
             + T.protocol({"the one-problem latency": args.calls,
                           "the batched pipeline": BATCH_REPEATS}, "mean"))
    runs = ", ".join(f"{r['kernels_per_call']:.0f} kernels in {r['latency_min_us']:.0f} µs"
                     for r in rows if r["estimator"] == "estimate_relative_pose")
    why = (f"Where a target is missed: one call of the pipeline runs {runs}; the count of "
           f"kernels alone does not set the latency (the "
           f"[design notes](../design.md#the-xlacpu-cost-model) measure fewer kernels "
           f"per call running no faster, and say what sets the compile time). The "
           f"throughput figures are where the time goes below.")
    lean = [r for r in rows if r["estimator"] == NO_MINIMAL]
    if lean:
        a, b = lean[0], next(r for r in rows if r["estimator"] == "estimate_relative_pose")
        why += (f" Without its start for rank-deficient linear systems (the minimal "
                f"solvers' start, traced as none) the pipeline has {a['fusions']} fusions "
                f"instead of {b['fusions']} and runs {a['kernels_per_call']:.0f} kernels "
                f"per call in {a['latency_min_us']:.0f} µs: that start sits in a branch "
                f"that problems which do not need it skip.")
    now = {b["dtype"]: b for b in batched}
    if {"float32", "float64"} <= set(now):
        f32, f64 = now["float32"], now["float64"]
        why += (f" The batched float32 program has {f32['fusions']} fusions and "
                f"{f32['instructions']} instructions against float64's {f64['fusions']} "
                f"and {f64['instructions']}; {f32['qr_fusions']} of its fusions (float64: "
                f"{f64['qr_fusions']}) come from the unrolled Householder QR "
                f"(`_linalg.qr_r`) by which the linear and constrained stages factor their "
                f"systems in float32 instead of forming them.")
    if suite:
        t = suite["total"]
        rest = t["wall_s"] - t["trace_s"] - t["lower_s"] - t["compile_s"]
        why += (f" The test suite's {suite['processes']} test processes spent "
                f"{t['wall_s']:.0f} s in its tests: {t['trace_s']:.0f} s tracing, "
                f"{t['lower_s']:.0f} s lowering and {t['compile_s']:.0f} s compiling "
                f"({t['compiles']:.0f} programs, {t['quick_compiles']:.0f} of them in "
                f"under 0.1 s each: the operations and small functions that the tests "
                f"run eagerly), "
                f"{rest:.0f} s running, in Python and in the processes that "
                f"tests start (the longest tests in [The test suite](#the-test-suite)).")
    sections = [("Targets", targets(rows, batched, peer, suite) + "\n\n" + why),
                ("Programs", programs_table(rows, peer))]
    if batched:
        sections.append(("The batched pipeline", f"`jax.jit(batched(estimate_relative_pose))` "
                         f"on {batched[0]['problems']} problems over {len(jax.devices())} CPU "
                         f"devices (`batch_size=32`): the first call (trace, compile, run; "
                         f"the least of {args.compiles}) and the per-problem time of the "
                         f"best of {BATCH_REPEATS} calls after a warm-up, the rows' calls "
                         f"taking turns.\n\n" + batched_table(batched)))
    if suite:
        sections.append(("The test suite", "`python -m pytest` (the repository's options: "
                         "a worker per core), each test's time summed by a plugin "
                         "(`experiments/_suite_profile.py`) from JAX's own events; the "
                         "longest tests:\n\n"
                         "| test | wall (s) | trace (s) | lower (s) | compile (s) | "
                         "programs compiled |\n|---|---|---|---|---|---|\n" + "\n".join(
                             f"| `{r['test']}` | {r['wall_s']:.1f} | {r['trace_s']:.1f} | "
                             f"{r['lower_s']:.1f} | {r['compile_s']:.1f} | {r['compiles']} |"
                             for r in suite["top"])))
    sections.append(("Source lines with the most kernels", "The fusions of the optimized "
                     "program counted by the innermost line of the library that their "
                     "operations come from (the HLO's stack frames): where the program's "
                     "size comes from.\n\n" + _top_lines(rows)))
    ptabs = []
    for pr in profiles:
        ptabs.append(f"**`{pr['estimator']}`**{' (half the matches wrong)' if 'robust' in pr['estimator'] else ''}: "
                     f"{pr['kernels_per_call']:.0f} kernels run per call, "
                     f"{pr['kernel_us']:.0f} µs of kernel time under the profiler.\n\n"
                     "| kernels of (innermost functions) | share of the kernel time |\n|---|---|\n"
                     + "\n".join(f"| `{k}` | {v / pr['kernel_us']:.1%} |" for k, v in pr["top"]))
    sections.append(("Where the time goes", "Each kernel's time in a `jax.profiler` trace of "
                     "five calls of the program, summed by the innermost two "
                     "functions of the library it comes from (`(no source)`: copies and "
                     "other kernels XLA adds). The profiler's cost per kernel inflates the "
                     "total and the share of many small kernels; the ranking is what "
                     "matters.\n\n" + "\n\n".join(ptabs)))
    results = dict(rows=rows, batched=batched, poselib=peer, profiles=profiles, suite=suite,
                   config={k: v for k, v in vars(args).items() if k != "argv"})
    return intro, sections, results


def comparison(args, rows, batched, peer=None):
    """This commit against the ``--before`` version (markdown; None without one): every
    table with a version column, the change of fusions and compile times, and the
    kernels per call of the pipeline. A development check: printed and written to
    ``--out``, never to the benchmark page."""
    if not any(r["version"] != NOW for r in rows):
        return None

    def change(name):
        a, b = [r for r in rows if r["estimator"] == name]
        return (f"`{name}` {a['fusions']} to {b['fusions']} fusions "
                f"({b['fusions'] / a['fusions'] - 1:+.0%}), XLA compile {a['compile_s']:.2f} "
                f"to {b['compile_s']:.2f} s ({b['compile_s'] / a['compile_s'] - 1:+.0%})")

    runs = ", ".join(f"{r['kernels_per_call']:.0f} kernels in {r['latency_min_us']:.0f} µs "
                     f"({r['version']})" for r in rows if r["estimator"] == "estimate_relative_pose")
    parts = [f"# Program size: this commit against {args.before}", "",
             f"Both versions measured in this process, the versions taking turns (trace, "
             f"lower and compile times the least of {args.compiles} compiles; latency the "
             f"best of {args.calls} calls after a warm-up, the programs taking turns).", "",
             "Fusions and compile times before and after: " + "; ".join(
                 change(n) for n in ("estimate_relative_pose", "estimate_relative_pose_robust"))
             + f". One call of the pipeline runs {runs}.", "",
             "## Programs", "", programs_table(rows, peer, versions=True), ""]
    if batched:
        parts += ["## The batched pipeline", "", batched_table(batched, versions=True), ""]
    parts += ["## Source lines with the most kernels", "", _top_lines(rows, versions=True), ""]
    return "\n".join(parts)


def write_outputs(args, rows, batched, peer, profiles, suite):
    """``--out``: ``summary.md`` (the page's sections), ``run.json`` (every row, both
    versions with ``--before``) and with ``--before`` ``before_after.md`` (also
    printed); the benchmark page only with ``--page-dir``."""
    import json

    intro, sections, results = page(args, rows, batched, peer, profiles, suite)
    before = comparison(args, rows, batched, peer)
    print(before or "\n\n".join(f"## {h}\n\n{body}" for h, body in sections
                                  if h in ("Targets", "Programs", "The batched pipeline")))
    argv = [__file__, *args.argv]
    os.makedirs(args.out, exist_ok=True)
    atomic_write(os.path.join(args.out, "summary.md"), "\n".join(
        [intro, ""] + [f"## {h}\n\n{body.strip()}\n" for h, body in sections]))
    if before:
        atomic_write(os.path.join(args.out, "before_after.md"), before)
    config = {k: v for k, v in vars(args).items() if k != "argv"}
    atomic_write(os.path.join(args.out, "run.json"), json.dumps(
        dict(stamp=stamp(argv), rows=rows, batched=batched, poselib=peer, profiles=profiles,
             suite=suite, config=config), indent=1, default=str) + "\n")
    print(f"wrote {os.path.relpath(args.out, os.getcwd())}/")
    write_page("program_size", "Program size", intro, sections, results,
               page_dir=args.page_dir, argv=argv)


if __name__ == "__main__":
    main()

"""The structure of the compiled programs: per public estimator, on one problem, the
number of fusions (kernels) and HLO instructions of the optimized program, the trace,
lower and XLA compile times, and the latency of a call; and which source lines
of gem_jax produce the most operations (from the lowered program's debug locations).

    python experiments/program_size.py                 # writes docs/benchmarks/program_size.md
    python experiments/program_size.py --points 50 --calls 50

The counts are deterministic for a given JAX version and options; the times are this
machine's. Compiled with ``gem_jax.COMPILER_OPTIONS`` (as the estimators are when
called directly).
"""

import argparse
import collections
import os
import re
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _report import add_page_argument, parse, write_page  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import gem_jax as gj  # noqa: E402

_FUSION = re.compile(r"= .*? fusion\(.*kind=(kLoop|kInput|kOutput|kCustom)")

_INSTR = re.compile(r"^\s+(ROOT )?%[\w.\-]+ = ", re.M)


def estimators(p, thr):
    o1, o2 = p.origins1, p.origins2
    return {
        "linear_17pt": (lambda a, b: gj.linear_17pt(a, b, throw=False), (p.lines1, p.lines2)),
        "constrained_17pt": (lambda a, b: gj.constrained_17pt(a, b, throw=False),
                             (p.lines1, p.lines2)),
        "refine": (lambda a, b, R, t: gj.refine(a, b, R, t, origins1=o1, origins2=o2,
                                                throw=False), (p.lines1, p.lines2, p.R, p.t)),
        "estimate_relative_pose": (lambda a, b: gj.estimate_relative_pose(
            a, b, origins1=o1, origins2=o2, throw=False), (p.lines1, p.lines2)),
        "estimate_relative_pose_robust": (lambda a, b, k: gj.estimate_relative_pose_robust(
            a, b, threshold=thr, origins1=o1, origins2=o2, key=k, throw=False),
            (p.lines1, p.lines2, jax.random.key(1))),
    }


_LOC_DEF = re.compile(r"^(#loc\d*) = loc\((.*)\)$", re.M)
_LOC_TOKEN = re.compile(r'"([^"]+\.py)":(\d+)|(#loc\d+)')
_OP_LOC = re.compile(r"^\s*(?:%\S+ = )?\"?(stablehlo|chlo)\.(\w+).*loc\((#loc\d+)\)\s*$", re.M)


def ops_per_source_line(lowered):
    """StableHLO operations (before XLA fuses them) per innermost gem_jax source line of
    their location (``file:line``), from the lowered module's debug locations."""
    text = lowered.as_text(debug_info=True)
    defs = dict(_LOC_DEF.findall(text))
    memo = {}

    def frames(alias, depth=0):
        if alias in memo or depth > 200:
            return memo.get(alias, [])
        out = []
        for f, line, ref in _LOC_TOKEN.findall(defs.get(alias, "")):
            out += [(f, int(line))] if f else frames(ref, depth + 1)
        memo[alias] = out
        return out

    count = collections.Counter()
    for _, _, alias in _OP_LOC.findall(text):
        own = [(f, n) for f, n in frames(alias) if f"{os.sep}gem_jax{os.sep}" in f]
        if own:
            count[f"{os.path.basename(own[0][0])}:{own[0][1]}"] += 1
    return count


def measure(name, fn, args, calls):
    f = jax.jit(fn, compiler_options=gj.COMPILER_OPTIONS)
    t0 = time.perf_counter()
    lowered = f.trace(*args).lower()
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    text = compiled.as_text()
    jax.block_until_ready(compiled(*args))
    ts = []
    for _ in range(calls):
        t3 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        ts.append(time.perf_counter() - t3)
    kinds = collections.Counter(m.group(1) for m in _FUSION.finditer(text))
    lines = ops_per_source_line(lowered)
    return dict(estimator=name, fusions=sum(kinds.values()), fusion_kinds=dict(kinds),
                instructions=len(_INSTR.findall(text)), trace_lower_s=t1 - t0,
                compile_s=t2 - t1, latency_min_us=min(ts) * 1e6,
                latency_median_us=float(np.median(ts)) * 1e6, top_lines=lines.most_common(12))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--outliers", type=float, default=0.25,
                    help="wrong matches of the robust estimator's problem")
    ap.add_argument("--calls", type=int, default=200, help="calls timed per estimator")
    add_page_argument(ap)
    args = parse(ap, argv)
    p = gj.sim.make_problem(jax.random.key(0), num_points=args.points, noise_px=1.0,
                            fov_deg=120.0, outlier_fraction=args.outliers)
    rows = []
    for name, (fn, a) in estimators(p, 2.0 / 800.0).items():
        rows.append(measure(name, fn, a, args.calls))
        r = rows[-1]
        print(f"{name}: {r['fusions']} fusions, {r['instructions']} instructions, "
              f"trace+lower {r['trace_lower_s']:.2f} s, compile {r['compile_s']:.2f} s, "
              f"latency {r['latency_min_us']:.0f} µs", flush=True)
    table = "\n".join(
        ["| estimator | fusions | HLO instructions | trace + lower (s) | XLA compile (s) "
         "| latency min (µs) | latency median (µs) |", "|---|---|---|---|---|---|---|"]
        + [f"| `{r['estimator']}` | {r['fusions']} | {r['instructions']} | "
           f"{r['trace_lower_s']:.2f} | {r['compile_s']:.2f} | {r['latency_min_us']:.0f} | "
           f"{r['latency_median_us']:.0f} |" for r in rows])
    tops = []
    for r in rows:
        tops.append(f"**`{r['estimator']}`**: " + ", ".join(
            f"`{src}` {n}" for src, n in r["top_lines"]))
    intro = (f"One problem of {args.points} correspondences (float64; the robust estimator's "
             f"with {args.outliers:.0%} wrong matches), each public estimator through "
             f"`jax.jit(..., compiler_options=gem_jax.COMPILER_OPTIONS)`. Fusions: the "
             f"`kLoop`, `kInput`, `kOutput` and `kCustom` fusions of the optimized HLO (each "
             f"one kernel); instructions: every instruction of the optimized HLO module. "
             f"Latency over {args.calls} calls of the compiled program.")
    print(table)
    write_page("program_size", "Program size", intro,
               [("Programs", table),
                ("Source lines with the most operations", "StableHLO operations of the lowered "
                 "program (before XLA fuses them into kernels) counted by the innermost "
                 "line of gem_jax in their location: where the program's size comes "
                 "from.\n\n" + "\n\n".join(tops))],
               dict(rows=rows, config={k: v for k, v in vars(args).items() if k != "argv"}),
               page_dir=args.page_dir, argv=[__file__, *args.argv])


if __name__ == "__main__":
    main()

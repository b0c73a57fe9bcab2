"""The README's headline table and the measured figures of the hand-written pages,
filled from the benchmark pages' JSON (``docs/benchmarks/*.json``, written by the
scripts that measured them); never typed.

    python experiments/report.py            # rewrite the tables and the figures
    python experiments/report.py --check    # exit 1 where one differs from the pages

The table sits between ``<!-- headline:start -->`` and ``<!-- headline:end -->`` in
README.md and docs/index.md. A figure sits between an inline marker pair,

    <!-- fig:robust_benchmark:success@0.7 -->0.980<!-- /fig -->

in any hand-written page (README.md, docs/*.md): the name before the first ``:`` is the
benchmark page whose JSON holds it, and ``FIGURES`` below maps each name to a function
of that JSON's ``results`` and a format. A measured number in a hand-written page is
either such a figure or a link to the page that has it.
"""

import argparse
import glob
import json
import math
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "docs", "benchmarks")
START, END = "<!-- headline:start -->", "<!-- headline:end -->"
TARGETS = {"README.md": "docs/benchmarks/", os.path.join("docs", "index.md"): "benchmarks/"}


def _load(name, folder=BENCH):
    try:
        with open(os.path.join(folder, f"{name}.json")) as fh:
            return json.load(fh)
    except OSError:
        return None


def _cell(success, rot_deg, ms, n=None):
    if success is None:
        return "—"
    extra = f", {n} problems" if n is not None else ""
    t = f"{ms:.3g} ms" if ms < 1000 else f"{ms / 1000:.3g} s"
    return f"{success:.3f} · {rot_deg:.4f}° · {t}{extra}"


def rows(folder=BENCH, link="docs/benchmarks/"):
    """The headline rows, as markdown table lines (header first)."""
    out = ["| benchmark | gem_jax | PoseLib | pycolmap |", "|---|---|---|---|"]
    rb = _load("robust_benchmark", folder)
    if rb:
        by = {}
        for r in rb["results"]["rows"]:
            by.setdefault(r["outliers"], {})[r["method"]] = r
        for frac in sorted(by):
            m = by[frac]
            ours = next((r for k, r in m.items() if k.startswith("gem_jax (first")), m.get("gem_jax"))
            cells = [_cell(ours["success"], ours["rot_median_deg"], ours["ms_per_problem"])]
            for peer in ("PoseLib", "pycolmap"):
                p = m.get(peer)
                cells.append(_cell(p["success"], p["rot_median_deg"], p["ms_per_problem"],
                                   p["problems"] if peer == "pycolmap" else None) if p else "—")
            out.append(f"| [{frac:.0%} wrong matches, {ours['problems']} problems]"
                       f"({link}robust_benchmark.md) | " + " | ".join(cells) + " |")
    cr = _load("colmap_rig", folder)
    if cr:
        s = cr["results"]["summary"]
        cells = [_cell(s[k]["success"], s[k]["rot_median_deg"], s[k]["ms_per_pair"])
                 if k in s else "—" for k in ("gem_jax", "PoseLib", "pycolmap")]
        out.append(f"| [COLMAP synthetic rig, {s['gem_jax']['pairs']} frame pairs]"
                   f"({link}colmap_rig.md) | " + " | ".join(cells) + " |")
    ns = _load("noise_sweep", folder)
    if ns:
        table = ns["results"]["summary"]
        pick = lambda m: next((r for r in table if r["method"] == m and r["noise_px"] == 1.0),  # noqa: E731
                              None)
        ours, pl = pick("refined_geometric"), pick("poselib")
        if ours:
            cell = lambda r: (f"{1 - r['failure_rate']:.3f} · {r['rot_median']:.4f}°"  # noqa: E731
                              if r else "—")
            out.append(f"| [refinement from the same start, 1 px, {ours['trials']} problems]"
                       f"({link}noise_sweep.md) | {cell(ours)} | {cell(pl)} | — |")
    return out


def table(folder=BENCH, link="docs/benchmarks/"):
    return "\n".join([
        "Success rate (rotation error < 1°) · median rotation error · time per problem "
        "(gem_jax batched over the machine's cores, the peers per call on one core), "
        "from the benchmark pages:",
        "",
        *rows(folder, link),
    ])


# -- figures in the hand-written pages ---------------------------------------------------

FIG = re.compile(r"<!-- fig:(?P<name>[^\s>]+) -->(?P<value>.*?)<!-- /fig -->")


def _pick(rows, **match):
    """The one row of ``rows`` whose fields equal ``match``; KeyError where none does."""
    hits = [r for r in rows if all(r.get(k) == v for k, v in match.items())]
    if len(hits) != 1:
        raise KeyError(f"{len(hits)} rows with {match}")
    return hits[0]


def _robust(frac, field, method="gem_jax"):
    return lambda r: _pick(r["rows"], method=method, outliers=frac)[field]


def _matched(method, field):  # the robust page's matcher-like problems
    return lambda r: _pick(r["matched"], method=method)[field]


def _fuzz(config, field):
    return lambda r: _pick(r["rows"], config=config)[field]


def _fuzz_code(config, code):  # a count of one failure code (0 where none came back)
    return lambda r: _pick(r["rows"], config=config)["failure_codes"].get(code, 0)


def _fuzz_total(field):
    return lambda r: sum(row[field] for row in r["rows"])


def _stage(stage, dtype, batch, field="per_problem_us"):
    return lambda r: _pick(r["rows"], stage=stage, dtype=dtype, batch=batch)[field]


def _latency(options, field):  # one problem through jax.jit(estimate_relative_pose)
    return lambda r: next(x for x in r["latency"]["gem_jax"]
                          if x["options"].startswith(options))[field]


def _hopeless(n, field):  # the pairs with no true match
    return lambda r: _pick(r["hopeless"], n=n)[field]


def _sweep_ratio(reduce):  # refined over PoseLib's median rotation error, noise > 0
    def f(r):
        by = {(x["method"], x["noise_px"]): x["rot_median"] for x in r["summary"]}
        return reduce(by[("refined_geometric", n)] / by[("poselib", n)]
                      for (m, n) in by if m == "poselib" and n > 0)
    return f


# name -> (function of the JSON's "results", format). The name's first part (before
# ":") is the JSON file, docs/benchmarks/<part>.json; the rest says what it is.
FIGURES = {
    # robust_benchmark.json: gem_jax (squared loss) on all the problems of a level
    "robust_benchmark:success@0.7": (_robust(0.7, "success"), "{:.3f}"),
    "robust_benchmark:problems@0.7": (_robust(0.7, "problems"), "{:,}"),
    "robust_benchmark:failure_codes@0.7": (_robust(0.7, "codes_not_successful"), "{:,}"),
    "robust_benchmark:wrong_successes@0.7": (  # success codes 1° or more off
        lambda r: (lambda x: x["solved"] - round(x["success"] * x["problems"]))(
            _pick(r["rows"], method="gem_jax", outliers=0.7)), "{:,}"),
    "robust_benchmark:first_call_s@0.1": (_robust(0.1, "first_call_s"), "{:.1f}"),
    "robust_benchmark:mean_samples@0.5": (_robust(0.5, "mean_samples"), "{:,.1f}"),
    "robust_benchmark:mean_samples@0.7": (_robust(0.7, "mean_samples"), "{:,.0f}"),
    "robust_benchmark:misses@0.7": (  # problems without a success within 1°
        lambda r: (lambda x: x["problems"] - round(x["success"] * x["problems"]))(
            _pick(r["rows"], method="gem_jax", outliers=0.7)), "{:,}"),
    "robust_benchmark:ms_per_problem@0.5": (_robust(0.5, "ms_per_problem"), "{:.2f}"),
    # the score-guided rows: their mean samples over the uniform sampler's, the score
    "robust_benchmark:guided_samples_ratio@0.7": (
        lambda r: _pick(r["rows"], method="gem_jax, score-guided", outliers=0.7)[
            "samples_vs_uniform"], "{:.2f}"),
    "robust_benchmark:guided_auroc@0.7": (
        lambda r: _pick(r["rows"], method="gem_jax, score-guided", outliers=0.7)[
            "score_auroc"], "{:.2f}"),
    # the robust page's matcher-like problems (make_matched_problem)
    "robust_benchmark:matched.success": (_matched("gem_jax", "success"), "{:.3f}"),
    "robust_benchmark:matched.success.poselib": (_matched("PoseLib", "success"), "{:.3f}"),
    "robust_benchmark:matched.over_twice_floor": (_matched("gem_jax", "over_twice_floor"),
                                                   "{:.3f}"),
    "robust_benchmark:matched.over_twice_floor.poselib": (
        _matched("PoseLib", "over_twice_floor"), "{:.3f}"),
    # benchmark.json: the speed page
    "benchmark:latency.trace_lower_s": (_latency("gem_jax", "trace_lower_s"), "{:.2f}"),
    "benchmark:latency.compile_s": (_latency("gem_jax", "compile_s"), "{:.2f}"),
    "benchmark:latency.compile_s.xla_default": (_latency("XLA default", "compile_s"),
                                                "{:.2f}"),
    "benchmark:latency.compile_saved": (
        lambda r: 1 - _latency("gem_jax", "compile_s")(r)
        / _latency("XLA default", "compile_s")(r), "{:.0%}"),
    "benchmark:pipeline.compile_s@4096": (_stage("pipeline", "float64", 4096, "compile_s"),
                                          "{:.1f}"),
    "benchmark:pipeline.us@4096": (_stage("pipeline", "float64", 4096), "{:.1f}"),
    "benchmark:pipeline_one_device.us@4096": (
        _stage("pipeline, one device", "float64", 4096), "{:.1f}"),
    "benchmark:pipeline.two_devices_over_one@4096": (  # one device's time over two's
        lambda r: _stage("pipeline, one device", "float64", 4096)(r)
        / _stage("pipeline", "float64", 4096)(r), "{:.2f}"),
    "benchmark:optimistix_vs_builtin": (  # solver="optimistix" over the built-in's time
        lambda r: next(x for x in r["backends"]
                       if "solver='optimistix'" in x["backend"])["vs_builtin"], "{:.2f}"),
    "benchmark:linear.us.float64@4096": (_stage("linear", "float64", 4096), "{:.1f}"),
    "benchmark:linear.us.float32@4096": (_stage("linear", "float32", 4096), "{:.1f}"),
    # scaling.json: a pair with no true match
    "scaling:hopeless.samples@1000": (_hopeless(1000, "samples"), "{:,}"),
    "scaling:hopeless.samples@100": (_hopeless(100, "samples"), "{:,}"),
    # program_size.json: one problem through jax.jit, the rows of this checkout
    "program_size:instructions@estimate_relative_pose_robust": (
        lambda r: _pick(r["rows"], version="this commit",
                        estimator="estimate_relative_pose_robust")["instructions"], "{:,}"),
    "program_size:kernels_per_call@estimate_relative_pose": (
        lambda r: _pick(r["rows"], version="this commit",
                        estimator="estimate_relative_pose")["kernels_per_call"], "{:,.0f}"),
    # noise_sweep.json
    "noise_sweep:refined_over_poselib.min": (_sweep_ratio(min), "{:.2f}"),
    "noise_sweep:refined_over_poselib.max": (_sweep_ratio(max), "{:.2f}"),
    # fuzz.json
    "fuzz:problems": (lambda r: r["total"], "{:,}"),
    "fuzz:configs": (lambda r: len(r["rows"]), "{}"),
    "fuzz:minutes": (lambda r: _fuzz_total("seconds")(r) / 60, "{:.0f}"),
    "fuzz:crashes": (_fuzz_total("crashes"), "{:,}"),
    "fuzz:silent_failures": (_fuzz_total("silent_failures"), "{:,}"),
    "fuzz:failures_with_pose": (_fuzz_total("failures_with_pose"), "{:,}"),
    "fuzz:problems@float32_1px": (_fuzz("float32_1px", "problems"), "{:,}"),
    "fuzz:f32_over_f64_median@float32_1px": (_fuzz("float32_1px", "f32_over_f64_median"),
                                             "{:.4f}"),
    "fuzz:f32_failures@float32_1px": (_fuzz("float32_1px", "f32_failures"), "{:,}"),
    "fuzz:f64_failures@float32_1px": (_fuzz("float32_1px", "f64_failures"), "{:,}"),
    "fuzz:median_rot_deg@default_1px": (_fuzz("default_1px", "median_rot_deg"), "{:.4f}"),
    "fuzz:median_rot_deg@offset_1e4_km_units_1px": (
        _fuzz("offset_1e4_km_units_1px", "median_rot_deg"), "{:.4f}"),
    "fuzz:failures@offset_1e4_km_units_1px": (
        lambda r: (lambda x: x["problems"] - x["successes"])(
            _pick(r["rows"], config="offset_1e4_km_units_1px")), "{:,}"),
    "fuzz:problems@far_translation_30pts_1px": (
        _fuzz("far_translation_30pts_1px", "problems"), "{:,}"),
    "fuzz:gross_over_5deg@far_translation_30pts_mixed_1px": (
        _fuzz("far_translation_30pts_mixed_1px", "gross_over_5deg"), "{:,}"),
    "fuzz:gross_over_5deg@far_translation_30pts_1px": (
        _fuzz("far_translation_30pts_1px", "gross_over_5deg"), "{:,}"),
    "fuzz:rays_behind@far_translation_30pts_mixed_1px": (
        _fuzz_code("far_translation_30pts_mixed_1px", "rays_behind"), "{:,}"),
    "fuzz:rays_behind@far_translation_30pts_1px": (
        _fuzz_code("far_translation_30pts_1px", "rays_behind"), "{:,}"),
    "fuzz:problems@noise_10px": (_fuzz("noise_10px", "problems"), "{:,}"),
    "fuzz:gross_over_5deg@noise_10px": (_fuzz("noise_10px", "gross_over_5deg"), "{:,}"),
    "fuzz:t_dir_over_5deg@noise_10px": (_fuzz("noise_10px", "t_dir_over_5deg"), "{:,}"),
    "fuzz:max_steps@noise_10px": (_fuzz_code("noise_10px", "nonlinear_max_steps_reached"),
                                  "{:,}"),
    "fuzz:problems@distant_points_1px": (_fuzz("distant_points_1px", "problems"), "{:,}"),
    "fuzz:t_dir_over_5deg@distant_points_1px": (
        _fuzz("distant_points_1px", "t_dir_over_5deg"), "{:,}"),
    "fuzz:max_steps@distant_points_1px": (
        _fuzz_code("distant_points_1px", "nonlinear_max_steps_reached"), "{:,}"),
}


def figure(name, folder=BENCH):
    """The text of figure ``name``, from its benchmark page's JSON. KeyError where the
    table has no such figure or the JSON no such field."""
    if name not in FIGURES:
        raise KeyError(f"no figure {name!r} in FIGURES (experiments/report.py)")
    page = name.split(":", 1)[0]
    data = _load(page, folder)
    if data is None:
        raise KeyError(f"{name}: no {page}.json in {os.path.relpath(folder, ROOT)}")
    fn, fmt = FIGURES[name]
    try:
        value = fn(data["results"])
    except (KeyError, IndexError, StopIteration, TypeError, ZeroDivisionError) as e:
        raise KeyError(f"{name}: not in {page}.json ({type(e).__name__}: {e})") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise KeyError(f"{name}: {value} in {page}.json")
    return fmt.format(value)


def fill(text, folder=BENCH):
    """``text`` with every figure marker's content rewritten from the JSON, the stale
    markers as ``(line, name, old, new)`` and the broken ones as ``(line, message)``."""
    stale, broken = [], []

    def sub(m):
        line = text.count("\n", 0, m.start()) + 1
        if not text[text.rfind("\n", 0, m.start()) + 1: m.start()].strip():
            # Markdown reads a line that opens with a comment as an HTML block.
            broken.append((line, f"{m['name']}: a marker may not open a line (it ends the "
                                 "paragraph in Markdown): put a word before it"))
        try:
            new = figure(m["name"], folder)
        except KeyError as e:
            broken.append((line, e.args[0]))
            return m[0]
        if new != m["value"]:
            stale.append((line, m["name"], m["value"], new))
        return f"<!-- fig:{m['name']} -->{new}<!-- /fig -->"

    new = FIG.sub(sub, text)
    starts = {m.start() for m in FIG.finditer(text)}
    broken += [(text.count("\n", 0, m.start()) + 1, "a marker without its <!-- /fig -->")
               for m in re.finditer(r"<!-- ?fig\b", text) if m.start() not in starts]
    return new, stale, sorted(broken)


def pages():
    """The hand-written pages (the benchmark pages are written by the scripts)."""
    return ["README.md"] + sorted(os.path.relpath(p, ROOT)
                                  for p in glob.glob(os.path.join(ROOT, "docs", "*.md")))


def render(text, block):
    i, j = text.index(START), text.index(END)
    return text[: i + len(START)] + "\n" + block + "\n" + text[j:]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action=argparse.BooleanOptionalAction, default=False,
                    help="exit 1 where a table or a figure differs from the pages, rewriting "
                         "none")
    args = ap.parse_args(argv)
    stale, broken = [], []
    for target in pages():
        path = os.path.join(ROOT, target)
        with open(path) as fh:
            text = fh.read()
        new = render(text, table(link=TARGETS[target])) if target in TARGETS else text
        if new != text:
            stale.append(f"{target}: the headline table")
        new, figs, bad = fill(new)
        stale += [f"{target}:{n}: {name} is {old!r}, the JSON gives {val!r}"
                  for n, name, old, val in figs]
        broken += [f"{target}:{n}: {msg}" for n, msg in bad]
        if new != text and not args.check:
            with open(path, "w") as fh:
                fh.write(new)
    for msg in broken:
        print(f"broken figure: {msg}", file=sys.stderr)
    if args.check and stale:
        print("out of date (run python experiments/report.py):\n  " + "\n  ".join(stale),
              file=sys.stderr)
        return 1
    if not args.check and stale:
        print("rewrote:\n  " + "\n  ".join(stale))
    elif not broken:
        print("up to date")
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())

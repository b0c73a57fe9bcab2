"""The README's headline table, filled from the benchmark pages' JSON
(``docs/benchmarks/*.json``, written by the scripts that measured them); never typed.

    python experiments/report.py            # rewrite the table in README.md and docs/index.md
    python experiments/report.py --check    # exit 1 where a table differs from the pages

The table sits between ``<!-- headline:start -->`` and ``<!-- headline:end -->``.
"""

import argparse
import json
import os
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


def render(text, block):
    i, j = text.index(START), text.index(END)
    return text[: i + len(START)] + "\n" + block + "\n" + text[j:]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action=argparse.BooleanOptionalAction, default=False,
                    help="exit 1 where a table differs from the pages, rewriting none")
    args = ap.parse_args(argv)
    stale = []
    for target, link in TARGETS.items():
        path = os.path.join(ROOT, target)
        with open(path) as fh:
            text = fh.read()
        new = render(text, table(link=link))
        if new != text:
            stale.append(target)
            if not args.check:
                with open(path, "w") as fh:
                    fh.write(new)
    if args.check and stale:
        print(f"headline table out of date in {', '.join(stale)}: run "
              f"python experiments/report.py", file=sys.stderr)
        return 1
    print("up to date" if not stale else f"rewrote {', '.join(stale)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The README and the documentation: every ``python`` block runs as it stands, the site
builds in strict mode, the API reference lists every public name, the README is short
and its headline table and the hand-written pages' figures are the ones the benchmark
pages give."""

import glob
import importlib.util
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "experiments"))
import report  # noqa: E402

# Hand-written pages (the benchmark pages are written by the experiment scripts).
PAGES = sorted(["README.md"] + [os.path.relpath(p, ROOT) for p in glob.glob(
    os.path.join(ROOT, "docs", "*.md"))])
_BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def _blocks(page):
    with open(os.path.join(ROOT, page)) as fh:
        return _BLOCK.findall(fh.read())


# All blocks run in order in one fresh interpreter, each in its own namespace: blocks
# that make the same call share its compilation, as in one program of a reader's. A
# block that needs a peer of the experiments extra (PoseLib, pycolmap) is skipped where
# that is not installed (CI installs it).
_RUNNER = """
import sys, time, traceback
T0 = time.time()
for page, i, src in {blocks!r}:
    try:
        exec(compile(src, f"{{page}} python block {{i}}", "exec"), {{"__name__": "__main__"}})
    except ModuleNotFoundError as e:
        if e.name not in ("poselib", "pycolmap"):
            traceback.print_exc()
            sys.exit(f"{{page}}: python block {{i}} failed")
        print(f"{{page}}: python block {{i}} skipped: {{e.name}} is not installed")
        continue
    except Exception:
        traceback.print_exc()
        sys.exit(f"{{page}}: python block {{i}} failed")
    print(f"{{page}}: python block {{i}} ran", round(time.time() - T0, 1), flush=True)
"""


def test_python_blocks_run():
    blocks = [(p, i + 1, b) for p in PAGES for i, b in enumerate(_blocks(p))]
    # A block that sets JAX's device count must come before JAX starts its backend.
    blocks.sort(key=lambda x: "jax_num_cpu_devices" not in x[2])
    assert len(blocks) >= 10
    proc = subprocess.run([sys.executable, "-c", _RUNNER.format(blocks=blocks)], cwd=ROOT,
                          capture_output=True, text=True, timeout=1200)
    print(proc.stdout)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]


def test_readme_is_short_and_for_users():
    with open(os.path.join(ROOT, "README.md")) as fh:
        text = fh.read()
    assert len(text.splitlines()) <= 150
    heads = [h for h in re.findall(r"^## (.*)$", text, re.M)]
    order = ["Install", "Two commands", "Quick example", "Headline", "Documentation",
             "Citing", "License"]
    found = [next(i for i, h in enumerate(heads) if h.startswith(o)) for o in order]
    assert found == sorted(found), heads
    ex = _blocks("README.md")
    assert len(ex) == 1 and len(ex[0].splitlines()) <= 20


def test_no_diary_in_readme_docs_code_or_tests():
    """No dated history or task numbers outside the benchmark pages (whose stamps
    carry the date of their run)."""
    files = PAGES + [os.path.relpath(p, ROOT) for pat in ("gem_jax/*.py", "tests/*.py",
                                                          "experiments/*.py")
                     for p in glob.glob(os.path.join(ROOT, pat))]
    words = re.compile(r"\bsessions?\b(?!\")|\b20\d\d-\d\d-\d\d\b|\b(issue|task) \d+",
                       re.I)
    hits = []
    for f in files:
        if f.endswith("test_docs.py"):
            continue
        with open(os.path.join(ROOT, f)) as fh:
            for n, line in enumerate(fh, 1):
                if words.search(line.replace('scope="session"', "")):
                    hits.append(f"{f}:{n}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)


def test_api_reference_lists_every_public_name():
    import gem_jax
    from gem_jax import sim

    pages = [(gem_jax, "gem_jax.md"), (sim, "sim.md")]
    if importlib.util.find_spec("pycolmap") is not None:
        import gem_jax.colmap

        pages.append((gem_jax.colmap, "colmap.md"))
    for mod, page in pages:
        with open(os.path.join(ROOT, "docs", "api", page)) as fh:
            listed = set(re.findall(r"^::: ([\w.]+)$", fh.read(), re.M))
        public = {f"{mod.__name__}.{n}" for n in dir(mod)
                  if not n.startswith("_") and not isinstance(getattr(mod, n), type(sys))}
        public |= {f"{mod.__name__}.__version__"} if hasattr(mod, "__version__") else set()
        assert public == listed, (public - listed, listed - public)


def test_headline_table_is_generated_from_the_pages():
    assert report.main(["--check"]) == 0
    with open(os.path.join(ROOT, "README.md")) as fh:
        readme = fh.read()
    assert len(report.rows()) <= 2 + 8
    for line in report.rows()[2:]:
        assert line in readme


def test_headline_table_from_a_tiny_page(tmp_path):
    """The generator on a page the noise sweep's writer makes: the row carries the
    page's figures."""
    import json

    (tmp_path / "noise_sweep.json").write_text(json.dumps(dict(stamp={}, results=dict(
        summary=[dict(method="refined_geometric", noise_px=1.0, trials=7,
                      failure_rate=0.0, rot_median=0.0123),
                 dict(method="poselib", noise_px=1.0, trials=7, failure_rate=1 / 7,
                      rot_median=0.0456)]))))
    rows = report.rows(str(tmp_path), link="x/")
    assert rows[2] == ("| [refinement from the same start, 1 px, 7 problems](x/noise_sweep.md) "
                       "| 1.000 · 0.0123° | 0.857 · 0.0456° | — |")


def test_figures_in_the_pages_are_the_benchmark_pages():
    """Every figure marker of a hand-written page holds what its benchmark page's JSON
    gives and names a figure of ``report.FIGURES`` that the JSON has; every figure of
    the table is used somewhere."""
    used, problems = set(), []
    for page in report.pages():
        with open(os.path.join(ROOT, page)) as fh:
            text = fh.read()
        used |= {m["name"] for m in report.FIG.finditer(text)}
        _, stale, broken = report.fill(text)
        problems += [f"{page}:{n}: {name} is {old!r}, the JSON gives {new!r}"
                     for n, name, old, new in stale]
        problems += [f"{page}:{n}: {msg}" for n, msg in broken]
    assert not problems, "\n".join(problems) + "\n(python experiments/report.py rewrites them)"
    assert set(report.FIGURES) == used, f"figures no page uses: {set(report.FIGURES) - used}"


def test_figure_markers_on_a_tiny_page(tmp_path):
    """The figure filler on a page of its own: a right figure stays, a stale one is
    rewritten and reported; a figure the table or the JSON lacks, a marker left open and
    one that opens a line (Markdown would end the paragraph there) are reported as
    broken."""
    import json

    (tmp_path / "scaling.json").write_text(json.dumps(dict(stamp={}, results=dict(
        hopeless=[dict(n=100, samples=1234)]))))
    fig = "<!-- fig:scaling:hopeless.samples@{} -->{}<!-- /fig -->"
    text = "\n".join([f"a {fig.format(100, '1,234')} b", f"c {fig.format(100, '999')} d",
                      f"e {fig.format(1000, '1')}", "f <!-- fig:scaling:nothing -->1<!-- /fig -->",
                      "g <!-- fig:scaling:hopeless.samples@100 -->1",
                      "  " + fig.format(100, "1,234"), ""])
    new, stale, broken = report.fill(text, str(tmp_path))
    assert stale == [(2, "scaling:hopeless.samples@100", "999", "1,234")]
    assert [n for n, _ in broken] == [3, 4, 5, 6], broken
    lines = new.splitlines()
    assert lines[:2] == [f"a {fig.format(100, '1,234')} b", f"c {fig.format(100, '1,234')} d"]
    assert lines[2:] == text.splitlines()[2:]


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None,
                    reason="the docs extra is not installed")
def test_mkdocs_build_strict(tmp_path):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q",
                           "-d", str(tmp_path / "site")], cwd=ROOT, capture_output=True,
                          text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

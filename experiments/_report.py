"""Benchmark pages written by the scripts that measure them.

The experiment scripts write their own files under ``--out`` (default
``results/<name>/``, not tracked) and end with :func:`write_page`, which writes a
markdown page for the documentation site and, beside it, the same results as JSON
(``<name>.md``, ``<name>.json``) only when asked: ``--page-dir DIR``. The published
pages are regenerated with ``--page-dir docs/benchmarks`` (the command of each is listed
in ``docs/benchmarks/index.md``). Both files are stamped with the exact command, the
date, the machine, the versions and the git commit of the code that measured them.
``experiments/report.py`` fills the README's headline table from those JSON files.
Writes are atomic (a temporary file renamed over the target), so a killed run never
leaves half a page.
"""

import datetime
import importlib.metadata as md
import json
import os
import platform
import shlex
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS_BENCHMARKS = os.path.join(ROOT, "docs", "benchmarks")
PACKAGES = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy", "poselib",
            "pycolmap", "gem_jax")


def atomic_write(path, text):
    """Write ``text`` to ``path`` through a temporary file in the same folder and a
    rename: readers see the old file or the new one, never a part."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _cpu_model():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _git(*args):
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None


def commit():
    """The commit of the measured code, ``+dirty`` where ``gem_jax/`` or
    ``experiments/`` differ from it (None outside a git checkout)."""
    head = _git("rev-parse", "--short=12", "HEAD")
    if head is None:
        return None
    dirty = _git("status", "--porcelain", "--", "gem_jax", "experiments")
    return head + ("+dirty" if dirty else "")


def versions():
    out = {"python": platform.python_version()}
    for p in PACKAGES:
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return out


_START = {}


def parse(ap, argv=None):
    """``ap.parse_args(argv)`` with the arguments kept as ``.argv`` (for the stamp); the
    commit is read now, at the start of the run: the code that is measured."""
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    _START["commit"] = commit()
    return args


def stamp(argv=None):
    """Command (``argv``: the script's path, then its arguments), UTC date, machine,
    versions and commit of this run, as a dict."""
    import jax

    argv = sys.argv if argv is None else argv
    script = os.path.relpath(os.path.abspath(argv[0]), ROOT) if argv else "?"
    devices = jax.devices()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return dict(
        command=shlex.join(["python", script, *argv[1:]]),
        date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        machine=dict(cpu=_cpu_model(), cores=cores, system=platform.platform(),
                     backend=jax.default_backend(), devices=len(devices),
                     device_kind=devices[0].device_kind, processes=jax.process_count()),
        versions=versions(),
        commit=_START["commit"] if "commit" in _START else commit(),
    )


def stamp_markdown(s):
    m = s["machine"]
    v = ", ".join(f"{k} {val}" for k, val in s["versions"].items())
    return "\n".join([
        "| | |",
        "|---|---|",
        f"| command | `{s['command']}` |",
        f"| date | {s['date']} |",
        f"| machine | {m['cpu']}, {m['cores']} cores; {m['devices']} {m['backend']} "
        f"device(s) ({m['device_kind']}), {m['processes']} process(es); {m['system']} |",
        f"| versions | {v} |",
        f"| commit | `{s['commit']}` |",
    ])


def page_paths(name, page_dir=None):
    """``(markdown, json)`` paths of the page ``name`` in ``page_dir`` (default: the
    published pages' folder, ``docs/benchmarks``)."""
    d = DOCS_BENCHMARKS if page_dir is None else page_dir
    return os.path.join(d, f"{name}.md"), os.path.join(d, f"{name}.json")


def write_page(name, title, intro, sections, results, page_dir=None, argv=None):
    # argv: [script, *arguments]; the scripts pass [__file__, *args.argv].
    """Write ``<page_dir>/<name>.md`` and ``<name>.json``; with no ``page_dir`` (None, the
    default of ``--page-dir``, or ``""``) nothing.

    ``intro``: markdown paragraphs (the protocol); ``sections``: ``(heading, markdown)``
    pairs (the tables); ``results``: a JSON-serializable dict of the measured figures.
    Returns the stamp."""
    s = stamp(argv)
    if not page_dir:
        return s
    md_path, json_path = page_paths(name, page_dir)
    parts = [f"# {title}", "",
             "<!-- Written by the script named below; do not edit by hand. -->", "",
             intro.strip(), "", "## This run", "", stamp_markdown(s), ""]
    for heading, body in sections:
        parts += [f"## {heading}", "", body.strip(), ""]
    atomic_write(md_path, "\n".join(parts))
    atomic_write(json_path, json.dumps(dict(stamp=s, results=results), indent=1,
                                       default=_json_default) + "\n")
    print(f"wrote {os.path.relpath(md_path, os.getcwd())} and its .json")
    return s


def _json_default(x):
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:
        pass
    return str(x)


def add_out_argument(ap, name, what="the run's files"):
    """``--out``: the folder of ``what`` (default ``results/<name>``); every script
    writes its files inside it."""
    ap.add_argument("--out", default=os.path.join(ROOT, "results", name), metavar="DIR",
                    help=f"folder of {what} (default results/{name})")


def add_page_argument(ap):
    """``--page-dir``: the folder to write the benchmark page into (default: none, the
    run writes only under ``--out``; ``docs/benchmarks``: the published page)."""
    ap.add_argument("--page-dir", default=None, metavar="DIR",
                    help="also write the benchmark page and its JSON into DIR "
                         "(default: no page; --page-dir docs/benchmarks rewrites the "
                         "published one)")


class Capture:
    """Tee of ``sys.stdout`` inside a ``with`` block; ``.text`` is what was printed."""

    def __enter__(self):
        import io

        self._out, self._buf = sys.stdout, io.StringIO()
        outer = self

        class _Tee:
            def write(self, s):
                outer._out.write(s)
                outer._buf.write(s)
                return len(s)

            def flush(self):
                outer._out.flush()

        sys.stdout = _Tee()
        return self

    def __exit__(self, *exc):
        sys.stdout = self._out
        self.text = self._buf.getvalue()
        return False


def printed_sections(text):
    """The markdown tables of printed output, each under the line printed just before it
    (its caption: the heading is the caption up to its first colon), then the rest of
    the printed lines as one ``text`` block ("Printed figures"), as ``(heading,
    markdown)`` pairs."""
    lines = text.splitlines()
    out, rest, i = [], [], 0
    while i < len(lines):
        if lines[i].startswith("|"):
            j = i
            while j < len(lines) and lines[j].startswith("|"):
                j += 1
            caption = rest.pop().strip() if rest and rest[-1].strip() else ""
            head = caption.split(":")[0].strip() or "Table"
            out.append((head, (caption + "\n\n" if caption else "") + "\n".join(lines[i:j])))
            i = j
            continue
        rest.append(lines[i])
        i += 1
    rest = [x for x in rest if x.strip()]
    if rest:
        out.append(("Printed figures", "```text\n" + "\n".join(rest) + "\n```"))
    return out

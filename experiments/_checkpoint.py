"""Units of work kept on disk, so that a killed run goes on where it stopped.

A script splits its run into numbered units (a noise level, a fuzz configuration, a
frame pair) and writes each finished one to ``<--out>/checkpoints/NNN.json``, with the
run's key: the arguments that change its results. With ``--resume`` a unit whose file
holds the same key is read back instead of computed again. With several processes
(``jax.distributed``) process 0 reads and writes the files, and every process learns
from it whether a unit is on disk (:func:`_common.agree`), so that they skip it
together.

    ckpt = Checkpoint(args)
    for i, level in enumerate(levels):
        found, rows = ckpt.load(i)
        if not found:
            rows = compute(level)       # every process, its share
            ckpt.save(i, rows)          # process 0
"""

import argparse
import json
import os

import jax

from _common import agree
from _report import atomic_write

FOLDER = "checkpoints"

# Arguments that never change a run's results: where it writes, whether it resumes,
# how its processes meet.
NOT_IN_KEY = ("resume", "out", "page_dir", "argv", "coordinator", "num_processes",
              "process_id")


def add_resume_argument(ap, units):
    """``--resume/--no-resume`` (default off), its help naming the script's ``units``
    (e.g. ``"noise levels"``)."""
    ap.add_argument("--resume", action=argparse.BooleanOptionalAction, default=False,
                    help=f"keep the {units} that an earlier run with the same arguments "
                         f"wrote to --out/{FOLDER}/ (each is written there as it finishes)")


def run_key(args, ignore=()):
    """The run's arguments (``vars(args)``, sorted by name) but those of
    :data:`NOT_IN_KEY` and ``ignore``: a dict, as it reads back from JSON."""
    skip = NOT_IN_KEY + tuple(ignore)
    key = {k: v for k, v in sorted(vars(args).items()) if k not in skip}
    return json.loads(json.dumps(key))


class Checkpoint:
    """The units of one run in ``<args.out>/checkpoints/``.

    ``key``: what a saved unit must have been computed with to be kept (default
    :func:`run_key` of ``args``). ``every_process``: True where every process goes
    through the units and calls :meth:`load` for each (they then agree on process 0's
    answer); False where only process 0 does.
    """

    def __init__(self, args, key=None, every_process=True):
        self.folder = os.path.join(args.out, FOLDER)
        self.resume = args.resume
        self.key = run_key(args) if key is None else json.loads(json.dumps(key))
        self.every_process = every_process

    def path(self, unit):
        """The file of unit number ``unit``."""
        return os.path.join(self.folder, f"{unit:03d}.json")

    def load(self, unit):
        """``(found, value)``: whether ``--resume`` found ``unit`` saved with this key
        (on every process, process 0's answer), and the saved value on process 0
        (None elsewhere, and where not found). An unreadable file counts as none."""
        record = None
        if self.resume and jax.process_index() == 0:
            try:
                with open(self.path(unit)) as fh:
                    record = json.load(fh)
            except (OSError, ValueError):
                pass
            if not isinstance(record, dict) or record.get("key") != self.key:
                record = None
        found = record is not None
        if self.every_process:
            found = agree(found)
        return found, None if record is None else record["value"]

    def save(self, unit, value):
        """Write ``unit``'s ``value`` (JSON-serializable; floats read back exactly)
        with the key, atomically, on process 0 (nothing on the others)."""
        if jax.process_index() == 0:
            atomic_write(self.path(unit), json.dumps(dict(key=self.key, value=value)))

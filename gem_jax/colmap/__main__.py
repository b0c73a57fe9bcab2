"""``python -m gem_jax.colmap DATABASE``: rig-aware geometric verification of a COLMAP
database, in place (keep a copy), then a summary. ``--help`` lists the options."""

import argparse
import os
import sys


def _parser():
    ap = argparse.ArgumentParser(
        prog="python -m gem_jax.colmap",
        description="Verify the matches of a COLMAP database with gem_jax's rig-aware "
                    "robust estimator and replace its two-view geometries (in place: "
                    "keep a copy), then print a summary.")
    ap.add_argument("database", help="the COLMAP database (database.db)")
    ap.add_argument("--threshold-px", type=float, default=2.0,
                    help="the largest error of an inlier, in pixels (default 2)")
    ap.add_argument("--min-num-inliers", type=int, default=15,
                    help="the fewest inliers of a verified image pair, as COLMAP's "
                         "min_num_inliers (default 15)")
    ap.add_argument("--poses", default=None, metavar="JSON",
                    help="also write each frame pair's rig2_from_rig1 and inliers here")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=True,
                    help="write the two-view geometries into the database (--no-write: "
                         "a dry run)")
    ap.add_argument("--checkpoint-dir", default=None, metavar="DIR",
                    help="folder of the checkpoint file (default: the database's)")
    ap.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                    help="go on from the checkpoint of an interrupted run (default)")
    ap.add_argument("--batch-size", type=int, default=None,
                    help="gem_jax.batched's chunk (default: its choice)")
    ap.add_argument("--pairs-per-call", type=int, default=None,
                    help="frame pairs per batched call (default 16 per device)")
    ap.add_argument("--seed", type=int, default=0, help="the sampler's seed")
    ap.add_argument("--confidence", type=float, default=None,
                    help="the robust estimator's confidence (default its own)")
    ap.add_argument("--max-samples", type=int, default=None,
                    help="the robust estimator's most samples (default its own)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                    help="show a progress bar")
    ap.add_argument("--x64", action=argparse.BooleanOptionalAction, default=True,
                    help="compute in float64 (default)")
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "gem_jax", "jax")
    ap.add_argument("--compilation-cache", default=cache, metavar="DIR",
                    help=f"JAX's persistent compilation cache (default {cache}): a later "
                         "run skips the compilation")
    ap.add_argument("--no-compilation-cache", dest="compilation_cache",
                    action="store_const", const=None, help="compile anew every run")
    return ap


def main(argv=None):
    args = _parser().parse_args(argv)
    import jax

    # Every core a device (gem_jax.batched splits the frame pairs across them); only
    # before JAX starts its backend, and not where XLA_FLAGS says otherwise.
    if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        jax.config.update("jax_num_cpu_devices", n)
    jax.config.update("jax_enable_x64", args.x64)
    if args.compilation_cache:
        jax.config.update("jax_compilation_cache_dir", args.compilation_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    else:
        jax.config.update("jax_enable_compilation_cache", False)

    from . import verify_database

    options = {k: v for k, v in (("confidence", args.confidence),
                                 ("max_samples", args.max_samples)) if v is not None}
    try:
        summary = verify_database(
            args.database, threshold_px=args.threshold_px,
            min_num_inliers=args.min_num_inliers, poses=args.poses, write=args.write,
            checkpoint_dir=args.checkpoint_dir, resume=args.resume,
            batch_size=args.batch_size, pairs_per_call=args.pairs_per_call,
            key=args.seed, progress=args.progress, options=options)
    except (OSError, ValueError, RuntimeError) as e:
        print(f"python -m gem_jax.colmap: error: {e}", file=sys.stderr)
        return 1
    print(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())

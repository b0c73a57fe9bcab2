"""Geometric verification of COLMAP rig projects: COLMAP's per-pair and rig verification
against gem_jax's (``python -m gem_jax.colmap``), then COLMAP's mappers on what each
wrote.

Projects from pycolmap's synthetic generator (one rig, every point seen by every image,
all image pairs matched, keypoint noise), at several difficulties: per image pair a
random ``right`` of the generator's right matches are kept and wrong matches added, pairs
of keypoints of the two images that no kept match uses (so that the matches stay one to
one), until they are a share ``wrong`` of the pair's matches. The truth: a match is right
when both keypoints observe the same 3D point. Every method verifies a fresh copy of the
same database, at one threshold in pixels and at its own default.

    python experiments/colmap_verification.py                 # writes results/colmap_verification/
    python experiments/colmap_verification.py --quick         # a tiny project, two levels
"""

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
_USER_ENV = dict(os.environ)  # the command's environment, as a user starts it

from _common import use_all_cpu_cores  # noqa: E402

use_all_cpu_cores()  # before JAX starts its backend

from _checkpoint import Checkpoint, add_resume_argument  # noqa: E402
from _report import (  # noqa: E402
    add_out_argument, add_page_argument, atomic_write, parse, write_page,
)

LEVELS = ["150:0", "100:0.25", "60:0.5", "40:0.65", "24:0.75"]
QUICK = dict(cameras=2, frames=3, levels=["40:0.5"])
METHODS = ("COLMAP per pair", "COLMAP rig", "gem_jax")
COLMAP_DEFAULT_PX = 4.0  # TwoViewGeometryOptions().ransac.max_error
GEM_JAX_DEFAULT_PX = 2.0  # python -m gem_jax.colmap --threshold-px


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, default=4, help="cameras of the rig")
    ap.add_argument("--frames", type=int, default=8, help="frames of the rig")
    ap.add_argument("--levels", nargs="+", default=LEVELS, metavar="RIGHT:WRONG",
                    help="difficulties: right matches per image pair and the share of "
                         f"wrong ones (default {' '.join(LEVELS)})")
    ap.add_argument("--noise-px", type=float, default=0.5, help="keypoint noise (std, px)")
    ap.add_argument("--threshold-px", type=float, default=GEM_JAX_DEFAULT_PX,
                    help="the common threshold of every method (COLMAP's max_error)")
    ap.add_argument("--min-num-inliers", type=int, default=15,
                    help="every method's min_num_inliers (COLMAP's default)")
    ap.add_argument("--mappers", action=argparse.BooleanOptionalAction, default=True,
                    help="run COLMAP's incremental and global mappers on each result")
    ap.add_argument("--repeats", type=int, default=1,
                    help="each verification's time is the best of k runs, each on a "
                         "fresh copy of the database (no warm-up run)")
    ap.add_argument("--quick", action="store_true",
                    help=f"a tiny project for development: {QUICK}")
    ap.add_argument("--seed", type=int, default=0)
    add_out_argument(ap, "colmap_verification")
    add_resume_argument(ap, "difficulty levels")
    add_page_argument(ap)
    args = parse(ap, argv)
    if args.quick:
        for k, v in QUICK.items():
            setattr(args, k, v)
    args.levels = [tuple(float(x) for x in lv.split(":")) for lv in args.levels]
    return args


# --- the projects --------------------------------------------------------------------

def points_3d(args):
    """The generator's points: enough keypoints per image for every level's right and
    wrong matches (one to one within an image pair)."""
    return int(max(np.ceil(right / (1 - wrong)) for right, wrong in args.levels))


def make_project(args, right, wrong, path):
    """The synthetic project of one level written to ``path``: its matches thinned to
    ``right`` right ones per image pair, wrong ones added to a share ``wrong``; no
    two-view geometries. Returns the true reconstruction."""
    import pycolmap

    pycolmap.set_random_seed(args.seed)
    opt = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=args.cameras, num_frames_per_rig=args.frames,
        num_points3D=points_3d(args), inlier_match_ratio=1.0)
    if os.path.exists(path):
        os.remove(path)
    db = pycolmap.Database.open(path)
    rec = pycolmap.synthesize_dataset(opt, db)
    pycolmap.synthesize_noise(pycolmap.SyntheticNoiseOptions(point2D_stddev=args.noise_px),
                              rec, db)
    rng = np.random.default_rng([args.seed, int(right), int(1000 * wrong)])
    ids, matches = db.read_all_matches()
    db.clear_matches()
    db.clear_two_view_geometries()
    for pair_id, M in zip(ids, matches):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        keep = M[rng.permutation(len(M))[: int(right)]]
        n_wrong = int(round(len(keep) * wrong / (1 - wrong)))
        free_a = np.setdiff1d(np.arange(db.num_keypoints_for_image(a)), keep[:, 0])
        free_b = np.setdiff1d(np.arange(db.num_keypoints_for_image(b)), keep[:, 1])
        n_wrong = min(n_wrong, len(free_a), len(free_b))
        bad = np.stack([rng.choice(free_a, n_wrong, replace=False),
                        rng.choice(free_b, n_wrong, replace=False)], 1)
        both = np.concatenate([keep, bad.astype(M.dtype)])
        db.write_matches(a, b, both[rng.permutation(len(both))])
    db.close()
    return rec


def copy_of(base, folder, name):
    path = os.path.join(folder, name)
    shutil.copy(base, path)
    return path


# --- the verifications -----------------------------------------------------------------

def two_view_options(thr_px, min_num_inliers, seed=0):
    """COLMAP's two-view options: its defaults but ``min_num_inliers``, the threshold
    (None: its default) and a fixed RANSAC seed."""
    import pycolmap

    opt = pycolmap.TwoViewGeometryOptions()
    opt.min_num_inliers = min_num_inliers
    opt.ransac.random_seed = seed
    if thr_px is not None:
        opt.ransac.max_error = thr_px
    return opt


def run_colmap_per_pair(path, thr_px, min_num_inliers, seed):
    """``pycolmap.verify_matches`` on every matched image pair."""
    import pycolmap

    db = pycolmap.Database.open(path)
    names = {im.image_id: im.name for im in db.read_all_images()}
    pairs = [pycolmap.pair_id_to_image_pair(i) for i in db.read_all_matches()[0]]
    db.close()
    pairs_path = path + ".pairs.txt"
    with open(pairs_path, "w") as fh:
        fh.write("".join(f"{names[a]} {names[b]}\n" for a, b in pairs))
    pycolmap.verify_matches(path, pairs_path, two_view_options(thr_px, min_num_inliers, seed))


def run_colmap_rig(path, thr_px, min_num_inliers, seed):
    """``pycolmap.geometric_verification`` with ``rig_verification``, on all cores."""
    import pycolmap

    pycolmap.geometric_verification(
        path, pycolmap.GeometricVerifierOptions(rig_verification=True, num_threads=-1),
        two_view_geometry_options=two_view_options(thr_px, min_num_inliers, seed))


def gem_jax_command(path, thr_px, min_num_inliers, cache):
    """``python -m gem_jax.colmap`` as a user starts it (a fresh process; no compilation
    cache, or the folder ``cache``)."""
    cmd = [sys.executable, "-m", "gem_jax.colmap", path, "--threshold-px", str(thr_px),
           "--min-num-inliers", str(min_num_inliers), "--no-progress", "--no-resume",
           "--checkpoint-dir", os.path.dirname(path)]
    cmd += ["--no-compilation-cache"] if cache is None else ["--compilation-cache", cache]
    return cmd


def run_gem_jax(path, thr_px, min_num_inliers, cache=None):
    out = subprocess.run(gem_jax_command(path, thr_px, min_num_inliers, cache),
                         capture_output=True, text=True, env=_USER_ENV, timeout=3600)
    if out.returncode != 0:
        raise RuntimeError(f"python -m gem_jax.colmap failed:\n{out.stderr[-3000:]}")
    return out.stdout


def timed(run, base, folder, name, repeat):
    """``run(path)`` on ``repeat`` fresh copies of ``base``, each timed whole: ``(the
    least seconds, the first run's database)``. No warm-up: a verification is a whole
    job on a database of its own (gem_jax's first runs include its compilation)."""
    best, first = float("inf"), None
    for k in range(repeat):
        path = copy_of(base, folder, f"{name}.{k}.db")
        t0 = time.perf_counter()
        run(path)
        best = min(best, time.perf_counter() - t0)
        first = first or path
    return best, first


# --- what a database holds -----------------------------------------------------------

def found_inliers(fp, path):
    """(M,) bool over the rows of ``fp``: the matches the database's two-view geometries
    hold as inliers; and the number of image pairs with inliers."""
    import pycolmap

    db = pycolmap.Database.open(path)
    ids, geometries = db.read_two_view_geometries()
    db.close()
    by_pair = {pycolmap.pair_id_to_image_pair(i): g for i, g in zip(ids, geometries)}
    found = np.zeros(len(fp.matches), bool)
    verified = 0
    key = lambda m: np.asarray(m, np.int64) @ np.array([1 << 32, 1], np.int64)
    for q, (a, b) in enumerate(fp.image_ids):
        g = by_pair.get((min(a, b), max(a, b)))
        if g is None or len(g.inlier_matches) == 0:
            continue
        inl = np.asarray(g.inlier_matches)
        inl = inl[:, ::-1] if a > b else inl
        rows = slice(fp.image_pair_offsets[q], fp.image_pair_offsets[q + 1])
        found[rows] = np.isin(key(fp.matches[rows]), key(inl))
        verified += 1
    return found, verified


def consistent_tracks(fp, found):
    """The connected groups of keypoints that the inlier matches ``found`` join, over
    all image pairs, that span at least three images and hold no two keypoints of one
    image (the tracks COLMAP's global mapper keeps, without its 10 px tolerance)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    q = np.repeat(np.arange(len(fp.image_ids)), np.diff(fp.image_pair_offsets))[found]
    m = fp.matches[found].astype(np.int64)
    ends = np.concatenate([np.stack([fp.image_ids[q, 0], m[:, 0]], 1),
                           np.stack([fp.image_ids[q, 1], m[:, 1]], 1)])
    nodes, index = np.unique(ends, axis=0, return_inverse=True)
    index = index.ravel()
    e = len(q)
    graph = coo_matrix((np.ones(e), (index[:e], index[e:])), shape=(len(nodes),) * 2)
    _, label = connected_components(graph, directed=False)
    size = np.bincount(label)
    images = np.bincount(np.unique(np.stack([label, nodes[:, 0]], 1), axis=0)[:, 0],
                         minlength=len(size))
    return int(np.sum((size == images) & (images >= 3)))


def scores(fp, found):
    """F1 pooled over all matches, the median over image pairs, precision, recall."""
    truth = fp.true_inliers
    tp = np.sum(found & truth)

    def f1(f, t):
        return 2 * np.sum(f & t) / max(f.sum() + t.sum(), 1)

    per_pair = [f1(found[s:e], truth[s:e]) for s, e in zip(fp.image_pair_offsets[:-1],
                                                            fp.image_pair_offsets[1:])]
    return dict(f1=float(f1(found, truth)), f1_pair_median=float(np.median(per_pair)),
                precision=float(tp / max(found.sum(), 1)),
                recall=float(tp / max(truth.sum(), 1)))


def relative_rotation_errors_deg(rec, truth):
    """Angles (deg) between the estimated and the true relative rotation of every pair
    of images registered in ``rec``."""
    ids = sorted(i for i, im in rec.images.items() if im.has_pose)
    if len(ids) < 2:
        return np.array([np.inf])
    Re = np.stack([rec.images[i].cam_from_world().rotation.matrix() for i in ids])
    Rt = np.stack([truth.images[i].cam_from_world().rotation.matrix() for i in ids])
    i, j = np.triu_indices(len(ids), 1)
    rel_e = Re[j] @ np.swapaxes(Re[i], 1, 2)
    rel_t = Rt[j] @ np.swapaxes(Rt[i], 1, 2)
    d = np.einsum("nab,nab->n", rel_e, rel_t)  # trace(rel_e rel_tᵀ)
    return np.degrees(np.arccos(np.clip((d - 1) / 2, -1, 1)))


def run_mapper(kind, path, folder, truth, seed):
    """COLMAP's incremental or global mapper on ``path``: the largest model's
    registered images, median relative-rotation error (deg) against ``truth``, mean
    reprojection error (px) and the mapper's seconds; None where it fails."""
    import pycolmap

    out = tempfile.mkdtemp(dir=folder, prefix=f"{kind}_")
    t0 = time.perf_counter()
    try:
        if kind == "incremental":
            opt = pycolmap.IncrementalPipelineOptions()
            opt.random_seed = seed
            models = pycolmap.incremental_mapping(path, folder, out, opt)
        else:
            opt = pycolmap.GlobalPipelineOptions()
            opt.random_seed = seed
            models = pycolmap.global_mapping(path, folder, out, opt)
    except Exception as e:  # pycolmap raises its own types
        return dict(error=f"{type(e).__name__}: {e}"[:200])
    seconds = time.perf_counter() - t0
    if not models:
        return dict(registered=0, rot_median_deg=float("inf"), reproj_px=float("nan"),
                    seconds=seconds)
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    return dict(registered=int(rec.num_reg_images()),
                rot_median_deg=float(np.median(relative_rotation_errors_deg(rec, truth))),
                reproj_px=float(rec.compute_mean_reprojection_error()), seconds=seconds)


# --- one level -----------------------------------------------------------------------

def settings(args):
    """The verification settings: the common threshold, then each method's default."""
    return {"same threshold": {m: args.threshold_px for m in METHODS},
            "defaults": {"COLMAP per pair": COLMAP_DEFAULT_PX, "COLMAP rig": COLMAP_DEFAULT_PX,
                         "gem_jax": GEM_JAX_DEFAULT_PX}}


def run_level(args, level_index, right, wrong, folder):
    import gem_jax.colmap as gcm

    base = os.path.join(folder, "base.db")
    truth = make_project(args, right, wrong, base)
    fp = gcm.read_database(base, reconstruction=truth)
    rows_per_pair = np.diff(fp.image_pair_offsets)
    right_per_pair = np.add.reduceat(fp.true_inliers, fp.image_pair_offsets[:-1])
    difficulty = dict(
        right=right, wrong_share=wrong, images=int(len(truth.images)),
        image_pairs=int(len(fp.image_ids)), frame_pairs=int((~fp.same_frame).sum()),
        right_per_pair=float(np.median(right_per_pair)),
        wrong_per_pair=float(np.median(rows_per_pair - right_per_pair)),
        measured_wrong_share=float(1 - fp.true_inliers.mean()))
    print(f"level {level_index}: {difficulty}", flush=True)
    cache = os.path.join(folder, "jax_cache")
    rows = []
    done = {}
    for setting, thresholds in settings(args).items():
        for method in METHODS:
            thr = thresholds[method]
            if (method, thr) in done:  # gem_jax's default is the common threshold
                rows.append(dict(done[(method, thr)], setting=setting))
                continue
            m = args.min_num_inliers
            run = {"COLMAP per pair": lambda p: run_colmap_per_pair(p, thr, m, args.seed),
                   "COLMAP rig": lambda p: run_colmap_rig(p, thr, m, args.seed),
                   "gem_jax": lambda p: run_gem_jax(p, thr, args.min_num_inliers)}[method]
            name = f"{method.replace(' ', '_')}_{thr:g}"
            seconds, path = timed(run, base, folder, name, args.repeats)
            row = dict(method=method, setting=setting, threshold_px=thr, seconds=seconds)
            if method == "gem_jax":  # again, JAX's compilation cache filled by one run
                warm = lambda p: run_gem_jax(p, thr, args.min_num_inliers, cache)
                warm(copy_of(base, folder, name + "_fill.db"))
                row["seconds_warm"] = timed(warm, base, folder, name + "_warm", args.repeats)[0]
            found, row["verified"] = found_inliers(fp, path)
            row.update(scores(fp, found))
            row["tracks"] = consistent_tracks(fp, found)
            if args.mappers:
                for kind in ("incremental", "global"):
                    row[kind] = run_mapper(kind, path, folder, truth, args.seed)
            print(f"  {setting}, {method} ({thr:g} px): F1 {row['f1']:.3f}, "
                  f"{row['verified']} pairs, {seconds:.1f} s"
                  + (f" ({row['seconds_warm']:.1f} s warm)" if "seconds_warm" in row else "")
                  + "".join(f"; {k}: {row[k]}" for k in ("incremental", "global") if k in row),
                  flush=True)
            done[(method, thr)] = row
            rows.append(row)
    return dict(difficulty=difficulty, rows=rows)


# --- the page --------------------------------------------------------------------------

# Why the global mapper fails where the incremental one does not (COLMAP's
# global_mapper.cc, track establishment).
GLOBAL_NOTE = (
    "COLMAP's global mapper joins the inlier matches of all image pairs into tracks at "
    "once (union-find) and drops every track that holds two keypoints of one image more "
    "than 10 px apart; the incremental mapper checks each new observation by its "
    "reprojection. Here every image sees every point and every image pair is matched, "
    "so wrong inliers of a fraction of a percent join most tracks into a few "
    "inconsistent ones (the tracks column), which it drops: with few tracks left, or "
    "none (no model), whichever verification wrote the inliers. Its figures measure the "
    "inliers' precision over the whole project, the incremental mapper's the poses.")


def _fmt_mapper(m):
    if m is None:
        return "–"
    if "error" in m:
        return "fails"
    return f"{m['registered']} · {m['rot_median_deg']:.4f}° · {m['reproj_px']:.3f} px"


def tables(args, levels):
    diff = ["| level | right per pair | wrong per pair | wrong share | images | image "
            "pairs | frame pairs |", "|---|---|---|---|---|---|---|"]
    res = ["| level | setting | method | threshold (px) | F1 pooled | F1 per-pair median "
           "| precision | recall | verified pairs | time (s) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    maps = ["| level | setting | method | tracks | incremental: registered · rot. median · "
            "reproj. | global: registered · rot. median · reproj. |",
            "|---|---|---|---|---|---|"]
    for i, lv in enumerate(levels):
        d = lv["difficulty"]
        diff.append(f"| {i} | {d['right_per_pair']:.0f} | {d['wrong_per_pair']:.0f} | "
                    f"{d['measured_wrong_share']:.2f} | {d['images']} | {d['image_pairs']} | "
                    f"{d['frame_pairs']} |")
        for r in lv["rows"]:
            t = f"{r['seconds']:.2f}"
            if "seconds_warm" in r:
                t += f" ({r['seconds_warm']:.2f} warm)"
            res.append(f"| {i} | {r['setting']} | {r['method']} | {r['threshold_px']:g} | "
                       f"{r['f1']:.3f} | {r['f1_pair_median']:.3f} | {r['precision']:.3f} | "
                       f"{r['recall']:.3f} | {r['verified']} | {t} |")
            maps.append(f"| {i} | {r['setting']} | {r['method']} | {r.get('tracks', '–')} | "
                        f"{_fmt_mapper(r.get('incremental'))} | {_fmt_mapper(r.get('global'))} |")
    return "\n".join(diff), "\n".join(res), "\n".join(maps)


def targets(levels):
    """The targets, each with its measured figures and whether they pass."""
    def row(lv, method, setting="same threshold"):
        return next(r for r in lv["rows"] if r["method"] == method and r["setting"] == setting)

    out = []
    for setting in ("same threshold", "defaults"):
        worst = [(i, row(lv, "gem_jax", setting)["f1"], row(lv, "COLMAP rig", setting)["f1"])
                 for i, lv in enumerate(levels)]
        out.append((f"F1 (pooled) at least COLMAP's rig verification's at every level "
                    f"({setting})", "; ".join(f"level {i}: {g:.3f} vs {c:.3f}"
                                              for i, g, c in worst),
                    all(g >= c for _, g, c in worst)))
    hardest = levels[-1]
    f = row(hardest, "gem_jax")["f1"]
    out.append(("F1 at least 0.95 on the hardest level", f"{f:.3f}", f >= 0.95))
    hard = [(i, lv) for i, lv in enumerate(levels) if lv["difficulty"]["wrong_share"] >= 0.5]
    ratios = [(i, row(lv, "COLMAP rig")["seconds"] / row(lv, "gem_jax")["seconds"])
              for i, lv in hard]
    out.append(("at least 10× faster than COLMAP's rig verification on the hard levels "
                "(wrong share ≥ 0.5; gem_jax's time a fresh process, start-up and "
                "compilation included; same threshold)",
                "; ".join(f"level {i}: {x:.1f}×" for i, x in ratios) or "no hard level",
                bool(ratios) and all(x >= 10 for _, x in ratios)))
    if "incremental" in levels[0]["rows"][0]:
        regs = [(i, r["incremental"].get("registered", 0), lv["difficulty"]["images"])
                for i, lv in enumerate(levels) for r in lv["rows"]
                if r["method"] == "gem_jax" and r["setting"] == "same threshold"]
        out.append(("the incremental mapper registers every image from gem_jax's "
                    "geometries", "; ".join(f"level {i}: {n}/{m}" for i, n, m in regs),
                    all(n == m for _, n, m in regs)))
        acc = []
        for i, lv in enumerate(levels):
            g = row(lv, "gem_jax")["incremental"].get("rot_median_deg", np.inf)
            c = min(row(lv, m)["incremental"].get("rot_median_deg", np.inf)
                    for m in ("COLMAP per pair", "COLMAP rig"))
            acc.append((i, g, c))
        out.append((f"the incremental mapper from gem_jax's geometries at least as accurate "
                    f"(median relative-rotation error) as from COLMAP's better one (a tie: "
                    f"within {100 * TIE:g} % of it)",
                    "; ".join(f"level {i}: {g:.6f}° vs {c:.6f}° ({100 * (g / c - 1):+.2g} %)"
                              for i, g, c in acc),
                    all(g <= c * (1 + TIE) for _, g, c in acc)))
    return out


# Two median rotation errors this close are one figure: the median moves by a few
# millionths of itself when a handful of right matches leave or join (``tie_note``).
TIE = 1e-4


def tie_note(levels):
    """How far apart the incremental mapper's median rotation errors are where no match
    is wrong (the first level, at the common threshold): the resolution of that figure."""
    rows = [r for r in levels[0]["rows"] if r["setting"] == "same threshold"
            and "rot_median_deg" in r.get("incremental", {})]
    if levels[0]["difficulty"]["wrong_share"] > 0 or len(rows) < 2:
        return ""
    errs = [r["incremental"]["rot_median_deg"] for r in rows]
    recalls = ", ".join(f"{r['method']} {r['recall']:.5f}" for r in rows)
    return (f"On level 0, where no match is wrong, the three verifications at the common "
            f"threshold keep slightly different sets of right matches (recall: {recalls}), "
            f"and the incremental mapper's median rotation error from them spans "
            f"{100 * (max(errs) / min(errs) - 1):.4f} % of itself: a difference within "
            f"{100 * TIE:g} % is a tie.")


def threshold_note(args, levels):
    """What the thresholds alone cost in recall: the normal tail of a right match's
    error beyond each default, and its expected count on the first level."""
    tail = lambda px: math.erfc(px / (args.noise_px * math.sqrt(2)))  # noqa: E731
    d = levels[0]["difficulty"]
    right = d["right_per_pair"] * d["image_pairs"]
    return (f"With {args.noise_px:g} px keypoint noise a right match's Sampson error is, to "
            f"first order, normal with that deviation, so a threshold leaves out the normal "
            f"tail beyond it: a share {tail(GEM_JAX_DEFAULT_PX):.1e} of the right matches at "
            f"gem_jax's default {GEM_JAX_DEFAULT_PX:g} px (about "
            f"{right * tail(GEM_JAX_DEFAULT_PX):.0f} of level 0's {right:,.0f}), "
            f"{tail(COLMAP_DEFAULT_PX):.0e} at COLMAP's {COLMAP_DEFAULT_PX:g} px. The "
            f"wider threshold keeps them and lets in more wrong matches.")


def main(argv=None):
    args = parse_args(argv)
    import gem_jax.colmap  # noqa: F401  (fails early without pycolmap)

    os.makedirs(args.out, exist_ok=True)
    ckpt = Checkpoint(args)
    levels = []
    for i, (right, wrong) in enumerate(args.levels):
        found, saved = ckpt.load(i)
        if not found:
            with tempfile.TemporaryDirectory(dir=args.out, prefix=f"level{i}_") as folder:
                saved = run_level(args, i, right, wrong, folder)
            ckpt.save(i, saved)
        levels.append(saved)
    diff, res, maps = tables(args, levels)
    goals = targets(levels)
    goal_table = "\n".join(["| target | measured | pass |", "|---|---|---|"] + [
        f"| {t} | {m} | {'yes' if ok else 'no'} |" for t, m, ok in goals])
    goal_table += "\n\n" + threshold_note(args, levels)
    if args.mappers:
        goal_table += " " + tie_note(levels)
    print(diff, res, maps, goal_table, sep="\n\n")
    atomic_write(os.path.join(args.out, "summary.md"),
                 "\n\n".join([diff, res, maps, goal_table]) + "\n")
    atomic_write(os.path.join(args.out, "run.json"), json.dumps(
        dict(args={k: v for k, v in vars(args).items()}, levels=levels), indent=1,
        default=str))
    intro = (
        f"Projects from pycolmap's synthetic generator (`pycolmap.synthesize_dataset`): one "
        f"rig of {args.cameras} SIMPLE_RADIAL cameras (with distortion), {args.frames} "
        f"frames, every point seen by every image, every image pair matched (those inside "
        f"a frame too), {args.noise_px:g} px keypoint noise. At each level every image pair "
        f"keeps a random `right` of the generator's right matches, and wrong ones are "
        f"added, pairs of keypoints of the two images that no kept match uses, up to the "
        f"level's wrong share. A match is right when both keypoints observe the same 3D "
        f"point. Each method verifies a fresh copy of the same database, with "
        f"`min_num_inliers` {args.min_num_inliers} (COLMAP's RANSAC seeded with {args.seed}), "
        f"at the common threshold "
        f"({args.threshold_px:g} px) and at its own default (COLMAP's `max_error` "
        f"{COLMAP_DEFAULT_PX:g} px, gem_jax's {GEM_JAX_DEFAULT_PX:g} px): COLMAP per pair "
        f"(`pycolmap.verify_matches` on every matched pair), COLMAP's rig verification "
        f"(`pycolmap.geometric_verification` with `GeometricVerifierOptions(rig_verification"
        f"=True, num_threads=-1)`), and gem_jax (`python -m gem_jax.colmap`, a fresh "
        f"process: its time includes Python's start-up, the imports, reading, JAX's "
        f"compilation and writing; in brackets the same with JAX's persistent compilation "
        f"cache filled by an earlier run). F1 pooled over all matches and the median over "
        f"image pairs; verified pairs: image pairs written with inliers. Then "
        f"`pycolmap.incremental_mapping` and `pycolmap.global_mapping` (seed "
        f"{args.seed}) on each result: the largest model's registered images, the median "
        f"angle between estimated and true relative rotations over all pairs of its "
        f"images, and its mean reprojection error. "
        + f"Timing: each verification is a whole job on a fresh copy of the database, "
        f"timed whole (wall time), the best of {args.repeats} such runs, with no warm-up "
        f"run (the one timing protocol's warm-up serves compiled code, which a job on a "
        f"new database does not reuse: gem_jax's figure includes its compilation); "
        f"gem_jax's warm figure follows one run that fills the cache. The mappers' times "
        f"are of one run.")
    write_page("colmap_verification", "COLMAP verification: gem_jax against COLMAP", intro,
               [("Targets", goal_table), ("Difficulties", diff), ("Verification", res),
                ("Mappers", "Registered images · median relative-rotation error · mean "
                 "reprojection error. Tracks: the groups of keypoints that the inlier "
                 "matches of all image pairs join (each keypoint with those it is matched "
                 "to, and theirs, ...), counted where a group spans at least three images "
                 f"and holds no two keypoints of one image (the project has "
                 f"{points_3d(args)} points).\n\n" + GLOBAL_NOTE + "\n\n" + maps)],
               dict(levels=levels, targets=[dict(target=t, measured=m, passed=ok)
                                            for t, m, ok in goals]),
               page_dir=args.page_dir, argv=[__file__, *args.argv])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

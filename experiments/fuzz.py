"""Fuzz the public estimators: many configurations (17 to 1000 points, noise up to
10 px, zero and huge translations, large rotations, far origins and other units,
distant points, nearly central, central and axial rigs, float32, corrupted rows),
and count per configuration: problems tried, crashes (Python exceptions), silent
failures, and result codes by cause.

    python experiments/fuzz.py                  # ~1.1e5 problems
    python experiments/fuzz.py --scale 0.1      # a tenth of the problems per config

A *silent failure* is a success code with a pose that is not finite or not a
rotation, or, on a noise-free well-posed configuration, a success code with a
rotation error above 1e-6 deg; a *failure with a pose* is a failure code (other
than ``nonlinear_max_steps_reached``, whose pose is the last iterate) that comes
with a finite pose. Both must be zero. ``gross`` counts successes more than 5 deg
off (information, for the noisy configurations), ``t_dir`` successes whose ``t``
points more than 5 deg away from the true direction (where ``t`` is not zero), and
``scale unobservable`` the successes that return only the direction of ``t``
(``scale_observable`` False: every problem of a central rig). Writes
``results/fuzz/run.json`` (``--out``) and a Markdown table.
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
from _checkpoint import Checkpoint, add_resume_argument, run_key  # noqa: E402
from _report import (  # noqa: E402
    parse, add_out_argument, add_page_argument, atomic_write, write_page,
)


def _shift(lines, origins, off, s):
    d, m = lines[..., :3], lines[..., 3:]
    return (jnp.concatenate([d, s * (m + jnp.cross(off, d))], -1), s * (origins + off))


# name: (number of problems at --scale 1, points, make_problem kwargs, extra); NumPy
# arrays, so that importing this module starts no JAX backend (jax.distributed first).
# extra: "noise_free" (accuracy must be exact), a corruption, "offset", "float32".
CONFIGS = [
    ("default_1px", 16384, 100, dict(noise_px=1.0, fov_deg=120.0), ()),
    ("noise_free", 8192, 100, dict(fov_deg=120.0), ("noise_free",)),
    ("n17_noise_free", 16384, 17, dict(), ("noise_free",)),
    ("n17_1px", 8192, 17, dict(noise_px=1.0), ()),
    ("n1000_1px", 2048, 1000, dict(noise_px=1.0, fov_deg=120.0), ()),
    ("noise_10px", 8192, 100, dict(noise_px=10.0, fov_deg=120.0), ()),
    ("cross_camera_1px", 8192, 100, dict(noise_px=1.0, mode="cross_camera"), ()),
    ("zero_translation_1px", 8192, 100, dict(noise_px=1.0, translation=np.zeros(3)), ()),
    ("huge_translation_noise_free", 4096, 100,
     dict(translation=np.array([600.0, -480.0, 640.0])), ("noise_free",)),
    ("large_rotation_1px", 8192, 100, dict(noise_px=1.0, max_rotation=float(np.pi)), ()),
    ("distant_points_1px", 4096, 100, dict(noise_px=1.0, depth_range=(200.0, 400.0)), ()),
    ("nearly_central_1px", 4096, 100, dict(noise_px=1.0, offset=1e-3), ()),
    ("central_1px", 4096, 100, dict(noise_px=1.0, rig="central"), ()),
    ("axial_cross_camera_noise_free", 4096, 100, dict(rig="axial", mode="cross_camera"),
     ("noise_free",)),
    ("offset_1e4_km_units_1px", 4096, 100, dict(noise_px=1.0, fov_deg=120.0), ("offset",)),
    ("float32_1px", 8192, 100, dict(noise_px=1.0, fov_deg=120.0), ("float32",)),
    ("row_nan", 2048, 100, dict(noise_px=1.0), ("nan",)),
    ("row_inf", 2048, 100, dict(noise_px=1.0), ("inf",)),
    ("row_zero_direction", 2048, 100, dict(noise_px=1.0), ("zero_direction",)),
    ("row_huge_1e300", 2048, 100, dict(noise_px=1.0), ("huge",)),
    ("half_rows_mismatched", 2048, 100, dict(noise_px=1.0), ("duplicate_half",)),
    ("rows_all_identical", 2048, 100, dict(noise_px=1.0), ("identical",)),
    # A rig 100 m from a 6 m scene, 30 points: nearly central there, with local minima
    # (the twisted pair); at the end of the list, so that the others keep their seeds.
    ("far_translation_30pts_mixed_1px", 4096, 30,
     dict(noise_px=1.0, noise="gaussian", fov_deg=120.0, mode="mixed", max_rotation=1.0,
          translation=np.array([60.0, -48.0, 64.0])), ()),
    ("far_translation_30pts_1px", 4096, 30,
     dict(noise_px=1.0, noise="gaussian", fov_deg=120.0, max_rotation=1.0,
          translation=np.array([60.0, -48.0, 64.0])), ()),
]


def _corrupt(l1, kind):
    if kind == "nan":
        return l1.at[:, 7 % l1.shape[1], 4].set(jnp.nan)
    if kind == "inf":
        return l1.at[:, 3, 1].set(jnp.inf)
    if kind == "zero_direction":
        return l1.at[:, 5, :3].set(0.0)
    if kind == "huge":
        return l1.at[:, 2, 3:].multiply(1e300)
    if kind == "duplicate_half":  # frame-1 rows repeated against other frame-2 rows: 50 % wrong matches
        n = l1.shape[1]
        return l1.at[:, n // 2:].set(l1[:, : n - n // 2])
    if kind == "identical":
        return jnp.broadcast_to(l1[:, :1], l1.shape)
    return l1


def config_inputs(count, points, kw, extra, seed):
    """The ``count`` problems of one configuration: ``(lines1, lines2, origins1,
    origins2, dtype, t_true, problems)``, the rays in float64 (cast to ``dtype`` to
    estimate), shifted and corrupted as ``extra`` says."""
    dtype = jnp.float32 if "float32" in extra else jnp.float64
    keys = jax.random.split(jax.random.key(seed), count)
    probs = jax.jit(jax.vmap(lambda k: sim.make_problem(k, num_points=points, **kw)))(keys)
    l1, l2, o1, o2, t_true = probs.lines1, probs.lines2, probs.origins1, probs.origins2, probs.t
    if "offset" in extra:  # 10 km away, in kilometres
        off, s = jnp.array([6000.0, -3000.0, 7400.0]), 1e-3
        l1, o1 = _shift(l1, o1, off, s)
        l2, o2 = _shift(l2, o2, off, s)
        t_true = s * (probs.t + off - jnp.einsum("bij,j->bi", probs.R, off))
    for k in extra:
        l1 = _corrupt(l1, k)
    return l1, l2, o1, o2, dtype, t_true, probs


def run_config(name, count, points, kw, extra, seed):
    l1, l2, o1, o2, dtype, t_true, probs = config_inputs(count, points, kw, extra, seed)
    fn = jax.jit(gj.batched(lambda a, b, c, d: gj.estimate_relative_pose(
        a, b, origins1=c, origins2=d, throw=False), batch_size=32))
    t0 = time.perf_counter()
    try:
        est = jax.block_until_ready(C.on_processes(
            fn, l1.astype(dtype), l2.astype(dtype), o1.astype(dtype), o2.astype(dtype)))
    except Exception as e:  # a crash: counted, reported, not fatal
        return dict(config=name, problems=count, crashes=count, error=repr(e)[:200])
    wall = time.perf_counter() - t0
    # float32: the same problems in float64 too (every process computes its share)
    e64 = C.on_processes(fn, l1, l2, o1, o2) if "float32" in extra else None
    if est is None:  # not process 0: its shares are with process 0
        return None
    R = np.asarray(est.R, np.float64)
    t = np.asarray(est.t, np.float64)
    names = gj.result_names(est.result)
    ok = names == "successful"
    finite = np.all(np.isfinite(R), (1, 2)) & np.all(np.isfinite(t), 1)
    RtR = np.einsum("bji,bjk->bik", np.nan_to_num(R), np.nan_to_num(R))
    ortho = (np.abs(RtR - np.eye(3)).max((1, 2)) < 1e-4) & (np.abs(np.linalg.det(np.nan_to_num(R)) - 1) < 1e-4)
    rot = np.asarray(jax.vmap(sim.rotation_error_deg)(jnp.asarray(np.nan_to_num(R)), probs.R))
    silent = ok & ~(finite & ortho)
    if "noise_free" in extra:
        t_err = np.linalg.norm(t - np.asarray(t_true), axis=1)
        silent |= ok & ((rot > 1e-6) | (t_err > 1e-6 * (1 + np.linalg.norm(np.asarray(t_true), axis=1))))
    # The direction of t (the metric scale may be unobservable), where t is not zero.
    moving = np.linalg.norm(np.asarray(t_true), axis=1) > 0
    t_dir = np.asarray(jax.vmap(sim.translation_errors)(jnp.asarray(np.nan_to_num(t)),
                                                        jnp.asarray(t_true, jnp.float64))[2])
    direction_only = ok & ~np.asarray(est.scale_observable)
    max_steps = names == "nonlinear_max_steps_reached"
    pose_on_failure = ~ok & ~max_steps & finite
    by_code = {str(n): int(k) for n, k in zip(*np.unique(names[~ok], return_counts=True))}
    extra_fields = {}
    if "float32" in extra:  # the same problems in float64
        ok64 = gj.result_names(e64.result) == "successful"
        rot64 = np.asarray(jax.vmap(sim.rotation_error_deg)(e64.R, probs.R))
        extra_fields = dict(
            f64_median_rot_deg=float(np.median(rot64[ok64])),
            f32_over_f64_median=float(np.median(rot[ok]) / np.median(rot64[ok64])),
            f32_failures=int((~ok).sum()), f64_failures=int((~ok64).sum()),
            f32_fails_where_f64_succeeds=int((~ok & ok64).sum()))
    return dict(config=name, problems=count, points=points, dtype=str(jnp.dtype(dtype)),
                crashes=0, silent_failures=int(silent.sum()),
                failures_with_pose=int(pose_on_failure.sum()), successes=int(ok.sum()),
                failure_codes=by_code, gross_over_5deg=int(np.sum(ok & (rot > 5))),
                t_dir_over_5deg=int(np.sum(ok & moving & (t_dir > 5))),
                scale_unobservable=int(direction_only.sum()),
                median_rot_deg=float(np.median(rot[ok])) if ok.any() else float("nan"),
                seconds=wall, **extra_fields)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scale", type=float, default=1.0, help="problems per config × scale")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--configs", nargs="+", default=None)
    add_out_argument(ap, "fuzz")
    add_resume_argument(ap, "configurations")
    C.add_distributed_arguments(ap)
    add_page_argument(ap)
    args = parse(ap, argv)
    C.init_distributed(args)
    lead = jax.process_index() == 0  # with several processes, process 0 writes
    # Unit i: configuration i of CONFIGS (its seed is args.seed + i), whichever of them
    # --configs selects; their names are in the key.
    ckpt = Checkpoint(args, dict(run_key(args, ignore=("configs",)),
                                 configs=[c[0] for c in CONFIGS]))
    rows = []
    for i, (name, count, points, kw, extra) in enumerate(CONFIGS):
        if args.configs and name not in args.configs:
            continue
        n = max(32, int(count * args.scale))
        found, r = ckpt.load(i)
        if not found:
            r = run_config(name, n, points, kw, extra, args.seed + i)
            ckpt.save(i, r)
        if not lead:
            continue
        rows.append(r)
        print(json.dumps(r), flush=True)
    if not lead:
        C.outputs_written()
        return
    lines = ["| configuration | problems | crashes | silent failures | failures with a pose "
             "| failure codes | successes > 5° off | t direction > 5° off | scale unobservable "
             "| median rot. (deg) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        codes = ", ".join(f"{k} {v}" for k, v in r.get("failure_codes", {}).items()) or "none"
        lines.append(
            f"| {r['config']} | {r['problems']} | {r['crashes']} | {r.get('silent_failures', '-')} "
            f"| {r.get('failures_with_pose', '-')} | {codes} | {r.get('gross_over_5deg', '-')} "
            f"| {r.get('t_dir_over_5deg', '-')} | {r.get('scale_unobservable', '-')} "
            f"| {r.get('median_rot_deg', float('nan')):.3g} |")
    total = sum(r["problems"] for r in rows)
    notes = [f"{total} problems in all; crashes {sum(r['crashes'] for r in rows)}, silent "
             f"failures {sum(r.get('silent_failures', 0) for r in rows)}, failures with a pose "
             f"{sum(r.get('failures_with_pose', 0) for r in rows)}."]
    f32 = next((r for r in rows if "f32_over_f64_median" in r), None)
    if f32:
        notes.append(
            f"float32 against float64 on the same {f32['problems']} problems: median rotation "
            f"error ratio {f32['f32_over_f64_median']:.4f}, failures {f32['f32_failures']} "
            f"against {f32['f64_failures']} ({f32['f32_fails_where_f64_succeeds']} fail only "
            f"in float32).")
    table = "\n".join(lines)
    print("\n" + table + "\n\n" + "\n".join(notes))
    atomic_write(os.path.join(args.out, "run.json"), json.dumps(
        dict(rows=rows, total=total, versions=dict(jax=jax.__version__)), indent=2))
    doc = (__doc__ or "").split("\n\n")
    intro = ("Every public estimator on many configurations, each problem's result code and "
             "pose checked. " + " ".join(doc[2].split()) if len(doc) > 2 else "")
    write_page("fuzz", "Fuzzing", intro, [("Results", table + "\n\n" + " ".join(notes))],
               dict(rows=rows, total=total, config=vars(args)), page_dir=args.page_dir,
               argv=[__file__, *args.argv])
    C.outputs_written()


if __name__ == "__main__":
    main()

"""Small, fast versions of the noise sweep and the benchmark, the multi-device
sharding check, and the PoseLib convention check (when PoseLib is installed)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "experiments"))
import benchmark  # noqa: E402
import noise_sweep  # noqa: E402

SWEEP_ARGS = ["--trials", "6", "--points", "30", "--noise-levels", "0", "1", "--no-progress",
              "--repeats", "1"]
ALL = ["--methods", "linear", "constrained", "constrained_algebraic", "refined_geometric"]


def _run(cmd, env_extra=None):
    env = dict(os.environ)
    env.update(env_extra or {})
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def _read(folder):
    import csv

    with open(os.path.join(folder, "trials.csv")) as fh:
        rows = list(csv.DictReader(fh))
    with open(os.path.join(folder, "run.json")) as fh:
        meta = json.load(fh)
    return rows, meta


@pytest.fixture(scope="module")
def one_device_sweep(tmp_path_factory):
    """Run in this process (sharing compiled code with the other in-process runs)."""
    out = str(tmp_path_factory.mktemp("sweep1"))
    noise_sweep.run(noise_sweep.parse_args(SWEEP_ARGS + ALL + ["--out", out,
                                                               "--page-dir", out]))
    return out


def test_noise_sweep_outputs(one_device_sweep):
    rows, meta = _read(one_device_sweep)
    methods = {r["method"] for r in rows}
    assert methods == {"linear", "constrained", "constrained_algebraic", "refined_geometric"}
    assert len(rows) == 4 * 2 * 6
    for r in rows:
        assert np.isfinite(float(r["rot_err_deg"])) and np.isfinite(float(r["t_err"]))
    noise_free = [float(r["rot_err_deg"]) for r in rows if float(r["noise_px"]) == 0]
    assert max(noise_free) < 1e-7
    for f in meta["files"]:
        assert os.path.getsize(os.path.join(one_device_sweep, f)) > 0
    with open(os.path.join(one_device_sweep, "summary.md")) as fh:
        assert "| refined_geometric | 1 |" in fh.read()
    assert meta["versions"]["jax"] and meta["wall_time_s"] > 0


def test_benchmark_page_is_stamped(one_device_sweep):
    """The page generator on a tiny run: the page and its JSON carry the command, the
    date, the machine, the versions and the commit, and the measured table."""
    with open(os.path.join(one_device_sweep, "noise_sweep.md")) as fh:
        page = fh.read()
    with open(os.path.join(one_device_sweep, "noise_sweep.json")) as fh:
        data = json.load(fh)
    s = data["stamp"]
    assert s["command"].startswith("python ") and "--trials 6" in s["command"]
    assert s["date"][:2] == "20" and s["machine"]["cores"] >= 1 and s["machine"]["devices"] >= 1
    assert s["versions"]["jax"] and s["versions"]["python"]
    assert s["commit"] is None or len(s["commit"]) >= 12
    for field in (s["command"], s["date"], s["versions"]["jax"], str(s["commit"])):
        assert field in page
    assert "| refined_geometric | 1 |" in page
    assert [r["method"] for r in data["results"]["summary"]][:1] == ["linear"]


def test_noise_sweep_two_devices_killed_and_resumed(one_device_sweep, tmp_path):
    """Two devices, killed with SIGKILL once its first noise level is on disk, then
    resumed: the levels on disk are kept as they are, the rest computed, and the rows
    equal the one-device run's."""
    import signal
    import time

    out = str(tmp_path / "sweep2")
    methods = ["--methods", "linear"]
    levels = ["--noise-levels", "0", "1", "2", "3", "4", "5", "6", "7"]
    cmd = ([sys.executable, os.path.join(ROOT, "experiments", "noise_sweep.py")] + SWEEP_ARGS
           + methods + levels + ["--out", out, "--page-dir", ""])
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    # The resumed run finds the killed run's programs in JAX's persistent cache (the
    # suite's own, where conftest made one).
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax_cache"))
    first = os.path.join(out, "checkpoints", "000.json")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    while not os.path.exists(first) and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert os.path.exists(first), proc.stderr.read().decode()[-2000:]
    assert not os.path.exists(os.path.join(out, "trials.csv"))  # killed before the end
    with open(first) as fh:
        kept = json.load(fh)["value"]
    _run(cmd + ["--resume"], {"XLA_FLAGS": env["XLA_FLAGS"],
                              "JAX_COMPILATION_CACHE_DIR": env["JAX_COMPILATION_CACHE_DIR"]})
    rows2, meta2 = _read(out)
    assert len(meta2["devices"]) == 2 and len(rows2) == 8 * 6
    for a, b in zip(kept, rows2):  # the killed run's level, as it wrote it
        assert {k: str(v) for k, v in a.items()} == {k: str(v) for k, v in b.items()} or (
            a["method"] == b["method"] and float(a["rot_err_deg"]) == float(b["rot_err_deg"]))
    rows1 = [r for r in _read(one_device_sweep)[0] if r["method"] in methods]
    rows2 = [r for r in rows2 if float(r["noise_px"]) <= 1]
    assert len(rows1) == len(rows2) == 12
    for a, b in zip(rows1, rows2):
        assert a["method"] == b["method"] and a["trial"] == b["trial"]
        # atol: noise-free trials sit at the rounding floor (~1e-12), where a different
        # chunking of the batch changes the last bits.
        np.testing.assert_allclose(float(a["rot_err_deg"]), float(b["rot_err_deg"]), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(float(a["t_err"]), float(b["t_err"]), rtol=1e-6, atol=1e-9)


def test_failed_trial_is_counted_not_fatal(tmp_path):
    """Axial rig, locally central: the linear system is rank deficient (rank 14); every
    trial fails with that result code (``rank_deficient`` in ``trials.csv``) and the
    sweep still completes."""
    out = str(tmp_path / "sweep_fail")
    meta = noise_sweep.run(noise_sweep.parse_args(
        SWEEP_ARGS + ["--rig", "axial", "--methods", "linear", "--out", out, "--page-dir", ""]))
    rows, _ = _read(out)
    assert len(rows) == 12 and all(r["result"] == "rank_deficient" for r in rows)
    assert [r["failures"] for r in meta["summary"]] == [6, 6]
    with open(os.path.join(out, "summary.md")) as fh:
        assert "6/6" in fh.read()


def test_benchmark_small(tmp_path):
    out = str(tmp_path / "bench")
    # Two of the four stages, each one compilation (the constrained one also gives the
    # refine stage its starts); the sweep above runs the other estimators.
    benchmark.main(["--batch-sizes", "4", "--points", "30", "--repeats", "1",
                    "--dtypes", "float64", "--stages", "linear", "constrained", "--no-poselib",
                    "--no-backends", "--latency-options", "gem_jax", "--latency-calls", "3",
                    "--out", out, "--page-dir", str(tmp_path)])
    with open(os.path.join(out, "run.json")) as fh:
        data = json.load(fh)
    assert {r["stage"] for r in data["rows"]} == {"linear", "constrained"}
    with open(tmp_path / "benchmark.md") as fh:
        assert "| linear | float64 | 4 |" in fh.read()
    for r in data["rows"]:
        assert r["per_problem_us"] > 0 and np.isfinite(r["problems_per_s"])


def test_timing_protocol(monkeypatch):
    """``_timing`` on calls of known durations (a fake clock that each call advances):
    the warm-up call is made first and is not timed, ``best_of`` is the least of the
    ``repeat`` calls after it, ``per_call`` makes its calls round-robin (a warm-up round,
    then forwards and backwards in turn) and returns one figure per call, with the
    warm-up's output; ``protocol`` names k and the statistic."""
    import types

    import jax.numpy as jnp

    import _timing as T

    now, order = [0.0], []
    monkeypatch.setattr(T, "time", types.SimpleNamespace(perf_counter=lambda: now[0]))

    def call(name, durations):
        durations = iter(durations)

        def f():
            order.append(name)
            now[0] += next(durations)
            return f"{name}{len(order)}"
        return f

    # The warm-up is the shortest call: were it timed, best would be 0.5.
    x = T.best_of(call("a", [0.5, 3.0, 1.0, 2.0]), 3)
    assert (x.best, x.first, x.out) == (1.0, 0.5, "a1") and order == ["a"] * 4
    order.clear()
    xs = T.per_call([call("a", [9.0, 4.0, 2.0]), call("b", [1.0, 5.0, 6.0]),
                     call("c", [0.0, 7.0, 3.0])], 2)
    assert order == ["a", "b", "c", "a", "b", "c", "c", "b", "a"]
    assert [t.best for t in xs] == [2.0, 5.0, 3.0] and [t.first for t in xs] == [9.0, 1.0, 0.0]
    assert [t.out for t in xs] == ["a1", "b2", "c3"]
    with pytest.raises(ValueError):
        T.best_of(call("a", [1.0]), 0)
    monkeypatch.undo()
    y = T.best_of(lambda: jnp.ones(3) * 2, 1)  # a JAX output, waited for
    assert y.best > 0 and float(y.out.sum()) == 6.0
    host = T.Host(("pose", {"inliers": [True] * 100}))  # one opaque leaf
    assert T.best_of(lambda: host, 1).out is host
    assert "then 4 more times" in T.protocol(4) and "warm up" in T.protocol(4)
    assert "median" in T.protocol(3, "median")
    assert "k = 3 for the peers; 300 for the latency" in T.protocol({"the peers": 3,
                                                                   "the latency": 300})


def test_poselib_conventions_noise_free():
    """PoseLib's refinement (``_common.poselib_refine``) on a noise-free problem, started
    about 2° and 1.7 cm off the true pose, returns the true pose: its rig and pose
    conventions are gem_jax's."""
    pytest.importorskip("poselib")
    import jax

    import _common as C
    import gem_jax as gj
    from gem_jax import sim

    p = sim.make_problem(jax.random.key(0), num_points=30, fov_deg=90.0)
    host = C.camera_bearings(jax.tree_util.tree_map(lambda a: np.asarray(a)[None], p))[0]
    R0 = np.asarray(p.R) @ np.asarray(gj.so3_exp(jax.numpy.array([0.03, -0.02, 0.01])))
    assert float(sim.rotation_error_deg(jax.numpy.asarray(R0), p.R)) > 1.5
    R, t = C.poselib_refine(host, R0, np.asarray(p.t) + 0.01)
    np.testing.assert_allclose(R, np.asarray(p.R), atol=1e-8)
    np.testing.assert_allclose(t, np.asarray(p.t), atol=1e-8)


def test_noise_sweep_two_processes(one_device_sweep, tmp_path):
    """Two processes with ``jax.distributed`` on 127.0.0.1 (one device each), each
    computing its share of every level: process 0 writes the same rows as a one-process
    run."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = str(tmp_path / "sweep_mp")
    methods = ["--methods", "linear"]
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1"
    procs = [subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "experiments", "noise_sweep.py")] + SWEEP_ARGS
        + methods + ["--out", out, "--page-dir", "", "--coordinator", f"127.0.0.1:{port}",
                     "--num-processes", "2", "--process-id", str(i)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, o[-2000:] + e[-3000:]
    rows2, meta2 = _read(out)
    rows1 = [r for r in _read(one_device_sweep)[0] if r["method"] in methods]
    assert len(rows1) == len(rows2) == 12
    for a, b in zip(rows1, rows2):
        assert a["method"] == b["method"] and a["trial"] == b["trial"]
        np.testing.assert_allclose(float(a["rot_err_deg"]), float(b["rot_err_deg"]), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(float(a["t_err"]), float(b["t_err"]), rtol=1e-6, atol=1e-9)
        assert a["result"] == b["result"]


def test_colmap_database_to_poses(tmp_path):
    """A COLMAP database written by ``pycolmap.synthesize_dataset`` (a rig of two
    cameras with distortion, wrong matches, cross-camera pairs) and its reconstruction
    as the truth: every frame pair gets a pose in COLMAP's conventions, near the truth,
    with the inlier matches of each image pair."""
    pycolmap = pytest.importorskip("pycolmap")
    import colmap_rig

    pycolmap.set_random_seed(0)
    opt = pycolmap.SyntheticDatasetOptions(num_rigs=1, num_cameras_per_rig=2,
                                           num_frames_per_rig=3, num_points3D=80,
                                           inlier_match_ratio=0.7)
    db_path, model = str(tmp_path / "database.db"), tmp_path / "sparse"
    db = pycolmap.Database.open(db_path)
    rec = pycolmap.synthesize_dataset(opt, db)
    pycolmap.synthesize_noise(pycolmap.SyntheticNoiseOptions(point2D_stddev=0.5), rec, db)
    db.close()
    model.mkdir()
    rec.write(str(model))
    out = tmp_path / "out"
    colmap_rig.main(["--database", db_path, "--reconstruction", str(model), "--out", str(out),
                     "--page-dir", "", "--no-poselib", "--colmap-max-trials", "0",
                     "--repeats", "1"])
    poses = json.loads((out / "poses.json").read_text())
    assert len(poses) == 3 and all(p["result"] == "successful" for p in poses)
    for p in poses:
        f1, f2 = rec.frames[p["frame_id1"]], rec.frames[p["frame_id2"]]
        truth = f2.rig_from_world * f1.rig_from_world.inverse()
        T = p["rig2_from_rig1"]
        est = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(T["rotation_xyzw"])),
                               np.asarray(T["translation"]))
        err = (truth * est.inverse()).rotation.angle()
        assert np.degrees(err) < 0.5
        assert sum(len(g["rows"]) for g in p["inlier_matches"]) == p["num_inliers"] > 50
    summary = json.loads((out / "run.json").read_text())["summary"]
    assert summary["gem_jax"]["success"] == 1.0


def test_no_page_unless_asked(tmp_path):
    """Every script's default run writes under ``--out`` only: ``--page-dir`` defaults to
    none, and :func:`_report.write_page` without a folder writes nothing."""
    import _report

    assert noise_sweep.parse_args([]).page_dir is None
    assert benchmark.parse_args([]).page_dir is None
    s = _report.write_page("no_such_page", "T", "intro", [("A", "| a |")], {}, argv=["x.py"])
    assert s["command"] == "python x.py"
    assert not any(os.path.exists(p) for p in _report.page_paths("no_such_page"))
    _report.write_page("no_such_page", "T", "intro", [("A", "| a |")], {"a": 1},
                       page_dir=str(tmp_path), argv=["x.py"])
    assert sorted(os.listdir(tmp_path)) == ["no_such_page.json", "no_such_page.md"]


@pytest.fixture
def program_size():
    """``experiments/program_size.py``, imported with its settings of XLA_FLAGS and
    float64 undone for the other tests."""
    import jax

    flags, x64 = os.environ.get("XLA_FLAGS"), jax.config.jax_enable_x64
    try:
        import program_size as ps
    finally:
        if flags is None:
            os.environ.pop("XLA_FLAGS", None)
        else:
            os.environ["XLA_FLAGS"] = flags
        jax.config.update("jax_enable_x64", x64)
    return ps


def test_program_size_page_has_this_commit_only(program_size, tmp_path):
    """The program-size page from a made-up run with ``--before``: the page and its JSON
    carry this commit's figures only; the comparison goes to ``--out``."""
    import argparse

    ps = program_size
    names = ["linear_17pt", "constrained_17pt", "refine", "estimate_relative_pose",
             "estimate_relative_pose_robust"]

    def rows(versions):
        return [dict(version=v, estimator=n, fusions=100 + 10 * i + j, instructions=1000 + i,
                     trace_lower_s=0.5, compile_s=1.0 + j, top_lines=[(f"_m.py:{i}", 3)],
                     latency_min_us=100.0, kernels_per_call=50.0)
                for j, v in enumerate(versions) for i, n in enumerate(names)]

    def batched(versions):
        return [dict(version=v, dtype=d, problems=64, compile_and_first_s=2.0, fusions=300,
                     instructions=9000, qr_fusions=0, per_problem_us=40.0)
                for v in versions for d in ("float64", "float32")]

    profiles = [dict(estimator="estimate_relative_pose", kernels_per_call=50.0,
                     kernel_us=100.0, top=[("f (in g)", 60.0)])]
    both = ["before (abc1234)", ps.NOW]
    out, pages = tmp_path / "out", tmp_path / "pages"
    args = argparse.Namespace(points=30, outliers=0.25, calls=8, before="abc1234", compiles=1,
                              batch=64, suite=False, out=str(out), page_dir=str(pages),
                              argv=[])
    ps.write_outputs(args, rows(both), batched(both), None, profiles, None)
    page = (pages / "program_size.md").read_text()
    assert "abc1234" not in page and "before" not in page.lower()
    assert "| `estimate_relative_pose` | 131 |" in page and "## Targets" in page
    data = json.loads((pages / "program_size.json").read_text())
    assert {r["version"] for r in data["results"]["rows"] + data["results"]["batched"]} == {ps.NOW}
    compared = (out / "before_after.md").read_text()
    assert "| `estimate_relative_pose` | before (abc1234) | 130 |" in compared
    assert "130 to 131 fusions" in compared
    run = json.loads((out / "run.json").read_text())
    assert {r["version"] for r in run["rows"]} == set(both)
    assert "abc1234" not in (out / "summary.md").read_text()

    # Without --before: no comparison; no --page-dir: no page.
    out2 = tmp_path / "out2"
    args.before, args.out, args.page_dir = None, str(out2), None
    ps.write_outputs(args, rows([ps.NOW]), batched([ps.NOW]), None, profiles, None)
    assert sorted(os.listdir(out2)) == ["run.json", "summary.md"]
    with pytest.raises(SystemExit):
        ps.main(["--before", "abc1234", "--page-dir", str(pages)])


def test_learned_weights_page():
    """The committed page of ``experiments/learned_weights.py`` (its training run takes
    half an hour, beyond the suite): every method with its exact AUC at the fine and
    the literature's thresholds, the learned, classification-only and oracle methods
    named as the JSON promises, a primary threshold where the best hand-set method's
    AUC is below 80, the targets judged, the training counts adding up."""
    import learned_weights as lw

    with open(os.path.join(ROOT, "docs", "benchmarks", "learned_weights.json")) as fh:
        data = json.load(fh)
    assert data["stamp"]["command"].startswith("python experiments/learned_weights.py")
    res = data["results"]
    methods = res["methods"]
    assert "learned" in methods and any("classification" in m for m in methods)
    assert sum("oracle" in m for m in methods) == 2
    fine = sorted(float(k) for k in methods["learned"]["auc"] if k not in ("5", "10", "20"))
    keys = [f"{t:g}" for t in fine] + ["5", "10", "20"]
    for m in methods.values():
        for s in (m, m["shifted"]):
            auc = [s["auc"][k] for k in keys]
            assert all(0 <= a <= 100 for a in auc)
            assert auc == sorted(auc)  # the integral of a CDF over x grows with x
            assert 0 <= s["success"] <= 1
            assert set(s["kinds"]) == set(lw.sim.MATCH_KINDS)
        assert m["ms_per_problem"] > 0
    p = res["primary_threshold_deg"]
    assert p in fine and res["best_hand_set"] in lw.HAND_SET
    assert methods[res["best_hand_set"]]["auc"][f"{p:g}"] < 80
    assert len(res["targets"]) == 4 and all(isinstance(t["passed"], bool) for t in res["targets"])
    for t in res["training"]:
        assert t["usable"] + t["failed"] + t["nonfinite"] + t["not_refined"] == t["problems"]


def test_learned_weights_pieces():
    """The script's pieces without the estimator: the features of a scored problem, the
    context-normalized network (one logit pair per match, finite, and permuting the
    matches permutes its output: it sees a set), the exact AUC (the mean of
    ``max(0, 1 − e / thr)``, failures counting 0) and the paired bootstrap."""
    import jax
    import jax.numpy as jnp

    import learned_weights as lw

    x = jax.jit(lambda k: lw.features(lw.sim.make_matched_problem(k, num_points=40)))(
        jax.random.key(0))
    assert x.shape[0] == 40 and bool(jnp.all(jnp.isfinite(x)))
    net = lw.ContextNet(x.shape[1], 8, 2, jax.random.key(1))
    perm = np.random.default_rng(0).permutation(40)
    y, yp = jax.jit(lambda x: (net(x), net(x[perm])))(x)
    assert y.shape == (40, 2) and bool(jnp.all(jnp.isfinite(y)))
    np.testing.assert_allclose(yp, y[perm], rtol=1e-12, atol=1e-12)
    err = np.array([0.0, 0.5, 1.0, 3.0, np.inf])
    np.testing.assert_allclose(lw.auc_terms(err, 2.0), [1.0, 0.75, 0.5, 0.0, 0.0])
    d = np.random.default_rng(1).normal(1.0, 0.1, 500)
    mean, (lo, hi) = lw.bootstrap(d, 2000)
    assert lo < mean < hi and abs(mean - 1.0) < 0.02 and hi - lo < 0.05

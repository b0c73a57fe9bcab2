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

SWEEP_ARGS = ["--trials", "6", "--points", "30", "--noise-levels", "0", "1", "--no-progress"]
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
    noise_sweep.run(noise_sweep.parse_args(SWEEP_ARGS + ALL + ["--out", out]))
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


def test_noise_sweep_same_numbers_on_two_devices(one_device_sweep, tmp_path):
    out = str(tmp_path / "sweep2")
    methods = ["--methods", "linear", "refined_geometric"]
    _run([sys.executable, os.path.join(ROOT, "experiments", "noise_sweep.py")] + SWEEP_ARGS
         + methods + ["--out", out],
         {"XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"})
    rows2, meta2 = _read(out)
    rows1 = [r for r in _read(one_device_sweep)[0] if r["method"] in methods]
    assert len(meta2["devices"]) == 2 and len(rows1) == len(rows2) == 24
    for a, b in zip(rows1, rows2):
        assert a["method"] == b["method"] and a["trial"] == b["trial"]
        # atol: noise-free trials sit at the rounding floor (~1e-12), where a different
        # chunking of the batch changes the last bits.
        np.testing.assert_allclose(float(a["rot_err_deg"]), float(b["rot_err_deg"]), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(float(a["t_err"]), float(b["t_err"]), rtol=1e-6, atol=1e-9)


def test_failed_trial_is_counted_not_fatal(tmp_path):
    """Axial rig, locally central: the linear system is rank deficient (rank 14); every
    trial fails with a result code and the sweep still completes."""
    out = str(tmp_path / "sweep_fail")
    meta = noise_sweep.run(noise_sweep.parse_args(
        SWEEP_ARGS + ["--rig", "axial", "--methods", "linear", "--out", out]))
    rows, _ = _read(out)
    assert len(rows) == 12 and all(int(r["result"]) != 0 for r in rows)
    assert [r["failures"] for r in meta["summary"]] == [6, 6]
    with open(os.path.join(out, "summary.md")) as fh:
        assert "6/6" in fh.read()


def test_benchmark_small(tmp_path):
    out = str(tmp_path / "bench.json")
    # Two of the four stages, each one compilation (the constrained one also gives the
    # refine stage its starts); the sweep above runs the other estimators.
    benchmark.main(["--batch-sizes", "4", "--points", "30", "--repeats", "1",
                    "--dtypes", "float64", "--stages", "linear", "constrained", "--no-poselib",
                    "--no-backends", "--latency-options", "gem_jax", "--latency-calls", "3",
                    "--json", out])
    with open(out) as fh:
        data = json.load(fh)
    assert {r["stage"] for r in data["rows"]} == {"linear", "constrained"}
    for r in data["rows"]:
        assert r["per_problem_us"] > 0 and np.isfinite(r["problems_per_s"])


def test_poselib_conventions_noise_free():
    pytest.importorskip("poselib")
    import jax

    import _common as C
    from gem_jax import sim

    p = sim.make_problem(jax.random.key(0), num_points=30, fov_deg=90.0)
    host = C.camera_bearings(jax.tree_util.tree_map(lambda a: np.asarray(a)[None], p))[0]
    R0 = np.asarray(p.R) @ np.asarray(jax.numpy.eye(3))
    R, t, _ = C.poselib_refine(host, R0, np.asarray(p.t) + 0.01)
    np.testing.assert_allclose(R, np.asarray(p.R), atol=1e-8)
    np.testing.assert_allclose(t, np.asarray(p.t), atol=1e-8)

"""``gem_jax.colmap`` on a small project of COLMAP's synthetic generator (a rig of two
cameras with distortion, three frames, wrong matches): the two-view geometries it writes
against the truth, COLMAP's mapper on them, resuming, the command, and bad input. The
robust estimator is compiled once for the file (one shape); the other checks verify
with known poses."""

import json
import os
import shutil
import sqlite3
import subprocess
import sys

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")
import gem_jax.colmap as gcm  # noqa: E402
from gem_jax.colmap import __main__ as cli  # noqa: E402

CALIBRATED = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
DEGENERATE = pycolmap.TwoViewGeometryConfiguration.DEGENERATE


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """The synthetic project: a pristine database (not to be written), its
    reconstruction (the truth) and its frame pairs read with the truth."""
    folder = tmp_path_factory.mktemp("colmap")
    pycolmap.set_random_seed(0)
    opt = pycolmap.SyntheticDatasetOptions(num_rigs=1, num_cameras_per_rig=2,
                                           num_frames_per_rig=3, num_points3D=60,
                                           inlier_match_ratio=0.7)
    path = str(folder / "pristine.db")
    db = pycolmap.Database.open(path)
    rec = pycolmap.synthesize_dataset(opt, db)
    pycolmap.synthesize_noise(pycolmap.SyntheticNoiseOptions(point2D_stddev=0.5), rec, db)
    db.close()
    return path, rec, gcm.read_database(path, reconstruction=rec)


def _copy(project, folder, name="database.db"):
    path = str(folder / name)
    shutil.copy(project[0], path)
    return path


def _truth(fp):
    """The true rig2_from_rig1 of every frame pair of distinct frames, metric."""
    return {int(p): pycolmap.Rigid3d(pycolmap.Rotation3d(fp.true_poses[p][:, :3]),
                                     fp.true_poses[p][:, 3])
            for p in np.flatnonzero(~fp.same_frame)}


def _written(path):
    db = pycolmap.Database.open(path)
    try:
        ids, geometries = db.read_two_view_geometries()
        return {pycolmap.pair_id_to_image_pair(i): g for i, g in zip(ids, geometries)}
    finally:
        db.close()


@pytest.fixture(scope="module")
def verified(project, tmp_path_factory):
    folder = tmp_path_factory.mktemp("verified")
    path = _copy(project, folder)
    summary = gcm.verify_database(path, progress=False, poses=str(folder / "poses.json"))
    return path, summary, folder


def test_verify_database_writes_the_rig_geometries(project, verified):
    """Every image pair CALIBRATED, its inliers among its matches and nearly the true
    ones, ``cam2_from_cam1`` the truth's and ``E`` its essential matrix; the poses of
    the frame pairs near the truth; the checkpoint gone."""
    _, rec, fp = project
    path, summary, folder = verified
    assert summary.written and summary.frame_pairs == 3
    assert summary.results == {"successful": 3}
    assert summary.verified == summary.image_pairs == len(fp.image_ids) == 15
    assert summary.image_pairs_same_frame == 3
    assert not os.path.exists(gcm.checkpoint_path(path))
    geometries = _written(path)
    assert len(geometries) == 15
    found = np.zeros(len(fp.matches), bool)
    for q, (a, b) in enumerate(fp.image_ids):
        g = geometries[(min(a, b), max(a, b))]
        if a > b:
            g.invert()
        assert g.config == CALIBRATED
        rows = slice(fp.image_pair_offsets[q], fp.image_pair_offsets[q + 1])
        key = lambda m: np.asarray(m, np.int64) @ np.array([1 << 32, 1])
        inliers = key(g.inlier_matches)
        assert np.isin(inliers, key(fp.matches[rows])).all()
        found[rows] = np.isin(key(fp.matches[rows]), inliers)
        truth = rec.images[b].cam_from_world() * rec.images[a].cam_from_world().inverse()
        error = (truth * g.cam2_from_cam1.inverse()).rotation.angle()
        assert np.degrees(error) < 0.3
        x1 = fp.bearings1[rows][found[rows]]
        x2 = fp.bearings2[rows][found[rows]]
        assert np.max(np.abs(np.sum(x2 * (x1 @ g.E.T), 1))) < 5e-3
    truth = fp.true_inliers
    f1 = 2 * np.sum(found & truth) / (found.sum() + truth.sum())
    assert f1 > 0.97 and summary.inlier_matches == found.sum()
    for p, T in _truth(fp).items():
        est = summary.poses[tuple(fp.frame_ids[p])]
        assert np.degrees((T * est.inverse()).rotation.angle()) < 0.3
    poses = json.loads((folder / "poses.json").read_text())
    assert len(poses) == 3 and all(p["result"] == "successful" for p in poses)
    assert sum(p["num_inliers"] for p in poses) == np.sum(found & ~fp.same_frame[
        np.repeat(np.arange(len(fp.frame_ids)), fp.num_matches)])
    assert "15 of 15 verified" in str(summary)


def test_mapper_registers_every_image(verified, tmp_path):
    path = verified[0]
    maps = pycolmap.incremental_mapping(path, str(tmp_path), str(tmp_path))
    assert max(r.num_reg_images() for r in maps.values()) == 6


def test_resume_keeps_the_finished_frame_pairs(project, verified, tmp_path):
    """A checkpoint cut short by a kill: its whole lines are kept, the cut one
    estimated again, and the result is the uninterrupted run's; a checkpoint of other
    arguments is not used."""
    fp = project[2]
    path = _copy(project, tmp_path)
    ckpt = gcm.checkpoint_path(path, tmp_path)
    gcm.estimate_frame_pairs(fp, checkpoint=ckpt, progress=False)
    text = open(ckpt).read()
    assert len(text.splitlines()) == 1 + 3
    with open(ckpt, "w") as fh:
        fh.write(text[: len(text) - 40])
    s = gcm.verify_database(path, checkpoint_dir=tmp_path, progress=False)
    assert s.resumed == 2 and not os.path.exists(ckpt)
    first = _written(verified[0])
    for k, g in _written(path).items():
        assert np.array_equal(g.inlier_matches, first[k].inlier_matches)
    with open(ckpt, "w") as fh:
        fh.write(text)
    s = gcm.verify_database(path, checkpoint_dir=tmp_path, progress=False,
                            threshold_px=3.0, write=False)
    assert s.resumed == 0 and not s.written


def test_command(project, tmp_path, monkeypatch, capsys):
    """``python -m gem_jax.colmap``'s main, in this process: the summary, the poses; an
    error named, exit status 1."""
    import jax

    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "")
                       + " --xla_force_host_platform_device_count=1")
    names = ("jax_enable_x64", "jax_enable_compilation_cache")
    before = {n: getattr(jax.config, n) for n in names}
    try:
        path = _copy(project, tmp_path)
        poses = tmp_path / "poses.json"
        assert cli.main([path, "--no-progress", "--no-compilation-cache", "--poses",
                         str(poses), "--min-num-inliers", "20", "--threshold-px", "2"]) == 0
        out = capsys.readouterr().out
        assert "15 of 15 verified" in out and "at least 20 inliers" in out
        assert len(json.loads(poses.read_text())) == 3
        assert cli.main([str(tmp_path / "missing.db"), "--no-compilation-cache"]) == 1
        assert "missing.db" in capsys.readouterr().err
    finally:
        for n, v in before.items():
            jax.config.update(n, v)


def test_import_needs_pycolmap():
    """``import gem_jax`` never imports pycolmap or gem_jax.colmap; gem_jax.colmap
    without pycolmap says what to install."""
    code = ("import sys; sys.modules['pycolmap'] = None; import gem_jax\n"
            "assert 'gem_jax.colmap' not in sys.modules\n"
            "try:\n    import gem_jax.colmap\nexcept ImportError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert 'pip install "gem_jax[colmap]"' in out.stdout


def test_scale_open_writes_only_pairs_of_one_camera(project):
    """A pose whose scale the inliers leave open: only image pairs of one camera (and
    those inside a frame) are verified."""
    fp = project[2]
    poses = {p: gcm.RigPose(*fp.frame_ids[p].tolist(), T, "successful", False, 0)
             for p, T in _truth(fp).items()}
    g = gcm.two_view_geometries(fp, poses)
    for q, (a, b) in enumerate(fp.image_ids):
        s = fp.image_pair_offsets[q]
        same = fp.camera1[s] == fp.camera2[s] or fp.same_frame[fp.image_pair_frame_pair[q]]
        assert (g[(a, b)].config == CALIBRATED) == same
        assert (len(g[(a, b)].inlier_matches) > 0) == same


def test_rigs_of_one_without_frames(project, tmp_path):
    """A database without rigs or frames: each camera a rig of one, each image a frame;
    the known poses verify its image pairs."""
    _, rec, fp = project
    src = pycolmap.Database.open(project[0])
    path = str(tmp_path / "no_frames.db")
    db = pycolmap.Database.open(path)
    for c in src.read_all_cameras():
        db.write_camera(c, use_camera_id=True)
    for im in src.read_all_images():
        db.write_image(pycolmap.Image(name=im.name, camera_id=im.camera_id,
                                      image_id=im.image_id), use_image_id=True)
        db.write_keypoints(im.image_id, src.read_keypoints(im.image_id))
    ids, matches = src.read_all_matches()
    for i, m in zip(ids, matches):
        db.write_matches(*pycolmap.pair_id_to_image_pair(i), m)
    src.close()
    db.close()
    one = gcm.read_database(path, reconstruction=rec)
    assert one.rigs_of_one and len(one.frame_ids) == len(one.image_ids) == 15
    assert np.all(one.centers == 0) and not one.same_frame.any()
    poses = {p: pycolmap.Rigid3d(pycolmap.Rotation3d(one.true_poses[p][:, :3]),
                                 one.true_poses[p][:, 3]) for p in range(15)}
    g = gcm.two_view_geometries(one, poses)
    assert all(x.config == CALIBRATED for x in g.values())


def _sql(path, *statements):
    con = sqlite3.connect(path)
    with con:
        for s in statements:
            con.execute(s)
    con.close()


def test_bad_input_is_named(project, tmp_path):
    """Each bad input raises an error that names it."""
    with pytest.raises(FileNotFoundError, match="missing.db"):
        gcm.read_database(tmp_path / "missing.db")
    (tmp_path / "notes.txt").write_text("not a database")
    with pytest.raises(ValueError, match="not a COLMAP database"):
        gcm.read_database(tmp_path / "notes.txt")
    with pytest.raises(ValueError, match="threshold_px"):
        gcm.verify_database(project[0], threshold_px=-1.0)
    with pytest.raises(ValueError, match="min_num_inliers"):
        gcm.verify_database(project[0], min_num_inliers=2.5)

    path = _copy(project, tmp_path, "uncalibrated.db")
    db = pycolmap.Database.open(path)
    rig = db.read_all_rigs()[0]
    sensor = next(iter(rig.non_ref_sensors))
    rig.reset_sensor_from_rig(sensor)
    db.update_rig(rig)
    db.close()
    with pytest.raises(ValueError, match=f"rig 1 has no calibration .* camera {sensor.id}"):
        gcm.read_database(path)

    for statement, message in [
            ("DELETE FROM cameras WHERE camera_id = 2", "camera 2"),
            ("DELETE FROM keypoints WHERE image_id = 1", "image 1 .* no keypoints"),
            ("DELETE FROM matches", "no matches"),
            ("UPDATE cameras SET model = 99 WHERE camera_id = 2",
             "camera 2 .* cannot be read: Camera model")]:
        path = _copy(project, tmp_path, "broken.db")
        _sql(path, statement)
        with pytest.raises(ValueError, match=message):
            gcm.read_database(path)


def test_distortion_models_and_empty_matches(project, tmp_path):
    """A camera of another model (OPENCV, the same distortion) reads to the same
    bearings; one whose model gives no finite bearing leaves its matches weight 0 and
    its image pairs unverified; an image pair with no matches is left out."""
    _, rec, fp = project
    path = _copy(project, tmp_path)
    db = pycolmap.Database.open(path)
    first, second = db.read_all_cameras()[:2]
    f, cx, cy, k = first.params
    opencv = pycolmap.Camera.create_from_model_name(first.camera_id, "OPENCV", f,
                                                     first.width, first.height)
    opencv.params = [f, f, cx, cy, k, 0.0, 0.0, 0.0]
    db.update_camera(opencv)
    second.params = [np.nan, *list(second.params)[1:]]
    db.update_camera(second)
    a, b = (int(x) for x in fp.image_ids[0])
    db.delete_matches(a, b)
    db.write_matches(a, b, np.zeros((0, 2), np.uint32))
    db.close()
    other = gcm.read_database(path, reconstruction=rec)
    assert len(other.image_ids) == len(fp.image_ids) - 1
    assert (a, b) not in {tuple(x) for x in other.image_ids.tolist()}
    k1, k2 = ([c.camera_id for c in other.cameras].index(c.camera_id)
              for c in (first, second))
    assert other.cameras[k1].model.name == "OPENCV"
    kept = np.ones(len(fp.matches), bool)
    kept[fp.image_pair_offsets[0]: fp.image_pair_offsets[1]] = False
    rows = other.camera1 == k1
    np.testing.assert_allclose(other.bearings1[rows], fp.bearings1[kept][rows], atol=1e-12)
    bad = (other.camera1 == k2) | (other.camera2 == k2)
    weights = other.flat_rays()[4]
    assert bad.any() and np.all(weights[bad] == 0) and np.all(weights[~bad] == 1)
    assert np.isfinite(other.flat_rays()[0]).all()
    g = gcm.two_view_geometries(other, _truth(other))
    for q, (a, b) in enumerate(other.image_ids):
        s = other.image_pair_offsets[q]
        assert (g[(a, b)].config == CALIBRATED) == (k2 not in (other.camera1[s],
                                                               other.camera2[s]))


def test_never_half_written(project, tmp_path):
    """A write that fails midway and a locked database: an error naming the database,
    and its two-view geometries as they were."""
    path = _copy(project, tmp_path)
    before = {k: g.inlier_matches.copy() for k, g in _written(path).items()}
    fp = project[2]
    new = gcm.two_view_geometries(fp, _truth(fp))
    broken = dict(new)
    broken[next(iter(broken))] = None  # pycolmap refuses it while staging
    with pytest.raises(TypeError):
        gcm.write_two_view_geometries(path, broken)
    lock = sqlite3.connect(path, isolation_level=None)
    lock.execute("BEGIN IMMEDIATE")
    with pytest.raises(RuntimeError, match="database.db"):
        gcm.write_two_view_geometries(path, new, timeout=0.1)
    lock.execute("ROLLBACK")
    lock.close()
    after = _written(path)
    assert set(after) == set(before)
    assert all(np.array_equal(after[k].inlier_matches, v) for k, v in before.items())
    assert gcm.write_two_view_geometries(path, new) == len(new)
    assert all(g.config == CALIBRATED for g in _written(path).values())


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="root writes read-only files")
def test_read_only_database_is_refused(project, tmp_path):
    path = _copy(project, tmp_path)
    os.chmod(path, 0o444)
    try:
        with pytest.raises(RuntimeError, match="read-only"):
            gcm.verify_database(path, progress=False)
    finally:
        os.chmod(path, 0o644)

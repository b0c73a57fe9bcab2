"""Conversions to PoseLib's and COLMAP's conventions, both ways (and against the
libraries themselves where they are installed)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gem_jax as gj
from gem_jax import sim


def _rotations():
    keys = jax.random.split(jax.random.key(0), 6)
    Rs = [sim.random_rotation(k) for k in keys]
    Rs += [jnp.eye(3), gj.so3_exp(jnp.array([np.pi, 0.0, 0.0])),
           gj.so3_exp(jnp.array([0.0, np.pi - 1e-9, 0.0])), gj.so3_exp(jnp.array([0.0, 0.0, -np.pi]))]
    return Rs


@pytest.mark.parametrize("order", ["wxyz", "xyzw"])
def test_quaternion_round_trip(order):
    for R in _rotations():
        q = gj.quaternion_from_rotation(R, order)
        np.testing.assert_allclose(gj.rotation_from_quaternion(q, order), R, atol=1e-12)
        w = q[0] if order == "wxyz" else q[3]
        assert w >= 0 and abs(float(jnp.linalg.norm(q)) - 1) < 1e-12
    with pytest.raises(ValueError, match="order"):
        gj.quaternion_from_rotation(jnp.eye(3), "zyxw")


def test_rig_camera_round_trip_and_meaning():
    rig = sim.make_rig(jax.random.key(3))
    X_cam = jnp.array([0.3, -0.2, 2.0])
    for c, Rc in zip(rig.centers, rig.rotations):
        R, t = gj.cam_from_rig(c, Rc)
        X_rig = Rc @ X_cam + c
        np.testing.assert_allclose(R @ X_rig + t, X_cam, atol=1e-12)
        c2, Rc2 = gj.rig_camera(R, t)
        np.testing.assert_allclose(c2, c, atol=1e-12)
        np.testing.assert_allclose(Rc2, Rc, atol=1e-12)
    R, t = sim.random_rotation(jax.random.key(1)), jnp.array([1.0, 2.0, 3.0])
    Ri, ti = gj.invert_pose(R, t)
    X = jnp.array([0.5, -1.0, 4.0])
    np.testing.assert_allclose(Ri @ (R @ X + t) + ti, X, atol=1e-12)


def test_pinhole_bearings():
    f = jnp.array([[0.1, -0.2, 1.0], [0.0, 0.0, 1.0], [-0.5, 0.4, 1.0]])
    f = f / jnp.linalg.norm(f, axis=1, keepdims=True)
    focal, pp = jnp.array([800.0, 810.0]), jnp.array([320.0, 240.0])
    px = f[:, :2] / f[:, 2:] * focal[None] + pp[None]
    np.testing.assert_allclose(gj.pinhole_bearings(px, focal, pp), f, atol=1e-12)


def test_against_poselib_and_pycolmap():
    poselib = pytest.importorskip("poselib")
    pycolmap = pytest.importorskip("pycolmap")
    R, t = np.asarray(sim.random_rotation(jax.random.key(5))), np.array([0.4, -1.0, 2.0])
    p = poselib.CameraPose()
    p.R, p.t = R, t
    np.testing.assert_allclose(gj.quaternion_from_rotation(jnp.asarray(R), "wxyz"),
                               np.asarray(p.q) * np.sign(p.q[0]), atol=1e-12)
    T = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
    q = np.asarray(T.rotation.quat)
    np.testing.assert_allclose(gj.quaternion_from_rotation(jnp.asarray(R), "xyzw"),
                               q * np.sign(q[3]), atol=1e-12)
    np.testing.assert_allclose(gj.rotation_from_quaternion(jnp.asarray(q), "xyzw"), R,
                               atol=1e-12)
    Ri, ti = gj.invert_pose(jnp.asarray(R), jnp.asarray(t))
    np.testing.assert_allclose(Ri, T.inverse().rotation.matrix(), atol=1e-12)
    np.testing.assert_allclose(ti, T.inverse().translation, atol=1e-12)
    X = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(R @ X + t, T * X, atol=1e-12)

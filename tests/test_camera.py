import numpy as np
import pytest
import torch

from mapsam import camera
from mapsam.errors import InputError

K = np.array([[100.0, 0, 31.5], [0, 110.0, 23.5], [0, 0, 1]])


def random_pose(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
    return T


def test_backproject_then_project_returns_the_pixels_numpy_and_torch():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, size=(48, 64))
    pose = random_pose(rng)
    pts = camera.backproject(depth, K, pose)
    uv, z = camera.project(pts.reshape(-1, 3), K, pose)
    u, v = camera.pixel_grid(64, 48, depth)
    assert np.allclose(uv[:, 0], u.ravel()) and np.allclose(uv[:, 1], v.ravel())
    assert np.allclose(z, depth.ravel())
    # torch, batched over two frames, gives the same numbers
    d_t = torch.as_tensor(np.stack([depth, depth]))
    pts_t = camera.backproject(
        d_t, torch.as_tensor(np.stack([K, K])), torch.as_tensor(np.stack([pose, pose]))
    )
    assert pts_t.shape == (2, 48, 64, 3)
    assert np.allclose(pts_t[1].numpy(), pts)


def test_invert_pose_and_rigid_check():
    pose = random_pose(np.random.default_rng(1))
    assert np.allclose(camera.invert_pose(pose) @ pose, np.eye(4))
    assert np.allclose(camera.invert_pose(torch.as_tensor(pose)).numpy(), np.linalg.inv(pose))
    camera.check_pose(pose)
    bad = pose.copy()
    bad[:3, :3] *= 1.1
    with pytest.raises(InputError, match="orthonormal"):
        camera.check_pose(bad, "pose/3.txt")
    bad = pose.copy()
    bad[0, 0] = -np.inf
    assert not camera.is_finite_pose(bad)
    with pytest.raises(InputError, match="inf or NaN"):
        camera.check_pose(bad)


def test_scale_intrinsics_keeps_the_same_ray_through_pixel_centres():
    # the centre of the image stays the centre, and a half-size image halves focal lengths
    K2 = camera.scale_intrinsics(K, (64, 48), (32, 24))
    assert np.allclose(K2[0, 0], 50) and np.allclose(K2[1, 1], 55)
    # a point projecting to pixel corner (0, 0) - i.e. u = -0.5 - stays on the corner
    assert np.isclose((-0.5 - K[0, 2]) / K[0, 0], (-0.5 - K2[0, 2]) / K2[0, 0])
    assert np.allclose(camera.scale_intrinsics(torch.as_tensor(K), (64, 48), (32, 24)).numpy(), K2)


def test_warp_to_intrinsics_matches_projecting_points():
    K_dst = np.array([[83.3, 0, 40.7], [0, 79.1, 29.3], [0, 0, 1]])
    rng = np.random.default_rng(2)
    depth = rng.uniform(1, 3, size=(48, 64)).astype(np.float32)
    out = camera.warp_to_intrinsics(depth, K, K_dst, (80, 60), nearest=True)
    assert out.shape == (60, 80)
    # each destination pixel holds the depth of the source pixel its ray passes through
    # (OpenCV resolves pixel positions to 1/32 px, so near-ties may round the other way)
    pts = camera.backproject(out.astype(np.float64), K_dst)
    uv, _ = camera.project(pts[out > 0], K)
    src = depth[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    assert np.isclose(src, out[out > 0]).mean() > 0.97
    assert (out > 0).mean() > 0.3  # the destination sees more than the source


def test_parse_size():
    assert camera.parse_size("320x240") == (320, 240)
    with pytest.raises(InputError, match="WIDTHxHEIGHT"):
        camera.parse_size("320")
    with pytest.raises(InputError, match="positive"):
        camera.parse_size("0x10")


def test_intrinsics_check():
    assert camera.check_intrinsics(np.eye(4) * 2).shape == (3, 3)
    with pytest.raises(InputError, match="focal"):
        camera.check_intrinsics(np.zeros((3, 3)), "intrinsic_color.txt")


def test_register_depth_moves_a_plane_by_the_rig_offset():
    size = (64, 48)
    depth = np.full((48, 64), 2.0, np.float32)  # a wall 2 m in front of the depth camera
    sideways = np.eye(4)
    sideways[0, 3] = 0.1  # the point moves +x in colour coordinates: the image shifts right
    out = camera.register_depth(depth, K, K, size, sideways)
    shift = round(K[0, 0] * 0.1 / 2.0)  # 5 px
    assert np.allclose(out[:, shift + 1 :], 2.0) and (out[:, :shift] == 0).all()
    # a lower-resolution colour camera at the same place sees the wall unchanged
    half = camera.scale_intrinsics(K, size, (32, 24))
    assert np.allclose(camera.register_depth(depth, K, half, (32, 24), np.eye(4)), 2.0)
    # the nearest surface wins where two land on one pixel: a near left half (shifted 10 px)
    # covers the first columns of the far right half (shifted 5 px)
    step = depth.copy()
    step[:, :32] = 1.0
    out = camera.register_depth(step, K, K, size, sideways)
    assert (out[:, 37:42] == 1.0).all() and (out[:, 43:] == 2.0).all()

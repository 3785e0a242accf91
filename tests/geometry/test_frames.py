import numpy as np
import open3d as o3d
import pytest
import torch
from conftest import random_frame

from pcflow import CameraIntrinsics, RGBDFrame


def open3d_points(frame: RGBDFrame, index: int) -> tuple[np.ndarray, np.ndarray]:
    rgbd, intrinsic = frame.to_open3d(index)
    pcd = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic)
    return np.asarray(pcd.points), np.asarray(pcd.colors)


def test_unprojection_matches_open3d(rng):
    frame = random_frame(rng, batch=3, height=48, width=64)
    cloud = frame.to_points()
    for b, (positions, colors) in enumerate(zip(cloud.split("positions"), cloud.split("colors"))):
        ref_points, ref_colors = open3d_points(frame, b)
        assert positions.shape == ref_points.shape  # same valid pixels, same (row-major) order
        assert np.abs(positions.numpy() - ref_points).max() <= 1e-5
        assert np.abs(colors.numpy() - ref_colors).max() <= 1e-6


def test_per_sample_intrinsics(rng):
    cams = (CameraIntrinsics(30.0, 30.0, 15.5, 11.5, 32, 24), CameraIntrinsics(50.0, 45.0, 14.0, 12.0, 32, 24))
    frame = random_frame(rng, batch=2, intrinsics=cams[0])
    frame = RGBDFrame(frame.rgb, frame.depth, cams)
    cloud = frame.to_points()
    for b in range(2):
        single = RGBDFrame(frame.rgb[b:b + 1], frame.depth[b:b + 1], cams[b]).to_points()
        assert torch.equal(cloud.split()[b], single.positions)
        ref, _ = open3d_points(frame, b)
        assert np.abs(cloud.split()[b].numpy() - ref).max() <= 1e-5


def test_from_open3d_rgbd(rng):
    frame = random_frame(rng, batch=1)
    rgbd, _ = frame.to_open3d(0)
    back = RGBDFrame.from_open3d(rgbd, frame.intrinsics)
    assert torch.equal(back.depth, frame.depth)
    assert torch.allclose(back.rgb, frame.rgb, atol=1e-6)
    # Open3D's default grey-scale RGBD image becomes grey RGB
    grey = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray((frame.rgb[0].permute(1, 2, 0) * 255).byte().numpy())),
        o3d.geometry.Image(frame.depth[0, 0].numpy()), depth_scale=1.0, depth_trunc=100.0)
    g = RGBDFrame.from_open3d(grey, frame.intrinsics)
    assert torch.equal(g.rgb[:, 0], g.rgb[:, 1]) and torch.equal(g.depth, frame.depth)


def test_depth_scale_and_valid_mask():
    depth_mm = np.array([[0, 1000], [2500, 65]], dtype=np.uint16)
    cam = CameraIntrinsics.from_fov(60.0, 2, 2)
    frame = RGBDFrame.from_numpy(np.zeros((2, 2, 3), np.uint8), depth_mm, cam, depth_scale=1000.0)
    assert torch.allclose(frame.depth[0, 0], torch.tensor([[0.0, 1.0], [2.5, 0.065]]))
    assert frame.valid_mask[0, 0].tolist() == [[False, True], [True, True]]
    assert frame.to_points().num_points == 3


def test_nonfinite_depth_policy():
    cam = CameraIntrinsics.from_fov(60.0, 3, 2)
    depth = np.array([[1.0, np.nan, 2.0], [np.inf, 1.5, 0.0]], dtype=np.float32)
    with pytest.raises(ValueError, match="depth has 2 NaN/inf pixels"):
        RGBDFrame.from_numpy(np.zeros((2, 3, 3), np.uint8), depth, cam)
    frame = RGBDFrame.from_numpy(np.zeros((2, 3, 3), np.uint8), depth, cam, nonfinite_depth="invalid")
    assert frame.valid_mask.sum() == 3 and torch.isfinite(frame.depth).all()
    assert frame.to_points().num_points == 3


def test_indexing_and_pose(rng):
    frame = random_frame(rng, batch=3)
    T = torch.eye(4).repeat(3, 1, 1)
    T[:, 0, 3] = torch.tensor([1.0, 2.0, 3.0])
    frame = RGBDFrame(frame.rgb, frame.depth, frame.intrinsics, T)
    sub = frame[1:]
    assert sub.batch_size == 2 and torch.equal(sub.T_world_camera[:, 0, 3], torch.tensor([2.0, 3.0]))
    assert frame[-1].batch_size == 1 and torch.equal(frame[-1].depth, frame.depth[2:])
    world = frame.to_points().to_world()
    cam_pts = frame.to_points()
    assert torch.allclose(world.positions, cam_pts.positions + T[cam_pts.batch_idx, :3, 3])


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda f: dict(depth=-f.depth), "depth must be >= 0"),
        (lambda f: dict(depth=f.depth[:, :, :-1]), r"rgb must have shape \(2, 3, 23, 32\)"),
        (lambda f: dict(depth=f.depth[0]), r"depth must have shape \(B, 1, H, W\)"),
        (lambda f: dict(rgb=f.rgb[:1]), r"rgb must have shape \(2, 3, 24, 32\)"),
        (lambda f: dict(rgb=(f.rgb * 255).to(torch.uint8)), "rgb must be a floating-point tensor"),
        (lambda f: dict(depth=f.depth.numpy()), "depth must be a torch.Tensor"),
        (lambda f: dict(intrinsics=CameraIntrinsics.from_fov(60, 16, 24)), "intrinsics are for 16x24"),
        (lambda f: dict(intrinsics=(f.intrinsics,) * 3), "intrinsics must be one CameraIntrinsics or 2"),
        (lambda f: dict(T_world_camera=torch.eye(3)), r"T_world_camera must have shape \(4, 4\)"),
        (lambda f: dict(T_world_camera=torch.eye(4).repeat(3, 1, 1)), "batch size 1 or 2"),
    ],
)
def test_bad_frames(rng, change, match):
    frame = random_frame(rng, batch=2)
    kwargs = dict(rgb=frame.rgb, depth=frame.depth, intrinsics=frame.intrinsics)
    kwargs.update(change(frame))
    with pytest.raises(ValueError, match=match):
        RGBDFrame(**kwargs)


def test_bad_numpy_inputs():
    cam = CameraIntrinsics.from_fov(60.0, 4, 4)
    with pytest.raises(ValueError, match="rgb must have shape"):
        RGBDFrame.from_numpy(np.zeros((4, 4)), np.ones((4, 4)), cam)
    with pytest.raises(ValueError, match="rgb must be uint8 or float"):
        RGBDFrame.from_numpy(np.zeros((4, 4, 3), np.int32), np.ones((4, 4)), cam)
    with pytest.raises(ValueError, match="depth_scale must be > 0"):
        RGBDFrame.from_numpy(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4)), cam, depth_scale=0)


@pytest.mark.parametrize("threads", [1, 2, 5])
@pytest.mark.parametrize("per_sample", [False, True])
@pytest.mark.parametrize("invalid", [0.0, 0.3, 1.0])
def test_fused_kernel_matches_torch(rng, per_sample, invalid, threads):
    """The numba CPU kernel (on any number of threads) and the torch implementation give identical clouds."""
    from pcflow.geometry import _kernels
    from pcflow.geometry.camera import pixel_rays
    from pcflow.geometry.frames import unproject_valid_torch

    assert _kernels.available(torch.zeros(1))
    frame = random_frame(rng, batch=3, invalid=invalid)
    cams = tuple(CameraIntrinsics(30.0 + i, 28.0, 15.2, 11.7 - i, 32, 24) for i in range(3))
    rays = torch.cat([pixel_rays(c) for c in cams]) if per_sample else pixel_rays(frame.intrinsics)
    for rgb in (frame.rgb, None):
        fused = _kernels.unproject_valid(frame.depth, rays, rgb, threads=threads)
        reference = unproject_valid_torch(frame.depth, rays, rgb)
        for a, b in zip(fused, reference):
            assert (a is None and b is None) or torch.equal(a, b)


def test_unprojection_is_differentiable(rng):
    frame = random_frame(rng, batch=2)
    depth = frame.depth.clone().requires_grad_(True)
    cloud = RGBDFrame(frame.rgb, depth, frame.intrinsics).to_points()
    cloud.positions[:, 2].sum().backward()
    assert torch.equal(depth.grad, frame.valid_mask.float())  # dz/dD = 1 on valid pixels


def test_numpy_index_and_colour_dtype(rng):
    frame = random_frame(rng, batch=2)
    assert frame[np.int64(1)].batch_size == 1 and torch.equal(frame[np.int64(1)].depth, frame.depth[1:])
    wide = RGBDFrame(frame.rgb.double(), frame.depth, frame.intrinsics)
    assert wide.to_points().attribute("colors").dtype == torch.float64  # same on the fused and the torch path



def _world_by_pixel(frame: RGBDFrame, flow=None, mirror_columns=False, reflection=None) -> dict:
    """``{(b, v, u): world position}`` of each valid pixel's point, moved by ``flow`` ``(B, 3, H, W)`` when
    given, optionally reflected by ``reflection`` and keyed by the mirrored column ``W - 1 - u``."""
    cloud = frame.to_points()
    if flow is not None:
        cloud = cloud.offset(flow.permute(0, 2, 3, 1)[frame.valid_mask[:, 0]])
    positions = cloud.to_world().positions.double()
    if reflection is not None:
        positions = positions @ reflection.T
    W = frame.width
    keys = [(int(b), int(p) // W, W - 1 - int(p) % W if mirror_columns else int(p) % W)
            for b, p in zip(cloud.batch_idx, cloud.pixel_idx)]
    return dict(zip(keys, positions))


@pytest.mark.parametrize("world_normal", [(1.0, 0.0, 0.0), (0.3, -1.2, 0.5)])
def test_mirror_reflects_every_point_in_the_world_plane(rng, world_normal):
    from conftest import random_rigid

    from pcflow.geometry.camera import mirror_poses, world_reflection
    from pcflow.geometry.frames import mirror_vector_image

    frame = random_frame(rng, batch=2, height=24, width=32)  # an off-centre principal point
    frame = RGBDFrame(frame.rgb, frame.depth, frame.intrinsics,
                      torch.stack([random_rigid(rng), random_rigid(rng)]).float())
    mirrored = frame.mirror(world_normal)
    M = world_reflection(world_normal)
    assert torch.allclose(M @ M, torch.eye(3, dtype=torch.float64)) and float(torch.det(M)) == pytest.approx(-1)
    T = mirrored.T_world_camera.double()
    assert torch.allclose(torch.det(T[:, :3, :3]), torch.ones(2, dtype=torch.float64), atol=1e-5)
    assert mirrored.intrinsics.cx == pytest.approx(31 - frame.intrinsics.cx)

    # the naive reference: each valid pixel (v, u), unprojected and reflected in the world, is the point
    # of pixel (v, W-1-u) of the mirrored frame; moved by a flow image, the same holds for the mirrored flow
    flow = torch.from_numpy(rng.normal(scale=0.05, size=(2, 3, 24, 32)).astype(np.float32))
    for frame_flow, mirrored_flow in ((None, None), (flow, mirror_vector_image(flow))):
        want = _world_by_pixel(frame, frame_flow, mirror_columns=True, reflection=M)
        got = _world_by_pixel(mirrored, mirrored_flow)
        assert want.keys() == got.keys()
        assert max(float((want[k] - got[k]).abs().max()) for k in want) < 1e-4
    assert torch.equal(mirrored.rgb, frame.rgb.flip(-1))

    # the cloud's own mirror is the mirrored frame's cloud, point for point by pixel
    cloud, cloud_of_mirror = frame.to_points().mirror(world_normal), mirrored.to_points()
    by_pixel = {(int(b), int(p)): x for b, p, x in zip(cloud.batch_idx, cloud.pixel_idx, cloud.positions)}
    assert len(by_pixel) == len(cloud_of_mirror.positions)
    for b, p, x in zip(cloud_of_mirror.batch_idx, cloud_of_mirror.pixel_idx, cloud_of_mirror.positions):
        assert torch.allclose(by_pixel[(int(b), int(p))], x, atol=1e-6)
    assert cloud.intrinsics == cloud_of_mirror.intrinsics
    assert torch.allclose(cloud.T_world_camera, cloud_of_mirror.T_world_camera)

    # twice gives the frames back; a camera on the plane looking along it keeps its pose
    twice = mirrored.mirror(world_normal)
    assert torch.equal(twice.rgb, frame.rgb) and torch.equal(twice.depth, frame.depth)
    assert twice.intrinsics == frame.intrinsics
    assert torch.allclose(twice.T_world_camera, frame.T_world_camera, atol=1e-6)
    on_plane = torch.tensor([[1.0, 0, 0, 0], [0, 0, 1, -0.62], [0, -1, 0, 0.62], [0, 0, 0, 1]])  # x along the normal
    assert torch.allclose(mirror_poses(on_plane, (1.0, 0.0, 0.0)), on_plane)


def test_mirror_refuses_a_bad_plane(rng):
    frame = random_frame(rng, batch=1)
    for normal in [(0.0, 0.0, 0.0), (1.0, 0.0), (float("nan"), 1.0, 0.0)]:
        with pytest.raises(ValueError, match="world_normal"):
            frame.mirror(normal)


def test_crop_keeps_every_pixel_at_its_point(rng):
    from conftest import random_rigid

    frame = random_frame(rng, batch=3, height=24, width=32)  # an off-centre principal point
    frame = RGBDFrame(frame.rgb, frame.depth, frame.intrinsics, torch.stack([random_rigid(rng) for _ in range(3)]).float())
    left, top = [0, 13, 17], [5, 0, 10]
    crop = frame.crop(left, top, 15, 14)
    assert (crop.height, crop.width) == (14, 15) and len(crop.intrinsics) == 3
    # the naive reference: pixel (v, u) of crop i is pixel (v + top[i], u + left[i]) of frame i, world point and colour
    whole = _world_by_pixel(frame)
    got = _world_by_pixel(crop)
    assert got and all(torch.allclose(x, whole[(b, v + top[b], u + left[b])], atol=1e-5) for (b, v, u), x in got.items())
    assert len(got) == int((crop.depth > 0).sum())
    for i in range(3):
        assert torch.equal(crop.rgb[i], frame.rgb[i, :, top[i]:top[i] + 14, left[i]:left[i] + 15])
    with pytest.raises(ValueError, match="exceeds the 32x24 image"):
        frame.crop([18, 0, 0], [0, 0, 0], 15, 14)
    with pytest.raises(ValueError, match="one per image"):
        frame.crop([0, 0], [0, 0], 15, 14)

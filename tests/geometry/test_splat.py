import numpy as np
import open3d as o3d
import pytest
import torch
from conftest import random_frame
from hypothesis import given, settings
from hypothesis import strategies as st

from pcflow import CameraIntrinsics, PointCloud, RGBDFrame, splat_pixels, splat_zbuffer
from pcflow.geometry.splat import fill_from_background, sample_depth


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), batch=st.integers(1, 4), height=st.integers(1, 20),
       width=st.integers(1, 20), invalid=st.floats(0.0, 1.0))
def test_splat_after_unproject_returns_input(seed, batch, height, width, invalid):
    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics(fx=20.0, fy=20.0, cx=width / 2, cy=height / 2, width=width, height=height)
    frame = random_frame(rng, batch=batch, height=height, width=width, invalid=invalid, intrinsics=cam)
    cloud = frame.to_points()
    colors, mask = cloud.splat("colors", fill=-1.0)
    assert torch.equal(mask, frame.valid_mask)
    assert torch.equal(colors, torch.where(mask, frame.rgb, torch.full_like(frame.rgb, -1.0)))
    z, _ = cloud.splat(cloud.positions[:, 2])
    assert torch.allclose(z, frame.depth, rtol=1e-6)  # project(unproject(D)) == D on valid pixels
    depth, hit = cloud.render_depth()  # the same through projection and the z-buffer
    assert torch.equal(hit, frame.valid_mask) and torch.allclose(depth, frame.depth, rtol=1e-6)
    assert torch.equal(cloud.sample_image(frame.rgb), cloud.attribute("colors"))  # the image back at the points
    assert torch.equal(cloud.sample_image(colors), cloud.attribute("colors"))  # sample_image inverts splat


def naive_zbuffer(points, K, H, W):
    depth = np.zeros((H, W))
    for x, y, z in points:
        if z <= 0:
            continue
        u, v = int(np.round(K[0, 0] * x / z + K[0, 2])), int(np.round(K[1, 1] * y / z + K[1, 2]))
        if 0 <= u < W and 0 <= v < H and (depth[v, u] == 0 or z < depth[v, u]):
            depth[v, u] = z
    return depth


def test_zbuffer_matches_open3d_and_naive():
    rng = np.random.default_rng(3)
    cam = CameraIntrinsics(fx=40.0, fy=42.0, cx=31.3, cy=22.7, width=64, height=48)
    points = rng.uniform([-2, -1.5, -0.5], [2, 1.5, 3.0], (30_000, 3)).astype(np.float32)
    o3d_depth = o3d.t.geometry.PointCloud(o3d.core.Tensor(points)).project_to_depth_image(
        64, 48, o3d.core.Tensor(cam.K.numpy()), depth_scale=1.0, depth_max=100.0).as_tensor().numpy()[..., 0]
    cloud = PointCloud(torch.from_numpy(points), torch.zeros(len(points), dtype=torch.long), 1)
    depth, hit = cloud.render_depth(cam)
    assert (o3d_depth > 0).sum() > 1000  # collisions and empty pixels both occur
    assert np.array_equal(depth[0, 0].numpy(), o3d_depth)
    small = PointCloud(torch.from_numpy(points[:3000]), torch.zeros(3000, dtype=torch.long), 1)
    assert np.allclose(small.render_depth(cam)[0][0, 0].numpy(), naive_zbuffer(points[:3000], cam.K.numpy(), 48, 64))


def test_zbuffer_nearest_wins_and_values_follow():
    cam = CameraIntrinsics(fx=10.0, fy=10.0, cx=1.0, cy=1.0, width=3, height=3)
    # three points on the centre pixel's ray at depths 2, 1, 3 and one at pixel (0, 0)
    points = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [0.0, 0.0, 3.0], [-0.1, -0.1, 1.0]])
    values = torch.tensor([[20.0], [10.0], [30.0], [5.0]])
    image, hit, depth = splat_zbuffer(points, values, torch.zeros(4, dtype=torch.long), 1, cam)
    assert image[0, 0, 1, 1] == 10.0 and depth[0, 0, 1, 1] == 1.0
    assert image[0, 0, 0, 0] == 5.0 and hit.sum() == 2


def test_reprojection_into_another_view():
    """A plane seen from camera A, moved into camera B's frame, z-buffers to B's analytic depth."""
    cam = CameraIntrinsics.from_fov(60.0, 48, 40)
    depth = torch.full((1, 1, 40, 48), 2.0)  # fronto-parallel plane z = 2 in camera A
    cloud = RGBDFrame(torch.zeros(1, 3, 40, 48), depth, cam).to_points()
    T_b_a = torch.eye(4)
    T_b_a[2, 3] = 0.5  # camera B is 0.5 m behind A: the plane is at z = 2.5
    depth_b, hit = cloud.transform(T_b_a).render_depth(cam)
    assert hit.float().mean() > 0.5
    assert torch.allclose(depth_b[hit], torch.tensor(2.5))


def test_sample_depth_bilinear_and_edges():
    v, u = torch.meshgrid(torch.arange(6.0), torch.arange(8.0), indexing="ij")
    plane = (1.0 + 0.001 * u + 0.002 * v)[None, None]  # a slanted plane: bilinear is exact
    step = plane.clone()
    step[..., 4:] += 0.5  # a 0.5 m depth edge between columns 3 and 4
    depth = torch.cat([plane, step])
    uv = torch.tensor([[2.25, 3.5], [2.25, 3.5], [3.5, 1.0], [-0.5, 1.0], [6.5, 4.99]])
    batch_idx = torch.tensor([0, 1, 1, 0, 0])
    value, valid = sample_depth(depth, uv, batch_idx)
    assert valid.tolist() == [True, True, False, False, True]
    expected = 1.0 + 0.001 * uv[:, 0] + 0.002 * uv[:, 1]
    assert torch.allclose(value[valid], expected[valid], atol=1e-6)


@pytest.mark.parametrize("threads", [1, 2, 5])
def test_fused_splat_matches_torch(rng, threads):
    from pcflow.geometry import _kernels
    from pcflow.geometry.splat import splat_pixels_torch

    cloud = random_frame(rng, batch=3, invalid=0.4).to_points()
    for values in (cloud.attribute("colors"), cloud.positions[:, 2:], torch.zeros(cloud.num_points, 5, dtype=torch.float64)):
        args = (values, cloud.batch_idx, cloud.pixel_idx, 3, *cloud.image_size, -2.0)
        fused, reference = _kernels.splat_pixels(*args, threads=threads), splat_pixels_torch(*args)
        assert all(torch.equal(a, b) for a, b in zip(fused, reference))


@pytest.mark.parametrize("threads", [2, 3])
def test_fused_splat_of_unsorted_colliding_points_is_sequential(rng, threads):
    """Points out of batch order, several per pixel: the threaded kernel gives the sequential last-wins answer."""
    from pcflow.geometry import _kernels

    B, H, W, P = 3, 4, 5, 200
    batch_idx = torch.from_numpy(rng.integers(0, B, P))
    pixel_idx = torch.from_numpy(rng.integers(0, H * W, P))
    values = torch.from_numpy(rng.normal(size=(P, 2)).astype(np.float32))
    image, mask = _kernels.splat_pixels(values, batch_idx, pixel_idx, B, H, W, 0.0, threads=threads)
    expected = torch.zeros(B, 2, H * W)
    hit = torch.zeros(B, H * W, dtype=torch.bool)
    for k in range(P):  # naive reference
        expected[batch_idx[k], :, pixel_idx[k]] = values[k]
        hit[batch_idx[k], pixel_idx[k]] = True
    assert torch.equal(image, expected.view(B, 2, H, W)) and torch.equal(mask, hit.view(B, 1, H, W))
    with pytest.raises(ValueError, match="1 batch_idx/pixel_idx pairs out of range"):
        _kernels.splat_pixels(values, torch.cat([batch_idx[:-1], torch.tensor([B])]), pixel_idx, B, H, W, 0.0,
                              threads=threads)


def test_kernel_buffers_are_recycled_but_never_shared():
    """Freed outputs are reused; outputs still alive are never handed out again."""
    from pcflow.geometry._kernels import BufferPool

    pool = BufferPool(max_bytes=64 << 20, min_bytes=1 << 16)
    first = torch.from_numpy(pool.empty((100_000, 3), np.float32))
    first.fill_(1.0)
    address = first.data_ptr()
    second = torch.from_numpy(pool.empty((100_000, 3), np.float32))
    assert second.data_ptr() != address
    second.fill_(2.0)
    assert bool((first == 1.0).all())
    del first
    third = pool.empty((99_000, 3), np.float32)  # same size class
    assert third.ctypes.data == address
    small = pool.empty((10,), np.int64)
    assert small.shape == (10,) and small.dtype == np.int64
    pool.clear()


def test_splat_is_differentiable_and_checks_indices(rng):
    cloud = random_frame(rng, batch=2).to_points()
    values = cloud.attribute("colors").clone().requires_grad_(True)
    image, mask = cloud.splat(values)
    (image * 2).sum().backward()
    assert torch.equal(values.grad, torch.full_like(values, 2.0))
    with pytest.raises(ValueError, match="out of range"):
        splat_pixels(values, cloud.batch_idx, cloud.pixel_idx + 10_000, 2, *cloud.image_size)


def test_bad_batch_indices_are_rejected():
    cam = CameraIntrinsics.from_fov(60.0, 4, 4)
    points = torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"batch_idx must lie in \[0, 1\)"):
        splat_zbuffer(points, points[:, 2:], torch.tensor([0, -1]), 1, cam)
    with pytest.raises(ValueError, match=r"batch_idx must lie in \[0, 1\)"):
        sample_depth(torch.ones(1, 1, 4, 4), torch.ones(2, 2), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="non-empty"):
        splat_zbuffer(points, points[:, 2:], torch.zeros(2, dtype=torch.long), 1, ())
    with pytest.raises(ValueError, match="height and width must be > 0"):
        splat_pixels(points, torch.zeros(2, dtype=torch.long), torch.zeros(2, dtype=torch.long), 1, 0, 4)


def test_fill_from_background_fills_uncovered_pixels_from_the_far_side():
    """A near square moved right over a far wall: the strip it uncovers takes the wall, not the square."""
    K = CameraIntrinsics(fx=20.0, fy=20.0, cx=7.5, cy=7.5, width=16, height=16)
    depth = torch.full((1, 1, 16, 16), 2.0)
    depth[..., 5:10, 5:10] = 1.0
    rgb = torch.zeros(1, 3, 16, 16)
    rgb[:, 0] = 1.0  # a red wall
    rgb[:, :, 5:10, 5:10] = torch.tensor([0.0, 0.0, 1.0])[:, None, None]  # a blue square
    cloud = RGBDFrame(rgb, depth, K).to_points()
    positions = cloud.positions.clone()
    square = cloud.positions[:, 2] < 1.5
    positions[square, 0] += 3 * 1.0 / 20.0  # 3 pixels right at depth 1
    image, hit, z = splat_zbuffer(positions, cloud.attributes["colors"], cloud.batch_idx, 1, K)
    uncovered = ~hit
    assert uncovered[0, 0, 5:10, 5:8].all() and uncovered.sum() == 15
    holes = depth > 0
    filled, filled_depth, filled_hit = fill_from_background(image, z, hit, holes, radius=3)
    assert filled_hit.all()
    assert torch.equal(filled_depth[uncovered[:, :1]], torch.full((15,), 2.0))
    assert torch.equal(filled[:, :, 5:10, 5:8], rgb[:, :, :5, :3])  # the wall's red everywhere
    assert torch.equal(filled[hit.expand_as(filled)], image[hit.expand_as(image)])  # hit pixels untouched
    # a window that does not reach past the square fills its side of the strip with the square (the reason
    # for the default radius), and leaves pixels with no hit pixel in reach open
    near, near_depth, reach = fill_from_background(image, z, hit, holes, radius=1)
    assert torch.equal(near_depth[0, 0, 6:9, 7], torch.ones(3)) and not reach[0, 0, 6:9, 6].any()
    # pixels outside ``holes`` are not filled
    _, _, kept = fill_from_background(image, z, hit, torch.zeros_like(holes))
    assert torch.equal(kept, hit)

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from conftest import random_frame, random_rigid

from pcflow import PointCloud


def test_padded_matches_naive(rng):
    lengths = [5, 0, 9, 1]
    clouds = [torch.from_numpy(rng.normal(size=(n, 3))).float() for n in lengths]
    feats = [torch.from_numpy(rng.normal(size=(n, 4))).float() for n in lengths]
    pc = PointCloud.from_list(clouds, features=feats)
    assert pc.num_points_per_cloud().tolist() == lengths
    assert pc.cloud_offsets().tolist() == [0, 5, 5, 14, 15]
    padded, mask = pc.padded()
    padded_f, _ = pc.padded("features", fill=-7.0)
    assert padded.shape == (4, 9, 3) and padded_f.shape == (4, 9, 4)
    for b, n in enumerate(lengths):  # naive reference
        assert torch.equal(padded[b, :n], clouds[b]) and torch.equal(padded_f[b, :n], feats[b])
        assert (padded_f[b, n:] == -7.0).all() and mask[b].tolist() == [True] * n + [False] * (9 - n)
    back = PointCloud.from_padded(padded, mask, features=padded_f)
    assert torch.equal(back.positions, pc.positions) and torch.equal(back.batch_idx, pc.batch_idx)
    assert torch.equal(back.attribute("features"), pc.attribute("features"))
    assert [c.shape[0] for c in back.split()] == lengths
    assert torch.equal(pc[2].positions, clouds[2]) and pc[-1].num_points == 1


def test_transform_matches_naive(rng):
    pc = random_frame(rng, batch=2).to_points()
    flow = torch.from_numpy(rng.normal(size=(pc.num_points, 3))).float()
    pc = pc.with_attributes(flow=flow)
    T = torch.stack([random_rigid(rng), random_rigid(rng)]).float()
    moved = pc.transform(T)
    for i in range(0, pc.num_points, 97):  # naive per-point reference
        Ti = T[pc.batch_idx[i]]
        assert torch.allclose(moved.positions[i], Ti[:3, :3] @ pc.positions[i] + Ti[:3, 3], atol=1e-5)
        assert torch.allclose(moved.attribute("flow")[i], Ti[:3, :3] @ flow[i], atol=1e-5)  # rotated, not translated
    assert torch.equal(moved.attribute("colors"), pc.attribute("colors")) and moved.pixel_idx is None
    # the inverse undoes it; a single (4, 4) applies to every cloud
    back = moved.transform(torch.linalg.inv(T))
    assert torch.allclose(back.positions, pc.positions, atol=1e-5)
    shared = pc.transform(T[0])
    assert torch.allclose(shared.positions, pc.positions @ T[0, :3, :3].T + T[0, :3, 3], atol=1e-6)


def test_offset_zero_flow_is_identity(rng):
    pc = random_frame(rng).to_points()
    pc = pc.with_attributes(flow=torch.zeros_like(pc.positions))
    moved = pc.offset("flow")
    assert torch.equal(moved.positions, pc.positions) and moved.pixel_idx is pc.pixel_idx
    step = torch.tensor([0.1, -0.2, 0.3]).expand_as(pc.positions)
    assert torch.allclose(pc.offset(step).positions - pc.positions, step)


def naive_voxels(positions, batch_idx, size):
    table = {}
    for p, b in zip(positions.tolist(), batch_idx.tolist()):
        key = (b, *(int(np.floor(c / size)) for c in p))
        table.setdefault(key, []).append(p)
    return table


def test_voxelize_matches_naive(rng):
    pc = random_frame(rng, batch=3, height=16, width=20).to_points()
    vox = pc.voxelize(0.25)
    ref = naive_voxels(pc.positions, pc.batch_idx, 0.25)
    assert vox.num_voxels == len(ref)
    keys = [tuple(c) for c in vox.coords.tolist()]
    assert set(keys) == set(ref)
    means = vox.mean(pc.positions.double())
    for v, key in enumerate(keys):
        assert vox.counts[v] == len(ref[key])
        assert np.allclose(means[v].numpy(), np.mean(ref[key], axis=0))
    # every point maps to the voxel that contains it
    assert torch.equal(vox.coords[vox.point_to_voxel, 0].long(), pc.batch_idx)
    assert torch.equal(vox.coords[vox.point_to_voxel, 1:].long(), torch.floor(pc.positions / 0.25).long())
    assert torch.equal(vox.gather(means), means[vox.point_to_voxel])


def test_open3d_and_trimesh_round_trip(rng):
    pc = random_frame(rng, batch=2).to_points()
    pc = pc.with_attributes(flow=torch.randn(pc.num_points, 3))
    legacy = pc.to_open3d(1)
    assert isinstance(legacy, o3d.geometry.PointCloud)
    assert np.allclose(np.asarray(legacy.points), pc.split()[1].numpy())
    tensor = pc.to_open3d(1, tensor=True)
    assert np.allclose(tensor.point["flow"].numpy(), pc.split("flow")[1].numpy())
    back = PointCloud.from_open3d([pc.to_open3d(0), tensor])
    assert torch.allclose(back.positions, pc.positions) and torch.allclose(back.attribute("colors"), pc.attribute("colors"))
    tm = pc.to_trimesh(0)
    assert isinstance(tm, trimesh.PointCloud) and np.allclose(tm.vertices, pc.split()[0].numpy())
    assert np.array_equal(tm.colors[:, :3], (pc.split("colors")[0].numpy() * 255).round().astype(np.uint8))


def test_bad_point_clouds():
    with pytest.raises(ValueError, match=r"positions must have shape \(P, 3\)"):
        PointCloud(torch.zeros(4, 2), torch.zeros(4, dtype=torch.long), 1)
    with pytest.raises(ValueError, match="non-decreasing"):
        PointCloud(torch.zeros(3, 3), torch.tensor([0, 1, 0]), 2)
    with pytest.raises(ValueError, match=r"batch_idx must lie in \[0, 1\)"):
        PointCloud(torch.zeros(3, 3), torch.tensor([0, 0, 1]), 1)
    with pytest.raises(ValueError, match="batch_idx must have dtype"):
        PointCloud(torch.zeros(3, 3), torch.zeros(3, dtype=torch.int32), 1)
    with pytest.raises(ValueError, match="attribute 'flow' must be a tensor with 3 rows"):
        PointCloud(torch.zeros(3, 3), torch.zeros(3, dtype=torch.long), 1, attributes={"flow": torch.zeros(2, 3)})
    empty = PointCloud(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), 2)
    assert empty.num_points_per_cloud().tolist() == [0, 0]
    with pytest.raises(ValueError, match="empty point cloud"):
        empty.voxelize(0.1)
    pc = PointCloud(torch.zeros(3, 3), torch.zeros(3, dtype=torch.long), 1)
    with pytest.raises(ValueError, match="voxel_size must be a positive"):
        pc.voxelize(0.0)
    with pytest.raises(ValueError, match="splat needs pixel_idx"):
        pc.splat("positions")
    with pytest.raises(ValueError, match="sample_image needs pixel_idx"):
        pc.sample_image(torch.zeros(1, 3, 2, 2))
    with pytest.raises(KeyError, match="no attribute 'flow'"):
        pc.attribute("flow")
    with pytest.raises(ValueError, match="last row"):
        pc.transform(torch.ones(4, 4))


def test_review_edge_cases():
    with pytest.raises(ValueError, match="positions must be finite"):
        PointCloud(torch.tensor([[0.0, float("nan"), 1.0]]), torch.zeros(1, dtype=torch.long), 1)
    far = PointCloud(torch.tensor([[0.0, 0.0, 0.0], [1e4, 1e4, 1e4]]), torch.zeros(2, dtype=torch.long), 1)
    with pytest.raises(ValueError, match="voxel grid too large"):  # int64 would overflow silently
        far.voxelize(1e-3)


def test_indexing_selects_clouds_like_a_naive_loop(rng):
    """``cloud[index]`` for ints, slices, index lists, tensors and masks equals the selected clouds, in order."""
    clouds = [torch.from_numpy(rng.normal(size=(n, 3))).float() for n in (3, 0, 5, 2)]
    colors = [torch.rand(len(c), 3) for c in clouds]
    T = torch.stack([random_rigid(rng).float() for _ in clouds])
    pc = PointCloud.from_list(clouds, colors=colors).replace(T_world_camera=T)
    for index in (2, -1, slice(1, None), [3, 0], torch.tensor([2, 1]), torch.tensor([True, False, True, False])):
        chosen = torch.arange(4)[index].reshape(-1).tolist()
        picked = pc[index]
        assert picked.batch_size == len(chosen)
        for j, b in enumerate(chosen):
            one = picked.split("positions")[j]
            assert torch.equal(one, clouds[b]) and torch.equal(picked.split("colors")[j], colors[b])
        assert torch.equal(picked.T_world_camera.reshape(-1, 4, 4), T[chosen])
    with pytest.raises(IndexError, match="selected once"):
        pc[[1, 1]]

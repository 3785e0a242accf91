"""Torch datasets over the zarr store and the paper format: pairing, shapes, DataLoader workers."""

import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from pcflow import CameraIntrinsics, RGBDFrame
from pcflow.data import TransitionBatch
from pcflow.data.datasets import TransitionDataset, WindowBatch, WindowDataset, carried_flows, open_source
from pcflow.data.paper import write_paper_episode
from pcflow.data.raycast import raycast_episode
from pcflow.data.store import EpisodeStore, EpisodeStoreError
from pcflow.geometry.camera import unproject_depth

STEPS = 3


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    episodes = {f"{i:06d}": raycast_episode(seed=i, num_steps=STEPS, image_size=32) for i in range(3)}
    store = EpisodeStore(root / "store", mode="a")
    for eid, ep in episodes.items():
        store.write_episode("train", eid, ep)
        write_paper_episode(root / "paper" / "train" / eid, ep, video="lossless")
    return root, episodes


@pytest.mark.parametrize("fmt", ["store", "paper"])
def test_transitions_pair_the_right_frames(data, fmt):
    root, episodes = data
    dataset = TransitionDataset(root / fmt, "train")
    assert len(dataset) == 3 * STEPS
    samples = [dataset[i] for i in range(len(dataset))]
    batch = dataset.collate(samples)
    assert isinstance(batch, TransitionBatch) and batch.batch_size == 3 * STEPS
    assert batch.frame.rgb.shape == (9, 3, 32, 32) and batch.frame.rgb.dtype == torch.float32
    assert batch.frame.depth.shape == (9, 1, 32, 32) and batch.flow.shape == (9, 3, 32, 32)
    assert batch.flow_valid.dtype == torch.bool and batch.actions.shape == (9, 3)
    for i, sample in enumerate(samples):
        ep, t = episodes[sample.episode_id], sample.start
        rgb = (batch.frame.rgb[i].permute(1, 2, 0) * 255).round().byte().numpy()
        next_rgb = (batch.next_frame.rgb[i].permute(1, 2, 0) * 255).round().byte().numpy()
        assert np.array_equal(rgb, ep.rgb[t]) and np.array_equal(next_rgb, ep.rgb[t + 1])
        assert np.array_equal(batch.actions[i].numpy(), ep.actions[t])
        depth, flow = batch.next_frame.depth[i, 0].numpy(), batch.flow[i].permute(1, 2, 0).numpy()
        if fmt == "store":
            assert np.array_equal(depth, ep.depth[t + 1]) and np.array_equal(flow, ep.flow[t])
        else:  # millimetres and float16
            assert np.abs(depth - ep.depth[t + 1]).max() <= 5e-4 + 1e-7
            assert np.allclose(flow, ep.flow[t], rtol=2 ** -10, atol=1e-6)
        assert np.allclose(batch.frame.T_world_camera[i].numpy(), ep.T_world_camera[t])



@pytest.mark.parametrize("fmt", ["store", "paper"])
def test_action_history_is_the_episodes_own_oldest_first(data, fmt):
    root, episodes = data
    dataset = TransitionDataset(root / fmt, "train", action_history=2)
    batch = dataset.collate([dataset[i] for i in range(len(dataset))])
    assert batch.actions.shape == (3 * STEPS, 3) and batch.past_actions.shape == (3 * STEPS, 2, 3)
    for i, (episode_id, t) in enumerate(dataset.index):
        actions = episodes[episode_id].actions
        expected = [actions[t - j] if t >= j else np.zeros(3) for j in (2, 1)]  # zeros before the start
        np.testing.assert_array_equal(batch.past_actions[i].numpy(), np.stack(expected).astype(np.float32))
    # a window's own steps move into the history: step s of a window is the transition at start + s
    windows = WindowDataset(root / fmt, "train", length=STEPS, stride=STEPS, action_history=2)
    whole = windows.collate([windows[i] for i in range(len(windows))])
    for step in range(STEPS):
        rows = [dataset.index.index((eid, start + step)) for eid, start in zip(whole.episode_ids, whole.starts)]
        assert torch.equal(whole.transition(step).past_actions, batch.past_actions[rows])
    assert TransitionDataset(root / fmt, "train")[0].past_actions is None
    with pytest.raises(ValueError, match="action_history must be an integer >= 0"):
        TransitionDataset(root / fmt, "train", action_history=-1)


@pytest.mark.parametrize("fmt", ["store", "paper"])
def test_previous_flow_is_the_last_steps_rigid_motion_on_this_frames_pixels(data, fmt):
    """Where a body's point of frame t was carried to, its previous flow is that body's own motion from t-1
    to t at that point (analytic, from the episode's body poses); zeros at an episode's start."""
    root, episodes = data
    dataset = TransitionDataset(root / fmt, "train", previous_flow=True)
    batch = dataset.collate([dataset[i] for i in range(len(dataset))])
    assert batch.previous_flow.shape == (3 * STEPS, 3, 32, 32)
    errors, steps = [], []
    for i, (episode_id, t) in enumerate(dataset.index):
        previous = batch.previous_flow[i].permute(1, 2, 0).numpy().astype(np.float64)
        if t == 0:
            assert not previous.any()
            continue
        ep = episodes[episode_id]
        T_wc = ep.T_world_camera[t]
        q = unproject_depth(torch.from_numpy(ep.depth[t]).double(), ep.intrinsics).numpy().reshape(32, 32, 3)
        q_world = q @ T_wc[:3, :3].T + T_wc[:3, 3]
        for body in range(1, len(ep.body_poses[0])):
            motion = ep.body_poses[t, body] @ np.linalg.inv(ep.body_poses[t - 1, body])
            p_world = (q_world - motion[:3, 3]) @ np.linalg.inv(motion[:3, :3]).T  # where it was at t-1
            expected = (q_world - p_world) @ T_wc[:3, :3]  # its step, in the camera frame
            pixels = (ep.segmentation[t] == body) & (np.linalg.norm(previous, axis=-1) > 0)
            errors.append(np.linalg.norm(previous[pixels] - expected[pixels], axis=-1))
            steps.append(np.linalg.norm(expected[pixels], axis=-1))
        # the table is still, but where a moved body's edge point lands half a pixel off its new outline
        table = ep.segmentation[t] == 0
        assert np.mean(np.linalg.norm(previous[table], axis=-1) > 1e-4) < 0.02
    errors, steps = np.concatenate(errors), np.concatenate(steps)
    # a pixel takes the flow of the point z-buffered onto it: a neighbour of its own point on a turning body
    # (at a few edges another body's), so far closer than no motion, the wrong sign or the wrong axis would be
    assert len(errors) > 50 and np.median(errors) < 0.1 * np.median(steps), (np.median(errors), np.median(steps))
    # a window's step s reads what the transition at start + s reads, whether or not it starts at frame 0
    windows = WindowDataset(root / fmt, "train", length=2, stride=1, previous_flow=True)
    whole = windows.collate([windows[i] for i in range(len(windows))])
    for step in range(2):
        rows = [dataset.index.index((eid, start + step)) for eid, start in zip(whole.episode_ids, whole.starts)]
        assert torch.equal(whole.transition(step).previous_flow, batch.previous_flow[rows])
    assert TransitionDataset(root / fmt, "train")[1].previous_flow is None


def test_previous_flow_refuses_a_moving_camera(data):
    root, episodes = data
    ep = episodes["000000"]
    moved = ep.T_world_camera[:2].copy()
    moved[1, 0, 3] += 0.01
    with pytest.raises(ValueError, match="camera moves between frames 0 and 1"):
        carried_flows(ep.depth[:2], ep.flow[:1], ep.flow_valid[:1], ep.intrinsics, moved)


def test_windows(data):
    root, episodes = data
    dataset = WindowDataset(root / "store", "train", length=2, stride=1)
    assert len(dataset) == 3 * (STEPS - 1)
    batch = dataset.collate([dataset[0], dataset[3]])
    assert isinstance(batch, WindowBatch)
    assert batch.rgb.shape == (2, 3, 3, 32, 32) and batch.flow.shape == (2, 2, 3, 32, 32)
    assert batch.actions.shape == (2, 2, 3) and batch.T_world_camera.shape == (2, 3, 4, 4)
    step1 = batch.transition(1)
    ep = episodes[batch.episode_ids[1]]
    assert np.array_equal(step1.actions[1].numpy(), ep.actions[batch.starts[1] + 1])
    assert len(WindowDataset(root / "store", "train", length=STEPS, stride=STEPS)) == 3
    assert len(WindowDataset(root / "store", "train", length=STEPS + 1)) == 0
    with pytest.raises(ValueError, match="step"):
        batch.transition(2)
    with pytest.raises(ValueError, match="length"):
        WindowDataset(root / "store", "train", length=0)
    # a slice of a batch is the batch of those windows (the trainer's micro-batches)
    three = dataset.collate([dataset[0], dataset[3], dataset[5]])
    tail, expected = three[1:], dataset.collate([dataset[3], dataset[5]])
    assert tail.batch_size == 2 and tail.episode_ids == expected.episode_ids and tail.starts == expected.starts
    for name in ("rgb", "depth", "flow", "flow_valid", "actions", "T_world_camera"):
        assert torch.equal(getattr(tail, name), getattr(expected, name)), name
    with pytest.raises(ValueError, match="slice"):
        three[0]


@pytest.mark.parametrize("fmt", ["store", "paper"])
def test_dataloader_with_two_workers(data, fmt):
    root, _ = data
    dataset = TransitionDataset(root / fmt, "train")
    loader = DataLoader(dataset, batch_size=4, shuffle=True, num_workers=2, collate_fn=dataset.collate,
                        generator=torch.Generator().manual_seed(0))
    batches = list(loader)
    assert sum(b.batch_size for b in batches) == len(dataset)
    assert all(isinstance(b, TransitionBatch) for b in batches)


@pytest.mark.parametrize("fmt", ["store", "paper"])
def test_a_cached_dataset_gives_the_same_items_without_its_files(data, fmt, tmp_path):
    root, _ = data
    shutil.copytree(root / fmt, tmp_path / fmt)
    cached = WindowDataset(tmp_path / fmt, "train", length=2, previous_flow=True, cache=True)
    first = [cached[i] for i in range(len(cached))]
    shutil.rmtree(tmp_path / fmt)  # (an open store would now read zeros, a paper-format folder fail)
    cached.index = cached.index[::-1]  # the cache follows the (episode, start), not the position
    expected = WindowDataset(root / fmt, "train", length=2, previous_flow=True)
    for i, (episode_id, start) in enumerate(cached.index):
        item, reference = cached[i], expected[expected.index.index((episode_id, start))]
        assert (item.episode_id, item.start) == (episode_id, start)
        assert item is first[len(first) - 1 - i]
        for name in ("rgb", "depth", "flow", "flow_valid", "actions", "previous_flow"):
            np.testing.assert_array_equal(getattr(item, name), getattr(reference, name), err_msg=name)
            assert getattr(item, name).base is None, f"the cached {name} keeps a larger array alive"


def test_moves_objects_matches_the_recorded_poses(data):
    root, episodes = data
    for length, threshold_m in ((1, 1e-3), (1, 0.011), (2, 0.011)):
        dataset = WindowDataset(root / "store", "train", length=length)
        expected = []
        for episode_id, start in dataset.index:
            origins = episodes[episode_id].body_poses[start:start + length + 1, 1:, :3, 3]  # the objects
            expected.append(any(np.linalg.norm(origins[k + 1] - origins[k], axis=-1).max() > threshold_m
                                for k in range(length)))
        moving = dataset.moves_objects(threshold_m)  # no effector: every body is an object, the table still
        assert moving.tolist() == expected and moving.any()
        if (length, threshold_m) == (1, 0.011):
            assert not moving.all()  # the objects' steps straddle 11 mm
    with pytest.raises(ValueError, match="no recorded body poses"):
        TransitionDataset(root / "paper", "train").moves_objects()


def test_open_source_errors(tmp_path):
    with pytest.raises(EpisodeStoreError, match="neither"):
        open_source(tmp_path)
    with pytest.raises(ValueError, match="split"):
        TransitionDataset(tmp_path, "dev")


def test_transition_batch_indexing_selects_samples():
    """``batch[index]`` keeps every field of the chosen samples together (micro-batches slice this way)."""
    frames = RGBDFrame(torch.rand(4, 3, 5, 6), torch.rand(4, 1, 5, 6) + 0.5,
                       CameraIntrinsics(fx=5.0, fy=5.0, cx=3.0, cy=2.5, width=6, height=5))
    batch = TransitionBatch(frames, torch.arange(8.0).view(4, 2), torch.rand(4, 3, 5, 6),
                            torch.rand(4, 1, 5, 6) > 0.5, frames[[1, 2, 3, 0]])
    for index, chosen in ((1, [1]), (slice(2, 4), [2, 3]), (torch.tensor([3, 0]), [3, 0])):
        part = batch[index]
        assert part.batch_size == len(chosen)
        assert torch.equal(part.actions, batch.actions[chosen]) and torch.equal(part.flow, batch.flow[chosen])
        assert torch.equal(part.flow_valid, batch.flow_valid[chosen])
        assert torch.equal(part.frame.rgb, batch.frame.rgb[chosen])
        assert torch.equal(part.next_frame.depth, batch.next_frame.depth[chosen])

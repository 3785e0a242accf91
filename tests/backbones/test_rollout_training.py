"""Stage 1 rolled out alone (`own_rollout`), trained on its own rollouts and scored over them, against a
step-by-step reference on a ray-cast store."""

import pytest
import torch
from conftest import raycast_store

from backbones import evaluate_backbone, evaluate_backbone_rollout, make_backbone, own_rollout, rollout_batches, train_backbone
from pcflow.data.datasets import TransitionDataset, WindowDataset, open_source
from pcflow.geometry.depth import carry_colors, carry_flow, geometric_next_depth
from pcflow.geometry.frames import RGBDFrame


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("rollout") / "store"
    return raycast_store(root, episodes=4, steps=4)


def geometry_backbone(seed: int = 0):
    """A stage 1 that reads no colours, for the ray-cast task's 3-D actions."""
    torch.manual_seed(seed)
    return make_backbone("unet2d", "tiny", action_dim=3, use_rgb=False, use_xyz=True, loss="balanced")


def windows(store, length: int, split: str = "train"):
    dataset = WindowDataset(open_source(store), split, length=length, stride=length)
    return dataset.collate([dataset[i] for i in range(len(dataset))])


def test_own_rollout_moves_depth_and_colours_by_the_predicted_flow_step_by_step(store):
    backbone = geometry_backbone()
    train_backbone(backbone, [windows(store, 1).transition(0)], steps=2, lr=1e-2)  # a flow that is not zero
    batch = windows(store, 4)
    steps, predictions = own_rollout(backbone, batch, 3)
    assert len(steps) == 4 and len(predictions) == 3
    frame = batch.frame(0)
    for t, step in enumerate(steps):
        assert torch.equal(step.frame.depth, frame.depth) and torch.equal(step.frame.rgb, frame.rgb)
        assert torch.equal(step.flow, batch.flow[:, t]) and torch.equal(step.actions, batch.actions[:, t])
        assert torch.equal(step.flow_valid, batch.flow_valid[:, t] & (frame.depth > 0))
        with torch.no_grad():  # the reference: one step at a time
            points = frame.to_points(with_colors=False)
            flow = backbone(frame, batch.actions[:, t], points).flow
            depth = geometric_next_depth(frame, points, flow)
            # the colours go with the points; the true next frame shows where none lands
            rgb = carry_colors(frame.to_points(), flow, batch.rgb[:, t + 1])
        if t < 3:
            assert torch.equal(predictions[t].flow, flow)
        frame = RGBDFrame(rgb, depth, frame.intrinsics, frame.T_world_camera)
        if t == 2:
            assert not torch.equal(depth, batch.depth[:, t + 1])  # the rolled-out depth is not the true one
            assert not torch.equal(rgb, batch.rgb[:, t + 1])  # nor its colours
    # a stage 1 that reads colours rolls out on the carried ones
    torch.manual_seed(0)
    colour = make_backbone("unet2d", "tiny", action_dim=3)
    steps, predictions = own_rollout(colour, batch, 1)
    carried = carry_colors(batch.frame(0).to_points(), predictions[0].flow, batch.rgb[:, 1])
    assert torch.equal(steps[1].frame.rgb, carried)
    with pytest.raises(ValueError, match="last_step"):
        own_rollout(backbone, batch, 4)


def test_own_rollout_carries_its_predicted_flow_as_the_next_steps_previous_flow(store):
    torch.manual_seed(0)
    backbone = make_backbone("unet2d", "tiny", action_dim=3, use_rgb=False, use_previous_flow=True)
    dataset = WindowDataset(open_source(store), "train", length=3, stride=3, previous_flow=True)
    batch = dataset.collate([dataset[i] for i in range(len(dataset))])
    train_backbone(backbone, [batch.transition(1)], steps=2, lr=1e-2)
    steps, predictions = own_rollout(backbone, batch, 2)
    assert torch.equal(steps[0].previous_flow, batch.previous_flow[:, 0])  # the true one at the start
    for t in (1, 2):
        points = steps[t - 1].frame.to_points(with_colors=False)
        assert torch.equal(steps[t].previous_flow, carry_flow(points, predictions[t - 1].flow))
    assert not torch.equal(steps[2].previous_flow, batch.previous_flow[:, 2])  # its own, not the true one


def test_training_on_windows_of_one_step_is_teacher_forcing(store):
    batch = windows(store, 1)
    backbone = geometry_backbone()
    (step,) = rollout_batches(backbone, [batch], torch.Generator().manual_seed(0))
    true = batch.transition(0)
    assert torch.equal(step.frame.depth, true.frame.depth) and torch.equal(step.flow, true.flow)
    assert torch.equal(step.flow_valid, true.flow_valid & (true.frame.depth > 0))
    # on its own rollouts: a step drawn per batch, trained with the weights of the moment
    long = windows(store, 4)
    losses = train_backbone(backbone, rollout_batches(backbone, [long] * 3, torch.Generator().manual_seed(0)), steps=3,
                            lr=1e-3)
    assert len(losses) == 3 and all(torch.isfinite(torch.tensor(losses)))


def test_the_rollout_score_starts_with_the_teacher_forced_one(store):
    backbone = geometry_backbone()
    train_backbone(backbone, [windows(store, 1).transition(0)], steps=2, lr=1e-2)
    test = windows(store, 4, "test")
    per_step = evaluate_backbone_rollout(backbone, [test])
    assert len(per_step) == 4
    first = evaluate_backbone(backbone, [test.transition(0)])
    assert per_step[0]["points_moving"] == first["points_moving"] > 0
    assert per_step[0]["moving_ratio"] == pytest.approx(first["moving_ratio"], rel=1e-5)
    dataset = TransitionDataset(open_source(store), "test")
    assert per_step[0]["points"] <= sum(int(dataset[i].flow_valid.sum()) for i in range(len(dataset)))

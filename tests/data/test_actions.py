"""Action normalisation (pcflow.data.actions): the bounds, the map, and that models apply it inside."""

import numpy as np
import pytest
import torch
from conftest import raycast_store

from backbones import make_backbone
from backbones.pushes import push_batches
from pcflow.data.actions import action_bounds, check_action_bounds, normalize_actions
from pcflow.data.datasets import open_source
from pcflow.data.raycast import ACTION_HIGH, ACTION_LOW


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("actions") / "store"
    return open_source(raycast_store(root, episodes=4, steps=5, image_size=16))


def test_bounds_map_to_minus_one_and_one():
    low, high = (-0.03, 0.0), (0.03, 2.0)
    actions = torch.tensor([[-0.03, 0.0], [0.03, 2.0], [0.0, 1.0], [0.06, 3.0]])
    expected = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [2.0, 2.0]])  # outside the bounds: not clipped
    torch.testing.assert_close(normalize_actions(actions, low, high), expected)
    assert normalize_actions(actions, None, None) is actions


def test_bound_checks_name_the_problem():
    with pytest.raises(ValueError, match="together"):
        check_action_bounds((0.0,), None, 1)
    with pytest.raises(ValueError, match="action_dim = 2"):
        check_action_bounds((0.0,), (1.0,), 2)
    with pytest.raises(ValueError, match="exceed"):
        check_action_bounds((0.0, 1.0), (1.0, 1.0), 2)
    with pytest.raises(ValueError, match="finite"):
        check_action_bounds((0.0, float("nan")), (1.0, 2.0), 2)


def test_bounds_come_from_the_recorded_task_bounds_or_the_training_actions(store):
    assert action_bounds(store, "train", "bounds") == (list(ACTION_LOW), list(ACTION_HIGH))
    train = np.concatenate([store.actions("train", e) for e in store.episode_ids("train")])
    low, high = action_bounds(store, "train", "data")
    np.testing.assert_allclose(low, train.min(0), rtol=1e-6)
    np.testing.assert_allclose(high, train.max(0), rtol=1e-6)
    assert action_bounds(store, "train", "none") == (None, None)
    with pytest.raises(ValueError, match="one of"):
        action_bounds(store, "train", "minmax")


def test_bounds_fall_back_to_the_data_without_recorded_bounds(store):
    class NoMetadata:  # e.g. the paper format: actions but no task bounds
        def __getattr__(self, name):
            return getattr(store, name)

        def metadata(self, split, episode_id):
            return {}

    assert action_bounds(NoMetadata(), "train", "bounds") == action_bounds(store, "train", "data")


def test_backbone_with_bounds_equals_the_raw_backbone_fed_normalised_actions():
    batch = push_batches(1, batch_size=2, image_size=16, seed=0)[0]
    low, high = (-0.5, -2.0), (1.5, 2.0)
    torch.manual_seed(0)
    bounded = make_backbone("unet2d", "tiny", action_low=low, action_high=high)
    raw = make_backbone("unet2d", "tiny")
    with torch.no_grad():  # non-zero FiLM weights, so the output depends on the action
        for p in bounded.parameters():
            p.add_(0.05 * torch.randn_like(p))
    raw.load_state_dict(bounded.state_dict())
    expected = raw(batch.frame, normalize_actions(batch.actions, low, high)).flow
    torch.testing.assert_close(bounded(batch.frame, batch.actions).flow, expected)
    assert not torch.allclose(raw(batch.frame, batch.actions).flow, expected)


def test_balanced_losses_average_moving_and_static_points_separately():
    batch = push_batches(1, batch_size=2, image_size=16, seed=0)[0]
    torch.manual_seed(0)
    mse = make_backbone("unet2d", "tiny")
    prediction = mse(batch.frame, batch.actions)
    points = prediction.points
    target = batch.flow.reshape(2, 3, -1)[points.batch_idx, :, points.pixel_idx]
    valid = batch.flow_valid.reshape(2, -1)[points.batch_idx, points.pixel_idx]
    error = ((prediction.flow - target) * 100)[valid]
    moving = target[valid].norm(dim=1) > 1e-3
    assert 0 < int(moving.sum()) < int(valid.sum()) // 4  # few points move: the case the losses are for
    squared, epe = error.square().mean(dim=1), error.norm(dim=1)
    torch.testing.assert_close(mse.loss(prediction, batch), squared.mean())
    for loss, per_point in (("balanced", squared), ("balanced_epe", epe)):
        balanced = make_backbone("unet2d", "tiny", loss=loss)
        balanced.load_state_dict(mse.state_dict())
        expected = per_point[moving].mean() + per_point[~moving].mean()
        torch.testing.assert_close(balanced.loss(balanced(batch.frame, batch.actions), batch), expected)


def test_balanced_epe_loss_has_finite_gradients_where_the_error_is_zero():
    batch = push_batches(1, batch_size=1, image_size=16, seed=0)[0]
    torch.manual_seed(0)
    backbone = make_backbone("unet2d", "tiny", loss="balanced_epe")
    prediction = backbone(batch.frame, batch.actions)
    # a prediction equal to the ground truth on every point: every norm's argument is 0
    exact = prediction.points.sample_image(batch.flow).detach().requires_grad_(True)
    prediction.points.attributes["flow"] = exact
    backbone.loss(prediction, batch).backward()
    assert torch.isfinite(exact.grad).all()


def test_an_action_axis_that_never_varies_is_centred_not_blown_up(store):
    class ConstantYaw:  # the third axis is always 0.05 in the data
        def __getattr__(self, name):
            return getattr(store, name)

        def actions(self, split, episode_id):
            actions = store.actions(split, episode_id).copy()
            actions[:, 2] = 0.05
            return actions

    low, high = action_bounds(ConstantYaw(), "train", "data")
    assert (low[2], high[2]) == pytest.approx((-0.95, 1.05))
    normalised = normalize_actions(torch.tensor([[0.0, 0.0, 0.15]]), low, high)
    assert float(normalised[0, 2]) == pytest.approx(0.1)  # 0.15 - 0.05, unscaled

"""pcflow eval: held-out episodes only, one context frame, and a tiny train -> eval run that writes every report file."""

import dataclasses
import json
import math

import pytest
import torch
from conftest import raycast_store

from pcflow.data.datasets import WindowDataset, open_source
from pcflow.jobs.evaluate import EvalConfig, copy_frame_baseline, evaluate, metrics_table, rollout_windows
from pcflow.training.checkpoints import load_checkpoint_model
from pcflow.training.trainer import TrainConfig, train


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A ray-cast store (6 episodes x 6 steps, 32x32) and a FlowDreamer (tiny) trained 2 steps on it."""
    root = tmp_path_factory.mktemp("eval")
    data = root / "store"
    raycast_store(data, episodes=6, steps=6)
    train(TrainConfig(data=data, out=root / "run", preset="flowdreamer", size="tiny", steps=2, batch_size=2,
                      progress=False, tensorboard=False))
    return data, root / "run"


def test_rollout_sees_only_the_context_frame(trained):
    data, run = trained
    model = load_checkpoint_model(run)
    dataset = WindowDataset(open_source(data), "test", length=3, stride=3)
    windows = dataset.collate([dataset[0], dataset[1]])
    reference = rollout_windows(model, windows, seed=5, num_inference_steps=2)
    # scramble every ground-truth frame after the first: the prediction must not change
    windows.rgb[:, 1:] = torch.rand_like(windows.rgb[:, 1:])
    windows.depth[:, 1:] = windows.depth[:, 1:].flip(-1)
    again = rollout_windows(model, windows, seed=5, num_inference_steps=2)
    for a, b in zip(reference, again):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    # ...while the context frame does matter
    windows.rgb[:, 0] = windows.rgb[:, 0].flip(-1)
    assert not torch.equal(rollout_windows(model, windows, seed=5, num_inference_steps=2).rgb, reference.rgb)


def test_a_model_with_an_action_history_trains_and_rolls_out_from_each_windows_own_past(trained, tmp_path):
    data, _ = trained
    train(TrainConfig(data=data, out=tmp_path / "run", preset="flowdreamer", size="tiny", steps=2, batch_size=2,
                      action_history=2, progress=False, tensorboard=False))
    model = load_checkpoint_model(tmp_path / "run")
    assert model.config.action_history == 2
    dataset = WindowDataset(open_source(data), "test", length=2, stride=2, action_history=2)
    windows = dataset.collate([dataset[i] for i in range(len(dataset))])
    assert windows.starts[1] == 2 and torch.equal(windows.past_actions[1], windows.actions[0])  # the previous window's
    reference = rollout_windows(model, windows, seed=5, num_inference_steps=1)
    windows.past_actions = torch.zeros_like(windows.past_actions)
    assert not torch.equal(rollout_windows(model, windows, seed=5, num_inference_steps=1).flows[1], reference.flows[1])
    metrics = evaluate(EvalConfig(ckpt=tmp_path / "run", data=data, out=tmp_path / "eval", window=2, batch_size=4,
                                  num_inference_steps=1))
    assert math.isfinite(metrics["psnr"])


def test_a_stage1_reading_the_previous_flow_trains_and_rolls_out_from_each_windows_own(trained, tmp_path):
    data, _ = trained
    with pytest.raises(ValueError, match="no stage 1|has none"):
        TrainConfig(data=data, out=tmp_path / "vanilla", preset="vanilla", stage1_previous_flow=True)
    train(TrainConfig(data=data, out=tmp_path / "run", preset="flowdreamer", size="tiny", steps=2, batch_size=2,
                      stage1_previous_flow=True, progress=False, tensorboard=False))
    model = load_checkpoint_model(tmp_path / "run")
    assert model.reads_previous_flow
    dataset = WindowDataset(open_source(data), "test", length=2, stride=2, previous_flow=True)
    windows = dataset.collate([dataset[i] for i in range(len(dataset))])
    reference = rollout_windows(model, windows, seed=5, num_inference_steps=1)
    windows.previous_flow = torch.zeros_like(windows.previous_flow)
    still = rollout_windows(model, windows, seed=5, num_inference_steps=1)
    moving = windows.starts.index(2)  # the previous window's last step moved the scene
    assert not torch.equal(still.flows[moving, 0], reference.flows[moving, 0])
    config = EvalConfig(ckpt=tmp_path / "run", data=data, out=tmp_path / "eval", window=2, batch_size=4,
                        num_inference_steps=1, gifs=0)
    metrics = evaluate(config)
    assert math.isfinite(metrics["psnr"])
    # --no-context-motion: every window starts as if the scene were still before its context frame
    blind = evaluate(dataclasses.replace(config, out=tmp_path / "eval_still", context_motion=False))
    assert blind["flow_epe_cm"] != metrics["flow_epe_cm"]


@pytest.fixture(scope="module")
def evaluated(trained, tmp_path_factory):
    """The trained model evaluated on 3-step windows: (data, report folder, metrics)."""
    data, run = trained
    out = tmp_path_factory.mktemp("report")
    metrics = evaluate(EvalConfig(ckpt=run, data=data, out=out, window=3, batch_size=4, num_inference_steps=2,
                                  scheduler="ddim", gifs=2))
    return data, out, metrics


def test_train_then_eval_writes_every_report_file(evaluated):
    data, out, metrics = evaluated
    source = open_source(data)
    # only held-out episodes, each cut into non-overlapping windows
    assert metrics["episodes"] == source.episode_ids("test")
    assert not set(metrics["episodes"]) & set(source.episode_ids("train"))
    assert metrics["windows"] == sum(source.num_steps("test", e) // 3 for e in source.episode_ids("test"))
    assert metrics["per_window"]["start"] == [0, 3] * len(source.episode_ids("test"))
    assert metrics["context_frames"] == 1 and len(metrics["psnr_per_step"]) == 3
    assert metrics["psnr"] > 0 and 0 < metrics["ssim"] <= 1 and metrics["flow_epe_cm"] > 0
    for name in ("metrics.json", "metrics.md", "rollout_00.gif", "rollout_01.gif", "rollout_00.png", "flow_legend.png"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "metrics.json").read_text())["psnr"] == pytest.approx(metrics["psnr"])
    assert "| flowdreamer |" in (out / "metrics.md").read_text()
    predicted = open_source(out / "rollouts")
    assert len(predicted.episode_ids("test")) == metrics["windows"]
    import imageio.v3 as iio

    gif = iio.imread(out / "rollout_00.gif", index=None)
    assert gif.shape[0] == 3 and gif.shape[2] == 4 * gif.shape[1]  # 3 steps; GT | pred | GT flow | pred flow


def test_metrics_on_what_moves_are_reported(evaluated):
    data, out, metrics = evaluated
    flow_keys = ("flow_epe_moving_cm", "flow_epe_static_cm", "zero_flow_epe_moving_cm", "flow_moving_ratio",
                 "flow_moving_fraction")
    keys = ("psnr_moving", "ssim_moving", "moving_region_fraction", *flow_keys,
            *(key.replace("_cm", "_first_step_cm") if key.endswith("_cm") else key + "_first_step" for key in flow_keys))
    for key in keys:
        assert math.isfinite(metrics[key]), key
    assert 0 < metrics["moving_region_fraction"] < 1 and 0 < metrics["flow_moving_fraction"] < 1
    assert metrics["flow_moving_ratio"] == pytest.approx(metrics["flow_epe_moving_cm"] / metrics["zero_flow_epe_moving_cm"])
    # the all-points EPE is the point-weighted mix of the moving and static ones (one pool of points)
    moving = metrics["flow_moving_fraction"]
    assert metrics["flow_epe_cm"] == pytest.approx(
        moving * metrics["flow_epe_moving_cm"] + (1 - moving) * metrics["flow_epe_static_cm"], rel=1e-6)
    for key in ("psnr_moving_per_step", "ssim_moving_per_step"):
        assert len(metrics[key]) == 3 and all(math.isfinite(v) for v in metrics[key]), key
    windows = metrics["windows"]
    for key in ("psnr_moving", "ssim_moving", "flow_epe_moving", "zero_flow_epe_moving"):
        values = metrics["per_window"][key]
        assert len(values) == windows and all(math.isfinite(v) for v in values), key
    # the reference is computed on the same windows, by the same code, as copy_frame_baseline
    copy = metrics["copy_frame"]
    assert copy == copy_frame_baseline(data, 3)
    assert json.loads((out / "metrics.json").read_text())["copy_frame"] == copy
    # copying is exact where nothing moves: its error is concentrated on the moving region
    for full, moving_region in zip(copy["psnr_per_step"], copy["psnr_moving_per_step"]):
        assert moving_region < full - 3.0
    text = (out / "metrics.md").read_text()
    assert "PSNR moving ↑" in text and "EPE moving (cm) ↓" in text and "EPE / zero flow (moving) ↓" in text
    assert "| Copy the context frame (reference) |" in text
    assert f"| t+1 | {metrics['psnr_per_step'][0]:.2f} | {copy['psnr_per_step'][0]:.2f} |" in text
    assert "| t+3 |" in text and "| t+5 |" not in text  # t+1, t+5, t+L of a 3-step window


def test_training_split_is_refused():
    with pytest.raises(ValueError, match="held-out"):
        EvalConfig(split="train")


def test_metrics_table_layout():
    text = metrics_table([("A", {"psnr": 20.0, "ssim": 0.8, "flow_epe_cm": None}), ("B", {"psnr": 21.5, "ssim": 0.9})],
                          {"A": {"psnr": 0.25}})
    assert text.splitlines()[0] == "| Method | PSNR ↑ | SSIM ↑ |"
    assert "| A | 20.00 ± 0.25 | 0.800 |" in text

"""pcflow eval: held-out episodes only, one context frame, and a tiny train -> eval run that writes every report file."""

import json

import pytest
import torch

from pcflow.data.collect import collect
from pcflow.data.datasets import WindowDataset, open_source
from pcflow.evaluate import EvalConfig, evaluate, markdown_table, rollout_windows
from pcflow.train import TrainConfig, load_checkpoint_model, train


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A ray-cast store (6 episodes x 6 steps, 32x32) and a FlowDreamer (tiny) trained 2 steps on it."""
    root = tmp_path_factory.mktemp("eval")
    data = root / "store"
    collect(data, "raycast-tabletop", 6, num_steps=6, seed=0, workers=1, image_size=32, split_fractions=(0.5, 0.25, 0.25))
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


def test_train_then_eval_writes_every_report_file(trained, tmp_path):
    data, run = trained
    out = tmp_path / "report"
    metrics = evaluate(EvalConfig(ckpt=run, data=data, out=out, window=3, batch_size=4, num_inference_steps=2,
                                  scheduler="ddim", gifs=2))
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


def test_training_split_is_refused():
    with pytest.raises(ValueError, match="held-out"):
        EvalConfig(split="train")


def test_markdown_table_layout():
    text = markdown_table([("A", {"psnr": 20.0, "ssim": 0.8, "flow_epe_cm": None}), ("B", {"psnr": 21.5, "ssim": 0.9})],
                          {"A": {"psnr": 0.25}})
    assert text.splitlines()[0] == "| Method | PSNR ↑ | SSIM ↑ |"
    assert "| A | 20.00 ± 0.25 | 0.800 |" in text

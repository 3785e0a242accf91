"""pcflow ablate: every variant trained and evaluated on one store, one table, resumable, a copy-frame reference."""

import json

import numpy as np
import pytest
import torch

from pcflow.ablate import AblationConfig, ablate
from pcflow.data.collect import collect
from pcflow.data.datasets import WindowDataset, open_source
from pcflow.evaluate import copy_frame_baseline


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("ablate") / "store"
    collect(root, "raycast-tabletop", 6, num_steps=4, seed=0, workers=1, image_size=32, progress=False,
            split_fractions=(0.5, 0.17, 0.33))
    return root


def test_copy_frame_baseline_is_the_repeated_context_frame(store):
    dataset = WindowDataset(open_source(store), "test", length=3, stride=3)
    baseline = copy_frame_baseline(store, 3)
    naive = []
    for i in range(len(dataset)):  # PSNR of frame 0 against each later frame, by hand
        rgb = dataset.collate([dataset[i]]).rgb[0].double()  # (L, 3, H, W) in [0, 1]
        assert float(rgb.max()) <= 1.0
        for t in range(1, rgb.shape[0]):
            mse = float(((rgb[0] - rgb[t]) ** 2).mean())
            naive.append(min(10 * np.log10(1.0 / mse), 100.0) if mse > 0 else 100.0)
    assert baseline["windows"] == len(dataset) > 0
    assert baseline["psnr"] == pytest.approx(np.mean(naive), abs=1e-3)


def test_ablation_tables_every_variant_and_resumes(store, tmp_path):
    torch.set_num_threads(1)
    config = AblationConfig(data=store, out=tmp_path / "ablation", variants=("flowdreamer", "vanilla"), seeds=(0,),
                            steps=2, window=3, num_inference_steps=1, eval_batch_size=4, size="tiny")
    results = ablate(config)
    summary = results["summary"]
    assert set(summary) == {"flowdreamer", "vanilla", "copy_context_frame"}
    assert summary["flowdreamer"]["seeds"] == [0] and "flow_epe_cm" in summary["flowdreamer"]
    assert "flow_epe_cm" not in summary["vanilla"]  # Vanilla predicts no flow
    assert summary["copy_context_frame"] == copy_frame_baseline(store, 3)
    table = (tmp_path / "ablation" / "results.md").read_text()
    for row in ("FlowDreamer (n=1)", "Vanilla (n=1)", "Copy the context frame", "reversed flow"):
        assert row in table
    assert (tmp_path / "ablation" / "flow_vs_image.png").stat().st_size > 1000
    weights = tmp_path / "ablation" / "runs" / "flowdreamer_s0" / "model" / "model.safetensors"
    stamp = weights.stat().st_mtime_ns
    again = ablate(config)  # finished runs are reused, not retrained
    assert weights.stat().st_mtime_ns == stamp
    assert json.dumps(again["summary"], sort_keys=True) == json.dumps(summary, sort_keys=True)

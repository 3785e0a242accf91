"""pcflow ablate: every variant trained and evaluated on one store, one table, resumable, a copy-frame reference."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import raycast_store

from pcflow.data.datasets import WindowDataset, open_source
from pcflow.jobs.ablate import AblationConfig, ablate
from pcflow.jobs.evaluate import copy_frame_baseline
from pcflow.metrics import moving_region

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("ablate") / "store"
    return raycast_store(root, episodes=6, steps=4, split_fractions=(0.5, 0.17, 0.33))


def test_copy_frame_baseline_is_the_repeated_context_frame(store):
    dataset = WindowDataset(open_source(store), "test", length=3, stride=3)
    baseline = copy_frame_baseline(store, 3)
    naive, naive_moving = [], []
    for i in range(len(dataset)):  # PSNR of frame 0 against each later frame, by hand
        windows = dataset.collate([dataset[i]])
        rgb = windows.rgb[0].double()  # (L, 3, H, W) in [0, 1]
        assert float(rgb.max()) <= 1.0
        for t in range(1, rgb.shape[0]):
            mse = float(((rgb[0] - rgb[t]) ** 2).mean())
            naive.append(min(10 * np.log10(1.0 / mse), 100.0) if mse > 0 else 100.0)
            # on the moving region of the ground-truth step t-1 -> t only
            valid = windows.flow_valid[:, t - 1] & (windows.depth[:, t - 1] > 0)
            region = moving_region(windows.rgb[:, t - 1], windows.rgb[:, t], windows.flow[:, t - 1], valid)[0, 0]
            mse = float(((rgb[0][:, region] - rgb[t][:, region]) ** 2).mean())
            naive_moving.append(10 * np.log10(1.0 / mse))
    assert baseline["windows"] == len(dataset) > 0
    assert baseline["psnr"] == pytest.approx(np.mean(naive), abs=1e-3)
    assert baseline["psnr_moving"] == pytest.approx(np.mean(naive_moving), abs=1e-3)
    assert baseline["psnr_moving"] < baseline["psnr"] - 3  # copying is exact on the static pixels
    assert len(baseline["psnr_moving_per_step"]) == 3 and len(baseline["ssim_moving_per_step"]) == 3


def test_ablation_tables_every_variant_and_resumes(store, tmp_path):
    torch.set_num_threads(1)
    config = AblationConfig(data=store, out=tmp_path / "ablation", variants=("flowdreamer", "vanilla"), seeds=(0,),
                            steps=2, window=3, num_inference_steps=1, eval_batch_size=4, size="tiny")
    results = ablate(config)
    summary = results["summary"]
    assert set(summary) == {"flowdreamer", "vanilla", "copy_context_frame"}
    assert summary["flowdreamer"]["seeds"] == [0] and "flow_epe_cm" in summary["flowdreamer"]
    assert "flow_epe_cm" not in summary["vanilla"]  # Vanilla predicts no flow
    for key in ("psnr_moving", "ssim_moving", "flow_epe_moving_cm", "zero_flow_epe_moving_cm", "flow_moving_ratio"):
        assert np.isfinite(summary["flowdreamer"][key]["mean"]), key
    assert "psnr_moving" in summary["vanilla"] and "flow_epe_moving_cm" not in summary["vanilla"]
    correlation = results["correlation"]
    assert correlation["windows_moving"] == correlation["windows"] > 0 and "psnr_moving" in correlation
    assert summary["copy_context_frame"] == copy_frame_baseline(store, 3)
    table = (tmp_path / "ablation" / "results.md").read_text()
    # the title names the data trained on, not the task options that would have collected a missing store
    assert table.startswith("# Ablation: raycast-tabletop, 32x32, 2 steps")
    for row in ("FlowDreamer (n=1)", "Vanilla (n=1)", "Copy the context frame", "reversed flow"):
        assert row in table
    header = next(line for line in table.splitlines() if line.startswith("| Method | PSNR"))
    assert "PSNR moving ↑" in header and "EPE moving (cm) ↓" in header and "EPE / zero flow (moving) ↓" in header
    # per body: the ray-cast tabletop has no effector, so every moving point is an object's
    assert "objects ↓" in header and "effector ↓" not in header
    assert summary["flowdreamer"]["flow_moving_ratio_objects"]["mean"] == pytest.approx(
        summary["flowdreamer"]["flow_moving_ratio"]["mean"])
    copy = summary["copy_context_frame"]
    copy_row = next(line for line in table.splitlines() if line.startswith("| Copy the context frame"))
    assert copy_row.startswith(f"| Copy the context frame (reference) | {copy['psnr']:.2f} | {copy['psnr_moving']:.2f} |")
    assert "r(moving-point EPE, moving-region PSNR)" in table
    assert (tmp_path / "ablation" / "flow_vs_image.png").stat().st_size > 1000
    weights = tmp_path / "ablation" / "runs" / "flowdreamer_s0" / "model" / "model.safetensors"
    stamp = weights.stat().st_mtime_ns
    again = ablate(config)  # finished runs are reused, not retrained
    assert weights.stat().st_mtime_ns == stamp
    assert json.dumps(again["summary"], sort_keys=True) == json.dumps(summary, sort_keys=True)
    # a finished run is not passed off as one trained with other options
    with pytest.raises(ValueError, match=r"flowdreamer_s0 was trained with other options.* \(stage1_rgb: True -> False"):
        ablate(dataclasses.replace(config, stage1_rgb=False))
    with pytest.raises(ValueError, match=r"lr: 0.001 -> 0.002"):
        ablate(dataclasses.replace(config, lr=2e-3, aggregate_only=True))
    # nor one whose model this version builds otherwise from the same options (a changed default)
    from pcflow.models.generator import GeneratorConfig

    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(GeneratorConfig.PRESETS["tiny"], "unet",
                      {**GeneratorConfig.PRESETS["tiny"]["unet"], "attention_head_dim": [2, 4]})
        with pytest.raises(ValueError, match=r"another version of pcflow built another model .*attention_head_dim"):
            ablate(dataclasses.replace(config, aggregate_only=True))
    with pytest.raises(ValueError, match="copy_static_mm"):
        dataclasses.replace(config, copy_static_mm=0.0)
    # asking for the static-copied rows later evaluates the finished runs again, without training them
    copied = ablate(dataclasses.replace(config, copy_static_mm=1.0))
    assert weights.stat().st_mtime_ns == stamp
    assert set(copied["summary"]) == set(summary) | {"flowdreamer_static_copied"}  # Vanilla has no flow
    assert json.dumps(copied["summary"]["flowdreamer"]) == json.dumps(summary["flowdreamer"])  # NaN != NaN
    run = json.loads((tmp_path / "ablation" / "runs" / "flowdreamer_s0" / "ablation_run.json").read_text())
    assert run["static_copied_mm"] == 1.0 and run["static_copied"]["psnr"] == \
        copied["summary"]["flowdreamer_static_copied"]["psnr"]["mean"]
    assert "| FlowDreamer, static copied (n=1) |" in (tmp_path / "ablation" / "results.md").read_text()
    # carried colours re-evaluate FlowDreamer (all its rows), not Vanilla, which has no stage 1
    vanilla_run = tmp_path / "ablation" / "runs" / "vanilla_s0" / "ablation_run.json"
    vanilla_before = vanilla_run.read_text()
    carried = ablate(dataclasses.replace(config, copy_static_mm=1.0, carry_stage1_colors=True))
    assert weights.stat().st_mtime_ns == stamp and vanilla_run.read_text() == vanilla_before
    run = json.loads((tmp_path / "ablation" / "runs" / "flowdreamer_s0" / "ablation_run.json").read_text())
    assert run["carried_colors"] and run["metrics"]["config"]["carry_stage1_colors"]
    assert run["static_copied"]["config"]["carry_stage1_colors"] and run["reversed"]["config"]["carry_stage1_colors"]
    assert carried["summary"]["flowdreamer"]["flow_epe_cm"] != summary["flowdreamer"]["flow_epe_cm"]
    assert carried["summary"]["flowdreamer"]["flow_moving_ratio"]["mean"] != \
        summary["flowdreamer"]["flow_moving_ratio"]["mean"]
    assert "stage 1 reading carried colours" in (tmp_path / "ablation" / "results.md").read_text().splitlines()[0]


def test_ablation_records_learning_curves_and_plots_them(store, tmp_path):
    torch.set_num_threads(1)
    config = AblationConfig(data=store, out=tmp_path / "ablation", variants=("gtflow",), seeds=(0,), steps=4,
                            window=3, num_inference_steps=1, eval_batch_size=4, size="tiny", curve_points=2,
                            curve_transitions=3, reversed_flow=False, stage1_rgb=False, stage1_xyz=True)
    ablate(config)
    # the title names a stage 1 that departs from the paper's
    assert "stage 1 without colours, stage 1 with the xyz map" in (config.out / "results.md").read_text().splitlines()[0]
    record = json.loads((config.out / "runs" / "gtflow_s0" / "ablation_run.json").read_text())
    assert [row["step"] for row in record["curve"]] == [2, 4]
    for row in record["curve"]:
        assert row["copy_frame_psnr"] > row["copy_frame_psnr_moving"]  # copying errs only where things move
        assert np.isfinite(row["psnr_moving"]) and np.isfinite(row["loss"])
    assert (config.out / "learning_curves.png").stat().st_size > 1000
    # the per-step plot of eval reports, matched by glob
    import importlib.util

    spec = importlib.util.spec_from_file_location("plot_rollout_steps", REPO / "scripts" / "plot_rollout_steps.py")
    plot = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(plot)
    reports = f"GT flow={config.out}/runs/gtflow_s*/eval/metrics.json"
    assert plot.main((reports,), out=tmp_path / "steps.png").stat().st_size > 1000
    with pytest.raises(SystemExit, match="no metrics.json"):
        plot.main((f"none={tmp_path}/missing_*/metrics.json",), out=tmp_path / "none.png")
    with pytest.raises(SystemExit, match="LABEL=GLOB"):
        plot.main(("no label",), out=tmp_path / "bad.png")


def test_gpu_ablation_script_runs_on_cpu_with_the_tiny_budget(tmp_path):
    import os
    import subprocess
    import sys

    env = {**os.environ, "BUDGET": "tiny", "PCFLOW": str(Path(sys.executable).with_name("pcflow")),
           "OMP_NUM_THREADS": "1"}
    result = subprocess.run(["bash", str(REPO / "scripts" / "gpu_ablation.sh"), str(tmp_path / "gpu")], env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((tmp_path / "gpu" / "results.json").read_text())["summary"]
    assert {"flowdreamer", "vanilla", "flowdreamer_static_copied", "copy_context_frame"} <= set(summary)
    table = (tmp_path / "gpu" / "results.md").read_text()
    assert "| FlowDreamer (n=1) |" in table and "| FlowDreamer, static copied (n=1) |" in table
    assert "stage 1 also trained on its 4-step rollouts, stage 1 reading carried colours" in table.splitlines()[0]

import json
import subprocess
import sys

import pytest

from pcflow.jobs.cli import SUBCOMMANDS
from pcflow.jobs.demo import run_demo


def test_demo_flow_is_physically_consistent(tmp_path):
    report = run_demo(out=tmp_path, seed=1, size=64, steps=2)
    for name in ("frames.png", "cloud_t0.ply", "report.json"):
        assert (tmp_path / name).stat().st_size > 0
    assert json.loads((tmp_path / "report.json").read_text())["steps"] == 2
    # moving the points by the GT flow lands them on the next depth, far better than not moving them
    assert report["median_depth_error_m"] < 0.0005
    assert report["median_depth_error_zero_flow_m"] > 10 * report["median_depth_error_m"]
    assert all(s["moving_points"] > 20 for s in report["per_step"])


@pytest.mark.parametrize("subcommand", [None, *SUBCOMMANDS])
def test_cli_help(subcommand):
    args = [sys.executable, "-m", "pcflow"] + ([subcommand] if subcommand else []) + ["--help"]
    result = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "usage: pcflow" in result.stdout


def test_import_pcflow_stays_light():
    code = ("import sys, pcflow; heavy = [m for m in ('open3d', 'diffusers', 'MinkowskiEngine', 'mujoco', 'viser',"
            " 'trimesh') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_world_model_demo_reports_moving_metrics_beside_the_baselines(tmp_path):
    import json

    from pcflow.jobs.demo import DemoConfig, run_world_model_demo

    with pytest.raises(ValueError, match="copy_static_mm"):
        DemoConfig(copy_static_mm=-1.0)
    # at 64x64, the demo's size, the shipped push64 is scored beside the models it trains
    report = run_world_model_demo(DemoConfig(out=tmp_path / "demo", size=64, episodes=5, episode_steps=4, train_steps=2,
                                             batch_size=2, warmup_steps=0, model_size="tiny", num_inference_steps=1))
    assert set(report["t+1"]["psnr_moving"]) == {"flowdreamer", "flowdreamer_static_copied", "vanilla", "push64",
                                                 "copy_frame"}
    assert report["shipped"]["name"] == "push64" and report["shipped"]["flow_moving_ratio"] > 0
    assert (tmp_path / "demo" / "eval_push64" / "rollout_00.gif").is_file()
    stage1 = report["stage1_first_step"]
    assert stage1["zero_flow_epe_moving_first_step_cm"] > 0 and stage1["flow_moving_ratio_first_step"] > 0
    # copying frame t is exact off the moving region, so it scores higher on the full frame
    assert report["t+1"]["psnr"]["copy_frame"] > report["t+1"]["psnr_moving"]["copy_frame"]
    readme = (tmp_path / "demo" / "README.md").read_text()
    assert "| Vanilla |" in readme and "ratio" in readme and "| FlowDreamer, static copied |" in readme
    assert "| push64 (shipped) |" in readme and "push64 (shipped): first step" in readme
    assert readme.count("trained 2 steps") == 1 and "flowdreamer and vanilla (tiny) trained" in readme
    assert json.loads((tmp_path / "demo" / "report.json").read_text())["windows"] >= 1
    assert (tmp_path / "demo" / "eval" / "rollout_00.gif").is_file()

import json
import subprocess
import sys

import pytest

from pcflow.cli import SUBCOMMANDS
from pcflow.demo import run_demo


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
    args = [sys.executable, "-m", "pcflow.cli"] + ([subcommand] if subcommand else []) + ["--help"]
    result = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "usage: pcflow" in result.stdout


def test_import_pcflow_stays_light():
    code = ("import sys, pcflow; heavy = [m for m in ('open3d', 'diffusers', 'MinkowskiEngine', 'mujoco', 'viser',"
            " 'trimesh') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr

"""The ``pcflow`` command line: one subcommand per job, ``pcflow SUBCOMMAND --help`` for each."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import tyro

__all__ = ["main"]

#: Optional parts: (import name, what it enables, how to install it).
OPTIONAL_PACKAGES = {
    "open3d": ("3D interop and the reference geometry", "pip install open3d"),
    "trimesh": ("mesh / point-cloud interop", "pip install trimesh"),
    "MinkowskiEngine": ("the minkunet34b sparse-conv backbone", "make setup (builds it; see docs/install.md)"),
    "diffusers": ("the diffusion stage", "pip install 'pcflow[diffusion]'"),
    "mujoco": ("simulated data collection", "pip install 'pcflow[sim]'"),
    "zarr": ("the episode store", "pip install 'pcflow[sim]'"),
    "viser": ("the 3D inspection app", "pip install 'pcflow[viz]'"),
}


def info() -> None:
    """Print versions, the compute device and which optional parts are installed."""
    import torch

    import pcflow

    rows = {"pcflow": pcflow.__version__, "python": sys.version.split()[0], "torch": torch.__version__,
            "cuda": torch.cuda.is_available()}
    for name, (purpose, install) in OPTIONAL_PACKAGES.items():
        try:
            module = importlib.import_module(name)
            rows[name] = getattr(module, "__version__", "installed")
        except ImportError:
            rows[name] = f"missing ({purpose}: {install})"
    width = max(map(len, rows))
    for key, value in rows.items():
        print(f"{key:<{width}}  {value}")


def demo(out: Path = Path("outputs/demo"), seed: int = 0, size: int = 128, steps: int = 6) -> None:
    """Run the end-to-end demo and write a report folder.

    Renders a moving tabletop (exact ray-cast RGB-D and segmentation), turns
    each frame into a point cloud, computes its ground-truth 3D scene flow from
    the bodies' poses, splats the flow back to image grids and checks it
    physically against the next frame's depth.

    Args:
        out: report folder.
        seed: scene layout and motions.
        size: image width and height in pixels.
        steps: number of transitions.
    """
    from pcflow.demo import run_demo

    report = run_demo(out=out, seed=seed, size=size, steps=steps)
    summary = {k: report[k] for k in ("median_depth_error_m", "median_depth_error_zero_flow_m")}
    print(json.dumps(summary, indent=2))
    print(f"report written to {Path(out).resolve()}: frames.png (RGB | depth | flow), cloud_t0.ply, report.json")


SUBCOMMANDS = {"info": info, "demo": demo}


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``pcflow`` console script."""
    tyro.extras.subcommand_cli_from_dict(SUBCOMMANDS, args=argv, prog="pcflow",
                                         description="pcflow: point-cloud RGB-D world models with 3D scene flow.")


if __name__ == "__main__":
    main()

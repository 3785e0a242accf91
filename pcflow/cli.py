"""The ``pcflow`` command line: one subcommand per job, ``pcflow SUBCOMMAND --help`` for each."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Literal

import tyro

__all__ = ["main"]

#: Optional parts: (import name, what it enables, how to install it).
OPTIONAL_PACKAGES = {
    "open3d": ("3D interop and the reference geometry", "pip install open3d"),
    "trimesh": ("mesh / point-cloud interop", "pip install trimesh"),
    "MinkowskiEngine": ("the minkunet34b sparse-conv backbone", "make setup (builds it; see docs/install.md)"),
    "diffusers": ("the diffusion stage", "pip install 'pcflow[diffusion]'"),
    "mujoco": ("simulated data collection", "pip install 'pcflow[sim]'"),
    "zarr": ("the episode store", "pip install 'pcflow[data]'"),
    "cv2": ("estimated scene flow, paper-format videos", "pip install 'pcflow[data]'"),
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
    from viz import save_flow_legend

    save_flow_legend(Path(out) / "flow_legend.png", report["flow_max_m"])
    summary = {k: report[k] for k in ("median_depth_error_m", "median_depth_error_zero_flow_m")}
    print(json.dumps(summary, indent=2))
    print(f"report written to {Path(out).resolve()}: frames.png (RGB | depth | flow), "
          "flow_legend.png, cloud_t0.ply, report.json")


def collect(
    task: str = "push",
    episodes: int = 10,
    out: Path = Path("data/push"),
    workers: int = 1,
    seed: int = 0,
    steps: int = 50,
    image_size: int = 128,
    policy: str = "mixed",
    split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
    start_method: Literal["spawn", "fork", "forkserver"] = "spawn",
) -> None:
    """Collect episodes into a zarr episode store (resumable: re-run the same command).

    Episode i uses a seed derived from (seed, i) and a split from its index, so
    the data do not depend on --workers or on interruptions.

    Args:
        task: a simulator task (pcflow.sim.TASKS, e.g. push) or raycast-tabletop (no MuJoCo).
        episodes: total episodes the store should hold.
        out: the store folder.
        workers: worker processes.
        seed: base seed.
        steps: transitions per episode.
        image_size: square image side in pixels.
        policy: the scripted policy of the simulator.
        split_fractions: train, val, test shares.
        start_method: how worker processes start.
    """
    from pcflow.data.collect import collect as run_collect

    report = run_collect(out, task, episodes, num_steps=steps, seed=seed, workers=workers, image_size=image_size,
                         policy=policy, split_fractions=split_fractions, start_method=start_method)
    print(f"{report.root}: {report.requested} episodes ({report.skipped} already there, {report.collected} "
          f"collected, {report.cleaned_partial} partial removed), {report.transitions_per_second:.1f} transitions/s")


def convert(
    src: tyro.conf.Positional[Path],
    dst: tyro.conf.Positional[Path],
    flow_frame: Literal["world", "camera"] = "world",
    video: Literal["h264", "lossless"] = "h264",
) -> None:
    """Convert between the zarr episode store and the paper's (IRASim) folder format; the direction follows SRC.

    Args:
        src: an episode store or a paper-format root (train/val/test/<episode>/).
        dst: the folder to write (the other format); finished episodes are skipped.
        flow_frame: frame of the paper-format flow (the official data is world-frame).
        video: rgb.mp4 encoding when writing the paper format (lossless is bit-exact).
    """
    from pcflow.data.collect import convert as run_convert

    count = run_convert(src, dst, flow_frame=flow_frame, video=video)
    print(f"converted {count} episodes: {src} -> {dst}")


def view(
    path: tyro.conf.Positional[Path],
    host: str = "127.0.0.1",
    port: int = 8080,
    fps: float = 4.0,
    max_arrows: int = 1500,
    screenshot: Path | None = None,
) -> None:
    """Open the viser 3D viewer on a data set: point clouds with their 3D scene flow.

    Serves on localhost unless --host says otherwise; a busy port moves on to
    the next free one. Open the printed URL in a browser.

    Args:
        path: a pcflow episode store or a paper-format folder.
        host: interface to bind (0.0.0.0 exposes it to the network).
        port: first port to try.
        fps: playback rate of the Play checkbox.
        max_arrows: flow segments drawn per overlay.
        screenshot: write a headless-Chromium screenshot of the viewer to this PNG and exit.
    """
    from viz.app import browse_data

    browser = browse_data(path, host=host, port=port, fps=fps, max_arrows=max_arrows)
    if screenshot is not None:
        from viz.browser import screenshot as take_screenshot

        try:
            take_screenshot(browser.url, screenshot)
        finally:
            browser.close()
        print(f"screenshot written to {screenshot}")
        return
    browser.serve_forever()


SUBCOMMANDS = {"info": info, "demo": demo, "collect": collect, "convert": convert, "view": view}


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``pcflow`` console script.

    Bad arguments and bad input files (``ValueError``, missing files) end with
    a one-line message and exit status 2 instead of a traceback.
    """
    try:
        tyro.extras.subcommand_cli_from_dict(SUBCOMMANDS, args=argv, prog="pcflow",
                                             description="pcflow: point-cloud RGB-D world models with 3D scene flow.")
    except (ValueError, FileNotFoundError, ImportError) as error:
        print(f"pcflow: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()

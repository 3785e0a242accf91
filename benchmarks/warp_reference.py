"""What stage 2 adds over warping: the eval's windows rendered by carrying frame t's colours along a flow.

A flow-conditioned renderer should beat moving the context frame's coloured
points by that same flow (a forward warp with a z-buffer, the pixels nothing
lands on keeping the previous frame's colour). This scores, on the windows
``pcflow eval`` rolls out (the test split, 15 steps from one context frame)
and with its metrics (PSNR on the moving region and on the full frame, per
step):

* copying the context frame;
* the world model's own rollout (stage 1 + diffusion), as ``pcflow eval`` runs it;
* the warp along the model's stage 1: each step stage 1 reads the warped frame
  and its depth and predicts the next flow;
* the warp along the ground-truth flow (what geometry alone gives when the flow is right).

Run from the repository root::

    python benchmarks/warp_reference.py --model outputs/ablation/runs/minknet_s0 --data data/ablation_drawer64
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file, this folder would come first and shadow the `backbones` package
    sys.path[0] = str(Path(__file__).resolve().parents[1])

import torch  # noqa: E402

from pcflow import RGBDFrame  # noqa: E402
from pcflow.data.datasets import WindowDataset, open_source  # noqa: E402
from pcflow.geometry.depth import carry_colors, geometric_next_depth  # noqa: E402
from pcflow.jobs.evaluate import _copy_frame_metrics, _image_metrics, _moving_regions, rollout_windows  # noqa: E402
from pcflow.models.world_model import _static_zeroed  # noqa: E402
from pcflow.progress import progress_bar  # noqa: E402
from pcflow.training.checkpoints import load_checkpoint_model  # noqa: E402

STEPS_SHOWN = (1, 5, 10, 15)


def warp_rollout(frame0: RGBDFrame, next_flow, steps: int, static_threshold_m: float | None = None,
                 depth_fill_iterations: int = 2, fill_radius: int = 3) -> torch.Tensor:
    """``(B, T, 3, H, W)``: frame 0's colours carried ``steps`` times along ``next_flow(t, frame, points)``.

    ``next_flow`` returns the ``(P, 3)`` flow of ``points`` (the current frame's cloud) for step ``t``;
    points moving less than ``static_threshold_m`` are held still. What a moving body uncovers takes the
    background's colour within ``fill_radius`` pixels (:func:`~pcflow.geometry.depth.carry_colors`).
    Depth follows the same points (:func:`~pcflow.geometry.depth.geometric_next_depth`), as in a world
    model's rollout.
    """
    frame, frames = frame0, []
    for t in range(steps):
        points = frame.to_points()
        flow = next_flow(t, frame, points)
        if static_threshold_m is not None:
            flow = _static_zeroed(flow, static_threshold_m)
        rgb = carry_colors(points, flow, frame.rgb, fill_radius)
        depth = geometric_next_depth(frame, points, flow, depth_fill_iterations)
        frame = RGBDFrame(rgb, depth, frame.intrinsics, frame.T_world_camera)
        frames.append(rgb)
    return torch.stack(frames, 1)


def _stage1_flows(backbone, actions: torch.Tensor, past_actions: torch.Tensor | None):
    """``next_flow`` for :func:`warp_rollout`: stage 1 on the current frame, for ``actions`` ``(B, T, A)``."""

    def next_flow(t, frame, points):
        # the k actions before step t, as a rollout's history holds them: the window's past ones, then its own
        history = None if past_actions is None else torch.cat([past_actions, actions[:, :t]], 1)[:, t:]
        return backbone(frame, actions[:, t], points, past_actions=history).flow

    return next_flow


def _given_flows(flows: torch.Tensor):
    """``next_flow`` for :func:`warp_rollout`: ``flows`` ``(B, T, 3, H, W)`` read at the current frame's pixels."""
    return lambda t, frame, points: points.sample_image(flows[:, t])


def _summary(values: dict[str, torch.Tensor]) -> dict[str, float | list[float]]:
    return {"psnr": values["psnr"].nanmean().item(), "psnr_moving": values["psnr_moving"].nanmean().item(),
            "psnr_moving_per_step": values["psnr_moving"].nanmean(0).tolist()}


def main(model: Path, data: Path = Path("data/ablation_drawer64"), split: str = "test", window: int = 15,
         batch_size: int = 8, seed: int = 0, num_inference_steps: int = 2, copy_static_mm: float = 10.0,
         fill_radius: int = 3, threads: int = 1) -> dict[str, dict]:
    """Score and print the four rows (see the module docstring); returns ``{row: summary}``.

    Args:
        model: a trained world model with a stage 1 (run folder or ``model/``).
        data: the episode store.
        split: the episodes whose windows are scored.
        window: steps per window (``pcflow eval --window``).
        batch_size: windows per call.
        seed: the diffusion rollout's seed (window batch ``i`` uses ``seed + i``, as ``pcflow eval``).
        num_inference_steps: DDIM steps of the diffusion rollout.
        copy_static_mm: the static threshold of every row but copying: the diffusion rollout copies frame
            t there (``--copy-static-mm``), the warps hold those points still.
        fill_radius: the warps' disocclusion fill (0: an uncovered pixel keeps its old colour).
        threads: torch CPU threads.
    """
    torch.set_num_threads(threads)
    world_model = load_checkpoint_model(Path(model)).eval()
    if world_model.backbone is None:
        raise SystemExit(f"{model} has no stage 1 (the vanilla world model predicts no flow)")
    threshold = copy_static_mm / 1e3
    dataset = WindowDataset(open_source(data), split, length=window, stride=window,
                            action_history=world_model.config.action_history)
    if len(dataset) == 0:
        raise SystemExit(f"no {split} episode of {data} has {window} steps")
    rows: dict[str, list[dict[str, torch.Tensor]]] = {name: [] for name in
                                                       ("copy the frame", "world model (stage 1 + diffusion)",
                                                        "warp along stage 1", "warp along GT flow")}
    for i, begin in enumerate(progress_bar(range(0, len(dataset), batch_size), desc="warp reference", unit="batch")):
        windows = dataset.collate([dataset[j] for j in range(begin, min(begin + batch_size, len(dataset)))])
        gt, regions = windows.rgb[:, 1:], _moving_regions(windows)
        frame0 = windows.frame(0)
        with torch.no_grad():
            diffusion = rollout_windows(world_model, windows, seed + i, num_inference_steps, "ddim",
                                        copy_static_threshold_m=threshold, carry_stage1_colors=True).rgb
            fill = world_model.config.depth_fill_iterations
            stage1_warp = warp_rollout(frame0, _stage1_flows(world_model.backbone, windows.actions, windows.past_actions),
                                       window, threshold, fill, fill_radius)
            gt_warp = warp_rollout(frame0, _given_flows(windows.flow * windows.flow_valid), window,
                                   depth_fill_iterations=fill, fill_radius=fill_radius)
        rows["copy the frame"].append(_copy_frame_metrics(windows, regions))
        for name, pred in (("world model (stage 1 + diffusion)", diffusion), ("warp along stage 1", stage1_warp),
                           ("warp along GT flow", gt_warp)):
            rows[name].append(_image_metrics(pred, gt, regions))
    results = {name: _summary({key: torch.cat([b[key] for b in batches]) for key in batches[0]})
               for name, batches in rows.items()}
    print(f"{len(dataset)} {split} windows of {window} steps from {data}; model {model}")
    print("| predictor | window PSNR | window PSNR, moving | " + " | ".join(f"t+{k}, moving" for k in STEPS_SHOWN) + " |")
    print("|---|---:|---:|" + "---:|" * len(STEPS_SHOWN))
    for name, r in results.items():
        per_step = " | ".join(f"{r['psnr_moving_per_step'][k - 1]:.2f}" for k in STEPS_SHOWN if k <= window)
        print(f"| {name} | {r['psnr']:.2f} | {r['psnr_moving']:.2f} | {per_step} |")
    return results


if __name__ == "__main__":
    import tyro

    tyro.cli(main)

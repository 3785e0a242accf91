"""Next depth ``D_{t+1}`` for autoregressive rollouts.

Default, geometric (:func:`geometric_next_depth`): move frame t's points by the
predicted flow and z-buffer them into the (static) camera. Forward splatting
leaves two kinds of holes, filled in this order:

1. **cracks and disocclusions** — pixels no moved point landed on, next to
   pixels that got one: filled by up to ``fill_iterations`` rounds of a 3x3
   *max* over valid neighbours. The max (the farthest neighbour) is used
   because a hole opened by a moving object shows what was behind it, i.e. the
   background, which is farther than the object; a min or mean would smear
   the object into its own wake.
2. **whatever is still empty** where frame t had depth keeps frame t's depth
   (nothing is known to have changed there); pixels invalid in both stay 0
   (invalid), never a made-up value.

Why geometric by default: it needs no training, is exact for rigid motion
wherever the surface was seen, keeps metric scale, and ties the depth to the
same flow that conditions the image, so the rollout stays self-consistent.
The paper instead runs a fine-tuned Depth Anything v2 on each decoded frame;
:class:`DepthAnythingEstimator` is that hook (weights from a local path only).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from pcflow.frames import RGBDFrame
from pcflow.points import PointCloud

__all__ = ["DepthAnythingEstimator", "fill_depth_holes", "geometric_next_depth"]


def fill_depth_holes(depth: torch.Tensor, previous: torch.Tensor, iterations: int = 2) -> torch.Tensor:
    """Fill the zeros of ``depth`` ``(B, 1, H, W)``: 3x3 max of valid neighbours, then ``previous``.

    See the module docstring for why. ``iterations`` rounds of the max fill
    close holes up to ``2 * iterations`` pixels wide.
    """
    for _ in range(iterations):
        holes = depth <= 0
        if not bool(holes.any()):
            break
        # invalid pixels are 0, so a max-pool picks the farthest valid neighbour
        depth = torch.where(holes, F.max_pool2d(depth, 3, stride=1, padding=1), depth)
    return torch.where(depth > 0, depth, previous)


def geometric_next_depth(frame: RGBDFrame, points: PointCloud, flow: torch.Tensor, fill_iterations: int = 2) -> torch.Tensor:
    """``D_{t+1}`` ``(B, 1, H, W)`` from frame t's cloud moved by per-point ``flow`` ``(P, 3)`` (metres).

    Args:
        frame: frame t (its depth fills what nothing landed on).
        points: frame t's cloud in its camera frame (``frame.to_points()``).
        flow: per-point flow, camera frame of t.
        fill_iterations: rounds of the max fill (0: none).
    """
    moved = points.offset(flow)
    # points pushed behind the camera cannot be seen; the z-buffer must not get them
    in_front = moved.positions[:, 2] > 1e-6
    if not bool(in_front.all()):
        moved = moved.replace(positions=moved.positions[in_front], batch_idx=moved.batch_idx[in_front],
                              pixel_idx=None if moved.pixel_idx is None else moved.pixel_idx[in_front],
                              attributes={k: v[in_front] for k, v in moved.attributes.items()})
    depth, _ = moved.render_depth(frame.intrinsics)
    return fill_depth_holes(depth.to(frame.depth), frame.depth, fill_iterations)


class DepthAnythingEstimator(nn.Module):
    """Metric depth from RGB with a Depth Anything (v2) model loaded from a local folder.

    ``estimator(rgb (B, 3, H, W) in [0, 1]) -> (B, 1, H, W)`` metres. The input
    is ImageNet-normalised and resized to a multiple of the ViT patch size
    (14); the output is resized back. Use a *metric* checkpoint (the paper's
    ViT-S, max 6 m): a relative-depth one returns inverse depth, not metres.

    Args:
        path: a local transformers folder (``config.json`` + weights); never downloaded.
        max_depth: clamp the output to ``[0, max_depth]`` metres.
    """

    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, path: str | Path, max_depth: float | None = None) -> None:
        super().__init__()
        from transformers import AutoModelForDepthEstimation

        path = Path(path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"no depth model at {str(path)!r}: expected a local transformers folder with "
                                    "config.json and weights (e.g. a download of a Depth Anything V2 metric model)")
        self.model = AutoModelForDepthEstimation.from_pretrained(path, local_files_only=True, use_safetensors=True)
        self.model.eval()
        self.max_depth = max_depth
        self.register_buffer("mean", torch.tensor(self.MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.STD).view(1, 3, 1, 1), persistent=False)

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        H, W = rgb.shape[-2:]
        patch = 14
        size = (max(patch, round(H / patch) * patch), max(patch, round(W / patch) * patch))
        x = F.interpolate((rgb - self.mean) / self.std, size=size, mode="bilinear", align_corners=False)
        depth = self.model(pixel_values=x).predicted_depth[:, None]
        depth = F.interpolate(depth, size=(H, W), mode="bilinear", align_corners=False).clamp_min(0)
        return depth if self.max_depth is None else depth.clamp_max(self.max_depth)

"""Metric depth from RGB with a pretrained model (Depth Anything v2) loaded from a local folder.

``pcflow convert --depth-model DIR`` gives RGB-only recordings a depth with it
(``pcflow.data.recording``). Weights are never downloaded.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from pcflow._optional import require

__all__ = ["DepthAnythingEstimator"]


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
        path = Path(path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"no depth model at {str(path)!r}: expected a local transformers folder with "
                                    "config.json and weights (e.g. a download of a Depth Anything V2 metric model)")
        transformers = require("transformers")
        self.model = transformers.AutoModelForDepthEstimation.from_pretrained(path, local_files_only=True,
                                                                              use_safetensors=True)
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

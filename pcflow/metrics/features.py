"""Learned metrics (LPIPS, FID, FVD, DINOv2, CLIP) from weights the user has on disk; never downloaded.

``FeatureMetrics`` loads them from local paths:

* LPIPS: a TorchScript module ``(x, y) -> (B,)`` or ``(B, 1, 1, 1)`` distances
  on images in ``[-1, 1]`` (e.g. a traced AlexNet-LPIPS).
* FID: a TorchScript feature extractor ``(B, 3, H, W) in [0, 1] -> (B, D)``
  (e.g. a traced Inception pool3); FID is the Fréchet distance of the features.
* FVD: a TorchScript video feature extractor ``(B, 3, T, H, W) in [0, 1] -> (B, D)``
  (e.g. a traced I3D); FVD is the Fréchet distance of the video features.
* DINOv2: a transformers ``AutoModel`` folder; L2 distance of the CLS features
  of prediction and ground truth (the paper's semantic similarity).
* CLIP: a transformers ``CLIPModel`` folder; cosine similarity of the image
  embeddings of prediction and ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from pcflow._optional import require
from pcflow.metrics.stats import frechet_distance

__all__ = ["FeatureMetricPaths", "FeatureMetrics"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def _resize(images: torch.Tensor, size: int) -> torch.Tensor:
    if images.shape[-2:] == (size, size):
        return images
    return F.interpolate(images, size=(size, size), mode="bilinear", align_corners=False, antialias=True)


def _normalise(images: torch.Tensor, mean, std) -> torch.Tensor:
    m = images.new_tensor(mean).view(1, 3, 1, 1)
    s = images.new_tensor(std).view(1, 3, 1, 1)
    return (images - m) / s


def _torchscript(path: Path) -> torch.jit.ScriptModule:
    if not Path(path).is_file():
        raise FileNotFoundError(f"no TorchScript file at {str(path)!r} (export one with torch.jit.trace(...).save)")
    return torch.jit.load(str(path), map_location="cpu").eval()


def _transformers_model(path: Path, kind: str):
    transformers = require("transformers")
    if not Path(path).is_dir():
        raise FileNotFoundError(f"no transformers model folder at {str(path)!r}; pcflow never downloads weights")
    cls = transformers.CLIPModel if kind == "clip" else transformers.AutoModel
    return cls.from_pretrained(str(path), local_files_only=True).eval()


@dataclass
class FeatureMetricPaths:
    """Local weights of the learned metrics; a metric whose path is None is skipped.

    Attributes:
        lpips: TorchScript LPIPS ``(x, y) -> distance``, images in [-1, 1].
        fid: TorchScript image features ``(B,3,H,W) -> (B,D)``.
        fvd: TorchScript video features ``(B,3,T,H,W) -> (B,D)``.
        dinov2: transformers DINOv2 folder.
        clip: transformers CLIP folder.
        resize_to: images are resized to this square side first (the paper: 256).
    """

    lpips: Path | None = None
    fid: Path | None = None
    fvd: Path | None = None
    dinov2: Path | None = None
    clip: Path | None = None
    resize_to: int = 256

    @property
    def any(self) -> bool:
        return any(p is not None for p in (self.lpips, self.fid, self.fvd, self.dinov2, self.clip))


class FeatureMetrics:
    """The learned metrics of ``FeatureMetricPaths``, accumulated over a whole evaluation.

    Call ``update`` with each batch of predicted and ground-truth videos
    ``(B, T, 3, H, W)`` in ``[0, 1]``, then ``compute`` for the means (LPIPS,
    DINOv2 L2, CLIP cosine) and the set-level distances (FID, FVD).
    """

    def __init__(self, paths: FeatureMetricPaths, device: torch.device | str = "cpu") -> None:
        self.paths, self.device = paths, torch.device(device)
        self.models = {}
        for name in ("lpips", "fid", "fvd"):
            if getattr(paths, name) is not None:
                self.models[name] = _torchscript(getattr(paths, name)).to(self.device)
        for name in ("dinov2", "clip"):
            if getattr(paths, name) is not None:
                self.models[name] = _transformers_model(getattr(paths, name), name).to(self.device)
        self.values: dict[str, list[torch.Tensor]] = {name: [] for name in ("lpips", "dinov2", "clip")}
        self.features: dict[str, list[torch.Tensor]] = {f"{n}_{s}": [] for n in ("fid", "fvd") for s in ("pred", "gt")}

    @torch.no_grad()
    def per_image(self, pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        """``{metric: (N,)}`` for images ``(N, 3, H, W)`` in [0, 1] (LPIPS, DINOv2 L2, CLIP cosine)."""
        out = {}
        size = self.paths.resize_to
        if "lpips" in self.models:
            x, y = _resize(pred, size) * 2 - 1, _resize(target, size) * 2 - 1
            out["lpips"] = self.models["lpips"](x, y).reshape(len(pred)).float()
        if "dinov2" in self.models:
            model = self.models["dinov2"]

            def cls(images):
                return model(pixel_values=_normalise(_resize(images, 224), _IMAGENET_MEAN, _IMAGENET_STD)
                             ).last_hidden_state[:, 0]
            out["dinov2"] = (cls(pred) - cls(target)).norm(dim=1).float()
        if "clip" in self.models:
            model = self.models["clip"]
            size_clip = model.config.vision_config.image_size

            def embed(images):
                features = model.get_image_features(
                    pixel_values=_normalise(_resize(images, size_clip), _CLIP_MEAN, _CLIP_STD))
                # transformers >= 5 returns the vision output with the projected embedding as pooler_output
                features = features if torch.is_tensor(features) else features.pooler_output
                return F.normalize(features, dim=-1)
            out["clip"] = (embed(pred) * embed(target)).sum(-1).float()
        return out

    @torch.no_grad()
    def update(self, pred: torch.Tensor, target: torch.Tensor) -> None:
        """Add videos ``(B, T, 3, H, W)`` in [0, 1]."""
        if pred.shape != target.shape or pred.ndim != 5:
            raise ValueError(f"videos must be (B, T, 3, H, W) of one shape, got {tuple(pred.shape)}, {tuple(target.shape)}")
        pred, target = pred.to(self.device).float(), target.to(self.device).float()
        images_p, images_t = pred.flatten(0, 1), target.flatten(0, 1)
        for name, values in self.per_image(images_p, images_t).items():
            self.values[name].append(values.cpu())
        size = self.paths.resize_to
        if "fid" in self.models:
            self.features["fid_pred"].append(self.models["fid"](_resize(images_p, size)).flatten(1).cpu())
            self.features["fid_gt"].append(self.models["fid"](_resize(images_t, size)).flatten(1).cpu())
        if "fvd" in self.models:
            B, T = pred.shape[:2]

            def video(v):
                return _resize(v.flatten(0, 1), size).unflatten(0, (B, T)).transpose(1, 2)
            self.features["fvd_pred"].append(self.models["fvd"](video(pred)).flatten(1).cpu())
            self.features["fvd_gt"].append(self.models["fvd"](video(target)).flatten(1).cpu())

    def compute(self) -> dict[str, float]:
        """The metrics accumulated so far (only those with weights)."""
        out = {name: float(torch.cat(v).mean()) for name, v in self.values.items() if v}
        for name in ("fid", "fvd"):
            if self.features[f"{name}_pred"]:
                out[name] = frechet_distance(torch.cat(self.features[f"{name}_pred"]),
                                             torch.cat(self.features[f"{name}_gt"]))
        return out

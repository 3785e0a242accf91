"""Video-prediction metrics in pure torch: PSNR, SSIM, flow end-point error, Fréchet distance, Pearson r.

Most of a tabletop scene is static, so the image and flow metrics also come restricted to what moves:
:func:`moving_region` with :func:`masked_psnr` / :func:`masked_ssim`, and :class:`FlowErrors` (moving-point
EPE beside the zero-flow EPE).

Learned metrics (LPIPS, FID, FVD, DINOv2, CLIP) need weights the user has on
disk; pcflow never downloads them. :class:`FeatureMetrics` loads them from
local paths:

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

Every image metric takes ``(B, 3, H, W)`` floats in ``[0, 1]`` and returns one
value per image ``(B,)`` unless stated otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from pcflow._optional import require

__all__ = ["psnr", "ssim", "masked_psnr", "masked_ssim", "flow_epe", "FlowErrors", "MOVING_THRESHOLD_M",
           "MOVING_COLOR_THRESHOLD", "moving_region", "frechet_distance", "pearson_r", "FeatureMetrics",
           "FeatureMetricPaths"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def _check_images(pred: torch.Tensor, target: torch.Tensor) -> None:
    if pred.shape != target.shape or pred.ndim != 4:
        raise ValueError(f"pred and target must be (B, C, H, W) of one shape, got {tuple(pred.shape)} "
                         f"and {tuple(target.shape)}")


#: Reported PSNRs are capped here, so that a perfectly predicted frame (inf dB)
#: does not turn a mean into inf.
PSNR_CAP_DB = 100.0


def psnr(pred: torch.Tensor, target: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB per image, ``(B,)``; identical images give ``inf``."""
    _check_images(pred, target)
    mse = (pred.double() - target.double()).square().flatten(1).mean(1)
    return (10.0 * torch.log10(data_range**2 / mse)).float()


def _gaussian_window(size: int, sigma: float, device, dtype) -> torch.Tensor:
    x = torch.arange(size, device=device, dtype=dtype) - (size - 1) / 2
    w = torch.exp(-x.square() / (2 * sigma**2))
    return w / w.sum()


def _ssim_map(pred: torch.Tensor, target: torch.Tensor, data_range: float, sigma: float, k1: float,
              k2: float) -> torch.Tensor:
    """The SSIM map of :func:`ssim`, float64 ``(B, C, H - size + 1, W - size + 1)`` ('valid': only where the
    whole ``size x size`` window fits, ``size = 2 * round(3.5 sigma) + 1``)."""
    _check_images(pred, target)
    size = 2 * int(3.5 * sigma + 0.5) + 1
    B, C, H, W = pred.shape
    if H < size or W < size:
        raise ValueError(f"SSIM needs images of at least {size}x{size} pixels, got {H}x{W}")
    x, y = pred.double(), target.double()
    w = _gaussian_window(size, sigma, x.device, x.dtype)
    # separable filter per channel (depthwise): rows then columns
    kh = w.view(1, 1, size, 1).expand(C, 1, size, 1)
    kw = w.view(1, 1, 1, size).expand(C, 1, 1, size)

    def blur(z: torch.Tensor) -> torch.Tensor:
        return F.conv2d(F.conv2d(z, kh, groups=C), kw, groups=C)

    mu_x, mu_y = blur(x), blur(y)
    sxx = blur(x * x) - mu_x.square()
    syy = blur(y * y) - mu_y.square()
    sxy = blur(x * y) - mu_x * mu_y
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    return ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x.square() + mu_y.square() + c1) * (sxx + syy + c2))


def ssim(pred: torch.Tensor, target: torch.Tensor, data_range: float = 1.0, sigma: float = 1.5,
         k1: float = 0.01, k2: float = 0.03) -> torch.Tensor:
    """Structural similarity per image, ``(B,)``, averaged over channels.

    Gaussian weights (``sigma`` 1.5, window ``2 * round(3.5 sigma) + 1`` = 11),
    population covariances, statistics only where the whole window fits (a
    'valid' convolution). This is Wang et al.'s SSIM as in piqa (the paper's
    implementation) and scikit-image's ``structural_similarity(...,
    gaussian_weights=True, sigma=1.5, use_sample_covariance=False)``.
    """
    return _ssim_map(pred, target, data_range, sigma, k1, k2).flatten(1).mean(1).float()


def flow_epe(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """3D end-point error ``mean |f_hat - f|_2`` (metres) per image over valid pixels, ``(B,)``.

    Args:
        pred, target: ``(B, 3, H, W)`` flow images.
        valid: ``(B, 1, H, W)`` bool; images without a valid pixel give NaN.
    """
    if pred.shape != target.shape or valid.shape != (pred.shape[0], 1, *pred.shape[2:]):
        raise ValueError(f"flow_epe needs pred/target (B,3,H,W) and valid (B,1,H,W), got {tuple(pred.shape)}, "
                         f"{tuple(target.shape)}, {tuple(valid.shape)}")
    error = (pred - target).norm(dim=1, keepdim=True) * valid
    count = valid.flatten(1).sum(1)
    return torch.where(count > 0, error.flatten(1).sum(1) / count.clamp(min=1), torch.nan)


#: A point "moves" when its ground-truth flow exceeds this (metres per step).
MOVING_THRESHOLD_M = 1e-3


class FlowErrors:
    """Flow end-point errors pooled over many points, split by what moves.

    On a tabletop only a fraction of a percent of the points move, so the
    all-points EPE mostly measures the static scene (where predicting zero is
    right); the *moving-point* EPE (``|f| > moving_threshold_m``) is the number
    that says whether a model learnt the dynamics, and it is only readable
    beside the zero-flow baseline on the same points (``moving_ratio``, 1 = no
    better than predicting no motion). Sums are pooled over points, so batches
    of any size add up to the same result as one large batch.

    Usage::

        errors = FlowErrors()
        errors.update(pred_flow, gt_flow, valid)      # (N, 3) points, or (B, 3, H, W) images + (B, 1, H, W)
        errors.summary()   # {"epe_m", "epe_moving_m", "epe_static_m", "zero_flow_epe_moving_m", "moving_ratio", ...}
    """

    KEYS = ("all", "moving", "static")

    def __init__(self, moving_threshold_m: float = MOVING_THRESHOLD_M) -> None:
        if not moving_threshold_m >= 0:
            raise ValueError(f"moving_threshold_m must be >= 0, got {moving_threshold_m!r}")
        self.moving_threshold_m = float(moving_threshold_m)
        self.error = dict.fromkeys(self.KEYS, 0.0)
        self.zero = dict.fromkeys(self.KEYS, 0.0)
        self.count = dict.fromkeys(self.KEYS, 0)

    @torch.no_grad()
    def update(self, pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> FlowErrors:
        """Add points: ``pred``/``target`` ``(N, 3)`` with ``valid`` ``(N,)``, or flow images
        ``(B, 3, H, W)`` with ``valid`` ``(B, 1, H, W)`` (None: every point/pixel). Returns ``self``."""
        if pred.shape != target.shape or pred.ndim not in (2, 4) or pred.shape[1] != 3:
            raise ValueError(f"pred and target must be (N, 3) points or (B, 3, H, W) images of one shape, "
                             f"got {tuple(pred.shape)} and {tuple(target.shape)}")
        if pred.ndim == 4:
            pred, target = pred.permute(0, 2, 3, 1).reshape(-1, 3), target.permute(0, 2, 3, 1).reshape(-1, 3)
            valid = None if valid is None else valid.reshape(-1)
        if valid is not None and valid.shape != pred.shape[:1]:
            raise ValueError(f"valid must have one entry per point ({pred.shape[0]}), got {tuple(valid.shape)}")
        target = target.to(pred)
        error, magnitude = (pred - target).norm(dim=1).double(), target.norm(dim=1).double()
        keep = torch.isfinite(error) & torch.isfinite(magnitude)
        if valid is not None:
            keep &= valid.to(torch.bool)
        moving = magnitude > self.moving_threshold_m
        for key, mask in (("all", keep), ("moving", keep & moving), ("static", keep & ~moving)):
            self.error[key] += float(error[mask].sum())
            self.zero[key] += float(magnitude[mask].sum())
            self.count[key] += int(mask.sum())
        return self

    def summary(self) -> dict[str, float]:
        """Mean EPEs (metres) on all, moving and static points, the zero-flow EPE on each, their ratios
        and the point counts; NaN where no point of a kind was seen."""
        out: dict[str, float] = {}
        for key in self.KEYS:
            n = self.count[key]
            suffix = "" if key == "all" else f"_{key}"
            out[f"epe{suffix}_m"] = self.error[key] / n if n else math.nan
            out[f"zero_flow_epe{suffix}_m"] = self.zero[key] / n if n else math.nan
            out[f"points{suffix}"] = n
        zero_moving = out["zero_flow_epe_moving_m"]
        out["moving_ratio"] = out["epe_moving_m"] / zero_moving if zero_moving > 0 else math.nan
        return out


#: Frames t and t+1 "differ" at a pixel when one of its channels changes by more than this (images in
#: ``[0, 1]``): about 10 of 255 levels, above 8-bit quantisation and the few levels of render / sensor
#: noise, below the contrast of an object against the table.
MOVING_COLOR_THRESHOLD = 0.04


def moving_region(rgb_prev: torch.Tensor, rgb_next: torch.Tensor, flow: torch.Tensor | None = None,
                  flow_valid: torch.Tensor | None = None, color_threshold: float = MOVING_COLOR_THRESHOLD,
                  moving_threshold_m: float = MOVING_THRESHOLD_M, dilation: int = 2) -> torch.Tensor:
    """The pixels of frame t+1 where something moved during the step t -> t+1, ``(B, 1, H, W)`` bool.

    A pixel belongs to the region where

    * the ground-truth frames differ, ``max_c |rgb_next - rgb_prev| > color_threshold``: the object's new
      location and the background it uncovers, wherever they contrast with what was there before;
    * or frame t's ground-truth flow exceeds ``moving_threshold_m`` (where ``flow_valid``): the object's
      old location, also where it has the colour of what replaces it;

    grown by ``dilation`` pixels (a ``2 * dilation + 1`` square max-pool), so that the region holds the
    edges a slightly misplaced prediction gets wrong. No segmentation is needed (real robot data has none).
    Pixels of t and t+1 are compared in place, as from a fixed camera; a moving camera changes most of
    the frame, which then counts as moving.

    Args:
        rgb_prev, rgb_next: ``(B, C, H, W)`` ground-truth frames t and t+1 in ``[0, 1]``.
        flow: ``(B, 3, H, W)`` ground-truth scene flow of frame t (metres), or None (colours only).
        flow_valid: ``(B, 1, H, W)`` bool, where ``flow`` is defined (None: everywhere).
        color_threshold: per-channel change that counts as a difference.
        moving_threshold_m: flow magnitude that counts as motion (:data:`MOVING_THRESHOLD_M`, as
            :class:`FlowErrors`).
        dilation: pixels the region is grown by (0: not grown).
    """
    _check_images(rgb_prev, rgb_next)
    B, _, H, W = rgb_prev.shape
    if flow is not None and flow.shape != (B, 3, H, W):
        raise ValueError(f"flow must be (B, 3, H, W) = {(B, 3, H, W)}, got {tuple(flow.shape)}")
    if flow_valid is not None and flow is None:
        raise ValueError("flow_valid was given without flow")
    if flow_valid is not None and flow_valid.shape != (B, 1, H, W):
        raise ValueError(f"flow_valid must be (B, 1, H, W) = {(B, 1, H, W)}, got {tuple(flow_valid.shape)}")
    if not color_threshold >= 0 or not moving_threshold_m >= 0:
        raise ValueError(f"color_threshold and moving_threshold_m must be >= 0, got {color_threshold!r} and "
                         f"{moving_threshold_m!r}")
    if isinstance(dilation, bool) or not isinstance(dilation, int) or dilation < 0:
        raise ValueError(f"dilation must be an integer >= 0, got {dilation!r}")
    region = (rgb_next - rgb_prev).abs().amax(1, keepdim=True) > color_threshold
    if flow is not None:
        moved = flow.norm(dim=1, keepdim=True) > moving_threshold_m
        if flow_valid is not None:
            moved &= flow_valid.to(torch.bool)
        region |= moved
    if dilation:
        region = F.max_pool2d(region.float(), 2 * dilation + 1, stride=1, padding=dilation) > 0
    return region


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``(B, C, h, w)`` values over the pixels of a ``(B, 1, h, w)`` bool mask and the channels,
    float64 ``(B,)``; NaN where the mask is empty."""
    weights = mask.to(values.dtype)
    count = weights.flatten(1).sum(1) * values.shape[1]
    total = (values * weights).flatten(1).sum(1)
    return torch.where(count > 0, total / count.clamp(min=1), torch.nan)


def _check_mask(mask: torch.Tensor, images: torch.Tensor) -> None:
    B, _, H, W = images.shape
    if mask.shape != (B, 1, H, W) or mask.dtype != torch.bool:
        raise ValueError(f"mask must be a (B, 1, H, W) = {(B, 1, H, W)} bool tensor, got {tuple(mask.shape)} "
                         f"{mask.dtype}")


def masked_psnr(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, data_range: float = 1.0
                ) -> torch.Tensor:
    """PSNR (dB) over the pixels of ``mask`` only, ``(B,)``: the MSE is averaged over the masked pixels
    and the channels. ``pred``, ``target`` ``(B, C, H, W)``, ``mask`` ``(B, 1, H, W)`` bool; an image
    with an empty mask gives NaN, an exact one ``inf`` (as :func:`psnr`)."""
    _check_images(pred, target)
    _check_mask(mask, pred)
    mse = _masked_mean((pred.double() - target.double()).square(), mask)
    return (10.0 * torch.log10(data_range**2 / mse)).float()


def masked_ssim(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, data_range: float = 1.0,
                sigma: float = 1.5, k1: float = 0.01, k2: float = 0.03) -> torch.Tensor:
    """Mean of :func:`ssim`'s map over the pixels of ``mask``, ``(B,)``, averaged over channels.

    The map is 'valid' (``size - 1`` pixels smaller than the image), so the ``(B, 1, H, W)`` bool mask is
    centre-cropped by ``(size - 1) / 2`` on each side to match it: each map value is the SSIM of the
    window centred on that pixel. NaN where the cropped mask is empty.
    """
    _check_images(pred, target)
    _check_mask(mask, pred)
    similarity = _ssim_map(pred, target, data_range, sigma, k1, k2)
    border = (pred.shape[-1] - similarity.shape[-1]) // 2
    cropped = mask[..., border : pred.shape[-2] - border, border : pred.shape[-1] - border]
    return _masked_mean(similarity, cropped).float()


def frechet_distance(features_a: torch.Tensor, features_b: torch.Tensor) -> float:
    """Fréchet distance of two Gaussians fitted to ``(N, D)`` and ``(M, D)`` features (FID / FVD).

    ``|mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a S_b)^{1/2})``; the trace of the
    matrix square root is the sum of the square roots of the eigenvalues of
    ``S_a S_b`` (real and non-negative up to round-off for covariance matrices).
    """
    if features_a.ndim != 2 or features_b.ndim != 2 or features_a.shape[1] != features_b.shape[1]:
        raise ValueError(f"features must be (N, D) and (M, D), got {tuple(features_a.shape)}, {tuple(features_b.shape)}")
    if len(features_a) < 2 or len(features_b) < 2:
        raise ValueError("the Fréchet distance needs at least 2 samples per set")
    a, b = features_a.double(), features_b.double()
    mu_a, mu_b = a.mean(0), b.mean(0)
    cov_a, cov_b = torch.cov(a.T).reshape(a.shape[1], a.shape[1]), torch.cov(b.T).reshape(b.shape[1], b.shape[1])
    eigenvalues = torch.linalg.eigvals(cov_a @ cov_b)
    sqrt_trace = eigenvalues.real.clamp(min=0).sqrt().sum()
    return float((mu_a - mu_b).square().sum() + torch.trace(cov_a) + torch.trace(cov_b) - 2 * sqrt_trace)


def pearson_r(x: torch.Tensor, y: torch.Tensor) -> float:
    """Pearson correlation of two ``(N,)`` samples, ignoring pairs with a non-finite value."""
    x, y = torch.as_tensor(x, dtype=torch.float64).flatten(), torch.as_tensor(y, dtype=torch.float64).flatten()
    keep = torch.isfinite(x) & torch.isfinite(y)
    x, y = x[keep], y[keep]
    if len(x) < 3:
        return math.nan
    x, y = x - x.mean(), y - y.mean()
    denominator = (x.square().sum() * y.square().sum()).sqrt()
    return float((x * y).sum() / denominator) if denominator > 0 else math.nan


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
    """The learned metrics of :class:`FeatureMetricPaths`, accumulated over a whole evaluation.

    Call :meth:`update` with each batch of predicted and ground-truth videos
    ``(B, T, 3, H, W)`` in ``[0, 1]``, then :meth:`compute` for the means (LPIPS,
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

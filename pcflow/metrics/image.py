"""Image metrics in pure torch: PSNR, SSIM, and both restricted to the region that moves.

Most of a tabletop scene is static, so the image metrics also come restricted
to what moves: ``moving_region`` with ``masked_psnr`` /
``masked_ssim``. Every image metric takes ``(B, 3, H, W)`` floats in
``[0, 1]`` and returns one value per image ``(B,)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pcflow.metrics.flow import MOVING_THRESHOLD_M

__all__ = ["MOVING_COLOR_THRESHOLD", "PSNR_CAP_DB", "masked_psnr", "masked_ssim", "moving_region", "psnr", "ssim"]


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
    """The SSIM map of ``ssim``, float64 ``(B, C, H - size + 1, W - size + 1)`` ('valid': only where the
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
        moving_threshold_m: flow magnitude that counts as motion (``MOVING_THRESHOLD_M``, as
            ``FlowErrors``).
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
    with an empty mask gives NaN, an exact one ``inf`` (as ``psnr``)."""
    _check_images(pred, target)
    _check_mask(mask, pred)
    mse = _masked_mean((pred.double() - target.double()).square(), mask)
    return (10.0 * torch.log10(data_range**2 / mse)).float()


def masked_ssim(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, data_range: float = 1.0,
                sigma: float = 1.5, k1: float = 0.01, k2: float = 0.03) -> torch.Tensor:
    """Mean of ``ssim``'s map over the pixels of ``mask``, ``(B,)``, averaged over channels.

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

"""Image <-> latent codecs for the diffusion stage.

Two codecs share one interface (``encode(rgb) -> z``, ``decode(z) -> rgb``,
``channels``, ``factor``):

* ``PixelLatent`` — space-to-depth (pixel-unshuffle) of the image in
  ``[-1, 1]``: lossless, no parameters, no training; an ``f x f`` block of RGB
  pixels becomes ``3 f^2`` channels at ``H/f x W/f``, so the denoiser runs at
  latent resolution exactly as with a VAE. The built-in CPU default.
* ``VAELatent`` — a frozen diffusers ``AutoencoderKL`` (Stable Diffusion's,
  or a small one), ``z = scaling_factor * E(2 I - 1)``. The posterior *mean* is
  used (not a sample) so that encoding is deterministic and a seed fixes a
  prediction completely.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pcflow._checks import check_int

__all__ = ["PixelLatent", "VAELatent"]


class PixelLatent(nn.Module):
    """Pixel-unshuffle codec: ``(B, 3, H, W)`` in ``[0, 1]`` <-> ``(B, 3 f^2, H/f, W/f)`` in ``[-1, 1]``."""

    def __init__(self, factor: int = 4) -> None:
        super().__init__()
        self.factor = check_int("pixel latent factor", factor)

    @property
    def channels(self) -> int:
        return 3 * self.factor**2

    def encode(self, rgb: torch.Tensor) -> torch.Tensor:
        H, W = rgb.shape[-2:]
        if H % self.factor or W % self.factor:
            raise ValueError(f"image size {H}x{W} must be divisible by the latent factor {self.factor}")
        return F.pixel_unshuffle(rgb * 2 - 1, self.factor)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return ((F.pixel_shuffle(z, self.factor) + 1) / 2).clamp(0, 1)


class VAELatent(nn.Module):
    """A frozen ``AutoencoderKL``; ``factor`` is ``2 ** (len(block_out_channels) - 1)``.

    The VAE is frozen (as in the paper): its parameters never receive gradients
    and it stays in eval mode whatever ``train()`` is called with.
    """

    def __init__(self, vae, scaling_factor: float | None = None) -> None:
        super().__init__()
        self.vae = vae
        self.scaling_factor = float(scaling_factor if scaling_factor is not None else vae.config.scaling_factor)
        self.vae.requires_grad_(False)
        self.vae.eval()

    def train(self, mode: bool = True) -> VAELatent:
        super().train(mode)
        self.vae.eval()
        return self

    @property
    def channels(self) -> int:
        return int(self.vae.config.latent_channels)

    @property
    def factor(self) -> int:
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    def encode(self, rgb: torch.Tensor) -> torch.Tensor:
        H, W = rgb.shape[-2:]
        if H % self.factor or W % self.factor:
            raise ValueError(f"image size {H}x{W} must be divisible by the VAE's downsampling factor {self.factor}")
        with torch.no_grad():
            return self.vae.encode(rgb * 2 - 1).latent_dist.mean * self.scaling_factor

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return ((self.vae.decode(z / self.scaling_factor).sample + 1) / 2).clamp(0, 1)

"""Fused CPU kernels (numba) for the hot paths of the geometry core.

Each kernel has a pure-torch twin in the calling module, which runs on GPU,
under autograd and where numba is missing; the tests check that both agree
bit for bit. The torch versions make several passes over memory (mask,
nonzero, gathers); these make one pass to count and one to write, which is
what brings unprojection close to the memory-bandwidth bound.

The kernels are single-threaded on purpose: numba's parallel threading layers
are either not fork-safe (OpenMP: DataLoader workers fork), not thread-safe
(workqueue), or unavailable next to the old TBB that Open3D bundles. One core
already streams memory at most of the machine's bandwidth here, and
``nogil=True`` lets several threads run them at once.
"""

from __future__ import annotations

import numpy as np
import torch

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this keeps pcflow importable without it
    numba = None

__all__ = ["available", "splat_pixels", "unproject_valid"]


def available(*tensors: torch.Tensor) -> bool:
    """Whether the fused kernels can serve these tensors (CPU, no autograd, numba present)."""
    return numba is not None and all(t.device.type == "cpu" and not t.requires_grad for t in tensors)


if numba is not None:

    @numba.njit(cache=True, nogil=True)
    def _fill_valid(depth, rays, rays_per_image, rgb, positions, colors, batch_idx, pixel_idx):
        # Branch-free: every pixel is written at slot k and k advances only for
        # valid ones, so the next pixel overwrites an invalid one. Randomly
        # invalid pixels would otherwise mispredict the branch ~10% of the time.
        batch_size, hw = depth.shape
        with_colors = colors.shape[0] > 0
        k = 0
        for b in range(batch_size):
            ray_offset = b * hw if rays_per_image else 0
            for p in range(hw):
                d = depth[b, p]
                q = ray_offset + p
                positions[k, 0] = d * rays[q, 0]
                positions[k, 1] = d * rays[q, 1]
                positions[k, 2] = d * rays[q, 2]
                if with_colors:
                    colors[k, 0] = rgb[b, 0, p]
                    colors[k, 1] = rgb[b, 1, p]
                    colors[k, 2] = rgb[b, 2, p]
                batch_idx[k] = b
                pixel_idx[k] = p
                k += d > 0
        return k

    @numba.njit(cache=True, nogil=True)
    def _splat(values, batch_idx, pixel_idx, image, mask):
        batch_size, hw = mask.shape
        bad = 0
        for k in range(values.shape[0]):
            b = batch_idx[k]
            p = pixel_idx[k]
            if b < 0 or b >= batch_size or p < 0 or p >= hw:
                bad += 1
                continue
            for c in range(values.shape[1]):
                image[b, c, p] = values[k, c]
            mask[b, p] = True
        return bad


def splat_pixels(
    values: torch.Tensor, batch_idx: torch.Tensor, pixel_idx: torch.Tensor, batch_size: int, height: int, width: int,
    fill: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(P, C)`` values into ``(B, C, H, W)`` at ``(batch_idx, pixel_idx)``, and the ``(B, 1, H, W)`` hit mask.

    Raises ``ValueError`` if an index is out of range (checked in the same pass).
    """
    C = values.shape[1]
    image = np.full((batch_size, C, height * width), fill, dtype=values.numpy().dtype)
    mask = np.zeros((batch_size, height * width), dtype=np.bool_)
    bad = _splat(values.detach().contiguous().numpy(), batch_idx.contiguous().numpy(),
                 pixel_idx.contiguous().numpy(), image, mask)
    if bad:
        raise ValueError(f"{bad} batch_idx/pixel_idx pairs out of range for {batch_size} images of {height}x{width}")
    return (torch.from_numpy(image).view(batch_size, C, height, width),
            torch.from_numpy(mask).view(batch_size, 1, height, width))


def unproject_valid(
    depth: torch.Tensor, rays: torch.Tensor, rgb: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor]:
    """Points of every pixel with depth > 0, in row-major order per image.

    Args:
        depth: ``(B, 1, H, W)`` float32, CPU.
        rays: ``(H*W, 3)`` shared or ``(B*H*W, 3)`` per-image rays ``K^-1 [u v 1]``, depth's dtype.
        rgb: ``(B, 3, H, W)`` colours to gather, or ``None``.

    Returns:
        positions ``(P, 3)``, colors ``(P, 3)`` or ``None``, batch_idx ``(P,)``, pixel_idx ``(P,)``.
    """
    B, _, H, W = depth.shape
    flat_depth = depth.detach().contiguous().numpy().reshape(B, H * W)
    dtype = flat_depth.dtype
    # One pass: write into buffers sized for every pixel and keep the filled
    # prefix. np.empty only reserves address space, so the unused tail costs nothing.
    capacity = flat_depth.size
    positions = np.empty((capacity, 3), dtype)
    colors = np.empty((capacity if rgb is not None else 0, 3), rgb.numpy().dtype if rgb is not None else dtype)
    rgb_np = rgb.detach().contiguous().numpy().reshape(B, 3, H * W) if rgb is not None else np.empty((0, 3, 0), dtype)
    batch_idx = np.empty(capacity, np.int64)
    pixel_idx = np.empty(capacity, np.int64)
    P = _fill_valid(flat_depth, rays.contiguous().numpy(), rays.shape[0] != H * W, rgb_np,
                    positions, colors, batch_idx, pixel_idx)
    return (torch.from_numpy(positions[:P]), torch.from_numpy(colors[:P]) if rgb is not None else None,
            torch.from_numpy(batch_idx[:P]), torch.from_numpy(pixel_idx[:P]))

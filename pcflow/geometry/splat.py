"""Splatting per-point values back onto image grids.

Two cases:

* ``splat_pixels`` writes each point into the pixel it came from
  (``pixel_idx``), exactly. This is how per-point flow predicted on a point
  cloud reaches the image-space diffusion stage.
* ``splat_zbuffer`` projects points into a (possibly different) camera and
  keeps, per pixel, the nearest point (a z-buffer). This is how depth is
  propagated in rollouts: move the points by the flow, splat their z.
"""

from __future__ import annotations

import numpy as np
import torch

from pcflow._checks import check_finite, check_int, check_tensor
from pcflow.geometry import _kernels
from pcflow.geometry.camera import CameraIntrinsics, check_intrinsics

__all__ = ["fill_from_background", "splat_pixels", "splat_zbuffer", "sample_depth", "intrinsics_matrices"]


def _check_batch_idx(batch_idx: torch.Tensor, num_points: int, batch_size: int, check_range: bool = True) -> None:
    check_tensor("batch_idx", batch_idx, (num_points,), dtypes=(torch.int64,))
    check_int("batch_size", batch_size)
    if check_range and num_points:
        lo, hi = torch.aminmax(batch_idx)
        if int(lo) < 0 or int(hi) >= batch_size:
            raise ValueError(f"batch_idx must lie in [0, {batch_size}), got [{int(lo)}, {int(hi)}]")


def _check_indices(values: torch.Tensor, batch_idx: torch.Tensor, batch_size: int, check_range: bool = True) -> None:
    check_tensor("values", values, ("P", "C"))
    _check_batch_idx(batch_idx, values.shape[0], batch_size, check_range)
    if batch_idx.device != values.device:
        raise ValueError(f"batch_idx is on {batch_idx.device} but values on {values.device}")


def splat_pixels(
    values: torch.Tensor,
    batch_idx: torch.Tensor,
    pixel_idx: torch.Tensor,
    batch_size: int,
    height: int,
    width: int,
    fill: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Write per-point values into the pixels the points came from.

    Args:
        values: ``(P, C)`` per-point values.
        batch_idx: ``(P,)`` int64 image index of each point.
        pixel_idx: ``(P,)`` int64 row-major pixel index ``v * width + u``.
        batch_size, height, width: the image grid ``B x H x W``.
        fill: value of pixels no point maps to.

    Returns:
        ``image`` ``(B, C, H, W)`` and ``mask`` ``(B, 1, H, W)`` bool (pixels hit).
        If two points share a pixel, one of them wins (unspecified which); use
        ``splat_zbuffer`` when points can collide.
    """
    # index ranges are checked below, in the same pass as the writes where possible
    _check_indices(values, batch_idx, batch_size, check_range=False)
    check_tensor("pixel_idx", pixel_idx, (values.shape[0],), dtypes=(torch.int64,))
    if pixel_idx.device != values.device:
        raise ValueError(f"pixel_idx is on {pixel_idx.device} but values on {values.device}")
    if any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0 for n in (height, width)):
        raise ValueError(f"height and width must be > 0 integers, got {height!r}x{width!r}")
    if _kernels.available(values):
        return _kernels.splat_pixels(values, batch_idx, pixel_idx, batch_size, height, width, fill)
    if values.shape[0]:
        (b_lo, b_hi), (p_lo, p_hi) = torch.aminmax(batch_idx), torch.aminmax(pixel_idx)
        if int(b_lo) < 0 or int(b_hi) >= batch_size or int(p_lo) < 0 or int(p_hi) >= height * width:
            raise ValueError(f"batch_idx/pixel_idx pairs out of range for {batch_size} images of {height}x{width}")
    return splat_pixels_torch(values, batch_idx, pixel_idx, batch_size, height, width, fill)


def splat_pixels_torch(
    values: torch.Tensor, batch_idx: torch.Tensor, pixel_idx: torch.Tensor, batch_size: int, height: int, width: int,
    fill: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``splat_pixels`` in torch ops (any device, differentiable in ``values``); no argument checks."""
    B, C, HW = batch_size, values.shape[1], height * width
    flat = batch_idx * HW + pixel_idx
    image = torch.full((B * HW, C), fill, dtype=values.dtype, device=values.device)
    image = image.index_copy(0, flat, values)
    mask = torch.zeros(B * HW, dtype=torch.bool, device=values.device)
    mask.index_fill_(0, flat, True)
    image = image.view(B, height, width, C).permute(0, 3, 1, 2)
    return (image.contiguous() if C > 1 else image.reshape(B, C, height, width)), mask.view(B, 1, height, width)


def intrinsics_matrices(
    intrinsics: CameraIntrinsics | tuple[CameraIntrinsics, ...], batch_size: int, device, dtype
) -> torch.Tensor:
    """``(B, 3, 3)`` K matrices from one shared camera or one camera per sample."""
    intrinsics = check_intrinsics("intrinsics", intrinsics, check_int("batch_size", batch_size))
    if isinstance(intrinsics, CameraIntrinsics):
        return intrinsics.K.to(device=device, dtype=dtype).expand(batch_size, 3, 3)
    return torch.stack([c.K for c in intrinsics]).to(device=device, dtype=dtype)


def splat_zbuffer(
    points: torch.Tensor,
    values: torch.Tensor,
    batch_idx: torch.Tensor,
    batch_size: int,
    intrinsics: CameraIntrinsics | tuple[CameraIntrinsics, ...],
    fill: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Project points into a camera and keep the nearest point per pixel.

    A point lands in the pixel whose centre is nearest to its projection
    (``round(u), round(v)``); points behind the camera or outside the image
    are dropped. Among points in one pixel the smallest ``z`` wins, ties going
    to the lowest point index, so the result is deterministic.

    Args:
        points: ``(P, 3)`` points in the target camera's frame (OpenCV).
        values: ``(P, C)`` values to splat (e.g. ``points[:, 2:]`` for depth).
        batch_idx: ``(P,)`` int64 image index of each point.
        batch_size: number of images ``B``.
        intrinsics: the target camera, shared or one per image.

    Returns:
        ``image`` ``(B, C, H, W)``, ``mask`` ``(B, 1, H, W)`` bool (pixels hit),
        ``depth`` ``(B, 1, H, W)`` z of the winning point (0 where no hit).
    """
    check_tensor("points", points, (None, 3), floating=True)
    _check_indices(values, batch_idx, batch_size)
    if values.shape[0] != points.shape[0]:
        raise ValueError(f"values must have {points.shape[0]} rows (one per point), got {values.shape[0]}")
    if points.device != values.device:
        raise ValueError(f"points are on {points.device} but values on {values.device}")
    intrinsics = check_intrinsics("intrinsics", intrinsics, batch_size)  # one image size for the batch
    camera = intrinsics if isinstance(intrinsics, CameraIntrinsics) else intrinsics[0]
    H, W, HW, C = camera.height, camera.width, camera.height * camera.width, values.shape[1]
    K = intrinsics_matrices(intrinsics, batch_size, points.device, points.dtype)[batch_idx]  # (P, 3, 3)
    z = points[:, 2]
    in_front = z > 0
    safe_z = torch.where(in_front, z, torch.ones_like(z))
    u = torch.round(K[:, 0, 0] * points[:, 0] / safe_z + K[:, 0, 2])
    v = torch.round(K[:, 1, 1] * points[:, 1] / safe_z + K[:, 1, 2])
    keep = in_front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1) & torch.isfinite(z)
    point_id = keep.nonzero().squeeze(1)
    flat = batch_idx[point_id] * HW + (v[point_id].long() * W + u[point_id].long())
    z_kept = z[point_id]

    zbuf = torch.full((batch_size * HW,), float("inf"), dtype=z.dtype, device=z.device)
    zbuf.scatter_reduce_(0, flat, z_kept, reduce="amin")
    is_nearest = z_kept == zbuf[flat]
    winner = torch.full((batch_size * HW,), points.shape[0], dtype=torch.int64, device=z.device)
    winner.scatter_reduce_(0, flat[is_nearest], point_id[is_nearest], reduce="amin")
    hit = winner < points.shape[0]

    image = torch.full((batch_size * HW, C), fill, dtype=values.dtype, device=values.device)
    image[hit] = values[winner[hit]]
    depth = torch.where(hit, zbuf, torch.zeros_like(zbuf))
    image = image.view(batch_size, H, W, C).permute(0, 3, 1, 2).contiguous()
    return image, hit.view(batch_size, 1, H, W), depth.view(batch_size, 1, H, W)


def fill_from_background(
    image: torch.Tensor, depth: torch.Tensor, hit: torch.Tensor, holes: torch.Tensor, radius: int = 3,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fill holes of a splatted image from the deepest hit pixel near them.

    When a body moves, the surface it uncovers was never observed, so no point
    lands there. That surface is behind the body, so its best guess is the
    *background* around the hole: every hole pixel with a hit pixel within
    ``radius`` pixels (a ``(2 radius + 1)^2`` window) takes the value and depth
    of the deepest one (the depth-aware disocclusion fill of view synthesis).
    The window has to reach past the body that uncovered the hole: the
    pixels on the body's side have only the body next to them.

    Args:
        image: ``(B, C, H, W)`` splatted values.
        depth: ``(B, 1, H, W)`` splatted depth.
        hit: ``(B, 1, H, W)`` bool, pixels a point landed on.
        holes: ``(B, 1, H, W)`` bool, pixels to fill (e.g. valid before, not hit now);
            pixels outside it are left as they are.
        radius: how far (pixels) to look for background.

    Returns:
        ``image``, ``depth`` and ``hit`` with the filled pixels counted as hit.
    """
    check_tensor("image", image, ("B", "C", "H", "W"), floating=True)
    B, C, H, W = image.shape
    for name, mask in (("depth", depth), ("hit", hit), ("holes", holes)):
        check_tensor(name, mask, (B, 1, H, W))
    todo = holes & ~hit
    b, _, y, x = torch.nonzero(todo, as_tuple=True)  # the few hole pixels only: a dense window pass costs more
    if len(b) == 0:
        return image, depth, hit
    offsets = torch.arange(-radius, radius + 1, device=image.device)
    wy = (y[:, None, None] + offsets[None, :, None]).expand(-1, -1, len(offsets)).reshape(len(b), -1)
    wx = (x[:, None, None] + offsets[None, None, :]).expand(-1, len(offsets), -1).reshape(len(b), -1)
    inside = (wy >= 0) & (wy < H) & (wx >= 0) & (wx < W)
    wy, wx = wy.clamp(0, H - 1), wx.clamp(0, W - 1)
    window_depth = torch.where(inside & hit[b[:, None], 0, wy, wx], depth[b[:, None], 0, wy, wx], -1.0)
    best_depth, best = window_depth.max(1)
    found = best_depth > 0
    b, y, x, best_depth = b[found], y[found], x[found], best_depth[found]
    by, bx = wy[found, best[found]], wx[found, best[found]]
    image, depth, hit = image.clone(), depth.clone(), hit.clone()
    image[b, :, y, x] = image[b, :, by, bx]
    depth[b, 0, y, x] = best_depth.to(depth.dtype)
    hit[b, 0, y, x] = True
    return image, depth, hit


def sample_depth(
    depth: torch.Tensor, uv: torch.Tensor, batch_idx: torch.Tensor, max_gap: float = 0.01
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear lookup of depth images at continuous pixel positions, skipping edges.

    Args:
        depth: ``(B, 1, H, W)`` depth, 0 = invalid.
        uv: ``(P, 2)`` continuous pixel coordinates (column, row).
        batch_idx: ``(P,)`` int64 image of each query.
        max_gap: a query is valid only if its four neighbouring pixels are all
            valid and span at most ``max_gap`` metres, so a lookup never blends
            across a depth discontinuity.

    Returns:
        ``(P,)`` interpolated depth and ``(P,)`` bool validity.
    """
    check_tensor("depth", depth, ("B", 1, "H", "W"), floating=True)
    check_tensor("uv", uv, ("P", 2), floating=True)
    _check_batch_idx(batch_idx, uv.shape[0], depth.shape[0])
    if check_finite("max_gap", max_gap) < 0:
        raise ValueError(f"max_gap must be >= 0 metres, got {max_gap}")
    B, _, H, W = depth.shape
    u0 = torch.floor(uv[:, 0])
    v0 = torch.floor(uv[:, 1])
    inside = torch.isfinite(uv).all(1) & (u0 >= 0) & (v0 >= 0) & (u0 <= W - 2) & (v0 <= H - 2)
    u0 = torch.where(inside, u0, torch.zeros_like(u0)).long()
    v0 = torch.where(inside, v0, torch.zeros_like(v0)).long()
    du = (uv[:, 0] - u0).clamp(0, 1)
    dv = (uv[:, 1] - v0).clamp(0, 1)
    flat = depth.reshape(B, H * W)
    base = v0 * W + u0
    corners = torch.stack([flat[batch_idx, base], flat[batch_idx, base + 1],
                           flat[batch_idx, base + W], flat[batch_idx, base + W + 1]], dim=1)
    weights = torch.stack([(1 - du) * (1 - dv), du * (1 - dv), (1 - du) * dv, du * dv], dim=1)
    value = (corners * weights.to(corners)).sum(1)
    span = corners.max(1).values - corners.min(1).values
    valid = inside & (corners > 0).all(1) & (span <= max_gap)
    return torch.where(valid, value, torch.zeros_like(value)), valid

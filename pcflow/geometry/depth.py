"""Next depth ``D_{t+1}`` for autoregressive rollouts, and the pixels a step's motion touches.

Default, geometric (``geometric_next_depth``): move frame t's points by the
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
``pcflow.data.depth_model.DepthAnythingEstimator`` is that model (weights
from a local path only), which pcflow uses to give RGB-only recordings a depth.

``motion_footprint`` is where a flow says the image can change: the
pixels of the points that move, in frame t and where they land in frame t+1.
Outside it a static camera sees the same surfaces, so a world model may copy
frame t there (``WorldModelConfig.copy_static_threshold_m``) rather than let
every predicted step add a little error that the next step keeps.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pcflow._checks import check_int, check_positive, check_tensor
from pcflow.geometry.frames import RGBDFrame
from pcflow.geometry.points import PointCloud
from pcflow.geometry.splat import fill_from_background, splat_zbuffer

__all__ = ["carry_colors", "carry_flow", "fill_depth_holes", "geometric_next_depth", "motion_footprint"]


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
    depth, _ = _moved_in_front(points, flow).render_depth(frame.intrinsics)
    return fill_depth_holes(depth.to(frame.depth), frame.depth, fill_iterations)


def carry_colors(points: PointCloud, flow: torch.Tensor, fallback: torch.Tensor, fill_radius: int = 0) -> torch.Tensor:
    """The colours of ``points`` carried to frame t+1 by per-point ``flow``, ``(B, 3, H, W)``.

    The points are moved and z-buffered exactly as ``geometric_next_depth`` moves them, so each
    pixel takes the colour of the point whose depth it takes; a pixel nothing lands on (a
    disocclusion, a pixel without depth) takes ``fallback``'s colour.

    Args:
        points: frame t's cloud in its camera frame with ``colors`` (``RGBDFrame.to_points()``).
        flow: ``(P, 3)`` per-point flow, metres, camera frame of t.
        fallback: ``(B, 3, H, W)`` the colours of the pixels no point lands on.
        fill_radius: > 0 first fills the pixels a point of frame t left and none arrived at (what a moving
            body uncovers) with the colour of the deepest landed point within that many pixels: the
            background next to the hole (``fill_from_background``). 0: none.
    """
    if "colors" not in points.attributes:
        raise ValueError("carry_colors needs a cloud with colors (RGBDFrame.to_points(with_colors=True))")
    check_tensor("fallback", fallback, (points.batch_size, 3, *points.image_size), floating=True)
    return _carry(points, flow, points.attributes["colors"].to(fallback), fallback, fill_radius)


def carry_flow(points: PointCloud, flow: torch.Tensor) -> torch.Tensor:
    """A step's flow on the pixels of the frame it leads to, ``(B, 3, H, W)`` metres: the previous
    step's motion as frame t+1 sees it (a stage 1 with ``use_previous_flow`` reads it).

    Each point carries its own ``flow`` vector to where ``flow`` moves it, z-buffered as
    ``geometric_next_depth`` moves the points (a static camera, so the vector needs no rotation);
    a pixel nothing lands on (what a moving body uncovers, a pixel without depth) gets zero: the
    background behind a body is still.

    Args:
        points: frame t's cloud in its camera frame (``RGBDFrame.to_points()``).
        flow: ``(P, 3)`` per-point flow, metres, camera frame of t.
    """
    return _carry(points, flow, flow, flow.new_zeros(points.batch_size, 3, *points.image_size), 0)


def _carry(points: PointCloud, flow: torch.Tensor, values: torch.Tensor, fallback: torch.Tensor,
           fill_radius: int) -> torch.Tensor:
    """``values`` ``(P, C)`` of ``points`` moved by ``flow`` and z-buffered onto the next frame's pixels,
    ``fallback`` ``(B, C, H, W)`` where nothing lands (see ``carry_colors``)."""
    check_tensor("flow", flow, (points.num_points, 3), floating=True)
    fill_radius = check_int("fill_radius", fill_radius, minimum=0)
    moved = _moved_in_front(points.with_attributes(carried=values), flow)
    carried, hit, depth = splat_zbuffer(moved.positions, moved.attributes["carried"], moved.batch_idx,
                                        moved.batch_size, points.intrinsics)
    if fill_radius:
        _, left = points.splat(torch.ones_like(points.positions[:, :1]))
        carried, _, hit = fill_from_background(carried, depth, hit, left, fill_radius)
    return torch.where(hit, carried, fallback)


def motion_footprint(points: PointCloud, flow: torch.Tensor, threshold_m: float, dilation: int = 2) -> torch.Tensor:
    """The pixels one step's motion touches, ``(B, 1, H, W)`` bool.

    The pixels of the points whose ``flow`` exceeds ``threshold_m`` in frame t (what leaves: the
    background it uncovers) and those they are z-buffered onto in frame t+1 (where they arrive), in the
    cloud's own camera, grown by ``dilation`` pixels (a ``2 * dilation + 1`` square max-pool) for the
    edges and shadows next to them.

    Args:
        points: frame t's cloud in its camera frame, with ``pixel_idx`` (``RGBDFrame.to_points()``).
        flow: ``(P, 3)`` per-point flow, metres, camera frame of t.
        threshold_m: flow magnitude that counts as motion (> 0).
        dilation: pixels the footprint is grown by (0: not grown).
    """
    check_tensor("flow", flow, (points.num_points, 3), floating=True)
    threshold_m = check_positive("threshold_m", threshold_m)
    dilation = check_int("dilation", dilation, minimum=0)
    moving = flow.norm(dim=1) > threshold_m
    source = _select_points(points, moving)
    _, left = source.splat(torch.ones(source.num_points, 1, dtype=flow.dtype, device=flow.device))
    _, arrived = _moved_in_front(source, flow[moving]).render_depth(points.intrinsics)
    footprint = left | arrived
    if dilation:
        footprint = F.max_pool2d(footprint.float(), 2 * dilation + 1, stride=1, padding=dilation) > 0
    return footprint


def _select_points(points: PointCloud, keep: torch.Tensor) -> PointCloud:
    """The points where ``keep`` ``(P,)`` is true (every cloud kept, possibly empty)."""
    return points.replace(positions=points.positions[keep], batch_idx=points.batch_idx[keep],
                          pixel_idx=None if points.pixel_idx is None else points.pixel_idx[keep],
                          attributes={k: v[keep] for k, v in points.attributes.items()})


def _moved_in_front(points: PointCloud, flow: torch.Tensor) -> PointCloud:
    """``points`` moved by ``flow``, less those pushed behind the camera (a z-buffer must not get them)."""
    moved = points.offset(flow)
    in_front = moved.positions[:, 2] > 1e-6
    return moved if bool(in_front.all()) else _select_points(moved, in_front)

"""Scene flow from rigid-body poses, the rigid motion that best explains a flow, and flow <-> colour images."""

from __future__ import annotations

import torch

from pcflow._checks import check_finite, check_tensor, check_transforms

__all__ = ["fit_segment_motion", "rigid_body_flow", "flow_to_rgb", "rgb_to_flow"]


def rigid_body_flow(
    points: torch.Tensor,
    body_id: torch.Tensor,
    poses_t: torch.Tensor,
    poses_t1: torch.Tensor,
    T_world_camera: torch.Tensor | None = None,
    check_rigid: bool = True,
) -> torch.Tensor:
    """Per-point scene flow of rigid bodies: ``f = T_{t+1} T_t^-1 x - x``.

    Args:
        points: ``(P, 3)`` points at time t, in the camera frame of t if
            ``T_world_camera`` is given, else in the world frame.
        body_id: ``(P,)`` int64 body of each point, indexing the pose arrays.
        poses_t, poses_t1: ``(N, 4, 4)`` body-to-world poses at t and t+1.
        T_world_camera: ``(4, 4)`` camera-to-world pose at time t. The flow is
            then returned in that camera frame (the pcflow convention); without
            it, points and flow are in the world frame.
        check_rigid: every pose must be rigid (orthonormal rotation, det +1),
            since a scaled or sheared pose silently scales the flow; ``False``
            accepts any invertible affine poses.

    Returns:
        ``(P, 3)`` flow, in the frame of ``points``.
    """
    check_tensor("points", points, ("P", 3), floating=True)
    check_tensor("body_id", body_id, (points.shape[0],), dtypes=(torch.int64, torch.int32))
    check_transforms("poses_t", poses_t, values=False)
    check_transforms("poses_t1", poses_t1, values=False)
    if poses_t.ndim != 3 or poses_t.shape != poses_t1.shape:
        raise ValueError(f"poses_t and poses_t1 must both have shape (N, 4, 4), got "
                         f"{tuple(poses_t.shape)} and {tuple(poses_t1.shape)}")
    check_transforms("poses_t", poses_t, rigid=check_rigid)
    check_transforms("poses_t1", poses_t1, rigid=check_rigid)
    if not bool(torch.isfinite(points).all()):
        raise ValueError(f"points must be finite, got {int((~torch.isfinite(points)).sum())} NaN/inf coordinates "
                         "(drop invalid pixels' points first)")
    n = poses_t.shape[0]
    if body_id.numel() and (int(body_id.min()) < 0 or int(body_id.max()) >= n):
        raise ValueError(f"body_id must lie in [0, {n}), got range [{int(body_id.min())}, {int(body_id.max())}]")
    dtype = torch.float64  # T_{t+1} T_t^-1 composes several transforms: keep it exact
    motion = poses_t1.to(dtype) @ torch.linalg.inv(poses_t.to(dtype))  # (N, 4, 4) world-frame motion
    if T_world_camera is not None:
        check_transforms("T_world_camera", T_world_camera, rigid=check_rigid)
        if T_world_camera.ndim == 3:
            if T_world_camera.shape[0] != 1:
                raise ValueError("T_world_camera must be one (4, 4) pose for one frame of points")
            T_world_camera = T_world_camera[0]
        T = T_world_camera.to(dtype)
        motion = torch.linalg.inv(T) @ motion @ T  # the same motion seen from the camera of t
    M = motion.to(points.device)[body_id.long()]
    x = points.to(dtype)
    moved = torch.einsum("pij,pj->pi", M[:, :3, :3], x) + M[:, :3, 3]
    return (moved - x).to(points.dtype)


def fit_segment_motion(
    points: torch.Tensor, flow: torch.Tensor, segment: torch.Tensor, num_segments: int, rotation: bool = True,
) -> torch.Tensor:
    """The flow of the rigid motion that best fits each segment's flow (least squares, Kabsch).

    A learned flow is noisy point by point; a body moves rigidly. Replacing
    every segment's flow by its best rigid motion ``x -> R x + t`` (the
    orthogonal Procrustes solution between ``x`` and ``x + f``, det +1) keeps
    bodies whole when they are advected step after step, and a static segment
    stays put to within the fit. Segments of fewer than 4 points, or with
    ``rotation=False``, get their mean flow (a translation).

    Args:
        points: ``(P, 3)`` positions.
        flow: ``(P, 3)`` flow of those points.
        segment: ``(P,)`` int64 segment of each point in ``[0, num_segments)``
            (e.g. ``sample * num_bodies + body``).
        num_segments: ``S``.
        rotation: fit rotation and translation (else translation only).

    Returns:
        ``(P, 3)`` the rigid flow ``R_s x + t_s - x`` of each point's segment.
    """
    check_tensor("points", points, ("P", 3), floating=True)
    check_tensor("flow", flow, points.shape, floating=True)
    check_tensor("segment", segment, (points.shape[0],), dtypes=(torch.int64,))
    if len(segment) and not (0 <= int(segment.min()) and int(segment.max()) < num_segments):
        raise ValueError(f"segment values must lie in [0, num_segments={num_segments}), got "
                         f"[{int(segment.min())}, {int(segment.max())}]")
    dtype = points.dtype
    count = torch.zeros(num_segments, dtype=dtype, device=points.device).index_add_(
        0, segment, torch.ones_like(points[:, 0]))
    safe = count.clamp_min(1)[:, None]
    source = torch.zeros(num_segments, 3, dtype=dtype, device=points.device).index_add_(0, segment, points) / safe
    shift = torch.zeros(num_segments, 3, dtype=dtype, device=points.device).index_add_(0, segment, flow) / safe
    if not rotation:
        return shift[segment]
    target = source + shift
    centred = points - source[segment]
    # cross-covariance of each segment: sum (x - c)(x + f - c')^T
    cross = torch.zeros(num_segments, 9, dtype=dtype, device=points.device).index_add_(
        0, segment, (centred[:, :, None] * (centred + flow - shift[segment])[:, None, :]).reshape(-1, 9))
    U, _, Vh = torch.linalg.svd(cross.view(-1, 3, 3).double())
    d = torch.sign(torch.linalg.det(Vh.transpose(1, 2) @ U.transpose(1, 2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    R = Vh.transpose(1, 2) @ torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], 1)) \
        @ U.transpose(1, 2)
    R = torch.where((count >= 4)[:, None, None], R, torch.eye(3, dtype=R.dtype, device=R.device)).to(dtype)
    moved = torch.einsum("pij,pj->pi", R[segment], centred) + target[segment]
    return moved - points


def flow_to_rgb(flow: torch.Tensor, max_magnitude: float | None = None, channel_dim: int = 1) -> tuple[torch.Tensor, float]:
    """Flow to a displayable colour image, as in the FlowDreamer figures.

    R, G, B are the x, y, z components divided by the largest flow magnitude
    (or ``max_magnitude``), mapped from ``[-1, 1]`` to ``[0, 1]``: zero flow is
    mid-grey, +x is red-ish, +y green-ish, +z blue-ish.

    Args:
        flow: flow with the 3 components on ``channel_dim``, e.g. ``(B, 3, H, W)``
            (``channel_dim=1``) or ``(P, 3)`` (``channel_dim=-1``).

    Returns:
        ``rgb`` of the same shape in ``[0, 1]``, and the magnitude used (the
        legend: ``rgb_to_flow`` inverts it).
    """
    if not isinstance(flow, torch.Tensor):
        check_tensor("flow", flow, ("...",))
    if flow.ndim == 0 or not -flow.ndim <= channel_dim < flow.ndim or flow.shape[channel_dim] != 3:
        raise ValueError(f"flow must have 3 components on dim {channel_dim}, got shape {tuple(flow.shape)}")
    if not torch.isfinite(flow).all():
        raise ValueError("flow must be finite")
    if max_magnitude is None:
        max_magnitude = float(flow.norm(dim=channel_dim).max()) if flow.numel() else 0.0
    max_magnitude = _check_magnitude(max_magnitude)
    scale = max_magnitude if max_magnitude > 0 else 1.0
    return (0.5 + 0.5 * flow / scale).clamp(0.0, 1.0), max_magnitude


def rgb_to_flow(rgb: torch.Tensor, max_magnitude: float) -> torch.Tensor:
    """Invert ``flow_to_rgb`` (exact for unclamped colours)."""
    if not isinstance(rgb, torch.Tensor):
        check_tensor("rgb", rgb, ("...",))
    max_magnitude = _check_magnitude(max_magnitude)
    return (rgb - 0.5) * 2.0 * max_magnitude


def _check_magnitude(max_magnitude) -> float:
    max_magnitude = check_finite("max_magnitude", max_magnitude)
    if max_magnitude < 0:
        raise ValueError(f"max_magnitude must be >= 0, got {max_magnitude}")
    return max_magnitude

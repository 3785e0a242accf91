"""Estimated 3D scene flow for real RGB-D (no ground truth), and metric depth alignment.

Scene flow from dense optical flow plus the two depth maps: pixel ``p`` of
frame t with depth ``D_t(p)`` is the point ``X = D_t(p) K^-1 p``; optical flow
sends it to ``p' = p + o(p)`` in frame t+1, where it is the point
``Y = D_{t+1}(p') K^-1 p'`` (bilinear depth, never across a depth edge),
brought into the camera frame of t with the camera poses. The flow is
``Y - X`` in the camera frame of t (pcflow's convention: the points' own
motion, not the camera's). A pixel is valid when both depths are, ``p'`` is
inside frame t+1 and the forward-backward check passes:
``|o(p) + o_back(p')| <= fb_max_px`` (occluded or disoccluded pixels fail it).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
import torch

from pcflow.camera import CameraIntrinsics, unproject_depth
from pcflow.data.episode import Episode
from pcflow.splat import sample_depth

__all__ = ["optical_flow", "estimate_scene_flow", "estimate_episode_flow", "align_depth",
           "flow_epe", "evaluate_estimated_flow"]

Method = Literal["dis", "farneback"]


def optical_flow(rgb_a: np.ndarray, rgb_b: np.ndarray, method: Method = "farneback") -> np.ndarray:
    """Dense optical flow ``(H, W, 2)`` float32 (du, dv) pixels from ``(H, W, 3)`` uint8 ``a`` to ``b``.

    ``"dis"`` is OpenCV's DIS (preset MEDIUM, variational refinement), fast and
    accurate on small images; ``"farneback"`` is the classic polynomial method.
    """
    import cv2

    for name, image in (("rgb_a", rgb_a), ("rgb_b", rgb_b)):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"{name} must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if rgb_a.shape != rgb_b.shape:
        raise ValueError(f"rgb_a and rgb_b must have one shape, got {rgb_a.shape} and {rgb_b.shape}")
    a = cv2.cvtColor(rgb_a, cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(rgb_b, cv2.COLOR_RGB2GRAY)
    if method == "dis":
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        if min(a.shape) < 96:  # default 8-px patches with 4-px stride are too coarse for tiny images
            dis.setPatchSize(6)
            dis.setPatchStride(2)
        flow = dis.calc(a, b, None)
    elif method == "farneback":
        flow = cv2.calcOpticalFlowFarneback(a, b, None, pyr_scale=0.5, levels=3, winsize=9, iterations=5,
                                            poly_n=5, poly_sigma=1.1, flags=0)
    else:
        raise ValueError(f"method must be 'dis' or 'farneback', got {method!r}")
    return flow.astype(np.float32)


def estimate_scene_flow(
    rgb_t: np.ndarray,
    rgb_t1: np.ndarray,
    depth_t: np.ndarray,
    depth_t1: np.ndarray,
    intrinsics: CameraIntrinsics,
    T_world_camera_t: np.ndarray | None = None,
    T_world_camera_t1: np.ndarray | None = None,
    method: Method = "farneback",
    fb_max_px: float = 1.0,
    max_depth_gap: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """3D scene flow of frame t's pixels from two RGB-D frames.

    Args:
        rgb_t, rgb_t1: ``(H, W, 3)`` uint8.
        depth_t, depth_t1: ``(H, W)`` float metres, 0 = invalid.
        intrinsics: the camera (shared by both frames).
        T_world_camera_t, T_world_camera_t1: ``(4, 4)`` camera-to-world poses;
            omit both for a static camera.
        method: optical-flow method, see :func:`optical_flow`.
        fb_max_px: forward-backward consistency threshold in pixels.
        max_depth_gap: the four depth pixels around ``p'`` must span at most
            this (metres), so the lookup never blends across an edge.

    Returns:
        ``flow`` ``(H, W, 3)`` float32 metres in the camera frame of t (0 where
        invalid) and ``valid`` ``(H, W)`` bool.
    """
    H, W = intrinsics.height, intrinsics.width
    for name, d in (("depth_t", depth_t), ("depth_t1", depth_t1)):
        if d.shape != (H, W):
            raise ValueError(f"{name} must have shape ({H}, {W}) to match the intrinsics, got {d.shape}")
    if (T_world_camera_t is None) != (T_world_camera_t1 is None):
        raise ValueError("give both T_world_camera_t and T_world_camera_t1, or neither (static camera)")
    if fb_max_px <= 0:
        raise ValueError(f"fb_max_px must be > 0, got {fb_max_px}")
    forward = optical_flow(rgb_t, rgb_t1, method)
    backward = optical_flow(rgb_t1, rgb_t, method)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    target = np.stack([u + forward[..., 0], v + forward[..., 1]], axis=-1)  # p' (H, W, 2)

    import cv2

    back_at_target = cv2.remap(backward, target[..., 0], target[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    consistent = np.linalg.norm(forward + back_at_target, axis=-1) <= fb_max_px  # NaN (outside) -> False

    uv = torch.from_numpy(target.reshape(-1, 2)).double()
    d1 = torch.from_numpy(np.ascontiguousarray(depth_t1, dtype=np.float64))[None, None]
    z1, ok1 = sample_depth(d1, uv, torch.zeros(H * W, dtype=torch.int64), max_gap=max_depth_gap)
    K_inv = intrinsics.K_inv
    Y = (torch.cat([uv, torch.ones(H * W, 1, dtype=torch.float64)], dim=1) @ K_inv.T) * z1[:, None]
    if T_world_camera_t is not None:  # camera t+1 -> camera t
        M = torch.linalg.inv(torch.as_tensor(T_world_camera_t, dtype=torch.float64)) @ torch.as_tensor(
            T_world_camera_t1, dtype=torch.float64)
        Y = Y @ M[:3, :3].T + M[:3, 3]
    X = unproject_depth(torch.from_numpy(np.ascontiguousarray(depth_t, dtype=np.float64)), intrinsics).reshape(-1, 3)
    valid = (torch.from_numpy(depth_t.reshape(-1) > 0) & ok1).numpy().reshape(H, W) & consistent
    flow = (Y - X).numpy().reshape(H, W, 3)
    return np.where(valid[..., None], flow, 0.0).astype(np.float32), valid


def estimate_episode_flow(episode: Episode, **kwargs) -> Episode:
    """A copy of ``episode`` whose ``flow``/``flow_valid`` are estimated (:func:`estimate_scene_flow`).

    ``kwargs`` go to :func:`estimate_scene_flow`; the metadata records
    ``flow_source = "estimated"`` and the options.
    """
    flows, valids = [], []
    for t in range(episode.num_steps):
        f, m = estimate_scene_flow(episode.rgb[t], episode.rgb[t + 1], episode.depth[t], episode.depth[t + 1],
                                   episode.intrinsics, episode.T_world_camera[t], episode.T_world_camera[t + 1],
                                   **kwargs)
        flows.append(f)
        valids.append(m)
    metadata = {**episode.metadata, "flow_source": "estimated", "flow_estimation": {k: v for k, v in kwargs.items()}}
    return dataclasses.replace(episode, flow=np.stack(flows), flow_valid=np.stack(valids), metadata=metadata)


def align_depth(
    relative: np.ndarray, metric: np.ndarray, valid: np.ndarray | None = None, inverse: bool = False
) -> tuple[np.ndarray, float, float]:
    """Fit ``scale * relative + shift`` to metric depth by least squares on valid pixels.

    Args:
        relative: ``(H, W)`` relative (affine-invariant) depth, e.g. a monocular
            estimator's output.
        metric: ``(H, W)`` metric depth in metres (0 = invalid), e.g. a sparse
            or noisy sensor map.
        valid: ``(H, W)`` bool pixels to fit on; default ``metric > 0``.
        inverse: ``relative`` is affine-invariant *inverse* depth (disparity,
            as Depth Anything's relative models output): fit it to ``1/metric``
            and return ``1 / (scale * relative + shift)``.

    Returns:
        aligned ``(H, W)`` float32 metric depth (0 where the fit is
        non-positive), ``scale`` and ``shift``.
    """
    if relative.shape != metric.shape:
        raise ValueError(f"relative and metric must have one shape, got {relative.shape} and {metric.shape}")
    mask = (metric > 0) & np.isfinite(relative) if valid is None else valid & (metric > 0) & np.isfinite(relative)
    if int(mask.sum()) < 2:
        raise ValueError(f"align_depth needs >= 2 valid pixels to fit a scale and shift, got {int(mask.sum())}")
    x = relative[mask].astype(np.float64)
    y = 1.0 / metric[mask].astype(np.float64) if inverse else metric[mask].astype(np.float64)
    A = np.stack([x, np.ones_like(x)], axis=1)
    (scale, shift), *_ = np.linalg.lstsq(A, y, rcond=None)
    fitted = scale * relative.astype(np.float64) + shift
    with np.errstate(divide="ignore"):
        aligned = np.where(fitted > 0, 1.0 / fitted, 0.0) if inverse else np.where(fitted > 0, fitted, 0.0)
    return aligned.astype(np.float32), float(scale), float(shift)


def flow_epe(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float:
    """Mean end-point error ``|pred - gt|`` (metres) over ``mask``; ``(..., 3)`` flows, ``(...)`` mask."""
    if pred.shape != gt.shape or pred.shape[:-1] != mask.shape:
        raise ValueError(f"pred {pred.shape}, gt {gt.shape} and mask {mask.shape} must match")
    if not mask.any():
        return float("nan")
    return float(np.linalg.norm(pred[mask] - gt[mask], axis=-1).mean())


def evaluate_estimated_flow(episode: Episode, min_motion: float = 1e-3, **kwargs) -> dict:
    """End-point error of estimated flow against ``episode``'s ground truth, on moving pixels.

    Moving pixels: ground truth valid with ``|f| > min_motion`` metres. Both
    the estimate and the zero-flow baseline are scored on the moving pixels
    where the estimate is valid (``coverage`` is that share of moving pixels).

    Returns:
        ``{"epe_estimated_m", "epe_zero_flow_m", "coverage", "moving_pixels"}``.
    """
    estimated = estimate_episode_flow(episode, **kwargs)
    moving = episode.flow_valid & (np.linalg.norm(episode.flow, axis=-1) > min_motion)
    scored = moving & estimated.flow_valid
    return {"epe_estimated_m": flow_epe(estimated.flow, episode.flow, scored),
            "epe_zero_flow_m": flow_epe(np.zeros_like(episode.flow), episode.flow, scored),
            "coverage": float(scored.sum() / max(int(moving.sum()), 1)),
            "moving_pixels": int(moving.sum())}

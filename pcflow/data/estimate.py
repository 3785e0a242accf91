"""Estimated 3D scene flow for RGB-D recordings without ground truth, and metric depth alignment.

Scene flow from dense optical flow and the two depth maps (``estimate_scene_flow``):

1. **Optical flow** both ways, ``o_f`` (t -> t+1) and ``o_b`` (t+1 -> t)
   (``optical_flow``; OpenCV's DIS at full resolution by default).
2. **Forward-backward check**: pixel ``p`` goes to ``p' = p + o_f(p)``; it is
   kept when ``|o_f(p) + o_b(p')| <= fb_max_px`` (occluded and disoccluded
   pixels, which have no match, fail it). The two estimates of the same
   displacement are then averaged, ``o = (o_f(p) - o_b(p')) / 2``, which halves
   their independent errors.
3. **Lifting**: ``X = D_t(p) K^-1 p`` and ``Y = D_{t+1}(p') K^-1 p'``, brought
   into the camera frame of t with the poses; the flow is ``Y - X`` in the
   camera frame of t (pcflow's convention: the points' own motion, not the
   camera's). ``D_{t+1}(p')`` is read from the surface the point is on: of the
   four pixels around ``p'``, those within ``max_depth_gap`` of the one whose
   depth is closest to ``X``'s depth seen from camera t+1, interpolated
   bilinearly; when they carry less than half of the bilinear weight ``p'``
   lies on another surface and the pixel is invalid (a lookup never blends an
   object with what is behind it).
4. **Plausibility**: a flow longer than ``max_flow_m`` (metres per step) is
   invalid: it is a match on another surface (a small object whose optical
   flow was smoothed into the background), not a motion.
5. **Static points**: a pixel whose whole ``(2 r + 1)^2`` neighbourhood
   (``r = static_radius_px``) looks the same in frame t+1 where the static
   world would put it (colour within ``static_max_rgb`` levels, depth within
   ``static_max_depth_m``) gets flow exactly 0 and is valid. Optical flow is
   ambiguous on textureless surfaces and bleeds the motion of an object into
   the still background around it; this removes most of that (static-point
   error 5.2 -> 1.0 mm on the ray-cast tabletop, whose table has no texture).

6. **Local consistency**: rigid objects move smoothly, so a valid pixel whose
   flow differs by more than ``max_deviation_m`` from the median flow of the
   valid pixels around it on the same surface (5x5, depth within
   ``max_depth_gap``; at least 3 of them) is invalid: a mismatch, most often
   a point hidden in frame t+1 whose match is the occluder.

Valid: ``D_t(p) > 0``, ``p'`` inside frame t+1, the checks of 2-4 pass or the
pixel is static by 5, and 6 passes; invalid pixels have flow 0. Where it fails (measured by
``benchmarks/flow_estimation.py``, table in ``docs/data.md``): small objects
that move more than their own size per step (the drawer task's effector: many
of its pixels end up invalid), and surfaces moving mostly along the line of
sight with little texture (the drawer's front: sub-pixel image motion, so the
optical flow's ~0.4 px error is most of it).
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Literal

import numpy as np
import torch

from pcflow.data.episode import Episode
from pcflow.geometry.camera import CameraIntrinsics, unproject_depth
from pcflow.metrics import FlowErrors

__all__ = ["optical_flow", "estimate_scene_flow", "estimate_episode_flow", "flow_estimation_options", "align_depth",
           "evaluate_estimated_flow", "METHODS"]

Method = Literal["dis", "farneback"]
METHODS = ("dis", "farneback")


def optical_flow(rgb_a: np.ndarray, rgb_b: np.ndarray, method: Method = "dis") -> np.ndarray:
    """Dense optical flow ``(H, W, 2)`` float32 (du, dv) pixels from ``(H, W, 3)`` uint8 ``a`` to ``b``.

    ``"dis"``: OpenCV's DIS at full resolution (finest scale 0, 8-px patches
    with a 2-px stride, 20 variational-refinement iterations, smoothness 5):
    the most accurate of the settings measured on the simulator, and about
    4x more precise on static points than Farneback. ``"farneback"``: the
    classic polynomial-expansion method (window 9, 3 levels). Images must be
    at least 12 pixels on a side for ``"dis"``.
    """
    import cv2

    for name, image in (("rgb_a", rgb_a), ("rgb_b", rgb_b)):
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"{name} must be an (H, W, 3) uint8 array, got "
                             f"{getattr(image, 'shape', type(image).__name__)} {getattr(image, 'dtype', '')}")
    if rgb_a.shape != rgb_b.shape:
        raise ValueError(f"rgb_a and rgb_b must have one shape, got {rgb_a.shape} and {rgb_b.shape}")
    a = cv2.cvtColor(rgb_a, cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(rgb_b, cv2.COLOR_RGB2GRAY)
    if method == "dis":
        if max(a.shape) < 12:
            raise ValueError(f"method='dis' needs images at least 12 pixels wide or high, got {a.shape[1]}x{a.shape[0]}: "
                             "use method='farneback'")
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        dis.setFinestScale(0)
        dis.setPatchSize(8)
        dis.setPatchStride(2)
        dis.setVariationalRefinementIterations(20)
        dis.setVariationalRefinementAlpha(5.0)
        flow = dis.calc(a, b, None)
    elif method == "farneback":
        flow = cv2.calcOpticalFlowFarneback(a, b, None, pyr_scale=0.5, levels=3, winsize=9, iterations=5,
                                            poly_n=5, poly_sigma=1.1, flags=0)
    else:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return flow.astype(np.float32)


def _inside(uv: np.ndarray, H: int, W: int) -> np.ndarray:
    """``(P,)`` bool: the continuous pixels ``uv`` ``(P, 2)`` fall on an ``H x W`` image (pixel centres are the
    integers, so up to half a pixel beyond the outer centres)."""
    with np.errstate(invalid="ignore"):
        return (np.isfinite(uv).all(axis=1) & (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5)
                & (uv[:, 1] < H - 0.5))


def _surface_depth(depth: np.ndarray, uv: np.ndarray, reference: np.ndarray, max_gap: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Depth of ``depth`` ``(H, W)`` at continuous pixels ``uv`` ``(P, 2)`` on the surface nearest ``reference``.

    Of the four pixels around each query, the valid one whose depth is closest
    to ``reference`` ``(P,)`` anchors the surface; the pixels within
    ``max_gap`` of it are interpolated with their bilinear weights. A query is
    valid when it is inside the image and those pixels carry at least half of
    the bilinear weight. Returns ``(P,)`` depth (0 where invalid) and ``(P,)`` bool.
    """
    H, W = depth.shape
    inside = _inside(uv, H, W)
    u = np.clip(np.where(inside, uv[:, 0], 0), 0, W - 1)
    v = np.clip(np.where(inside, uv[:, 1], 0), 0, H - 1)
    u0, v0 = np.minimum(np.floor(u), W - 2).astype(np.int64), np.minimum(np.floor(v), H - 2).astype(np.int64)
    du, dv = u - u0, v - v0
    flat, base = depth.reshape(-1), v0 * W + u0
    corners = np.stack([flat[base], flat[base + 1], flat[base + W], flat[base + W + 1]], axis=1).astype(np.float64)
    weights = np.stack([(1 - du) * (1 - dv), du * (1 - dv), (1 - du) * dv, du * dv], axis=1)
    usable = corners > 0
    anchor_idx = np.argmin(np.where(usable, np.abs(corners - reference[:, None]), np.inf), axis=1)
    anchor = np.take_along_axis(corners, anchor_idx[:, None], axis=1)
    same = usable & (np.abs(corners - anchor) <= max_gap)
    weight = (weights * same).sum(axis=1)
    valid = inside & usable.any(axis=1) & (weight >= 0.5)
    value = (corners * weights * same).sum(axis=1) / np.maximum(weight, 1e-12)
    return np.where(valid, value, 0.0), valid


def estimate_scene_flow(
    rgb_t: np.ndarray,
    rgb_t1: np.ndarray,
    depth_t: np.ndarray,
    depth_t1: np.ndarray,
    intrinsics: CameraIntrinsics,
    T_world_camera_t: np.ndarray | None = None,
    T_world_camera_t1: np.ndarray | None = None,
    *,
    method: Method = "dis",
    fb_max_px: float = 1.0,
    max_depth_gap: float = 0.02,
    max_flow_m: float = 0.05,
    static_radius_px: int = 3,
    static_max_rgb: float = 8.0,
    static_max_depth_m: float = 0.003,
    max_deviation_m: float | None = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """3D scene flow of frame t's pixels from two RGB-D frames (the steps: see the module docstring).

    Args:
        rgb_t, rgb_t1: ``(H, W, 3)`` uint8.
        depth_t, depth_t1: ``(H, W)`` float metres, 0 (or NaN) = invalid.
        intrinsics: the camera (shared by both frames).
        T_world_camera_t, T_world_camera_t1: ``(4, 4)`` camera-to-world poses
            (OpenCV axes); omit both for a static camera.
        method: optical-flow method, see ``optical_flow``.
        fb_max_px: forward-backward consistency threshold in pixels.
        max_depth_gap: pixels around ``p'`` farther than this (metres) from the
            anchor pixel's depth belong to another surface.
        max_flow_m: the longest plausible motion of a point in one step
            (metres); longer estimates are invalid. Raise it for fast motion or
            low frame rates (the simulator's effector moves up to 4.3 cm).
        static_radius_px: the neighbourhood radius of the static-point test
            (step 5); 0 turns the test off.
        static_max_rgb: the largest colour change (0-255 levels, any channel)
            of a static neighbourhood.
        static_max_depth_m: the largest depth change (metres) of a static
            neighbourhood; below your sensor's noise the test rarely fires,
            which is safe (the optical flow decides).
        max_deviation_m: the local-consistency threshold (step 6, metres); None turns it off.

    Returns:
        ``flow`` ``(H, W, 3)`` float32 metres in the camera frame of t (0 where
        invalid) and ``valid`` ``(H, W)`` bool.
    """
    import cv2

    H, W = intrinsics.height, intrinsics.width
    for name, image in (("rgb_t", rgb_t), ("rgb_t1", rgb_t1)):
        if getattr(image, "shape", None) != (H, W, 3):
            raise ValueError(f"{name} must have shape ({H}, {W}, 3) to match the intrinsics, got "
                             f"{getattr(image, 'shape', type(image).__name__)}")
    for name, d in (("depth_t", depth_t), ("depth_t1", depth_t1)):
        if getattr(d, "shape", None) != (H, W):
            raise ValueError(f"{name} must have shape ({H}, {W}) to match the intrinsics, got "
                             f"{getattr(d, 'shape', type(d).__name__)}")
    if (T_world_camera_t is None) != (T_world_camera_t1 is None):
        raise ValueError("give both T_world_camera_t and T_world_camera_t1, or neither (static camera)")
    for name, value in (("fb_max_px", fb_max_px), ("max_depth_gap", max_depth_gap), ("max_flow_m", max_flow_m),
                        ("static_max_rgb", static_max_rgb), ("static_max_depth_m", static_max_depth_m)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be > 0, got {value}")
    if max_deviation_m is not None and not (np.isfinite(max_deviation_m) and max_deviation_m > 0):
        raise ValueError(f"max_deviation_m must be > 0 (or None: no local-consistency check), got {max_deviation_m}")
    if isinstance(static_radius_px, bool) or not isinstance(static_radius_px, int | np.integer) or static_radius_px < 0:
        raise ValueError(f"static_radius_px must be an int >= 0 (0: no static-point test), got {static_radius_px!r}")
    d0 = np.where(np.isfinite(depth_t) & (depth_t > 0), depth_t, 0.0).astype(np.float64)
    d1 = np.where(np.isfinite(depth_t1) & (depth_t1 > 0), depth_t1, 0.0).astype(np.float64)
    forward = optical_flow(rgb_t, rgb_t1, method)
    backward = optical_flow(rgb_t1, rgb_t, method)
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    target = np.stack([u + forward[..., 0], v + forward[..., 1]], axis=-1)
    back_at_target = cv2.remap(backward, target[..., 0], target[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
    consistent = _inside(target.reshape(-1, 2), H, W).reshape(H, W) & (
        np.linalg.norm(forward + back_at_target, axis=-1) <= fb_max_px)
    motion = np.where(consistent[..., None], 0.5 * (forward - back_at_target), forward)
    uv = np.stack([u + motion[..., 0], v + motion[..., 1]], axis=-1).reshape(-1, 2).astype(np.float64)

    # camera t+1 -> camera t (identity for a static camera)
    M = np.eye(4) if T_world_camera_t is None else (
        np.linalg.inv(np.asarray(T_world_camera_t, np.float64)) @ np.asarray(T_world_camera_t1, np.float64))
    X = unproject_depth(torch.from_numpy(d0), intrinsics).numpy().reshape(-1, 3)
    M_inv = np.linalg.inv(M)
    reference = X @ M_inv[2, :3] + M_inv[2, 3]  # X's depth seen from camera t+1
    z1, found = _surface_depth(d1, uv, reference, max_depth_gap)
    rays = np.concatenate([uv, np.ones((H * W, 1))], axis=1) @ intrinsics.K_inv.numpy().T
    Y = (rays * z1[:, None]) @ M[:3, :3].T + M[:3, 3]
    flow = (Y - X).reshape(H, W, 3)
    valid = (d0 > 0) & consistent & found.reshape(H, W) & (np.linalg.norm(flow, axis=-1) <= max_flow_m)
    if static_radius_px > 0:
        static = (d0 > 0) & _unchanged(rgb_t, rgb_t1, d1, X, reference, M_inv, intrinsics, static_radius_px,
                                       static_max_rgb, static_max_depth_m, max_depth_gap)
        flow = np.where(static[..., None], 0.0, flow)
        valid |= static
    if max_deviation_m is not None:
        valid &= _locally_consistent(flow, valid, d0, max_deviation_m, max_depth_gap)
    return np.where(valid[..., None], flow, 0.0).astype(np.float32), valid


#: neighbourhood radius of the local-consistency check (5x5) and the fewest same-surface neighbours it needs
_CONSISTENCY_RADIUS, _CONSISTENCY_MIN_NEIGHBOURS = 2, 3


def _locally_consistent(flow: np.ndarray, valid: np.ndarray, depth: np.ndarray, max_deviation: float,
                        max_depth_gap: float) -> np.ndarray:
    """``(H, W)`` bool: step 6 of the module doc for ``(H, W, 3)`` flow, ``(H, W)`` validity and frame t's depth
    (True where too few neighbours share the pixel's surface to judge)."""
    H, W = depth.shape
    r = _CONSISTENCY_RADIUS
    pad_flow = np.pad(np.where(valid[..., None], flow, np.nan), ((r, r), (r, r), (0, 0)), constant_values=np.nan)
    pad_depth = np.pad(depth, r, constant_values=0.0)
    neighbours = []
    for dv in range(-r, r + 1):
        for du in range(-r, r + 1):
            if du == 0 and dv == 0:
                continue
            window = (slice(r + dv, r + dv + H), slice(r + du, r + du + W))
            same = (pad_depth[window] > 0) & (np.abs(pad_depth[window] - depth) <= max_depth_gap)
            neighbours.append(np.where(same[..., None], pad_flow[window], np.nan))
    stack = np.stack(neighbours)  # (K, H, W, 3), NaN: not a valid same-surface neighbour
    count = np.isfinite(stack[..., 0]).sum(axis=0)
    enough = count >= _CONSISTENCY_MIN_NEIGHBOURS
    median = np.zeros_like(flow)
    if enough.any():
        median[enough] = np.nanmedian(stack[:, enough], axis=0)
    return ~enough | (np.linalg.norm(flow - median, axis=-1) <= max_deviation)


def _unchanged(rgb_t: np.ndarray, rgb_t1: np.ndarray, d1: np.ndarray, X: np.ndarray, reference: np.ndarray,
               M_inv: np.ndarray, intrinsics: CameraIntrinsics, radius: int, max_rgb: float, max_depth: float,
               max_depth_gap: float) -> np.ndarray:
    """``(H, W)`` bool: the static world explains the pixel's whole neighbourhood (step 5 of the module doc).

    ``X`` ``(H*W, 3)`` are frame t's points (camera t), ``reference`` ``(H*W,)`` their depths seen from camera
    t+1 and ``M_inv`` camera t -> camera t+1; frame t+1 is sampled where the static points project.
    """
    import cv2

    H, W = d1.shape
    P = X @ M_inv[:3, :3].T + M_inv[:3, 3]
    uvw = P @ intrinsics.K.numpy().T
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pixel = np.stack([u.ravel(), v.ravel()], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.where(uvw[:, 2:] > 1e-9, uvw[:, :2] / uvw[:, 2:], np.nan)
    # a pixel without depth at t (no point to move) is compared in place: its colour is still evidence
    uv = np.where(reference[:, None] > 0, uv, pixel)
    z1, found = _surface_depth(d1, uv, reference, max_depth_gap)
    maps = uv.reshape(H, W, 2).astype(np.float32)
    inside = _inside(uv, H, W).reshape(H, W)
    seen = cv2.remap(rgb_t1.astype(np.float32), maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    rgb_change = np.where(inside, np.abs(seen - rgb_t.astype(np.float32)).max(axis=-1), np.inf)
    depth_change = np.where(found, np.abs(z1 - reference), np.inf).reshape(H, W)
    # invalid depth at t is no evidence either way; any other unknown (outside, no surface) counts as changed
    depth_change = np.where(reference.reshape(H, W) > 0, depth_change, 0.0)
    change = np.maximum(rgb_change / max_rgb, depth_change / max_depth)
    change = np.where(np.isfinite(change), change, np.float32(1e3)).astype(np.float32)
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(change, kernel, borderType=cv2.BORDER_REPLICATE) <= 1.0


_OPTIONS = tuple(name for name, p in inspect.signature(estimate_scene_flow).parameters.items()
                 if p.kind is inspect.Parameter.KEYWORD_ONLY)


def flow_estimation_options(**options) -> dict:
    """The estimator's options with the defaults filled in (what an estimated episode's metadata records).

    Raises ``ValueError`` for an unknown option or method.
    """
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise ValueError(f"unknown flow-estimation option(s) {unknown}; the options are {list(_OPTIONS)}")
    parameters = inspect.signature(estimate_scene_flow).parameters
    resolved = {name: options.get(name, parameters[name].default) for name in _OPTIONS}
    if resolved["method"] not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {resolved['method']!r}")
    return resolved


def estimate_episode_flow(episode: Episode, **options) -> Episode:
    """A copy of ``episode`` whose ``flow``/``flow_valid`` are estimated from its RGB-D frames.

    ``options`` go to ``estimate_scene_flow`` (``method``, ``fb_max_px``,
    ``max_depth_gap``, ``max_flow_m``, the ``static_*`` test, ``max_deviation_m``); the metadata records
    ``"flow_source": "estimated"`` and ``"flow_estimation"``: every option,
    defaults included.
    """
    resolved = flow_estimation_options(**options)
    flows, valids = [], []
    for t in range(episode.num_steps):
        f, m = estimate_scene_flow(episode.rgb[t], episode.rgb[t + 1], episode.depth[t], episode.depth[t + 1],
                                   episode.intrinsics, episode.T_world_camera[t], episode.T_world_camera[t + 1],
                                   **resolved)
        flows.append(f)
        valids.append(m)
    metadata = {**episode.metadata, "flow_source": "estimated", "flow_estimation": resolved}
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


def evaluate_estimated_flow(episode: Episode, min_motion: float = 1e-3, estimated: Episode | None = None,
                            **options) -> dict:
    """End-point errors of estimated flow against ``episode``'s ground truth, on moving and static pixels.

    Moving pixels: ground truth valid with ``|f| > min_motion`` metres; static:
    valid and not moving. Both the estimate and the zero-flow baseline are
    scored on the pixels where the estimate is valid (``coverage`` is that
    share of the moving pixels, ``static_coverage`` of the static ones).

    Args:
        episode: an episode with ground-truth flow.
        min_motion: the moving threshold in metres.
        estimated: the estimate to score (default: ``estimate_episode_flow`` of ``episode`` with ``options``).

    Returns:
        ``{"epe_estimated_m", "epe_zero_flow_m", "coverage", "moving_pixels", "scored_moving",
        "epe_static_m", "static_coverage", "static_pixels", "scored_static"}``; the EPEs are NaN
        where nothing is scored.
    """
    if estimated is None:
        estimated = estimate_episode_flow(episode, **options)
    moving = episode.flow_valid & (np.linalg.norm(episode.flow, axis=-1) > min_motion)
    static = episode.flow_valid & ~moving
    scores = FlowErrors(min_motion).update(torch.from_numpy(estimated.flow).reshape(-1, 3),
                                           torch.from_numpy(episode.flow).reshape(-1, 3),
                                           torch.from_numpy(episode.flow_valid & estimated.flow_valid).reshape(-1))
    summary = scores.summary()
    scored, scored_static = summary["points_moving"], summary["points_static"]
    return {"epe_estimated_m": summary["epe_moving_m"], "epe_zero_flow_m": summary["zero_flow_epe_moving_m"],
            "coverage": scored / max(int(moving.sum()), 1), "moving_pixels": int(moving.sum()),
            "scored_moving": scored, "epe_static_m": summary["epe_static_m"],
            "static_coverage": scored_static / max(int(static.sum()), 1), "static_pixels": int(static.sum()),
            "scored_static": scored_static}

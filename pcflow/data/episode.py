"""One recorded episode: ``T`` actions, ``T + 1`` RGB-D frames, ``T`` scene flows.

This is the in-memory exchange format between simulators, the episode store
and the interop formats. Layouts (``H x W`` images, ``N`` bodies, ``A`` action dims):

==================  ========================  =========  =========================================
field               shape                     dtype      meaning
==================  ========================  =========  =========================================
rgb                 ``(T+1, H, W, 3)``        uint8      colour frames
depth               ``(T+1, H, W)``           float32    metres along the optical axis, 0 = invalid
segmentation        ``(T+1, H, W)``           int32      body id per pixel, -1 = none/unknown
flow                ``(T, H, W, 3)``          float32    scene flow of frame t's pixels, metres,
                                                         **camera frame of t**
flow_valid          ``(T, H, W)``             bool       pixels whose flow is known
actions             ``(T, A)``                float32    action taken between frame t and t+1
intrinsics          ``CameraIntrinsics``                 the camera (one per episode)
T_world_camera      ``(T+1, 4, 4)``           float64    camera-to-world pose per frame (OpenCV)
body_poses          ``(T+1, N, 4, 4)``        float64    body-to-world pose per frame, or ``None``
states              ``(T+1, S)``              float64    simulator state (oracle), or ``None``
metadata            ``dict``                             JSON-able: task, seed, version, body names
==================  ========================  =========  =========================================
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pcflow.camera import CameraIntrinsics

__all__ = ["Episode"]


def _check(name: str, value, shape: tuple, dtype) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"Episode.{name} must be a numpy array, got {type(value).__name__}")
    if value.ndim != len(shape) or any(s is not None and value.shape[i] != s for i, s in enumerate(shape)):
        pretty = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"Episode.{name} must have shape {pretty}, got {value.shape}")
    if value.dtype != dtype:
        raise ValueError(f"Episode.{name} must have dtype {np.dtype(dtype)}, got {value.dtype}")
    return value


@dataclass
class Episode:
    """A validated episode; see the module docstring for the layouts."""

    rgb: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    flow: np.ndarray
    flow_valid: np.ndarray
    actions: np.ndarray
    intrinsics: CameraIntrinsics
    T_world_camera: np.ndarray
    body_poses: np.ndarray | None = None
    states: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.intrinsics, CameraIntrinsics):
            raise ValueError(f"Episode.intrinsics must be a CameraIntrinsics, got {type(self.intrinsics).__name__}")
        H, W = self.intrinsics.height, self.intrinsics.width
        _check("actions", self.actions, (None, None), np.float32)
        T = self.actions.shape[0]
        if T < 1:
            raise ValueError("an Episode needs at least one action")
        _check("rgb", self.rgb, (T + 1, H, W, 3), np.uint8)
        _check("depth", self.depth, (T + 1, H, W), np.float32)
        _check("segmentation", self.segmentation, (T + 1, H, W), np.int32)
        _check("flow", self.flow, (T, H, W, 3), np.float32)
        _check("flow_valid", self.flow_valid, (T, H, W), np.bool_)
        _check("T_world_camera", self.T_world_camera, (T + 1, 4, 4), np.float64)
        if self.body_poses is not None:
            _check("body_poses", self.body_poses, (T + 1, None, 4, 4), np.float64)
        if self.states is not None:
            _check("states", self.states, (T + 1, None), np.float64)
        if not (np.isfinite(self.depth).all() and (self.depth >= 0).all()):
            raise ValueError("Episode.depth must be finite and >= 0 (0 = invalid)")
        if not isinstance(self.metadata, dict):
            raise ValueError(f"Episode.metadata must be a dict, got {type(self.metadata).__name__}")

    @property
    def num_steps(self) -> int:
        """``T``, the number of transitions."""
        return self.actions.shape[0]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]

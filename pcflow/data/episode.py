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

from pcflow._checks import check_rigid
from pcflow.geometry.camera import CameraIntrinsics

__all__ = ["Episode", "FIELDS", "field_layouts", "layout_mismatch", "trajectory_problem"]

#: The array fields of an episode, in storage order (``body_poses`` and ``states`` are optional).
FIELDS = ("rgb", "depth", "segmentation", "flow", "flow_valid", "actions", "T_world_camera", "body_poses", "states")
OPTIONAL_FIELDS = ("body_poses", "states")


def field_layouts(T: int, H: int, W: int) -> dict[str, tuple[tuple[int | None, ...], np.dtype]]:
    """``{field: (shape, dtype)}`` of an episode of ``T`` steps at ``H x W`` (``None``: any size).

    The one statement of the layout (the module docstring's table): the
    ``Episode`` checks, the episode store's completeness check and the
    paper-format reader all compare against it.
    """
    return {
        "rgb": ((T + 1, H, W, 3), np.dtype(np.uint8)),
        "depth": ((T + 1, H, W), np.dtype(np.float32)),
        "segmentation": ((T + 1, H, W), np.dtype(np.int32)),
        "flow": ((T, H, W, 3), np.dtype(np.float32)),
        "flow_valid": ((T, H, W), np.dtype(np.bool_)),
        "actions": ((T, None), np.dtype(np.float32)),
        "T_world_camera": ((T + 1, 4, 4), np.dtype(np.float64)),
        "body_poses": ((T + 1, None, 4, 4), np.dtype(np.float64)),
        "states": ((T + 1, None), np.dtype(np.float64)),
    }


def _pretty(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("?" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def layout_mismatch(name: str, shape: tuple[int, ...], dtype, expected: tuple[tuple[int | None, ...], np.dtype],
                    check_dtype: bool = True) -> str | None:
    """What is wrong with an array of ``shape`` / ``dtype`` against ``expected`` (a ``field_layouts``
    entry), as ``"name must have shape (4, 16, 16, 3), got (4, 16, 8, 3)"``; None when it matches."""
    want_shape, want_dtype = expected
    shape = tuple(int(s) for s in shape)
    if len(shape) != len(want_shape) or any(w is not None and s != w for s, w in zip(shape, want_shape)):
        return f"{name} must have shape {_pretty(want_shape)}, got {shape}"
    if check_dtype and np.dtype(dtype) != want_dtype:
        return f"{name} must have dtype {want_dtype}, got {np.dtype(dtype)}"
    return None


def trajectory_problem(actions: np.ndarray, T_world_camera: np.ndarray) -> str | None:
    """What is wrong with an episode's actions (must be finite) and camera poses (must be rigid, as
    ``check_rigid`` demands of every frame); None when both are fine. O(T)."""
    import torch


    bad = int((~np.isfinite(actions)).sum())
    if bad:
        return f"actions have {bad} NaN/inf values"
    try:
        check_rigid("T_world_camera", torch.from_numpy(np.ascontiguousarray(T_world_camera, dtype=np.float64)))
    except ValueError as e:
        return str(e)
    return None


def _check(name: str, value, expected: tuple[tuple[int | None, ...], np.dtype]) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ValueError(f"Episode.{name} must be a numpy array, got {type(value).__name__}")
    problem = layout_mismatch(f"Episode.{name}", value.shape, value.dtype, expected)
    if problem:
        raise ValueError(problem)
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
        if not isinstance(self.actions, np.ndarray):
            raise ValueError(f"Episode.actions must be a numpy array, got {type(self.actions).__name__}")
        T = self.actions.shape[0] if self.actions.ndim else 0
        layouts = field_layouts(T, H, W)
        _check("actions", self.actions, layouts["actions"])
        if T < 1:
            raise ValueError("an Episode needs at least one action")
        for name in FIELDS:
            value = getattr(self, name)
            if name != "actions" and not (name in OPTIONAL_FIELDS and value is None):
                _check(name, value, layouts[name])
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

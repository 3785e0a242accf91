"""A window of ``L`` consecutive transitions of one episode, as episode sources return it.

Every source (the zarr ``EpisodeStore``, the paper's
folder format ``PaperFormat``) reads windows through
one method, ``read_window(split, episode_id, start, length)``, so the torch
datasets work on either. A transition ``(t, t+1)`` is a window of length 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from pcflow.geometry.camera import CameraIntrinsics

__all__ = ["Window", "EpisodeSource", "check_window_range"]


@dataclass
class Window:
    """Frames ``start .. start+L`` and transitions ``start .. start+L-1`` of one episode.

    Attributes:
        rgb: ``(L+1, H, W, 3)`` uint8.
        depth: ``(L+1, H, W)`` float32 metres, 0 = invalid.
        flow: ``(L, H, W, 3)`` float32 metres, camera frame of each step's first frame.
        flow_valid: ``(L, H, W)`` bool.
        actions: ``(L, A)`` float32.
        T_world_camera: ``(L+1, 4, 4)`` float64 camera-to-world poses.
        intrinsics: the episode's camera.
        episode_id, start: where the window comes from.
        past_actions: ``(k, A)`` float32 the ``k`` actions before ``start``, oldest first, zeros before
            the episode's start (``previous_actions``); None when not asked for.
        previous_flow: ``(L, H, W, 3)`` float32 metres: for each transition ``t``, the ground-truth flow of
            transition ``t - 1`` carried onto frame ``t``'s pixels (``carried_flows``; zeros before the
            episode's start); None when not asked for.
    """

    rgb: np.ndarray
    depth: np.ndarray
    flow: np.ndarray
    flow_valid: np.ndarray
    actions: np.ndarray
    T_world_camera: np.ndarray
    intrinsics: CameraIntrinsics
    episode_id: str
    start: int
    past_actions: np.ndarray | None = None
    previous_flow: np.ndarray | None = None

    @property
    def length(self) -> int:
        return self.actions.shape[0]

    def without_first_step(self) -> Window:
        """The window from its second frame on (``L - 1`` transitions); loaded extras are not kept."""
        if self.length < 2:
            raise ValueError("a window of one transition has no step after its first")
        return Window(rgb=self.rgb[1:], depth=self.depth[1:], flow=self.flow[1:], flow_valid=self.flow_valid[1:],
                      actions=self.actions[1:], T_world_camera=self.T_world_camera[1:], intrinsics=self.intrinsics,
                      episode_id=self.episode_id, start=self.start + 1)



class EpisodeSource(Protocol):
    """What the datasets need from a data set on disk."""

    def episode_ids(self, split: str) -> list[str]: ...

    def num_steps(self, split: str, episode_id: str) -> int: ...

    def actions(self, split: str, episode_id: str) -> np.ndarray:
        """``(T, A)`` float32, the episode's actions (no frames are read)."""
        ...

    def metadata(self, split: str, episode_id: str) -> dict: ...

    def read_window(self, split: str, episode_id: str, start: int, length: int) -> Window: ...


def check_window_range(episode_id: str, num_steps: int, start: int, length: int) -> None:
    """Raise ``ValueError`` unless transitions ``start .. start+length-1`` exist."""
    if length < 1:
        raise ValueError(f"length must be >= 1, got {length}")
    if start < 0 or start + length > num_steps:
        raise ValueError(f"window start={start}, length={length} is outside episode {episode_id!r} "
                         f"of {num_steps} steps")

"""A batch of transitions ``(frame t, action t) -> frame t+1``, as datasets collate them."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pcflow._checks import check_tensor
from pcflow.geometry.frames import RGBDFrame

__all__ = ["TransitionBatch"]


@dataclass
class TransitionBatch:
    """``B`` transitions of one image size.

    Attributes:
        frame: frame t (rgb, depth, intrinsics, ``T_world_camera``).
        actions: ``(B, A)`` float32.
        flow: ``(B, 3, H, W)`` ground-truth (or estimated) scene flow of frame
            t's pixels, metres, camera frame of t.
        flow_valid: ``(B, 1, H, W)`` bool, where ``flow`` is known.
        next_frame: frame t+1.
        past_actions: ``(B, k, A)`` the ``k`` actions before ``actions``, oldest first (zeros before an
            episode's start), for models with an action history; None: not loaded.
    """

    frame: RGBDFrame
    actions: torch.Tensor
    flow: torch.Tensor
    flow_valid: torch.Tensor
    next_frame: RGBDFrame
    past_actions: torch.Tensor | None = None

    def __post_init__(self) -> None:
        B, H, W = self.frame.batch_size, self.frame.height, self.frame.width
        check_tensor("actions", self.actions, (B, None), floating=True)
        if self.past_actions is not None:
            check_tensor("past_actions", self.past_actions, (B, None, self.actions.shape[1]), floating=True)
        check_tensor("flow", self.flow, (B, 3, H, W), floating=True)
        check_tensor("flow_valid", self.flow_valid, (B, 1, H, W), dtypes=(torch.bool,))
        if (self.next_frame.batch_size, self.next_frame.height, self.next_frame.width) != (B, H, W):
            raise ValueError("next_frame must have the batch size and image size of frame")

    @property
    def batch_size(self) -> int:
        return self.frame.batch_size

    def __getitem__(self, index) -> TransitionBatch:
        """Transitions by int, slice or index tensor (stays batched, as :meth:`RGBDFrame.__getitem__`)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return TransitionBatch(self.frame[index], self.actions[index], self.flow[index], self.flow_valid[index],
                               self.next_frame[index],
                               None if self.past_actions is None else self.past_actions[index])

    def to(self, device) -> TransitionBatch:
        return TransitionBatch(self.frame.to(device), self.actions.to(device), self.flow.to(device),
                               self.flow_valid.to(device), self.next_frame.to(device),
                               None if self.past_actions is None else self.past_actions.to(device))

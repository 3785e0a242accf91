"""A batch of transitions ``(frame t, action t) -> frame t+1``, as datasets collate them."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pcflow._checks import check_tensor
from pcflow.geometry.frames import RGBDFrame, crop_images

__all__ = ["TransitionBatch", "require_previous_flow"]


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
        previous_flow: ``(B, 3, H, W)`` metres, the previous step's flow on frame t's pixels (zeros at an
            episode's start; ``carried_flows``), for a stage 1 with
            ``use_previous_flow``; None: not loaded.
    """

    frame: RGBDFrame
    actions: torch.Tensor
    flow: torch.Tensor
    flow_valid: torch.Tensor
    next_frame: RGBDFrame
    past_actions: torch.Tensor | None = None
    previous_flow: torch.Tensor | None = None

    def __post_init__(self) -> None:
        B, H, W = self.frame.batch_size, self.frame.height, self.frame.width
        check_tensor("actions", self.actions, (B, None), floating=True)
        if self.past_actions is not None:
            check_tensor("past_actions", self.past_actions, (B, None, self.actions.shape[1]), floating=True)
        check_tensor("flow", self.flow, (B, 3, H, W), floating=True)
        if self.previous_flow is not None:
            check_tensor("previous_flow", self.previous_flow, (B, 3, H, W), floating=True)
        check_tensor("flow_valid", self.flow_valid, (B, 1, H, W), dtypes=(torch.bool,))
        if (self.next_frame.batch_size, self.next_frame.height, self.next_frame.width) != (B, H, W):
            raise ValueError("next_frame must have the batch size and image size of frame")

    @property
    def batch_size(self) -> int:
        return self.frame.batch_size

    def __getitem__(self, index) -> TransitionBatch:
        """Transitions by int, slice or index tensor (stays batched, as ``RGBDFrame.__getitem__``)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return TransitionBatch(self.frame[index], self.actions[index], self.flow[index], self.flow_valid[index],
                               self.next_frame[index], *(None if extra is None else extra[index]
                                                         for extra in (self.past_actions, self.previous_flow)))

    def crop(self, left, top, width: int, height: int) -> TransitionBatch:
        """Each transition cut to its own ``width x height`` box at column ``left[i]``, row ``top[i]``:
        both frames (``RGBDFrame.crop``), the flow, its mask and the previous flow alike."""
        def cut(images: torch.Tensor | None) -> torch.Tensor | None:
            return None if images is None else crop_images(images, left, top, width, height)
        return TransitionBatch(self.frame.crop(left, top, width, height), self.actions, cut(self.flow),
                               cut(self.flow_valid), self.next_frame.crop(left, top, width, height),
                               self.past_actions, cut(self.previous_flow))

    def to(self, device) -> TransitionBatch:
        return TransitionBatch(self.frame.to(device), self.actions.to(device), self.flow.to(device),
                               self.flow_valid.to(device), self.next_frame.to(device),
                               *(None if extra is None else extra.to(device)
                                 for extra in (self.past_actions, self.previous_flow)))


def require_previous_flow(previous_flow: torch.Tensor | None, use_previous_flow: bool, who: str) -> None:
    """Refuse a training batch without ``previous_flow`` for a network that reads it (zeros would silently
    stand in for every previous step's motion). ``who`` names the network in the message."""
    if use_previous_flow and previous_flow is None:
        raise ValueError(f"this {who} reads the previous step's flow, but the batch has no previous_flow: load "
                         "the data with TransitionDataset(..., previous_flow=True) (or WindowDataset)")

"""Driving a trained model step by step from an imagined state: the core of ``pcflow dream``.

A ``Dreamer`` starts from one frame (a stored frame, a simulator's render) and, for each action
it is given, predicts the next frame from the frame it imagined last, never from the truth: a world
model's predicted next frame and depth, or, for a stage 1 trained alone, frame t's points moved by
their predicted flow (the depth z-buffered, the colours carried along, as stage 1 rolls out on its own
in evaluation). It keeps what the model reads besides the frame (the previous actions, the previous
step's flow carried onto the new pixels) and every step, so a step can be undone::

    dreamer = Dreamer(WorldModel.from_pretrained("push64"), frame, seed=0)
    step = dreamer.step([0.02, 0.0])           # metres, the robot's units
    step.frame.rgb, step.flow                  # the imagined frame t+1, the flow that moved frame t
    dreamer.undo(); dreamer.reset()

Every step of the same seed gives the same sample: step ``i`` samples with ``seed + i``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from backbones import FlowBackbone
from pcflow.geometry.depth import carry_colors, carry_flow, geometric_next_depth
from pcflow.geometry.frames import RGBDFrame

__all__ = ["DreamStep", "Dreamer"]


@dataclass
class DreamStep:
    """One imagined step.

    Attributes:
        action: ``(A,)`` float32, the robot's units.
        frame: the imagined frame t+1 (batch of 1).
        flow: ``(1, 3, H, W)`` metres, camera frame of t: the flow the model predicted on frame t.
        seconds: the step's wall time (the model's prediction and the next frame).
    """

    action: np.ndarray
    frame: RGBDFrame
    flow: torch.Tensor
    seconds: float


class Dreamer:
    """Roll ``model`` (a ``WorldModel`` or a ``backbones.FlowBackbone``) forward from ``frame``.

    Args:
        model: a world model, or stage 1 trained alone.
        frame: the starting frame, batch of 1.
        seed: the sampling noise of a world model (step ``i`` uses ``seed + i``).
        num_inference_steps: a world model's sampler steps (None: its own).
        past_actions: ``(k, A)`` the actions before the first step, oldest first, for a model with action
            history (None: zeros, at rest).
        previous_flow: ``(1, 3, H, W)`` the motion before the first step on ``frame``'s pixels, for a stage 1
            that reads the previous step's flow (None: zeros, still).
        action_bounds: ``(low, high)`` of the actions, for a model that records none (one built in code; a
            trained model records those of its data).
    """

    def __init__(self, model, frame: RGBDFrame, seed: int = 0, num_inference_steps: int | None = None,
                 past_actions: np.ndarray | None = None, previous_flow: torch.Tensor | None = None,
                 action_bounds: tuple | None = None) -> None:
        if frame.batch_size != 1:
            raise ValueError(f"a dream starts from one frame, got a batch of {frame.batch_size}")
        self.model = model.eval()
        self.stage1_only = isinstance(model, FlowBackbone)
        self.seed = seed
        self.num_inference_steps = num_inference_steps
        config = model.config
        self.action_dim, self.history = int(config.action_dim), int(config.action_history)
        self.reads_previous_flow = bool(config.use_previous_flow if self.stage1_only else model.reads_previous_flow)
        start_actions = np.zeros((self.history, self.action_dim), np.float32)
        if past_actions is not None and self.history:
            start_actions = np.asarray(past_actions, np.float32).reshape(-1, self.action_dim)[-self.history:]
        self.start = frame
        self._start_actions = start_actions
        self._start_flow = previous_flow
        self.steps: list[DreamStep] = []
        recorded = (config.action_low, config.action_high)
        bounds = recorded if recorded[0] is not None and recorded[1] is not None else action_bounds
        if bounds is None:
            raise ValueError("the model records no action bounds (it was not trained on data): pass action_bounds")
        self.action_low, self.action_high = (np.asarray(b, np.float32).reshape(self.action_dim) for b in bounds)

    @property
    def frame(self) -> RGBDFrame:
        """The frame the next step starts from: the last imagined one (the start frame before any step)."""
        return self.steps[-1].frame if self.steps else self.start

    def _past_actions(self) -> torch.Tensor | None:
        if not self.history:
            return None
        taken = np.asarray([s.action for s in self.steps], np.float32).reshape(-1, self.action_dim)
        past = np.concatenate([self._start_actions, taken])
        return torch.from_numpy(past[len(past) - self.history:])[None]

    def _previous_flow(self) -> torch.Tensor | None:
        if not self.reads_previous_flow:
            return None
        if not self.steps:
            return self._start_flow
        before = (self.steps[-2].frame if len(self.steps) > 1 else self.start).to_points()
        return carry_flow(before, before.sample_image(self.steps[-1].flow))

    def step(self, action) -> DreamStep:
        """Imagine the step ``action`` (``(A,)``, the robot's units) takes from ``frame``."""
        action = np.asarray(action, np.float32).reshape(-1)
        if action.shape != (self.action_dim,) or not np.isfinite(action).all():
            raise ValueError(f"action must be {self.action_dim} finite numbers (the robot's units), got {action}")
        frame, actions = self.frame, torch.from_numpy(action)[None]
        start = time.perf_counter()
        with torch.no_grad():
            if self.stage1_only:
                points = frame.to_points()
                prediction = self.model(frame, actions, points, past_actions=self._past_actions(),
                                        previous_flow=self._previous_flow())
                flow = prediction.image
                imagined = RGBDFrame(carry_colors(points, prediction.flow, frame.rgb),
                                     geometric_next_depth(frame, points, prediction.flow),
                                     frame.intrinsics, frame.T_world_camera)
            else:
                next_rgb, flow, next_depth = self.model.predict(
                    frame, actions, seed=self.seed + len(self.steps), num_inference_steps=self.num_inference_steps,
                    past_actions=self._past_actions(), previous_flow=self._previous_flow())
                imagined = RGBDFrame(next_rgb.clamp(0, 1), next_depth, frame.intrinsics, frame.T_world_camera)
        step = DreamStep(action=action, frame=imagined, flow=flow, seconds=time.perf_counter() - start)
        self.steps.append(step)
        return step

    def undo(self) -> DreamStep | None:
        """Drop the last step (None when there is none); the next step starts from the frame before it."""
        return self.steps.pop() if self.steps else None

    def reset(self) -> None:
        """Back to the start frame."""
        self.steps.clear()

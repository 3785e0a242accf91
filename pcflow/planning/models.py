"""The models a planner imagines with, behind one interface.

``model.predict_batch(observation, actions (N, T, A), body_ids) -> Imagination``
returns what the costs need for each of ``N`` action sequences:

* ``SimulatorModel`` -- the simulator itself (VP2's oracle row): restore
  the state, step each sequence, read the true body positions (and render if a
  pixel cost asks for frames).
* ``WorldModelPixels`` -- any trained ``WorldModel``
  variant: batched autoregressive diffusion rollouts -> predicted frames.
* ``FlowAdvection`` -- stage 1 only (no diffusion): the current point
  cloud is advected by the backbone's predicted per-point flow, step after
  step, re-rendered with a z-buffer as the next input frame; the tracked points
  give per-body centroids for the 3-D cost.

Random actions (the floor) need no model: see ``pcflow.planning.runner.RandomController``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from pcflow._checks import check_int
from pcflow.data.actions import previous_actions, push_action
from pcflow.geometry.flow import fit_segment_motion
from pcflow.geometry.frames import RGBDFrame
from pcflow.geometry.points import PointCloud
from pcflow.geometry.splat import fill_from_background, splat_zbuffer
from pcflow.planning.goals import Observation, to_rgbd
from pcflow.sim import body_poses

__all__ = ["FlowAdvection", "Imagination", "PlanningModel", "SimulatorModel", "WorldModelPixels"]

@dataclass
class Imagination:
    """Predicted futures of ``N`` action sequences over ``T`` steps.

    Attributes:
        rgb: ``(N, T, 3, H, W)`` frames in ``[0, 1]``, or None.
        bodies: ``(N, T, K, 3)`` world positions of the tracked bodies, or None.
        body_reference: ``"pose"``: true body origins (compare with
            ``Goal.body_positions``); ``"points"``: centroids of the bodies' points
            (compare with ``Goal.body_centroids``).
        body_visible: ``(K,)`` bool, the bodies the model could track (a body no
            point of the current frame shows cannot be followed).
        points: ``(N, T, P, 3)`` world positions of the tracked points of the current frame, or None.
        point_labels: ``(P,)`` the segmentation label (body id, -1 none) of each tracked point, or None.
    """

    rgb: torch.Tensor | None = None
    bodies: torch.Tensor | None = None
    body_reference: Literal["pose", "points"] = "pose"
    body_visible: np.ndarray | None = None
    points: torch.Tensor | None = None
    point_labels: torch.Tensor | None = None


class PlanningModel:
    """Interface: ``outputs`` it can produce, ``reset(seed)``, ``predict_batch``."""

    #: what ``predict_batch`` can return
    outputs: frozenset[str] = frozenset()
    name: str = "model"

    def reset(self, seed: int) -> None:
        """Reseed any sampling noise (at every episode start)."""

    def predict_batch(self, observation: Observation, actions: np.ndarray, body_ids: np.ndarray,
                      outputs: frozenset[str]) -> Imagination:
        """Imagine ``actions`` ``(N, T, A)`` from ``observation``; ``outputs`` from ``outputs``."""
        raise NotImplementedError

    def check(self, actions: np.ndarray, action_dim: int, outputs: frozenset[str]) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim != 3 or actions.shape[2] != action_dim or 0 in actions.shape:
            raise ValueError(f"actions must have shape (N, T, {action_dim}), got {actions.shape}")
        missing = sorted(set(outputs) - self.outputs)
        if missing:
            raise ValueError(f"{self.name} cannot predict {missing}; it predicts {sorted(self.outputs)}")
        return actions


class SimulatorModel(PlanningModel):
    """The simulator as its own model: exact futures, the planning upper bound.

    It steps the live environment and restores its state afterwards (exactly:
    ``set_state`` includes the solver warm start).
    """

    outputs = frozenset({"rgb", "bodies"})
    name = "simulator"

    def __init__(self, env) -> None:
        self.env = env

    def predict_batch(self, observation, actions, body_ids, outputs) -> Imagination:

        env = self.env
        actions = self.check(actions, env.action_dim, outputs)
        N, T, _ = actions.shape
        bodies = np.empty((N, T, len(body_ids), 3))
        frames = []
        current = env.get_state()
        try:
            for n in range(N):
                env.set_state(observation.state)
                for t in range(T):
                    env.step(actions[n, t])
                    bodies[n, t] = body_poses(env.data)[body_ids, :3, 3]
                    if "rgb" in outputs:
                        frames.append(to_rgbd(env.render()).rgb[0])
        finally:
            env.set_state(current)
        rgb = torch.stack(frames).reshape(N, T, *frames[0].shape) if frames else None
        return Imagination(rgb=rgb, bodies=torch.from_numpy(bodies).float() if "bodies" in outputs else None,
                           body_reference="pose", body_visible=np.ones(len(body_ids), dtype=bool))


def _expand(frame: RGBDFrame, n: int) -> RGBDFrame:
    return RGBDFrame(frame.rgb.expand(n, -1, -1, -1), frame.depth.expand(n, -1, -1, -1), frame.intrinsics,
                     frame.T_world_camera.expand(n, 4, 4))


def _history(observation: Observation, action_history: int, action_dim: int, n: int,
             device: torch.device) -> torch.Tensor:
    """``(n, k, A)`` the last ``k`` executed actions of ``observation`` (zeros before the episode's start),
    the history every imagined sequence starts from."""
    executed = observation.past_actions
    if executed is None:
        executed = np.zeros((0, action_dim), dtype=np.float32)
    past = previous_actions(np.asarray(executed, dtype=np.float32), len(executed), action_history)
    return torch.from_numpy(past).to(device).expand(n, -1, -1)


def _previous_flow(observation: Observation, frame: RGBDFrame, n: int) -> torch.Tensor:
    """``(n, 3, H, W)`` the observed previous step's flow every imagined sequence starts from (zeros: none)."""
    if observation.previous_flow is None:
        return frame.depth.new_zeros(n, 3, frame.height, frame.width)
    flow = np.asarray(observation.previous_flow, dtype=np.float32)
    if flow.shape != (frame.height, frame.width, 3):
        raise ValueError(f"Observation.previous_flow must have shape ({frame.height}, {frame.width}, 3) "
                         f"(the frame's pixels, metres), got {flow.shape}")
    if not np.isfinite(flow).all():
        raise ValueError("Observation.previous_flow has non-finite values")
    flow = torch.from_numpy(flow).permute(2, 0, 1)
    return flow.to(frame.depth).expand(n, -1, -1, -1)


def _chunks(total: int, size: int):
    for start in range(0, total, size):
        yield slice(start, min(start + size, total))


class WorldModelPixels(PlanningModel):
    """A trained world model's batched diffusion rollouts (pixel costs).

    Args:
        model: a ``WorldModel`` (any variant but ``gtflow``, which needs true flow).
        num_inference_steps: sampler steps per predicted frame (the CPU preset uses few).
        scheduler: ``"ddim"`` (few steps) or ``"pndm"``.
        batch_size: sequences per model call (memory bound).
    """

    outputs = frozenset({"rgb"})

    def __init__(self, model, num_inference_steps: int = 4, scheduler: str = "ddim", batch_size: int = 64) -> None:
        if model.spec.gt_flow:
            raise ValueError(f"the {model.variant} world model needs ground-truth future flow, which planning "
                             "does not have")
        batch_size = check_int("batch_size", batch_size)
        self.model = model.eval()
        self.num_inference_steps = num_inference_steps
        self.scheduler = scheduler
        self.batch_size = batch_size
        self.name = f"{model.variant}"
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.generator = torch.Generator(device=self.model.device).manual_seed(int(seed))

    def predict_batch(self, observation, actions, body_ids, outputs) -> Imagination:
        actions = self.check(actions, self.model.config.action_dim, outputs)
        frame = to_rgbd(observation.frame).to(self.model.device)
        actions_t = torch.from_numpy(actions).to(self.model.device)
        config = self.model.config
        rgb = []
        for part in _chunks(len(actions), self.batch_size):
            chunk = actions_t[part]
            past = _history(observation, config.action_history, config.action_dim, len(chunk), self.model.device)
            rollout = self.model.rollout(_expand(frame, len(chunk)), chunk, generator=self.generator,
                                         num_inference_steps=self.num_inference_steps, scheduler=self.scheduler,
                                         past_actions=past, previous_flow=_previous_flow(observation, frame, len(chunk)))
            rgb.append(rollout.rgb.cpu())
        return Imagination(rgb=torch.cat(rgb))


def _pixels(positions: torch.Tensor, K: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """``(P,)`` flat index of the pixel each camera-frame point projects to, clamped into the image."""
    z = positions[:, 2].clamp_min(1e-6)
    u = torch.round(K[0, 0] * positions[:, 0] / z + K[0, 2]).clamp(0, width - 1).long()
    v = torch.round(K[1, 1] * positions[:, 1] / z + K[1, 2]).clamp(0, height - 1).long()
    return v * width + u


class FlowAdvection(PlanningModel):
    """Stage 1 only: advect the observed point cloud by predicted flow (the 3-D cost's model).

    Each step, the backbone predicts flow for the *tracked* points (those of the
    current frame, moved by all flow so far) on a frame re-rendered from them
    with a z-buffer. The tracked points of each body (by the current frame's
    segmentation) give the body centroids.

    Two corrections keep a learned flow from falling apart over a horizon
    (measured in docs/notes/2026-12-15-visual-planning.md): each body's predicted
    flow is replaced by the rigid motion that fits it best
    (``fit_segment_motion``), so bodies stay whole and the
    static scene stays put; and the surface a moved body uncovers is filled
    from the background side (``fill_from_background``)
    instead of keeping the body's old colour there, which the next step would
    read as a second body. Without either, pixels nothing lands on keep the
    previous frame's colour and depth.

    Args:
        backbone: a ``FlowBackbone`` (e.g. a world model's ``.backbone``).
        batch_size: sequences per backbone call.
        rigid_bodies: fit each segmented body's flow with one rigid motion per step.
        fill_uncovered: fill uncovered pixels from the background side.
    """

    outputs = frozenset({"rgb", "bodies", "points"})

    def __init__(self, backbone, batch_size: int = 64, name: str = "flow", rigid_bodies: bool = True,
                 fill_uncovered: bool = True) -> None:
        if backbone is None:
            raise ValueError("FlowAdvection needs a flow backbone (the vanilla world model has no stage 1)")
        batch_size = check_int("batch_size", batch_size)
        # channels-last convolutions run stage 1's inference faster on CPU (1.24x a planning step,
        # docs/benchmarks.md "Planning"); they slow training down, so the backbones do not use them themselves
        self.backbone = backbone.eval().to(memory_format=torch.channels_last)
        self.batch_size = batch_size
        self.name = name
        self.rigid_bodies = bool(rigid_bodies)
        self.fill_uncovered = bool(fill_uncovered)

    @torch.no_grad()
    def predict_batch(self, observation, actions, body_ids, outputs) -> Imagination:
        actions = self.check(actions, self.backbone.config.action_dim, outputs)
        device = next(self.backbone.parameters()).device
        frame0 = to_rgbd(observation.frame).to(device)
        cloud0 = frame0.to_points()
        labels = torch.from_numpy(observation.frame.segmentation.reshape(-1)).to(device)[cloud0.pixel_idx]
        members = [labels == int(body) for body in body_ids]
        body_labels, body_index = torch.unique(labels, return_inverse=True)
        valid0 = frame0.depth > 0
        visible = np.array([bool(m.any()) for m in members])
        T_wc = frame0.T_world_camera[0]
        K = frame0.K[0]
        H, W, P = frame0.height, frame0.width, cloud0.num_points
        actions_t = torch.from_numpy(actions).to(device)
        rgb_out, body_out, points_out = [], [], []
        for part in _chunks(len(actions), self.batch_size):
            n = part.stop - part.start
            frame = _expand(frame0, n)
            positions = cloud0.positions.repeat(n, 1)
            colors = cloud0.attributes["colors"].repeat(n, 1)
            batch_idx = torch.arange(n, device=device).repeat_interleave(P)
            pixel_idx = cloud0.pixel_idx.repeat(n)
            frames, bodies, tracks = [], [], []
            config = self.backbone.config
            history = _history(observation, config.action_history, config.action_dim, n, device)
            previous_flow = _previous_flow(observation, frame0, n)
            for t in range(actions.shape[1]):
                points = PointCloud(positions, batch_idx, n, pixel_idx=pixel_idx, image_size=(H, W),
                                    intrinsics=frame.intrinsics, T_world_camera=frame.T_world_camera)
                flow = self.backbone(frame, actions_t[part, t], points, past_actions=history,
                                     previous_flow=previous_flow).flow
                history = push_action(history, actions_t[part, t])
                if self.rigid_bodies:
                    segment = batch_idx * len(body_labels) + body_index.repeat(n)
                    flow = fit_segment_motion(positions, flow, segment, n * len(body_labels))
                positions = positions + flow
                # each tracked point carries its colour and, as the next step's previous flow, its motion
                carried, hit, depth = splat_zbuffer(positions, torch.cat([colors, flow.to(colors)], 1), batch_idx, n,
                                                    frame.intrinsics)
                image, previous_flow = carried[:, :3], torch.where(hit, carried[:, 3:], 0.0)
                if self.fill_uncovered:
                    image, depth, hit = fill_from_background(image, depth, hit, valid0.expand(n, -1, -1, -1))
                frame = RGBDFrame(torch.where(hit, image, frame.rgb), torch.where(hit, depth, frame.depth),
                                  frame.intrinsics, frame.T_world_camera)
                pixel_idx = _pixels(positions, K, H, W)
                world = (positions @ T_wc[:3, :3].T + T_wc[:3, 3]).view(n, P, 3)
                bodies.append(torch.stack([world[:, m].mean(1) if m.any() else torch.zeros(n, 3, device=device)
                                           for m in members], 1))
                frames.append(frame.rgb)
                if "points" in outputs:
                    tracks.append(world.cpu())
            rgb_out.append(torch.stack(frames, 1).cpu())
            body_out.append(torch.stack(bodies, 1).cpu())
            if "points" in outputs:
                points_out.append(torch.stack(tracks, 1))
        return Imagination(rgb=torch.cat(rgb_out) if "rgb" in outputs else None,
                           bodies=torch.cat(body_out) if "bodies" in outputs else None,
                           body_reference="points", body_visible=visible,
                           points=torch.cat(points_out) if "points" in outputs else None,
                           point_labels=labels.cpu() if "points" in outputs else None)

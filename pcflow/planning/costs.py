"""Planning costs on imagined futures: VP2's pixel MSE, and 3-D costs on predicted scene flow.

Every cost maps an ``Imagination`` of ``N``
sequences to ``(N,)`` costs, averaged over the ``T`` imagined steps (so
sequences that get there sooner cost less, as VP2 sums over its horizon).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import torch

from pcflow.planning.goals import Goal
from pcflow.planning.models import Imagination
from pcflow.registry import Registry

__all__ = ["COSTS", "BodyCost", "BodyCostConfig", "Cost", "CostConfig", "CostName", "PixelCost", "PixelCostConfig"]


class Cost:
    """Interface: ``requires`` (an ``Imagination`` field) and ``__call__(imagination) -> (N,)``."""

    requires: frozenset[str] = frozenset()

    def __init__(self, goal: Goal) -> None:
        self.goal = goal

    def __call__(self, imagination: Imagination) -> np.ndarray:
        raise NotImplementedError


class PixelCost(Cost):
    """VP2's cost: mean squared error of every predicted frame to the goal image."""

    requires = frozenset({"rgb"})

    def __call__(self, imagination: Imagination) -> np.ndarray:
        rgb = imagination.rgb
        if rgb is None or rgb.ndim != 5 or rgb.shape[2:] != self.goal.rgb.shape:
            shape = None if rgb is None else tuple(rgb.shape)
            raise ValueError(f"pixel cost needs (N, T, {tuple(self.goal.rgb.shape)}) frames, got {shape}")
        error = (rgb.float() - self.goal.rgb.to(rgb.device).float()).square()
        return error.mean(dim=(1, 2, 3, 4)).double().cpu().numpy()


class BodyCost(Cost):
    """Segmentation-aware 3-D cost on the tracked bodies (the goal objects, then the effector).

    Object term: ``sum_k w_k |b_k(t) - g_k|``, with ``b_k`` the object's
    predicted position (true pose for the simulator, the centroid of its
    advected points for a flow model) and ``g_k`` the matching goal
    (``Goal.body_positions`` or ``Goal.body_centroids``).

    Effector term (weight ``w_e``), needed because no short sampled sequence
    moves an object while the effector is far from it, so the object term is
    flat there. It draws the effector to where it engages the tracked object
    ``j`` furthest from its goal, where that object is now (per sample and
    step): for pushing (``Goal.push_offset`` set), the planar distance to the
    pre-push point ``b_j - push_offset * unit(g_j - b_j)`` behind it; otherwise
    the distance to its place beside the object in the goal configuration,
    carried along with the object: ``b_j + (g_e - g_j)`` (drawer: the gap
    behind the handle bar of the drawer as it is). The place itself, ``g_e``,
    would not do: for a drawer still to be opened it lies in front of the
    handle, and an effector parked there never hooks it. Costs are averaged
    over the imagined steps; bodies the model could not track, or the goal
    does not show, are left out.
    """

    requires = frozenset({"bodies"})

    def __call__(self, imagination: Imagination) -> np.ndarray:
        bodies = imagination.bodies
        K = len(self.goal.body_ids)
        if bodies is None or bodies.ndim != 4 or bodies.shape[2:] != (K, 3):
            shape = None if bodies is None else tuple(bodies.shape)
            raise ValueError(f"body cost needs (N, T, {K}, 3) body positions, got {shape}")
        target = self.goal.body_positions if imagination.body_reference == "pose" else self.goal.body_centroids
        use = np.isfinite(target).all(axis=1)
        if imagination.body_visible is not None:
            use &= imagination.body_visible
        if not use[:-1].any():
            raise ValueError("no goal object is visible in both the current frame and the goal")
        weights = torch.from_numpy(np.where(use, self.goal.body_weights, 0.0))
        target = torch.from_numpy(np.nan_to_num(target))
        bodies = bodies.double()
        objects, effector = bodies[:, :, :-1], bodies[:, :, -1]
        gap = target[:-1] - objects  # (N, T, K-1, 3)
        distance = gap.norm(dim=-1)
        cost = (distance * weights[:-1]).sum(-1)
        # the effector engages the tracked object furthest from its goal, per sample and step
        j = torch.where(torch.from_numpy(use[:-1]), distance, -1.0).argmax(-1)
        pick = j[..., None, None].expand(-1, -1, 1, 3)
        obj = objects.gather(2, pick)[:, :, 0]
        if self.goal.push_offset is not None:
            direction = gap.gather(2, pick)[:, :, 0, :2]
            pre_push = obj[..., :2] - self.goal.push_offset * direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            reach = (effector[..., :2] - pre_push).norm(dim=-1)
        else:
            # the effector's goal place beside object j, carried along with the object: where it
            # engages the object now (drawer: in the handle gap of the drawer as it is, not as it
            # will be at its goal, which is in front of the handle while the drawer is still to open)
            place = obj + (target[-1] - target[:-1][j])
            reach = (effector - place).norm(dim=-1)
        return (cost + weights[-1] * reach).mean(-1).numpy()


#: name -> cost config class; ``COSTS.build(name, goal)`` makes the cost toward ``goal``
COSTS: Registry[CostConfig] = Registry("cost")


@dataclass(frozen=True)
class CostConfig:
    """A cost's options (none yet for the built-in ones); ``build`` makes the cost toward a goal."""

    name: ClassVar[str] = ""
    PRESETS: ClassVar[dict[str, dict]] = {}

    def build(self, goal: Goal) -> Cost:
        raise NotImplementedError(f"{type(self).__name__} must implement build()")


@COSTS.register("pixel")
@dataclass(frozen=True)
class PixelCostConfig(CostConfig):
    """``pixel``: VP2's MSE of the predicted frames to the goal image (``PixelCost``)."""

    def build(self, goal: Goal) -> PixelCost:
        return PixelCost(goal)


@COSTS.register("flow")
@dataclass(frozen=True)
class BodyCostConfig(CostConfig):
    """``flow``: the 3-D per-body cost (``BodyCost``) on the bodies a flow model tracks by advecting
    their points (or the simulator's true poses)."""

    def build(self, goal: Goal) -> BodyCost:
        return BodyCost(goal)


#: the cost names, for config fields (tyro offers them as choices)
CostName = Literal[tuple(COSTS)]  # type: ignore[valid-type]

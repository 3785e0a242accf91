"""Action normalisation: the API speaks the robot's units, the networks see ``[-1, 1]``.

Robot actions come in physical units (push: metres of effector motion, at
most +-0.03). Fed raw, a freshly initialised action MLP barely distinguishes
an action from no action (its output changes by ~3 % between ``a`` and ``0``;
mapped to ``[-1, 1]``, by ~100 %), and stage 1 sat on a loss plateau for
~1000 steps because of it. So every model maps actions affinely from
``[low, high]`` to ``[-1, 1]`` *inside* (as diffusion-policy does with
min/max, and LeRobot with dataset statistics): the bounds are part of the
model's config, saved in its checkpoint, and callers (``predict``,
``rollout``, planners) always pass actions in the robot's units.

Where the bounds come from (``action_bounds``):

* ``"bounds"``: the task's own action bounds, recorded by ``pcflow collect``
  in every episode's metadata (``action_low`` / ``action_high``); data sets
  without them (e.g. the paper format) fall back to the training actions'
  min/max;
* ``"data"``: the min/max of the training split's actions;
* ``"none"``: no normalisation (actions reach the networks raw, as in the
  official FlowDreamer code; checkpoints written before normalisation existed
  load this way).

Action history (``action_history = k`` in a backbone's or world model's
config): each prediction also sees the ``k`` actions before its own, oldest
first, zeros before an episode's start (``previous_actions``). A robosuite
arm under OSC carries its velocity from one step into the next, so one frame
and its action do not fix the arm's motion (measured on ``robosuite-push``:
a linear fit of the end-effector's step from the action explains 79 % of its
variance, 89 % with the previous action too); the previous actions stand in
for that velocity. Rollouts and planners move the history along
(``push_action``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch

from pcflow._checks import check_tensor

__all__ = ["ACTION_NORMALIZATION", "action_bounds", "check_action_bounds", "normalize_actions", "network_actions",
           "previous_actions", "push_action", "require_past_actions"]

ACTION_NORMALIZATION = ("bounds", "data", "none")

#: An action axis that never varies in the data (min == max) is centred but not scaled: a half-width
#: of 1 (a tiny one would blow any other value on that axis, e.g. a planner's sample, up to huge inputs).
_CONSTANT_AXIS_HALF_RANGE = 1.0


def check_action_bounds(low: Sequence[float] | None, high: Sequence[float] | None,
                        action_dim: int) -> tuple[tuple[float, ...], tuple[float, ...]] | tuple[None, None]:
    """Validate ``(low, high)`` for ``action_dim``-d actions; returns them as tuples of floats (or ``(None, None)``)."""
    if low is None and high is None:
        return None, None
    if low is None or high is None:
        raise ValueError("action_low and action_high must be given together (or both None: raw actions)")
    low, high = tuple(float(v) for v in low), tuple(float(v) for v in high)
    if len(low) != action_dim or len(high) != action_dim:
        raise ValueError(f"action_low and action_high must have action_dim = {action_dim} entries, "
                         f"got {len(low)} and {len(high)}")
    if not all(math.isfinite(v) for v in low + high):
        raise ValueError(f"action bounds must be finite, got low {list(low)} and high {list(high)}")
    if not all(h > lo for lo, h in zip(low, high)):
        raise ValueError(f"action_high must exceed action_low on every axis, got low {list(low)} and high {list(high)}")
    return low, high


def normalize_actions(actions: torch.Tensor, low: Sequence[float] | None,
                      high: Sequence[float] | None) -> torch.Tensor:
    """``(..., A)`` actions in the robot's units -> ``[-1, 1]`` at the bounds (unchanged when bounds are None).

    Values outside the bounds map outside ``[-1, 1]`` (no clipping: a planner's
    sample slightly outside is still a valid input).
    """
    if low is None:
        return actions
    low_t = torch.as_tensor(low, dtype=actions.dtype, device=actions.device)
    high_t = torch.as_tensor(high, dtype=actions.dtype, device=actions.device)
    return (actions - low_t) * (2.0 / (high_t - low_t)) - 1.0


def network_actions(actions: torch.Tensor, past_actions: torch.Tensor | None, action_history: int,
                    low: Sequence[float] | None, high: Sequence[float] | None) -> torch.Tensor:
    """What a network's action input sees: ``(B, A * (k + 1))``, the normalised action, then its ``k``
    predecessors oldest first (``past_actions`` ``(B, k, A)`` in the robot's units; None: zeros, the robot
    at rest as at an episode's start)."""
    current = normalize_actions(actions, low, high)
    if not action_history:
        return current
    B, A = actions.shape
    if past_actions is None:
        past_actions = torch.zeros(B, action_history, A, dtype=actions.dtype, device=actions.device)
    check_tensor("past_actions", past_actions, (B, action_history, A), floating=True)
    past = normalize_actions(past_actions.to(actions), low, high)
    return torch.cat([current, past.flatten(1)], dim=1)


def previous_actions(actions: np.ndarray, start: int, k: int) -> np.ndarray:
    """``(k, A)`` the ``k`` actions of ``actions`` ``(T, A)`` before step ``start``, oldest first, zeros
    where they would precede the episode's start (the robot at rest)."""
    if k < 0 or start < 0:
        raise ValueError(f"k and start must be >= 0, got {k} and {start}")
    out = np.zeros((k, actions.shape[-1]), dtype=actions.dtype)
    seen = actions[max(0, start - k):start]
    if len(seen):
        out[k - len(seen):] = seen
    return out


def require_past_actions(past_actions: torch.Tensor | None, action_history: int, who: str) -> None:
    """Refuse a training batch without ``past_actions`` for a network that sees ``action_history`` > 0 of
    them: zeros would silently stand in for every history. ``who`` names the network in the message."""
    if action_history and past_actions is None:
        raise ValueError(f"this {who} sees the {action_history} actions before each one, but the batch has no "
                         f"past_actions: load the data with TransitionDataset(..., action_history={action_history})")


def push_action(history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The history ``(B, k, A)`` one step on: ``action`` ``(B, A)`` appended, the oldest dropped (k = 0: unchanged)."""
    if history.shape[1] == 0:
        return history
    return torch.cat([history[:, 1:], action[:, None].to(history)], dim=1)


def action_bounds(source, split: str = "train",
                  mode: Literal["bounds", "data", "none"] = "bounds") -> tuple[list[float], list[float]] | tuple[None, None]:
    """The normalisation bounds of a data set's actions (see the module docstring).

    Args:
        source: an episode source (``EpisodeStore``,
            ``PaperFormat``).
        split: the split whose episodes decide (the training split: never look at held-out data).
        mode: ``"bounds"``, ``"data"`` or ``"none"``.

    Returns:
        ``(low, high)`` lists of ``A`` floats, or ``(None, None)`` for ``"none"``.
    """
    if mode not in ACTION_NORMALIZATION:
        raise ValueError(f"action normalisation must be one of {ACTION_NORMALIZATION}, got {mode!r}")
    if mode == "none":
        return None, None
    episodes = source.episode_ids(split)
    if not episodes:
        raise ValueError(f"no {split} episodes to take action bounds from")
    if mode == "bounds":
        recorded = [source.metadata(split, e) for e in episodes]
        lows = {tuple(m["action_low"]) for m in recorded if "action_low" in m and "action_high" in m}
        highs = {tuple(m["action_high"]) for m in recorded if "action_low" in m and "action_high" in m}
        if len(lows) > 1 or len(highs) > 1:
            raise ValueError(f"the {split} episodes record different action bounds ({sorted(lows)} / {sorted(highs)}): "
                             "use action normalisation 'data', or collect with one task configuration")
        complete = all("action_low" in m and "action_high" in m for m in recorded)
        if complete:
            return [float(v) for v in next(iter(lows))], [float(v) for v in next(iter(highs))]
    actions = np.concatenate([source.actions(split, e) for e in episodes]).astype(np.float64)
    if actions.size == 0 or not np.isfinite(actions).all():
        raise ValueError(f"the {split} actions are empty or not finite: cannot compute normalisation bounds")
    low, high = actions.min(0), actions.max(0)
    centre, half = (low + high) / 2, (high - low) / 2
    half = np.where(half > 0, half, _CONSTANT_AXIS_HALF_RANGE)
    return (centre - half).tolist(), (centre + half).tolist()

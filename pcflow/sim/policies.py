"""Seeded scripted policies for the built-in tasks: random exploration, goal-directed, a mixture.

A policy is called with the env each step and returns an ``(action_dim,)`` action.
"""

from __future__ import annotations

import numpy as np

from pcflow.sim.env import MujocoTaskEnv

__all__ = ["RandomPolicy", "ExpertPolicy", "MixedPolicy", "POLICIES", "make_policy"]


class RandomPolicy:
    """Smooth exploration: AR(1) correlated Gaussian noise, reflected at the workspace bounds.

    ``a_t = beta a_{t-1} + sqrt(1 - beta^2) eps_t``, ``eps_t ~ N(0, (scale max_delta)^2)``,
    so consecutive actions point the same way (sweeping motions rather than jitter).

    Args:
        seed: noise seed.
        beta: correlation of consecutive actions, in ``[0, 1)``.
        scale: noise standard deviation as a fraction of ``max_delta``.
    """

    def __init__(self, seed: int, beta: float = 0.8, scale: float = 0.7) -> None:
        if not 0 <= beta < 1:
            raise ValueError(f"beta must lie in [0, 1), got {beta}")
        self._rng = np.random.default_rng(seed)
        self.beta, self.scale = beta, scale
        self._action: np.ndarray | None = None

    def __call__(self, env: MujocoTaskEnv) -> np.ndarray:
        sigma = self.scale * env.config.max_delta
        noise = self._rng.normal(0.0, sigma, env.action_dim)
        previous = np.zeros(env.action_dim) if self._action is None else self._action
        action = self.beta * previous + np.sqrt(1 - self.beta**2) * noise
        # bounce off the workspace walls instead of pressing against them
        position = env.effector_position()
        outward = ((position + action > env.effector_high) & (action > 0)) | (
            (position + action < env.effector_low) & (action < 0))
        action[outward] *= -1
        self._action = action
        return np.clip(action, env.action_low, env.action_high)


class ExpertPolicy:
    """The task's goal-directed scripted controller, with optional Gaussian action noise.

    Args:
        seed: noise seed.
        noise: noise standard deviation as a fraction of ``max_delta`` (0 = exact expert).
    """

    def __init__(self, seed: int, noise: float = 0.0) -> None:
        self._rng = np.random.default_rng(seed)
        self.noise = noise

    def __call__(self, env: MujocoTaskEnv) -> np.ndarray:
        action = env.expert_action()
        if self.noise > 0:
            action = action + self._rng.normal(0.0, self.noise * env.config.max_delta, env.action_dim)
        return np.clip(action, env.action_low, env.action_high)


class MixedPolicy:
    """Alternates segments of noisy expert and random exploration, so data has both.

    Args:
        seed: seed of the segment choices and of both sub-policies.
        expert_fraction: probability that a segment is goal-directed.
        segment_steps: ``(min, max)`` steps per segment, inclusive.
    """

    def __init__(self, seed: int, expert_fraction: float = 0.6, segment_steps: tuple[int, int] = (4, 12)) -> None:
        if not 0 <= expert_fraction <= 1:
            raise ValueError(f"expert_fraction must lie in [0, 1], got {expert_fraction}")
        random_seed, expert_seed, choice_seed = np.random.SeedSequence(seed).spawn(3)
        self._random = RandomPolicy(random_seed)
        self._expert = ExpertPolicy(expert_seed, noise=0.15)
        self._rng = np.random.default_rng(choice_seed)
        self.expert_fraction, self.segment_steps = expert_fraction, segment_steps
        self._left = 0
        self._current: RandomPolicy | ExpertPolicy = self._random

    def __call__(self, env: MujocoTaskEnv) -> np.ndarray:
        if self._left == 0:
            self._left = int(self._rng.integers(self.segment_steps[0], self.segment_steps[1] + 1))
            self._current = self._expert if self._rng.random() < self.expert_fraction else self._random
        self._left -= 1
        return self._current(env)


POLICIES = {"random": RandomPolicy, "expert": ExpertPolicy, "mixed": MixedPolicy}


def make_policy(name: str, seed: int):
    """A fresh seeded policy by name: ``"random"``, ``"expert"`` or ``"mixed"``."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; known policies: {sorted(POLICIES)}")
    return POLICIES[name](seed)

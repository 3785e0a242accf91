"""Sampling-based MPC planners over action sequences: MPPI and CEM, VP2 defaults.

A planner minimises a batched cost ``cost_fn(actions (N, H, A)) -> (N,)`` over
action sequences inside box bounds. It keeps a warm-start mean plan between
calls: ``Planner.plan`` returns the ``(H, A)`` plan for the current step,
the caller executes its first action and calls ``plan`` again at the next step
(replanning every step, as VP2); the kept mean is shifted by one step first.

VP2 (github: s-tian/vp2) plans with MPPI: 200 samples, horizon 10,
``gamma = 0.05``, correlated noise ``beta = 0.5``, a fixed sampling std; its
CEM option uses 200 samples, 3 iterations and 5% elites. Those are the
``"vp2"`` presets here; the ``"cpu"`` presets shrink samples and horizon so a
diffusion world model can plan on a laptop CPU (see ``docs/planning.md``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from pcflow._checks import check_int
from pcflow.registry import Registry

__all__ = ["CEM", "CEMConfig", "MPPI", "MPPIConfig", "PLANNERS", "Planner", "PlannerConfig", "PlannerName"]

#: name -> planner config class; ``PLANNERS.build("mppi", low, high, preset="cpu")`` makes a planner
PLANNERS: Registry[PlannerConfig] = Registry("planner")

#: ``actions (N, H, A) -> costs (N,)``, lower is better.
CostFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class PlannerConfig:
    """Options shared by the planners.

    Attributes:
        num_samples: ``N`` action sequences scored per iteration (one batched cost call).
        horizon: ``H`` steps per sequence.
        std: sampling std as a fraction of the action half-range ``(high - low) / 2``
            (fixed for MPPI, the initial std for CEM).
    """

    name: ClassVar[str] = ""
    PRESETS: ClassVar[dict[str, dict]] = {}

    num_samples: int = 200
    horizon: int = 10
    std: float = 0.5

    def __post_init__(self) -> None:
        for name in ("num_samples", "horizon"):
            object.__setattr__(self, name, check_int(f"{type(self).__name__}.{name}", getattr(self, name)))
        if not (np.isfinite(self.std) and self.std > 0):
            raise ValueError(f"{type(self).__name__}.std must be > 0, got {self.std!r}")

    def build(self, action_low, action_high, seed: int = 0) -> Planner:
        """The planner, for actions in ``[action_low, action_high]`` (``(A,)`` each), seeded."""
        raise NotImplementedError(f"{type(self).__name__} must implement build()")


@PLANNERS.register("mppi")
@dataclass(frozen=True)
class MPPIConfig(PlannerConfig):
    """MPPI (the PDDM / VP2 variant: filtered noise, exponentiated-cost weighting).

    Attributes:
        temperature: VP2's ``gamma = 0.05``. The weights are
            ``exp(-(c - c_min) / (temperature * (c_max - c_min)))``: costs are
            normalised by their spread in the batch first, so one value works for
            pixel MSE and for metric 3-D costs (VP2 applies gamma to raw rewards,
            whose scale depends on the cost).
        beta: noise correlation, ``u_h = beta * n_h + (1 - beta) * u_{h-1}`` (VP2 0.5).
        iterations: refinement rounds per step (VP2 1).
    """

    # VP2's settings, and the CPU ones: a batch of 32 x 5 steps keeps a small diffusion
    # world model (4 DDIM steps) at seconds per environment step on two cores.
    PRESETS: ClassVar[dict[str, dict]] = {"vp2": {}, "cpu": {"num_samples": 32, "horizon": 5}}

    temperature: float = 0.05
    beta: float = 0.5
    iterations: int = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.temperature > 0:
            raise ValueError(f"MPPIConfig.temperature must be > 0, got {self.temperature!r}")
        if not 0 < self.beta <= 1:
            raise ValueError(f"MPPIConfig.beta must lie in (0, 1], got {self.beta!r}")
        object.__setattr__(self, "iterations", check_int("MPPIConfig.iterations", self.iterations))

    def build(self, action_low, action_high, seed: int = 0) -> MPPI:
        return MPPI(self, action_low, action_high, seed)


@PLANNERS.register("cem")
@dataclass(frozen=True)
class CEMConfig(PlannerConfig):
    """Cross-entropy method: refit a diagonal Gaussian to the elites each iteration.

    Attributes:
        iterations: refits per step (VP2 3).
        elite_fraction: share of samples kept as elites (VP2 5%; at least 2 are kept).
        min_std: std floor (fraction of the half-range), so the search never collapses to a point.
    """

    PRESETS: ClassVar[dict[str, dict]] = {
        "vp2": {}, "cpu": {"num_samples": 32, "horizon": 5, "iterations": 2, "elite_fraction": 0.125}}

    iterations: int = 3
    elite_fraction: float = 0.05
    min_std: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "iterations", check_int("CEMConfig.iterations", self.iterations))
        if not 0 < self.elite_fraction <= 1:
            raise ValueError(f"CEMConfig.elite_fraction must lie in (0, 1], got {self.elite_fraction!r}")
        if not 0 <= self.min_std <= self.std:
            raise ValueError(f"CEMConfig.min_std must lie in [0, std], got {self.min_std!r}")

    @property
    def num_elites(self) -> int:
        return max(2, int(round(self.elite_fraction * self.num_samples)))

    def build(self, action_low, action_high, seed: int = 0) -> CEM:
        return CEM(self, action_low, action_high, seed)


class Planner:
    """Base: bounds, seeded sampling, the warm-start mean, input and cost checks."""

    def __init__(self, config: PlannerConfig, action_low, action_high, seed: int = 0) -> None:
        low = np.asarray(action_low, dtype=np.float64).reshape(-1)
        high = np.asarray(action_high, dtype=np.float64).reshape(-1)
        if low.shape != high.shape or not len(low) or not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise ValueError(f"action bounds must be finite vectors of one length, got {low} and {high}")
        if not (high > low).all():
            raise ValueError(f"action_high must exceed action_low on every axis, got {low} and {high}")
        self.config = config
        self.low, self.high = low, high
        self.center, self.half_range = (high + low) / 2, (high - low) / 2
        self.reset(seed)

    @property
    def action_dim(self) -> int:
        return len(self.low)

    def reset(self, seed: int) -> None:
        """Forget the warm start and reseed (call at every episode start)."""
        self.rng = np.random.default_rng(check_int("seed", seed, 0))
        self.mean = np.tile(self.center, (self.config.horizon, 1))
        self._warm = False

    def _shift(self) -> None:
        # receding horizon: drop the executed step, repeat the last one
        if self._warm:
            self.mean = np.concatenate([self.mean[1:], self.mean[-1:]])
        self._warm = True

    def _score(self, cost_fn: CostFn, actions: np.ndarray) -> np.ndarray:
        costs = np.asarray(cost_fn(actions), dtype=np.float64)
        if costs.shape != (len(actions),):
            raise ValueError(f"cost_fn must return ({len(actions)},) costs, got shape {costs.shape}")
        if not np.isfinite(costs).all():
            raise ValueError(f"cost_fn returned non-finite costs ({int((~np.isfinite(costs)).sum())} of {len(costs)})")
        return costs

    def plan(self, cost_fn: CostFn) -> np.ndarray:
        """``(H, A)`` the planned actions (inside the bounds) for the current step."""
        self._shift()
        self.mean = np.clip(self._optimise(cost_fn), self.low, self.high)
        return self.mean.copy()

    def _optimise(self, cost_fn: CostFn) -> np.ndarray:
        raise NotImplementedError


class MPPI(Planner):
    """MPPI with time-correlated noise around the warm-start mean (see ``MPPIConfig``)."""

    config: MPPIConfig

    def _noise(self) -> np.ndarray:
        """``(N, H, A)`` filtered Gaussian noise, std ``config.std`` x half-range per raw draw."""
        c = self.config
        raw = self.rng.standard_normal((c.num_samples, c.horizon, self.action_dim)) * (c.std * self.half_range)
        noise = np.empty_like(raw)
        previous = np.zeros_like(raw[:, 0])
        for h in range(c.horizon):
            previous = c.beta * raw[:, h] + (1 - c.beta) * previous
            noise[:, h] = previous
        return noise

    def _optimise(self, cost_fn: CostFn) -> np.ndarray:
        mean = self.mean
        for _ in range(self.config.iterations):
            actions = np.clip(mean + self._noise(), self.low, self.high)
            costs = self._score(cost_fn, actions)
            spread = costs.max() - costs.min()
            if spread <= 0:  # a flat cost carries no information: keep the mean
                continue
            weights = np.exp(-(costs - costs.min()) / (self.config.temperature * spread))
            mean = np.einsum("n,nha->ha", weights / weights.sum(), actions)
        return mean


class CEM(Planner):
    """CEM with a diagonal Gaussian per step, reset to ``config.std`` every env step."""

    config: CEMConfig

    def _optimise(self, cost_fn: CostFn) -> np.ndarray:
        c = self.config
        mean = self.mean
        std = np.full_like(mean, c.std) * self.half_range
        for _ in range(c.iterations):
            noise = self.rng.standard_normal((c.num_samples, c.horizon, self.action_dim))
            actions = np.clip(mean + noise * std, self.low, self.high)
            costs = self._score(cost_fn, actions)
            # stable sort: ties keep sample order, so a seed fixes the result
            elites = actions[np.argsort(costs, kind="stable")[: c.num_elites]]
            mean = elites.mean(axis=0)
            std = np.maximum(elites.std(axis=0), c.min_std * self.half_range)
        return mean


#: the planner names, for config fields (tyro offers them as choices)
PlannerName = Literal[tuple(PLANNERS)]  # type: ignore[valid-type]

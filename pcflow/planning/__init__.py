"""Visual planning with world models: MPPI / CEM (VP2 defaults), pixel and 3-D flow costs, ``pcflow plan``.

Example::

    from pcflow.planning import PlanConfig, run_planning

    report = run_planning(PlanConfig(model="simulator", task="push", episodes=5, seeds=(0, 1, 2)))
    report["success_mean"], report["seconds_per_step"]

Pieces: ``planners`` (MPPI, CEM),
``costs`` (pixel MSE, per-body 3-D cost),
``models`` (simulator oracle, world-model rollouts, stage-1
point advection), ``goals`` (goal rendering),
``runner`` (episodes, report). See ``docs/planning.md``.
Importing this package imports neither MuJoCo nor diffusers.
"""

from pcflow.planning.costs import COSTS, BodyCost, Cost, CostConfig, PixelCost
from pcflow.planning.goals import Goal, Observation, body_centroids, goal_bodies, goal_state, render_goal
from pcflow.planning.models import FlowAdvection, Imagination, PlanningModel, SimulatorModel, WorldModelPixels
from pcflow.planning.planners import CEM, MPPI, PLANNERS, CEMConfig, MPPIConfig, Planner, PlannerConfig
from pcflow.planning.runner import (
    PlanConfig,
    PlanningController,
    RandomController,
    load_planning_model,
    planning_table,
    run_planning,
)

__all__ = [
    "BodyCost", "CEM", "CEMConfig", "COSTS", "Cost", "CostConfig", "FlowAdvection", "Goal", "Imagination", "MPPI", "MPPIConfig",
    "Observation", "PixelCost", "PlanConfig", "PlanningController", "PlanningModel", "Planner", "PlannerConfig",
    "RandomController", "SimulatorModel", "WorldModelPixels", "body_centroids", "goal_bodies", "goal_state",
    "PLANNERS", "load_planning_model", "planning_table", "render_goal",
    "run_planning",
]

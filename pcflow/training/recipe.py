"""Training recipes: the defaults ``pcflow train`` fills in for every option left unset.

``pcflow`` (the default) is what measured best on this project's data (docs/training.md, "The
recipe"; docs/results.md has today's runs, docs/notes/ how they were found); ``paper`` is the
FlowDreamer paper's set-up (AdamW 1e-4 constant, no warm-up, plain MSE on raw actions, teacher
forcing, no augmentation), one option away::

    pcflow train --stage1-only --data data/push --out runs/stage1          # stage 1, the pcflow recipe
    pcflow train --data data/push --out runs/fd --recipe paper              # the world model, the paper's

A recipe has one set of values for stage 1 trained alone and one for the world model, as they
measured differently (crops, for one, are for stage 1 alone: stage 2's latent of a 32x32 crop is
4x4). An option given on the command line always wins over the recipe. What depends on the task is
read from the data, not declared here: the mirror symmetry (``mirror`` / ``mirror_average`` apply
where the episodes record one, ``from_metadata``) and which bodies
are objects (``object_oversample`` draws the transitions in which one moves more often,
``pcflow.data.bodies``; data in which none moves is drawn uniformly).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

__all__ = ["RECIPES", "TASK_CHANGES", "Recipe", "RecipeName", "recipe"]

RecipeName = Literal["pcflow", "paper"]


@dataclass(frozen=True)
class Recipe:
    """The values of the options a recipe sets (see ``TrainConfig``, where
    each option is documented)."""

    steps: int
    batch_size: int
    lr: float
    warmup_steps: int
    lr_decay: Literal["constant", "cosine"]
    flow_loss: Literal["balanced", "balanced_epe", "mse"]
    action_normalization: Literal["bounds", "data", "none"]
    stage1_xyz: bool
    stage1_previous_flow: bool
    stage1_unroll: int
    mirror: bool
    mirror_average: bool
    object_oversample: float
    crop_size: int
    whole_frame_steps: int
    action_history: int = 0


_PAPER = Recipe(steps=1000, batch_size=8, lr=1e-4, warmup_steps=0, lr_decay="constant", flow_loss="mse",
                action_normalization="none", stage1_xyz=False, stage1_previous_flow=False, stage1_unroll=1,
                mirror=False, mirror_average=False, object_oversample=1.0, crop_size=0, whole_frame_steps=0)

#: ``(recipe, stage1_only) -> Recipe``
RECIPES: dict[tuple[str, bool], Recipe] = {
    # push 64x64, 5 seeds (docs/results.md, "Stage 1 on push: the recipe"): objects 0.27x zero flow,
    # effector 0.06x, all moving 0.10x. No previous-step flow: on the same 160 push episodes it left the
    # flow on true frames level (0.101x against 0.107x) but planned 0.42 against 0.83 without it
    # (docs/results.md, "Visual planning"); stage 1 alone is mostly for planning
    ("pcflow", True): Recipe(steps=4500, batch_size=16, lr=1e-3, warmup_steps=100, lr_decay="cosine",
                             flow_loss="balanced", action_normalization="bounds", stage1_xyz=True,
                             stage1_previous_flow=False, stage1_unroll=1, mirror=True, mirror_average=True,
                             object_oversample=4.0, crop_size=32, whole_frame_steps=1000),
    # push 64x64, 1200 steps, 3 seeds: stage 1 on its own 4-step rollouts too, rolled out with its own
    # carried colours: 12.67 dB on the moving region against 11.96 (the paper's), Vanilla 11.22
    ("pcflow", False): dataclasses.replace(_PAPER, lr=1e-3, warmup_steps=100, flow_loss="balanced",
                                           action_normalization="bounds", stage1_unroll=4),
    ("paper", True): dataclasses.replace(_PAPER, steps=4500, batch_size=16),
    ("paper", False): _PAPER,
}

#: what the ``pcflow`` recipe changes for a task (the ``"task"`` each episode's metadata records), for
#: stage 1 alone and the world model alike. robosuite-push: the arm's velocity carries over between
#: steps, so both stages also see the previous action (3 seeds of the world-model ablation: 14.13 dB
#: on the moving region against 13.53 without, Vanilla 12.99; stage 1 over the rollout 0.47x against
#: 0.59x zero flow)
TASK_CHANGES: dict[str, dict[str, object]] = {"robosuite-push": {"action_history": 1}}


def recipe(name: str, stage1_only: bool, task: str | None = None) -> Recipe:
    """The ``Recipe`` called ``name`` for stage 1 alone or for the world model, with the
    ``TASK_CHANGES`` of ``task`` for the ``pcflow`` recipe (the paper's is one set-up for every task)."""
    if (name, bool(stage1_only)) not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; recipes: {sorted({n for n, _ in RECIPES})}")
    changes = TASK_CHANGES.get(task, {}) if name == "pcflow" else {}
    return dataclasses.replace(RECIPES[name, bool(stage1_only)], **changes)

"""The one small in-process training loop (AdamW) and its learning-rate schedule.

Used by stage-1 training (``backbones.train_backbone``), the in-process
world-model trainer and the benchmarks; ``pcflow train`` (the resumable,
distributed job in ``pcflow.training``) uses ``lr_schedule`` as well.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol

import torch

from pcflow._checks import check_int

__all__ = ["LR_DECAYS", "Batch", "adamw", "cycle_batches", "lr_schedule", "optimise"]


class Batch(Protocol):
    """What the loop needs of a batch (e.g. ``pcflow.data.Batch``): a move to a device."""

    def to(self, device: torch.device) -> Any: ...


def cycle_batches(batches: Iterable[Batch]) -> Iterator[Batch]:
    """Repeat a re-iterable (list, DataLoader) forever; a one-shot iterator ends when exhausted."""
    while True:
        empty = True
        for batch in batches:
            empty = False
            yield batch
        if empty:
            return

#: what the learning rate does after the warm-up: ``constant`` (the paper) or ``cosine`` (to 0 at the last step)
LR_DECAYS = ("constant", "cosine")


def lr_schedule(optimizer: torch.optim.Optimizer, warmup_steps: int, steps: int = 0,
                decay: str = "constant") -> torch.optim.lr_scheduler.LambdaLR:
    """The learning rate rises linearly from ``lr / warmup_steps`` to ``lr`` over ``warmup_steps`` steps
    (0: no warm-up, as the paper), then stays constant or follows a half cosine to 0 at step ``steps``.

    A cosine decay averages out the late steps' gradient noise, which is what
    the moving points' error is made of once stage 1 is past its plateau
    (docs/notes/2026-12-15-learned-dynamics.md, "Longer, with a cosine learning-rate decay").
    """
    warmup_steps = check_int("warmup_steps", warmup_steps, 0)
    if decay not in LR_DECAYS:
        raise ValueError(f"lr decay must be one of {LR_DECAYS}, got {decay!r}")
    if decay == "cosine" and not check_int("steps", steps) > warmup_steps:
        raise ValueError(f"a cosine decay needs steps ({steps}) > warmup_steps ({warmup_steps})")

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        if decay == "constant":
            return 1.0
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup_steps) / (steps - warmup_steps))))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def adamw(parameters: Iterable[torch.nn.Parameter], lr: float, weight_decay: float = 1e-2) -> torch.optim.AdamW:
    """AdamW, with torch's fused kernel when every parameter lives on a CPU or CUDA device.

    On the small world model's 450 tensors and one CPU thread the per-tensor loop took 35 ms per
    step and the fused kernel 9 ms, against ~450 ms for the step's forward and backward
    (``benchmarks/training_step.py``); the update is the same up to rounding.
    """
    parameters = list(parameters)
    fused = bool(parameters) and all(p.device.type in ("cpu", "cuda") and p.dtype.is_floating_point
                                     for p in parameters)
    return torch.optim.AdamW(parameters, lr=lr, weight_decay=weight_decay, fused=fused or None)


def optimise(
    parameters: list[torch.nn.Parameter],
    step_losses: Callable[[Batch], dict[str, torch.Tensor]],
    batches: Iterable[Batch],
    steps: int,
    device: torch.device,
    lr: float = 1e-4,
    weight_decay: float = 1e-2,
    grad_clip_norm: float | None = 1.0,
    warmup_steps: int = 0,
    lr_decay: str = "constant",
    on_step: Callable[[int, dict[str, float]], None] | None = None,
) -> list[dict[str, float]]:
    """AdamW on ``step_losses(batch)["loss"]`` for ``steps`` steps; every step's losses as floats.

    The one small in-process training loop of pcflow (``pcflow train`` is the
    resumable, distributed job). ``batches``: a list or DataLoader is cycled
    until ``steps``; a one-shot iterator is read once (training stops early
    when it ends). ``warmup_steps``, ``lr_decay``: the learning-rate schedule
    (``lr_schedule``: a linear warm-up, then constant or a cosine to 0).
    ``on_step(step, losses)`` runs after every update (step counts from 1),
    e.g. to evaluate a learning curve.
    """
    steps = check_int("steps", steps)
    if not lr > 0:
        raise ValueError(f"lr must be > 0, got {lr!r}")
    optimizer = adamw(parameters, lr=lr, weight_decay=weight_decay)
    schedule = lr_schedule(optimizer, warmup_steps, steps, lr_decay)
    history: list[dict[str, float]] = []
    for batch in cycle_batches(batches):
        if len(history) == steps:
            break
        losses = step_losses(batch.to(device))
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        if grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(parameters, grad_clip_norm)
        optimizer.step()
        schedule.step()
        history.append({k: float(v.detach()) for k, v in losses.items()})
        if on_step is not None:
            on_step(len(history), history[-1])
    return history

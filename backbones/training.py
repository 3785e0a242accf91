"""Backbone-only training: fit a flow backbone on flow alone (SepTrain's first stage, the ablations)."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

from backbones.base import FlowBackbone, point_errors
from pcflow._checks import check_int
from pcflow.data.batch import TransitionBatch, cycle_batches

__all__ = ["evaluate_backbone", "optimise", "train_backbone"]


def optimise(
    parameters: list[torch.nn.Parameter],
    step_losses: Callable[[TransitionBatch], dict[str, torch.Tensor]],
    batches: Iterable[TransitionBatch],
    steps: int,
    device: torch.device,
    lr: float = 1e-4,
    weight_decay: float = 1e-2,
    grad_clip_norm: float | None = 1.0,
) -> list[dict[str, float]]:
    """AdamW on ``step_losses(batch)["loss"]`` for ``steps`` steps; every step's losses as floats.

    The one small in-process training loop of pcflow (``pcflow train`` is the
    resumable, distributed job). ``batches``: a list or DataLoader is cycled
    until ``steps``; a one-shot iterator is read once (training stops early
    when it ends).
    """
    steps = check_int("steps", steps)
    if not lr > 0:
        raise ValueError(f"lr must be > 0, got {lr!r}")
    optimizer = torch.optim.AdamW(parameters, lr=lr, weight_decay=weight_decay)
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
        history.append({k: float(v.detach()) for k, v in losses.items()})
    return history


def train_backbone(
    backbone: FlowBackbone,
    batches: Iterable[TransitionBatch],
    steps: int,
    lr: float = 1e-4,
    weight_decay: float = 1e-2,
    grad_clip_norm: float | None = 1.0,
    seed: int = 0,
) -> list[float]:
    """Train ``backbone`` in place on ``backbone.loss`` (flow MSE in its config's units) with AdamW.

    Args:
        backbone: any registered backbone (its device is used for the batches).
        batches: transitions; a list or DataLoader is cycled until ``steps``, a
            one-shot iterator is read once (training stops early when it ends).
        steps: optimiser steps.
        lr, weight_decay: AdamW (the paper: lr 1e-4 constant).
        grad_clip_norm: clip the global gradient norm (None: no clipping).
        seed: seeds torch's RNG for the run (restored afterwards), so a run is
            reproducible given the backbone's initial weights.

    Returns:
        the loss of every step (scaled units, e.g. cm^2 for ``flow_scale=100``).
    """
    device = next(backbone.parameters()).device
    backbone.train()
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        history = optimise(list(backbone.parameters()),
                           lambda batch: {"loss": backbone.loss(backbone(batch.frame, batch.actions), batch)},
                           batches, steps, device, lr=lr, weight_decay=weight_decay, grad_clip_norm=grad_clip_norm)
    return [row["loss"] for row in history]


@torch.no_grad()
def evaluate_backbone(backbone: FlowBackbone, batches: Iterable[TransitionBatch]) -> dict[str, float]:
    """Flow errors over ``batches`` (one pass), averaged over all points with valid ground truth.

    Returns ``{"epe_m", "zero_flow_epe_m", "mse_scaled", "zero_flow_mse_scaled"}``:
    the mean end-point error ``|f_hat - f|`` in metres and the loss's MSE (scaled
    units), each also for predicting no motion.
    """
    device = next(backbone.parameters()).device
    was_training = backbone.training
    backbone.eval()
    scale = backbone.config.flow_scale
    epe = zero = squared = zero_squared = 0.0
    count = 0
    for batch in batches:
        batch = batch.to(device)
        prediction = backbone(batch.frame, batch.actions)
        error, valid = point_errors(prediction, batch)
        error, target = error[valid], (prediction.flow - error)[valid]
        epe += float(error.norm(dim=1).sum())
        zero += float(target.norm(dim=1).sum())
        squared += float((error * scale).square().mean(dim=1).sum())
        zero_squared += float((target * scale).square().mean(dim=1).sum())
        count += int(valid.sum())
    backbone.train(was_training)
    if count == 0:
        raise ValueError("no batch with valid ground-truth flow")
    return {"epe_m": epe / count, "zero_flow_epe_m": zero / count,
            "mse_scaled": squared / count, "zero_flow_mse_scaled": zero_squared / count}

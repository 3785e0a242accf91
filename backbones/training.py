"""Backbone-only training: fit a flow backbone on flow alone (SepTrain's first stage, the ablations)."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

from backbones.base import FlowBackbone, point_errors
from pcflow.data.batch import TransitionBatch
from pcflow.metrics import FlowErrors
from pcflow.optim import optimise

__all__ = ["evaluate_backbone", "train_backbone"]


def train_backbone(
    backbone: FlowBackbone,
    batches: Iterable[TransitionBatch],
    steps: int,
    lr: float = 1e-4,
    weight_decay: float = 1e-2,
    grad_clip_norm: float | None = 1.0,
    seed: int = 0,
    warmup_steps: int = 0,
    lr_decay: str = "constant",
    on_step: Callable[[int, dict[str, float]], None] | None = None,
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
        warmup_steps, lr_decay, on_step: see :func:`pcflow.optim.optimise`.

    Returns:
        the loss of every step (scaled units, e.g. cm^2 for ``flow_scale=100``).
    """
    device = next(backbone.parameters()).device
    backbone.train()
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        history = optimise(list(backbone.parameters()),
                           lambda batch: {"loss": backbone.loss(backbone.predict_transitions(batch), batch)},
                           batches, steps, device, lr=lr, weight_decay=weight_decay, grad_clip_norm=grad_clip_norm,
                           warmup_steps=warmup_steps, lr_decay=lr_decay, on_step=on_step)
    return [row["loss"] for row in history]


@torch.no_grad()
def evaluate_backbone(backbone: FlowBackbone, batches: Iterable[TransitionBatch],
                      moving_threshold_m: float | None = None) -> dict[str, float]:
    """Flow errors over ``batches`` (one pass), pooled over the points with valid ground truth.

    Returns :meth:`pcflow.metrics.FlowErrors.summary` (``epe_m``,
    ``epe_moving_m``, ``epe_static_m``, the zero-flow EPE of each,
    ``moving_ratio``, point counts; metres) plus ``mse_scaled`` and
    ``zero_flow_mse_scaled``: the plain MSE in the loss's scaled units, for the
    model and for predicting no motion. ``moving_threshold_m`` defaults to the
    backbone config's.
    """
    device = next(backbone.parameters()).device
    was_training = backbone.training
    backbone.eval()
    scale = backbone.config.flow_scale
    errors = FlowErrors(backbone.config.moving_threshold_m if moving_threshold_m is None else moving_threshold_m)
    squared = zero_squared = 0.0
    for batch in batches:
        batch = batch.to(device)
        prediction = backbone.predict_transitions(batch)
        error, valid = point_errors(prediction, batch)
        target = prediction.flow - error
        errors.update(prediction.flow, target, valid)
        squared += float((error[valid] * scale).square().mean(dim=1).sum())
        zero_squared += float((target[valid] * scale).square().mean(dim=1).sum())
    backbone.train(was_training)
    summary = errors.summary()
    if summary["points"] == 0:
        raise ValueError("no batch with valid ground-truth flow")
    return {**summary, "mse_scaled": squared / summary["points"], "zero_flow_mse_scaled": zero_squared / summary["points"]}

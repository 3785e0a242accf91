"""Backbone-only training: fit a flow backbone on flow alone (SepTrain's first stage, the ablations)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

import torch

from backbones.base import FlowBackbone, FlowPrediction, point_errors
from pcflow.data.batch import TransitionBatch
from pcflow.data.datasets import WindowBatch
from pcflow.geometry.depth import carry_colors, carry_flow, geometric_next_depth
from pcflow.geometry.frames import RGBDFrame
from pcflow.metrics import FlowErrors
from pcflow.optim import optimise

__all__ = ["evaluate_backbone", "evaluate_backbone_rollout", "moving_point_errors", "own_rollout", "rollout_batches",
           "train_backbone", "unrolled_flow_loss"]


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
        warmup_steps, lr_decay, on_step: see ``pcflow.optim.optimise``.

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

    Returns ``pcflow.metrics.FlowErrors.summary`` (``epe_m``,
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


@torch.no_grad()
def own_rollout(backbone: FlowBackbone, windows: WindowBatch, last_step: int
                ) -> tuple[list[TransitionBatch], list[FlowPrediction]]:
    """Steps ``0 .. last_step`` of the windows as transitions whose frame is stage 1's own rollout from the
    true first frame, and the predictions that rolled it out (steps ``0 .. last_step - 1``).

    Each next frame is the current one's points moved by the predicted flow, as a world model's rollout
    moves them with ``carry_stage1_colors``: the depth z-buffered and hole-filled
    (``geometric_next_depth``), the colours carried with the points
    (``carry_colors``), and, for windows loaded with ``previous_flow``, the
    predicted flow too (``carry_flow``: the next step's previous flow; the first
    step reads the true one). Where no point lands, the true next frame's colours
    stand in for what stage 2 would paint there. Each transition's target is the ground-truth flow of its
    step at each pixel, where it is known and the rolled-out frame has depth. The rollout runs without
    gradients, with the backbone's weights and mode of that moment.
    """
    if not 0 <= last_step < windows.length:
        raise ValueError(f"last_step must lie in [0, {windows.length}) for windows of {windows.length} steps, "
                         f"got {last_step}")
    windows = windows.to(next(backbone.parameters()).device)
    frame, steps, predictions = windows.frame(0), [], []
    previous_flow = windows.transition(0).previous_flow
    for t in range(last_step + 1):
        true = windows.transition(t)
        steps.append(TransitionBatch(frame, true.actions, true.flow, true.flow_valid & (frame.depth > 0),
                                     true.next_frame, true.past_actions, previous_flow))
        if t < last_step:
            points = frame.to_points()  # one unprojection serves the backbone, the colours and the depth
            with torch.no_grad():  # the rollout makes inputs; no gradient runs back through it
                prediction = backbone.predict_transitions(steps[-1], points)
            predictions.append(prediction)
            frame = RGBDFrame(carry_colors(points, prediction.flow, windows.rgb[:, t + 1]),
                              geometric_next_depth(frame, points, prediction.flow),
                              frame.intrinsics, frame.T_world_camera)
            if previous_flow is not None:
                previous_flow = carry_flow(points, prediction.flow)
    return steps, predictions


def unrolled_flow_loss(backbone: FlowBackbone, windows: WindowBatch, step: int, true_loss: torch.Tensor) -> torch.Tensor:
    """Stage 1's loss when it trains on its own rollouts: the mean of ``true_loss`` (its loss on the true
    frame of ``step``) and its loss on its own ``step``-step rollout from the windows' first frame
    (``own_rollout``; the rollout itself runs without gradients). ``step`` 0 is the true frame."""
    if not step:
        return true_loss
    unrolled = own_rollout(backbone, windows, step)[0][step]
    return 0.5 * (true_loss + backbone.loss(backbone.predict_transitions(unrolled), unrolled))


@torch.no_grad()
def moving_point_errors(prediction: FlowPrediction, batch: TransitionBatch,
                        moving_threshold_m: float) -> dict[str, torch.Tensor]:
    """For a training log: ``flow_epe_moving_mm`` and ``zero_flow_epe_moving_mm``, the batch's end-point
    error on moving points and that of predicting no motion (NaN when nothing moves)."""
    error, valid = point_errors(prediction, batch)
    summary = FlowErrors(moving_threshold_m).update(prediction.flow, prediction.flow - error, valid).summary()
    return {"flow_epe_moving_mm": torch.tensor(1e3 * summary["epe_moving_m"]),
            "zero_flow_epe_moving_mm": torch.tensor(1e3 * summary["zero_flow_epe_moving_m"])}


def rollout_batches(backbone: FlowBackbone, windows: Iterable[WindowBatch], generator: torch.Generator
                    ) -> Iterator[TransitionBatch]:
    """Transitions for training stage 1 on its own rollouts (``train_backbone(backbone, rollout_batches(...))``).

    For each window batch of ``L`` steps, a step ``k`` drawn from ``[0, L)`` (``generator``): the
    transition whose frame is stage 1's own ``k``-step rollout (``own_rollout``, with the weights of
    that moment). ``L = 1`` is plain teacher forcing. ``windows`` is read once.
    """
    for batch in windows:
        k = int(torch.randint(batch.length, (1,), generator=generator))
        yield own_rollout(backbone, batch, k)[0][k]


@torch.no_grad()
def evaluate_backbone_rollout(backbone: FlowBackbone, windows: Iterable[WindowBatch],
                              moving_threshold_m: float | None = None) -> list[dict[str, float]]:
    """Stage 1 rolled out alone over each window (``own_rollout``), scored at every step against the
    ground-truth flow of that step at each pixel (where it is known and the true frame has depth).

    Returns one ``pcflow.metrics.FlowErrors.summary`` per step, pooled over ``windows``.
    """
    was_training = backbone.training
    backbone.eval()
    threshold = backbone.config.moving_threshold_m if moving_threshold_m is None else moving_threshold_m
    errors: list[FlowErrors] = []
    for batch in windows:
        steps, predictions = own_rollout(backbone, batch, batch.length - 1)
        predictions.append(backbone.predict_transitions(steps[-1]))  # the step the rollout ends on
        errors += [FlowErrors(threshold) for _ in range(len(steps) - len(errors))]
        known = (batch.flow_valid & (batch.depth[:, :-1] > 0)).to(steps[0].flow.device)
        for t, (step, prediction) in enumerate(zip(steps, predictions)):
            errors[t].update(prediction.image, step.flow, known[:, t])
    backbone.train(was_training)
    if not errors:
        raise ValueError("no window to roll out")
    return [e.summary() for e in errors]

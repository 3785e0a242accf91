"""Stage 1 alone: a flow backbone as a model that ``pcflow train --stage1-only`` trains.

A world model's stage 1 predicts per-point scene flow from an RGB-D frame and an action; trained
alone on flow it is what 3-D flow planning uses (``pcflow plan --model RUN --cost flow``) and what
SepTrain freezes. ``Stage1Model`` gives a ``FlowBackbone`` the interface the
trainer drives a ``WorldModel`` through (``training_step``, ``save_pretrained``,
``architecture``, ``load_weights``), so stage 1 alone is a run like any other: the same run folder,
checkpoints, exact resume and log. Its ``model/`` folder is the backbone's own
``save_pretrained`` folder, which ``backbones.load_backbone`` reads::

    model = Stage1Model(make_backbone("unet2d", "small", action_dim=2))
    losses = model.training_step(batch)          # {"loss", "flow", "flow_epe_moving_mm", ...}
    model.save_pretrained("stage1/")             # load_backbone("stage1/")
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from backbones import FlowBackbone, load_backbone, moving_point_errors, unrolled_flow_loss
from pcflow.data.batch import TransitionBatch
from pcflow.data.datasets import WindowBatch
from pcflow.errors import CheckpointError

__all__ = ["Stage1Model"]


class Stage1Model(nn.Module):
    """A flow backbone trained on flow alone (see the module docstring)."""

    variant = "stage1"

    def __init__(self, backbone: FlowBackbone) -> None:
        super().__init__()
        self.backbone = backbone

    @property
    def config(self):
        """The backbone's config (``action_dim``, ``action_low`` / ``action_high``, its inputs)."""
        return self.backbone.config

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.backbone.parameters() if p.requires_grad]

    def training_step(self, batch: TransitionBatch | WindowBatch,
                      generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``{"loss": L_flow, "flow": L_flow}`` and, for the log, the batch's moving-point EPE and that of
        zero flow (mm; NaN when nothing moves). A ``WindowBatch`` of ``K`` steps trains on stage 1's
        own rollouts too, as a world model's jointly trained stage 1 does (``generator`` draws the step)."""
        if isinstance(batch, WindowBatch):
            device = generator.device if generator is not None else "cpu"
            k = int(torch.randint(batch.length, (1,), generator=generator, device=device))
            losses = self._losses(batch.transition(k))
            losses["flow"] = losses["loss"] = unrolled_flow_loss(self.backbone, batch, k, losses["flow"])
            return losses
        if not isinstance(batch, TransitionBatch):
            raise ValueError(f"batch must be a TransitionBatch or a WindowBatch, got {type(batch).__name__}")
        return self._losses(batch)

    def _losses(self, batch: TransitionBatch) -> dict[str, torch.Tensor]:
        prediction = self.backbone.predict_transitions(batch)
        flow = self.backbone.loss(prediction, batch)
        return {"loss": flow, "flow": flow,
                **moving_point_errors(prediction, batch, self.backbone.config.moving_threshold_m)}

    def architecture(self) -> dict[str, Any]:
        """What decides the function stage 1 computes: its backbone's whole config."""
        return self.backbone.config.to_dict()

    def save_pretrained(self, path: str | Path, trained_on: dict | None = None) -> Path:
        """The backbone's ``save_pretrained`` folder (``backbones.load_backbone`` reads it)."""
        return self.backbone.save_pretrained(path, trained_on)

    @classmethod
    def from_pretrained(cls, path: str | Path, map_location: str | torch.device = "cpu") -> Stage1Model:
        return cls(load_backbone(path, map_location))

    def load_weights(self, state: dict[str, torch.Tensor], source: str = "state dict") -> None:
        """Load a state of this module (``backbone.*`` keys) strictly; a mismatch raises
        ``CheckpointError``."""
        try:
            self.load_state_dict(state)
        except RuntimeError as e:
            raise CheckpointError(f"{source} does not match this stage 1 ({e}): load it into a backbone of the "
                                  "config it was saved with (its config.json)") from e

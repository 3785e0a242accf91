"""The FlowDreamer world model and its variants: stage 1 (flow) + stage 2 (flow-conditioned diffusion).

One class, ``WorldModel``, built from a ``WorldModelConfig``;
named variants (``world_model_config``):

===============  =============================  ===========================================
variant          stage 1                        stage 2 is fed             loss
===============  =============================  ===========================================
``flowdreamer``  ``unet2d``, trained jointly    the *predicted* flow       ``L_diff + alpha L_flow``,
                                                (not detached)             so ``L_diff`` trains stage 1
``minknet``      ``minkunet34b``, jointly       the predicted flow         as flowdreamer
``septrain``     trained alone first           its predicted flow         ``L_diff`` (stage 1 frozen,
                 (``WorldModel.train_stage1``), frozen                   no gradient reaches it)
``vanilla``      none                           depth only                 ``L_diff``
``gtflow``       none                           ground-truth flow          ``L_diff`` (the upper bound)
===============  =============================  ===========================================

Usage::

    model = WorldModel(world_model_config("flowdreamer", action_dim=2))
    losses = model.training_step(batch)              # {"loss", "diffusion", "flow"}
    losses["loss"].backward()
    next_rgb, flow, next_depth = model.predict(frame, actions, seed=0)
    rollout = model.rollout(frame0, actions_BTA, seed=0)   # .rgb (B,T,3,H,W), .flows, .depths
    model.save_pretrained("ckpt/"); WorldModel.from_pretrained("ckpt/")

Actions are always in the robot's units: a config with ``action_low`` /
``action_high`` (``pcflow train`` sets them from the data) maps them to
``[-1, 1]`` inside both stages (``pcflow.data.actions``; the backbone is
built with the same bounds, so it stays usable on its own); a config without them (checkpoints from before
normalisation) feeds them raw.

Next depth in rollouts: geometric by default (``pcflow.geometry.depth``);
``set_depth_estimator`` plugs in a learned one (e.g. Depth Anything v2 from a local folder).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import torch
from torch import nn

from backbones import make_backbone, moving_point_errors, train_backbone, unrolled_flow_loss
from pcflow._checks import check_int, check_positive, check_tensor
from pcflow.data.actions import check_action_bounds, network_actions, push_action, require_past_actions
from pcflow.data.batch import TransitionBatch
from pcflow.data.datasets import WindowBatch
from pcflow.errors import CheckpointError, file_message
from pcflow.geometry.depth import carry_colors, carry_flow, geometric_next_depth, motion_footprint
from pcflow.geometry.frames import RGBDFrame
from pcflow.io import (
    PRETRAINED_CONFIG,
    PRETRAINED_WEIGHTS,
    check_pretrained_weights,
    load_safetensors,
    read_pretrained,
    write_pretrained,
)
from pcflow.models.generator import SCHEDULERS, GeneratorConfig
from pcflow.models.variants import VARIANTS, Variant, VariantName, get_variant
from pcflow.optim import optimise

__all__ = [
    "Prediction",
    "Rollout",
    "WorldModel",
    "WorldModelConfig",
    "train_world_model",
    "world_model_config",
]

CONFIG_NAME, WEIGHTS_NAME = PRETRAINED_CONFIG, PRETRAINED_WEIGHTS
FORMAT = "pcflow.world_model"


@dataclass
class WorldModelConfig:
    """Options of ``WorldModel`` (JSON round-trips through ``to_dict`` / ``from_dict``).

    Attributes:
        variant: a name in ``VARIANTS``.
        action_dim: ``A``.
        backbone: stage-1 registry name (``unet2d``, ``minkunet34b``); None for
            ``vanilla`` / ``gtflow``.
        backbone_preset: the backbone's named preset (e.g. ``"tiny"``).
        backbone_options: further backbone config overrides.
        generator: stage 2 (``GeneratorConfig``).
        alpha: weight of ``L_flow`` in the joint loss (paper 1).
        num_inference_steps: sampler steps (paper 20; the pixel presets of
            ``world_model_config`` use 2, measured to match 20).
        scheduler: ``"pndm"`` (paper) or ``"ddim"`` (the pixel presets').
        depth_fill_iterations: hole-fill rounds of the geometric next depth.
        action_low, action_high: ``A`` floats each: actions in ``[low, high]``
            reach both stages as ``[-1, 1]`` (None: raw, the official code's
            behaviour and that of checkpoints written before this option).
        action_history: ``k``, the earlier actions both stages also see (``past_actions``,
            oldest first; ``pcflow.data.actions``). 0, the paper's set-up, for every
            built-in preset; checkpoints written before this option load with 0.
        copy_static_threshold_m: outside the pixels the step's flow touches (the points moving by more
            than this many metres, where they are and where they land:
            ``motion_footprint``), the next frame copies frame t instead of
            stage 2's sample, and the points below the threshold keep their depth, so a rollout's static
            scene cannot drift. None (the paper's): stage 2 paints every pixel. Variants with flow only;
            it acts at sampling time, so a trained checkpoint can switch it on (``predict``/``rollout``'s
            argument of that name, ``pcflow eval --copy-static-mm``).
        copy_static_dilation: pixels that footprint is grown by (its edges, shadows, a flow a little off).
        carry_stage1_colors: in a rollout, stage 1 reads the context frame's colours carried along by its
            own flow, z-buffered as the next depth is (``carry_colors``; stage 2's
            sample where no point lands), instead of stage 2's sample (False, the paper's). Stage 2 always
            reads its own sample. Variants with a stage 1 only; it acts at sampling time (``rollout``'s
            argument of that name, ``pcflow eval --carry-stage1-colors``).
    """

    variant: VariantName = "flowdreamer"
    action_dim: int = 2
    # defaults are the "small" CPU size (world_model_config(..., size="small"))
    backbone: str | None = "unet2d"
    backbone_preset: str | None = "tiny"
    backbone_options: dict[str, Any] = field(
        default_factory=lambda: {"base_channels": 16, "norm_groups": 8, "action_embed_dim": 64})
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    alpha: float = 1.0
    num_inference_steps: int = 20
    scheduler: Literal["pndm", "ddim"] = "pndm"
    depth_fill_iterations: int = 2
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None
    action_history: int = 0
    copy_static_threshold_m: float | None = None
    copy_static_dilation: int = 2
    carry_stage1_colors: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.generator, dict):
            self.generator = GeneratorConfig(**self.generator)
        variant = get_variant(self.variant)
        self.action_dim = check_int("action_dim", self.action_dim)
        self.action_low, self.action_high = check_action_bounds(self.action_low, self.action_high, self.action_dim)
        self.action_history = check_int("action_history", self.action_history, minimum=0)
        shared = sorted({"action_low", "action_high", "action_history"} & set(self.backbone_options))
        if shared:
            raise ValueError(f"set {'/'.join(shared)} on the world model, not in backbone_options: "
                             "both stages take the world model's")
        if (self.backbone is None) == variant.has_backbone:
            need = "needs a backbone" if variant.has_backbone else "has no flow backbone (set backbone=None)"
            raise ValueError(f"variant {self.variant!r} {need}")
        if self.copy_static_threshold_m is not None:
            if not variant.uses_flow:
                raise ValueError(f"variant {self.variant!r} has no flow to tell the static scene by: "
                                 "leave copy_static_threshold_m None")
            self.copy_static_threshold_m = check_positive("copy_static_threshold_m", self.copy_static_threshold_m)
        self.copy_static_dilation = check_int("copy_static_dilation", self.copy_static_dilation, minimum=0)
        if not isinstance(self.carry_stage1_colors, bool):
            raise ValueError(f"carry_stage1_colors must be a bool, got {self.carry_stage1_colors!r}")
        if self.carry_stage1_colors and not variant.has_backbone:
            raise ValueError(f"variant {self.variant!r} has no stage 1 to carry colours for: "
                             "leave carry_stage1_colors False")
        if not self.alpha >= 0:
            raise ValueError(f"alpha must be >= 0, got {self.alpha!r}")
        if self.scheduler not in SCHEDULERS:
            raise ValueError(f"unknown scheduler {self.scheduler!r}; available: {list(SCHEDULERS)}")
        if self.num_inference_steps < 1:
            raise ValueError(f"num_inference_steps must be >= 1, got {self.num_inference_steps}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def build_backbone(self):
        """Stage 1 as this config describes it, freshly initialised (None for a variant without one): what
        ``WorldModel`` holds, and what ``pcflow train --stage1-only`` trains alone."""
        if self.backbone is None:
            return None
        return make_backbone(self.backbone, self.backbone_preset, action_dim=self.action_dim,
                             action_low=self.action_low, action_high=self.action_high,
                             action_history=self.action_history, **self.backbone_options)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldModelConfig:
        """The config of ``to_dict``'s ``data``; an unknown or mistyped field raises ``ValueError`` naming it
        (``generator.<field>`` for the generator's)."""
        _check_fields(cls, data, "")
        if isinstance(data.get("generator"), dict):
            _check_fields(GeneratorConfig, data["generator"], "generator.")
        try:
            return cls(**data)
        except (TypeError, KeyError, AttributeError) as e:  # a value of the right type the checks cannot use
            raise ValueError(f"world-model config is invalid ({type(e).__name__}: {e})") from e


def _describe(hint) -> str:
    """A type annotation in words: ``int``, ``one of ['pndm', 'ddim']``, ``float or None``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return f"one of {list(args)}"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if hint is type(None):
        return "None"
    if origin in (tuple, list):
        return "a list of " + _describe(args[0]) + "s" if args else "a list"
    if origin is dict or hint is dict:
        return "an object"
    return getattr(hint, "__name__", str(hint))


def _fits(value, hint) -> bool:
    """Whether a JSON value fits a field annotation (containers' items checked for tuples; unknown hints pass)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if origin is Literal:
        return value in args
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is dict or hint is dict:
        return isinstance(value, dict)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return False
        items = args[:1] if len(args) == 2 and args[1] is Ellipsis or origin is list else args
        if len(items) == 1:
            return all(_fits(v, items[0]) for v in value)
        return len(value) == len(items) and all(_fits(v, a) for v, a in zip(value, items))
    if dataclasses.is_dataclass(hint):
        return isinstance(value, (dict, hint))
    return True


def _check_fields(cls, data, prefix: str) -> None:
    """``data`` must be a dict of ``cls``'s fields, each of its annotated type: else a ``ValueError`` naming it."""
    if not isinstance(data, dict):
        raise ValueError(f"world-model config {prefix.rstrip('.') or 'entry'} must be a JSON object, "
                         f"got {type(data).__name__}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise ValueError(f"world-model config has unknown field(s) {[prefix + k for k in unknown]} (a typo, or a "
                         f"checkpoint of a newer pcflow); known: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    for name, value in data.items():
        if not _fits(value, hints[name]):
            raise ValueError(f"world-model config field {prefix + name!r} must be {_describe(hints[name])}, "
                             f"got {type(value).__name__} {value!r}")


#: model sizes: generator preset, unet2d backbone preset/options
_SIZES: dict[str, dict[str, Any]] = {
    "tiny": {"generator": "tiny", "backbone_preset": "tiny", "backbone_options": {}},
    "small": {"generator": "small", "backbone_preset": "tiny",
              "backbone_options": {"base_channels": 16, "norm_groups": 8, "action_embed_dim": 64}},
    "sd21": {"generator": "sd21", "backbone_preset": None, "backbone_options": {}},
}

#: Sampler per size. The pixel presets predict the clean target and start at t = 999 ("trailing"), so
#: DDIM with 2 steps matches 20 steps (measured on push: 11.50 vs 11.47 dB moving-region rollout PSNR,
#: 4.5x faster; docs/notes/2026-12-15-learned-dynamics.md, "Sampler steps vs quality"); SD 2.1 keeps the
#: paper's PNDM with 20 steps.
_SAMPLERS: dict[str, dict[str, Any]] = {
    "tiny": {"scheduler": "ddim", "num_inference_steps": 2},
    "small": {"scheduler": "ddim", "num_inference_steps": 2},
    "sd21": {"scheduler": "pndm", "num_inference_steps": 20},
}


def world_model_config(variant: str = "flowdreamer", size: str = "small", pretrained_path: str | None = None,
                       **overrides: Any) -> WorldModelConfig:
    """A named preset: ``variant`` x ``size`` (``tiny`` for tests, ``small`` the CPU default, ``sd21``).

    ``size="sd21"`` needs ``pretrained_path``, a local SD 2.1(-base) diffusers
    folder. ``overrides`` set ``WorldModelConfig`` fields; a ``generator``
    dict there updates the preset's generator fields.
    """
    backbone = get_variant(variant).backbone
    if size not in _SIZES:
        raise ValueError(f"unknown size {size!r}; sizes: {sorted(_SIZES)}")
    preset = _SIZES[size]
    generator = dict(GeneratorConfig.PRESETS[preset["generator"]])
    if pretrained_path is not None:
        generator["pretrained_path"] = str(pretrained_path)
    generator.update(overrides.pop("generator", {}))
    # MinkUNet34B has one small preset; the unet2d options above do not apply to it
    fields: dict[str, Any] = {
        "variant": variant, "backbone": backbone,
        "backbone_preset": "tiny" if backbone == "minkunet34b" and size != "sd21" else preset["backbone_preset"],
        "backbone_options": dict(preset["backbone_options"]) if backbone == "unet2d" else {},
        "generator": GeneratorConfig(**generator),
        **_SAMPLERS[size],
    }
    if backbone is None:
        fields["backbone_preset"] = None
    fields.update(overrides)
    return WorldModelConfig(**fields)


class Prediction(NamedTuple):
    """One predicted step (unpacks as ``next_rgb, flow, next_depth``).

    Attributes:
        next_rgb: ``(B, 3, H, W)`` in ``[0, 1]``.
        flow: ``(B, 3, H, W)`` the flow that stage 1 predicted (or was given),
            metres, camera frame of t; zeros for ``vanilla``.
        next_depth: ``(B, 1, H, W)`` metres, 0 = invalid.
    """

    next_rgb: torch.Tensor
    flow: torch.Tensor
    next_depth: torch.Tensor


class Rollout(NamedTuple):
    """``T`` predicted steps: ``rgb`` ``(B, T, 3, H, W)``, ``flows`` ``(B, T, 3, H, W)``, ``depths`` ``(B, T, 1, H, W)``."""

    rgb: torch.Tensor
    flows: torch.Tensor
    depths: torch.Tensor


def _static_zeroed(point_flow: torch.Tensor, threshold_m: float) -> torch.Tensor:
    """``point_flow`` ``(P, 3)`` with the points that move by no more than ``threshold_m`` held still."""
    return point_flow * (point_flow.norm(dim=1, keepdim=True) > threshold_m)


def _rng(device: torch.device, seed: int | None, generator: torch.Generator | None) -> torch.Generator | None:
    if seed is not None and generator is not None:
        raise ValueError("pass seed or generator, not both")
    if seed is not None:
        return torch.Generator(device=device).manual_seed(int(seed))
    return generator


class WorldModel(nn.Module):
    """RGB-D frame + action -> next RGB (and flow, next depth). See the module docstring."""

    def __init__(self, config: WorldModelConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = config.build_backbone()
        self.generator = config.generator.build(config.action_dim * (config.action_history + 1),
                                                use_flow=self.spec.uses_flow)
        if self.frozen_stage1:
            self.backbone.requires_grad_(False)
        # a learned next-depth model is external (its own weights and path), so it is kept out of the
        # module tree: checkpoints hold the world model only
        self.__dict__["depth_estimator"] = None

    # ---------------------------------------------------------------- properties
    @property
    def variant(self) -> str:
        """The variant's name (``spec`` has what it is)."""
        return self.config.variant

    @property
    def spec(self) -> Variant:
        """The variant's record in ``VARIANTS``."""
        return VARIANTS[self.config.variant]

    @property
    def frozen_stage1(self) -> bool:
        return self.spec.frozen_stage1

    @property
    def device(self) -> torch.device:
        return next(self.generator.unet.parameters()).device

    def train(self, mode: bool = True) -> WorldModel:
        super().train(mode)
        if self.frozen_stage1:
            self.backbone.eval()
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters an optimiser should update (not the frozen VAE, not SepTrain's stage 1)."""
        return [p for p in self.parameters() if p.requires_grad]

    def set_depth_estimator(self, estimator: Callable[[torch.Tensor], torch.Tensor] | None) -> None:
        """Use ``estimator(rgb (B,3,H,W)) -> depth (B,1,H,W)`` for the next depth instead of geometry (None: geometric)."""
        self.__dict__["depth_estimator"] = estimator

    def normalize_actions(self, actions: torch.Tensor, past_actions: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, A)`` robot-unit actions (and their ``(B, k, A)`` history) as stage 2 sees them: ``[-1, 1]`` at
        the config's bounds, the history appended (``network_actions``; the backbone
        applies the same map itself)."""
        return network_actions(actions, past_actions, self.config.action_history, self.config.action_low,
                               self.config.action_high)

    # ------------------------------------------------------------------ checks
    def _check(self, frame: RGBDFrame, actions: torch.Tensor, past_actions: torch.Tensor | None = None) -> None:
        if not isinstance(frame, RGBDFrame):
            raise ValueError(f"frame must be an RGBDFrame, got {type(frame).__name__}")
        B, A, k = frame.batch_size, self.config.action_dim, self.config.action_history
        check_tensor("actions", actions, (B, A), floating=True)
        if past_actions is not None and k:
            check_tensor("past_actions", past_actions, (B, k, A), floating=True)

    def _flow_argument(self, frame: RGBDFrame, flow: torch.Tensor | None) -> None:
        if flow is not None:
            if not self.spec.uses_flow:
                raise ValueError(f"the {self.variant} world model has no flow input: pass flow=None")
            check_tensor("flow", flow, (frame.batch_size, 3, frame.height, frame.width), floating=True)
        elif self.spec.gt_flow:
            raise ValueError(f"the {self.variant} world model is fed ground-truth flow: pass flow= (B, 3, H, W)")

    # -------------------------------------------------------------- stage 1
    @property
    def reads_previous_flow(self) -> bool:
        """Whether stage 1 reads the previous step's flow (its ``use_previous_flow``)."""
        return self.backbone is not None and self.backbone.config.use_previous_flow

    def _stage1(self, batch: TransitionBatch):
        """Backbone prediction on a batch; no autograd graph for SepTrain's frozen stage 1."""
        points = batch.frame.to_points(with_colors=False)
        if self.frozen_stage1:
            with torch.no_grad():
                return self.backbone.predict_transitions(batch, points)
        return self.backbone.predict_transitions(batch, points)

    # ------------------------------------------------------------- training
    def training_step(self, batch: TransitionBatch | WindowBatch,
                      generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Single-step losses on ``batch``.

        Returns ``{"loss": total (differentiable), "diffusion": L_diff}`` plus,
        for the variants with a backbone, ``"flow": L_flow`` (stage 1's loss in
        its scaled units) and, for the log, ``"flow_epe_moving_mm"`` /
        ``"zero_flow_epe_moving_mm"``: the batch's end-point error on moving
        points and that of predicting no motion (NaN when nothing moves). For
        SepTrain ``flow`` is reported but not in ``loss`` (stage 1 is frozen).
        ``generator`` seeds the diffusion noise and timesteps.

        A ``TransitionBatch`` is teacher-forced (the paper). A ``WindowBatch`` of ``K`` steps
        (a jointly trained stage 1 only) also trains stage 1 on its own rollouts: a step ``k`` is drawn
        from ``[0, K)`` (``generator``), the losses above are those of the true transition ``k``, and
        ``L_flow`` is the mean of stage 1's loss on true frame ``k`` and on its own ``k``-step rollout
        from frame 0 (``backbones.own_rollout``, the frames a world-model rollout with
        ``carry_stage1_colors`` gives it; the logged moving-point errors stay those on the true frame).
        """
        if isinstance(batch, WindowBatch):
            return self._unrolled_training_step(batch, generator)
        if not isinstance(batch, TransitionBatch):
            raise ValueError(f"batch must be a TransitionBatch or a WindowBatch, got {type(batch).__name__}")
        return self._training_step(batch, generator)

    def _unrolled_training_step(self, windows: WindowBatch, generator: torch.Generator | None):
        if self.backbone is None or not self.spec.joint:
            raise ValueError(f"training on stage 1's own rollouts needs a jointly trained stage 1; the {self.variant} "
                             "world model has none: pass a TransitionBatch")
        device = generator.device if generator is not None else "cpu"
        k = int(torch.randint(windows.length, (1,), generator=generator, device=device))
        losses = self._training_step(windows.transition(k), generator)
        if k:
            losses["flow"] = unrolled_flow_loss(self.backbone, windows, k, losses["flow"])
            losses["loss"] = losses["diffusion"] + self.config.alpha * losses["flow"]
        return losses

    def _training_step(self, batch: TransitionBatch, generator: torch.Generator | None) -> dict[str, torch.Tensor]:
        frame = batch.frame
        self._check(frame, batch.actions, batch.past_actions)
        require_past_actions(batch.past_actions, self.config.action_history, "world model")
        losses: dict[str, torch.Tensor] = {}
        if self.backbone is not None:
            prediction = self._stage1(batch)
            flow = prediction.image
            losses["flow"] = self.backbone.loss(prediction, batch)
            losses.update(moving_point_errors(prediction, batch, self.backbone.config.moving_threshold_m))
        elif self.spec.gt_flow:
            flow = batch.flow * batch.flow_valid
        else:
            flow = None
        latent = self.generator.latent
        z_t, z_next = latent.encode(frame.rgb), latent.encode(batch.next_frame.rgb)
        losses["diffusion"] = self.generator.loss(z_next, z_t, frame.depth, flow,
                                                  self.normalize_actions(batch.actions, batch.past_actions), generator,
                                                  self._warped_context(frame, flow))
        losses["loss"] = losses["diffusion"]
        if self.spec.joint:
            losses["loss"] = losses["diffusion"] + self.config.alpha * losses["flow"]
        return losses

    def train_stage1(self, batches: Iterable[TransitionBatch], steps: int, lr: float = 1e-4, seed: int = 0) -> list[float]:
        """SepTrain's first stage: fit the backbone on flow alone, then freeze it. Returns the flow losses."""
        if not self.frozen_stage1:
            raise ValueError(f"train_stage1 is SepTrain's first stage; variant {self.variant!r} trains stage 1 jointly")
        self.backbone.requires_grad_(True)
        try:
            history = train_backbone(self.backbone, batches, steps, lr=lr, seed=seed)
        finally:
            self.backbone.requires_grad_(False)
            self.backbone.zero_grad(set_to_none=True)  # no stale stage-1 gradients once frozen
            self.backbone.eval()
        return history

    # ------------------------------------------------------------ prediction
    @torch.no_grad()
    def predict(self, frame: RGBDFrame, actions: torch.Tensor, *, seed: int | None = None,
                generator: torch.Generator | None = None, num_inference_steps: int | None = None,
                scheduler: str | None = None, flow: torch.Tensor | None = None,
                reverse_flow: bool = False, past_actions: torch.Tensor | None = None,
                copy_static_threshold_m: float | None = None, stage1_rgb: torch.Tensor | None = None,
                previous_flow: torch.Tensor | None = None) -> Prediction:
        """Predict frame t+1 for ``actions`` ``(B, A)``.

        Args:
            frame: frame t, ``B`` samples.
            past_actions: ``(B, k, A)`` the ``k = config.action_history`` actions before ``actions``,
                oldest first, robot units (None: zeros, the robot at rest); ignored when k = 0.
            seed / generator: the sampling noise (same seed -> same sample); neither: torch's global RNG.
            num_inference_steps, scheduler: override the config's sampler.
            flow: ``(B, 3, H, W)`` metres, fed to stage 2 instead of stage 1's
                prediction (required for ``gtflow``; e.g. ground-truth flow).
            reverse_flow: feed stage 2 ``-flow`` (the paper's analysis); the
                next depth still follows the forward flow.
            copy_static_threshold_m: override the config's (None: the config's); the footprint
                follows the forward flow.
            stage1_rgb: ``(B, 3, H, W)`` the colours stage 1 reads instead of ``frame.rgb`` (stage 2 reads
                ``frame.rgb``), e.g. colours carried along a rollout (``carry_stage1_colors``).
            previous_flow: ``(B, 3, H, W)`` metres, the previous step's flow on frame t's pixels, for a
                stage 1 with ``use_previous_flow`` (None: zeros, nothing moving).
        """
        self._check(frame, actions, past_actions)
        self._flow_argument(frame, flow)
        if stage1_rgb is not None:
            check_tensor("stage1_rgb", stage1_rgb, tuple(frame.rgb.shape), floating=True)
            frame_for_stage1 = RGBDFrame(stage1_rgb.to(frame.rgb), frame.depth, frame.intrinsics, frame.T_world_camera)
        else:
            frame_for_stage1 = frame
        copy_static = self._copy_static(copy_static_threshold_m)
        rng = _rng(frame.device, seed, generator)
        was_training = self.training
        self.eval()
        try:
            return self._predict(frame, frame_for_stage1, actions.to(frame.rgb), past_actions, rng,
                                 num_inference_steps or self.config.num_inference_steps,
                                 scheduler or self.config.scheduler, flow, reverse_flow, copy_static, previous_flow)
        finally:
            self.train(was_training)

    @torch.no_grad()
    def _warped_context(self, frame: RGBDFrame, flow_image: torch.Tensor | None) -> torch.Tensor | None:
        """The latent of frame t's colours carried along the flow stage 2 reads (``warped_context``), else None."""
        if not self.generator.config.warped_context:
            return None
        points = frame.to_points()
        point_flow = points.sample_image(flow_image)
        return self.generator.latent.encode(
            carry_colors(points, point_flow, frame.rgb, self.generator.config.warped_fill_radius))

    def _copy_static(self, threshold_m: float | None) -> float | None:
        if threshold_m is None:
            return self.config.copy_static_threshold_m
        if not self.spec.uses_flow:
            raise ValueError(f"the {self.variant} world model has no flow to tell the static scene by: "
                             "pass copy_static_threshold_m=None")
        return check_positive("copy_static_threshold_m", threshold_m)

    def _predict(self, frame, frame_for_stage1, actions, past_actions, rng, steps, scheduler, flow, reverse_flow,
                 copy_static_threshold_m, previous_flow) -> Prediction:
        B, H, W = frame.batch_size, frame.height, frame.width
        points = frame.to_points(with_colors=False)
        if flow is not None:
            flow_image = flow * frame.valid_mask
            point_flow = points.sample_image(flow)
        elif self.backbone is not None:
            prediction = self.backbone(frame_for_stage1, actions, points, past_actions=past_actions,
                                       previous_flow=previous_flow)
            flow_image, point_flow = prediction.image, prediction.flow
        else:
            flow_image, point_flow = None, None
        stage2_flow = -flow_image if (reverse_flow and flow_image is not None) else flow_image
        latent = self.generator.latent
        z_t = latent.encode(frame.rgb)
        z_next = self.generator.sample(z_t, frame.depth, stage2_flow, self.normalize_actions(actions, past_actions), steps,
                                       scheduler, rng, self._warped_context(frame, stage2_flow))
        next_rgb = latent.decode(z_next)
        footprint, depth_flow = None, point_flow
        if copy_static_threshold_m is not None:
            footprint = motion_footprint(points, point_flow, copy_static_threshold_m, self.config.copy_static_dilation)
            next_rgb = torch.where(footprint, next_rgb, frame.rgb)
            # a point below the threshold is static in the depth too: small flow errors would otherwise
            # scatter every object's points a little at each step of a rollout
            depth_flow = _static_zeroed(point_flow, copy_static_threshold_m)
        estimator = self.__dict__["depth_estimator"]
        if estimator is not None:
            next_depth = estimator(next_rgb).to(frame.depth)
        elif point_flow is None:
            # no motion model (vanilla): the scene is assumed static for depth
            next_depth = frame.depth.clone()
        else:
            next_depth = geometric_next_depth(frame, points, depth_flow, self.config.depth_fill_iterations)
        if footprint is not None:
            next_depth = torch.where(footprint, next_depth, frame.depth)
        if flow_image is None:
            flow_image = torch.zeros(B, 3, H, W, dtype=frame.rgb.dtype, device=frame.device)
        return Prediction(next_rgb, flow_image, next_depth)

    @torch.no_grad()
    def rollout(self, frame0: RGBDFrame, actions: torch.Tensor, *, seed: int | None = None,
                generator: torch.Generator | None = None, flows: torch.Tensor | None = None,
                num_inference_steps: int | None = None, scheduler: str | None = None,
                reverse_flow: bool = False, past_actions: torch.Tensor | None = None,
                copy_static_threshold_m: float | None = None, carry_stage1_colors: bool | None = None,
                previous_flow: torch.Tensor | None = None) -> Rollout:
        """Autoregressive rollout from one context frame for ``actions`` ``(B, T, A)``.

        Each predicted RGB and next depth become the next step's frame (same
        camera). ``flows`` ``(B, T, 3, H, W)`` replaces stage 1 at every step
        (required for ``gtflow``). One random stream drives all steps, so a
        seed fixes the whole rollout. ``past_actions`` ``(B, k, A)``: the actions
        before ``actions[:, 0]`` (None: zeros); each step's action then joins the history.
        ``copy_static_threshold_m``: as ``predict``, at every step. ``carry_stage1_colors``: override the
        config's (None: the config's), see ``WorldModelConfig``. ``previous_flow`` ``(B, 3, H, W)``: the
        flow of the step before ``frame0`` on its pixels, for a stage 1 with ``use_previous_flow`` (None:
        zeros); each step's predicted flow is then carried onto the next frame as the next one's
        (``carry_flow``, static points held still as in the depth).
        """
        if not isinstance(frame0, RGBDFrame):
            raise ValueError(f"frame0 must be an RGBDFrame, got {type(frame0).__name__}")
        check_tensor("actions", actions, (frame0.batch_size, "T", self.config.action_dim), floating=True)
        T = actions.shape[1]
        if flows is not None:
            check_tensor("flows", flows, (frame0.batch_size, T, 3, frame0.height, frame0.width), floating=True)
        carry = self._carry_stage1_colors(carry_stage1_colors, flows)
        copy_static = self._copy_static(copy_static_threshold_m)
        rng = _rng(frame0.device, seed, generator)
        B, A, k = frame0.batch_size, self.config.action_dim, self.config.action_history
        history = torch.zeros(B, k, A, dtype=actions.dtype, device=actions.device)
        if past_actions is not None and k:
            check_tensor("past_actions", past_actions, (B, k, A), floating=True)
            history = past_actions.to(actions)
        frame, rgb, out_flows, depths = frame0, [], [], []
        stage1_rgb = frame0.rgb if carry else None
        carry_flows = self.reads_previous_flow and flows is None
        for t in range(T):
            step = self.predict(frame, actions[:, t], generator=rng, flow=None if flows is None else flows[:, t],
                                num_inference_steps=num_inference_steps, scheduler=scheduler, reverse_flow=reverse_flow,
                                past_actions=history, copy_static_threshold_m=copy_static_threshold_m,
                                stage1_rgb=stage1_rgb, previous_flow=previous_flow)
            history = push_action(history, actions[:, t])
            if carry or carry_flows:
                points = RGBDFrame(frame.rgb if stage1_rgb is None else stage1_rgb, frame.depth, frame.intrinsics,
                                   frame.T_world_camera).to_points(with_colors=carry)
                point_flow = points.sample_image(step.flow)
                if copy_static is not None:
                    point_flow = _static_zeroed(point_flow, copy_static)
                if carry:
                    stage1_rgb = carry_colors(points, point_flow, step.next_rgb)
                if carry_flows:
                    previous_flow = carry_flow(points, point_flow)
            rgb.append(step.next_rgb)
            out_flows.append(step.flow)
            depths.append(step.next_depth)
            frame = RGBDFrame(step.next_rgb, step.next_depth, frame.intrinsics, frame.T_world_camera)
        return Rollout(torch.stack(rgb, 1), torch.stack(out_flows, 1), torch.stack(depths, 1))

    def _carry_stage1_colors(self, carry: bool | None, flows: torch.Tensor | None) -> bool:
        if carry is None:
            return self.config.carry_stage1_colors and flows is None
        if carry and (self.backbone is None or flows is not None):
            raise ValueError(f"carry_stage1_colors needs stage 1 to predict the flow; the {self.variant} model "
                             + ("has no stage 1" if self.backbone is None else "was given flows"))
        return bool(carry)

    # ----------------------------------------------------------- checkpoints
    def exported_config(self) -> WorldModelConfig:
        """The config ``save_pretrained`` writes: the whole architecture, a pretrained folder's own configs
        written in, so that no pretrained path is needed to rebuild it."""
        return dataclasses.replace(self.config, generator=self.generator.export_config())

    def architecture(self) -> dict[str, Any]:
        """What decides the function this model computes, every default filled in: ``exported_config``
        with the backbone's whole config in place of its preset and overrides. Two models with equal
        architectures and equal weights compute the same thing; a field added to a config later appears
        in both with its default, so it does not tell a model saved before from one built today."""
        architecture = self.exported_config().to_dict()
        del architecture["backbone_preset"], architecture["backbone_options"]
        architecture["backbone_config"] = None if self.backbone is None else self.backbone.config.to_dict()
        return architecture

    def save_pretrained(self, path: str | Path, trained_on: dict | None = None) -> Path:
        """Write ``config.json`` (``exported_config``, and ``trained_on``: what the data was,
        ``pcflow.io.trained_on``) and ``model.safetensors``."""
        return write_pretrained(path, FORMAT, self.exported_config().to_dict(), self, trained_on)

    @classmethod
    def from_pretrained(cls, path: str | Path, map_location: str | torch.device = "cpu") -> WorldModel:
        """Load a folder written by ``save_pretrained``, or a shipped model by name (``"push64"``,
        ``pcflow.zoo``). Safetensors only; pickles are refused."""
        fix = "undo the hand edit, or re-save the checkpoint (WorldModel.save_pretrained)"
        document, weights = read_pretrained(path, FORMAT, "world-model", "pass the model/ folder of a pcflow run", fix,
                                            error=CheckpointError)
        config_path = weights.parent / CONFIG_NAME
        try:
            config = WorldModelConfig.from_dict(document)
        except ValueError as e:
            raise CheckpointError(file_message(config_path, f"is invalid: {e}", fix), config_path) from e
        try:
            model = cls(config)
        except (ValueError, TypeError, KeyError, IndexError) as e:
            raise CheckpointError(file_message(config_path, f"describes a world model that cannot be built "
                                                            f"({type(e).__name__}: {e})", fix), config_path) from e
        state = load_safetensors(weights, "re-copy it, or re-save the checkpoint", device=map_location,
                                 error=CheckpointError)
        model.load_weights(state, source=str(weights))
        check_pretrained_weights(weights, CheckpointError)
        return model.to(map_location)

    def load_weights(self, state: dict[str, torch.Tensor], source: str = "state dict") -> None:
        """Load ``state`` strictly; a mismatch raises ``CheckpointError`` naming ``source``
        and what does not match."""
        if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
            raise CheckpointError(f"{source} must be a dict of tensors, got {type(state).__name__}"
                                  + (" holding non-tensors" if isinstance(state, dict) else ""))
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        shapes = sorted(f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                        for k in set(own) & set(state) if state[k].shape != own[k].shape)
        if missing or unexpected or shapes:
            def head(items):
                return ", ".join(items[:5]) + (f" (+{len(items) - 5} more)" if len(items) > 5 else "")
            problems = [f"{name}: {head(items)}" for name, items in
                        (("missing", missing), ("unexpected", unexpected), ("shape mismatch", shapes)) if items]
            raise CheckpointError(f"{source} does not match this {self.variant} world model; " + "; ".join(problems)
                                  + ": load it into a model of the variant and size it was saved from (its config.json)")
        self.load_state_dict(state)


def train_world_model(model: WorldModel, batches: Iterable[TransitionBatch], steps: int, lr: float = 1e-4,
                      weight_decay: float = 1e-2, grad_clip_norm: float | None = 1.0,
                      seed: int = 0) -> list[dict[str, float]]:
    """Train ``model`` in place with AdamW on ``WorldModel.training_step`` (the paper: lr 1e-4 constant).

    For SepTrain, call ``WorldModel.train_stage1`` first. ``seed`` fixes
    the diffusion noise and timesteps. Returns every step's losses as floats.
    """
    rng = torch.Generator(device=model.device).manual_seed(seed)
    model.train()
    return optimise(model.trainable_parameters(), lambda batch: model.training_step(batch, generator=rng), batches,
                    steps, model.device, lr=lr, weight_decay=weight_decay, grad_clip_norm=grad_clip_norm)

"""The one interface every flow backbone implements, and the backbone registry.

A backbone maps an RGB-D frame, its point cloud and an action to per-point 3D
scene flow::

    backbone = make_backbone("unet2d", action_dim=2)
    prediction = backbone(frame, actions)          # points default to frame.to_points()
    prediction.points.attribute("flow")           # (P, 3) metres, camera frame of t
    prediction.image, prediction.mask              # (B, 3, H, W) splat + (B, 1, H, W) bool
    loss = backbone.loss(prediction, batch)        # MSE in the config's flow units

Actions are in the robot's units: a config with ``action_low`` / ``action_high``
maps them to ``[-1, 1]`` inside ``FlowBackbone.forward``
(``pcflow.data.actions``; a world model builds its backbone with its own
bounds, so the backbone takes robot units inside it as well as alone).

Flow scale lives in the config (``flow_scale``; the paper regresses flow x 100,
i.e. centimetres): networks produce scaled flow internally, the interface
always speaks metres, and ``FlowBackbone.loss`` compares in scaled units,
so callers never see the scale.

Registry (nerfstudio / LeRobot style): ``name -> config dataclass -> config.build()``.
Each config class has one field per option, defaults that match the paper where
it says something, and named ``PRESETS`` (``"tiny"`` for tests).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from pcflow._checks import check_int, check_tensor
from pcflow.data.actions import check_action_bounds, network_actions, require_past_actions
from pcflow.data.augment import Mirror
from pcflow.data.batch import TransitionBatch, require_previous_flow
from pcflow.errors import CheckpointError, file_message
from pcflow.geometry.frames import RGBDFrame, mirror_vector_image
from pcflow.geometry.points import PointCloud
from pcflow.io import PRETRAINED_CONFIG, check_pretrained_weights, load_safetensors, read_pretrained, write_pretrained
from pcflow.registry import Registry

__all__ = [
    "BACKBONES",
    "BACKBONE_FORMAT",
    "BackboneConfig",
    "FlowBackbone",
    "FLOW_LOSSES",
    "FlowPrediction",
    "available_backbones",
    "backbone_config",
    "end_point_error",
    "load_backbone",
    "make_backbone",
    "point_errors",
    "register_backbone",
]


#: the ``format`` of a backbone's ``save_pretrained`` folder
BACKBONE_FORMAT = "pcflow.backbone"
#: stage-1 losses: the paper's MSE over all points; moving and static points averaged separately, of the
#: squared error or of the end-point error
FLOW_LOSSES = ("mse", "balanced", "balanced_epe")


@dataclass
class FlowPrediction:
    """Per-point flow and its splat onto the image grid.

    Attributes:
        points: the input cloud with a ``flow`` attribute ``(P, 3)``, metres,
            camera frame of t, in the input's point order.
        image: ``(B, 3, H, W)`` the flow splatted onto frame t's pixels (0 where no point).
        mask: ``(B, 1, H, W)`` bool, pixels that carry a point.
    """

    points: PointCloud
    image: torch.Tensor
    mask: torch.Tensor

    @property
    def flow(self) -> torch.Tensor:
        """``(P, 3)`` per-point flow in metres."""
        return self.points.attributes["flow"]


@dataclass
class BackboneConfig:
    """Base of every backbone config: subclasses add their own fields.

    Attributes:
        action_dim: ``A``, the width of the action vectors.
        flow_scale: the network regresses ``flow * flow_scale`` (100: centimetres,
            as in the paper); predictions are returned in metres.
        action_low, action_high: ``A`` floats each: actions in ``[low, high]`` are
            mapped to ``[-1, 1]`` before the network (None: fed raw).
        loss: ``"mse"`` (the paper: mean over all points) or ``"balanced"``: the
            mean over moving points (``|f| > moving_threshold_m``) plus the mean
            over static ones. On a tabletop well under 1 % of the points move, so
            the plain mean is dominated by the static scene and leaves a long
            plateau where predicting zero is optimal. ``"balanced_epe"``: the same
            two means of the end-point error (the L2 norm, what the metrics score)
            instead of its square, so each point's gradient has the same size
            whatever its error and the many nearly right points are not drowned out
            by a few far-off ones (docs/backbones.md).
        moving_threshold_m: what the two balanced losses count as moving, metres per step.
        action_history: ``k``, the earlier actions each prediction also sees (``past_actions``;
            see ``pcflow.data.actions``): the network's action input is ``A * (k + 1)`` wide.
        use_rgb: read the frame's colours (the paper). ``False`` predicts flow from geometry and
            the action alone, so stage 2's predicted RGB cannot mislead it in a rollout
            (docs/backbones.md, "Colours or geometry only").
        rgb_noise_max: colour-noise augmentation (0: off, the paper): in training mode the colours
            the network reads get Gaussian noise of a standard deviation drawn uniformly from
            ``[0, rgb_noise_max]`` per sample (RGB in ``[0, 1]``, clamped), so that stage 1 does not
            depend on colours as clean as the true frames' (a rollout feeds it stage 2's). It draws
            from torch's global generator, which a training run seeds and checkpoints.
        use_previous_flow: also read the previous step's flow on frame t's pixels (``previous_flow``, 3
            more input channels, in the config's flow units): what a body that keeps moving after a push
            (the drawer coasting on its damper) carries from one step into the next, which one frame does
            not show. Datasets load it with ``previous_flow=True``
            (``carried_flows``); rollouts carry the predicted flow along
            (``carry_flow``).
        mirror_normal, mirror_action_signs: mirror averaging over a task's reflection symmetry (both set,
            as a ``Mirror``'s fields; None: off, the paper). In eval mode each
            prediction is the mean of the network's on the input and, reflected back, on the input's
            mirror image (the frame flipped, the action and the previous flow reflected), so it is exactly
            equivariant to the reflection, at two network passes. Training mode runs one pass: train
            with the mirror augmentation so that both views are in distribution. Set it on a trained
            backbone with ``FlowBackbone.set_mirror_average`` (docs/backbones.md).
    """

    #: the registered name (set by ``register_backbone``).
    name: ClassVar[str] = ""
    #: named sets of field overrides, e.g. ``"tiny"`` for tests.
    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}

    action_dim: int = 2
    flow_scale: float = 100.0
    action_low: tuple[float, ...] | None = None
    action_high: tuple[float, ...] | None = None
    loss: str = "mse"
    moving_threshold_m: float = 1e-3
    action_history: int = 0
    use_rgb: bool = True
    rgb_noise_max: float = 0.0
    use_previous_flow: bool = False
    mirror_normal: tuple[float, float, float] | None = None
    mirror_action_signs: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        self.action_dim = check_int("action_dim", self.action_dim)
        self.action_history = check_int("action_history", self.action_history, minimum=0)
        if not self.flow_scale > 0:
            raise ValueError(f"flow_scale must be > 0, got {self.flow_scale!r}")
        self.action_low, self.action_high = check_action_bounds(self.action_low, self.action_high, self.action_dim)
        if self.loss not in FLOW_LOSSES:
            raise ValueError(f"loss must be one of {FLOW_LOSSES}, got {self.loss!r}")
        if not self.moving_threshold_m >= 0:
            raise ValueError(f"moving_threshold_m must be >= 0, got {self.moving_threshold_m!r}")
        if not 0 <= self.rgb_noise_max < float("inf"):
            raise ValueError(f"rgb_noise_max must be a finite number >= 0, got {self.rgb_noise_max!r}")
        if (self.mirror_normal is None) != (self.mirror_action_signs is None):
            raise ValueError("mirror_normal and mirror_action_signs are set together (mirror averaging) or not at all")
        if self.mirror is not None:
            self.mirror_normal, self.mirror_action_signs = self.mirror.world_normal, self.mirror.action_signs
            if len(self.mirror_action_signs) != self.action_dim:
                raise ValueError(f"mirror_action_signs must have action_dim = {self.action_dim} entries, got "
                                 f"{len(self.mirror_action_signs)}")

    @property
    def mirror(self) -> Mirror | None:
        """The reflection of mirror averaging (JSON gives lists: they become tuples), or None when off."""
        if self.mirror_normal is None:
            return None
        return Mirror(tuple(float(x) for x in self.mirror_normal), tuple(float(x) for x in self.mirror_action_signs))

    def build(self) -> FlowBackbone:
        """A freshly initialised module (seed torch's RNG first for a reproducible init); each backbone's
        config returns its own module class."""
        raise NotImplementedError(f"{type(self).__name__} must implement build()")

    @property
    def action_input_dim(self) -> int:
        """Width of the network's action input: the action and its ``action_history`` predecessors."""
        return self.action_dim * (self.action_history + 1)

    def to_dict(self) -> dict[str, Any]:
        """The fields as plain JSON-able values, plus ``"name"``."""
        return {"name": self.name, **dataclasses.asdict(self)}


class FlowBackbone(nn.Module):
    """Base module: checks inputs, builds the cloud, splats, and computes the loss.

    Subclasses implement ``predict_scaled``, which returns the network's
    per-point flow in scaled units (``flow * config.flow_scale``).
    """

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        self.config = config

    def predict_scaled(self, frame: RGBDFrame, actions: torch.Tensor, points: PointCloud,
                       previous_flow: torch.Tensor | None) -> torch.Tensor:
        """``(P, 3)`` flow x ``flow_scale`` for ``points`` (already checked against ``frame``); ``actions``
        ``(B, config.action_input_dim)`` as the network sees them (``network_actions``);
        ``previous_flow`` ``(B, 3, H, W)`` x ``flow_scale`` when ``config.use_previous_flow``, else None."""
        raise NotImplementedError

    def forward(self, frame: RGBDFrame, actions: torch.Tensor, points: PointCloud | None = None,
                past_actions: torch.Tensor | None = None, previous_flow: torch.Tensor | None = None) -> FlowPrediction:
        """Predict per-point flow.

        Args:
            frame: frame t, ``B`` samples of ``H x W``.
            actions: ``(B, A)`` float, ``A = config.action_dim``, in the robot's units.
            points: frame t's cloud, camera frame, with ``pixel_idx`` (needed to
                splat). Default ``frame.to_points()``. Any subset of the frame's
                pixels (in any order within each cloud) is fine.
            past_actions: ``(B, k, A)`` the ``k = config.action_history`` actions before
                ``actions``, oldest first, robot units (None: zeros, at rest); ignored when k = 0.
            previous_flow: ``(B, 3, H, W)`` metres, the previous step's flow on frame t's pixels
                (None: zeros, nothing moving); ignored unless ``config.use_previous_flow``.

        Returns:
            a ``FlowPrediction``, flow in metres.
        """
        points = self.check_inputs(frame, actions, points)
        if self.training and self.config.use_rgb and self.config.rgb_noise_max > 0:
            frame = self._noised_colours(frame)
        flow = self._scaled_flow(frame, actions, points, past_actions, previous_flow)
        mirror = self.config.mirror
        if mirror is not None and not self.training:
            n = mirror.world_normal
            reflected = self._scaled_flow(frame.mirror(n), mirror.actions(actions), points.mirror(n),
                                          mirror.actions(past_actions),
                                          None if previous_flow is None else mirror_vector_image(previous_flow))
            flow = 0.5 * (flow + reflected * reflected.new_tensor([-1.0, 1.0, 1.0]))  # back in this camera's x
        flow = flow / self.config.flow_scale
        points = points.with_attributes(flow=flow)
        image, mask = points.splat("flow")
        return FlowPrediction(points=points, image=image, mask=mask)

    def _scaled_flow(self, frame: RGBDFrame, actions: torch.Tensor, points: PointCloud,
                     past_actions: torch.Tensor | None, previous_flow: torch.Tensor | None) -> torch.Tensor:
        """``(P, 3)`` the network's flow x ``flow_scale`` for robot-unit actions and metre previous flow."""
        actions = network_actions(actions, past_actions, self.config.action_history, self.config.action_low,
                                  self.config.action_high)
        return self.predict_scaled(frame, actions, points, self._previous_flow(frame, previous_flow))

    def set_mirror_average(self, mirror: Mirror | None) -> None:
        """Turn mirror averaging (``BackboneConfig.mirror_normal``) on with ``mirror``'s reflection, or
        off with None; checked as the config checks it, and saved with the backbone."""
        normal, signs = (None, None) if mirror is None else (mirror.world_normal, mirror.action_signs)
        self.config = dataclasses.replace(self.config, mirror_normal=normal, mirror_action_signs=signs)

    def _previous_flow(self, frame: RGBDFrame, previous_flow: torch.Tensor | None) -> torch.Tensor | None:
        """The network's previous-flow input, ``(B, 3, H, W)`` in scaled units (None without the option)."""
        if not self.config.use_previous_flow:
            return None
        if previous_flow is None:
            return frame.depth.new_zeros(frame.batch_size, 3, frame.height, frame.width)
        check_tensor("previous_flow", previous_flow, (frame.batch_size, 3, frame.height, frame.width), floating=True)
        return previous_flow.to(frame.depth) * self.config.flow_scale

    def _noised_colours(self, frame: RGBDFrame) -> RGBDFrame:
        """``frame`` with ``BackboneConfig.rgb_noise_max``'s colour noise (a level per sample)."""
        rgb = frame.rgb
        level = torch.rand(rgb.shape[0], 1, 1, 1, device=rgb.device, dtype=rgb.dtype) * self.config.rgb_noise_max
        noised = (rgb + level * torch.randn_like(rgb)).clamp(0.0, 1.0)
        return dataclasses.replace(frame, rgb=noised)

    def predict_transitions(self, batch: TransitionBatch, points: PointCloud | None = None) -> FlowPrediction:
        """``forward`` on a batch's frame, actions, ``past_actions`` and ``previous_flow``; a backbone
        with an action history or ``use_previous_flow`` refuses a batch loaded without it (zeros would
        silently stand in for every one)."""
        require_past_actions(batch.past_actions, self.config.action_history, "backbone")
        require_previous_flow(batch.previous_flow, self.config.use_previous_flow, "backbone")
        return self(batch.frame, batch.actions, points, past_actions=batch.past_actions,
                    previous_flow=batch.previous_flow)

    def check_inputs(self, frame: RGBDFrame, actions: torch.Tensor, points: PointCloud | None) -> PointCloud:
        """Raise ``ValueError`` on inputs that do not fit together; return the cloud to use."""
        if not isinstance(frame, RGBDFrame):
            raise ValueError(f"frame must be an RGBDFrame, got {type(frame).__name__}")
        B, A = frame.batch_size, self.config.action_dim
        check_tensor("actions", actions, (B, A), floating=True)
        if points is None:
            return frame.to_points(with_colors=False)
        if not isinstance(points, PointCloud):
            raise ValueError(f"points must be a PointCloud or None, got {type(points).__name__}")
        if points.batch_size != B:
            raise ValueError(f"points has batch_size {points.batch_size} but the frame has {B}")
        if points.pixel_idx is None or points.image_size != (frame.height, frame.width):
            raise ValueError(
                f"points must come from this frame: need pixel_idx and image_size {(frame.height, frame.width)}, "
                f"got image_size {points.image_size} (use frame.to_points())"
            )
        return points

    def loss(self, prediction: FlowPrediction, batch: TransitionBatch) -> torch.Tensor:
        """The config's flow loss in scaled units over the predicted points whose
        pixel has ``batch.flow_valid``: the MSE, or for ``"balanced"`` the MSE of
        the moving points plus that of the static ones (the static term alone
        when no point moves). A scalar tensor."""
        error, valid = point_errors(prediction, batch)
        if not bool(valid.any()):
            raise ValueError("no predicted point has valid ground-truth flow")
        squared = (error[valid] * self.config.flow_scale).square().sum(dim=1)
        if self.config.loss == "mse":
            return squared.mean() / 3
        # the epsilon keeps the norm's gradient finite where a static point's error is exactly zero
        per_point = squared / 3 if self.config.loss == "balanced" else (squared + 1e-8).sqrt()
        target = (prediction.flow.detach() - error.detach())[valid]
        moving = target.norm(dim=1) > self.config.moving_threshold_m
        static = per_point[~moving].mean() if bool((~moving).any()) else per_point.new_zeros(())
        return static + (per_point[moving].mean() if bool(moving.any()) else 0.0)

    def save_pretrained(self, path: str | Path, trained_on: dict | None = None) -> Path:
        """Write ``config.json`` (the registered name and every option, and ``trained_on``: what the data was,
        ``pcflow.io.trained_on``) and ``model.safetensors``.

        A stage 1 trained alone (``train_backbone``) reloads with
        ``load_backbone``, e.g. for 3-D flow planning (``pcflow plan --model FOLDER --cost flow``).
        """
        return write_pretrained(path, BACKBONE_FORMAT, self.config.to_dict(), self, trained_on)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def point_errors(prediction: FlowPrediction, batch: TransitionBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """``(P, 3)`` predicted minus ground-truth flow (metres) and ``(P,)`` validity."""
    if not isinstance(batch, TransitionBatch):
        raise ValueError(f"batch must be a TransitionBatch, got {type(batch).__name__}")
    points = prediction.points
    B, _, H, W = batch.flow.shape
    if points.batch_size != B or points.image_size != (H, W):
        raise ValueError(f"prediction is for {points.batch_size} frames of {points.image_size} "
                         f"but the batch has {B} of {(H, W)}")
    target = points.sample_image(batch.flow).to(prediction.flow)
    valid = points.sample_image(batch.flow_valid)[:, 0]
    return prediction.flow - target, valid


@torch.no_grad()
def end_point_error(prediction: FlowPrediction, batch: TransitionBatch) -> float:
    """Mean ``|f_hat - f|_2`` in metres over predicted points with valid ground truth."""
    error, valid = point_errors(prediction, batch)
    if not bool(valid.any()):
        raise ValueError("no predicted point has valid ground-truth flow")
    return float(error[valid].norm(dim=1).mean())


# ----------------------------------------------------------------- registry
#: name -> backbone config class (``@register_backbone(name)`` adds one)
BACKBONES: Registry[BackboneConfig] = Registry("backbone")
#: class decorator: register a ``BackboneConfig`` subclass under a name
register_backbone = BACKBONES.register


def available_backbones() -> list[str]:
    """Registered backbone names, sorted."""
    return BACKBONES.names()


def backbone_config(name: str, preset: str | None = None, **overrides: Any) -> BackboneConfig:
    """The config of backbone ``name``: defaults, then ``preset``'s overrides, then ``overrides``."""
    return BACKBONES.config(name, preset, **overrides)


def make_backbone(name: str, preset: str | None = None, **overrides: Any) -> FlowBackbone:
    """Build backbone ``name`` (see ``backbone_config``)."""
    return BACKBONES.build(name, preset=preset, **overrides)


def load_backbone(path: str | Path, map_location: str | torch.device = "cpu") -> FlowBackbone:
    """Load a folder written by ``FlowBackbone.save_pretrained``, or a shipped stage 1 by name
    (``"push64-stage1"``, ``pcflow.zoo``). Safetensors only; pickles are refused."""
    fix = "undo the hand edit, or re-save the backbone (FlowBackbone.save_pretrained)"
    config, weights = read_pretrained(path, BACKBONE_FORMAT, "backbone", "pass a folder FlowBackbone.save_pretrained "
                                      "wrote (a world model's folder loads with WorldModel.from_pretrained)", fix,
                                      error=CheckpointError)
    config_path = weights.parent / PRETRAINED_CONFIG
    try:
        options = dict(config)
        backbone = backbone_config(options.pop("name"), **options).build()
    except (ValueError, TypeError, KeyError) as e:
        raise CheckpointError(file_message(config_path, f"describes a backbone that cannot be built "
                                                        f"({type(e).__name__}: {e})", fix), config_path) from e
    state = load_safetensors(weights, "re-copy it, or re-save the backbone", device=map_location,
                             error=CheckpointError)
    try:
        backbone.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(file_message(weights, f"does not match its config.json ({e})", fix), weights) from e
    check_pretrained_weights(weights, CheckpointError)
    return backbone.to(map_location)

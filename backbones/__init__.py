"""Interchangeable flow backbones: RGB-D frame + action -> per-point 3D scene flow.

``make_backbone(name, preset=None, **options)`` builds one by name; every
backbone is a ``FlowBackbone`` with one interface (see ``backbones.base``).
Registered: ``unet2d`` (conditional 2-D U-Net, pure torch) and ``minkunet34b``
(sparse-conv MinkUNet34B with FiLM; MinkowskiEngine is imported only when one
is built). ``train_backbone`` trains any of them on flow alone.
"""

from backbones.base import (
    BACKBONE_FORMAT,
    BACKBONES,
    FLOW_LOSSES,
    BackboneConfig,
    FlowBackbone,
    FlowPrediction,
    available_backbones,
    backbone_config,
    end_point_error,
    load_backbone,
    make_backbone,
    point_errors,
    register_backbone,
)
from backbones.minkunet import MinkUNet34BFlow, MinkUNet34BFlowConfig
from backbones.training import (
    evaluate_backbone,
    evaluate_backbone_rollout,
    moving_point_errors,
    own_rollout,
    rollout_batches,
    train_backbone,
    unrolled_flow_loss,
)
from backbones.unet2d import UNet2DFlow, UNet2DFlowConfig

__all__ = [
    "BACKBONE_FORMAT",
    "BACKBONES",
    "FLOW_LOSSES",
    "BackboneConfig",
    "FlowBackbone",
    "FlowPrediction",
    "MinkUNet34BFlow",
    "MinkUNet34BFlowConfig",
    "UNet2DFlow",
    "UNet2DFlowConfig",
    "available_backbones",
    "backbone_config",
    "end_point_error",
    "evaluate_backbone",
    "evaluate_backbone_rollout",
    "moving_point_errors",
    "own_rollout",
    "rollout_batches",
    "load_backbone",
    "make_backbone",
    "point_errors",
    "register_backbone",
    "train_backbone",
    "unrolled_flow_loss",
]

"""MinkUNet34B on the voxelised point cloud, with FiLM for the action (the paper's MinkNet baseline).

The architecture is MinkowskiEngine's example MinkUNet34B (docs/backbones.md
"MinkUNet34B"): BasicBlock (two 3x3x3 convs, residual, expansion 1), LAYERS
(2, 3, 4, 6, 2, 2, 2, 2), PLANES (32, 64, 128, 256, 256, 128, 64, 32),
INIT_DIM 32; a kernel-5 stride-1 stem; four kernel-2 stride-2 convs each
followed by a stage; four kernel-2 stride-2 transposed convs, each concatenated
with the matching encoder output and followed by a stage; a 1x1 conv to 3
channels (flow x ``flow_scale``). Convolutions have no bias except the last,
as in the example.

Every one of its 62 BatchNorms is replaced by ``FiLMNorm``: a per-sample
instance norm without affine parameters (each sample's voxels are normalised
by their own statistics, so batch size 1 works, which plain BatchNorm does not),
then ``x * (1 + gamma) + beta`` with ``gamma, beta`` a zero-initialised linear
map of an action embedding, gathered per voxel through the sparse tensor's
batch index ``x.C[:, 0]`` (row order in a sparse tensor is arbitrary). At init
the output does not depend on the action; after one optimiser step it does.

Input: the cloud voxelised by ``pcflow.PointCloud.voxelize`` (voxels
``floor(position / voxel_size)`` per cloud, the ``[batch, i, j, k]``
coordinates MinkowskiEngine takes) with features xyz (metres) + RGB in
``[-1, 1]`` (xyz only when ``use_rgb=False``) + the scaled previous flow (with
``use_previous_flow``), averaged per voxel. Output: every input point gets its voxel's
flow (``gather``), in the input's
point order.

MinkowskiEngine is imported when the module is built, not when this file is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from backbones.base import BackboneConfig, FlowBackbone, register_backbone
from pcflow._checks import check_int
from pcflow._optional import require
from pcflow.geometry.frames import RGBDFrame
from pcflow.geometry.points import PointCloud

__all__ = ["FiLMNorm", "MinkUNet34BFlow", "MinkUNet34BFlowConfig", "import_minkowski"]

LAYERS = (2, 3, 4, 6, 2, 2, 2, 2)
PLANES = (32, 64, 128, 256, 256, 128, 64, 32)
INIT_DIM = 32


def import_minkowski():
    """``import MinkowskiEngine`` with an error that says how to get it."""
    return require("MinkowskiEngine")


@register_backbone("minkunet34b")
@dataclass
class MinkUNet34BFlowConfig(BackboneConfig):
    """Options of ``MinkUNet34BFlow``.

    Attributes:
        voxel_size: voxel edge in metres (the paper gives none; 1 cm resolves
            tabletop objects at 0.5-1 m).
        width_multiplier: scales PLANES and INIT_DIM (1 = the exact MinkUNet34B;
            tests use 0.25).
        action_embed_dim: width of the action MLP's output that drives FiLM.
        norm_eps: epsilon of the per-sample instance norm.
    """

    PRESETS: ClassVar[dict] = {
        "paper": {},
        "tiny": {"width_multiplier": 0.25, "action_embed_dim": 32, "voxel_size": 0.03},
    }

    voxel_size: float = 0.01
    width_multiplier: float = 1.0
    action_embed_dim: int = 256
    norm_eps: float = 1e-5

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("voxel_size", "width_multiplier", "norm_eps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        self.action_embed_dim = check_int("action_embed_dim", self.action_embed_dim)

    def build(self) -> MinkUNet34BFlow:
        return MinkUNet34BFlow(self)

    @property
    def planes(self) -> tuple[int, ...]:
        return tuple(max(1, round(p * self.width_multiplier)) for p in PLANES)

    @property
    def init_dim(self) -> int:
        return max(1, round(INIT_DIM * self.width_multiplier))


class FiLMNorm(nn.Module):
    """Per-sample instance norm of sparse features, then ``x * (1 + gamma) + beta``.

    Shapes: ``x`` a sparse tensor with ``(N, C)`` features, ``emb`` ``(B, E)``
    -> a sparse tensor on the same coordinates.
    """

    def __init__(self, channels: int, embed_dim: int, eps: float) -> None:
        super().__init__()
        self.eps = eps
        self.film = nn.Linear(embed_dim, 2 * channels)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def forward(self, x, emb: torch.Tensor):
        ME = import_minkowski()
        features = x.F
        batch = x.C[:, 0].long()  # the only reliable link from a row to its sample
        B = emb.shape[0]
        count = torch.bincount(batch, minlength=B).clamp_min(1).to(features)[:, None]
        mean = features.new_zeros(B, features.shape[1]).index_add_(0, batch, features) / count
        centred = features - mean[batch]
        var = features.new_zeros(B, features.shape[1]).index_add_(0, batch, centred.square()) / count
        gamma, beta = self.film(emb).chunk(2, dim=1)
        out = centred * torch.rsqrt(var[batch] + self.eps) * (1 + gamma[batch]) + beta[batch]
        return ME.SparseTensor(out, coordinate_map_key=x.coordinate_map_key, coordinate_manager=x.coordinate_manager)


class BasicBlock(nn.Module):
    """ME's BasicBlock (expansion 1) with FiLM norms: conv3-norm-ReLU-conv3-norm, + residual, ReLU."""

    def __init__(self, ME, in_channels: int, channels: int, embed_dim: int, eps: float) -> None:
        super().__init__()
        self.conv1 = ME.MinkowskiConvolution(in_channels, channels, kernel_size=3, dimension=3)
        self.norm1 = FiLMNorm(channels, embed_dim, eps)
        self.conv2 = ME.MinkowskiConvolution(channels, channels, kernel_size=3, dimension=3)
        self.norm2 = FiLMNorm(channels, embed_dim, eps)
        self.relu = ME.MinkowskiReLU()
        # As in ME's ResNetBase._make_layer: a 1x1 conv + norm when the width changes.
        self.downsample = None
        if in_channels != channels:
            self.downsample = ME.MinkowskiConvolution(in_channels, channels, kernel_size=1, dimension=3)
            self.downsample_norm = FiLMNorm(channels, embed_dim, eps)

    def forward(self, x, emb: torch.Tensor):
        out = self.relu(self.norm1(self.conv1(x), emb))
        out = self.norm2(self.conv2(out), emb)
        residual = x if self.downsample is None else self.downsample_norm(self.downsample(x), emb)
        return self.relu(out + residual)


class Stage(nn.ModuleList):
    """``depth`` BasicBlocks, the first one changing the width."""

    def __init__(self, ME, in_channels: int, channels: int, depth: int, embed_dim: int, eps: float) -> None:
        super().__init__(
            BasicBlock(ME, in_channels if i == 0 else channels, channels, embed_dim, eps) for i in range(depth))

    def forward(self, x, emb: torch.Tensor):
        for block in self:
            x = block(x, emb)
        return x


class ConvNormReLU(nn.Module):
    """A (transposed) convolution, FiLM norm, ReLU: the stem, the stride-2 steps."""

    def __init__(self, conv: nn.Module, channels: int, embed_dim: int, eps: float, relu: nn.Module) -> None:
        super().__init__()
        self.conv = conv
        self.norm = FiLMNorm(channels, embed_dim, eps)
        self.relu = relu

    def forward(self, x, emb: torch.Tensor):
        return self.relu(self.norm(self.conv(x), emb))


class MinkUNet34BFlow(FlowBackbone):
    """MinkUNet34B with FiLM, predicting per-point flow from the voxelised cloud."""

    config: MinkUNet34BFlowConfig

    def __init__(self, config: MinkUNet34BFlowConfig) -> None:
        super().__init__(config)
        ME = import_minkowski()
        P, init, E, eps = config.planes, config.init_dim, config.action_embed_dim, config.norm_eps
        self.action_mlp = nn.Sequential(nn.Linear(config.action_input_dim, E), nn.SiLU(), nn.Linear(E, E))

        def conv(cin: int, cout: int, kernel: int, stride: int = 1) -> nn.Module:
            return ME.MinkowskiConvolution(cin, cout, kernel_size=kernel, stride=stride, dimension=3)

        def up(cin: int, cout: int) -> nn.Module:
            return ME.MinkowskiConvolutionTranspose(cin, cout, kernel_size=2, stride=2, dimension=3)

        relu = ME.MinkowskiReLU()
        features = 3 * (1 + config.use_rgb + config.use_previous_flow)
        self.stem = ConvNormReLU(conv(features, init, 5), init, E, eps, relu)
        # Encoder: tensor strides 2, 4, 8, 16; each stride-2 conv keeps the width of its input.
        encoder_in = [init, P[0], P[1], P[2]]
        self.down = nn.ModuleList(ConvNormReLU(conv(c, c, 2, 2), c, E, eps, relu) for c in encoder_in)
        self.encoder = nn.ModuleList(
            Stage(ME, encoder_in[i], P[i], LAYERS[i], E, eps) for i in range(4))
        # Decoder: up from stride 16 to 1, concatenating the stride-8, 4, 2, 1 features.
        skips = [P[2], P[1], P[0], init]
        decoder_in = [P[3], P[4], P[5], P[6]]
        self.up = nn.ModuleList(
            ConvNormReLU(up(decoder_in[i], P[4 + i]), P[4 + i], E, eps, relu) for i in range(4))
        self.decoder = nn.ModuleList(
            Stage(ME, P[4 + i] + skips[i], P[4 + i], LAYERS[4 + i], E, eps) for i in range(4))
        self.final = ME.MinkowskiConvolution(P[7], 3, kernel_size=1, bias=True, dimension=3)
        self._initialise_convolutions(ME)

    def _initialise_convolutions(self, ME) -> None:
        # As ME's ResNetBase: Kaiming-normal kernels (fan_out, ReLU).
        for module in self.modules():
            if isinstance(module, (ME.MinkowskiConvolution, ME.MinkowskiConvolutionTranspose)):
                nn.init.kaiming_normal_(module.kernel, mode="fan_out", nonlinearity="relu")

    def sparse_input(self, frame: RGBDFrame, points: PointCloud, previous_flow: torch.Tensor | None = None):
        """The voxelised cloud as a ``ME.SparseTensor`` (features: per-voxel mean xyz, + RGB when
        ``use_rgb``, + the scaled previous flow when given) and its
        ``Voxelization``."""
        ME = import_minkowski()
        features = [points.positions]
        if self.config.use_rgb:
            features.append(points.sample_image(frame.rgb) * 2 - 1)
        if previous_flow is not None:
            features.append(points.sample_image(previous_flow))
        features = torch.cat(features, dim=1).float()
        voxels = points.voxelize(self.config.voxel_size)
        sparse = ME.SparseTensor(features=voxels.mean(features), coordinates=voxels.coords,
                                 minkowski_algorithm=ME.MinkowskiAlgorithm.SPEED_OPTIMIZED, device=features.device)
        return sparse, voxels

    def predict_scaled(self, frame: RGBDFrame, actions: torch.Tensor, points: PointCloud,
                       previous_flow: torch.Tensor | None) -> torch.Tensor:
        ME = import_minkowski()
        if points.num_points == 0:
            raise ValueError("the point cloud is empty")
        sparse, voxels = self.sparse_input(frame, points, previous_flow)
        emb = self.action_mlp(actions.float())
        x = self.stem(sparse, emb)
        skips = [x]
        for down, stage in zip(self.down, self.encoder):
            x = stage(down(x, emb), emb)
            skips.append(x)
        skips.pop()  # the stride-16 output is not a skip
        for up, stage in zip(self.up, self.decoder):
            x = stage(ME.cat(up(x, emb), skips.pop()), emb)
        # the output lives on the input's coordinates, in MinkowskiEngine's row order: look each voxel up
        output = self.final(x)
        per_voxel = output.features_at_coordinates(voxels.coords.to(output.F.dtype))
        return voxels.gather(per_voxel).to(points.positions.dtype)


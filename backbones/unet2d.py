"""A conditional 2-D U-Net flow backbone on the image grid (FlowDreamer's stage 1).

Architecture (after the official FlowDreamer code, docs/backbones.md): input RGB in
``[-1, 1]`` (unless ``use_rgb=False``) + raw metric depth (+ optionally the
camera-frame xyz point map, and the previous step's flow with ``use_previous_flow``),
a residual block per level (conv3x3, GroupNorm, SiLU; two convs and a skip),
4 max-pool levels with widths ``base x (1, 2, 4, 8, 16)`` (128-256-512-1024-2048
in the paper), a transposed-conv decoder that concatenates the encoder output of
each level, and a 1x1 conv to 3 channels (flow x ``flow_scale``). The dense
output is read at each point's pixel, so per-point flow follows the cloud's order.

How the action enters. The official code feeds the action as **one**
cross-attention token; with a single key the softmax weight is always 1, so
the attention output is the same vector at every pixel: a spatially uniform
bias that cannot say *where* the scene moves. Here the action instead
modulates every residual block by FiLM (``h * (1 + gamma) + beta`` after the
first GroupNorm, per channel), so it interacts multiplicatively with the
image features at every level. Optionally (``attention_tokens >= 2``) the two
deepest levels also cross-attend to several learned tokens made from the
action, so different pixels can attend to different tokens. The FiLM and
attention output projections are zero-initialised: at init the output does not
depend on the action (the network starts as an unconditional U-Net); their
gradients are non-zero from the first step, and the action dependence appears
after one optimiser step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from backbones.base import BackboneConfig, FlowBackbone, register_backbone
from pcflow._checks import check_int
from pcflow.geometry.camera import pixel_rays
from pcflow.geometry.frames import RGBDFrame
from pcflow.geometry.points import PointCloud

__all__ = ["UNet2DFlow", "UNet2DFlowConfig"]

#: 4 max-pool levels: widths base x these.
LEVEL_MULTIPLIERS = (1, 2, 4, 8, 16)


@register_backbone("unet2d")
@dataclass
class UNet2DFlowConfig(BackboneConfig):
    """Options of ``UNet2DFlow``.

    Attributes:
        base_channels: width of the first level (paper 128, ~140 M parameters).
        norm_groups: GroupNorm groups (paper 8); must divide ``base_channels``.
        action_embed_dim: width of the action MLP's output that drives FiLM.
        use_xyz: also feed the camera-frame xyz point map (3 more input channels).
        attention_tokens: 0 for FiLM only; ``k >= 2`` adds cross-attention over
            ``k`` action tokens at the two deepest levels (1 is refused: a
            single token collapses to a uniform bias).
        attention_head_dim: channels per attention head.
    """

    PRESETS: ClassVar[dict] = {
        "paper": {},
        "tiny": {"base_channels": 8, "norm_groups": 4, "action_embed_dim": 32},
    }

    base_channels: int = 128
    norm_groups: int = 8
    action_embed_dim: int = 512
    use_xyz: bool = False
    attention_tokens: int = 0
    attention_head_dim: int = 64

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("base_channels", "norm_groups", "action_embed_dim", "attention_head_dim"):
            setattr(self, name, check_int(name, getattr(self, name)))
        if self.base_channels % self.norm_groups:
            raise ValueError(f"norm_groups ({self.norm_groups}) must divide base_channels ({self.base_channels})")
        if self.attention_tokens == 1 or self.attention_tokens < 0:
            raise ValueError(
                f"attention_tokens must be 0 (FiLM only) or >= 2, got {self.attention_tokens}: "
                "with one token the softmax weight is always 1 and attention is a spatially uniform bias"
            )

    def build(self) -> UNet2DFlow:
        return UNet2DFlow(self)


class ResidualBlock(nn.Module):
    """conv3x3 -> GroupNorm (no affine) -> FiLM(action) -> SiLU -> conv3x3 -> GroupNorm -> + skip -> SiLU.

    Shapes: ``x`` ``(B, C_in, H, W)``, ``emb`` ``(B, E)`` -> ``(B, C_out, H, W)``.
    """

    def __init__(self, in_channels: int, out_channels: int, embed_dim: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, padding=1)
        # FiLM supplies the scale and shift, so this norm has no affine parameters.
        self.norm1 = nn.GroupNorm(groups, out_channels, affine=False)
        self.film = nn.Linear(embed_dim, 2 * out_channels)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, out_channels)
        self.skip = nn.Conv2d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.film(emb)[:, :, None, None].chunk(2, dim=1)
        h = F.silu(self.norm1(self.conv1(x)) * (1 + gamma) + beta)
        return F.silu(self.norm2(self.conv2(h)) + self.skip(x))


class ActionCrossAttention(nn.Module):
    """Pixels attend to ``num_tokens`` tokens made from the action embedding.

    Shapes: ``x`` ``(B, C, H, W)``, ``emb`` ``(B, E)`` -> ``(B, C, H, W)`` (residual).
    """

    def __init__(self, channels: int, embed_dim: int, num_tokens: int, head_dim: int, groups: int) -> None:
        super().__init__()
        self.num_tokens = num_tokens
        self.norm = nn.GroupNorm(groups, channels)
        self.tokens = nn.Linear(embed_dim, num_tokens * embed_dim)
        heads = max(1, channels // head_dim)
        self.attention = nn.MultiheadAttention(channels, heads, kdim=embed_dim, vdim=embed_dim, batch_first=True)
        nn.init.zeros_(self.attention.out_proj.weight)
        nn.init.zeros_(self.attention.out_proj.bias)

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        B, C, H, W = x.shape
        tokens = self.tokens(emb).view(B, self.num_tokens, -1)
        query = self.norm(x).flatten(2).transpose(1, 2)  # (B, HW, C)
        out, _ = self.attention(query, tokens, tokens, need_weights=False)
        return x + out.transpose(1, 2).reshape(B, C, H, W)


class UNet2DFlow(FlowBackbone):
    """Conditional 2-D U-Net that predicts dense flow and reads it at the points' pixels.

    Frames of any size work: the input is zero-padded to a multiple of 16 (the
    4 pooling levels) and the output cropped back.
    """

    config: UNet2DFlowConfig

    def __init__(self, config: UNet2DFlowConfig) -> None:
        super().__init__(config)
        c, E, g = config.base_channels, config.action_embed_dim, config.norm_groups
        widths = [c * m for m in LEVEL_MULTIPLIERS]
        self.action_mlp = nn.Sequential(nn.Linear(config.action_input_dim, E), nn.SiLU(), nn.Linear(E, E))
        in_channels = 1 + 3 * (config.use_rgb + config.use_xyz + config.use_previous_flow)
        self.down = nn.ModuleList()
        for w in widths:
            self.down.append(ResidualBlock(in_channels, w, E, g))
            in_channels = w
        self.up = nn.ModuleList(nn.ConvTranspose2d(widths[i + 1], widths[i], 2, stride=2) for i in range(4))
        self.up_blocks = nn.ModuleList(ResidualBlock(2 * widths[i], widths[i], E, g) for i in range(4))
        # The paper's cross-attention sat after the two deepest levels: keep that placement.
        self.attention = nn.ModuleDict()
        if config.attention_tokens:
            for level in (3, 4):
                self.attention[str(level)] = ActionCrossAttention(
                    widths[level], E, config.attention_tokens, config.attention_head_dim, g)
        self.head = nn.Conv2d(widths[0], 3, 1)

    def network_input(self, frame: RGBDFrame, previous_flow: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, C, H, W)``: RGB in [-1, 1] (``use_rgb``), depth in metres (0 = invalid), xyz (``use_xyz``),
        the scaled previous flow (``use_previous_flow``); ``C`` is 1 to 10."""
        parts = ([frame.rgb * 2 - 1] if self.config.use_rgb else []) + [frame.depth]
        if self.config.use_xyz:
            B, H, W = frame.batch_size, frame.height, frame.width
            rays = torch.stack([pixel_rays(frame.camera(i), frame.device, frame.depth.dtype) for i in range(B)])
            parts.append(rays.transpose(1, 2).reshape(B, 3, H, W) * frame.depth)
        if previous_flow is not None:
            parts.append(previous_flow)
        return torch.cat(parts, dim=1)

    def dense_scaled(self, frame: RGBDFrame, actions: torch.Tensor,
                     previous_flow: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, 3, H, W)`` flow x ``flow_scale`` at every pixel (``previous_flow`` as ``predict_scaled``)."""
        x = self.network_input(frame, previous_flow)
        H, W = x.shape[-2:]
        x = F.pad(x, (0, -W % 16, 0, -H % 16))
        emb = self.action_mlp(actions.to(x))
        skips = []
        for level, block in enumerate(self.down):
            if level:
                x = F.max_pool2d(x, 2)
            x = block(x, emb)
            if str(level) in self.attention:
                x = self.attention[str(level)](x, emb)
            skips.append(x)
        for level in reversed(range(4)):
            x = self.up_blocks[level](torch.cat([self.up[level](x), skips[level]], dim=1), emb)
        return self.head(x)[..., :H, :W]

    def predict_scaled(self, frame: RGBDFrame, actions: torch.Tensor, points: PointCloud,
                       previous_flow: torch.Tensor | None) -> torch.Tensor:
        return points.sample_image(self.dense_scaled(frame, actions, previous_flow))


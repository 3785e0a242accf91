"""The flow-conditioned latent diffusion generator (FlowDreamer's stage 2).

The denoiser is a diffusers ``UNet2DConditionModel`` whose input is the
channel concatenation ``[z^k_{t+1}, z_t, c_t]``:

* ``z^k_{t+1}``: the noisy latent of the next frame at diffusion step ``k``;
* ``z_t``: the latent of the current frame (the codec of ``pcflow.models.latents``);
* ``c_t``: depth (metres) and splatted scene flow (``x flow_scale``, centimetres
  by default, as stage 1 regresses it) at image resolution, brought to latent
  size by ``ConditioningEmbedding``, a ControlNet-style conv stack with one
  stride-2 step per halving.

The action enters twice: as ``num_action_tokens`` cross-attention tokens (one
token would collapse to a spatially uniform bias, since softmax over a single
key is always 1) and, optionally, added to the timestep embedding through the
UNet's ``class_embedding`` ("projection" type).

The official code never builds the depth/flow embedding, so its denoiser
ignores depth and flow; here ``c_t`` is always built and always concatenated,
and the tests check that changing either changes the output.

Two ways to build one (``GeneratorConfig``):

* from config (the built-in default, no weights): a small UNet, a pixel-space
  or small-VAE latent;
* from a local Stable Diffusion 2.1(-base) diffusers folder
  (``pretrained_path``): its ``unet``, ``vae`` and ``scheduler``; ``conv_in`` is
  widened for ``z_t`` and ``c_t`` with the new input channels zero-initialised
  and the old weights and bias kept (InstructPix2Pix), so at initialisation the
  widened UNet computes exactly what SD computes; the VAE is frozen.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from pcflow._checks import check_int
from pcflow._optional import require
from pcflow.models.latents import PixelLatent, VAELatent

__all__ = [
    "ActionTokens",
    "ConditioningEmbedding",
    "FlowConditionedGenerator",
    "GeneratorConfig",
    "SCHEDULERS",
    "widen_conv_in",
]

#: Samplers by name; PNDM is the paper's (20 steps).
SCHEDULERS = ("pndm", "ddim")

#: diffusers bookkeeping keys that are not constructor arguments.
_PRIVATE_CONFIG_KEYS = ("_class_name", "_diffusers_version", "_name_or_path", "_use_default_values")

#: The denoiser's input and output widths follow from the latent and c_t, so a
#: stored UNet config never fixes them.
_DERIVED_UNET_KEYS = ("in_channels", "out_channels")


def _import_diffusers():
    return require("diffusers")


def _plain_config(config) -> dict[str, Any]:
    """A diffusers FrozenDict config as plain JSON-able constructor kwargs."""
    out = {}
    for key, value in dict(config).items():
        if key in _PRIVATE_CONFIG_KEYS:
            continue
        out[key] = list(value) if isinstance(value, tuple) else value
    return out


class ConditioningEmbedding(nn.Module):
    """Depth + flow images to latent resolution (ControlNet's conditioning embedding).

    ``conv3x3(in -> c0)``, then per step ``conv3x3(c_i -> c_i), conv3x3 stride 2
    (c_i -> c_{i+1})``, SiLU after each, and ``conv3x3(c_last -> out)``.
    ControlNet zero-initialises the last conv because its output is *added* to
    pretrained features; here it is *concatenated* into ``conv_in``, whose new
    channels are what start at zero for a pretrained UNet, so the last conv
    keeps the default init (a zero one would hide ``c_t`` and block every
    gradient to stage 1 until the first update).

    Shapes: ``(B, in_channels, H, W)`` -> ``(B, out_channels, H / 2^s, W / 2^s)``,
    ``s = len(block_out_channels) - 1``.
    """

    def __init__(self, in_channels: int, block_out_channels: tuple[int, ...], out_channels: int) -> None:
        super().__init__()
        self.conv_in = nn.Conv2d(in_channels, block_out_channels[0], 3, padding=1)
        self.blocks = nn.ModuleList()
        for c_in, c_out in zip(block_out_channels[:-1], block_out_channels[1:]):
            self.blocks.append(nn.Conv2d(c_in, c_in, 3, padding=1))
            self.blocks.append(nn.Conv2d(c_in, c_out, 3, padding=1, stride=2))
        self.conv_out = nn.Conv2d(block_out_channels[-1], out_channels, 3, padding=1)

    def forward(self, condition: torch.Tensor) -> torch.Tensor:
        x = F.silu(self.conv_in(condition))
        for block in self.blocks:
            x = F.silu(block(x))
        return self.conv_out(x)


class ActionTokens(nn.Module):
    """An action ``(B, A)`` as ``(B, num_tokens, dim)`` cross-attention tokens (an MLP)."""

    def __init__(self, action_dim: int, num_tokens: int, dim: int, hidden: int) -> None:
        super().__init__()
        self.num_tokens, self.dim = num_tokens, dim
        self.mlp = nn.Sequential(nn.Linear(action_dim, hidden), nn.SiLU(), nn.Linear(hidden, num_tokens * dim))

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        return self.mlp(actions).view(actions.shape[0], self.num_tokens, self.dim)


def widen_conv_in(unet, in_channels: int) -> None:
    """Widen ``unet.conv_in`` to ``in_channels`` inputs in place (InstructPix2Pix).

    The first ``old`` input channels keep their weights, the bias is kept and
    the new channels are zero, so the output is unchanged as long as the new
    inputs are ignored... which they are, exactly, at initialisation.
    """
    old = unet.conv_in
    if in_channels < old.in_channels:
        raise ValueError(f"cannot narrow conv_in from {old.in_channels} to {in_channels} input channels")
    if in_channels == old.in_channels:
        return
    new = nn.Conv2d(in_channels, old.out_channels, old.kernel_size, old.stride, old.padding,
                    device=old.weight.device, dtype=old.weight.dtype)
    with torch.no_grad():
        new.weight.zero_()
        new.weight[:, : old.in_channels] = old.weight
        new.bias.copy_(old.bias)
    unet.conv_in = new
    unet.register_to_config(in_channels=in_channels)


def _add_action_time_embedding(unet, action_dim: int) -> None:
    """Give ``unet`` a zero-initialised "projection" class embedding of the action.

    diffusers adds ``class_embedding(class_labels)`` to the timestep embedding;
    the last layer starts at zero so a pretrained UNet is unchanged at init.
    """
    from diffusers.models.embeddings import TimestepEmbedding

    if unet.config.class_embed_type is not None:
        if unet.config.class_embed_type != "projection" or unet.config.projection_class_embeddings_input_dim != action_dim:
            raise ValueError(
                f"the UNet already has a class embedding ({unet.config.class_embed_type}, input "
                f"{unet.config.projection_class_embeddings_input_dim}) that cannot take {action_dim}-d actions"
            )
        return
    time_embed_dim = unet.time_embedding.linear_2.out_features
    embedding = TimestepEmbedding(action_dim, time_embed_dim).to(unet.conv_in.weight)
    nn.init.zeros_(embedding.linear_2.weight)
    nn.init.zeros_(embedding.linear_2.bias)
    unet.class_embedding = embedding
    unet.register_to_config(class_embed_type="projection", projection_class_embeddings_input_dim=action_dim)


#: The CPU default denoiser: ~3.3 M parameters, cross-attention at the two finer levels.
SMALL_UNET: dict[str, Any] = {
    "block_out_channels": [32, 64, 128],
    "layers_per_block": 1,
    "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
    "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
    "norm_num_groups": 16,
    "cross_attention_dim": 128,
    # diffusers reads UNet2DConditionModel's ``attention_head_dim`` as the number of heads per level (its
    # documented naming quirk): 32 gave 32 heads of one channel each at the finest level, 10x slower per
    # attention call there. One head of 32 channels per level, as its 32-64-128 widths give.
    "attention_head_dim": [1, 2, 4],
}

PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")

#: DDPM's linear schedule (Ho et al.), the usual one for pixel-space diffusion;
#: SD's "scaled_linear" schedule is tuned for its VAE latents and comes with its folder.
PIXEL_SCHEDULE: dict[str, Any] = {
    "num_train_timesteps": 1000,
    "beta_schedule": "linear",
    "beta_start": 0.0001,
    "beta_end": 0.02,
    # The UNet predicts the clean target (with ``residual``: the frame change). Predicting
    # noise, as SD does, left FlowDreamer at 10 dB after 400 CPU steps where copying the
    # frame scores 25 dB; predicting the target reached 24 dB with the same budget.
    "prediction_type": "sample",
    # DDIM clips its x0 estimate to the data range: an under-trained denoiser's
    # x0 at high noise is its epsilon error amplified ~150x (1/sqrt(alpha_bar)),
    # which otherwise saturates every sample (measured: 4.6 dB -> 17 dB PSNR
    # after 200 steps). PNDM has no such option.
    "clip_sample": True,
    "clip_sample_range": 1.0,
    "set_alpha_to_one": False,
    "steps_offset": 1,
    # Samplers start at t = 999 whatever the number of steps ("trailing", Lin et al. 2024). The default
    # "leading" spacing starts a 1-step sampler at t = 1, i.e. it asks for a clean frame from pure noise
    # labelled almost noise-free: measured on push, 1 DDIM step gave 7 dB instead of 27.
    "timestep_spacing": "trailing",
}


@dataclass
class GeneratorConfig:
    """Options of ``FlowConditionedGenerator``.

    Attributes:
        pretrained_path: a local Stable Diffusion diffusers folder (``unet/``,
            ``vae/``, ``scheduler/``); when set it supplies ``unet``, ``vae``
            and ``scheduler`` and ``latent`` must be ``"vae"``.
        latent: ``"pixel"`` (space-to-depth, no training) or ``"vae"``.
        pixel_factor: the space-to-depth block size (latent = image / factor).
        unet: ``UNet2DConditionModel`` constructor arguments (``in_channels`` /
            ``out_channels`` are derived and must not be given).
        vae: ``AutoencoderKL`` constructor arguments (``latent="vae"`` without
            a pretrained path: a small VAE trained separately, or loaded).
        vae_scaling_factor: latent scale (None: the VAE config's).
        scheduler: noise-schedule config shared by training (DDPM) and the
            samplers (PNDM, DDIM); ``prediction_type`` is ``"epsilon"``,
            ``"v_prediction"`` or ``"sample"`` (the UNet predicts the clean
            target, with ``residual`` the frame change, which is near zero
            almost everywhere and so learnt in few steps; samplers are given
            the noise it implies).
        condition_channels: widths of the depth/flow conv stack; one stride-2
            step per entry after the first, so ``2^(len-1)`` must equal the
            latent's downsampling factor (paper: 16-32-96-256 for SD's 8).
        condition_out_channels: channels of ``c_t`` at latent size (paper 4).
        num_action_tokens: cross-attention tokens per action (>= 2).
        action_hidden: width of the action MLPs.
        action_time_embedding: also add the action to the timestep embedding.
        flow_scale: flow enters ``c_t`` as ``flow * flow_scale`` (100: cm).
        context_noise_max: context-frame noise augmentation (GameNGen, DIAMOND):
            in training, the context latent ``z_t`` gets Gaussian noise of a
            standard deviation drawn uniformly from ``[0, context_noise_max]``
            per sample, and the level enters ``c_t`` as one more constant
            channel; the residual target is taken from the *noised* context, so
            the denoiser learns to remove context errors rather than carry them
            forward. Autoregressive rollouts feed back imperfect frames; without
            it their errors compound step by step. 0: off (the paper).
        context_noise_sample: the fixed level used when sampling (small: enough
            to tell the denoiser its context is imperfect).
        residual: diffuse the change ``z_{t+1} - z_t`` instead of ``z_{t+1}``
            (the sample is added back to ``z_t``). Consecutive frames differ
            only where things move, so an under-trained denoiser then degrades
            towards copying the frame instead of towards noise; this is what
            makes short CPU training budgets usable. Off for Stable Diffusion
            (the paper's formulation, whose prior is over whole latents).
        warped_context: also condition on the context frame carried along the flow (its colours moved
            and z-buffered as the next depth is, ``carry_colors``), encoded
            like ``z_t`` and stacked with it at the UNet's input; with ``residual`` the change is taken
            from that warped latent, so an under-trained denoiser degrades towards the flow-warped frame
            instead of the still one. Variants with flow only. Off: the paper (flow enters through
            ``c_t`` alone).
        warped_fill_radius: in the warped context, what a moving body uncovers takes the colour of the
            deepest landed point within this many pixels (the background next to it; 0: frame t's
            colour, which shows the body where it was).
    """

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = {}  # filled below the class

    pretrained_path: str | None = None
    latent: Literal["pixel", "vae"] = "pixel"
    pixel_factor: int = 4
    unet: dict[str, Any] = field(default_factory=lambda: dict(SMALL_UNET))
    vae: dict[str, Any] | None = None
    vae_scaling_factor: float | None = None
    scheduler: dict[str, Any] = field(default_factory=lambda: dict(PIXEL_SCHEDULE))
    condition_channels: tuple[int, ...] = (16, 32, 64)
    condition_out_channels: int = 4
    num_action_tokens: int = 4
    action_hidden: int = 256
    action_time_embedding: bool = True
    flow_scale: float = 100.0
    context_noise_max: float = 0.0
    context_noise_sample: float = 0.0
    residual: bool = True
    warped_context: bool = False
    warped_fill_radius: int = 2

    def __post_init__(self) -> None:
        self.condition_channels = tuple(int(c) for c in self.condition_channels)
        if self.latent not in ("pixel", "vae"):
            raise ValueError(f"latent must be 'pixel' or 'vae', got {self.latent!r}")
        if self.pretrained_path is not None and self.latent != "vae":
            raise ValueError("a pretrained Stable Diffusion folder brings its VAE: use latent='vae' with pretrained_path")
        if self.latent == "vae" and self.pretrained_path is None and not self.vae:
            raise ValueError("latent='vae' needs a vae config (or a pretrained_path)")
        if self.num_action_tokens < 2:
            raise ValueError(f"num_action_tokens must be >= 2 (one token is a spatially uniform bias), "
                             f"got {self.num_action_tokens}")
        if not self.condition_channels or self.condition_out_channels <= 0:
            raise ValueError("condition_channels must be non-empty and condition_out_channels > 0")
        bad = set(_DERIVED_UNET_KEYS) & set(self.unet)
        if bad:
            raise ValueError(f"unet config must not set {sorted(bad)}: they follow from the latent and c_t")
        prediction = self.scheduler.get("prediction_type", "epsilon")
        if prediction not in PREDICTION_TYPES:
            raise ValueError(f"scheduler prediction_type must be one of {PREDICTION_TYPES}, got {prediction!r}")
        if not self.flow_scale > 0:
            raise ValueError(f"flow_scale must be > 0, got {self.flow_scale!r}")
        if not isinstance(self.warped_context, bool):
            raise ValueError(f"warped_context must be a bool, got {self.warped_context!r}")
        self.warped_fill_radius = check_int("warped_fill_radius", self.warped_fill_radius, minimum=0)
        if not 0 <= self.context_noise_max < float("inf") or not 0 <= self.context_noise_sample <= self.context_noise_max:
            raise ValueError(f"need 0 <= context_noise_sample <= context_noise_max, got {self.context_noise_sample!r} "
                             f"and {self.context_noise_max!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def unet_in_channels(self, latent_channels: int) -> int:
        """The UNet's input: the noisy latent, ``z_t``, the warped context when on, and ``c_t``."""
        return (3 if self.warped_context else 2) * latent_channels + self.condition_out_channels

    def build(self, action_dim: int, use_flow: bool) -> FlowConditionedGenerator:
        """A generator for ``action_dim``-d actions; ``use_flow=False`` makes ``c_t`` depth only (Vanilla)."""
        if self.warped_context and not use_flow:
            raise ValueError("warped_context warps the context frame by the flow: a generator without flow "
                             "(Vanilla) has none to warp by")
        diffusers = _import_diffusers()
        if self.pretrained_path is not None:
            unet, vae, scheduler = _load_stable_diffusion(self.pretrained_path)
            latent: nn.Module = VAELatent(vae, self.vae_scaling_factor)
        else:
            if self.latent == "pixel":
                latent = PixelLatent(self.pixel_factor)
            else:
                latent = VAELatent(diffusers.AutoencoderKL(**self.vae), self.vae_scaling_factor)
            unet = diffusers.UNet2DConditionModel(
                **self.unet, in_channels=self.unet_in_channels(latent.channels), out_channels=latent.channels)
            scheduler = dict(self.scheduler)
        return FlowConditionedGenerator(unet, latent, scheduler, action_dim, use_flow, self)


GeneratorConfig.PRESETS = {
    # the built-in CPU default: pixel-space latent (64x64 images -> 48 x 16x16), 3.3 M-parameter UNet
    "small": {},
    # for tests: 2x space-to-depth, a ~0.1 M-parameter UNet
    "tiny": {
        "pixel_factor": 2,
        "unet": {"block_out_channels": [16, 32], "layers_per_block": 1,
                 "down_block_types": ["CrossAttnDownBlock2D", "DownBlock2D"],
                 "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D"],
                 "norm_num_groups": 8, "cross_attention_dim": 16, "attention_head_dim": [1, 2]},  # heads: 16 channels each
        "condition_channels": (8, 16),
        "action_hidden": 32,
    },
    # Stable Diffusion 2.1(-base) from a local folder: pass pretrained_path=...; the paper's c_t stack
    "sd21": {"latent": "vae", "condition_channels": (16, 32, 96, 256), "unet": {}, "scheduler": {}, "residual": False},
}


def _load_stable_diffusion(path: str | Path):
    """``(unet, vae, scheduler config)`` from a local SD diffusers folder (never the network)."""
    diffusers = _import_diffusers()
    path = Path(path)
    missing = [sub for sub in ("unet", "vae", "scheduler") if not (path / sub).is_dir()]
    if not path.is_dir() or missing:
        raise FileNotFoundError(
            f"no Stable Diffusion folder at {str(path)!r}" + (f" (missing {missing})" if path.is_dir() else "")
            + ": expected a local diffusers layout with unet/, vae/ and scheduler/ (e.g. a download of "
              "stabilityai/stable-diffusion-2-1-base); pcflow never downloads weights")
    unet = diffusers.UNet2DConditionModel.from_pretrained(path, subfolder="unet", local_files_only=True)
    vae = diffusers.AutoencoderKL.from_pretrained(path, subfolder="vae", local_files_only=True)
    scheduler = _plain_config(diffusers.PNDMScheduler.load_config(path, subfolder="scheduler", local_files_only=True))
    return unet, vae, scheduler


class FlowConditionedGenerator(nn.Module):
    """Denoiser + codec + noise schedule: trains with ``loss``, samples with ``sample``.

    Args:
        unet: a ``UNet2DConditionModel`` (``conv_in`` is widened to
            ``GeneratorConfig.unet_in_channels`` if narrower).
        latent: a ``PixelLatent`` or ``VAELatent``.
        scheduler: the noise-schedule config (diffusers scheduler kwargs).
        action_dim: ``A``.
        use_flow: whether ``c_t`` includes flow (False: depth only, Vanilla).
        config: the ``GeneratorConfig`` it came from (for the rest of the options).
    """

    def __init__(self, unet, latent: nn.Module, scheduler: dict[str, Any], action_dim: int, use_flow: bool,
                 config: GeneratorConfig) -> None:
        super().__init__()
        diffusers = _import_diffusers()
        self.config = config
        self.action_dim, self.use_flow = action_dim, use_flow
        self.latent = latent
        scheduler = {k: v for k, v in scheduler.items() if k not in _PRIVATE_CONFIG_KEYS}
        self.scheduler_config = scheduler
        self.noise_scheduler = diffusers.DDPMScheduler.from_config(scheduler)
        self.prediction_type = self.noise_scheduler.config.prediction_type
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {self.prediction_type!r}")
        steps = len(config.condition_channels) - 1
        if 2**steps != latent.factor:
            raise ValueError(f"condition_channels {config.condition_channels} downsample by {2**steps} "
                             f"but the latent downsamples by {latent.factor}")
        self.condition = ConditioningEmbedding(self.condition_in_channels, config.condition_channels,
                                               config.condition_out_channels)
        widen_conv_in(unet, config.unet_in_channels(latent.channels))
        if config.action_time_embedding:
            _add_action_time_embedding(unet, action_dim)
        self.unet = unet
        self.action_tokens = ActionTokens(action_dim, config.num_action_tokens, unet.config.cross_attention_dim,
                                          config.action_hidden)

    @property
    def condition_in_channels(self) -> int:
        """Depth (1) plus flow (3) unless Vanilla, plus the context-noise level when augmenting."""
        return (4 if self.use_flow else 1) + (1 if self.config.context_noise_max > 0 else 0)

    def noised_context(self, z_t: torch.Tensor, training: bool,
                       generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(z_t + level * noise, level (B,))`` for context-noise augmentation; ``(z_t, None)`` when it is off.

        ``training``: the level is drawn from ``U[0, context_noise_max]`` per sample; otherwise it is
        ``context_noise_sample``.
        """
        if self.config.context_noise_max <= 0:
            return z_t, None
        B = z_t.shape[0]
        if training:
            level = torch.rand(B, device=z_t.device, dtype=z_t.dtype, generator=generator) * self.config.context_noise_max
        else:
            level = torch.full((B,), self.config.context_noise_sample, device=z_t.device, dtype=z_t.dtype)
        noise = torch.randn(z_t.shape, device=z_t.device, dtype=z_t.dtype, generator=generator)
        return z_t + level.view(B, 1, 1, 1) * noise, level

    def export_config(self) -> GeneratorConfig:
        """A config that rebuilds this architecture without any pretrained folder (for checkpoints)."""
        unet = {k: v for k, v in _plain_config(self.unet.config).items() if k not in _DERIVED_UNET_KEYS}
        vae = _plain_config(self.latent.vae.config) if isinstance(self.latent, VAELatent) else None
        scaling = self.latent.scaling_factor if isinstance(self.latent, VAELatent) else None
        return dataclasses.replace(self.config, pretrained_path=None, unet=unet, vae=vae, vae_scaling_factor=scaling,
                                   scheduler=dict(self.scheduler_config))

    # ----------------------------------------------------------- conditioning
    def conditioning(self, depth: torch.Tensor, flow: torch.Tensor | None, actions: torch.Tensor,
                     context_level: torch.Tensor | None = None):
        """``c_t`` ``(B, condition_out_channels, h, w)``, action tokens ``(B, K, D)``, class labels ``(B, A)`` or None.

        Args:
            depth: ``(B, 1, H, W)`` metres (0 = invalid).
            flow: ``(B, 3, H, W)`` metres, camera frame of t (None for Vanilla).
            actions: ``(B, A)``, normalised.
            context_level: ``(B,)`` the context-noise level (required when ``context_noise_max > 0``).
        """
        if self.use_flow:
            if flow is None:
                raise ValueError("this generator is conditioned on flow: pass a (B, 3, H, W) flow image")
            image = torch.cat([depth, flow * self.config.flow_scale], dim=1)
        else:
            if flow is not None:
                raise ValueError("this generator has no flow input (Vanilla): pass flow=None")
            image = depth
        if self.config.context_noise_max > 0:
            if context_level is None:
                raise ValueError("this generator augments its context with noise: pass context_level (B,)")
            image = torch.cat([image, context_level.to(image).view(-1, 1, 1, 1).expand_as(depth)], dim=1)
        c = self.condition(image)
        tokens = self.action_tokens(actions)
        labels = actions if self.config.action_time_embedding else None
        return c, tokens, labels

    def denoise(self, noisy: torch.Tensor, timesteps: torch.Tensor, z_t: torch.Tensor, depth: torch.Tensor,
                flow: torch.Tensor | None, actions: torch.Tensor,
                context_level: torch.Tensor | None = None, z_warped: torch.Tensor | None = None) -> torch.Tensor:
        """The UNet's prediction (noise, v or clean target) ``(B, C, h, w)`` for ``noisy`` latents at ``timesteps`` ``(B,)``.

        ``z_warped`` ``(B, C, h, w)``: the encoded flow-warped context (required with ``warped_context``).
        """
        self._check_warped(z_warped, z_t)
        return self._unet(noisy, timesteps, z_t, z_warped, *self.conditioning(depth, flow, actions, context_level))

    def _check_warped(self, z_warped: torch.Tensor | None, z_t: torch.Tensor) -> None:
        if not self.config.warped_context:
            if z_warped is not None:
                raise ValueError("this generator is not conditioned on a warped context: pass z_warped=None")
            return
        if z_warped is None:
            raise ValueError("this generator is conditioned on the flow-warped context: pass z_warped, "
                             "the encoded carry_colors(...) of frame t, shaped like z_t")
        if z_warped.shape != z_t.shape:
            raise ValueError(f"z_warped must be shaped like z_t {tuple(z_t.shape)}, got {tuple(z_warped.shape)}")

    def _unet(self, noisy, timesteps, z_t, z_warped, c, tokens, labels) -> torch.Tensor:
        if c.shape[-2:] != z_t.shape[-2:]:
            raise ValueError(f"c_t is {tuple(c.shape[-2:])} but the latent is {tuple(z_t.shape[-2:])}")
        x = torch.cat([noisy, z_t, c] if z_warped is None else [noisy, z_t, z_warped, c], dim=1)
        return self.unet(x, timesteps, encoder_hidden_states=tokens, class_labels=labels).sample

    def _contexts(self, z_t: torch.Tensor, z_warped: torch.Tensor | None, training: bool,
                  generator: torch.Generator | None):
        """The (noised) context, the (noised) warped context, the residual's base and the noise level.

        The warped context gets the same noise draw as ``z_t`` (it is ``z_t``'s pixels, moved).
        """
        self._check_warped(z_warped, z_t)
        noised, level = self.noised_context(z_t, training, generator)
        if z_warped is not None:
            z_warped = z_warped + (noised - z_t)
        return noised, z_warped, (noised if z_warped is None else z_warped), level

    # ------------------------------------------------------------- training
    def loss(self, z_next: torch.Tensor, z_t: torch.Tensor, depth: torch.Tensor, flow: torch.Tensor | None,
             actions: torch.Tensor, generator: torch.Generator | None = None,
             z_warped: torch.Tensor | None = None) -> torch.Tensor:
        """``L_diff``: MSE of the predicted noise (or v, or clean target) at a random step per sample. Scalar."""
        B = z_next.shape[0]
        T = self.noise_scheduler.config.num_train_timesteps
        timesteps = torch.randint(0, T, (B,), device=z_next.device, generator=generator)
        noise = torch.randn(z_next.shape, device=z_next.device, dtype=z_next.dtype, generator=generator)
        z_t, z_warped, base, level = self._contexts(z_t, z_warped, True, generator)
        clean = z_next - base if self.config.residual else z_next
        noisy = self.noise_scheduler.add_noise(clean, noise, timesteps)
        if self.prediction_type == "epsilon":
            target = noise
        elif self.prediction_type == "sample":
            target = clean
        else:
            target = self.noise_scheduler.get_velocity(clean, noise, timesteps)
        return F.mse_loss(self.denoise(noisy, timesteps, z_t, depth, flow, actions, level, z_warped), target)

    # ------------------------------------------------------------- sampling
    def make_scheduler(self, kind: str = "pndm"):
        """A fresh sampler (PNDM keeps state between steps, so one per sampling run).

        A ``"sample"``-predicting model's samplers take noise: ``sample`` converts.
        """
        diffusers = _import_diffusers()
        config = dict(self.scheduler_config)
        if config.get("prediction_type") == "sample":
            config["prediction_type"] = "epsilon"
        if kind == "pndm":
            return diffusers.PNDMScheduler.from_config({**config, "skip_prk_steps": True})
        if kind == "ddim":
            return diffusers.DDIMScheduler.from_config(config)
        raise ValueError(f"unknown scheduler {kind!r}; available: {list(SCHEDULERS)}")

    @torch.no_grad()
    def sample(self, z_t: torch.Tensor, depth: torch.Tensor, flow: torch.Tensor | None, actions: torch.Tensor,
               num_inference_steps: int = 20, scheduler: str = "pndm",
               generator: torch.Generator | None = None, z_warped: torch.Tensor | None = None) -> torch.Tensor:
        """Sample ``z_{t+1}`` ``(B, C, h, w)`` given ``z_t`` and the conditioning (``scheduler``: PNDM or DDIM, eta 0).

        ``z_warped``: the encoded flow-warped context (required with ``warped_context``).
        """
        num_inference_steps = check_int("num_inference_steps", num_inference_steps)
        sampler = self.make_scheduler(scheduler)
        sampler.set_timesteps(num_inference_steps, device=z_t.device)
        z_t, z_warped, base, level = self._contexts(z_t, z_warped, False, generator)
        # conditioning does not depend on the diffusion step: compute it once.
        cond = self.conditioning(depth, flow, actions, level)
        x = torch.randn(z_t.shape, device=z_t.device, dtype=z_t.dtype, generator=generator) * sampler.init_noise_sigma
        for t in sampler.timesteps:
            model_input = sampler.scale_model_input(x, t)
            output = self._unet(model_input, t.expand(x.shape[0]), z_t, z_warped, *cond)
            if self.prediction_type == "sample":  # the noise that this clean estimate implies
                alpha_bar = self.noise_scheduler.alphas_cumprod.to(x)[t]
                output = (x - alpha_bar.sqrt() * output) / (1 - alpha_bar).sqrt()
            x = sampler.step(output, t, x).prev_sample
        z_next = base + x if self.config.residual else x
        if isinstance(self.latent, PixelLatent):  # pixel latents are images in [-1, 1]
            z_next = z_next.clamp(-1.0, 1.0)
        return z_next

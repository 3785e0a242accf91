"""World models: the flow-conditioned latent diffusion generator, FlowDreamer and its variants.

Imports diffusers (``pip install 'pcflow[diffusion]'``), so ``import pcflow``
does not import this package; import it explicitly::

    from pcflow.models import WorldModel, world_model_config
"""

from pcflow.models.depth import DepthAnythingEstimator, fill_depth_holes, geometric_next_depth
from pcflow.models.generator import (
    SCHEDULERS,
    ActionTokens,
    ConditioningEmbedding,
    FlowConditionedGenerator,
    GeneratorConfig,
    widen_conv_in,
)
from pcflow.models.latents import PixelLatent, VAELatent
from pcflow.models.world_model import (
    VARIANTS,
    Prediction,
    Rollout,
    WorldModel,
    WorldModelConfig,
    train_world_model,
    world_model_config,
)

__all__ = [
    "ActionTokens",
    "ConditioningEmbedding",
    "DepthAnythingEstimator",
    "FlowConditionedGenerator",
    "GeneratorConfig",
    "PixelLatent",
    "Prediction",
    "Rollout",
    "SCHEDULERS",
    "VAELatent",
    "VARIANTS",
    "WorldModel",
    "WorldModelConfig",
    "fill_depth_holes",
    "geometric_next_depth",
    "train_world_model",
    "widen_conv_in",
    "world_model_config",
]

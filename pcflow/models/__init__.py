"""World models: the flow-conditioned latent diffusion generator, FlowDreamer and its variants.

The models import diffusers (``pip install 'pcflow[diffusion]'``), so ``import pcflow``
does not import this package, and this package loads each model module on first
use (PEP 562): importing it, or a name from it, loads only what that name needs.
Import what you use::

    from pcflow.models import WorldModel, world_model_config
"""

from __future__ import annotations

import importlib

#: public name -> the module that defines it
_EXPORTS = {
    **dict.fromkeys(["SCHEDULERS", "ActionTokens", "ConditioningEmbedding", "FlowConditionedGenerator",
                     "GeneratorConfig", "widen_conv_in"], "pcflow.models.generator"),
    **dict.fromkeys(["PixelLatent", "VAELatent"], "pcflow.models.latents"),
    **dict.fromkeys(["Stage1Model"], "pcflow.models.stage1"),
    **dict.fromkeys(["VARIANTS", "Variant", "VariantName", "get_variant"], "pcflow.models.variants"),
    **dict.fromkeys(["Prediction", "Rollout", "WorldModel", "WorldModelConfig", "train_world_model",
                     "world_model_config"], "pcflow.models.world_model"),
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'pcflow.models' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

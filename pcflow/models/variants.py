"""The world-model variants: one record each of what stage 1 is and how stage 2 gets its flow.

Every place whose behaviour depends on the variant reads this table (the
model, training, evaluation, the ablation's table and labels, planning), so
adding a variant is one row here::

    from pcflow.models.variants import VARIANTS

    VARIANTS["septrain"].frozen_stage1   # True: stage 1 trained on flow alone first, then frozen
    [v.name for v in VARIANTS.values() if v.gt_flow]   # ['gtflow']
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["VARIANTS", "Variant", "VariantName", "get_variant"]


@dataclass(frozen=True)
class Variant:
    """What a world-model variant is.

    Attributes:
        name: the registry name (``pcflow train --preset NAME``).
        label: its name in tables and plots.
        backbone: the stage-1 backbone registry name of its presets (None: no stage 1).
        joint: stage 1 trains with stage 2 through ``L_diff + alpha L_flow`` (the paper's end-to-end training).
        frozen_stage1: stage 1 is trained on flow alone first and frozen while stage 2 trains (SepTrain).
        gt_flow: stage 2 is fed ground-truth flow instead of a prediction (the upper bound).
        uses_flow: stage 2 is conditioned on a flow image at all (False: Vanilla, frame + depth + action only).
    """

    name: str
    label: str
    backbone: str | None = None
    joint: bool = False
    frozen_stage1: bool = False
    gt_flow: bool = False
    uses_flow: bool = True

    @property
    def has_backbone(self) -> bool:
        return self.backbone is not None

    @property
    def predicts_flow(self) -> bool:
        """Whether the model predicts flow (its flow error can be scored)."""
        return self.has_backbone


#: name -> variant, in the paper's table order (the baselines, the method, then the oracle)
VARIANTS: dict[str, Variant] = {variant.name: variant for variant in (
    Variant("vanilla", "Vanilla", uses_flow=False),
    Variant("minknet", "MinkNet", backbone="minkunet34b", joint=True),
    Variant("septrain", "SepTrain", backbone="unet2d", frozen_stage1=True),
    Variant("flowdreamer", "FlowDreamer", backbone="unet2d", joint=True),
    Variant("gtflow", "GT flow (upper bound)", gt_flow=True),
)}

#: the names as a type, for config fields (tyro offers them as choices); built from the table, so it cannot drift
VariantName = Literal[tuple(VARIANTS)]  # type: ignore[valid-type]


def get_variant(name: str) -> Variant:
    """The ``Variant`` called ``name``, or a ``ValueError`` listing the variants."""
    if name not in VARIANTS:
        raise ValueError(f"unknown world-model variant {name!r}; variants: {list(VARIANTS)}")
    return VARIANTS[name]

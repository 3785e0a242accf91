"""The trained models that ship with pcflow, loaded by name wherever a model folder is taken.

Each shipped model is a folder in this package (installed with it, so no network is needed):
``config.json`` + ``model.safetensors`` (what ``save_pretrained`` writes) beside ``README.md``, its
model card, and ``card.json``, the card's numbers and the fresh-episode check its test repeats
(docs/zoo.md)::

    from pcflow.models import WorldModel
    from backbones import load_backbone

    world_model = WorldModel.from_pretrained("push64")
    stage1 = load_backbone("push64-stage1")

    pcflow eval --ckpt push64 --data data/push --out outputs/eval_push64
    pcflow plan --model push64-stage1 --cost flow

A path that exists always wins over a shipped name, so a local folder called ``push64`` is
loaded from disk; a name that is neither raises ``FileNotFoundError`` listing the shipped names.
Resolving a name reads only this package's folders, never the network.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["CARD_JSON", "ZOO_DIR", "resolve_model", "shipped_card", "shipped_models"]

ZOO_DIR = Path(__file__).resolve().parent
CARD_JSON = "card.json"


def shipped_models() -> dict[str, Path]:
    """``name -> folder`` of every shipped model, sorted by name."""
    return {path.parent.name: path.parent for path in sorted(ZOO_DIR.glob(f"*/{CARD_JSON}"))}


def shipped_card(name: str) -> dict:
    """The ``card.json`` of the shipped model ``name`` (its kind, task, one-line summary, scores and check)."""
    folder = shipped_models().get(name)
    if folder is None:
        raise KeyError(f"no shipped model {name!r}; shipped: {', '.join(shipped_models()) or 'none'}")
    return json.loads((folder / CARD_JSON).read_text())


def resolve_model(name_or_path: str | Path, what: str = "model") -> Path:
    """The folder ``name_or_path`` names: itself when it exists, else the shipped model of that name.

    Raises ``FileNotFoundError`` (``"no {what} folder at ..."``) listing the shipped models when it is neither.
    """
    path = Path(name_or_path)
    if path.exists():
        return path
    shipped = shipped_models()
    if str(name_or_path) in shipped:
        return shipped[str(name_or_path)]
    raise FileNotFoundError(f"no {what} folder at {str(name_or_path)!r}, nor a shipped model of that name (shipped "
                            f"models: {', '.join(shipped) or 'none'}; pcflow info lists them)")

"""Where a trained world model lives: the layout of a ``pcflow train`` run folder, and loading from it.

A run folder holds ``model/`` (the final ``save_pretrained`` folder) and
``checkpoints/step_*/`` (each with ``model/``, ``trainer_state.json`` and
``trainer_state.safetensors``; ``checkpoints/latest`` names the newest).
``model_folder`` finds the model in any of: a run folder, a checkpoint
folder, a ``save_pretrained`` folder; ``load_model`` loads what it holds (a world model, or
stage 1 trained alone), ``load_checkpoint_model`` a world model. Training
(``pcflow.training.trainer``), evaluation, planning and the viewer all find models through them.
"""

from __future__ import annotations

from pathlib import Path

import torch

from backbones import BACKBONE_FORMAT, load_backbone
from pcflow.errors import CheckpointError
from pcflow.io import PRETRAINED_CONFIG, PRETRAINED_WEIGHTS, pretrained_format
from pcflow.zoo import resolve_model

__all__ = ["CHECKPOINTS", "CHECKPOINT_FILES", "LATEST", "MODEL_DIR", "STATE_JSON", "STATE_TENSORS", "latest_checkpoint",
           "load_checkpoint_model", "load_model", "model_folder"]

CHECKPOINTS = "checkpoints"
LATEST = "latest"
STATE_JSON = "trainer_state.json"
STATE_TENSORS = "trainer_state.safetensors"
MODEL_DIR = "model"
#: what makes a checkpoint folder complete: resume trusts nothing less
CHECKPOINT_FILES = (STATE_JSON, STATE_TENSORS, f"{MODEL_DIR}/{PRETRAINED_CONFIG}", f"{MODEL_DIR}/{PRETRAINED_WEIGHTS}")


def _complete_checkpoint(path: Path) -> bool:
    return all((path / name).is_file() for name in CHECKPOINT_FILES)


def latest_checkpoint(out: Path) -> Path | None:
    """The checkpoint to resume ``out`` from: the folder ``out/checkpoints/latest`` names when it is complete,
    else (the pointer lost, unreadable or naming an incomplete folder) the newest complete ``step_*`` folder;
    None when there is no complete checkpoint.

    Complete means every file a checkpoint has is there (trainer state JSON and
    tensors, the model's config.json and weights); their contents are checked
    when they are loaded.
    """
    root = Path(out) / CHECKPOINTS
    pointer = root / LATEST
    if pointer.is_file():
        try:
            name = pointer.read_bytes().decode("utf-8").strip()
        except (OSError, UnicodeDecodeError):
            name = ""
        if name.startswith("step_") and "/" not in name and _complete_checkpoint(root / name):
            return root / name
    if not root.is_dir():
        return None
    complete = sorted(p for p in root.glob("step_*") if p.is_dir() and _complete_checkpoint(p))
    return complete[-1] if complete else None


def model_folder(path: str | Path) -> Path:
    """The ``save_pretrained`` folder a run folder (its final ``model/``, else its latest checkpoint's),
    a checkpoint folder, a model folder or a shipped model's name (``pcflow.zoo``) holds. A file raises
    ``CheckpointError``, a folder without a model or an unknown name ``FileNotFoundError``."""
    path = resolve_model(path)
    if path.is_file():
        raise CheckpointError(f"--ckpt {path} is a file: pass the run folder of pcflow train (or its model/ folder)",
                              path)
    latest = latest_checkpoint(path)
    for candidate in (path / MODEL_DIR, path, None if latest is None else latest / MODEL_DIR):
        if candidate is not None and (candidate / PRETRAINED_WEIGHTS).is_file():
            return candidate
    raise FileNotFoundError(f"{str(path)!r} holds no model: expected a run folder of pcflow train (model/ or "
                            "checkpoints/), a checkpoint folder or a save_pretrained folder")


def load_checkpoint_model(path: str | Path, map_location: str | torch.device = "cpu"):
    """A ``WorldModel`` from a run folder (its final ``model/`` or latest checkpoint),
    a checkpoint folder, or a ``save_pretrained`` folder (``model_folder``).

    A damaged checkpoint raises ``CheckpointError`` naming the file; a folder without
    a model ``FileNotFoundError``.
    """
    from pcflow.models.world_model import WorldModel

    return WorldModel.from_pretrained(model_folder(path), map_location)


def load_model(path: str | Path, map_location: str | torch.device = "cpu"):
    """What a run of ``pcflow train`` made, from any folder ``model_folder`` takes: a
    ``WorldModel``, or a ``FlowBackbone`` for stage 1 trained alone
    (``--stage1-only``), by the format its ``config.json`` records."""
    folder = model_folder(path)
    if pretrained_format(folder) == BACKBONE_FORMAT:
        return load_backbone(folder, map_location)
    return load_checkpoint_model(folder, map_location)

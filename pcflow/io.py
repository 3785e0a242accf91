"""Atomic file writes, image files, and the shared readers of pcflow's own JSON and safetensors files.

The readers turn a damaged file into one ``PcflowError``
(or the subclass the caller names) that names the file, says what is wrong and
the fix, instead of a ``JSONDecodeError``, a bare ``KeyError`` or safetensors'
header error (``docs/reliability.md``, "Files and checkpoints").
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pcflow.errors import OutputFolderError, PcflowError, file_message
from pcflow.zoo import resolve_model

__all__ = ["DISK_FULL_ERRNOS", "PRETRAINED_CONFIG", "PRETRAINED_WEIGHTS", "atomic_write_bytes", "check_output_dir",
           "check_pretrained_weights", "check_sha256", "disk_full_message", "is_disk_full", "load_safetensors", "markdown_table",
           "pretrained_format", "read_json", "read_pretrained", "save_gif", "save_png", "save_safetensors", "to_uint8",
           "to_uint8_image", "trained_on", "training_differences", "write_pretrained"]

#: the two files of a ``save_pretrained`` folder (diffusers' layout)
PRETRAINED_CONFIG = "config.json"
PRETRAINED_WEIGHTS = "model.safetensors"
#: weight files that would need unpickling: refused, never loaded
_PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one.

    The bytes go to a temporary file in the same folder, are flushed to disk,
    and the file is renamed over ``path`` (atomic on POSIX).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file normal permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def to_uint8(values: torch.Tensor | np.ndarray) -> np.ndarray:
    """Floats in ``[0, 1]`` (any shape, torch or numpy) as uint8 ``0..255`` (clipped, rounded); uint8 passes."""
    array = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
    if array.dtype == np.uint8:
        return array
    return (np.clip(array, 0.0, 1.0) * 255.0).round().astype(np.uint8)


def to_uint8_image(image: torch.Tensor | np.ndarray) -> np.ndarray:
    """``(3, H, W)`` / ``(H, W, 3)`` / ``(H, W)`` float in ``[0, 1]`` (or uint8) to ``(H, W[, 3])`` uint8."""
    array = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if array.ndim == 3 and array.shape[0] in (1, 3) and array.shape[-1] not in (1, 3):
        array = np.moveaxis(array, 0, -1)
    if array.ndim == 3 and array.shape[-1] == 1:
        array = array[..., 0]
    if array.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W), (H, W, 3) or (3, H, W), got {array.shape}")
    return to_uint8(array)


def save_png(path: str | Path, image: torch.Tensor | np.ndarray) -> Path:
    """Write an image (see ``to_uint8_image``) as PNG, atomically."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(to_uint8_image(image)).save(buffer, format="PNG")
    return atomic_write_bytes(path, buffer.getvalue())


# ------------------------------------------------------------------ reading pcflow's own files
def save_gif(path: str | Path, frames, fps: float = 4.0) -> Path:
    """Write an animated, looping GIF atomically: ``frames`` a sequence of images (each as
    ``to_uint8_image`` takes them: ``(3, H, W)`` float tensors in [0, 1], ``(H, W, 3)`` uint8, ...)."""
    import io

    import imageio.v3 as iio

    images = np.stack([to_uint8_image(frame) for frame in frames])
    buffer = io.BytesIO()
    iio.imwrite(buffer, images, extension=".gif", duration=1000 / fps, loop=0)
    return atomic_write_bytes(path, buffer.getvalue())


def read_json(path: str | Path, fix: str, keys: Sequence[str] = (), error: type[PcflowError] = PcflowError
              ) -> dict[str, Any]:
    """The JSON object in ``path``, with the top-level ``keys`` required.

    A missing file raises ``FileNotFoundError`` (callers say what they looked
    for); a file that is not UTF-8 JSON, not an object, or lacks a key raises
    ``error`` naming the file, what is wrong, and ``fix``.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
        document = json.loads(text)
    except FileNotFoundError:
        raise
    except UnicodeDecodeError as e:
        raise error(file_message(path, f"is invalid: not JSON text (byte {e.start} is not UTF-8: the file is damaged)", fix),
                    path) from e
    except json.JSONDecodeError as e:
        where = "it is empty" if not text.strip() else f"{e.msg} at line {e.lineno} column {e.colno}"
        raise error(file_message(path, f"is invalid JSON ({where}; truncated, damaged or mis-edited)", fix),
                    path) from e
    except OSError as e:
        raise error(file_message(path, f"cannot be read ({type(e).__name__}: {e})", fix), path) from e
    if not isinstance(document, dict):
        raise error(file_message(path, f"is invalid: it must hold a JSON object, got a {type(document).__name__}", fix), path)
    missing = [key for key in keys if key not in document]
    if missing:
        raise error(file_message(path, f"is invalid: it has no {', '.join(repr(k) for k in missing)} entry (it has "
                                       f"{sorted(document)})", fix), path)
    return document


def load_safetensors(path: str | Path, fix: str, device: str | torch.device = "cpu",
                     error: type[PcflowError] = PcflowError) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file; a truncated, damaged or non-safetensors file raises ``error``.

    safetensors never unpickles: a pickle renamed ``.safetensors`` is refused
    here as not safetensors, never run.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {path.name} at {str(path)!r}")
    try:
        return load_file(str(path), device=str(device))
    except (SafetensorError, OSError) as e:
        size = path.stat().st_size
        raise error(file_message(path, f"is not a readable safetensors file ({e}; {size} bytes): it is truncated, "
                                       "damaged or not a safetensors file", fix), path) from e


#: the write failures that mean "no room here" rather than a bug: no space, over quota, a read-only file system
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS})


def is_disk_full(error: BaseException) -> bool:
    """Whether ``error`` is an ``OSError`` of ``DISK_FULL_ERRNOS`` (also as the cause of another error)."""
    while error is not None:
        if isinstance(error, OSError) and error.errno in DISK_FULL_ERRNOS:
            return True
        error = error.__cause__ or error.__context__
    return False


def disk_full_message(error: OSError, folder: str | Path, kept: str, resume: str) -> str:
    """The one line of a write that failed for want of room: what failed where, what is kept, how to resume."""
    while not (isinstance(error, OSError) and error.errno in DISK_FULL_ERRNOS):
        error = error.__cause__ or error.__context__
    where = f" ({error.filename})" if error.filename else ""
    return (f"{folder}: {error.strerror or os.strerror(error.errno)}{where}. Everything written before is whole "
            f"(files are written under temporary names and renamed); {kept}. Free space (or quota, or mount it "
            f"writable) and run the same command again: {resume}")


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """Check ``path`` can be a job's output folder: an existing folder, or creatable (no file in the way).

    Raises ``OutputFolderError`` naming ``option`` when
    ``path`` or one of its parents is a file. Creates nothing.
    """
    path = Path(path)
    for candidate in (path, *path.parents):
        if candidate.is_dir():
            return path
        if candidate.exists() and not candidate.is_dir():  # is_dir again: another process may have just made it
            where = "is a file" if candidate == path else f"is inside {candidate}, which is a file"
            raise OutputFolderError(f"{option} {path} {where}, not a folder: pass a folder path "
                                    "(a new or empty folder for a new job)", candidate)
    return path


def save_safetensors(tensors: dict[str, torch.Tensor], path: str | Path, metadata: dict[str, str] | None = None) -> str:
    """Write ``tensors`` as a safetensors file atomically (``atomic_write_bytes``, so a full disk is an
    ``OSError`` and the old file stays whole); returns the file's sha256 (hex), which readers check it by."""
    from safetensors.torch import save

    data = save(tensors, metadata=metadata)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def check_sha256(path: str | Path, expected: str | None, fix: str, error: type[PcflowError] = PcflowError) -> None:
    """Raise ``error`` naming ``path`` when its sha256 is not ``expected`` (None: nothing recorded, not checked)."""
    if expected is None:
        return
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            digest.update(block)
    if digest.hexdigest() != expected:
        raise error(file_message(path, f"is damaged: its sha256 is {digest.hexdigest()[:12]}..., not the "
                                       f"{expected[:12]}... recorded when it was written (changed bytes)", fix), path)


def check_pretrained_weights(weights: Path, error: type[PcflowError] = PcflowError) -> None:
    """Raise ``error`` when the bytes of a ``save_pretrained`` folder's weights are not those its ``config.json``
    recorded (``"weights_sha256"``; folders written before it was recorded are not checked). Called after the
    weights loaded, so that a truncated file or weights of another model get their own, more precise message."""
    document = read_json(weights.parent / PRETRAINED_CONFIG, "re-copy the folder", error=error)
    check_sha256(weights, document.get("weights_sha256"), "re-copy the folder, or re-save the model", error)


def write_pretrained(path: str | Path, format: str, config: dict, module: torch.nn.Module,
                     trained_on: dict | None = None) -> Path:
    """Write a ``save_pretrained`` folder: ``model.safetensors`` (the module's state, CPU, no pickles), then
    ``config.json`` (``{"format", "version", "config", "weights_sha256"}``, and ``"trained_on"``, what the
    data was: ``trained_on``), each atomically."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu().clone() for k, v in module.state_dict().items()}
    sha256 = save_safetensors(state, path / PRETRAINED_WEIGHTS, metadata={"format": format})
    document = {"format": format, "version": 1, "config": config, "weights_sha256": sha256}
    if trained_on is not None:
        document["trained_on"] = trained_on
    atomic_write_bytes(path / PRETRAINED_CONFIG, json.dumps(document, indent=2).encode())
    return path


def read_pretrained(path: str | Path, format: str, what: str, hint: str, fix: str,
                    error: type[PcflowError] = PcflowError) -> tuple[dict, Path]:
    """The ``config`` entry and the weights path of a folder ``write_pretrained`` wrote as ``format``.

    Args:
        path: the folder.
        format: the format it must be (``config.json``'s ``"format"``).
        what: what the folder holds, for messages (``"world-model"``).
        hint: what to pass instead when it is another format (``"pass the model/ folder of a pcflow run"``).
        fix: the fix of a damaged ``config.json``.
        error: the ``PcflowError`` subclass raised for a damaged file.

    ``path`` may name a shipped model (``pcflow.zoo.resolve_model``). A missing folder or file raises
    ``FileNotFoundError``; pickled weights are refused, never loaded. Once the weights are loaded,
    ``check_pretrained_weights`` checks their bytes.
    """
    path = resolve_model(path, f"{what} checkpoint")
    if not path.is_dir():
        raise FileNotFoundError(f"no {what} checkpoint folder at {str(path)!r}")
    weights = path / PRETRAINED_WEIGHTS
    if not weights.is_file():
        pickles = sorted(p.name for p in path.iterdir() if p.suffix in _PICKLE_SUFFIXES)
        if pickles:
            raise error(f"{str(path)!r} holds pickled weights {pickles}, which pcflow refuses to load "
                        f"(unpickling runs code); convert them to {PRETRAINED_WEIGHTS}", path)
        raise FileNotFoundError(f"no {PRETRAINED_WEIGHTS} in {str(path)!r}")
    config_path = path / PRETRAINED_CONFIG
    if not config_path.is_file():
        raise FileNotFoundError(f"no {PRETRAINED_CONFIG} in {str(path)!r}")
    document = read_json(config_path, fix, error=error)
    if document.get("format") != format:
        raise error(file_message(config_path, f"is not a pcflow {what} config (format {document.get('format')!r}, "
                                              f"expected {format!r})", hint), config_path)
    if "config" not in document:
        raise error(file_message(config_path, "is invalid: it has no 'config' entry", fix), config_path)
    return document["config"], weights


def trained_on(path: str | Path) -> dict | None:
    """What a ``save_pretrained`` folder (or a shipped model's name) was trained on: ``{"task", "config",
    "image_size"}`` as its training episodes recorded them (the task's options in ``config``); None for a
    folder that does not record it (written before it was recorded, or a model built in code)."""
    try:
        document = json.loads((resolve_model(path) / PRETRAINED_CONFIG).read_text())
    except (OSError, ValueError):
        return None
    record = document.get("trained_on") if isinstance(document, dict) else None
    return record if isinstance(record, dict) else None


def training_differences(record: dict | None, task: str | None, task_config: dict | None,
                         image_size: Sequence[int] | None) -> list[str]:
    """How the data a model was trained on (``record``, ``trained_on``) differs from a task, its options and an
    image size it is used on, one ``"what: trained value vs here value"`` per difference; empty when they agree
    or where either side does not say."""
    if not record:
        return []
    differences = []
    if task is not None and record.get("task") not in (None, task):
        differences.append(f"task: {record['task']} (trained) vs {task} (here)")
    trained_config = record.get("config") or {}
    for key in sorted(set(trained_config) & set(task_config or {})):
        if trained_config[key] != task_config[key]:
            differences.append(f"{key}: {trained_config[key]} (trained) vs {task_config[key]} (here)")
    trained_size = record.get("image_size")
    if image_size is not None and trained_size is not None and list(trained_size) != list(image_size):
        differences.append(f"image size: {'x'.join(map(str, trained_size))} (trained) vs "
                           f"{'x'.join(map(str, image_size))} (here)")
    return differences


def pretrained_format(path: str | Path) -> str | None:
    """The ``"format"`` of a ``save_pretrained`` folder's ``config.json``, or None (no such folder, damaged file)."""
    try:
        return json.loads((Path(path) / PRETRAINED_CONFIG).read_text()).get("format")
    except (OSError, ValueError, AttributeError):
        return None


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown table: ``header`` cells, then one line per row of cells (``str()`` of each), newline-terminated."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        if len(row) != len(header):
            raise ValueError(f"a table row must have {len(header)} cells, got {len(row)}: {row!r}")
        lines.append("| " + " | ".join(str(cell) for cell in row) + " |")
    return "\n".join(lines) + "\n"

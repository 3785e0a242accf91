"""Atomic file writes, image files, and the shared readers of pcflow's own JSON and safetensors files.

The readers turn a damaged file into one :class:`~pcflow.errors.PcflowError`
(or the subclass the caller names) that names the file, says what is wrong and
the fix, instead of a ``JSONDecodeError``, a bare ``KeyError`` or safetensors'
header error (``docs/reliability.md``, "Files and checkpoints").
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pcflow.errors import OutputFolderError, PcflowError, file_message

__all__ = ["atomic_write_bytes", "save_png", "save_gif", "to_uint8_image", "read_json", "load_safetensors",
           "check_output_dir"]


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


def to_uint8_image(image: torch.Tensor | np.ndarray) -> np.ndarray:
    """``(3, H, W)`` / ``(H, W, 3)`` / ``(H, W)`` float in ``[0, 1]`` (or uint8) to ``(H, W[, 3])`` uint8."""
    array = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if array.ndim == 3 and array.shape[0] in (1, 3) and array.shape[-1] not in (1, 3):
        array = np.moveaxis(array, 0, -1)
    if array.ndim == 3 and array.shape[-1] == 1:
        array = array[..., 0]
    if array.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W), (H, W, 3) or (3, H, W), got {array.shape}")
    if array.dtype != np.uint8:
        array = (np.clip(array, 0.0, 1.0) * 255.0).round().astype(np.uint8)
    return array


def save_png(path: str | Path, image: torch.Tensor | np.ndarray) -> Path:
    """Write an image (see :func:`to_uint8_image`) as PNG, atomically."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(to_uint8_image(image)).save(buffer, format="PNG")
    return atomic_write_bytes(path, buffer.getvalue())


# ------------------------------------------------------------------ reading pcflow's own files
def save_gif(path: str | Path, frames, fps: float = 4.0) -> Path:
    """Write an animated, looping GIF atomically: ``frames`` a sequence of images (each as
    :func:`to_uint8_image` takes them: ``(3, H, W)`` float tensors in [0, 1], ``(H, W, 3)`` uint8, ...)."""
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


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """Check ``path`` can be a job's output folder: an existing folder, or creatable (no file in the way).

    Raises :class:`~pcflow.errors.OutputFolderError` naming ``option`` when
    ``path`` or one of its parents is a file. Creates nothing.
    """
    path = Path(path)
    for candidate in (path, *path.parents):
        if candidate.is_dir():
            return path
        if candidate.exists():
            where = "is a file" if candidate == path else f"is inside {candidate}, which is a file"
            raise OutputFolderError(f"{option} {path} {where}, not a folder: pass a folder path "
                                    "(a new or empty folder for a new job)", candidate)
    return path

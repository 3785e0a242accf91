"""Argument checks that raise ``ValueError`` naming the argument and what was expected."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch


def check_int(name: str, value, minimum: int | None = 1) -> int:
    """Check ``value`` is an integer ``>= minimum`` and return it as a Python ``int``.

    Python ints and numpy integers pass; ``bool`` (an ``int`` subclass), floats
    (even integral ones such as ``2.0``) and everything else raise. With
    ``minimum=None`` any integer passes. ``name`` opens the message, so it can
    carry context: ``check_int("crop left", left, 0)`` raises
    ``"crop left must be an integer >= 0, got -1"``.
    """
    if (isinstance(value, bool) or not isinstance(value, (int, np.integer))
            or (minimum is not None and value < minimum)):
        expected = "an integer" if minimum is None else f"an integer >= {minimum}"
        raise ValueError(f"{name} must be {expected}, got {value!r}")
    return int(value)


def check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")


def check_positive(name: str, value: float) -> None:
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value}")


def check_tensor(
    name: str,
    value,
    shape: Sequence[int | str | None],
    dtypes: Sequence[torch.dtype] | None = None,
    floating: bool = False,
) -> torch.Tensor:
    """Check ``value`` is a tensor whose shape matches ``shape``.

    ``shape`` entries: an int must match exactly, ``None`` matches anything,
    and a string names a dimension (e.g. ``"B"``) only used in the message.
    """
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    dims = ["?" if s is None else str(s) for s in shape]
    pretty = f"({dims[0]},)" if len(dims) == 1 else "(" + ", ".join(dims) + ")"
    if value.ndim != len(shape) or any(
        isinstance(s, int) and value.shape[i] != s for i, s in enumerate(shape)
    ):
        raise ValueError(f"{name} must have shape {pretty}, got {tuple(value.shape)}")
    if floating and not value.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {value.dtype}")
    if dtypes is not None and value.dtype not in dtypes:
        names = ", ".join(str(d) for d in dtypes)
        raise ValueError(f"{name} must have dtype in ({names}), got {value.dtype}")
    return value


def check_transforms(name: str, T: torch.Tensor, batch_size: int | None = None) -> torch.Tensor:
    """Check ``T`` is ``(4, 4)`` or ``(B, 4, 4)`` rigid-ish homogeneous transforms."""
    if not isinstance(T, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(T).__name__}")
    if T.shape[-2:] != (4, 4) or T.ndim not in (2, 3):
        raise ValueError(f"{name} must have shape (4, 4) or (B, 4, 4), got {tuple(T.shape)}")
    if not T.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {T.dtype}")
    if not torch.isfinite(T).all():
        raise ValueError(f"{name} must be finite")
    bottom = T[..., 3, :]
    expected = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    if not torch.allclose(bottom, expected.expand_as(bottom), atol=1e-6):
        raise ValueError(f"{name} must have last row [0, 0, 0, 1], got {bottom.tolist()}")
    if batch_size is not None and T.ndim == 3 and T.shape[0] not in (1, batch_size):
        raise ValueError(f"{name} must have batch size 1 or {batch_size}, got {T.shape[0]}")
    return T

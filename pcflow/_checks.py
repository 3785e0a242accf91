"""Argument checks that raise ``ValueError`` naming the argument, what was expected, what arrived and the fix.

One function per rule, shared by every entry point that needs it (see
``docs/reliability.md``, "Geometry inputs"): ``check_transforms`` and
``check_rigid`` for poses, ``check_depth`` for metric depth images and
``check_rgb`` for colour images, used alike by ``RGBDFrame.from_numpy`` and
the ``RGBDFrame`` constructor.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

#: Largest ``max |R^T R - I|`` a pose's rotation block may show and still count
#: as rigid. float32 round-off of a unit rotation is ~1e-7 and poses stored with
#: 4 decimals reach ~3e-4, so both pass; a scale of s shows ``|s^2 - 1|``, so a
#: scale error above 0.05 % (or a shear above 1e-3) is refused.
RIGID_ATOL = 1e-3

#: Float colours may exceed [0, 1] by this much (round-off of colour conversions).
RGB_SLACK = 1e-3

#: Depth whose median valid value exceeds this many metres is taken for
#: millimetres (or centimetres) passed as metres, unless the caller opts out.
MAX_MEDIAN_DEPTH_M = 20.0

# The median depth check looks at a strided subsample of at most this many pixels.
_DEPTH_SAMPLES = 1 << 12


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


def check_real(name: str, value) -> float:
    """Check ``value`` is a real number (Python or numpy int/float, not bool) and return it as a ``float``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    return float(value)


def check_finite(name: str, value) -> float:
    value = check_real(name, value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def check_positive(name: str, value, hint: str = "") -> float:
    """Check ``value`` is a finite real number ``> 0``; ``hint`` (the likely fix) ends the message."""
    value = check_finite(name, value)
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value}{hint}")
    return value


def _tensor_type_error(name: str, value) -> ValueError:
    fix = ": convert it with torch.from_numpy" if isinstance(value, np.ndarray) else ""
    return ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}{fix}")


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
        raise _tensor_type_error(name, value)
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


# ------------------------------------------------------------------- poses
def _index(name: str, batch_shape: tuple[int, ...], flat: int) -> str:
    if not batch_shape:
        return name
    return f"{name}[{', '.join(str(int(i)) for i in np.unravel_index(flat, batch_shape))}]"


def _first(mask: torch.Tensor) -> int:
    """Flat index of the first True of a bool tensor (one that has one)."""
    return int(mask.reshape(-1).nonzero()[0, 0])


def _describe_rotation(R: torch.Tensor) -> str:
    """What is wrong with one float64 ``(3, 3)`` rotation block that failed the rigidity check."""
    s = torch.linalg.svdvals(R).tolist()
    values = ", ".join(f"{v:.4g}" for v in s)
    det = float(torch.linalg.det(R))
    if s[-1] <= 1e-9 * max(s[0], 1e-300):
        return f"is singular (singular values {values}), so it cannot be inverted"
    if s[0] - s[-1] <= 0.1 * max(abs(s[0] - 1.0), abs(s[-1] - 1.0)):  # all axes scaled alike
        what = f"scales by {s[0]:.4g} (a rigid R has singular values 1, 1, 1)"
        return what if det > 0 else what + " and reflects (det(R) < 0)"
    what = f"has shear or non-uniform scale (singular values {values}; a rigid R has 1, 1, 1)"
    if det < 0:
        what += " and reflects (det(R) < 0)"
    return what


def check_rigid(name: str, T: torch.Tensor, atol: float = RIGID_ATOL) -> torch.Tensor:
    """Check ``(..., 4, 4)`` homogeneous transforms are rigid: finite, last row ``[0, 0, 0, 1]``,
    rotation block orthonormal (``max |R^T R - I| <= atol``) with ``det(R) = +1``.

    O(number of matrices), computed in float64 whatever ``T``'s dtype. The
    message names the first bad matrix (``T_world_camera[2]``) and what is
    wrong with it (scale, shear, reflection, singular). Returns ``T``.
    """
    if not isinstance(T, torch.Tensor):
        raise _tensor_type_error(name, T)
    if T.ndim < 2 or T.shape[-2:] != (4, 4) or not T.is_floating_point():
        raise ValueError(f"{name} must be a float (..., 4, 4) tensor, got {tuple(T.shape)} {T.dtype}")
    _check_homogeneous(name, T)
    R = T.detach()[..., :3, :3].to(torch.float64)
    error = (R.transpose(-1, -2) @ R - torch.eye(3, dtype=torch.float64, device=R.device)).abs().amax(dim=(-2, -1))
    det = torch.linalg.det(R)
    bad = (error > atol) | (det <= 0)
    if bool(bad.any()):
        flat = _first(bad)
        one = R.reshape(-1, 3, 3)[flat].cpu()
        if float(error.reshape(-1)[flat]) <= atol:  # orthonormal, det -1
            what = "is a reflection (det(R) = -1), not a rotation: flip one axis back"
        else:
            what = _describe_rotation(one)
        raise ValueError(
            f"{_index(name, tuple(T.shape[:-2]), flat)} must be a rigid transform (rotation block R with "
            f"R^T R = I within {atol:g} and det(R) = +1), but its R {what}; max |R^T R - I| = "
            f"{float(error.reshape(-1)[flat]):.3g}. Remove the scale/shear (e.g. orthonormalise R), "
            "or pass check_rigid=False if the transform is meant to be non-rigid"
        )
    return T


def _check_homogeneous(name: str, T: torch.Tensor) -> None:
    """Finite and last row ``[0, 0, 0, 1]``: what every transform, rigid or not, must satisfy."""
    finite = torch.isfinite(T)
    if not bool(finite.all()):
        bad = ~finite.all(dim=-1).all(dim=-1)
        raise ValueError(f"{name} must be finite, got {int((~finite).sum())} NaN/inf entries "
                         f"(first in {_index(name, tuple(T.shape[:-2]), _first(bad))})")
    bottom = T[..., 3, :]
    expected = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    wrong = ~torch.isclose(bottom, expected.expand_as(bottom), atol=1e-6).all(dim=-1)
    if bool(wrong.any()):
        flat = _first(wrong)
        row = bottom.reshape(-1, 4)[flat].tolist()
        raise ValueError(f"{name} must have last row [0, 0, 0, 1], got {row} in "
                         f"{_index(name, tuple(T.shape[:-2]), flat)}: a pose is [[R, t], [0, 0, 0, 1]] "
                         "(transpose it if it is stored column-major)")


def check_transforms(
    name: str, T: torch.Tensor, batch_size: int | None = None, rigid: bool = True, values: bool = True
) -> torch.Tensor:
    """Check ``T`` is ``(4, 4)`` or ``(B, 4, 4)`` float homogeneous transforms; returns ``T``.

    With ``rigid`` (the default) each must pass ``check_rigid``; without it
    (a caller's ``check_rigid=False``) only finiteness, the last row and an
    invertible ``R`` are required. ``batch_size``: a ``(B, 4, 4)`` ``T`` must
    have ``B`` in ``(1, batch_size)``. ``values=False`` checks type, shape and
    dtype only, for a ``T`` taken from an object that checked it already.
    """
    if not isinstance(T, torch.Tensor):
        raise _tensor_type_error(name, T)
    if T.shape[-2:] != (4, 4) or T.ndim not in (2, 3):
        raise ValueError(f"{name} must have shape (4, 4) or (B, 4, 4), got {tuple(T.shape)}")
    if not T.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {T.dtype}")
    if batch_size is not None and T.ndim == 3 and T.shape[0] not in (1, batch_size):
        raise ValueError(f"{name} must have batch size 1 or {batch_size}, got {T.shape[0]}")
    if not values:
        return T
    if rigid:
        return check_rigid(name, T)
    _check_homogeneous(name, T)
    R = T.detach()[..., :3, :3].to(torch.float64)
    singular = torch.linalg.det(R).abs() <= 1e-12 * R.abs().amax(dim=(-2, -1)).clamp_min(1e-300) ** 3
    if bool(singular.any()):
        flat = _first(singular)
        raise ValueError(f"{_index(name, tuple(T.shape[:-2]), flat)} must be invertible, but its rotation "
                         f"block {_describe_rotation(R.reshape(-1, 3, 3)[flat].cpu())}")
    return T


# ------------------------------------------------------------------ images
def integer_depth_error(name: str, dtype, max_value, fix: str) -> ValueError:
    """The error for integer depth where metres are expected (numpy or torch)."""
    return ValueError(
        f"{name} is {dtype} (max {max_value}): integer depth is usually millimetres: {fix}"
    )


def _median_valid(depth: torch.Tensor) -> float | None:
    """Median of the valid (> 0) values of a strided subsample of ``depth`` (``(..., H, W)``)."""
    stride = max(1, math.ceil(math.sqrt(depth.numel() / _DEPTH_SAMPLES)))
    sample = depth[..., ::stride, ::stride]
    valid = sample[sample > 0]
    if valid.numel() == 0 and stride > 1:  # sparse depth the subsample missed: use every pixel
        valid = depth[depth > 0]
    return float(valid.median()) if valid.numel() else None


def check_depth(
    name: str, depth: torch.Tensor, nonfinite: str = "raise", check_range: bool = True
) -> torch.Tensor:
    """Check a float depth tensor holds metres: finite, ``>= 0`` (0 = invalid), plausibly scaled.

    ``nonfinite="invalid"`` turns NaN/inf into 0 instead of raising (the result
    is returned). ``check_range`` refuses depth whose median valid value
    exceeds ``MAX_MEDIAN_DEPTH_M`` (millimetres passed as metres). One
    ``aminmax`` pass decides the common case; NaN/inf are located only when present.
    """
    if depth.numel() == 0:
        return depth
    lo, hi = (float(x) for x in torch.aminmax(depth.detach()))
    if not (math.isfinite(lo) and math.isfinite(hi)):  # aminmax propagates NaN
        finite = torch.isfinite(depth)
        if nonfinite == "raise":
            bad = int((~finite).sum())
            raise ValueError(
                f"{name} has {bad} NaN/inf pixels; mark invalid pixels with 0 or pass nonfinite_depth='invalid'"
            )
        depth = torch.where(finite, depth, torch.zeros_like(depth))
        lo = float(depth.detach().min())
    if lo < 0:
        raise ValueError(f"{name} must be >= 0 metres (0 = invalid), got minimum {lo}: "
                         "mark invalid pixels with 0, and check the sign convention (depth is +z, forward)")
    if check_range:
        median = _median_valid(depth.detach())
        if median is not None and median > MAX_MEDIAN_DEPTH_M:
            raise ValueError(
                f"{name} looks like millimetres, not metres: its median valid value is {median:.4g} m "
                f"(more than {MAX_MEDIAN_DEPTH_M:g} m): pass depth_scale=1000 to RGBDFrame.from_numpy (or "
                "divide the depth by 1000; depth_scale=100 for centimetres); if the scene really is this far "
                "away, pass check_depth_range=False"
            )
    return depth


def check_rgb(name: str, rgb: torch.Tensor) -> torch.Tensor:
    """Check float colours lie in ``[0, 1]`` (within ``RGB_SLACK``) and are finite; one ``aminmax`` pass."""
    if rgb.numel() == 0:
        return rgb
    lo, hi = (float(x) for x in torch.aminmax(rgb.detach()))
    if math.isnan(lo) or math.isnan(hi):
        bad = int(torch.isnan(rgb).sum())
        raise ValueError(f"{name} has {bad} NaN values; colours must be finite, in [0, 1]")
    if lo >= -RGB_SLACK and hi <= 1.0 + RGB_SLACK:
        return rgb
    if lo >= 0 and hi <= 255.0 + RGB_SLACK:
        fix = "they look like 0..255 colours: divide them by 255, or pass uint8 to RGBDFrame.from_numpy"
    elif lo >= 0 and hi <= 65535.0 + RGB_SLACK:
        fix = "they look like 16-bit colours: divide them by 65535"
    elif lo >= -1.0 - RGB_SLACK and hi <= 1.0 + RGB_SLACK:
        fix = "they look like colours in [-1, 1]: map them with (rgb + 1) / 2"
    else:
        fix = "undo any mean/std normalisation, or clamp them to [0, 1]"
    raise ValueError(f"{name} must be float colours in [0, 1], got values in [{lo:.4g}, {hi:.4g}]: {fix}")

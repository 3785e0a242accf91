"""Pinhole camera intrinsics, unprojection and projection.

Conventions (see DESIGN.md):

* camera frame is OpenCV / "RDF": x right, y down, z forward;
* pixel ``(u, v)`` is (column, row), integer at the pixel centre, and a pixel
  with depth ``D`` unprojects to ``[x y z]^T = D(u, v) K^-1 [u v 1]^T``, as in
  Open3D's ``create_from_rgbd_image``;
* depth is the z coordinate (distance along the optical axis), in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from pcflow._checks import check_finite, check_int, check_positive

__all__ = ["CameraIntrinsics", "pixel_rays", "unproject_depth", "project_points"]


@dataclass(frozen=True)
class CameraIntrinsics:
    """One pinhole camera: focal lengths and principal point in pixels, image size.

    Example::

        K = CameraIntrinsics.from_fov(fovy_deg=45.0, width=128, height=128)
        K.crop(left=16, top=0, width=96, height=128).resize(64, 80)
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ValueError(f"CameraIntrinsics.{name} must be a real number, got {type(value).__name__}")
            object.__setattr__(self, name, float(value))
            check_finite(f"CameraIntrinsics.{name}", getattr(self, name))
        check_positive("CameraIntrinsics.fx", self.fx)
        check_positive("CameraIntrinsics.fy", self.fy)
        for name in ("width", "height"):
            object.__setattr__(self, name, check_int(f"CameraIntrinsics.{name}", getattr(self, name)))

    # ----------------------------------------------------------------- builders
    @classmethod
    def from_matrix(cls, K, width: int, height: int) -> CameraIntrinsics:
        """From a 3x3 matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (no skew)."""
        K = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {K.shape}")
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0 or abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        return cls(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=width, height=height)

    @classmethod
    def from_fov(cls, fovy_deg: float, width: int, height: int) -> CameraIntrinsics:
        """A centred camera with square pixels and vertical field of view ``fovy_deg``.

        The image spans ``height`` pixels edge to edge, so ``fy = height / 2 /
        tan(fovy / 2)``, and the optical axis passes through the image centre,
        which in integer-pixel-centre coordinates is ``((W-1)/2, (H-1)/2)``
        (this is the K of a MuJoCo/OpenGL camera).
        """
        check_finite("fovy_deg", fovy_deg)
        if not 0.0 < fovy_deg < 180.0:
            raise ValueError(f"fovy_deg must lie in (0, 180), got {fovy_deg}")
        f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)

    @classmethod
    def from_open3d(cls, intrinsic) -> CameraIntrinsics:
        """From an ``open3d.camera.PinholeCameraIntrinsic``."""
        return cls.from_matrix(np.asarray(intrinsic.intrinsic_matrix), intrinsic.width, intrinsic.height)

    # ------------------------------------------------------------------ derived
    @property
    def K(self) -> torch.Tensor:
        """``(3, 3)`` float64 intrinsic matrix."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=torch.float64
        )

    @property
    def K_inv(self) -> torch.Tensor:
        """``(3, 3)`` float64 inverse of :attr:`K`, in closed form."""
        return torch.tensor(
            [
                [1.0 / self.fx, 0.0, -self.cx / self.fx],
                [0.0, 1.0 / self.fy, -self.cy / self.fy],
                [0.0, 0.0, 1.0],
            ],
            dtype=torch.float64,
        )

    @property
    def fovy_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.height / self.fy))

    @property
    def size(self) -> tuple[int, int]:
        """``(height, width)``, the order of image tensor dimensions."""
        return (self.height, self.width)

    def to_open3d(self):
        """An ``open3d.camera.PinholeCameraIntrinsic``."""
        import open3d as o3d

        return o3d.camera.PinholeCameraIntrinsic(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    # ------------------------------------------------------------ image edits
    def resize(self, width: int, height: int) -> CameraIntrinsics:
        """The camera of the same image resampled to ``width x height``.

        Pixel ``u`` covers ``[u - 1/2, u + 1/2]``, so the image edges map onto
        each other: ``u' + 1/2 = s (u + 1/2)`` with ``s = width / self.width``.
        This is what ``torch.nn.functional.interpolate(..., align_corners=False)``
        and OpenCV's ``resize`` do.
        """
        width, height = check_int("resize width", width), check_int("resize height", height)
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
        )

    def crop(self, left: int, top: int, width: int, height: int) -> CameraIntrinsics:
        """The camera of ``image[..., top:top+height, left:left+width]``."""
        left, top = check_int("crop left", left, 0), check_int("crop top", top, 0)
        width, height = check_int("crop width", width), check_int("crop height", height)
        if left + width > self.width or top + height > self.height:
            raise ValueError(
                f"crop box (left={left}, top={top}, width={width}, height={height}) "
                f"exceeds the {self.width}x{self.height} image"
            )
        return CameraIntrinsics(
            fx=self.fx, fy=self.fy, cx=self.cx - left, cy=self.cy - top, width=width, height=height
        )


_RAY_CACHE: dict[tuple, torch.Tensor] = {}


def pixel_rays(intrinsics: CameraIntrinsics, device=None, dtype=torch.float32) -> torch.Tensor:
    """``(H*W, 3)`` rays ``K^-1 [u v 1]^T`` in row-major pixel order (index ``v*W + u``).

    A point at depth ``d`` on pixel ``i`` is ``d * rays[i]``. Cached per camera,
    device and dtype, because every frame of a data set shares them.
    """
    key = (intrinsics, str(torch.device(device or "cpu")), dtype)
    rays = _RAY_CACHE.get(key)
    if rays is None:
        H, W = intrinsics.height, intrinsics.width
        u = (torch.arange(W, dtype=torch.float64) - intrinsics.cx) / intrinsics.fx
        v = (torch.arange(H, dtype=torch.float64) - intrinsics.cy) / intrinsics.fy
        rays = torch.stack(
            [u.expand(H, W), v[:, None].expand(H, W), torch.ones(H, W, dtype=torch.float64)], dim=-1
        )
        rays = rays.reshape(H * W, 3).to(device=device, dtype=dtype).contiguous()
        if len(_RAY_CACHE) > 64:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = rays
    return rays


def unproject_depth(depth: torch.Tensor, intrinsics: CameraIntrinsics) -> torch.Tensor:
    """Dense unprojection: ``(..., H, W)`` depth to ``(..., H, W, 3)`` camera-frame points.

    Invalid pixels (depth 0) unproject to the camera centre; mask them yourself
    or use :meth:`pcflow.RGBDFrame.to_points`, which drops them.
    """
    H, W = intrinsics.height, intrinsics.width
    if depth.shape[-2:] != (H, W):
        raise ValueError(f"depth must end in ({H}, {W}) to match the intrinsics, got {tuple(depth.shape)}")
    rays = pixel_rays(intrinsics, depth.device, depth.dtype).view(H, W, 3)
    return depth[..., None] * rays


def project_points(points: torch.Tensor, K: torch.Tensor, eps: float = 1e-9) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points to continuous pixel coordinates.

    Args:
        points: ``(..., 3)`` points in the camera frame.
        K: ``(3, 3)`` or ``(..., 3, 3)`` broadcastable intrinsic matrix.

    Returns:
        ``uv`` ``(..., 2)`` (column, row; pixel centres at integers) and ``z``
        ``(..., )``. Points with ``z <= eps`` get ``uv = nan``.
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    K = K.to(points)
    z = points[..., 2]
    safe_z = torch.where(z > eps, z, torch.full_like(z, float("nan")))
    u = K[..., 0, 0] * points[..., 0] / safe_z + K[..., 0, 2]
    v = K[..., 1, 1] * points[..., 1] / safe_z + K[..., 1, 2]
    return torch.stack([u, v], dim=-1), z

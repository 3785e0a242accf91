"""Pinhole camera intrinsics, unprojection and projection.

Conventions (docs/geometry.md):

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

from pcflow._checks import check_finite, check_int, check_positive, check_tensor

__all__ = ["CameraIntrinsics", "check_intrinsics", "flip_horizontal", "mirror_poses", "pixel_rays", "project_points",
           "unproject_depth", "world_reflection"]

_FLIPPED_AXIS_HINT = (" (a negative focal length usually means another axis convention: pcflow cameras are OpenCV, "
                      "x right, y down, z forward; flip the image or the pose instead)")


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
            object.__setattr__(self, name, check_finite(f"CameraIntrinsics.{name}", getattr(self, name)))
        check_positive("CameraIntrinsics.fx", self.fx, _FLIPPED_AXIS_HINT)
        check_positive("CameraIntrinsics.fy", self.fy, _FLIPPED_AXIS_HINT)
        for name in ("width", "height"):
            object.__setattr__(self, name, check_int(f"CameraIntrinsics.{name}", getattr(self, name)))

    # ----------------------------------------------------------------- builders
    @classmethod
    def from_matrix(cls, K, width: int, height: int) -> CameraIntrinsics:
        """From a 3x3 matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (no skew) of a ``width x height`` image.

        The principal point must lie on the image (``-0.5 <= cx <= width - 0.5``,
        likewise ``cy``): a K of a real camera always has it there, so one outside
        means swapped ``width``/``height`` or a K for another resolution. (Crops
        may move it off the image: build those with ``crop``.)
        """
        K = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {K.shape}")
        if not np.isfinite(K).all():
            raise ValueError(f"K must be finite, got {K.tolist()}")
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0 or abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        width, height = check_int("width", width), check_int("height", height)
        cx, cy = K[0, 2], K[1, 2]
        if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
            raise ValueError(
                f"K's principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the {width}x{height} image "
                f"(width={width}, height={height}): check width and height are not swapped and that K is for "
                "this image size (CameraIntrinsics.resize adapts a K to another size)"
            )
        return cls(fx=K[0, 0], fy=K[1, 1], cx=cx, cy=cy, width=width, height=height)

    @classmethod
    def from_fov(cls, fovy_deg: float, width: int, height: int) -> CameraIntrinsics:
        """A centred camera with square pixels and vertical field of view ``fovy_deg``.

        The image spans ``height`` pixels edge to edge, so ``fy = height / 2 /
        tan(fovy / 2)``, and the optical axis passes through the image centre,
        which in integer-pixel-centre coordinates is ``((W-1)/2, (H-1)/2)``
        (this is the K of a MuJoCo/OpenGL camera).
        """
        fovy_deg = check_finite("fovy_deg", fovy_deg)
        if not 0.0 < fovy_deg < 180.0:
            raise ValueError(f"fovy_deg must lie in (0, 180) degrees, got {fovy_deg} (radians? use math.degrees)")
        # the size first: f is computed from height, and a bad height must not surface as a bad fx
        width, height = check_int("width", width), check_int("height", height)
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
        """``(3, 3)`` float64 inverse of ``K``, in closed form."""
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

    def flip_horizontal(self) -> CameraIntrinsics:
        """The camera of ``image[..., ::-1]`` (columns reversed): pixel ``u`` becomes ``width - 1 - u``, so
        ``cx`` becomes ``width - 1 - cx`` (a centred camera keeps its ``K``). Its camera frame is this one's
        with ``x`` negated (``mirror``)."""
        return CameraIntrinsics(fx=self.fx, fy=self.fy, cx=self.width - 1 - self.cx, cy=self.cy,
                                width=self.width, height=self.height)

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


def check_intrinsics(
    name: str,
    intrinsics,
    batch_size: int | None = None,
    size: tuple[int, int] | None = None,
    size_of: str = "the frame",
    single: bool = False,
) -> CameraIntrinsics | tuple[CameraIntrinsics, ...]:
    """Check ``intrinsics`` is one ``CameraIntrinsics`` or a non-empty sequence of them.

    A sequence becomes a tuple (returned), of ``batch_size`` cameras if given.
    Every camera must be of image size ``size`` ``(H, W)`` if given (``size_of``
    names what has that size in the message), else all of one size.
    ``single=True`` refuses sequences.
    """
    if isinstance(intrinsics, CameraIntrinsics):
        cameras: tuple[CameraIntrinsics, ...] = (intrinsics,)
    elif (not single and isinstance(intrinsics, (list, tuple)) and intrinsics
          and all(isinstance(c, CameraIntrinsics) for c in intrinsics)):
        intrinsics = cameras = tuple(intrinsics)
        if batch_size is not None and len(cameras) != batch_size:
            raise ValueError(f"{name} must be one CameraIntrinsics or {batch_size}, got {len(cameras)}")
    else:
        expected = "a CameraIntrinsics" if single else "a CameraIntrinsics or a non-empty sequence of them"
        got = f"a tensor of shape {tuple(intrinsics.shape)}" if isinstance(intrinsics, torch.Tensor) else (
            f"{type(intrinsics).__name__} {intrinsics!r}" if isinstance(intrinsics, (list, tuple)) and len(intrinsics) < 4
            else type(intrinsics).__name__)
        fix = " (build one from a K matrix with CameraIntrinsics.from_matrix(K, width, height))"
        raise ValueError(f"{name} must be {expected}, got {got}{fix}")
    if size is None:
        size, size_of = cameras[0].size, f"{name}[0]"
    for c in cameras:
        if c.size != size:
            raise ValueError(f"{name} are for {c.width}x{c.height} images (width x height) but {size_of} is "
                             f"{size[1]}x{size[0]}")
    return intrinsics


_RAY_CACHE: dict[tuple, torch.Tensor] = {}


def pixel_rays(intrinsics: CameraIntrinsics, device=None, dtype=torch.float32) -> torch.Tensor:
    """``(H*W, 3)`` rays ``K^-1 [u v 1]^T`` in row-major pixel order (index ``v*W + u``).

    A point at depth ``d`` on pixel ``i`` is ``d * rays[i]``. Cached per camera,
    device and dtype, because every frame of a data set shares them.
    """
    check_intrinsics("intrinsics", intrinsics, single=True)
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise ValueError(f"dtype must be a floating-point torch dtype, got {dtype}: integer rays would truncate to 0")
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
    or use ``pcflow.RGBDFrame.to_points``, which drops them.
    """
    check_intrinsics("intrinsics", intrinsics, single=True)
    if not isinstance(depth, torch.Tensor):
        check_tensor("depth", depth, ("...", "H", "W"))
    if not depth.is_floating_point():
        raise ValueError(f"depth must be a floating-point tensor of metres, got dtype {depth.dtype}: "
                         "convert integer millimetres with depth.float() / 1000")
    H, W = intrinsics.height, intrinsics.width
    if depth.ndim < 2 or depth.shape[-2:] != (H, W):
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
    if not isinstance(points, torch.Tensor):
        check_tensor("points", points, ("...", 3))
    if points.ndim == 0 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"points must be a floating-point tensor, got dtype {points.dtype}")
    if not isinstance(K, torch.Tensor):
        check_tensor("K", K, ("...", 3, 3))
    if K.ndim < 2 or K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (3, 3) or (..., 3, 3), got {tuple(K.shape)} (intrinsics.K gives it)")
    K = K.to(points)
    z = points[..., 2]
    safe_z = torch.where(z > eps, z, torch.full_like(z, float("nan")))
    u = K[..., 0, 0] * points[..., 0] / safe_z + K[..., 0, 2]
    v = K[..., 1, 1] * points[..., 1] / safe_z + K[..., 1, 2]
    return torch.stack([u, v], dim=-1), z


def world_reflection(world_normal) -> torch.Tensor:
    """``(3, 3)`` float64 ``I - 2 n n^T``: the reflection in the plane ``n . x = 0`` (``n`` normalised here)."""
    n = torch.as_tensor(world_normal, dtype=torch.float64)
    if n.shape != (3,) or not torch.isfinite(n).all() or float(n.norm()) < 1e-9:
        raise ValueError(f"world_normal must be a finite, non-zero 3-vector, got {n.tolist()}")
    n = n / n.norm()
    return torch.eye(3, dtype=torch.float64) - 2.0 * torch.outer(n, n)


def flip_horizontal(intrinsics: CameraIntrinsics | tuple[CameraIntrinsics, ...]):
    """``CameraIntrinsics.flip_horizontal`` of one camera or of each of a tuple of them."""
    if isinstance(intrinsics, CameraIntrinsics):
        return intrinsics.flip_horizontal()
    return tuple(c.flip_horizontal() for c in intrinsics)


def mirror_poses(T_world_camera: torch.Tensor, world_normal) -> torch.Tensor:
    """``(..., 4, 4)`` camera-to-world poses reflected in the world plane ``n . x = 0``: ``M T F``, with ``M``
    the world's reflection and ``F = diag(-1, 1, 1, 1)`` the camera's ``x`` negated, so each is a rotation
    again (the camera of ``mirror``). Same dtype and device."""
    M = torch.eye(4, dtype=torch.float64, device=T_world_camera.device)
    M[:3, :3] = world_reflection(world_normal)
    F = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64, device=T_world_camera.device))
    return (M @ T_world_camera.double() @ F).to(T_world_camera.dtype)

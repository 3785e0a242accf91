"""Batched RGB-D frames with explicit intrinsics and camera poses."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from pcflow._checks import (
    check_depth,
    check_int,
    check_positive,
    check_rgb,
    check_tensor,
    check_transforms,
    integer_depth_error,
)
from pcflow.geometry import _kernels
from pcflow.geometry.camera import CameraIntrinsics, check_intrinsics, flip_horizontal, mirror_poses, pixel_rays
from pcflow.geometry.points import PointCloud
from pcflow.io import to_uint8

__all__ = ["RGBDFrame", "crop_images", "mirror_vector_image", "unproject_valid_torch"]

Intrinsics = CameraIntrinsics | tuple[CameraIntrinsics, ...]


def unproject_valid_torch(
    depth: torch.Tensor, rays: torch.Tensor, rgb: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor]:
    """Points of every pixel with depth > 0, row-major per image (any device, differentiable).

    Args:
        depth: ``(B, 1, H, W)``.
        rays: ``(H*W, 3)`` shared or ``(B*H*W, 3)`` per-image rays ``K^-1 [u v 1]``.
        rgb: ``(B, 3, H, W)`` colours to gather, or ``None``.

    Returns:
        positions ``(P, 3)``, colors ``(P, 3)`` or ``None``, batch_idx ``(P,)``, pixel_idx ``(P,)``.
    """
    B, _, H, W = depth.shape
    HW = H * W
    flat_depth = depth.reshape(B, HW)
    valid = flat_depth > 0
    # nonzero of the (B, HW) mask yields (batch, pixel) pairs in row-major
    # order in one pass: no integer division, already grouped by image.
    nonzero = valid.nonzero()
    batch_idx, pixel_idx = nonzero[:, 0].contiguous(), nonzero[:, 1].contiguous()
    ray_idx = pixel_idx if rays.shape[0] == HW else batch_idx * HW + pixel_idx
    positions = rays.index_select(0, ray_idx) * flat_depth[valid][:, None]
    colors = None if rgb is None else rgb.reshape(B, 3, HW)[batch_idx, :, pixel_idx]
    return positions, colors, batch_idx, pixel_idx


def mirror_vector_image(vectors: torch.Tensor) -> torch.Tensor:
    """A ``(..., 3, H, W)`` image of camera-frame vectors (scene flow) as ``RGBDFrame.mirror``'s camera
    sees it: columns reversed and ``x`` negated (the mirrored camera's frame is this one's with ``x``
    negated, whatever the world's mirror plane)."""
    if vectors.ndim < 3 or vectors.shape[-3] != 3:
        raise ValueError(f"vectors must be (..., 3, H, W), got {tuple(vectors.shape)}")
    sign = torch.tensor([-1.0, 1.0, 1.0], dtype=vectors.dtype, device=vectors.device)[:, None, None]
    return vectors.flip(-1) * sign


def crop_images(images: torch.Tensor, left, top, width: int, height: int) -> torch.Tensor:
    """``(B, C, height, width)``: each image of ``images`` ``(B, C, H, W)`` cut to its own box, whose
    top-left pixel is column ``left[i]``, row ``top[i]`` (``left``, ``top``: ``B`` ints each)."""
    if images.ndim != 4:
        raise ValueError(f"images must be (B, C, H, W), got {tuple(images.shape)}")
    B, _, H, W = images.shape
    width, height = check_int("crop width", width), check_int("crop height", height)
    left, top = [check_int("crop left", x, 0) for x in left], [check_int("crop top", y, 0) for y in top]
    if len(left) != B or len(top) != B:
        raise ValueError(f"crop boxes: need {B} left and top offsets (one per image), got {len(left)} and {len(top)}")
    for x, y in zip(left, top):
        if x + width > W or y + height > H:
            raise ValueError(f"crop box (left={x}, top={y}, width={width}, height={height}) exceeds the "
                             f"{W}x{H} image")
    return torch.stack([image[:, y:y + height, x:x + width] for image, x, y in zip(images, left, top)])


@dataclass
class RGBDFrame:
    """A batch of ``B`` RGB-D frames of one image size.

    Attributes:
        rgb: ``(B, 3, H, W)`` float in ``[0, 1]`` (0..255 floats, NaN or
            ``[-1, 1]`` colours are refused, naming the fix).
        depth: ``(B, 1, H, W)`` float metres along the optical axis; ``0`` marks
            an invalid pixel. Negative depth is an error; non-finite depth is an
            error unless the frame is built with ``nonfinite_depth="invalid"``,
            which turns it into 0. Depth whose median valid value exceeds
            ``pcflow._checks.MAX_MEDIAN_DEPTH_M`` (20 m) is refused as probably
            millimetres, unless ``check_depth_range=False``.
        intrinsics: one ``CameraIntrinsics`` shared by the batch, or a
            tuple of ``B`` (all of size ``H x W``).
        T_world_camera: ``(B, 4, 4)`` camera-to-world poses (OpenCV camera
            frame); identity if not given. Each must be rigid (orthonormal
            rotation, ``det = +1``; see ``pcflow._checks.check_rigid``)
            unless ``check_rigid=False``.
        check_rigid, check_depth_range: keyword-only opt-outs of those two
            checks, for callers that know their poses or depths are meant so;
            kept by indexing, ``to`` and ``to_points``.

    Example::

        frame = RGBDFrame.from_numpy(rgb_uint8, depth_m, CameraIntrinsics.from_fov(45, 128, 128))
        cloud = frame.to_points()          # packed PointCloud with colors
        image, mask = cloud.splat("colors")  # back onto the (B, 3, H, W) grid
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    intrinsics: Intrinsics
    T_world_camera: torch.Tensor | None = None
    nonfinite_depth: Literal["raise", "invalid"] = "raise"
    check_rigid: bool = field(default=True, kw_only=True)
    check_depth_range: bool = field(default=True, kw_only=True)

    def __post_init__(self) -> None:
        check_tensor("depth", self.depth, ("B", 1, "H", "W"))
        if not self.depth.is_floating_point():
            if self.depth.dtype == torch.bool:
                raise ValueError("depth must be a floating-point tensor of metres, got dtype torch.bool")
            raise integer_depth_error(
                "depth", self.depth.dtype, int(self.depth.to(torch.int64).max()) if self.depth.numel() else 0,
                "RGBDFrame takes float metres: convert with depth.float() / 1000, or use "
                "RGBDFrame.from_numpy(..., depth_scale=1000)")
        B, _, H, W = self.depth.shape
        check_tensor("rgb", self.rgb, (B, 3, H, W))
        if not self.rgb.is_floating_point():
            raise ValueError(f"rgb must be a floating-point tensor in [0, 1], got dtype {self.rgb.dtype}: "
                             "convert uint8 colours with rgb.float() / 255")
        if self.rgb.device != self.depth.device:
            raise ValueError(f"rgb and depth must be on one device, got {self.rgb.device} and {self.depth.device}")
        if self.nonfinite_depth not in ("raise", "invalid"):
            raise ValueError(f"nonfinite_depth must be 'raise' or 'invalid', got {self.nonfinite_depth!r}")
        self.depth = check_depth("depth", self.depth, self.nonfinite_depth, self.check_depth_range)
        check_rgb("rgb", self.rgb)
        self.intrinsics = check_intrinsics("intrinsics", self.intrinsics, B, (H, W))
        if self.T_world_camera is None:
            self.T_world_camera = torch.eye(4, dtype=torch.float32, device=self.depth.device).expand(B, 4, 4)
        else:
            T = check_transforms("T_world_camera", self.T_world_camera, B, rigid=self.check_rigid)
            self.T_world_camera = (T if T.ndim == 3 else T[None]).expand(B, 4, 4)

    def _options(self) -> dict:
        return dict(check_rigid=self.check_rigid, check_depth_range=self.check_depth_range)

    # ------------------------------------------------------------- builders
    @classmethod
    def from_numpy(
        cls,
        rgb: np.ndarray,
        depth: np.ndarray,
        intrinsics: Intrinsics,
        T_world_camera: np.ndarray | None = None,
        depth_scale: float | None = None,
        nonfinite_depth: Literal["raise", "invalid"] = "raise",
        check_rigid: bool = True,
        check_depth_range: bool = True,
    ) -> RGBDFrame:
        """From ``(H, W, 3)`` or ``(B, H, W, 3)`` RGB (uint8, or float in [0, 1])
        and ``(H, W)`` / ``(B, H, W)`` depth; metres = ``depth / depth_scale``.

        ``depth_scale`` defaults to 1 for float depth (metres) and must be given
        for integer depth: ``depth_scale=1000`` for uint16 millimetres (the
        usual sensor format), ``1`` if it really holds whole metres.
        ``check_rigid`` and ``check_depth_range`` are the constructor's opt-outs.
        """
        rgb = np.asarray(rgb)
        depth = np.asarray(depth)
        if rgb.ndim not in (3, 4) or rgb.shape[-1] != 3:
            if rgb.ndim in (3, 4) and rgb.shape[-1] == 4:
                fix = ": drop the alpha channel with rgb[..., :3]"
            elif rgb.ndim in (3, 4) and rgb.shape[-3] == 3:
                fix = ": channels-first images need moving the channel axis last (np.moveaxis(rgb, -3, -1))"
            else:
                fix = ""
            raise ValueError(f"rgb must have shape (H, W, 3) or (B, H, W, 3), got {rgb.shape}{fix}")
        if depth.ndim not in (2, 3) or (depth.ndim == 3 and depth.shape[-1] == 1 and rgb.ndim == 3):
            fix = ": drop the channel axis with depth[..., 0]" if depth.ndim in (3, 4) and depth.shape[-1] == 1 else ""
            raise ValueError(f"depth must have shape (H, W) or (B, H, W), got {depth.shape}{fix}")
        if rgb.ndim == 3:
            rgb = rgb[None]
        if depth.ndim == 2:
            depth = depth[None]
        if depth.shape != rgb.shape[:3]:
            raise ValueError(f"depth must hold one (H, W) image per rgb image, of rgb's size: rgb has shape "
                             f"{tuple(rgb.shape)} (B, H, W, 3), depth {tuple(depth.shape)} (B, H, W)")
        if rgb.dtype == np.uint8:
            rgb_t = torch.from_numpy(rgb).permute(0, 3, 1, 2).float().div_(255.0)
        elif np.issubdtype(rgb.dtype, np.floating):
            rgb_t = torch.from_numpy(np.ascontiguousarray(rgb, dtype=np.float32)).permute(0, 3, 1, 2)
        elif np.issubdtype(rgb.dtype, np.integer):
            top = int(rgb.max()) if rgb.size else 0
            fix = "16-bit colours: pass rgb / 65535 as float" if top > 255 else "pass rgb.astype(np.uint8)"
            raise ValueError(f"rgb must be uint8 or float in [0, 1], got dtype {rgb.dtype} (max {top}): {fix}")
        else:
            raise ValueError(f"rgb must be uint8 or float, got dtype {rgb.dtype}")
        if np.issubdtype(depth.dtype, np.integer):
            if depth_scale is None:
                raise integer_depth_error(
                    "depth", depth.dtype, int(depth.max()) if depth.size else 0,
                    "pass depth_scale=1000 (metres = depth / depth_scale), or depth_scale=1 if it holds whole metres")
        elif not np.issubdtype(depth.dtype, np.floating):
            raise ValueError(f"depth must be a float or integer array, got dtype {depth.dtype}")
        depth_scale = 1.0 if depth_scale is None else check_positive("depth_scale", depth_scale)
        depth_t = torch.from_numpy(depth.astype(np.float32) / np.float32(depth_scale))[:, None]
        T = None if T_world_camera is None else torch.as_tensor(np.asarray(T_world_camera, dtype=np.float32))
        return cls(rgb_t.contiguous(), depth_t.contiguous(), intrinsics, T, nonfinite_depth=nonfinite_depth,
                   check_rigid=check_rigid, check_depth_range=check_depth_range)

    @classmethod
    def from_open3d(cls, rgbd, intrinsics: CameraIntrinsics) -> RGBDFrame:
        """From an ``open3d.geometry.RGBDImage`` (depth in metres, as Open3D's
        ``create_from_color_and_depth`` leaves it). A grey-scale colour image
        (``convert_rgb_to_intensity=True``, Open3D's default) becomes grey RGB."""
        color = np.asarray(rgbd.color)
        depth = np.asarray(rgbd.depth, dtype=np.float32)
        if color.ndim == 2:
            color = np.repeat(color[..., None], 3, axis=-1)
        if color.dtype != np.uint8:
            color = color.astype(np.float32)
        return cls.from_numpy(color, depth, intrinsics)

    # ------------------------------------------------------------ properties
    @property
    def batch_size(self) -> int:
        return self.depth.shape[0]

    @property
    def height(self) -> int:
        return self.depth.shape[2]

    @property
    def width(self) -> int:
        return self.depth.shape[3]

    @property
    def device(self) -> torch.device:
        return self.depth.device

    def camera(self, index: int) -> CameraIntrinsics:
        """The intrinsics of sample ``index``."""
        if isinstance(self.intrinsics, CameraIntrinsics):
            return self.intrinsics
        return self.intrinsics[index]

    @property
    def K(self) -> torch.Tensor:
        """``(B, 3, 3)`` intrinsic matrices."""
        return torch.stack([self.camera(i).K for i in range(self.batch_size)]).to(self.device, torch.float32)

    @property
    def valid_mask(self) -> torch.Tensor:
        """``(B, 1, H, W)`` bool, depth > 0 (non-finite depth was rejected or zeroed)."""
        return self.depth > 0

    def __len__(self) -> int:
        return self.batch_size

    def __getitem__(self, index) -> RGBDFrame:
        """Sub-batch by int, slice or index tensor (stays batched)."""
        if isinstance(index, (int, np.integer)):
            index = int(index)
            index = slice(index, index + 1 if index != -1 else None)
        if isinstance(self.intrinsics, CameraIntrinsics):
            intrinsics = self.intrinsics
        else:
            idx = range(self.batch_size)[index] if isinstance(index, slice) else torch.as_tensor(index).tolist()
            intrinsics = tuple(self.intrinsics[i] for i in idx)
        return RGBDFrame(self.rgb[index], self.depth[index], intrinsics, self.T_world_camera[index], **self._options())

    def to(self, device) -> RGBDFrame:
        return RGBDFrame(self.rgb.to(device), self.depth.to(device), self.intrinsics, self.T_world_camera.to(device),
                         **self._options())

    def mirror(self, world_normal) -> RGBDFrame:
        """These frames of the world reflected in the plane ``n . x = 0`` (``n`` = ``world_normal``, world
        frame), seen by the reflected cameras: a data augmentation for tasks whose scene and physics are
        mirror-symmetric.

        A reflected camera is right-handed again once its ``x`` axis is negated, so it sees the image with
        its columns reversed: ``rgb`` and ``depth`` are flipped left to right, the intrinsics by
        ``CameraIntrinsics.flip_horizontal``, and ``T_world_camera`` becomes ``M T F`` (``M`` the
        world's reflection, ``F = diag(-1, 1, 1, 1)``), a rotation again. Every point's camera-frame
        coordinates have ``x`` negated (``mirror_vector_image`` does the same to flow), and its world
        position is reflected by ``M``. A camera on the plane, looking along it (its ``x`` axis the plane's
        normal), keeps its pose and, centred, its ``K``. Mirroring twice gives the frames back.
        """
        return RGBDFrame(self.rgb.flip(-1), self.depth.flip(-1), flip_horizontal(self.intrinsics),
                         mirror_poses(self.T_world_camera, world_normal), **self._options())

    def crop(self, left, top, width: int, height: int) -> RGBDFrame:
        """Each frame cut to its own ``width x height`` box at column ``left[i]``, row ``top[i]``
        (``crop_images``), seen by its camera cropped alike (``CameraIntrinsics.crop``): every
        kept pixel unprojects to the point it did in the whole frame; the poses are unchanged."""
        depth = crop_images(self.depth, left, top, width, height)  # checks the boxes first
        cameras = tuple(self.camera(i).crop(int(x), int(y), width, height) for i, (x, y) in enumerate(zip(left, top)))
        return RGBDFrame(crop_images(self.rgb, left, top, width, height), depth, cameras, self.T_world_camera,
                         **self._options())

    # ------------------------------------------------------------- geometry
    def to_points(self, with_colors: bool = True) -> PointCloud:
        """Unproject every valid pixel: ``[x y z] = D(u, v) K^-1 [u v 1]``.

        Returns a packed ``PointCloud`` in the camera frame of each frame,
        points in row-major pixel order within each cloud, with ``pixel_idx``,
        ``intrinsics``, ``T_world_camera`` and (by default) ``colors`` ``(P, 3)``.
        """
        B, H, W = self.batch_size, self.height, self.width
        if isinstance(self.intrinsics, CameraIntrinsics):
            rays = pixel_rays(self.intrinsics, self.device, self.depth.dtype)
        else:
            rays = torch.cat([pixel_rays(c, self.device, self.depth.dtype) for c in self.intrinsics])
        rgb = self.rgb if with_colors else None
        tensors = (self.depth, self.rgb) if with_colors else (self.depth,)
        unproject = _kernels.unproject_valid if _kernels.available(*tensors) else unproject_valid_torch
        positions, colors, batch_idx, pixel_idx = unproject(self.depth, rays, rgb)
        attributes = {} if colors is None else {"colors": colors}
        return PointCloud(
            positions=positions, batch_idx=batch_idx, batch_size=B, pixel_idx=pixel_idx, image_size=(H, W),
            attributes=attributes, intrinsics=self.intrinsics, T_world_camera=self.T_world_camera,
            check_invariants=False,  # finite depth (checked) times finite rays, grouped by image by construction
            check_rigid=self.check_rigid,
        )

    def to_open3d(self, index: int = 0):
        """Sample ``index`` as an ``open3d.geometry.RGBDImage`` (uint8 colour,
        float32 metric depth) with its ``PinholeCameraIntrinsic``."""
        import open3d as o3d

        color = to_uint8(self.rgb[index].permute(1, 2, 0))
        depth = self.depth[index, 0].float().cpu().numpy()
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(color)), o3d.geometry.Image(np.ascontiguousarray(depth)),
            depth_scale=1.0, depth_trunc=float(np.inf), convert_rgb_to_intensity=False,
        )
        return rgbd, self.camera(index).to_open3d()
